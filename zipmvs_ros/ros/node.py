"""``zipmvs_node``: posed images in, ZipMVS depth, confidence and point clouds out.

Data flow (see docs/node.md)::

    image ─┐                       ┌─► KeyframeBuffer.add ─► select_sources ─► InferenceWorker.submit
    camera_info ─► undistort ─► FrameSync (pose at image stamp)          (newest wins, drops counted)
    pose ──┘                                                                        │ worker thread
                                                 DepthEstimator.estimate ◄──────────┘
                                                      │
                 depth, depth/camera_info, confidence, points, map_points (optional), /diagnostics

Callbacks convert messages, associate them and admit keyframes; the network runs on the worker
thread. Bad input is dropped with a throttled warning and counted (see /diagnostics); nothing is
raised out of a callback. When inputs arrive but no depth comes out for ``diagnostics.silence_s``
the node says why, with numbers (:mod:`zipmvs_ros.ros.node_silence`). Outputs carry the reference
image's stamp and optical frame; points are in the pose's world frame.

The depth range of each inference is triangulated from features of the keyframe and its sources
(``depth.mode: auto``, :mod:`zipmvs_ros.core.range_from_features`), so no range needs to be known.

:class:`ZipMVSNode` is the plain node (starts working in its constructor);
:class:`zipmvs_ros.ros.node_lifecycle.ZipMVSLifecycleNode` is the managed variant. Both share
:class:`ZipMVSBase`: ``_configure`` (weights, memory plan, publishers), ``_activate``
(subscriptions, timers, worker), ``_deactivate`` and ``_cleanup`` undo them.
"""
from __future__ import annotations

import logging
import os
import sys
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import SetParametersResult
from rclpy.clock import Clock, ClockType, JumpThreshold, TimeJump
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2
from std_srvs.srv import Trigger

from zipmvs_ros.core.depth_range import DepthRangeEstimator, MapCheck
from zipmvs_ros.core.image_codec import DecodeError, ImageTooLargeError, decode_rgb
from zipmvs_ros.core.range_from_features import FeatureCache, FeatureRange
from zipmvs_ros.errors import ConfigError, InputError, ZipMVSError
from zipmvs_ros.core.frame import Frame
from zipmvs_ros.core.frame_sync import FrameSync, ImageEvent
from zipmvs_ros.core.fusion import DepthView, fuse_view
from zipmvs_ros.core.heap import retain_freed_memory
from zipmvs_ros.core.keyframes import (KeyframeBuffer, KeyframeLookahead, KeyframePacer, Reason, baseline_score,
                                       view_score)
from zipmvs_ros.core.pose_jumps import PoseJumpDetector
from zipmvs_ros.core.poses import AddResult, camera_pose, rotation_angle_deg
from zipmvs_ros.core.rectify import CameraModel, UndistorterCache
from zipmvs_ros.core.stamp_guard import BackwardStampGuard, StampVerdict
from zipmvs_ros.core.voxel_map import VoxelMap
from zipmvs_ros.ros.camera_info import camera_info_to_model, pinhole_camera_info
from zipmvs_ros.ros.conversions import stamp_to_ns
from zipmvs_ros.ros.health import HealthFacts, assess, stale_inputs
from zipmvs_ros.ros.images import UnsupportedEncodingError, array_to_image, depth_to_image, image_to_rgb
from zipmvs_ros.ros.node_outputs import LatencyWindow, depth_points, diagnostics_message, process_rss_mb
from zipmvs_ros.ros.node_silence import SilenceFacts, SilenceMonitor, silence_reasons
from zipmvs_ros.ros.node_worker import InferenceWorker, WorkerStats
from zipmvs_ros.ros.params import DYNAMIC, NodeConfig, declare_node_parameters, validate_changes
from zipmvs_ros.ros.pointcloud import points_to_pointcloud2
from zipmvs_ros.ros.poses import pose_msg_to_matrix

if TYPE_CHECKING:  # the pipeline imports torch: loaded only when the node starts
    from zipmvs_ros.core.pipeline import DepthEstimator, DepthResult

NODE_NAME = "zipmvs_node"
POSE_CLASSES = {"PoseStamped": PoseStamped, "PoseWithCovarianceStamped": PoseWithCovarianceStamped,
                "Odometry": Odometry}
HOUSEKEEPING_S = 0.1
LOG = logging.getLogger(__name__)


@dataclass
class ImageItem:
    """An undistorted image waiting for its pose."""

    rgb: np.ndarray  # (H, W, 3) uint8
    K: np.ndarray  # (3, 3) at (H, W)
    frame_id: str


@dataclass
class Job:
    """One keyframe to run the network on."""

    ref: Frame
    sources: list[Frame]
    world_frame: str
    arrival_s: float  # monotonic time the reference image arrived
    features: FeatureRange | None = None  # depth range triangulated for this keyframe
    generation: int = 0  # the node's restart count when it was made (older jobs update no estimate)


class Counters:
    """Named event counters (one instance per writer thread, so no lock is needed)."""

    def __init__(self, names: tuple[str, ...]) -> None:
        self.values = dict.fromkeys(names, 0)

    def inc(self, name: str, n: int = 1) -> None:
        self.values[name] += n


INPUT_COUNTERS = (
    "images", "poses", "camera_infos", "keyframes", "dropped_no_camera_info", "dropped_bad_encoding",
    "dropped_bad_image", "dropped_size_mismatch", "dropped_no_pose", "dropped_pending_overflow",
    "dropped_duplicate", "dropped_decode_error", "dropped_out_of_order", "dropped_too_large", "rejected_camera_info", "rejected_pose", "time_resets",
    "posed_frames", "keyframes_without_sources", "feature_ranges", "callback_errors", "silent_windows",
    "pose_jumps", "manual_resets", "scene_depth_resets", "images_held_for_camera_info",
)
WORKER_COUNTERS = ("depth_published", "inference_failed", "memory_over_budget", "depth_saturated",
                   "confidence_collapsed", "points_empty", "ranges_distrusted", "maps_off_median",
                   "keyframes_without_range")


def set_passive_openmp() -> None:
    """Idle OpenMP threads sleep instead of spinning (OMP_WAIT_POLICY=PASSIVE, unless set).

    Takes effect only before torch starts its thread pool, so it runs before the pipeline is
    imported. Spinning threads made a 2-thread forward 10-30x slower on a CPU shared with other
    processes (see docs/reconstruction.md); sleeping costs next to nothing on an idle machine.
    """
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def _qos(reliability: str, depth: int) -> QoSProfile:
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=depth, durability=DurabilityPolicy.VOLATILE,
        reliability=ReliabilityPolicy.RELIABLE if reliability == "reliable" else ReliabilityPolicy.BEST_EFFORT,
    )


class ZipMVSBase:
    """The node's behaviour, shared by the plain and the lifecycle node (mixed into an rclpy Node).

    ``_setup`` declares and validates the parameters and creates the state; ``_configure`` loads
    the network and checks the memory plan and creates the publishers; ``_activate`` creates the
    subscriptions, timers and the inference thread; ``_deactivate`` / ``_cleanup`` undo them.
    Raises ZipMVSError (ConfigError, MemoryBudgetError, ...) when a step cannot be done.
    """

    def _setup(self) -> None:
        self.config: NodeConfig = declare_node_parameters(self)
        cfg = self.config
        self._throttle_s = cfg.log_throttle_s
        self._in = Counters(INPUT_COUNTERS)
        self._out = Counters(WORKER_COUNTERS)
        self._estimator: DepthEstimator | None = None
        self._camera: CameraModel | None = None
        self._undistorters = UndistorterCache()
        self._world_frame = "world"
        self._range_lock = threading.Lock()
        self._latency = LatencyWindow()
        self._inference_s = LatencyWindow()
        self._peak_mb = float("nan")
        self._last_hw: tuple[int, int] | None = None
        self._last_snapshot: dict[str, int] = {}
        self._stopping = threading.Event()
        self._own_publishers: list[object] = []
        self._input_subscriptions: list[object] = []
        self._own_timers: list[object] = []
        self._worker: InferenceWorker[Job] | None = None
        self._silence = SilenceMonitor(cfg.silence_s)
        self._silence_reason = ""
        self._silence_since = float("-inf")
        self._last_output_s = float("-inf")
        self._last_range: tuple[float, float, str] = (cfg.depth_range.depth_min, cfg.depth_range.depth_max,
                                                      "parameters")
        self._own_services: list[object] = []
        self._last_arrival: dict[str, float] = {}  # input counter name -> monotonic time it last arrived
        self._stale: set[str] = set()
        self._generation = 0  # restarts so far; jobs of an older generation update no estimate
        self._views_generation = 0  # generation of the fused views (worker thread)
        self._range_note = ""
        self._stream_hw: tuple[int, int] | None = None
        self._reset_state()

    def _reset_state(self) -> None:
        """Fresh buffers, estimates and the map (at setup and after deactivate)."""
        cfg = self.config
        self._generation += 1
        self._sync: FrameSync[ImageItem] = FrameSync(cfg.pose_tolerance_ns, cfg.max_pending, cfg.max_wait_s)
        self._jumps = PoseJumpDetector(cfg.max_speed_mps, cfg.max_angular_speed_dps)
        self._last_pose: tuple[int, np.ndarray] | None = None  # (stamp, world_T_body) of the last pose taken
        self._image_stamps = BackwardStampGuard(cfg.reset_after)
        self._pose_stamps = BackwardStampGuard(cfg.reset_after)
        self._keyframes = KeyframeBuffer(cfg.keyframes_max_size, cfg.min_translation_ratio, cfg.min_rotation_deg,
                                         initial_scene_depth=self._initial_scene_depth(), eviction=cfg.eviction)
        self._pacer = KeyframePacer(cfg.pace_max_scale)
        self._lookahead = KeyframeLookahead(cfg.future_keyframes, cfg.future_wait_s)
        self._last_posed = (0, time.monotonic())  # (stamp ns, monotonic s) of the last posed frame
        self._features = FeatureCache(cfg.features, max_frames=cfg.keyframes_max_size + 2)
        self._feature_depth: float | None = None
        with self._range_lock:
            self._depth_range = DepthRangeEstimator(cfg.depth_range)
        self._views: OrderedDict[int, DepthView] = OrderedDict()
        self._map = VoxelMap(cfg.map_voxel_size, cfg.map_max_voxels) if cfg.map_enabled else None
        self._map_updates = 0
        self._motion = (float("nan"), float("nan"))  # largest (translation ratio, rotation) since a keyframe
        self._best_source_score = float("nan")
        self._saturation = ""
        self._busy_since: float | None = None
        self._early: tuple[object, Callable[[object], None]] | None = None  # image that came before CameraInfo

    def _initial_scene_depth(self) -> float:
        """Scene depth before anything is estimated: the geometric mean of depth.min and depth.max."""
        return float(np.sqrt(self.config.depth_range.depth_min * self.config.depth_range.depth_max))

    def _clamp_depth(self, depth: float) -> float:
        """A derived depth clamped to [depth.min, depth.max]."""
        cfg = self.config.depth_range
        return float(min(max(depth, cfg.depth_min), cfg.depth_max))

    def _restart(self, *, clear_poses: bool) -> str:
        """Start again from nothing: keyframes, waiting images and every estimate derived from them
        (scene depth, depth ranges, features; the worker drops the fused views and the map).

        Returns what was cleared, for the caller's one log line.
        """
        n_keyframes = len(self._keyframes)
        n_waiting = len(self._sync)
        if clear_poses:
            self._sync.clear()
            self._last_pose = None
        else:
            self._sync.drop_waiting()
        self._keyframes.clear()
        self._keyframes.set_scene_depth(self._initial_scene_depth())
        self._pacer.reset()
        self._lookahead.clear()
        self._features.clear()
        self._feature_depth = None
        with self._range_lock:
            self._depth_range.reset()
        self._motion = (float("nan"), float("nan"))
        self._best_source_score = float("nan")
        self._saturation = ""
        self._silence_reason = ""
        self._range_note = ""
        self._generation += 1
        self._silence.output(time.monotonic(), self._counts())
        poses = "the pose history, " if clear_poses else ""
        return (f"cleared {n_keyframes} keyframe(s), {n_waiting} waiting image(s), {poses}the scene depth and "
                "depth range estimates")

    def _on_reset(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        """``~/reset`` (std_srvs/Trigger): the same restart as after a pose jump, on demand."""
        try:
            summary = self._restart(clear_poses=True)
            self._jumps.reset()
            self._in.inc("manual_resets")
            self.get_logger().warning(f"reset requested on {self.resolve_service_name('~/reset')}: {summary}")
            response.success, response.message = True, summary
        except Exception as err:  # noqa: BLE001 - a service callback must not end spin()
            self._in.inc("callback_errors")
            response.success, response.message = False, f"reset failed: {type(err).__name__}: {err}"
        return response

    def _time_reset(self, what: str, *, clear_poses: bool) -> None:
        """Time really went back (looping bag, restarted driver, /clock): restart, follow the new time."""
        self._in.inc("time_resets")
        summary = self._restart(clear_poses=clear_poses)
        self._image_stamps.reset()
        self._pose_stamps.reset()
        self._jumps.reset()
        self.get_logger().warning(f"{what} (looping bag or restarted source): {summary}",
                                  throttle_duration_sec=self._throttle_s)

    def _on_clock_jump(self, jump: TimeJump) -> None:
        """/clock (use_sim_time) went back: a replay restarted; every buffer restarts with it."""
        if jump.delta.nanoseconds < 0:
            self._time_reset(f"the clock jumped back by {-jump.delta.nanoseconds / 1e9:.3g} s", clear_poses=True)

    def _drop_out_of_order(self, what: str, stamp_ns: int, guard: BackwardStampGuard) -> None:
        self._in.inc("dropped_out_of_order")
        text = (f"{what} dropped: stamp {stamp_ns} ns is older than the newest {guard.newest_ns} ns (out of order; "
                f"{self.config.reset_after} older stamps in a row, going forward, restart the buffers)")
        if what == "pose":  # two call sites: rclpy throttles per call site, and each kind has its own
            self.get_logger().warning(text, throttle_duration_sec=self._throttle_s)
        else:
            self.get_logger().warning(text, throttle_duration_sec=self._throttle_s)

    def _configure(self) -> None:
        """Load the weights, check the memory plan, create the publishers."""
        cfg = self.config
        self._estimator = self._build_estimator(cfg)
        out_qos = _qos(cfg.output_reliability, cfg.output_depth)
        pub = self.create_publisher
        self._pub_depth = pub(Image, "depth", out_qos)
        self._pub_depth_info = pub(CameraInfo, "depth/camera_info", out_qos)
        self._pub_conf = pub(Image, "confidence", out_qos)
        self._pub_points = pub(PointCloud2, "points", out_qos) if cfg.points_enabled else None
        self._pub_map = pub(PointCloud2, "map_points", out_qos) if cfg.map_enabled else None
        self._pub_diag = pub(DiagnosticArray, "/diagnostics", 10)
        self._own_publishers = [p for p in (self._pub_depth, self._pub_depth_info, self._pub_conf, self._pub_points,
                                        self._pub_map, self._pub_diag) if p is not None]

    def _activate(self) -> None:
        """Subscribe to the inputs, start the timers and the inference thread."""
        cfg = self.config
        in_qos = _qos(cfg.input_reliability, cfg.input_depth)
        sub = self.create_subscription
        self._stopping.clear()
        self._worker = InferenceWorker(self._process, self._on_job_error)
        self._worker.start()
        if cfg.image_transport == "compressed":
            image_sub = sub(CompressedImage, self.image_topic(), self._guarded(self._on_compressed), in_qos)
        else:
            image_sub = sub(Image, "image", self._guarded(self._on_image), in_qos)
        self._input_subscriptions = [
            sub(CameraInfo, "camera_info", self._guarded(self._on_camera_info), in_qos),
            sub(POSE_CLASSES[cfg.pose_type], "pose", self._guarded(self._on_pose), in_qos),
            image_sub,
        ]
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._own_timers = [self.create_timer(HOUSEKEEPING_S, self._guarded(self._housekeeping), clock=steady),
                        self.create_timer(cfg.diagnostics_period_s, self._publish_diagnostics, clock=steady)]
        self._own_services = [self.create_service(Trigger, "~/reset", self._on_reset)]
        self._clock_jump = self.get_clock().create_jump_callback(
            JumpThreshold(min_forward=None, min_backward=Duration(nanoseconds=-1), on_clock_change=False),
            post_callback=self._guarded(self._on_clock_jump))
        self._silence.output(time.monotonic(), self._counts())
        self._last_output_s = float("-inf")
        self.get_logger().info(f"listening on {self.image_topic()} ({cfg.image_transport}), "
                               f"{self.resolve_topic_name('camera_info')}, {self.resolve_topic_name('pose')} "
                               f"({cfg.pose_type}); depth range mode {cfg.depth_range.mode}")

    def _deactivate(self, timeout_s: float = 10.0) -> None:
        """Unsubscribe, stop the timers and the inference thread, forget buffered frames."""
        for s in self._input_subscriptions:
            self.destroy_subscription(s)  # type: ignore[arg-type]
        for t in self._own_timers:
            self.destroy_timer(t)  # type: ignore[arg-type]
        for srv in self._own_services:
            self.destroy_service(srv)  # type: ignore[arg-type]
        if getattr(self, "_clock_jump", None) is not None:
            self._clock_jump.unregister()
            self._clock_jump = None
        self._input_subscriptions, self._own_timers, self._own_services = [], [], []
        self.close(timeout_s)
        self._reset_state()

    def _cleanup(self) -> None:
        """Destroy the publishers and release the network."""
        for p in self._own_publishers:
            self.destroy_publisher(p)  # type: ignore[arg-type]
        self._own_publishers = []
        self._estimator = None

    def image_topic(self) -> str:
        """Resolved image topic: ``image`` (raw) or ``<image>/compressed`` (image_transport's name)."""
        base = self.resolve_topic_name("image")
        return base + "/compressed" if self.config.image_transport == "compressed" else base

    # ----------------------------------------------------------------- start-up

    def _build_estimator(self, cfg: NodeConfig) -> DepthEstimator:
        """Load the network and check the memory budget (MemoryBudgetError when nothing fits)."""
        set_passive_openmp()
        import torch

        from zipmvs_ros.core.pipeline import DepthEstimator

        if cfg.device.startswith("cuda") and not torch.cuda.is_available():
            raise ConfigError(f"parameter model.device is {cfg.device!r}, but this torch {torch.__version__} sees no "
                              "CUDA device (CPU-only build, no GPU or no driver); use model.device:=cpu")
        if cfg.num_threads > 0:
            torch.set_num_threads(cfg.num_threads)
        measure = cfg.measure_memory or cfg.device.startswith("cuda")
        try:
            est = DepthEstimator.from_weights(cfg.weights, device=cfg.device, dtype=cfg.dtype,
                                              max_memory_mb=cfg.max_memory_mb, inference_hw=cfg.inference_hw,
                                              max_dim=cfg.max_dim, measure_memory=measure)
        except RuntimeError as err:  # torch: an invalid device index, CUDA initialisation failures
            raise ConfigError(f"cannot use model.device {cfg.device!r}: {err}") from err
        hw = est.plan(cfg.plan_image_hw, cfg.n_views)
        self.get_logger().info(
            f"ZipMVS on {cfg.device}/{cfg.dtype}, {cfg.n_views} views, max_memory_mb={cfg.max_memory_mb:g}: "
            f"{cfg.plan_image_hw[0]}x{cfg.plan_image_hw[1]} images run at {hw[0]}x{hw[1]} "
            f"(predicted peak {est.planner.predict_mb(hw, cfg.n_views):.0f} MB, "
            f"{torch.get_num_threads()} threads, OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY')})"
        )
        return est

    # ----------------------------------------------------------------- callbacks

    def _guarded(self, callback: Callable[..., None]) -> Callable[..., None]:
        """Wrap a callback so that an unexpected error drops the input instead of ending spin()."""
        def run(*args: object) -> None:
            try:
                callback(*args)
            except Exception as err:  # noqa: BLE001 - nothing may kill the executor
                self._in.inc("callback_errors")
                self.get_logger().error(f"input dropped after an unexpected error in {callback.__name__}: "
                                        f"{type(err).__name__}: {err}", throttle_duration_sec=self._throttle_s)
        return run

    def _arrived(self, name: str) -> float:
        """Count an arriving input and note when it came (for the stale check); monotonic now."""
        now = time.monotonic()
        self._in.inc(name)
        self._last_arrival[name] = now
        return now

    def _on_camera_info(self, msg: CameraInfo) -> None:
        self._arrived("camera_infos")
        try:
            model = camera_info_to_model(msg)
            h, w = model.image_hw
            if h * w > self.config.max_pixels:
                raise InputError(f"it describes {w}x{h} images = {h * w / 1e6:.4g} MP > input.max_pixels="
                                 f"{self.config.max_pixels}; not used")
        except InputError as err:
            self._in.inc("rejected_camera_info")
            self.get_logger().warning(f"CameraInfo dropped: {err}", throttle_duration_sec=self._throttle_s)
            return
        self._camera = model
        early, self._early = self._early, None
        if early is not None:  # the image that came before the first CameraInfo (often frame 0)
            self._in.inc("images", -1)  # counted when it came
            early[1](early[0])

    def _on_pose(self, msg: PoseStamped | PoseWithCovarianceStamped | Odometry) -> None:
        self._arrived("poses")
        try:
            stamp_ns, world_T_body = pose_msg_to_matrix(msg)
            verdict = self._pose_stamps.check(stamp_ns)
            if verdict is StampVerdict.DROP:
                self._drop_out_of_order("pose", stamp_ns, self._pose_stamps)
                return
            if verdict is StampVerdict.RESET:
                self._time_reset(f"pose stamps went back to {stamp_ns} ns", clear_poses=True)
                self._pose_stamps.check(stamp_ns)
            last = self._last_pose
            if last is not None and last[0] == stamp_ns:
                self._second_pose(stamp_ns, last[1], world_T_body)
                return
            self._last_pose = (stamp_ns, world_T_body)
            jump = self._jumps.check(stamp_ns, world_T_body)
            if jump is not None:
                self._on_pose_jump(stamp_ns, jump.describe())
            result = self._sync.add_pose(stamp_ns, world_T_body)
        except InputError as err:
            self._in.inc("rejected_pose")
            self.get_logger().warning(f"pose dropped: {err}", throttle_duration_sec=self._throttle_s)
            return
        if result is AddResult.RESET:  # a new timeline the image stamps confirmed first
            self.get_logger().info(f"pose history restarted at {stamp_ns} ns")
        frame = msg.header.frame_id
        if frame:
            self._world_frame = frame
        else:
            self.get_logger().warning("pose message has an empty header.frame_id; points are published in "
                                      f"'{self._world_frame}'", throttle_duration_sec=self._throttle_s)
        self._release_ready()

    def _second_pose(self, stamp_ns: int, first: np.ndarray, second: np.ndarray) -> None:
        """A pose at the stamp of the previous one: the same again is ignored, another value dropped."""
        moved = float(np.linalg.norm(second[:3, 3] - first[:3, 3]))
        turned = rotation_angle_deg(first[:3, :3].T @ second[:3, :3])
        if moved <= 1e-6 and turned <= 1e-4:
            return
        self._in.inc("rejected_pose")
        self.get_logger().warning(
            f"pose dropped: a second pose at stamp {stamp_ns} ns differs from the first by {moved:.4g} m and "
            f"{turned:.3g} deg; the first is kept (two sources publishing on {self.resolve_topic_name('pose')}?)",
            throttle_duration_sec=self._throttle_s)

    def _on_pose_jump(self, stamp_ns: int, what: str) -> None:
        """A pose discontinuity: restart keyframes and estimates from the new pose, say so once."""
        self._in.inc("pose_jumps")
        summary = self._restart(clear_poses=True)
        cfg = self.config
        self.get_logger().warning(
            f"pose jump at {stamp_ns} ns (#{self._in.values['pose_jumps']}): the pose {what}, beyond "
            f"pose_jump.max_speed_mps={cfg.max_speed_mps:g} / max_angular_speed_dps={cfg.max_angular_speed_dps:g} "
            f"(relocalised or restarted pose source?): {summary}; starting again from this pose",
            throttle_duration_sec=self._throttle_s)

    def _on_image(self, msg: Image) -> None:
        arrival = self._arrived("images")
        if not self._has_camera_info(msg, self._on_image):
            return
        if msg.height * msg.width > self.config.max_pixels:
            self._in.inc("dropped_too_large")
            self.get_logger().warning(f"image dropped: it is {msg.width}x{msg.height} = "
                                      f"{msg.height * msg.width / 1e6:.4g} MP > input.max_pixels="
                                      f"{self.config.max_pixels}", throttle_duration_sec=self._throttle_s)
            return
        try:
            rgb = image_to_rgb(msg, self.config.mono16_max)
        except UnsupportedEncodingError as err:
            self._in.inc("dropped_bad_encoding")
            self.get_logger().warning(f"image dropped: {err}", throttle_duration_sec=self._throttle_s)
            return
        except InputError as err:
            self._in.inc("dropped_bad_image")
            self.get_logger().warning(f"image dropped: {err}", throttle_duration_sec=self._throttle_s)
            return
        self._accept(rgb, stamp_to_ns(msg.header.stamp), msg.header.frame_id, arrival)

    def _on_compressed(self, msg: CompressedImage) -> None:
        arrival = self._arrived("images")
        if not self._has_camera_info(msg, self._on_compressed):
            return
        try:
            rgb = decode_rgb(msg.data, msg.format, self.config.max_pixels)
        except ImageTooLargeError as err:
            self._in.inc("dropped_too_large")
            self.get_logger().warning(f"image dropped: {err}", throttle_duration_sec=self._throttle_s)
            return
        except DecodeError as err:
            self._in.inc("dropped_decode_error")
            self.get_logger().warning(f"image dropped: {err}", throttle_duration_sec=self._throttle_s)
            return
        self._accept(rgb, stamp_to_ns(msg.header.stamp), msg.header.frame_id, arrival)

    def _has_camera_info(self, msg: object, handler: Callable[[object], None]) -> bool:
        """True once a CameraInfo is known. Before, the newest image is held (and handled when the
        first CameraInfo comes: a camera driver may publish frame 0 before its CameraInfo); an image
        it replaces is dropped with a warning."""
        if self._camera is not None:
            return True
        if self._early is None:
            self._in.inc("images_held_for_camera_info")
        else:
            self._in.inc("dropped_no_camera_info")
            self.get_logger().warning("image dropped: no valid CameraInfo received yet on "
                                      f"{self.resolve_topic_name('camera_info')}",
                                      throttle_duration_sec=self._throttle_s)
        self._early = (msg, handler)
        return False

    def _accept(self, rgb: np.ndarray, stamp_ns: int, frame_id: str, arrival: float) -> None:
        """Undistort a decoded (H, W, 3) RGB image and queue it for its pose."""
        camera = self._camera
        if camera is None:
            return
        verdict = self._image_stamps.check(stamp_ns)
        if verdict is StampVerdict.DROP:
            self._drop_out_of_order("image", stamp_ns, self._image_stamps)
            return
        if verdict is StampVerdict.RESET:
            self._time_reset(f"image stamps went back to {stamp_ns} ns: keyframes and waiting images cleared",
                             clear_poses=False)
            self._image_stamps.check(stamp_ns)
        try:
            camera.check_image_hw(rgb.shape)  # before any map is built for a CameraInfo that may lie
            rect, K = self._undistorters.get(camera)(rgb)
        except InputError as err:
            self._in.inc("dropped_size_mismatch")
            self.get_logger().warning(f"image dropped: {err}", throttle_duration_sec=self._throttle_s)
            return
        adm = self._sync.add_image(stamp_ns, ImageItem(rect, K, frame_id), arrival)
        if adm.event is ImageEvent.DUPLICATE:
            self._in.inc("dropped_duplicate")
            self.get_logger().warning(f"image dropped: stamp {stamp_ns} ns was already received (duplicate frame)",
                                      throttle_duration_sec=self._throttle_s)
            return
        if adm.event is ImageEvent.RESET:  # not expected: the stamp guard accepts no older stamp
            self._restart(clear_poses=False)
        if adm.dropped:
            self._in.inc("dropped_pending_overflow", len(adm.dropped))
            self.get_logger().warning(
                f"{len(adm.dropped)} image(s) dropped: more than {self.config.max_pending} images waiting for "
                f"poses on {self.resolve_topic_name('pose')}", throttle_duration_sec=self._throttle_s)
        self._release_ready()

    def _release_ready(self) -> None:
        """Hand images whose pose is known to the keyframe buffer; drop those that can't get one."""
        try:
            out = self._sync.pop_ready(time.monotonic())
            for pending, event in out.dropped:
                self._in.inc("dropped_no_pose")
                why = (f"no pose within {self.config.max_wait_s:g} s" if event is ImageEvent.EXPIRED else
                       f"poses around its stamp are more than {self.config.pose_tolerance_ns / 1e9:g} s apart")
                self.get_logger().warning(f"image at {pending.stamp_ns} ns dropped: {why} "
                                          f"(pose topic {self.resolve_topic_name('pose')})",
                                          throttle_duration_sec=self._throttle_s)
            for pending, world_T_body in out.ready:
                self._admit(pending.item, pending.stamp_ns, pending.arrival_s, world_T_body)
        except ZipMVSError as err:  # never raise out of a callback
            self.get_logger().error(f"frame dropped: {err}", throttle_duration_sec=self._throttle_s)

    def _scene_depth(self) -> float | None:
        """Scene depth for keyframe spacing and view scores: triangulated if known, else the last map's."""
        if self._feature_depth is not None:
            return self._feature_depth
        with self._range_lock:
            depth = self._depth_range.scene_depth
        return None if depth is None else self._clamp_depth(depth)

    def _admit(self, item: ImageItem, stamp_ns: int, arrival_s: float, world_T_body: np.ndarray) -> None:
        cfg = self.config
        frame = Frame(item.rgb, item.K, camera_pose(world_T_body, cfg.body_T_cam), stamp_ns, item.frame_id)
        self._in.inc("posed_frames")
        scene = self._scene_depth()
        if scene is not None and scene > 0:
            self._keyframes.set_scene_depth(scene)
        adm = self._keyframes.add(frame)
        if adm.reason is Reason.DUPLICATE_STAMP:
            self._in.inc("dropped_duplicate")
            return
        self._last_posed = (stamp_ns, time.monotonic())
        if not adm.admitted:
            t, r = self._motion
            self._motion = (float(np.fmax(t, adm.translation_ratio)), float(np.fmax(r, adm.rotation_deg)))
            self._release_lookahead()
            return
        self._motion = (float("nan"), float("nan"))
        self._in.inc("keyframes")
        self._keyframes.threshold_scale = self._pacer.admitted(arrival_s, self._inference_s.percentile(50))
        self._lookahead.add(frame, arrival_s)  # with views.future_keyframes 0 it is released at once
        if cfg.future_keyframes:
            self.get_logger().debug(f"keyframe {stamp_ns} held for {cfg.future_keyframes} later keyframe(s) "
                                    f"(at most {cfg.future_wait_s:g} s)")
        self._release_lookahead()

    def _release_lookahead(self) -> None:
        """Submit the held keyframes that are due (:class:`KeyframeLookahead`), oldest first."""
        last_stamp, last_s = self._last_posed
        for frame, arrival_s in self._lookahead.release(last_stamp, time.monotonic() - last_s):
            self._submit_keyframe(frame, arrival_s)  # type: ignore[arg-type]

    def _submit_keyframe(self, frame: Frame, arrival_s: float) -> None:
        """Choose the sources of a keyframe, triangulate its range and hand it to the worker."""
        cfg = self.config
        stamp_ns = frame.stamp_ns
        scored = self._keyframes.scored_sources(frame, cfg.n_views - 1, cfg.min_score, selection=cfg.selection)
        features = self._triangulate(frame, [k for k, _ in scored]) if cfg.depth_range.mode == "auto" else None
        if features is not None and not scored:  # scored at a wrong scene depth before: score again
            scored = self._keyframes.scored_sources(frame, cfg.n_views - 1, cfg.min_score, selection=cfg.selection)
        sources = [k for k, _ in scored]
        self.get_logger().debug(
            f"keyframe {stamp_ns}: {cfg.selection} sources " + ", ".join(
                (f"{(stamp_ns - k.stamp_ns) / 1e9:.2f} s back" if k.stamp_ns < stamp_ns else
                 f"{(k.stamp_ns - stamp_ns) / 1e9:.2f} s ahead") + f" (score {score:.3g})" for k, score in scored)
            + f" at scene depth {self._keyframes.scene_depth:.3g} m")
        if len(sources) < cfg.min_sources:
            self._in.inc("keyframes_without_sources")
            others = [k for k in self._keyframes.keyframes if k.stamp_ns != stamp_ns]
            depth = self._keyframes.scene_depth
            score = baseline_score if cfg.selection == "buffer" else view_score
            self._best_source_score = max((score(frame, k, depth) for k in others), default=float("nan"))
            self.get_logger().debug(f"keyframe {stamp_ns} has {len(sources)} usable sources, needs {cfg.min_sources}")
            return
        if self._worker is not None and self._worker.submit(Job(frame, sources, self._world_frame, arrival_s,
                                                                features, self._generation)):
            stats = self._worker.stats()
            median = self._inference_s.percentile(50)
            took = f"median {median:.2g} s" if np.isfinite(median) else "the first one is still running"
            self.get_logger().warning(
                f"inference ({took}) is slower than keyframes arrive: "
                f"an older keyframe was dropped (newest wins; {stats.dropped} of {stats.submitted} dropped so far)",
                throttle_duration_sec=self._throttle_s)

    def _triangulate(self, frame: Frame, sources: list[Frame]) -> FeatureRange | None:
        """Depth range of a new keyframe from features matched with its sources (or the last keyframes)."""
        partners = sources or [k for k in self._keyframes.keyframes[-4:] if k.stamp_ns != frame.stamp_ns]
        if not partners:
            return None
        features = self._features.depth_range(frame, partners)
        with self._range_lock:
            distrusted = features is not None and bool(self._depth_range.distrust(features))
        if features is not None and not distrusted:  # a distrusted median must not set the keyframe spacing
            self._in.inc("feature_ranges")
            self._feature_depth = self._clamp_depth(features.median)
            self._keyframes.set_scene_depth(self._feature_depth)
        return features

    def _on_set_parameters(self, params: list[Parameter]) -> SetParametersResult:
        ours = [p for p in params if p.name in DYNAMIC]
        if not ours:
            return SetParametersResult(successful=True)
        result, config = validate_changes(self, ours)
        if config is not None:
            self.config = config
        return result

    # ----------------------------------------------------------------- worker thread

    def _process(self, job: Job) -> None:
        cfg = self.config
        estimator = self._estimator
        if estimator is None or job.generation != self._generation:
            return  # no network, or made before a restart: its frames belong to a forgotten trajectory
        with self._range_lock:
            d_min, d_max = self._depth_range.current(job.features)
            note, guessed = self._depth_range.note, self._depth_range.guessed
        origin = "features" if job.features is not None else cfg.depth_range.mode
        self._last_range = (d_min, d_max, "recent ranges (features distrusted)" if note else origin)
        if note:
            self._out.inc("ranges_distrusted")
            self._range_note = note
        if guessed:  # a map from a range known to be wrong would mislead: the keyframe stays a source
            self._out.inc("keyframes_without_range")
            why = (f"triangulated depth range distrusted ({note})" if note else
                   f"no triangulated range yet and the envelope {d_min:.3g}..{d_max:.3g} m is too wide")
            self.get_logger().warning(f"keyframe without a depth map: {why}", throttle_duration_sec=self._throttle_s)
            return
        if note:
            self.get_logger().warning(f"triangulated depth range distrusted: {note}; using the recent ranges "
                                      f"{d_min:.3g}..{d_max:.3g} m", throttle_duration_sec=self._throttle_s)
        self.get_logger().debug(f"keyframe {job.ref.stamp_ns}: depth range {d_min:.3g}..{d_max:.3g} m ({origin})")
        self._busy_since = time.monotonic()
        try:
            result = estimator.estimate(job.ref, job.sources, d_min, d_max)
        finally:
            self._busy_since = None
        current = job.generation == self._generation  # no restart while it ran: its map may update estimates
        with self._range_lock:
            check = (self._depth_range.update(result.depth, result.confidence, (d_min, d_max), job.features)
                     if current else None)
        if self._stopping.is_set() or not self.context.ok():
            return
        if check is not None:
            self._report_map(check, d_min, d_max)
        ref = job.ref
        stamp, frame_id = ref.stamp_ns, ref.frame_id
        self._pub_depth.publish(depth_to_image(result.depth, stamp, frame_id))
        self._latency.add(time.monotonic() - job.arrival_s)
        self._out.inc("depth_published")
        self._pub_depth_info.publish(pinhole_camera_info(result.K, result.hw, stamp, frame_id))
        conf = np.clip(np.nan_to_num(result.confidence, nan=0.0), 0.0, 1.0)
        self._pub_conf.publish(array_to_image(conf, "32FC1", stamp, frame_id))
        self._inference_s.add(result.runtime_s)
        if self._stream_hw != ref.hw or self._last_hw != result.hw:
            self.get_logger().info(f"stream of {ref.hw[0]}x{ref.hw[1]} images runs at {result.hw[0]}x{result.hw[1]} "
                                   f"({len(job.sources) + 1} views, {result.runtime_s:.2g} s for the first map)")
            self._stream_hw = ref.hw
        self._last_hw = result.hw
        if result.peak_mb is not None:
            self._peak_mb = result.peak_mb if not np.isfinite(self._peak_mb) else max(self._peak_mb, result.peak_mb)
            if result.peak_mb > cfg.max_memory_mb:
                self._out.inc("memory_over_budget")
                self.get_logger().warning(f"measured inference peak {result.peak_mb:.0f} MB exceeds "
                                          f"max_memory_mb={cfg.max_memory_mb:g}",
                                          throttle_duration_sec=self._throttle_s)
        if self._pub_points is not None:
            xyz, rgb = depth_points(result.depth, conf, result.K, ref.world_T_cam, ref.image,
                                    cfg.points_min_confidence, cfg.points_stride)
            self._pub_points.publish(points_to_pointcloud2(xyz, rgb, stamp, job.world_frame))
            if len(xyz) == 0:
                self._out.inc("points_empty")
                self.get_logger().warning(f"points empty: no pixel has confidence > points.min_confidence="
                                          f"{cfg.points_min_confidence:g} (highest {float(conf.max()):.3g})",
                                          throttle_duration_sec=self._throttle_s)
        self._last_output_s = time.monotonic()
        if self._map is not None and current:
            self._update_map(job, result, conf)

    def _report_map(self, check: MapCheck, d_min: float, d_max: float) -> None:
        """Count and warn about a depth map that saturated at a range bound or lost its confidence."""
        mode = self.config.depth_range.mode
        if check.saturated:
            self._out.inc("depth_saturated")
            far = check.saturated_far
            frac, bound = (check.far_fraction, d_max) if far else (check.near_fraction, d_min)
            which = "confident pixels" if check.confident_only else "pixels (few are confident)"
            self._saturation = (f"{frac:.0%} of {which} within 2 % of the {'far' if far else 'near'} "
                                f"bound {bound:.4g} m of {d_min:.4g}..{d_max:.4g} m")
            advice = (f"the scene reaches beyond it: {'raise depth.max' if far else 'lower depth.min'} or use "
                      "depth.mode auto" if mode == "fixed" else "that bound moves out for the next maps")
            self.get_logger().warning(f"depth saturated: {self._saturation}; {advice}",
                                      throttle_duration_sec=self._throttle_s)
        if check.disagrees:
            self._out.inc("maps_off_median")
            self._range_note = (f"map median {check.median_ratio:.2f}x the triangulated median (limit "
                                f"{check.map_disagreement:g}x): part of the scene may lie outside "
                                f"{d_min:.4g}..{d_max:.4g} m; the next ranges are widened")
            self.get_logger().warning(f"depth map off the triangulated range: {self._range_note}",
                                      throttle_duration_sec=self._throttle_s)
        if check.collapsed:
            self._out.inc("confidence_collapsed")
            self.get_logger().warning(
                f"confidence collapsed: {check.confident_fraction:.1%} of the pixels have confidence > "
                f"{self.config.depth_range.min_confidence:g} (range {d_min:.4g}..{d_max:.4g} m)",
                throttle_duration_sec=self._throttle_s)

    def _update_map(self, job: Job, result: DepthResult, conf: np.ndarray) -> None:
        """Fuse the new depth map against its sources' maps and add the consistent points to the map."""
        cfg = self.config
        if job.generation != self._views_generation:  # a restart: the old views live in another trajectory
            self._views.clear()
            if self._map is not None:
                self._map.clear()
            self._views_generation = job.generation
        view = DepthView(result.depth, conf, result.K, job.ref.world_T_cam, job.ref.image)
        sources = [self._views[s.stamp_ns] for s in job.sources if s.stamp_ns in self._views]
        fused = fuse_view(view, sources, cfg.map_fusion)
        self._views[job.ref.stamp_ns] = view
        while len(self._views) > 2 * cfg.keyframes_max_size:
            self._views.popitem(last=False)
        if self._map is None:
            return
        if len(fused.xyz):
            self._map.insert(fused.xyz, fused.rgb)
        self._map_updates += 1
        if self._map_updates % cfg.map_publish_every == 0 and self._pub_map is not None:
            xyz, rgb = self._map.cloud()
            self._pub_map.publish(points_to_pointcloud2(xyz, rgb, job.ref.stamp_ns, job.world_frame))

    def _on_job_error(self, job: Job, err: Exception) -> None:
        self._out.inc("inference_failed")
        self.get_logger().error(f"inference for the image at {job.ref.stamp_ns} ns failed: "
                                f"{type(err).__name__}: {err}", throttle_duration_sec=self._throttle_s)
        if not isinstance(err, ZipMVSError):
            LOG.debug("inference failure", exc_info=err)

    # ----------------------------------------------------------------- diagnostics and shutdown

    def _counts(self) -> dict[str, int]:
        counts = dict(self._in.values)
        counts.update(self._out.values)
        counts["dropped_newest_wins"] = self._worker.stats().dropped if self._worker is not None else 0
        return counts

    def _housekeeping(self) -> None:
        """Release images whose pose came and keyframes that waited long enough for later ones; say
        why when inputs arrive and no depth comes out."""
        self._release_ready()
        self._release_lookahead()
        now = time.monotonic()
        delta = self._silence.check(now, self._counts(), self._last_output_s)
        if delta is None:
            if self._last_output_s > self._silence_since:  # depth again: the reason no longer holds
                self._silence_reason = ""
            return
        self._in.inc("silent_windows")
        t, r = self._motion
        busy = self._busy_since
        facts = SilenceFacts(
            image_topic=self.image_topic(), camera_info_topic=self.resolve_topic_name("camera_info"),
            pose_topic=self.resolve_topic_name("pose"), pose_tolerance_s=self.config.pose_tolerance_ns / 1e9,
            max_wait_s=self.config.max_wait_s, has_camera_info=self._camera is not None,
            images_waiting=len(self._sync), translation_ratio=t, rotation_deg=r,
            scene_depth=self._keyframes.scene_depth, min_translation_ratio=self.config.min_translation_ratio,
            min_rotation_deg=self.config.min_rotation_deg, min_sources=self.config.min_sources,
            best_source_score=self._best_source_score, min_score=self.config.min_score,
            saturation=self._saturation, inference_median_s=self._inference_s.percentile(50),
            worker_busy_s=0.0 if busy is None else now - busy, type_mismatches=tuple(self._type_mismatches()))
        self._silence_reason = "; ".join(silence_reasons(delta, facts))
        self._silence_since = now
        self.get_logger().warning(
            f"no depth published for {self.config.silence_s:g} s while inputs arrive ({delta.get('images', 0)} "
            f"images, {delta.get('poses', 0)} poses, {delta.get('camera_infos', 0)} CameraInfo): "
            f"{self._silence_reason}")
        self._forget_gating_scene_depth(delta)

    def _type_mismatches(self) -> list[str]:
        """Input topics that have publishers of a type the node does not read (nothing arrives from those)."""
        cfg = self.config
        image_cls = CompressedImage if cfg.image_transport == "compressed" else Image
        wanted = ((self.image_topic(), image_cls, "image.transport"),
                  (self.resolve_topic_name("camera_info"), CameraInfo, ""),
                  (self.resolve_topic_name("pose"), POSE_CLASSES[cfg.pose_type], "pose_type"))
        out = []
        for topic, cls, param in wanted:
            expected = f"{cls.__module__.split('.')[0]}/msg/{cls.__name__}"
            others = sorted({i.topic_type for i in self.get_publishers_info_by_topic(topic)} - {expected})
            if others:
                fix = f"; set {param} to match" if param else ""
                out.append(f"{topic} has publishers of type {', '.join(others)}, which the node does not read "
                           f"(it subscribes {expected}{fix})")
        return out

    def _forget_gating_scene_depth(self, delta: dict[str, int]) -> None:
        """A whole silent window of posed frames and no keyframe, with a scene depth that was estimated:
        that estimate may be what stops the keyframes (a far scene depth makes every motion look
        small), so it is forgotten; the next keyframes measure it again."""
        initial = self._initial_scene_depth()
        if delta.get("posed_frames", 0) == 0 or delta.get("keyframes", 0) or self._keyframes.scene_depth == initial:
            return
        old = self._keyframes.scene_depth
        self._feature_depth = None
        with self._range_lock:
            self._depth_range.reset()
        self._keyframes.set_scene_depth(initial)
        self._in.inc("scene_depth_resets")
        self.get_logger().warning(f"no keyframe for {self.config.silence_s:g} s at the estimated scene depth "
                                  f"{old:.4g} m: estimate dropped, keyframes are spaced for {initial:.4g} m "
                                  "until features measure it again")

    def diagnostics_values(self) -> dict[str, object]:
        """Every counter and gauge published on /diagnostics."""
        stats = self._worker.stats() if self._worker is not None else WorkerStats()
        rss, max_rss = process_rss_mb()
        d_min, d_max, origin = self._last_range
        hw = self._last_hw
        values: dict[str, object] = {
            "device": f"{self.config.device}/{self.config.dtype}",
            "inference_hw": f"{hw[0]}x{hw[1]}" if hw else "none yet",
            "latency_last_s": self._latency.last,
            "latency_median_s": self._latency.percentile(50),
            "latency_p90_s": self._latency.percentile(90),
            "inference_median_s": self._inference_s.percentile(50),
            "peak_memory_mb": self._peak_mb,
            "max_memory_mb": self.config.max_memory_mb,
            "rss_mb": rss,
            "max_rss_mb": max_rss,
            "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", ""),
            "depth_range_m": f"{d_min:.4g}..{d_max:.4g}",
            "depth_range_source": origin,
            "depth_range_note": self._range_note or "none",
            "scene_depth_m": self._keyframes.scene_depth,
            "keyframes_held": len(self._keyframes),
            "keyframe_threshold_scale": self._keyframes.threshold_scale,
            "keyframes_awaiting_later": len(self._lookahead),
            "jobs_submitted": stats.submitted,
            "dropped_newest_wins": stats.dropped,
            "jobs_processed": stats.processed,
            "jobs_pending": self._worker.pending if self._worker is not None else 0,
            "worker_busy": stats.busy,
            "silence_reason": self._silence_reason or "none",
        }
        values.update(self._in.values)
        values.update(self._out.values)
        return values

    def _publish_diagnostics(self) -> None:
        try:
            values = self.diagnostics_values()
            errors = ("callback_errors", "inference_failed")
            counts = {k: int(v) for k, v in values.items() if k.startswith("dropped") or k in errors
                      or k.startswith("rejected") or k in ("depth_saturated", "confidence_collapsed",
                                                            "points_empty", "silent_windows", "ranges_distrusted",
                                                            "maps_off_median")}
            grown = {k: v - self._last_snapshot.get(k, 0) for k, v in counts.items()
                     if v > self._last_snapshot.get(k, 0)}
            self._last_snapshot = counts
            facts = HealthFacts(
                now_s=time.monotonic(), counts=self._in.values, last_arrival_s=dict(self._last_arrival),
                topics={"images": self.image_topic(), "poses": self.resolve_topic_name("pose"),
                        "camera_infos": self.resolve_topic_name("camera_info")},
                stale_s=self.config.stale_s, errors={k: v for k, v in grown.items() if k in errors},
                drops=sorted(k for k in grown if k not in errors), depth_published=self._out.values["depth_published"],
                last_depth_s=self._last_output_s, silence_s=self.config.silence_s, silence_reason=self._silence_reason)
            self._report_stale(facts)
            level, message = assess(facts)
            self._pub_diag.publish(diagnostics_message(self.get_clock().now().to_msg(), f"{self.get_name()}: depth",
                                                       self.get_fully_qualified_name(), bytes([level]), message,
                                                       values))
        except Exception as err:  # noqa: BLE001 - diagnostics must never stop the executor
            self.get_logger().error(f"diagnostics failed: {err}", throttle_duration_sec=self._throttle_s)

    def _report_stale(self, facts: HealthFacts) -> None:
        """Log once when an input that was flowing goes stale, and once when it flows again."""
        stale = stale_inputs(facts)
        for name in sorted(set(stale) - self._stale):
            self.get_logger().warning(f"input stale: no {name} on {facts.topics[name]} for {stale[name]:.1f} s "
                                      f"(diagnostics.stale_s={self.config.stale_s:g}); is the source still running?")
        for name in sorted(self._stale - set(stale)):
            self.get_logger().info(f"input flowing again: {name} on {facts.topics[name]}")
        self._stale = set(stale)

    def close(self, timeout_s: float = 10.0) -> None:
        """Stop the worker (waits for the inference in progress, at most ``timeout_s``)."""
        self._stopping.set()
        worker, self._worker = self._worker, None
        if worker is not None and not worker.stop(timeout_s):
            self.get_logger().warning(f"inference thread still busy after {timeout_s:g} s; exiting anyway")


class ZipMVSNode(ZipMVSBase, Node):
    """The plain node: configured and active from its constructor (see the module docstring).

    Raises ZipMVSError from ``__init__`` when it cannot start.

    Args:
        node_name: ROS node name.
        **kwargs: passed to rclpy's Node (e.g. ``parameter_overrides``, ``context``).
    """

    def __init__(self, node_name: str = NODE_NAME, **kwargs: object) -> None:
        super().__init__(node_name, **kwargs)  # type: ignore[arg-type]
        try:
            self._setup()
            self._configure()
        except BaseException:
            self.destroy_node()
            raise
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self._activate()


#: longest wait of spin_node's executor before it re-checks that the context is still valid.
SPIN_CHECK_S = 0.5


def spin_node(make_node: Callable[[], Node], program: str, argv: list[str] | None = None) -> int:
    """Init rclpy, build the node, spin until Ctrl-C or SIGTERM, clean up; returns the exit status.

    Exit status: 0 after a clean stop, 1 when the node cannot start (weights, memory budget,
    device), 2 on invalid parameters.
    """
    import rclpy
    from rclpy._rclpy_pybind11 import RCLError
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor

    from zipmvs_ros.errors import ConfigError

    set_passive_openmp()  # before anything can start torch's threads
    retain_freed_memory()  # forwards back to back reuse their freed pages (core/heap.py)
    logging.basicConfig(level=logging.INFO, format="[%(levelname)s] [%(name)s]: %(message)s", stream=sys.stderr)
    args = sys.argv if argv is None else [program, *argv]
    rclpy.init(args=args)  # installs SIGINT and SIGTERM handlers that shut the context down
    node: Node | None = None
    status = 0
    try:
        node = make_node()
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        # Bounded waits rather than executor.spin(): the loop re-checks the context twice a second,
        # so a stop request can never be lost to a missed executor wake-up (seen once in a test:
        # a finalised lifecycle node ignored SIGINT for 30 s).
        while rclpy.ok():
            executor.spin_once(timeout_sec=SPIN_CHECK_S)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except RCLError:
        # A signal that lands between the executor's "context ok?" check and its wait-set creation
        # shuts the context down under it: that is the stop we were asked for, not a failure.
        if rclpy.ok():
            raise
    except ConfigError as err:
        print(f"{program}: invalid parameters: {err}", file=sys.stderr)
        status = 2
    except ZipMVSError as err:
        print(f"{program}: cannot start: {err}", file=sys.stderr)
        status = 1
    finally:
        if node is not None:
            if isinstance(node, ZipMVSBase):
                node.close()
            node.destroy_node()
        rclpy.try_shutdown()
    return status


def main(argv: list[str] | None = None) -> int:
    """Console script ``zipmvs-node`` / ``zipmvs_node``: run until Ctrl-C or SIGTERM (see :func:`spin_node`)."""
    return spin_node(ZipMVSNode, "zipmvs_node", argv)


if __name__ == "__main__":
    sys.exit(main())
