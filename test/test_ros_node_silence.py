"""Never silent: when inputs arrive and no depth comes out, the node says why, with numbers.

Pure part: :func:`silence_reasons` and :class:`SilenceMonitor`. Node part: one node process
(``diagnostics.silence_s`` 1 s, fixed range 40..60 m, nearer than the space bag's 75..183 m)
and a probe that provokes each reason in turn: no CameraInfo, no pose, no keyframe (no motion), no
usable sources (rotation only), a range nearer than the scene (reported as saturation at the
range bound or, with weights that find no match there, as collapsed confidence), inference
slower than input.
Each is checked in the node's log and in its /diagnostics counters.
"""
from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseStamped
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import CameraInfo, Image

from zipmvs_ros.core.frame import Frame
from zipmvs_ros.data.bags import read_frames
from zipmvs_ros.ros.camera_info import pinhole_camera_info
from zipmvs_ros.ros.images import rgb_to_image
from zipmvs_ros.ros.node_silence import SilenceFacts, SilenceMonitor, silence_reasons
from zipmvs_ros.ros.poses import matrix_to_pose_stamped
from ros_helpers import node_args, node_status, spin_until, start_node, stop_node

REPO = Path(__file__).resolve().parents[1]
NS = "/silence"
START_TIMEOUT_S = 120.0
WAIT_S = 20.0


def _facts(**kw: object) -> SilenceFacts:
    base = dict(image_topic="/cam/image", camera_info_topic="/cam/info", pose_topic="/cam/pose",
                pose_tolerance_s=0.5, max_wait_s=1.0, has_camera_info=True, images_waiting=0,
                translation_ratio=0.004, rotation_deg=0.2, scene_depth=12.0, min_translation_ratio=0.05,
                min_rotation_deg=5.0, min_sources=1, best_source_score=3e-6, min_score=1e-3,
                saturation="45% of confident pixels within 2 % of the far bound 20 m of 0.3..20 m",
                inference_median_s=0.8, worker_busy_s=0.0)
    base.update(kw)
    return SilenceFacts(**base)  # type: ignore[arg-type]


@pytest.mark.parametrize("delta, needle", [
    ({"poses": 5}, "no images on /cam/image"),
    ({"images": 5, "dropped_no_camera_info": 5}, "5 image(s) dropped: no valid CameraInfo on /cam/info"),
    ({"images": 5, "posed_frames": 5, "keyframes": 2, "keyframes_without_range": 2},
     "2 keyframe(s) had no trusted depth range"),
    ({"images": 5, "dropped_no_pose": 5, "poses": 0}, "5 image(s) had no pose within 0.5 s of their stamp on "
                                                      "/cam/pose (0 pose(s) received"),
    ({"images": 5, "posed_frames": 5}, "no keyframe admitted from 5 posed frame(s): motion below threshold, the "
                                       "camera moved 0.004 x the scene depth 12 m (needs > 0.05) and turned 0.2 deg"),
    ({"images": 5, "posed_frames": 5, "keyframes": 2, "keyframes_without_sources": 2},
     "2 keyframe(s) had fewer than 1 usable source view(s) (best view score 3e-06 at the scene depth 12 m, needs > 0.001"),
    ({"images": 5, "depth_saturated": 1}, "1 depth map(s) saturated at the range bounds (45% of confident"),
    ({"images": 5, "dropped_newest_wins": 3}, "inference is slower than input: 3 keyframe(s) dropped (newest wins), "
                                              "inference median 0.8 s"),
    ({"images": 5, "inference_failed": 2}, "2 inference(s) failed"),
])
def test_silence_reasons_name_the_cause_with_numbers(delta: dict, needle: str) -> None:
    text = "; ".join(silence_reasons(delta, _facts()))
    assert needle in text, text


def test_silence_reason_fallbacks() -> None:
    assert "inference running for 3.0 s" in silence_reasons({"images": 2, "keyframes": 2}, _facts(worker_busy_s=3.0))[0]
    text = silence_reasons({"images": 2, "poses": 0}, _facts(images_waiting=2))[0]
    assert "2 image(s) waiting up to 1 s for a pose on /cam/pose" in text
    text = silence_reasons({"images": 1, "keyframes_without_sources": 1}, _facts(best_source_score=float("nan")))[0]
    assert "no earlier keyframe to pair with" in text


def test_silence_monitor_windows() -> None:
    mon = SilenceMonitor(2.0)
    assert mon.check(0.0, {"images": 0}) is None  # the first check opens a window
    assert mon.check(1.0, {"images": 3}) is None  # not long enough yet
    assert mon.check(2.5, {"images": 6, "posed_frames": 6}) == {"images": 6, "posed_frames": 6}
    assert mon.silent_windows == 1
    assert mon.check(4.6, {"images": 6, "posed_frames": 6}) is None  # nothing arrived: nothing to explain
    assert mon.check(5.0, {"images": 9}, last_output_s=4.8) is None  # a depth map restarts the window
    assert mon.check(6.0, {"images": 12}) is None and mon.check(7.1, {"images": 12}) == {"images": 3}


# ------------------------------------------------------------------------------------------ node


class Probe:
    def __init__(self, ctx: rclpy.Context, frames: list[Frame]) -> None:
        self.node = rclpy.create_node("silence_probe", context=ctx)
        self.executor = SingleThreadedExecutor(context=ctx)
        self.executor.add_node(self.node)
        self.frames = frames
        qos = QoSProfile(depth=20, reliability=ReliabilityPolicy.RELIABLE)
        self.pub_image = self.node.create_publisher(Image, "/cam/image", qos)
        self.pub_info = self.node.create_publisher(CameraInfo, "/cam/info", qos)
        self.pub_pose = self.node.create_publisher(PoseStamped, "/cam/pose", qos)
        self.diags: list[DiagnosticArray] = []
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self.diags.append, QoSProfile(depth=50))
        self.stamp_ns = 1_800_000_000 * 10**9

    def spin_until(self, cond: Callable[[], bool], timeout_s: float) -> bool:
        return spin_until(self.executor, cond, timeout_s)

    def status(self) -> tuple[int, dict[str, str]]:
        level, _, values = node_status(self.diags)
        return level, values

    def counter(self, name: str) -> int:
        return int(self.status()[1].get(name, "0"))

    def publish(self, frame: Frame, T: np.ndarray | None = None, info: bool = True, pose: bool = True) -> None:
        self.stamp_ns += 100_000_000
        if info:
            self.pub_info.publish(pinhole_camera_info(frame.K, frame.hw, self.stamp_ns, frame.frame_id))
        if pose:
            self.pub_pose.publish(matrix_to_pose_stamped(frame.world_T_cam if T is None else T, self.stamp_ns, "world"))
        self.pub_image.publish(rgb_to_image(frame.image, "rgb8", self.stamp_ns, frame.frame_id))


@pytest.fixture(scope="module")
def silence_node(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Probe, Path]]:
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    log_path = tmp_path_factory.mktemp("silence") / "node.log"
    args = node_args(NS, "/cam/image", "/cam/info", "/cam/pose",
                     "model.inference_hw:=[64,80]", "model.plan_image_hw:=[256,320]",
                     "diagnostics.silence_s:=1.0", "diagnostics.period_s:=0.2", "log_throttle_s:=0.3",
                     "sync.max_wait_s:=0.3", "input_qos.reliability:=reliable",
                     "depth.mode:=fixed", "depth.min:=40.0", "depth.max:=60.0",
                     # The saturation / collapse case below was built on the angle score's sources; with
                     # the buffer's (the default) the shipped weights answer this wrong fixed range with
                     # maps that neither pile up at 60 m nor lose their confidence (highest 0.496): a known
                     # gap of fixed mode, which has no triangulated median to check the map against
                     # (docs/node.md).
                     "views.selection:=score")
    proc = start_node(args, log_path)
    probe = Probe(ctx, read_frames(REPO / "bags" / "space_flyaround"))
    try:
        ok = probe.spin_until(lambda: proc.poll() is not None or (
            probe.pub_image.get_subscription_count() > 0 and probe.pub_pose.get_subscription_count() > 0
            and bool(probe.status()[1])), START_TIMEOUT_S)
        assert ok and proc.poll() is None, log_path.read_text()[-3000:]
        yield probe, log_path
    finally:
        probe.executor.shutdown()
        probe.node.destroy_node()
        rclpy.try_shutdown(context=ctx)
        status = stop_node(proc)
    assert status == 0, log_path.read_text()[-3000:]


def _provoke(probe: Probe, log_path: Path, publish: Callable[[], None], needle: str,
             timeout_s: float = WAIT_S, needles: tuple[str, ...] = ()) -> str:
    """Publish at 10 Hz until ``needle`` (or one of ``needles``) appears in a new log line;
    return that line."""
    start = len(log_path.read_text(errors="replace"))
    deadline = time.monotonic() + timeout_s
    wanted = (needle, *needles)
    while time.monotonic() < deadline:
        publish()
        probe.spin_until(lambda: False, 0.1)
        new = log_path.read_text(errors="replace")[start:]
        for want in wanted:
            if want in new:
                return next(line for line in new.splitlines() if want in line)
    raise AssertionError(f"{needle!r} never logged:\n{log_path.read_text(errors='replace')[start:][-3000:]}")


def test_each_silence_reason_is_logged_and_counted(silence_node: tuple[Probe, Path]) -> None:
    probe, log_path = silence_node
    frames = probe.frames
    silent = "no depth published for 1 s while inputs arrive"

    line = _provoke(probe, log_path, lambda: probe.publish(frames[0], info=False), "no valid CameraInfo on /cam/info")
    assert silent in line and "image(s) dropped" in line
    assert probe.spin_until(lambda: "no valid CameraInfo" in probe.status()[1].get("silence_reason", ""), 2.0)
    level, diag = probe.status()  # the reason stays on /diagnostics until depth flows again
    assert level == int.from_bytes(DiagnosticStatus.WARN, "little")
    assert int(diag["dropped_no_camera_info"]) > 0 and int(diag["silent_windows"]) >= 1

    line = _provoke(probe, log_path, lambda: probe.publish(frames[0], pose=False), "had no pose within 0.5 s")
    assert silent in line and "on /cam/pose" in line and probe.counter("dropped_no_pose") > 0

    line = _provoke(probe, log_path, lambda: probe.publish(frames[0]), "no keyframe admitted from")
    assert "motion below threshold, the camera moved 0 x the scene depth" in line and "turned 0 deg" in line

    turn = {"k": 0}

    def rotate_in_place() -> None:  # 10 deg about the optical axis per frame: keyframes, but no baseline
        turn["k"] += 1
        a = np.deg2rad(10.0 * turn["k"])
        T = frames[0].world_T_cam.copy()
        T[:3, :3] = T[:3, :3] @ np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
        probe.publish(frames[0], T)

    line = _provoke(probe, log_path, rotate_in_place, "usable source view(s)")
    assert "fewer than 1 usable source view(s) (best view score" in line
    assert probe.counter("keyframes_without_sources") > 0

    index = {"i": 0}

    def move_on() -> None:  # every 3rd bag frame: keyframes with sources, the whole scene lies beyond 60 m
        index["i"] += 3  # forward, then back: wrapping around would be a pose jump (a restart)
        k = index["i"] % (2 * len(frames) - 2)
        probe.publish(frames[k if k < len(frames) else 2 * len(frames) - 2 - k])

    # A range nearer than the whole scene is reported as saturation at the far bound, or, when the
    # network finds no match in the range at all and its confidence collapses (the shipped
    # weights on this bag, whose sky dominates the valid pixels), as a confidence collapse. Which
    # of the two depends on the weights; the saturation test itself is in test_core_depth_range.
    line = _provoke(probe, log_path, move_on, "depth saturated:", needles=("confidence collapsed:",))
    if "depth saturated:" in line:
        assert "within 2 % of the far bound 60 m of 40..60 m" in line
        assert "raise depth.max or use depth.mode auto" in line
        assert probe.spin_until(lambda: probe.counter("depth_saturated") > 0, 5.0)
    else:
        assert "(range 40..60 m)" in line
        assert probe.spin_until(lambda: probe.counter("confidence_collapsed") > 0, 5.0)

    def burst() -> None:  # keyframes far faster than one inference
        for _ in range(6):
            move_on()
            time.sleep(0.02)

    line = _provoke(probe, log_path, burst, "is slower than keyframes arrive")
    assert "dropped so far" in line and "newest wins" in line
    assert probe.spin_until(lambda: probe.counter("dropped_newest_wins") > 0, 5.0)

    # No reason outlives its cause: good frames at 10 Hz, and the reason is gone within 5 s.
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline and probe.status()[1].get("silence_reason") != "none":
        move_on()
        probe.spin_until(lambda: False, 0.1)
    assert probe.status()[1].get("silence_reason") == "none", probe.status()[1].get("silence_reason")
