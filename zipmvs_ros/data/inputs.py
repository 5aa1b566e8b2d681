"""Inputs of the offline reconstruction: detect what a path holds and load it as posed Frames.

Three kinds of input are recognised from their contents (:func:`detect_input_kind`):

* a rosbag2 bag directory (``metadata.yaml`` + storage files),
* a bare ``.mcap`` file (e.g. copied out of a bag directory),
* an MVSNet / DTU scene folder (``images/``, ``cams/``, ``pair.txt``; see
  :mod:`zipmvs_ros.data.mvsnet_format`).

Bags are read with :mod:`zipmvs_ros.data.bags` (no rclpy). Each image on the image topic becomes
a Frame when the bag has a CameraInfo at or before its stamp (the first one is used for images
that come earlier) and a pose that brackets its stamp: an exact stamp match, or an interpolation
(:class:`zipmvs_ros.core.poses.PoseBuffer`) between two samples at most ``pose_tolerance_ns``
apart. Images with lens distortion are undistorted (:mod:`zipmvs_ros.core.rectify`). The pose
topic must give the pose of the camera *optical* frame (``world_T_cam``, REP 103: x right,
y down, z forward) in the world frame, as PoseStamped, PoseWithCovarianceStamped, Odometry or
TransformStamped.

The depth range comes, in this order, from the ``depth_min`` / ``depth_max`` arguments, the
bag's sequence information (:func:`zipmvs_ros.data.bags.read_sequence_info`) or the MVSNet
camera files; for a bag with none of these (a real robot's bag) a ``range_estimator`` callback
finds them from the frames (the offline pipeline triangulates features), else it is refused with a
message naming the options to pass. A CompressedImage that does not decode is skipped with a warning.
"""
from __future__ import annotations

import enum
import logging
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from zipmvs_ros.errors import BagError, InputError
from zipmvs_ros.core.frame import Frame
from zipmvs_ros.core.poses import PoseBuffer, quat_to_rotmat
from zipmvs_ros.core.rectify import CameraModel, Roi, UndistorterCache
from zipmvs_ros.data.bags import (
    INFO_TOPIC,
    BagInfo,
    DamagePlan,
    image_from_msg,
    iter_bag_messages,
    plan_damaged,
    read_bag_info,
    read_sequence_info,
    stamp_to_ns,
)
from zipmvs_ros.data.mvsnet_format import load_mvsnet_scene

LOG = logging.getLogger(__name__)

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
CAMERA_INFO_TYPE = "sensor_msgs/msg/CameraInfo"
POSE_TYPES = (
    "geometry_msgs/msg/PoseStamped",
    "geometry_msgs/msg/PoseWithCovarianceStamped",
    "nav_msgs/msg/Odometry",
    "geometry_msgs/msg/TransformStamped",
)
DEPTH_TYPE = "sensor_msgs/msg/Image"
#: Finds per-frame (d_min, d_max) for a bag that records no depth range.
RangeEstimator = Callable[[list[Frame]], list[tuple[float, float]]]


class InputKind(str, enum.Enum):
    """What an INPUT path holds."""

    BAG = "rosbag2"
    MCAP = "mcap"
    MVSNET = "mvsnet"


@dataclass(frozen=True)
class BagTopics:
    """Topic names read from a bag.

    Attributes:
        image: sensor_msgs/Image (rgb8, bgr8, rgba8, bgra8, mono8) or CompressedImage.
        camera_info: sensor_msgs/CameraInfo of that image.
        pose: pose of the camera optical frame in the world (see the module docstring).
        depth_gt: optional ground-truth depth (32FC1, NaN invalid); used when the bag has it.
        info: std_msgs/String JSON sequence information (depth range) written by zipmvs tools.
    """

    image: str = "/camera/image_raw"
    camera_info: str = "/camera/camera_info"
    pose: str = "/camera/pose"
    depth_gt: str | None = "/camera/depth_gt"
    info: str = INFO_TOPIC


@dataclass
class SceneInput:
    """A loaded INPUT.

    Attributes:
        path: the INPUT path as given.
        kind: what it is.
        frames: the posed images, in input order; ``frame.name`` is the output id.
        depth_ranges: (d_min, d_max) per frame, scene units.
        pairs: per frame index, its ranked sources [(index, score), ...] best first (from
            pair.txt); None when the input has no view selection (bags).
        world_frame: frame id the poses are expressed in ("world" for MVSNet folders).
        depth_range_origin: where the depth range came from (for the summary).
        damage: damaged chunks left out of a bag (``skip_damaged``; none otherwise).
    """

    path: Path
    kind: InputKind
    frames: list[Frame]
    depth_ranges: list[tuple[float, float]]
    pairs: list[list[tuple[int, float]]] | None = None
    world_frame: str = "world"
    depth_range_origin: str = ""
    damage: DamagePlan = DamagePlan()

    @property
    def names(self) -> list[str]:
        """Output ids of the frames, in order."""
        return [f.name for f in self.frames]

    @property
    def has_depth_gt(self) -> bool:
        """True when every frame carries ground-truth depth."""
        return bool(self.frames) and all(f.depth_gt is not None for f in self.frames)


def detect_input_kind(path: str | Path) -> InputKind:
    """Tell from its contents whether ``path`` is a rosbag2 bag, a bare .mcap or an MVSNet folder.

    Raises:
        InputError: the path does not exist or holds none of the three.
    """
    p = Path(path)
    if not p.exists():
        raise InputError(f"input {p} does not exist; give a rosbag2 bag directory, an .mcap file "
                         "or an MVSNet folder (images/, cams/, pair.txt)")
    if p.is_file():
        if p.name == "metadata.yaml":
            return InputKind.BAG
        if p.suffix == ".mcap":
            return InputKind.MCAP
        raise InputError(f"input {p} is a file but not an .mcap file; give a rosbag2 bag directory, "
                         "an .mcap file or an MVSNet folder")
    if (p / "metadata.yaml").is_file():
        return InputKind.BAG
    has_images, has_cams = (p / "images").is_dir(), (p / "cams").is_dir()
    if (p / "pair.txt").is_file() or (has_images and has_cams):
        missing = [n for n, ok in (("images/", has_images), ("cams/", has_cams),
                                   ("pair.txt", (p / "pair.txt").is_file())) if not ok]
        if missing:
            raise InputError(f"{p} looks like an MVSNet folder but lacks {', '.join(missing)}")
        return InputKind.MVSNET
    mcaps = sorted(p.glob("*.mcap"))
    if len(mcaps) == 1:
        return InputKind.MCAP
    raise InputError(
        f"cannot tell what {p} is: no metadata.yaml (rosbag2 bag), no single .mcap file, no "
        "images/ + cams/ + pair.txt (MVSNet folder)")


def _check_range(depth_min: float | None, depth_max: float | None) -> tuple[float, float] | None:
    """Validate an optional user depth range (both or neither)."""
    if depth_min is None and depth_max is None:
        return None
    if depth_min is None or depth_max is None:
        raise InputError("give both --depth-min and --depth-max, or neither")
    lo, hi = float(depth_min), float(depth_max)
    if not (np.isfinite(lo) and np.isfinite(hi) and 0.0 < lo < hi):
        raise InputError(f"need 0 < depth_min < depth_max, got {depth_min}, {depth_max}")
    return lo, hi


# --------------------------------------------------------------------------------------------
# MVSNet folders
# --------------------------------------------------------------------------------------------


def load_mvsnet_input(path: str | Path, depth_min: float | None = None, depth_max: float | None = None,
                      with_depth: bool = True) -> SceneInput:
    """Load an MVSNet scene folder; pair.txt ids become frame indices.

    Args:
        path: the folder.
        depth_min, depth_max: override the camera files' depth ranges (both or neither).
        with_depth: attach ground-truth depth (depth_gt/ or depth/) when present.
    """
    user_range = _check_range(depth_min, depth_max)
    frames, ranges, pairs_by_id = load_mvsnet_scene(path, load_depth=with_depth)
    if not frames:
        raise InputError(f"{path}: pair.txt lists no views")
    index = {int(f.name): i for i, f in enumerate(frames)}
    pairs: list[list[tuple[int, float]]] = []
    for f in frames:
        ranked = []
        for vid, score in pairs_by_id.get(int(f.name), []):
            if vid not in index:
                raise InputError(f"{path}/pair.txt: view {f.name} lists source {vid}, which is not a view")
            if index[vid] != index[int(f.name)]:
                ranked.append((index[vid], float(score)))
        pairs.append(ranked)
    origin = "cams/*_cam.txt"
    if user_range is not None:
        ranges = [user_range] * len(frames)
        origin = "options"
    return SceneInput(path=Path(path), kind=InputKind.MVSNET, frames=frames, depth_ranges=list(ranges),
                      pairs=pairs, world_frame="world", depth_range_origin=origin)


# --------------------------------------------------------------------------------------------
# bags
# --------------------------------------------------------------------------------------------


def decode_image(msg: Any, msgtype: str) -> np.ndarray:
    """sensor_msgs/Image (rgb8, bgr8, rgba8, bgra8, mono8) or CompressedImage -> (H, W, 3) uint8 RGB."""
    if msgtype.endswith("CompressedImage"):
        raw = np.frombuffer(bytes(np.asarray(msg.data, dtype=np.uint8)), dtype=np.uint8)
        bgr = cv2.imdecode(raw, cv2.IMREAD_COLOR)
        if bgr is None:
            raise InputError(f"cannot decode a CompressedImage of format {msg.format!r}")
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    encoding = str(msg.encoding).lower()
    if encoding in ("rgb8", "bgr8"):
        return image_from_msg(msg)
    channels = {"mono8": 1, "8uc1": 1, "rgba8": 4, "bgra8": 4}.get(encoding)
    if channels is None:
        raise InputError(f"unsupported image encoding {msg.encoding!r}; use rgb8, bgr8, rgba8, bgra8, "
                         "mono8 or a CompressedImage topic")
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    raw = np.asarray(msg.data, dtype=np.uint8).reshape(-1)
    if raw.size < h * step or step < w * channels:
        raise InputError(f"Image data has {raw.size} bytes, expected height*step = {h}*{step}")
    pix = raw[: h * step].reshape(h, step)[:, : w * channels].reshape(h, w, channels)
    if channels == 1:
        return np.ascontiguousarray(np.repeat(pix, 3, axis=2))
    rgb = pix[:, :, :3] if encoding == "rgba8" else pix[:, :, 2::-1]
    return np.ascontiguousarray(rgb)


def pose_matrix(msg: Any, msgtype: str) -> np.ndarray:
    """A pose message (see :data:`POSE_TYPES`) -> (4, 4) float64 world_T_cam."""
    if msgtype.endswith("TransformStamped"):
        tr = msg.transform
        pos, rot = tr.translation, tr.rotation
    else:
        pose = msg.pose
        while hasattr(pose, "pose"):  # Odometry -> PoseWithCovariance -> Pose
            pose = pose.pose
        pos, rot = pose.position, pose.orientation
    T = np.eye(4)
    T[:3, :3] = quat_to_rotmat(np.array([rot.x, rot.y, rot.z, rot.w], dtype=np.float64))
    T[:3, 3] = [pos.x, pos.y, pos.z]
    return T


def camera_model(msg: Any) -> CameraModel:
    """sensor_msgs/CameraInfo -> :class:`CameraModel` (intrinsics, distortion, ROI, binning)."""
    roi = msg.roi
    return CameraModel(
        K=np.asarray(msg.k, dtype=np.float64).reshape(3, 3), D=np.asarray(msg.d, dtype=np.float64),
        distortion_model=str(msg.distortion_model), width=int(msg.width), height=int(msg.height),
        binning_x=int(msg.binning_x), binning_y=int(msg.binning_y),
        roi=Roi(int(roi.x_offset), int(roi.y_offset), int(roi.height), int(roi.width), bool(roi.do_rectify)),
    )


def _check_topic(info: BagInfo, path: Path, topic: str, types: tuple[str, ...], option: str) -> None:
    have = {name: t.msgtype for name, t in info.topics.items()}
    if topic not in have:
        listing = ", ".join(f"{n} ({t})" for n, t in sorted(have.items())) or "none"
        raise BagError(f"bag {path} has no topic {topic}; pass {option} with one of its topics: {listing}")
    if have[topic] not in types:
        raise BagError(f"topic {topic} in {path} is {have[topic]}; {option} needs one of {', '.join(types)}")


def _bag_depth_range(path: Path, topics: BagTopics) -> tuple[float, float] | None:
    """Depth range from the bag's zipmvs sequence information, None when it has none."""
    seq = read_sequence_info(path, topics.info)
    if "depth_min" in seq and "depth_max" in seq:
        return _check_range(seq["depth_min"], seq["depth_max"])
    return None


def load_bag_input(path: str | Path, topics: BagTopics = BagTopics(), depth_min: float | None = None,
                   depth_max: float | None = None, stride: int = 1, max_frames: int | None = None,
                   pose_tolerance_ns: int = 200_000_000, with_depth: bool = True,
                   range_estimator: RangeEstimator | None = None, skip_damaged: bool = False) -> SceneInput:
    """Load the posed images of a rosbag2 bag directory or bare .mcap file.

    Args:
        path: bag directory, metadata.yaml or .mcap file.
        topics: topic names (see :class:`BagTopics`).
        depth_min, depth_max: the scene's depth range; required when the bag carries no
            sequence information (any bag not written by zipmvs tools).
        stride: use every ``stride``-th image (>= 1).
        max_frames: stop after this many frames (None: all).
        pose_tolerance_ns: largest gap between two pose samples that is interpolated (>= 0).
        with_depth: attach ground-truth depth from ``topics.depth_gt`` when the bag has it.
        range_estimator: finds the depth ranges from the frames when neither the options nor the
            bag give one (None: such a bag is refused).
        skip_damaged: leave out chunks whose CRC does not match (warned, in ``damage``) instead
            of refusing the bag.

    Returns:
        A :class:`SceneInput` with frames named ``00000000``, ``00000001``, ... in stamp order.

    Raises:
        BagError: unreadable bag, missing or mistyped topics; DamagedBagError: a damaged chunk
            (naming its byte and time range) unless ``skip_damaged``.
        InputError: no depth range, fewer than two usable frames, bad options.
    """
    p = Path(path)
    if stride < 1:
        raise InputError(f"stride must be >= 1, got {stride}")
    if max_frames is not None and max_frames < 2:
        raise InputError(f"max_frames must be >= 2, got {max_frames}")
    user_range = _check_range(depth_min, depth_max)
    info = read_bag_info(p)
    damage = plan_damaged(p, skip_damaged)
    _check_topic(info, p, topics.image, IMAGE_TYPES, "--image-topic")
    _check_topic(info, p, topics.camera_info, (CAMERA_INFO_TYPE,), "--camera-info-topic")
    _check_topic(info, p, topics.pose, POSE_TYPES, "--pose-topic")
    depth_topic = topics.depth_gt if with_depth and topics.depth_gt in info.topics else None
    if depth_topic is not None and info.topics[depth_topic].msgtype != DEPTH_TYPE:
        LOG.warning("ignoring %s: it is %s, not a depth image", depth_topic, info.topics[depth_topic].msgtype)
        depth_topic = None
    bag_range = _bag_depth_range(p, topics)
    if user_range is not None:
        drange, origin = user_range, "options"
    elif bag_range is not None:
        drange, origin = bag_range, f"bag sequence info ({topics.info})"
    elif range_estimator is not None:
        drange, origin = None, "estimated from the images (triangulated features)"
    else:
        raise InputError(f"bag {p} carries no depth range (no {topics.info} sequence info); pass "
                         "--depth-min and --depth-max in the bag's units (metres), e.g. the nearest and "
                         "farthest distance the camera sees")

    wanted = [topics.image, topics.camera_info, topics.pose] + ([depth_topic] if depth_topic else [])
    images: list[tuple[int, Any, str]] = []
    infos: list[tuple[int, Any]] = []
    depths: dict[int, Any] = {}
    poses = PoseBuffer(max_len=10_000_000, reorder_window_ns=2**62)
    world_frames: set[str] = set()
    n_seen = 0
    for m in iter_bag_messages(p, wanted, exclude=damage.exclude):
        if m.topic == topics.image:
            if n_seen % stride == 0:
                images.append((stamp_to_ns(m.msg.header.stamp), m.msg, m.msgtype))
            n_seen += 1
        elif m.topic == topics.camera_info:
            infos.append((stamp_to_ns(m.msg.header.stamp), m.msg))
        elif m.topic == topics.pose:
            poses.add(stamp_to_ns(m.msg.header.stamp), pose_matrix(m.msg, m.msgtype))
            world_frames.add(str(m.msg.header.frame_id))
        else:
            depths[stamp_to_ns(m.msg.header.stamp)] = m.msg
    if not infos:
        raise BagError(f"bag {p} has no message on {topics.camera_info}")
    infos.sort(key=lambda item: item[0])
    info_stamps = [s for s, _ in infos]
    images.sort(key=lambda item: item[0])

    undistorters = UndistorterCache()
    frames: list[Frame] = []
    skipped = 0
    for stamp, msg, msgtype in images:
        if max_frames is not None and len(frames) >= max_frames:
            break
        T = poses.interpolate(stamp, pose_tolerance_ns)
        if T is None:
            skipped += 1
            continue
        k = int(np.searchsorted(info_stamps, stamp, side="right")) - 1
        cam = camera_model(infos[max(k, 0)][1])
        try:
            decoded = decode_image(msg, msgtype)
        except InputError as err:
            if not msgtype.endswith("CompressedImage"):
                raise
            LOG.warning("image at %d ns on %s skipped: %s", stamp, topics.image, err)
            continue
        rgb, K = undistorters.get(cam)(decoded)
        depth = None
        if depth_topic is not None and stamp in depths:
            depth = image_from_msg(depths[stamp])
            if depth.shape != rgb.shape[:2]:
                LOG.debug("ignoring %s at %d ns: %s != image %s", depth_topic, stamp, depth.shape, rgb.shape[:2])
                depth = None
        frames.append(Frame(image=rgb, K=K, world_T_cam=T, stamp_ns=stamp,
                            frame_id=str(msg.header.frame_id) or "camera_optical_frame",
                            name=f"{len(frames):08d}", depth_gt=depth))
    if skipped:
        LOG.warning("%d image(s) on %s had no pose on %s within %.3f s and were skipped", skipped,
                    topics.image, topics.pose, pose_tolerance_ns / 1e9)
    if len(frames) < 2:
        raise InputError(f"bag {p} gave {len(frames)} usable frame(s) (images with camera_info and a pose "
                         f"on {topics.pose}); need at least 2")
    if len(world_frames) > 1:
        LOG.warning("poses on %s use several frame ids %s; treating them as one world frame",
                    topics.pose, sorted(world_frames))
    world = next((f for f in sorted(world_frames) if f), "world")
    kind = InputKind.BAG if (p / "metadata.yaml").is_file() or p.name == "metadata.yaml" else InputKind.MCAP
    ranges = [drange] * len(frames) if drange is not None else range_estimator(frames)  # type: ignore[misc]
    return SceneInput(path=p, kind=kind, frames=frames, depth_ranges=ranges, pairs=None,
                      world_frame=world, depth_range_origin=origin, damage=damage)


def load_input(path: str | Path, topics: BagTopics = BagTopics(), depth_min: float | None = None,
               depth_max: float | None = None, stride: int = 1, max_frames: int | None = None,
               pose_tolerance_ns: int = 200_000_000, with_depth: bool = True,
               range_estimator: RangeEstimator | None = None, skip_damaged: bool = False) -> SceneInput:
    """Detect the kind of ``path`` and load it (see :func:`load_bag_input`, :func:`load_mvsnet_input`)."""
    kind = detect_input_kind(path)
    if kind is InputKind.MVSNET:
        scene = load_mvsnet_input(path, depth_min, depth_max, with_depth)
        if stride < 1:
            raise InputError(f"stride must be >= 1, got {stride}")
        if stride != 1 or max_frames is not None:
            keep = list(range(0, len(scene.frames), stride))[: max_frames or None]
            scene = subset(scene, keep)
        return scene
    return load_bag_input(path, topics, depth_min, depth_max, stride, max_frames, pose_tolerance_ns, with_depth,
                          range_estimator, skip_damaged)


def subset(scene: SceneInput, keep: list[int]) -> SceneInput:
    """The scene restricted to frame indices ``keep`` (pairs re-indexed, dropped views removed)."""
    if len(keep) < 2:
        raise InputError(f"need at least 2 frames, the selection keeps {len(keep)}")
    new_index = {old: new for new, old in enumerate(keep)}
    pairs = None
    if scene.pairs is not None:
        pairs = [[(new_index[j], s) for j, s in scene.pairs[i] if j in new_index] for i in keep]
    return SceneInput(path=scene.path, kind=scene.kind, frames=[scene.frames[i] for i in keep],
                      depth_ranges=[scene.depth_ranges[i] for i in keep], pairs=pairs,
                      world_frame=scene.world_frame, depth_range_origin=scene.depth_range_origin)
