"""Parameters of ``zipmvs_node``: one table of specs, declaration with descriptors, validation.

Every parameter is declared with a :class:`rcl_interfaces.msg.ParameterDescriptor` (description,
range or allowed values, read-only unless marked dynamic). Values from ``config/zipmvs.yaml``
(``/**:`` / ``ros__parameters:``) and ``-p`` overrides are validated by :func:`config_from_values`,
which turns them into a :class:`NodeConfig` or raises :class:`ConfigError` naming the parameter
and what to write instead. The node refuses to start on a bad value; a bad value set at run time
(``ros2 param set``) is rejected with the same reason. Only the parameters in :data:`DYNAMIC`
can change while the node runs.
"""
from __future__ import annotations

import difflib
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.node import Node
from rclpy.parameter import Parameter

from zipmvs_ros.core.depth_range import DepthRangeConfig
from zipmvs_ros.core.range_from_features import FeatureRangeConfig
from zipmvs_ros.errors import ConfigError, InputError
from zipmvs_ros.core.fusion import FusionConfig
from zipmvs_ros.core.poses import extrinsic_from_params

POSE_TYPES = ("PoseStamped", "PoseWithCovarianceStamped", "Odometry")
#: Parameters every rclpy node may be given besides ours.
ROS_PARAMETERS = frozenset({"use_sim_time", "start_type_description_service"})
RELIABILITIES = ("best_effort", "reliable")


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: name, default (its type is the parameter's type), description, constraints."""

    name: str
    default: Any
    description: str
    low: float | None = None
    high: float | None = None
    choices: tuple[str, ...] | None = None
    dynamic: bool = False


SPECS: tuple[ParamSpec, ...] = (
    ParamSpec("pose_type", "PoseStamped", "message type on the pose topic, read as world_T_body",
              choices=POSE_TYPES),
    ParamSpec("body_T_camera.xyz", [0.0, 0.0, 0.0],
              "translation [x, y, z] (m) of the camera optical frame in the pose's body frame"),
    ParamSpec("body_T_camera.quat_xyzw", [0.0, 0.0, 0.0, 1.0],
              "rotation [x, y, z, w] of the camera optical frame in the body frame (identity: the pose "
              "already is the optical frame's); a camera looking along body +x: [-0.5, 0.5, -0.5, 0.5]"),
    ParamSpec("sync.pose_tolerance_s", 0.5, "largest gap between the two poses an image stamp is "
              "interpolated between (s)", low=0.0, high=60.0),
    ParamSpec("sync.max_pending", 10, "most images waiting for their pose", low=1, high=1000),
    ParamSpec("sync.max_wait_s", 1.0, "longest an image waits for its pose (s, wall time)", low=0.001, high=60.0),
    ParamSpec("sync.reset_after", 3, "stamps older than the newest, in a row and going forward among "
              "themselves, that restart the buffers (looping bag, restarted driver); a single older stamp is "
              "dropped", low=1, high=1000),
    ParamSpec("pose_jump.max_speed_mps", 200.0, "consecutive poses implying a faster motion (m/s) are a "
              "discontinuity (relocalisation, map reset): keyframes and estimates restart; 0: off", low=0.0, high=1e9),
    ParamSpec("pose_jump.max_angular_speed_dps", 1000.0, "consecutive poses implying a faster turn (deg/s) are "
              "a discontinuity; 0: off", low=0.0, high=1e9),
    ParamSpec("input.max_pixels", 25_000_000, "images and CameraInfo describing more pixels (H x W) are "
              "dropped before anything is allocated for them (compressed images: the size their header declares)",
              low=256, high=2_000_000_000),
    ParamSpec("image.mono16_max", 65535, "mono16 value shown as white (4095 for a 12-bit sensor)",
              low=1, high=65535),
    ParamSpec("input_qos.reliability", "best_effort", "reliability of the input subscriptions "
              "(best_effort matches every publisher)", choices=RELIABILITIES),
    ParamSpec("input_qos.depth", 5, "queue depth of the input subscriptions", low=1, high=100),
    ParamSpec("output_qos.reliability", "reliable", "reliability of the output publishers",
              choices=RELIABILITIES),
    ParamSpec("output_qos.depth", 2, "queue depth of the output publishers", low=1, high=100),
    ParamSpec("keyframes.max_size", 8, "most keyframes held", low=2, high=64),
    ParamSpec("keyframes.min_translation_ratio", 0.05, "camera motion / scene depth that makes a new "
              "keyframe", low=1e-6, high=10.0),
    ParamSpec("keyframes.min_rotation_deg", 5.0, "rotation (deg) that makes a new keyframe", low=1e-6, high=180.0),
    ParamSpec("keyframes.eviction", "oldest", "which keyframe goes when the buffer is full",
              choices=("oldest", "redundant")),
    ParamSpec("keyframes.pace_max_scale", 2.0, "while keyframes come faster than one inference, the "
              "keyframe thresholds grow up to this factor (1.0: off)", low=1.0, high=10.0),
    ParamSpec("views.n_views", 5, "views per inference: the reference keyframe and up to n_views - 1 "
              "sources", low=2, high=16),
    ParamSpec("views.min_sources", 1, "keyframes with fewer selected sources are skipped", low=1, high=15),
    ParamSpec("views.min_score", 1e-3, "sources with a view score at or below this are not used",
              low=0.0, high=1.0),
    ParamSpec("views.selection", "buffer", "source choice: buffer (pose distance around an optimal baseline "
              "relative to the scene depth, small rotation) or score (MVSNet's triangulation-angle score)",
              choices=("buffer", "score")),
    ParamSpec("views.future_keyframes", 0, "keyframes after the reference to wait for, so that its sources can "
              "come from both sides of it (adds that many keyframe intervals to the latency; 0: the "
              "reference is processed as it arrives)", low=0, high=8),
    ParamSpec("views.future_wait_s", 3.0, "longest a reference waits for its future keyframes (s); then it "
              "is processed with the sources it has", low=0.0, high=60.0),
    ParamSpec("image.transport", "raw", "raw: sensor_msgs/Image on `image`; compressed: "
              "sensor_msgs/CompressedImage (jpeg/png) on `<image>/compressed`, as image_transport names it",
              choices=("raw", "compressed")),
    ParamSpec("depth.mode", "auto", "auto: the range of each inference is triangulated from features with the "
              "poses (then the last depth maps, then [depth.min, depth.max]); fixed: search [depth.min, "
              "depth.max]; maps: estimate the range from the last depth maps inside that envelope",
              choices=("auto", "fixed", "maps")),
    ParamSpec("depth.min", 0.1, "smallest depth searched (m); the envelope in auto / maps mode", low=1e-6, high=1e9),
    ParamSpec("depth.max", 1000.0, "largest depth searched (m); the envelope in auto / maps mode",
              low=1e-6, high=1e9),
    ParamSpec("depth.margin", 0.2, "auto / maps mode: relative widening of the range from the maps",
              low=0.0, high=0.99),
    ParamSpec("depth.history", 3, "auto / maps mode: number of past depth maps the range spans", low=1, high=100),
    ParamSpec("depth.low_percentile", 2.0, "auto / maps mode: lower percentile of a map's depths",
              low=0.0, high=49.9),
    ParamSpec("depth.high_percentile", 98.0, "auto / maps mode: upper percentile of a map's depths",
              low=50.1, high=100.0),
    ParamSpec("depth.min_confidence", 0.3, "confidence a pixel needs to count in the range and saturation "
              "checks", low=0.0, high=0.99),
    ParamSpec("depth.saturation_fraction", 0.1, "share of confident pixels within 2 % of a range bound that "
              "counts as saturated (warned, counted; auto / maps mode push that bound out)", low=0.001, high=0.99),
    ParamSpec("depth.features.max_features", 1000, "auto mode: ORB features per keyframe", low=10, high=100000),
    ParamSpec("depth.features.min_points", 15, "auto mode: fewest triangulated points that set the range",
              low=3, high=100000),
    ParamSpec("depth.features.min_parallax_deg", 0.5, "auto mode: smallest ray angle of a triangulated point "
              "(deg)", low=0.01, high=45.0),
    ParamSpec("depth.features.margin", 0.5, "auto mode: the 2nd percentile of the point depths is divided by "
              "1 + margin for the near bound", low=0.0, high=10.0),
    ParamSpec("depth.features.far_margin", 0.5, "auto mode: the 98th percentile of the point depths is "
              "multiplied by 1 + far_margin for the far bound", low=0.0, high=10.0),
    ParamSpec("model.weights", "", "checkpoint path; empty: the shipped weights"),
    ParamSpec("model.device", "cpu", "torch device, e.g. cpu, cuda, cuda:1"),
    ParamSpec("model.dtype", "fp32", "fp32, or fp16 / bf16 on CUDA", choices=("fp32", "fp16", "bf16")),
    ParamSpec("model.max_memory_mb", 2048.0, "peak memory budget of one inference (MB); the largest "
              "resolution predicted to fit is used", low=1.0, high=1e7),
    ParamSpec("model.inference_hw", [0, 0], "fixed inference size [H, W] (multiples of 8); [0, 0]: "
              "chosen by the memory planner"),
    ParamSpec("model.max_dim", 0, "planner: cap of the long side (px); 0: the image's size", low=0, high=100000),
    ParamSpec("model.plan_image_hw", [480, 640], "image size [H, W] assumed by the start-up memory "
              "check (the plan is redone for the real images)"),
    ParamSpec("model.num_threads", 0, "torch CPU threads; 0: torch's default", low=0, high=1024),
    ParamSpec("model.measure_memory", False, "measure each inference's peak on CPU too (slow; CUDA "
              "always measures)"),
    ParamSpec("points.enabled", True, "publish the points topic"),
    ParamSpec("points.stride", 1, "keep every stride-th pixel in rows and columns", low=1, high=64, dynamic=True),
    ParamSpec("points.min_confidence", 0.5, "pixels at or below this confidence give no point",
              low=0.0, high=0.99, dynamic=True),
    ParamSpec("map.enabled", False, "publish map_points: fused, voxel-downsampled, bounded"),
    ParamSpec("map.voxel_size", 0.05, "map voxel edge (m)", low=1e-6, high=1e6),
    ParamSpec("map.max_voxels", 200000, "most voxels kept (least recently updated go first)", low=1, high=100000000),
    ParamSpec("map.min_consistent", 1, "sources a pixel must agree with to enter the map", low=0, high=15),
    ParamSpec("map.geo_pixel", 1.0, "consistency: largest reprojection error (px)", low=1e-6, high=100.0),
    ParamSpec("map.geo_depth", 0.01, "consistency: largest relative depth difference", low=1e-6, high=1.0),
    ParamSpec("map.publish_every", 1, "publish map_points after every n-th depth map", low=1, high=10000),
    ParamSpec("diagnostics.period_s", 1.0, "period of /diagnostics (s)", low=0.01, high=3600.0),
    ParamSpec("diagnostics.silence_s", 5.0, "when inputs arrive but no depth was published for this long "
              "(s), warn with the reason", low=0.1, high=3600.0),
    ParamSpec("diagnostics.stale_s", 3.0, "an input that was arriving and then not for this long (s) is stale: "
              "/diagnostics WARN and one warning", low=0.01, high=3600.0),
    ParamSpec("log_throttle_s", 5.0, "shortest interval between two warnings of one kind (s)",
              low=0.0, high=3600.0),
)
SPEC_BY_NAME: dict[str, ParamSpec] = {s.name: s for s in SPECS}
DYNAMIC: frozenset[str] = frozenset(s.name for s in SPECS if s.dynamic)


@dataclass(frozen=True)
class NodeConfig:
    """Validated parameters of the node (see :data:`SPECS` for each meaning).

    ``inference_hw`` and ``max_dim`` are None when the planner decides; ``body_T_cam`` is (4, 4).
    """

    pose_type: str
    body_T_cam: np.ndarray
    pose_tolerance_ns: int
    max_pending: int
    max_wait_s: float
    reset_after: int
    max_speed_mps: float
    max_angular_speed_dps: float
    max_pixels: int
    mono16_max: int
    image_transport: str
    input_reliability: str
    input_depth: int
    output_reliability: str
    output_depth: int
    keyframes_max_size: int
    min_translation_ratio: float
    min_rotation_deg: float
    eviction: str
    pace_max_scale: float
    n_views: int
    min_sources: int
    min_score: float
    selection: str
    future_keyframes: int
    future_wait_s: float
    depth_range: DepthRangeConfig
    features: FeatureRangeConfig
    weights: str | None
    device: str
    dtype: str
    max_memory_mb: float
    inference_hw: tuple[int, int] | None
    max_dim: int | None
    plan_image_hw: tuple[int, int]
    num_threads: int
    measure_memory: bool
    points_enabled: bool
    points_stride: int
    points_min_confidence: float
    map_enabled: bool
    map_voxel_size: float
    map_max_voxels: int
    map_fusion: FusionConfig
    map_publish_every: int
    diagnostics_period_s: float
    silence_s: float
    stale_s: float
    log_throttle_s: float


def defaults() -> dict[str, Any]:
    """Default value of every parameter (a fresh dict)."""
    return {s.name: (list(s.default) if isinstance(s.default, list) else s.default) for s in SPECS}


def _check_value(spec: ParamSpec, value: Any) -> Any:
    """Type and range check of one value; returns it in its canonical Python type."""
    d = spec.default
    name = spec.name
    if isinstance(d, bool):
        if not isinstance(value, (bool, np.bool_)):
            raise ConfigError(f"parameter {name} must be true or false, got {value!r}")
        return bool(value)
    if isinstance(d, int):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            raise ConfigError(f"parameter {name} must be an integer, got {value!r}")
        value = int(value)
    elif isinstance(d, float):
        if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
            raise ConfigError(f"parameter {name} must be a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(f"parameter {name} must be finite, got {value}")
    elif isinstance(d, str):
        if not isinstance(value, str):
            raise ConfigError(f"parameter {name} must be a string, got {value!r}")
    elif isinstance(d, list):
        if isinstance(value, (str, bytes)) or not isinstance(value, Sequence | np.ndarray):
            raise ConfigError(f"parameter {name} must be a list like {d}, got {value!r}")
        value = list(value)
        if len(value) != len(d):
            raise ConfigError(f"parameter {name} needs {len(d)} values like {d}, got {value}")
        want_int = isinstance(d[0], int)
        for v in value:
            ok = isinstance(v, (int, np.integer)) if want_int else isinstance(v, (int, float, np.floating, np.integer))
            if isinstance(v, bool) or not ok or not math.isfinite(float(v)):
                kind = "integers" if want_int else "finite numbers"
                raise ConfigError(f"parameter {name} must hold {kind}, got {value}")
        value = [int(v) for v in value] if want_int else [float(v) for v in value]
    if spec.choices is not None and value not in spec.choices:
        raise ConfigError(f"parameter {name} must be one of {list(spec.choices)}, got {value!r}")
    if spec.low is not None and value < spec.low:
        raise ConfigError(f"parameter {name} must be >= {spec.low:g}, got {value}")
    if spec.high is not None and value > spec.high:
        raise ConfigError(f"parameter {name} must be <= {spec.high:g}, got {value}")
    return value


def _hw(name: str, hw: list[int], allow_zero: bool) -> tuple[int, int] | None:
    if allow_zero and hw == [0, 0]:
        return None
    if min(hw) < 16:
        zero = " or [0, 0] to let the planner choose" if allow_zero else ""
        raise ConfigError(f"parameter {name} must be [H, W] with both >= 16{zero}, got {hw}")
    if allow_zero and (hw[0] % 8 or hw[1] % 8):
        raise ConfigError(f"parameter {name} must be multiples of 8 (the network's coarsest stride), got {hw}")
    return int(hw[0]), int(hw[1])


def config_from_values(values: Mapping[str, Any]) -> NodeConfig:
    """Validate parameter values (names as in :data:`SPECS`; missing names take their default).

    Raises:
        ConfigError: unknown name, wrong type, out of range, or inconsistent values, with a reason.
    """
    unknown = sorted(set(values) - set(SPEC_BY_NAME) - ROS_PARAMETERS)
    if unknown:
        raise ConfigError(f"unknown zipmvs_node parameters {unknown}; see config/zipmvs.yaml for the names")
    v = defaults()
    for name, value in values.items():
        if name in SPEC_BY_NAME:
            v[name] = _check_value(SPEC_BY_NAME[name], value)
    try:
        body_T_cam = extrinsic_from_params(v["body_T_camera.xyz"], v["body_T_camera.quat_xyzw"])
    except InputError as err:
        raise ConfigError(f"parameters body_T_camera.*: {err}") from err
    if v["views.min_sources"] > v["views.n_views"] - 1:
        raise ConfigError(f"parameter views.min_sources ({v['views.min_sources']}) must be <= views.n_views - 1 "
                          f"({v['views.n_views'] - 1})")
    if v["views.future_keyframes"] >= v["keyframes.max_size"]:
        raise ConfigError(f"parameter views.future_keyframes ({v['views.future_keyframes']}) must be < "
                          f"keyframes.max_size ({v['keyframes.max_size']}): the reference must still be held")
    if v["views.n_views"] > v["keyframes.max_size"]:
        raise ConfigError(f"parameter views.n_views ({v['views.n_views']}) must be <= keyframes.max_size "
                          f"({v['keyframes.max_size']}): sources are chosen among the keyframes")
    if v["map.min_consistent"] > v["views.n_views"] - 1:
        raise ConfigError(f"parameter map.min_consistent ({v['map.min_consistent']}) must be <= views.n_views - 1")
    device = v["model.device"].strip()
    if not (device == "cpu" or device == "cuda" or (device.startswith("cuda:") and device[5:].isdigit())):
        raise ConfigError(f"parameter model.device must be cpu, cuda or cuda:N, got {device!r}")
    if v["model.dtype"] != "fp32" and not device.startswith("cuda"):
        raise ConfigError(f"parameter model.dtype {v['model.dtype']} needs a CUDA device; use fp32 on {device}")
    try:
        depth_range = DepthRangeConfig(
            mode=v["depth.mode"], depth_min=v["depth.min"], depth_max=v["depth.max"], margin=v["depth.margin"],
            low_percentile=v["depth.low_percentile"], high_percentile=v["depth.high_percentile"],
            history=v["depth.history"], min_confidence=v["depth.min_confidence"],
            min_ratio=min(1.2, v["depth.max"] / v["depth.min"]) if v["depth.max"] > v["depth.min"] else 1.2,
            saturation_fraction=v["depth.saturation_fraction"],
        )
        features = FeatureRangeConfig(max_features=v["depth.features.max_features"],
                                      min_points=v["depth.features.min_points"],
                                      min_parallax_deg=v["depth.features.min_parallax_deg"],
                                      margin=v["depth.features.margin"],
                                      far_margin=v["depth.features.far_margin"])
        fusion = FusionConfig(conf_threshold=v["points.min_confidence"], geo_pixel=v["map.geo_pixel"],
                              geo_depth=v["map.geo_depth"], min_consistent=v["map.min_consistent"])
    except ConfigError as err:
        raise ConfigError(f"parameters depth.* / map.*: {err}") from err
    return NodeConfig(
        pose_type=v["pose_type"],
        body_T_cam=body_T_cam,
        pose_tolerance_ns=int(round(v["sync.pose_tolerance_s"] * 1e9)),
        max_pending=v["sync.max_pending"],
        max_wait_s=v["sync.max_wait_s"],
        reset_after=v["sync.reset_after"],
        max_speed_mps=v["pose_jump.max_speed_mps"],
        max_angular_speed_dps=v["pose_jump.max_angular_speed_dps"],
        max_pixels=v["input.max_pixels"],
        mono16_max=v["image.mono16_max"],
        image_transport=v["image.transport"],
        input_reliability=v["input_qos.reliability"],
        input_depth=v["input_qos.depth"],
        output_reliability=v["output_qos.reliability"],
        output_depth=v["output_qos.depth"],
        keyframes_max_size=v["keyframes.max_size"],
        min_translation_ratio=v["keyframes.min_translation_ratio"],
        min_rotation_deg=v["keyframes.min_rotation_deg"],
        eviction=v["keyframes.eviction"],
        pace_max_scale=v["keyframes.pace_max_scale"],
        n_views=v["views.n_views"],
        min_sources=v["views.min_sources"],
        min_score=v["views.min_score"],
        selection=v["views.selection"],
        future_keyframes=v["views.future_keyframes"],
        future_wait_s=v["views.future_wait_s"],
        depth_range=depth_range,
        features=features,
        weights=v["model.weights"] or None,
        device=device,
        dtype=v["model.dtype"],
        max_memory_mb=v["model.max_memory_mb"],
        inference_hw=_hw("model.inference_hw", v["model.inference_hw"], allow_zero=True),
        max_dim=v["model.max_dim"] or None,
        plan_image_hw=_hw("model.plan_image_hw", v["model.plan_image_hw"], allow_zero=False),  # type: ignore[arg-type]
        num_threads=v["model.num_threads"],
        measure_memory=v["model.measure_memory"],
        points_enabled=v["points.enabled"],
        points_stride=v["points.stride"],
        points_min_confidence=v["points.min_confidence"],
        map_enabled=v["map.enabled"],
        map_voxel_size=v["map.voxel_size"],
        map_max_voxels=v["map.max_voxels"],
        map_fusion=fusion,
        map_publish_every=v["map.publish_every"],
        diagnostics_period_s=v["diagnostics.period_s"],
        silence_s=v["diagnostics.silence_s"],
        stale_s=v["diagnostics.stale_s"],
        log_throttle_s=v["log_throttle_s"],
    )


def descriptor(spec: ParamSpec) -> ParameterDescriptor:
    """ParameterDescriptor of a spec: description, range / allowed values, read-only unless dynamic."""
    desc = ParameterDescriptor(name=spec.name, description=spec.description, read_only=not spec.dynamic)
    if spec.choices is not None:
        desc.additional_constraints = "one of: " + ", ".join(spec.choices)
    is_number = isinstance(spec.default, (int, float)) and not isinstance(spec.default, bool)
    if is_number and spec.low is not None and spec.high is not None:
        if isinstance(spec.default, int):
            desc.integer_range = [IntegerRange(from_value=int(spec.low), to_value=int(spec.high), step=1)]
        else:
            desc.floating_point_range = [FloatingPointRange(from_value=float(spec.low), to_value=float(spec.high),
                                                            step=0.0)]
    return desc


def declare_node_parameters(node: Node) -> NodeConfig:
    """Declare every parameter on ``node`` (overrides from the params file / -p apply) and validate.

    Raises:
        ConfigError: a value has the wrong type, is out of range or inconsistent, or an override
            (``-p``, params file) names no parameter of the node (the message names it).
    """
    check_overrides(getattr(node, "_parameter_overrides", None) or {})
    for spec in SPECS:
        try:
            node.declare_parameter(spec.name, spec.default, descriptor(spec))
        except InvalidParameterTypeException as err:
            kind = type(spec.default).__name__
            raise ConfigError(f"parameter {spec.name} must be of type {kind} like {spec.default!r} "
                              f"(write 1.0, not 1, for a float): {err}") from err
        except InvalidParameterValueException as err:
            raise ConfigError(f"parameter {spec.name} is out of range: {err}") from err
    return config_from_values(current_values(node))


def check_overrides(names: Sequence[str] | Mapping[str, Any]) -> None:
    """Refuse overrides that name no parameter (a typo would otherwise be ignored silently).

    Raises:
        ConfigError: naming each unknown name and the closest known one.
    """
    unknown = sorted(n for n in names if n not in SPEC_BY_NAME and n not in ROS_PARAMETERS
                     and not n.startswith("qos_overrides."))
    if not unknown:
        return
    hints = []
    for name in unknown:
        close = difflib.get_close_matches(name, list(SPEC_BY_NAME), n=1)
        hints.append(f"{name!r}" + (f" (did you mean {close[0]!r}?)" if close else ""))
    raise ConfigError(f"unknown zipmvs_node parameter(s) {', '.join(hints)}; every name is in config/zipmvs.yaml")


def current_values(node: Node) -> dict[str, Any]:
    """Current values of this module's parameters on ``node``."""
    return {s.name: node.get_parameter(s.name).value for s in SPECS}


def validate_changes(node: Node, changes: Sequence[Parameter]) -> tuple[SetParametersResult, NodeConfig | None]:
    """Check run-time changes: (result for rclpy, the new config when accepted)."""
    values = current_values(node)
    for p in changes:
        if p.name in SPEC_BY_NAME:
            values[p.name] = p.value
    try:
        config = config_from_values(values)
    except ConfigError as err:
        return SetParametersResult(successful=False, reason=str(err)), None
    return SetParametersResult(successful=True), config
