"""zipmvs_node against what real robots send: pose jumps, lying headers, dead inputs, a reset on demand.

One node process (module fixture, depth.mode auto, the shipped parameters otherwise) and a probe
in this process that plays bags/ground_robot's frames forward and back (a continuous trajectory,
stamps 0.2 s apart as recorded) and then one fault at a time. After each fault the probe plays good
frames again and depth must come out within RECOVER_S (5 s of good input, the issue's target).
Every wait is bounded; the node's log and /diagnostics are the evidence.
"""
from __future__ import annotations

import re
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Odometry
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import CameraInfo, Image
from std_srvs.srv import Trigger

from zipmvs_ros.core.frame import Frame
from zipmvs_ros.data.bags import read_frames
from zipmvs_ros.ros.camera_info import pinhole_camera_info
from zipmvs_ros.ros.conversions import ns_to_stamp
from zipmvs_ros.ros.images import rgb_to_image
from zipmvs_ros.ros.poses import matrix_to_pose_stamped
from ros_helpers import node_args, node_status, spin_until, start_node, stop_node

REPO = Path(__file__).resolve().parents[1]
NS = "/faults"
START_TIMEOUT_S = 120.0
RECOVER_S = 5.0     # depth again within this much good input after a fault
FIRST_DEPTH_S = 60.0  # the first inference also builds the network's caches
DEPTH_MAX = 1000.0
STEP_NS = 200_000_000
STALE_S = 1.5
NODE_ARGS = node_args(
    NS, "/fcam/image", "/fcam/info", "/fcam/pose",
    "model.inference_hw:=[64,80]", "model.plan_image_hw:=[256,320]",
    "diagnostics.silence_s:=1.0", "diagnostics.period_s:=0.2", "log_throttle_s:=0.3",
    "sync.max_wait_s:=0.3", "input_qos.reliability:=reliable", f"depth.max:={DEPTH_MAX}",
    f"diagnostics.stale_s:={STALE_S}",
    "use_sim_time:=true",  # the probe drives /clock (only the clock-jump test publishes it)
)


def offset(T: np.ndarray, xyz: tuple[float, float, float]) -> np.ndarray:
    """The pose moved by ``xyz`` in the world frame (a relocalised trajectory)."""
    out = T.copy()
    out[:3, 3] += np.asarray(xyz, dtype=np.float64)
    return out


class FaultProbe:
    """Plays the ground bag's frames (0..19, 18..1, 0.. so the motion never jumps) with fresh stamps."""

    def __init__(self, ctx: rclpy.Context, frames: list[Frame]) -> None:
        self.node = rclpy.create_node("fault_probe", context=ctx)
        self.executor = SingleThreadedExecutor(context=ctx)
        self.executor.add_node(self.node)
        self.frames = frames
        self.order = list(range(len(frames))) + list(range(len(frames) - 2, 0, -1))
        qos = QoSProfile(depth=20, reliability=ReliabilityPolicy.RELIABLE)
        self.pub_image = self.node.create_publisher(Image, "/fcam/image", qos)
        self.pub_info = self.node.create_publisher(CameraInfo, "/fcam/info", qos)
        self.pub_pose = self.node.create_publisher(PoseStamped, "/fcam/pose", qos)
        self.pub_clock = self.node.create_publisher(Clock, "/clock", 10)
        self.depth: list[Image] = []
        self.diags: list[DiagnosticArray] = []
        self.node.create_subscription(Image, f"{NS}/depth", self.depth.append, qos)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self.diags.append, QoSProfile(depth=50))
        self.reset_client = self.node.create_client(Trigger, f"{NS}/zipmvs_node/reset")
        self.stamp_ns = 1_800_000_000 * 10**9
        self.k = 0
        self.transform: Callable[[np.ndarray], np.ndarray] = lambda T: T

    def spin_until(self, cond: Callable[[], bool], timeout_s: float) -> bool:
        return spin_until(self.executor, cond, timeout_s)

    def status(self) -> tuple[int, str, dict[str, str]]:
        return node_status(self.diags)

    def counter(self, name: str) -> int:
        return int(self.status()[2].get(name, "0"))

    def frame(self) -> Frame:
        return self.frames[self.order[self.k % len(self.order)]]

    def publish(self, *, image: Image | None = None, pose: np.ndarray | None = None,
                stamp_ns: int | None = None, info: CameraInfo | None = None) -> int:
        """CameraInfo, pose and image of the next frame (or the ones given); its stamp."""
        f = self.frame()
        self.k += 1
        if stamp_ns is None:
            self.stamp_ns += STEP_NS
            stamp_ns = self.stamp_ns
        self.pub_info.publish(info or pinhole_camera_info(f.K, f.hw, stamp_ns, f.frame_id))
        T = self.transform(f.world_T_cam) if pose is None else pose
        self.pub_pose.publish(matrix_to_pose_stamped(T, stamp_ns, "world"))
        self.pub_image.publish(image or rgb_to_image(f.image, "rgb8", stamp_ns, f.frame_id))
        return stamp_ns

    def play_until(self, cond: Callable[[], bool], timeout_s: float, hz: float = 10.0) -> float:
        """Publish good frames at ``hz`` until ``cond()``; the seconds it took (inf when it never held)."""
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout_s:
            self.publish()
            if self.spin_until(cond, 1.0 / hz):
                return time.monotonic() - t0
        return float("inf")

    def seconds_to_depth(self, timeout_s: float = RECOVER_S) -> float:
        n = len(self.depth)
        return self.play_until(lambda: len(self.depth) > n, timeout_s)


@pytest.fixture(scope="module")
def faults_node(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[FaultProbe, Path]]:
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    log_path = tmp_path_factory.mktemp("faults") / "node.log"
    proc = start_node(NODE_ARGS, log_path)
    probe = FaultProbe(ctx, read_frames(REPO / "bags" / "ground_robot"))
    try:
        ok = probe.spin_until(lambda: proc.poll() is not None or (
            probe.pub_image.get_subscription_count() > 0 and probe.pub_pose.get_subscription_count() > 0
            and bool(probe.status()[2])), START_TIMEOUT_S)
        assert ok and proc.poll() is None, log_path.read_text()[-3000:]
        assert probe.seconds_to_depth(FIRST_DEPTH_S) < FIRST_DEPTH_S, log_path.read_text()[-3000:]
        yield probe, log_path
    finally:
        probe.executor.shutdown()
        probe.node.destroy_node()
        rclpy.try_shutdown(context=ctx)
        status = stop_node(proc)
    log = log_path.read_text(errors="replace")
    assert status == 0 and "Traceback" not in log, log[-3000:]


def _log(log_path: Path, start: int = 0) -> str:
    return log_path.read_text(errors="replace")[start:]


def test_pose_jump_restarts_keyframes_and_depth_comes_back(faults_node: tuple[FaultProbe, Path]) -> None:
    probe, log_path = faults_node
    assert probe.seconds_to_depth() < RECOVER_S
    jumps = probe.counter("pose_jumps")
    start = len(_log(log_path))
    # SLAM relocalises: the whole trajectory moves by (100, 30, 0) m and stays there.
    probe.transform = lambda T: offset(T, (100.0, 30.0, 0.0))
    took = probe.seconds_to_depth()
    assert took < RECOVER_S, _log(log_path, start)[-3000:]
    assert probe.spin_until(lambda: probe.counter("pose_jumps") == jumps + 1, 2.0), probe.status()
    lines = [ln for ln in _log(log_path, start).splitlines() if "pose jump at" in ln]
    assert len(lines) == 1, lines  # said once
    assert re.search(r"moved 10[45]\.\d m", lines[0]) and "pose_jump.max_speed_mps=200" in lines[0]
    assert "cleared" in lines[0] and "keyframe(s)" in lines[0] and "scene depth" in lines[0]
    assert float(probe.status()[2]["scene_depth_m"]) <= DEPTH_MAX
    # ... and back again: a second jump, a second restart, depth again.
    probe.transform = lambda T: T
    assert probe.seconds_to_depth() < RECOVER_S, _log(log_path, start)[-3000:]
    assert probe.spin_until(lambda: probe.counter("pose_jumps") == jumps + 2, 2.0), probe.status()


def test_reset_service_clears_the_state_and_depth_comes_back(faults_node: tuple[FaultProbe, Path]) -> None:
    probe, log_path = faults_node
    assert probe.seconds_to_depth() < RECOVER_S
    assert probe.reset_client.wait_for_service(timeout_sec=10.0)
    future = probe.reset_client.call_async(Trigger.Request())
    assert probe.spin_until(future.done, 10.0)
    response = future.result()
    assert response.success and "keyframe(s)" in response.message and "pose history" in response.message
    assert probe.spin_until(lambda: probe.counter("manual_resets") >= 1, 2.0)
    assert "reset requested on /faults/zipmvs_node/reset" in _log(log_path)
    assert probe.seconds_to_depth() < RECOVER_S


def test_far_scene_depth_is_clamped_and_cannot_gate_keyframes(faults_node: tuple[FaultProbe, Path]) -> None:
    """A trajectory at 1000x scale, 1 s between stamps (72 m/s: no jump): the scene triangulates at
    about 3 km, which must be clamped to depth.max. Then the true scale continues from there (no jump
    either): at a scene depth of 1000 m the camera seems not to move, so no keyframe is admitted;
    that estimate must be dropped after one silent window and depth come back."""
    probe, log_path = faults_node
    probe.reset_client.wait_for_service(timeout_sec=10.0)
    probe.spin_until(probe.reset_client.call_async(Trigger.Request()).done, 10.0)
    resets = probe.counter("scene_depth_resets")
    probe.transform = lambda T: offset(T, tuple(999.0 * T[:3, 3]))
    deadline = time.monotonic() + 20.0
    while time.monotonic() < deadline and float(probe.status()[2].get("scene_depth_m", "0")) < 900.0:
        probe.stamp_ns += 1_000_000_000 - STEP_NS  # 1 s between stamps
        probe.publish()
        probe.spin_until(lambda: False, 0.1)
    scene = float(probe.status()[2]["scene_depth_m"])
    assert 900.0 <= scene <= DEPTH_MAX, (scene, _log(log_path)[-2000:])
    anchor = probe.transform(probe.frames[probe.order[(probe.k - 1) % len(probe.order)]].world_T_cam)[:3, 3]
    here = probe.frame().world_T_cam[:3, 3]
    probe.transform = lambda T: offset(T, tuple(anchor - here))
    # One silent window (1 s, plus the map of the last scaled keyframe) to notice, then depth.
    took = probe.play_until(lambda: probe.counter("scene_depth_resets") > resets, RECOVER_S)
    assert took < RECOVER_S, _log(log_path)[-3000:]
    assert "no keyframe for 1 s at the estimated scene depth 1000 m: estimate dropped" in _log(log_path)
    assert probe.seconds_to_depth() < RECOVER_S, _log(log_path)[-3000:]
    probe.transform = lambda T: T


def test_stray_old_stamp_is_dropped_and_only_a_sustained_jump_back_resets(faults_node: tuple[FaultProbe, Path]
                                                                          ) -> None:
    probe, log_path = faults_node
    assert probe.seconds_to_depth() < RECOVER_S
    resets, dropped, n0, start = (probe.counter("time_resets"), probe.counter("dropped_out_of_order"),
                                  len(probe.depth), len(_log(log_path)))
    for i in range(30):  # 3 s of frames; every 3rd one's pose and image are stamped 0 (an unset header)
        probe.publish(stamp_ns=0 if i % 3 == 1 else None)
        probe.spin_until(lambda: False, 0.1)
    assert probe.spin_until(lambda: probe.counter("dropped_out_of_order") >= dropped + 20, 3.0), probe.status()
    assert probe.counter("time_resets") == resets
    assert len(probe.depth) > n0, _log(log_path, start)[-3000:]  # depth went on meanwhile
    log = _log(log_path, start)
    assert "image dropped: stamp 0 ns is older than the newest" in log and "pose dropped: stamp 0 ns" in log
    assert "3 older stamps in a row, going forward, restart the buffers" in log
    # A looping bag: time goes back 20 s and on from there: one restart, then depth again.
    probe.stamp_ns -= 20 * 10**9
    took = probe.play_until(lambda: probe.counter("time_resets") > resets, RECOVER_S)
    assert probe.seconds_to_depth(RECOVER_S - took) < RECOVER_S - took, _log(log_path, start)[-3000:]
    assert probe.counter("time_resets") == resets + 1, probe.status()
    assert "stamps went back to" in _log(log_path, start)


def test_clock_jumping_back_restarts_the_buffers(faults_node: tuple[FaultProbe, Path]) -> None:
    probe, log_path = faults_node
    assert probe.seconds_to_depth() < RECOVER_S
    resets, start = probe.counter("time_resets"), len(_log(log_path))
    for t_ns in (probe.stamp_ns, probe.stamp_ns + 10**8, probe.stamp_ns - 30 * 10**9):
        probe.pub_clock.publish(Clock(clock=ns_to_stamp(t_ns)))
        probe.spin_until(lambda: False, 0.2)
    assert probe.spin_until(lambda: probe.counter("time_resets") == resets + 1, 3.0), _log(log_path, start)
    assert "the clock jumped back by 30.1 s" in _log(log_path, start)
    assert probe.seconds_to_depth() < RECOVER_S


def _level(value: bytes) -> int:
    return int.from_bytes(value, "little")


def test_diagnostics_warn_when_inputs_go_stale_and_are_ok_only_while_depth_flows(
        faults_node: tuple[FaultProbe, Path]) -> None:
    probe, log_path = faults_node
    assert probe.seconds_to_depth() < RECOVER_S
    ok = _level(DiagnosticStatus.OK)
    assert probe.spin_until(lambda: probe.status()[0] == ok, 2.0), probe.status()[:2]
    assert probe.status()[1].startswith("depth flowing:")
    start = len(_log(log_path))
    # Every input stops: the diagnostics timer (not an arriving message) must notice.
    assert probe.spin_until(lambda: "stale: no images on /fcam/image for" in probe.status()[1],
                            STALE_S + 2.0), probe.status()[:2]
    level, message, _ = probe.status()
    assert level == _level(DiagnosticStatus.WARN) and "no poses on /fcam/pose" in message
    assert "no camera_infos on /fcam/info" in message
    log = _log(log_path, start)
    assert log.count("input stale: no images on /fcam/image") == 1, log
    # Inputs again: depth, then OK once more, and the log says so.
    assert probe.play_until(lambda: probe.status()[0] == ok, RECOVER_S + 2.0) < RECOVER_S + 2.0, probe.status()[:2]
    assert "input flowing again: images on /fcam/image" in _log(log_path, start)


def test_lying_sizes_cost_no_memory_and_depth_comes_back(faults_node: tuple[FaultProbe, Path]) -> None:
    probe, log_path = faults_node
    assert probe.seconds_to_depth() < RECOVER_S
    values = probe.status()[2]
    rss0, peak0 = float(values["rss_mb"]), float(values["max_rss_mb"])
    too_large, rejected, mismatch = (probe.counter("dropped_too_large"), probe.counter("rejected_camera_info"),
                                     probe.counter("dropped_size_mismatch"))
    start = len(_log(log_path))
    f = probe.frame()
    # A CameraInfo claiming 20000 x 20000 with distortion (undistortion maps: 3.2 GB), ...
    huge = pinhole_camera_info(f.K * [[62.5], [78.125], [1.0]], (20000, 20000), probe.stamp_ns, f.frame_id)
    huge.d = [0.1, -0.05, 0.0, 0.0, 0.0]
    probe.publish(info=huge)
    # ... one claiming 4000 x 5000 (20 MP, under input.max_pixels: maps of 160 MB if built) ...
    big = pinhole_camera_info(f.K * [[15.625], [15.625], [1.0]], (4000, 5000), probe.stamp_ns, f.frame_id)
    big.d = [0.1, -0.05, 0.0, 0.0, 0.0]
    probe.pub_info.publish(big)  # first on its own: the image below must meet it, whatever the topic order
    probe.spin_until(lambda: False, 0.3)
    probe.publish(info=big)
    # ... and an Image header claiming 20000 x 20000 over 12 bytes of data.
    probe.publish(image=Image(height=20000, width=20000, encoding="rgb8", step=60000, data=bytes(12)))
    assert probe.spin_until(lambda: probe.counter("dropped_too_large") > too_large
                            and probe.counter("rejected_camera_info") > rejected
                            and probe.counter("dropped_size_mismatch") > mismatch, 3.0), probe.status()
    log = _log(log_path, start)
    assert "CameraInfo dropped: it describes 20000x20000 images = 400 MP > input.max_pixels=25000000" in log
    assert "image is 256x320 (HxW) but CameraInfo describes 4000x5000" in log
    assert "image dropped: it is 20000x20000 = 400 MP > input.max_pixels=25000000" in log
    assert probe.seconds_to_depth() < RECOVER_S
    values = probe.status()[2]
    assert float(values["max_rss_mb"]) <= max(peak0, 1.5 * rss0), (rss0, peak0, values["max_rss_mb"])
    assert float(values["rss_mb"]) - rss0 < 100.0, (rss0, values["rss_mb"])


def test_a_second_pose_at_one_stamp_with_another_value_is_dropped(faults_node: tuple[FaultProbe, Path]) -> None:
    probe, log_path = faults_node
    assert probe.seconds_to_depth() < RECOVER_S
    rejected, start = probe.counter("rejected_pose"), len(_log(log_path))
    stamp = probe.publish()
    probe.spin_until(lambda: False, 0.2)
    moved = offset(probe.frames[probe.order[(probe.k - 1) % len(probe.order)]].world_T_cam, (0.5, 0.0, 0.0))
    probe.pub_pose.publish(matrix_to_pose_stamped(moved, stamp, "world"))
    assert probe.spin_until(lambda: probe.counter("rejected_pose") == rejected + 1, 3.0), probe.status()
    assert (f"pose dropped: a second pose at stamp {stamp} ns differs from the first by 0.5 m and 0 deg; the "
            "first is kept (two sources publishing on /fcam/pose?)") in _log(log_path, start)
    assert probe.seconds_to_depth() < RECOVER_S


def test_camera_info_with_implausible_distortion_is_rejected(faults_node: tuple[FaultProbe, Path]) -> None:
    probe, log_path = faults_node
    rejected, start = probe.counter("rejected_camera_info"), len(_log(log_path))
    f = probe.frame()
    bad = pinhole_camera_info(f.K, f.hw, probe.stamp_ns, f.frame_id)
    bad.d = [1e6, 0.0, 0.0, 0.0, 0.0]
    probe.publish(info=bad)
    assert probe.spin_until(lambda: probe.counter("rejected_camera_info") > rejected, 3.0), probe.status()
    assert "CameraInfo dropped: plumb_bob distortion D=[1000000.0, 0.0, 0.0, 0.0, 0.0] sends 100% of the " \
           "undistorted image outside the 320x256 sensor" in _log(log_path, start)
    assert probe.seconds_to_depth() < RECOVER_S


def test_a_pose_topic_of_another_type_is_named_in_the_silence_reason(faults_node: tuple[FaultProbe, Path]) -> None:
    probe, log_path = faults_node
    start = len(_log(log_path))
    ctx = rclpy.Context()  # another participant: one may not hold two types on one topic
    rclpy.init(context=ctx)
    source = rclpy.create_node("odometry_source", context=ctx)
    odom = source.create_publisher(Odometry, "/fcam/pose", 10)
    try:
        def image_without_pose() -> None:  # the pose source publishes Odometry: nothing reaches the node
            f = probe.frame()
            probe.k += 1
            probe.stamp_ns += STEP_NS
            probe.pub_info.publish(pinhole_camera_info(f.K, f.hw, probe.stamp_ns, f.frame_id))
            probe.pub_image.publish(rgb_to_image(f.image, "rgb8", probe.stamp_ns, f.frame_id))
            odom.publish(Odometry())

        needle = ("/fcam/pose has publishers of type nav_msgs/msg/Odometry, which the node does not read (it "
                  "subscribes geometry_msgs/msg/PoseStamped; set pose_type to match)")
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline and needle not in _log(log_path, start):
            image_without_pose()
            probe.spin_until(lambda: False, 0.1)
        assert needle in _log(log_path, start), _log(log_path, start)[-3000:]
        assert needle in probe.status()[2]["silence_reason"] or probe.spin_until(
            lambda: needle in probe.status()[1], 2.0)
    finally:
        source.destroy_node()
        rclpy.try_shutdown(context=ctx)
    assert probe.seconds_to_depth() < RECOVER_S
