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
raised out of a callback. Outputs carry the reference image's stamp and optical frame; points are
in the pose's world frame.
"""
from __future__ import annotations

import logging
import sys
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import CameraInfo, Image, PointCloud2

from zipmvs_ros.core.depth_range import DepthRangeEstimator
from zipmvs_ros.errors import InputError, ZipMVSError
from zipmvs_ros.core.frame import Frame
from zipmvs_ros.core.frame_sync import FrameSync, ImageEvent
from zipmvs_ros.core.fusion import DepthView, fuse_view
from zipmvs_ros.core.keyframes import KeyframeBuffer, Reason
from zipmvs_ros.core.poses import AddResult, camera_pose
from zipmvs_ros.core.rectify import CameraModel, UndistorterCache
from zipmvs_ros.core.voxel_map import VoxelMap
from zipmvs_ros.ros.camera_info import camera_info_to_model, pinhole_camera_info
from zipmvs_ros.ros.conversions import stamp_to_ns
from zipmvs_ros.ros.images import UnsupportedEncodingError, array_to_image, depth_to_image, image_to_rgb
from zipmvs_ros.ros.node_outputs import LatencyWindow, depth_points, diagnostics_message, process_rss_mb
from zipmvs_ros.ros.node_worker import InferenceWorker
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


class Counters:
    """Named event counters (one instance per writer thread, so no lock is needed)."""

    def __init__(self, names: tuple[str, ...]) -> None:
        self.values = dict.fromkeys(names, 0)

    def inc(self, name: str, n: int = 1) -> None:
        self.values[name] += n


INPUT_COUNTERS = (
    "images", "poses", "camera_infos", "keyframes", "dropped_no_camera_info", "dropped_bad_encoding",
    "dropped_bad_image", "dropped_size_mismatch", "dropped_no_pose", "dropped_pending_overflow",
    "dropped_duplicate", "rejected_camera_info", "rejected_pose", "time_resets", "keyframes_without_sources",
    "callback_errors",
)
WORKER_COUNTERS = ("depth_published", "inference_failed", "memory_over_budget")


def _qos(reliability: str, depth: int) -> QoSProfile:
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=depth, durability=DurabilityPolicy.VOLATILE,
        reliability=ReliabilityPolicy.RELIABLE if reliability == "reliable" else ReliabilityPolicy.BEST_EFFORT,
    )


class ZipMVSNode(Node):
    """The node (see the module docstring). Raises ZipMVSError from ``__init__`` when it cannot start.

    Args:
        node_name: ROS node name.
        **kwargs: passed to rclpy's Node (e.g. ``parameter_overrides``, ``context``).
    """

    def __init__(self, node_name: str = NODE_NAME, **kwargs: object) -> None:
        super().__init__(node_name, **kwargs)  # type: ignore[arg-type]
        try:
            self.config: NodeConfig = declare_node_parameters(self)
            self._estimator = self._build_estimator(self.config)
        except BaseException:
            self.destroy_node()
            raise
        cfg = self.config
        self._throttle_s = cfg.log_throttle_s
        self._in = Counters(INPUT_COUNTERS)
        self._out = Counters(WORKER_COUNTERS)
        self._camera: CameraModel | None = None
        self._undistorters = UndistorterCache()
        self._sync: FrameSync[ImageItem] = FrameSync(cfg.pose_tolerance_ns, cfg.max_pending, cfg.max_wait_s)
        self._keyframes = KeyframeBuffer(cfg.keyframes_max_size, cfg.min_translation_ratio, cfg.min_rotation_deg,
                                         initial_scene_depth=float(np.sqrt(cfg.depth_range.depth_min
                                                                           * cfg.depth_range.depth_max)),
                                         eviction=cfg.eviction)
        self._world_frame = "world"
        self._range_lock = threading.Lock()
        self._depth_range = DepthRangeEstimator(cfg.depth_range)
        self._latency = LatencyWindow()
        self._inference_s = LatencyWindow()
        self._peak_mb = float("nan")
        self._last_hw: tuple[int, int] | None = None
        self._views: OrderedDict[int, DepthView] = OrderedDict()
        self._map = VoxelMap(cfg.map_voxel_size, cfg.map_max_voxels) if cfg.map_enabled else None
        self._map_updates = 0
        self._last_snapshot: dict[str, int] = {}
        self._stopping = threading.Event()

        in_qos = _qos(cfg.input_reliability, cfg.input_depth)
        out_qos = _qos(cfg.output_reliability, cfg.output_depth)
        self._pub_depth = self.create_publisher(Image, "depth", out_qos)
        self._pub_depth_info = self.create_publisher(CameraInfo, "depth/camera_info", out_qos)
        self._pub_conf = self.create_publisher(Image, "confidence", out_qos)
        self._pub_points = self.create_publisher(PointCloud2, "points", out_qos) if cfg.points_enabled else None
        self._pub_map = self.create_publisher(PointCloud2, "map_points", out_qos) if cfg.map_enabled else None
        self._pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.create_subscription(CameraInfo, "camera_info", self._guarded(self._on_camera_info), in_qos)
        self.create_subscription(POSE_CLASSES[cfg.pose_type], "pose", self._guarded(self._on_pose), in_qos)
        self.create_subscription(Image, "image", self._guarded(self._on_image), in_qos)
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(HOUSEKEEPING_S, self._guarded(self._release_ready), clock=steady)
        self.create_timer(cfg.diagnostics_period_s, self._publish_diagnostics, clock=steady)
        self.add_on_set_parameters_callback(self._on_set_parameters)

        self._worker: InferenceWorker[Job] = InferenceWorker(self._process, self._on_job_error)
        self._worker.start()

    # ----------------------------------------------------------------- start-up

    def _build_estimator(self, cfg: NodeConfig) -> DepthEstimator:
        """Load the network and check the memory budget (MemoryBudgetError when nothing fits)."""
        import torch

        from zipmvs_ros.core.pipeline import DepthEstimator

        if cfg.num_threads > 0:
            torch.set_num_threads(cfg.num_threads)
        measure = cfg.measure_memory or cfg.device.startswith("cuda")
        est = DepthEstimator.from_weights(cfg.weights, device=cfg.device, dtype=cfg.dtype,
                                          max_memory_mb=cfg.max_memory_mb, inference_hw=cfg.inference_hw,
                                          max_dim=cfg.max_dim, measure_memory=measure)
        hw = est.plan(cfg.plan_image_hw, cfg.n_views)
        self.get_logger().info(
            f"ZipMVS on {cfg.device}/{cfg.dtype}, {cfg.n_views} views, max_memory_mb={cfg.max_memory_mb:g}: "
            f"{cfg.plan_image_hw[0]}x{cfg.plan_image_hw[1]} images run at {hw[0]}x{hw[1]} "
            f"(predicted peak {est.planner.predict_mb(hw, cfg.n_views):.0f} MB)"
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

    def _on_camera_info(self, msg: CameraInfo) -> None:
        self._in.inc("camera_infos")
        try:
            model = camera_info_to_model(msg)
        except InputError as err:
            self._in.inc("rejected_camera_info")
            self.get_logger().warning(f"CameraInfo dropped: {err}", throttle_duration_sec=self._throttle_s)
            return
        self._camera = model

    def _on_pose(self, msg: PoseStamped | PoseWithCovarianceStamped | Odometry) -> None:
        self._in.inc("poses")
        try:
            stamp_ns, world_T_body = pose_msg_to_matrix(msg)
            result = self._sync.add_pose(stamp_ns, world_T_body)
        except InputError as err:
            self._in.inc("rejected_pose")
            self.get_logger().warning(f"pose dropped: {err}", throttle_duration_sec=self._throttle_s)
            return
        if result is AddResult.RESET:
            self._in.inc("time_resets")
            self.get_logger().warning(
                "pose stamps went backwards (looping bag or restarted source): pose history restarted",
                throttle_duration_sec=self._throttle_s)
        frame = msg.header.frame_id
        if frame:
            self._world_frame = frame
        else:
            self.get_logger().warning("pose message has an empty header.frame_id; points are published in "
                                      f"'{self._world_frame}'", throttle_duration_sec=self._throttle_s)
        self._release_ready()

    def _on_image(self, msg: Image) -> None:
        arrival = time.monotonic()
        self._in.inc("images")
        camera = self._camera
        if camera is None:
            self._in.inc("dropped_no_camera_info")
            self.get_logger().warning("image dropped: no valid CameraInfo received yet on "
                                      f"{self.resolve_topic_name('camera_info')}",
                                      throttle_duration_sec=self._throttle_s)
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
        try:
            rect, K = self._undistorters.get(camera)(rgb)
        except InputError as err:
            self._in.inc("dropped_size_mismatch")
            self.get_logger().warning(f"image dropped: {err}", throttle_duration_sec=self._throttle_s)
            return
        stamp_ns = stamp_to_ns(msg.header.stamp)
        adm = self._sync.add_image(stamp_ns, ImageItem(rect, K, msg.header.frame_id), arrival)
        if adm.event is ImageEvent.DUPLICATE:
            self._in.inc("dropped_duplicate")
            self.get_logger().warning(f"image dropped: stamp {stamp_ns} ns was already received (duplicate frame)",
                                      throttle_duration_sec=self._throttle_s)
            return
        if adm.event is ImageEvent.RESET:
            self._in.inc("time_resets")
            self.get_logger().warning(
                f"image stamps went backwards to {stamp_ns} ns (looping bag or restarted camera): "
                "keyframes and waiting images cleared", throttle_duration_sec=self._throttle_s)
            self._keyframes.clear()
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

    def _admit(self, item: ImageItem, stamp_ns: int, arrival_s: float, world_T_body: np.ndarray) -> None:
        frame = Frame(item.rgb, item.K, camera_pose(world_T_body, self.config.body_T_cam), stamp_ns,
                      item.frame_id)
        with self._range_lock:
            scene = self._depth_range.scene_depth
        if scene is not None and scene > 0:
            self._keyframes.set_scene_depth(scene)
        adm = self._keyframes.add(frame)
        if adm.reason is Reason.DUPLICATE_STAMP:
            self._in.inc("dropped_duplicate")
            return
        if not adm.admitted:
            return
        self._in.inc("keyframes")
        sources = self._keyframes.select_sources(frame, self.config.n_views - 1, self.config.min_score)
        if len(sources) < self.config.min_sources:
            self._in.inc("keyframes_without_sources")
            self.get_logger().debug(f"keyframe {stamp_ns} has {len(sources)} usable sources, "
                                    f"needs {self.config.min_sources}")
            return
        if self._worker.submit(Job(frame, sources, self._world_frame, arrival_s)):
            self.get_logger().warning("inference is slower than keyframes arrive: an older keyframe was dropped "
                                      "(newest wins)", throttle_duration_sec=self._throttle_s)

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
        with self._range_lock:
            d_min, d_max = self._depth_range.current()
        result = self._estimator.estimate(job.ref, job.sources, d_min, d_max)
        with self._range_lock:
            self._depth_range.update(result.depth, result.confidence)
        if self._stopping.is_set() or not self.context.ok():
            return
        ref = job.ref
        stamp, frame_id = ref.stamp_ns, ref.frame_id
        self._pub_depth.publish(depth_to_image(result.depth, stamp, frame_id))
        self._latency.add(time.monotonic() - job.arrival_s)
        self._out.inc("depth_published")
        self._pub_depth_info.publish(pinhole_camera_info(result.K, result.hw, stamp, frame_id))
        conf = np.clip(np.nan_to_num(result.confidence, nan=0.0), 0.0, 1.0)
        self._pub_conf.publish(array_to_image(conf, "32FC1", stamp, frame_id))
        self._inference_s.add(result.runtime_s)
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
        if self._map is not None:
            self._update_map(job, result, conf)

    def _update_map(self, job: Job, result: DepthResult, conf: np.ndarray) -> None:
        """Fuse the new depth map against its sources' maps and add the consistent points to the map."""
        cfg = self.config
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

    def diagnostics_values(self) -> dict[str, object]:
        """Every counter and gauge published on /diagnostics."""
        stats = self._worker.stats()
        rss, max_rss = process_rss_mb()
        with self._range_lock:
            d_min, d_max = self._depth_range.current()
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
            "depth_range_m": f"{d_min:.4g}..{d_max:.4g}",
            "keyframes_held": len(self._keyframes),
            "jobs_submitted": stats.submitted,
            "dropped_newest_wins": stats.dropped,
            "jobs_processed": stats.processed,
            "jobs_pending": self._worker.pending,
            "worker_busy": stats.busy,
        }
        values.update(self._in.values)
        values.update(self._out.values)
        return values

    def _publish_diagnostics(self) -> None:
        try:
            values = self.diagnostics_values()
            counts = {k: int(v) for k, v in values.items() if k.startswith("dropped") or k.endswith("failed")
                      or k.startswith("rejected")}
            grown = sorted(k for k, v in counts.items() if v > self._last_snapshot.get(k, 0))
            self._last_snapshot = counts
            level, message = DiagnosticStatus.OK, "running"
            if grown:
                level, message = DiagnosticStatus.WARN, "since last report: " + ", ".join(grown)
            if self._out.values["depth_published"] == 0:
                message = "waiting for keyframes" if not grown else message
            self._pub_diag.publish(diagnostics_message(self.get_clock().now().to_msg(), f"{self.get_name()}: depth",
                                                       self.get_fully_qualified_name(), level, message, values))
        except Exception as err:  # noqa: BLE001 - diagnostics must never stop the executor
            self.get_logger().error(f"diagnostics failed: {err}", throttle_duration_sec=self._throttle_s)

    def close(self, timeout_s: float = 10.0) -> None:
        """Stop the worker (waits for the inference in progress, at most ``timeout_s``)."""
        self._stopping.set()
        if not self._worker.stop(timeout_s):
            self.get_logger().warning(f"inference thread still busy after {timeout_s:g} s; exiting anyway")


def main(argv: list[str] | None = None) -> int:
    """Console script ``zipmvs-node`` / ``zipmvs_node``: run until Ctrl-C or SIGTERM.

    Exit status: 0 after a clean stop, 1 when the node cannot start (weights, memory budget,
    device), 2 on invalid parameters.
    """
    import rclpy
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor

    from zipmvs_ros.errors import ConfigError

    logging.basicConfig(level=logging.INFO, format="[%(levelname)s] [%(name)s]: %(message)s", stream=sys.stderr)
    args = sys.argv if argv is None else ["zipmvs_node", *argv]
    rclpy.init(args=args)  # installs SIGINT and SIGTERM handlers that shut the context down
    node: ZipMVSNode | None = None
    status = 0
    try:
        node = ZipMVSNode()
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except ConfigError as err:
        print(f"zipmvs_node: invalid parameters: {err}", file=sys.stderr)
        status = 2
    except ZipMVSError as err:
        print(f"zipmvs_node: cannot start: {err}", file=sys.stderr)
        status = 1
    finally:
        if node is not None:
            node.close()
            node.destroy_node()
        rclpy.try_shutdown()
    return status


if __name__ == "__main__":
    sys.exit(main())
