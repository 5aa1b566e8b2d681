"""zipmvs_node as a process: bag replay end to end, bad input of every kind, start-up refusal, shutdown.

One node process (module fixture) serves every test here: the replay tool plays
bags/space_flyaround into it (use_sim_time on), and a probe node in this process publishes
hand-made good and bad messages on the same topics. Every bad-input test checks the counter on
/diagnostics, the warning in the node's log and that a depth map still comes out afterwards.
Waits poll the graph, the diagnostics or the log, each bounded; nothing sleeps to synchronise.
"""
from __future__ import annotations

import array
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import CameraInfo, Image, PointCloud2, PointField

from zipmvs_ros.core.camera import invert_pose, scale_intrinsics
from zipmvs_ros.core.frame import Frame
from zipmvs_ros.data.bags import read_frames
from zipmvs_ros.ros.camera_info import pinhole_camera_info
from zipmvs_ros.ros.conversions import ns_to_stamp, stamp_to_ns
from zipmvs_ros.ros.images import image_to_array, image_to_depth, rgb_to_image
from zipmvs_ros.ros.pointcloud import pointcloud2_to_xyz_rgb
from zipmvs_ros.ros.poses import matrix_to_pose_stamped
from ros_helpers import node_args, node_status, spin_until

REPO = Path(__file__).resolve().parents[1]
BAG = REPO / "bags" / "space_flyaround"
NS = "/zipmvs"
INFER_HW = (128, 160)
START_TIMEOUT_S = 120.0   # torch import + weights + memory calibration on a loaded 2-core machine
DEPTH_TIMEOUT_S = 60.0    # one inference at 128x160 (normally well under 1 s)
LOG_TIMEOUT_S = 10.0
THROTTLE_S = 1.0
PROBE_T0_NS = 1_800_000_000 * 10**9   # probe stamps: far from the bag's 1.7e18, only ever forward
PROBE_DT_NS = 200_000_000
#: Median relative depth error allowed against the bag's GT: measured 0.16-0.18 with the interim weights
#: (fixed range 60..200 m around the bag's 74.5..182.8 m; space_flyaround, 128x160, 5 views).
MAX_MEDIAN_REL_ERROR = 0.30

MAP_MAX_VOXELS = 3000
NODE_ARGS = node_args(
    NS, "/camera/image_raw", "/camera/camera_info", "/camera/pose",
    f"model.inference_hw:=[{INFER_HW[0]},{INFER_HW[1]}]", "model.plan_image_hw:=[256,320]",
    "depth.min:=60.0", "depth.max:=200.0", "input_qos.reliability:=reliable",
    "output_qos.depth:=10", "diagnostics.period_s:=0.2", f"log_throttle_s:={THROTTLE_S}",
    "sync.max_wait_s:=0.5", "use_sim_time:=true",
    "map.enabled:=true", "map.voxel_size:=2.0", f"map.max_voxels:={MAP_MAX_VOXELS}",
    "map.geo_depth:=0.05",
)


def node_command(*extra: str) -> list[str]:
    return [sys.executable, "-m", "zipmvs_ros.ros.node", *NODE_ARGS, *extra]


@dataclass
class Received:
    """Everything the probe got from the node."""

    depth: list[Image] = field(default_factory=list)
    depth_info: list[CameraInfo] = field(default_factory=list)
    confidence: list[Image] = field(default_factory=list)
    points: list[PointCloud2] = field(default_factory=list)
    map_points: list[PointCloud2] = field(default_factory=list)
    diagnostics: list[DiagnosticArray] = field(default_factory=list)


class Probe:
    """Test-side node: publishes camera topics, subscribes to the node's outputs and diagnostics."""

    def __init__(self, context: rclpy.Context, frames: list[Frame]) -> None:
        self.node = rclpy.create_node("zipmvs_node_probe", context=context)
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.node)
        self.frames = frames
        self.got = Received()
        reliable = QoSProfile(depth=20, reliability=ReliabilityPolicy.RELIABLE)
        self.pub_image = self.node.create_publisher(Image, "/camera/image_raw", reliable)
        self.pub_info = self.node.create_publisher(CameraInfo, "/camera/camera_info", reliable)
        self.pub_pose = self.node.create_publisher(PoseStamped, "/camera/pose", reliable)
        sub = self.node.create_subscription
        sub(Image, f"{NS}/depth", self.got.depth.append, reliable)
        sub(CameraInfo, f"{NS}/depth/camera_info", self.got.depth_info.append, reliable)
        sub(Image, f"{NS}/confidence", self.got.confidence.append, reliable)
        sub(PointCloud2, f"{NS}/points", self.got.points.append, reliable)
        sub(PointCloud2, f"{NS}/map_points", self.got.map_points.append, reliable)
        sub(DiagnosticArray, "/diagnostics", self.got.diagnostics.append, QoSProfile(depth=50))
        self.stamp_ns = PROBE_T0_NS
        self.frame_index = 0

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()

    def spin_until(self, cond: Callable[[], bool], timeout_s: float) -> bool:
        return spin_until(self.executor, cond, timeout_s)

    def diag(self) -> dict[str, str]:
        """Key/values of the newest diagnostics report ({} before the first)."""
        return node_status(self.got.diagnostics)[2]

    def counter(self, name: str) -> int:
        return int(self.diag().get(name, "0"))

    def wait_counter(self, name: str, at_least: int, timeout_s: float = LOG_TIMEOUT_S) -> int:
        assert self.spin_until(lambda: self.counter(name) >= at_least, timeout_s), \
            f"{name} stayed at {self.counter(name)} (< {at_least}); diagnostics: {self.diag()}"
        return self.counter(name)

    def wait_idle(self, timeout_s: float = DEPTH_TIMEOUT_S) -> None:
        """Until the node's worker has nothing queued or running (two reports in a row)."""
        def idle() -> bool:
            d = self.diag()
            return d.get("jobs_pending") == "0" and d.get("worker_busy") == "False"
        n = len(self.got.diagnostics)
        assert self.spin_until(lambda: len(self.got.diagnostics) > n + 1 and idle(), timeout_s), self.diag()

    # --------------------------------------------------------- publishing

    def next_stamp(self) -> int:
        self.stamp_ns += PROBE_DT_NS
        return self.stamp_ns

    def publish_info(self, frame: Frame, K: np.ndarray | None = None, stamp_ns: int = 0) -> None:
        info = pinhole_camera_info(frame.K, frame.hw, stamp_ns, frame.frame_id)
        if K is not None:
            info.k = K.reshape(9)
        self.pub_info.publish(info)

    def publish_pose(self, T: np.ndarray, stamp_ns: int) -> None:
        self.pub_pose.publish(matrix_to_pose_stamped(T, stamp_ns, "world"))

    def publish_frame(self, *, stamp_ns: int | None = None, image: Image | None = None,
                      info: bool = True, pose: bool = True) -> int:
        """Publish CameraInfo, pose and image of the next keyframe-worthy bag frame (every 3rd, forward
        then back: wrapping around would teleport the camera, which the node treats as a pose jump)."""
        steps = (len(self.frames) - 1) // 3 + 1
        k = self.frame_index % (2 * steps - 2)
        frame = self.frames[3 * (k if k < steps else 2 * steps - 2 - k)]
        self.frame_index += 1
        stamp = self.next_stamp() if stamp_ns is None else stamp_ns
        if info:
            self.publish_info(frame, stamp_ns=stamp)
        if pose:
            self.publish_pose(frame.world_T_cam, stamp)
        msg = rgb_to_image(frame.image, "rgb8", stamp, frame.frame_id) if image is None else image
        msg.header.stamp = ns_to_stamp(stamp)
        self.pub_image.publish(msg)
        return stamp

    def feed_until_depth(self, max_frames: int = 4) -> Image:
        """Publish good frames until a new depth map comes out; return it (fails when none does)."""
        n0 = len(self.got.depth)
        for _ in range(max_frames):
            kf0, jobs0 = self.counter("keyframes"), self.counter("jobs_submitted")
            stamp = self.publish_frame()
            self.wait_counter("keyframes", kf0 + 1)
            if self.counter("jobs_submitted") > jobs0:
                ok = self.spin_until(
                    lambda: any(stamp_to_ns(m.header.stamp) == stamp for m in self.got.depth[n0:]), DEPTH_TIMEOUT_S)
                assert ok, f"no depth for the keyframe at {stamp}; diagnostics {self.diag()}"
                return next(m for m in self.got.depth[n0:] if stamp_to_ns(m.header.stamp) == stamp)
        raise AssertionError(f"{max_frames} keyframes gave no depth; diagnostics {self.diag()}")


@dataclass
class RunningNode:
    proc: subprocess.Popen[bytes]
    probe: Probe
    log_path: Path
    no_camera_info_warning: str = ""

    def log(self, start: int = 0) -> str:
        return self.log_path.read_text(errors="replace")[start:]

    def mark(self) -> int:
        return len(self.log())

    def wait_log(self, needle: str, start: int, timeout_s: float = LOG_TIMEOUT_S) -> str:
        assert self.probe.spin_until(lambda: needle in self.log(start), timeout_s), \
            f"{needle!r} not in the node log:\n{self.log(start)[-3000:]}"
        return next(line for line in self.log(start).splitlines() if needle in line)

    def publish_until_logged(self, publish: Callable[[], object], needle: str) -> str:
        """Publish a bad input until its warning shows (a throttled warning of an earlier test may
        hide the first copies)."""
        start = self.mark()
        deadline = time.monotonic() + THROTTLE_S + LOG_TIMEOUT_S
        while time.monotonic() < deadline:
            publish()
            if self.probe.spin_until(lambda: needle in self.log(start), 0.5):
                return next(line for line in self.log(start).splitlines() if needle in line)
        raise AssertionError(f"{needle!r} never logged:\n{self.log(start)[-3000:]}")


@pytest.fixture(scope="module")
def ros_ctx() -> Iterator[rclpy.Context]:
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    yield ctx
    rclpy.try_shutdown(context=ctx)


@pytest.fixture(scope="module")
def frames() -> list[Frame]:
    return read_frames(BAG)


@pytest.fixture(scope="module")
def node(ros_ctx: rclpy.Context, frames: list[Frame],
         tmp_path_factory: pytest.TempPathFactory) -> Iterator[RunningNode]:
    """The node under test, started once; stopped with SIGTERM at the end (clean exit asserted)."""
    env = dict(os.environ)  # conftest's pytest_configure set localhost discovery and this run's domain
    log_path = tmp_path_factory.mktemp("zipmvs_node") / "node.log"
    with open(log_path, "wb") as log:
        proc = subprocess.Popen(node_command(), cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT)
    probe = Probe(ros_ctx, frames)
    running = RunningNode(proc, probe, log_path)
    try:
        started = probe.spin_until(lambda: proc.poll() is not None or (
            probe.pub_image.get_subscription_count() > 0 and probe.pub_pose.get_subscription_count() > 0
            and probe.pub_info.get_subscription_count() > 0 and bool(probe.diag())), START_TIMEOUT_S)
        assert started and proc.poll() is None, f"node did not start:\n{running.log()[-3000:]}"
        # Before any CameraInfo: an image (with its pose) must be dropped with a warning.
        running.no_camera_info_warning = running.publish_until_logged(
            lambda: probe.publish_frame(info=False), "no valid CameraInfo received yet")
        probe.frame_index = 0
        yield running
    finally:
        probe.close()
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=10)
    assert proc.returncode == 0, f"SIGTERM exit status {proc.returncode}:\n{running.log()[-3000:]}"
    assert "Traceback" not in running.log(), running.log()[-3000:]


# ---------------------------------------------------------------------------------------------
# Bag replay end to end
# ---------------------------------------------------------------------------------------------


def test_replay_gives_stamped_accurate_depth_and_points(node: RunningNode, frames: list[Frame]) -> None:
    probe, got = node.probe, node.probe.got
    by_stamp = {f.stamp_ns: f for f in frames}
    n = {k: len(getattr(got, k)) for k in ("depth", "depth_info", "confidence", "points", "map_points")}
    published0 = probe.counter("depth_published")
    env = dict(os.environ)
    replay = subprocess.Popen([sys.executable, "-m", "zipmvs_ros.tools.replay", str(BAG), "--wait-subscribers", "1",
                               "--wait-timeout", "30"], cwd=REPO, env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True)
    try:
        assert probe.spin_until(lambda: replay.poll() is not None, 90.0), "replay did not finish"
    finally:
        if replay.poll() is None:
            replay.kill()
        out, err = replay.communicate(timeout=30)
    assert replay.returncode == 0, err
    assert "published 121 messages" in out
    probe.wait_idle()
    assert probe.spin_until(lambda: probe.counter("depth_published") - published0 == len(got.depth) - n["depth"]
                            and len(got.points) - n["points"] == len(got.depth) - n["depth"], 10.0)

    depth = [m for m in got.depth[n["depth"]:] if stamp_to_ns(m.header.stamp) in by_stamp]
    infos = {stamp_to_ns(m.header.stamp): m for m in got.depth_info[n["depth_info"]:]}
    confs = {stamp_to_ns(m.header.stamp): m for m in got.confidence[n["confidence"]:]}
    clouds = {stamp_to_ns(m.header.stamp): m for m in got.points[n["points"]:]}
    # Count: every output topic got one message per depth map, and the node's counter agrees.
    assert len(depth) >= 2, f"only {len(depth)} depth maps from 30 frames; diagnostics {probe.diag()}"
    assert len(depth) == probe.counter("depth_published") - published0
    stamps = [stamp_to_ns(m.header.stamp) for m in depth]
    assert len(set(stamps)) == len(stamps) and set(stamps) == set(infos) == set(confs) == set(clouds)
    assert stamps == sorted(stamps)
    # use_sim_time: the node's clock (diagnostics stamps) follows the bag's /clock.
    last_diag = stamp_to_ns(got.diagnostics[-1].header.stamp)
    assert frames[0].stamp_ns <= last_diag <= frames[-1].stamp_ns + 10**9

    errors = []
    for msg in depth:
        stamp = stamp_to_ns(msg.header.stamp)
        frame = by_stamp[stamp]
        assert msg.header.frame_id == "camera_optical_frame" and msg.encoding == "32FC1"
        assert (msg.height, msg.width) == INFER_HW and msg.step == 4 * INFER_HW[1]
        d = image_to_depth(msg)
        info = infos[stamp]
        assert info.header.frame_id == "camera_optical_frame" and (info.height, info.width) == INFER_HW
        K = scale_intrinsics(frame.K, frame.hw, INFER_HW)
        np.testing.assert_allclose(np.reshape(info.k, (3, 3)), K, rtol=1e-9)
        conf_msg = confs[stamp]
        assert conf_msg.encoding == "32FC1" and conf_msg.header.frame_id == "camera_optical_frame"
        conf = image_to_array(conf_msg)
        assert conf.shape == INFER_HW and 0.0 <= conf.min() and conf.max() <= 1.0
        # Accuracy against the bag's GT at the same stamp (nearest-resized, valid pixels only).
        import cv2

        gt = cv2.resize(frame.depth_gt, (INFER_HW[1], INFER_HW[0]), interpolation=cv2.INTER_NEAREST)
        valid = np.isfinite(gt) & (gt > 0) & np.isfinite(d)
        assert valid.sum() > 500
        errors.append(np.abs(d[valid] - gt[valid]) / gt[valid])
        # Points: the confident pixels lifted with the bag pose, in the world frame, PCL layout.
        cloud = clouds[stamp]
        assert cloud.header.frame_id == "world" and cloud.height == 1 and cloud.is_dense
        assert [(f.name, f.offset, f.datatype, f.count) for f in cloud.fields] == [
            ("x", 0, PointField.FLOAT32, 1), ("y", 4, PointField.FLOAT32, 1), ("z", 8, PointField.FLOAT32, 1),
            ("rgb", 12, PointField.FLOAT32, 1)]
        assert cloud.point_step == 16 and cloud.row_step == 16 * cloud.width
        keep = np.isfinite(d) & (conf > 0.5)
        xyz, rgb = pointcloud2_to_xyz_rgb(cloud)
        assert xyz.shape[0] == int(keep.sum()) > 0 and rgb is not None
        cam_T_world = invert_pose(frame.world_T_cam)
        z_cam = (xyz.astype(np.float64) @ cam_T_world[:3, :3].T + cam_T_world[:3, 3])[:, 2]
        np.testing.assert_allclose(z_cam, d[keep], rtol=1e-4)
    median = float(np.median(np.concatenate(errors)))
    per_map = [float(np.median(e)) for e in errors]
    print(f"replay: {len(depth)} depth maps, median relative error {median:.3f}, per map {np.round(per_map, 3)}")
    assert median < MAX_MEDIAN_REL_ERROR, per_map
    # map_points: one fused cloud per depth map, bounded, in the world frame, on the scene's surfaces.
    maps = [m for m in got.map_points[n["map_points"]:] if stamp_to_ns(m.header.stamp) in by_stamp]
    assert len(maps) == len(depth) and all(m.header.frame_id == "world" for m in maps)
    assert all(m.width <= MAP_MAX_VOXELS and m.point_step == 16 for m in maps) and maps[-1].width > 0
    xyz, _ = pointcloud2_to_xyz_rgb(maps[-1])
    ref = by_stamp[stamp_to_ns(maps[-1].header.stamp)]
    cam_T_world = invert_pose(ref.world_T_cam)
    pts = xyz.astype(np.float64) @ cam_T_world[:3, :3].T + cam_T_world[:3, 3]
    uvw = pts @ ref.K.T
    u, v = np.rint(uvw[:, 0] / uvw[:, 2]).astype(int), np.rint(uvw[:, 1] / uvw[:, 2]).astype(int)
    inside = (pts[:, 2] > 0) & (u >= 0) & (u < ref.hw[1]) & (v >= 0) & (v < ref.hw[0])
    gt_z = ref.depth_gt[v[inside], u[inside]]
    ok = np.isfinite(gt_z)
    map_err = float(np.median(np.abs(pts[inside, 2][ok] - gt_z[ok]) / gt_z[ok]))
    print(f"map_points: {maps[-1].width} voxels, {int(ok.sum())} seen by the last keyframe, "
          f"median rel. error {map_err:.3f}")
    assert ok.sum() > 50 and map_err < MAX_MEDIAN_REL_ERROR


# ---------------------------------------------------------------------------------------------
# Bad input: each is dropped with a clear (throttled) warning, counted, and the node goes on
# ---------------------------------------------------------------------------------------------


def test_image_before_any_camera_info_is_dropped(node: RunningNode) -> None:
    assert "image dropped: no valid CameraInfo received yet on /camera/camera_info" in node.no_camera_info_warning
    assert node.probe.counter("dropped_no_camera_info") >= 1
    node.probe.feed_until_depth()


def test_unsupported_encoding_is_dropped_and_the_warning_throttled(node: RunningNode) -> None:
    probe = node.probe
    before = probe.counter("dropped_bad_encoding")
    start = node.mark()
    yuv = Image(height=256, width=320, encoding="yuv422", step=640)
    yuv.data = array.array("B", bytes(256 * 640))
    for _ in range(3):
        probe.publish_frame(image=yuv)
    probe.wait_counter("dropped_bad_encoding", before + 3)
    line = node.wait_log("'yuv422' is not supported", start)
    assert "use one of" in line and "WARN" in line
    # Three drops within the throttle interval: one warning.
    assert node.log(start).count("'yuv422' is not supported") == 1
    probe.feed_until_depth()


def test_image_size_not_matching_camera_info_is_dropped(node: RunningNode, frames: list[Frame]) -> None:
    probe = node.probe
    before = probe.counter("dropped_size_mismatch")
    small = rgb_to_image(np.zeros((128, 160, 3), np.uint8), "rgb8", 0, "camera_optical_frame")
    line = node.publish_until_logged(lambda: probe.publish_frame(image=small), "CameraInfo describes 256x320")
    assert "image is 128x160" in line
    probe.wait_counter("dropped_size_mismatch", before + 1)
    probe.feed_until_depth()


def test_malformed_image_is_dropped(node: RunningNode) -> None:
    probe = node.probe
    before = probe.counter("dropped_bad_image")
    short = Image(height=256, width=320, encoding="rgb8", step=960)
    short.data = array.array("B", bytes(100))
    line = node.publish_until_logged(lambda: probe.publish_frame(image=short), "image data has 100 bytes")
    assert "needs" in line
    probe.wait_counter("dropped_bad_image", before + 1)
    probe.feed_until_depth()


def test_camera_info_with_zero_K_is_rejected(node: RunningNode, frames: list[Frame]) -> None:
    probe = node.probe
    before = probe.counter("rejected_camera_info")
    line = node.publish_until_logged(lambda: probe.publish_info(frames[0], K=np.zeros((3, 3))),
                                     "K are all zeros")
    assert "CameraInfo dropped" in line and "calibrate it" in line
    probe.wait_counter("rejected_camera_info", before + 1)
    probe.feed_until_depth()


@pytest.mark.parametrize("case, needle", [
    ("nan_position", "NaN or Inf"),
    ("inf_orientation", "NaN or Inf"),
    ("non_unit_quaternion", "has norm 2.0"),
    ("zero_quaternion", "has norm 0.0"),
])
def test_bad_pose_is_rejected(node: RunningNode, case: str, needle: str) -> None:
    probe = node.probe
    before = probe.counter("rejected_pose")

    def publish_bad() -> None:
        msg = matrix_to_pose_stamped(np.eye(4), probe.next_stamp(), "world")
        if case == "nan_position":
            msg.pose.position.x = float("nan")
        elif case == "inf_orientation":
            msg.pose.orientation.z = float("inf")
        elif case == "non_unit_quaternion":
            msg.pose.orientation.w = 2.0
        else:
            msg.pose.orientation.w = 0.0
        probe.pub_pose.publish(msg)

    line = node.publish_until_logged(publish_bad, needle)
    assert "pose dropped: invalid pose message" in line
    probe.wait_counter("rejected_pose", before + 1)
    probe.feed_until_depth()


def test_image_without_pose_is_dropped_after_waiting(node: RunningNode) -> None:
    probe = node.probe
    before = probe.counter("dropped_no_pose")
    line = node.publish_until_logged(lambda: probe.publish_frame(pose=False), "no pose within 0.5 s")
    assert "dropped" in line
    probe.wait_counter("dropped_no_pose", before + 1)
    probe.feed_until_depth()


def test_stamps_going_backwards_restart_the_buffers(node: RunningNode) -> None:
    probe = node.probe
    probe.feed_until_depth()
    resets = probe.counter("time_resets")
    start = node.mark()
    before_jump = probe.stamp_ns
    probe.stamp_ns -= 20 * 10**9  # a looping bag: time jumps back 20 s and goes on from there
    for _ in range(3):  # sync.reset_after: a single older stamp is only dropped
        probe.publish_frame()
    probe.wait_counter("time_resets", resets + 1)
    line = node.wait_log("stamps went back to", start)
    assert "(looping bag or restarted source): cleared" in line and "keyframe(s)" in line
    depth = probe.feed_until_depth(max_frames=5)  # keyframes start again; depth follows
    assert stamp_to_ns(depth.header.stamp) < before_jump


def test_duplicate_frames_are_dropped(node: RunningNode) -> None:
    probe = node.probe
    probe.feed_until_depth()
    before = probe.counter("dropped_duplicate")
    stamp = probe.stamp_ns

    def publish_again() -> None:  # the very same frame with the same stamp
        probe.frame_index -= 1
        probe.publish_frame(stamp_ns=stamp)

    line = node.publish_until_logged(publish_again, "duplicate frame")
    assert f"stamp {stamp} ns was already received" in line
    probe.wait_counter("dropped_duplicate", before + 1)
    probe.feed_until_depth()


def test_truncated_bag_fails_the_replay_and_leaves_the_node_running(node: RunningNode, tmp_path: Path) -> None:
    bag = tmp_path / "truncated"
    shutil.copytree(BAG, bag)
    mcap = next(bag.glob("*.mcap"))
    mcap.write_bytes(mcap.read_bytes()[: mcap.stat().st_size // 2])
    proc = subprocess.run([sys.executable, "-m", "zipmvs_ros.tools.replay", str(bag)], cwd=REPO,
                          env=dict(os.environ), capture_output=True, text=True, timeout=60)
    assert proc.returncode == 1 and "truncated or corrupt" in proc.stderr and "Traceback" not in proc.stderr
    node.probe.feed_until_depth()


def test_diagnostics_report_latency_memory_and_device(node: RunningNode) -> None:
    node.probe.feed_until_depth()
    d = node.probe.diag()
    assert d["device"] == "cpu/fp32" and d["inference_hw"] == f"{INFER_HW[0]}x{INFER_HW[1]}"
    assert 0.0 < float(d["latency_median_s"]) <= float(d["latency_p90_s"]) < DEPTH_TIMEOUT_S
    assert float(d["rss_mb"]) > 50.0 and float(d["max_rss_mb"]) >= float(d["rss_mb"]) * 0.9
    assert float(d["max_memory_mb"]) == 2048.0
    for key in ("dropped_newest_wins", "dropped_no_pose", "dropped_duplicate", "inference_failed"):
        assert int(d[key]) >= 0
    assert int(d["inference_failed"]) == 0


def test_sigint_stops_a_second_node_cleanly(node: RunningNode, ros_env: dict[str, str], tmp_path: Path) -> None:
    """Ctrl-C (SIGINT) while spinning: exit status 0, no traceback (SIGTERM: the module fixture)."""
    name = "zipmvs_sigint"
    log_path = tmp_path / "sigint.log"
    with open(log_path, "wb") as log:
        proc = subprocess.Popen(node_command("-r", f"__node:={name}", "-p", "model.inference_hw:=[64,80]"),
                                cwd=REPO, env=ros_env, stdout=log, stderr=subprocess.STDOUT)
    try:
        def spinning() -> bool:
            return any(st.name.startswith(name) for m in node.probe.got.diagnostics[-20:] for st in m.status)
        assert node.probe.spin_until(lambda: proc.poll() is not None or spinning(), START_TIMEOUT_S), \
            log_path.read_text()[-3000:]
        assert proc.poll() is None, log_path.read_text()[-3000:]
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
    text = log_path.read_text()
    assert proc.returncode == 0 and "Traceback" not in text and "KeyboardInterrupt" not in text, text[-3000:]


# ---------------------------------------------------------------------------------------------
# Start-up refusal (own process, no ROS graph needed)
# ---------------------------------------------------------------------------------------------


def test_memory_budget_too_small_refuses_to_start(ros_env: dict[str, str]) -> None:
    proc = subprocess.run(node_command("-p", "model.max_memory_mb:=1.0", "-p", "model.inference_hw:=[0,0]"),
                          cwd=REPO, env=ros_env, capture_output=True, text=True, timeout=START_TIMEOUT_S)
    assert proc.returncode == 1, proc.stderr[-2000:]
    assert "cannot start" in proc.stderr and "max_memory_mb=1 is too small" in proc.stderr
    assert "Traceback" not in proc.stderr
