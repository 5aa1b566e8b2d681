"""rosbag2 (MCAP) bags without rclpy: write camera sequences, read raw or decoded messages.

Everything here uses the pure-Python ``rosbags`` package with the ROS 2 Jazzy type store, so it
runs where ROS is not installed. Messages are the ``rosbags`` dataclasses; their CDR bytes are
what rclpy publishes or deserialises (``rclpy.serialization``).

Bag layout written by :class:`BagWriter`: a directory with ``metadata.yaml`` (rosbag2 version 9)
and one ``.mcap`` file, offered QoS profiles stored per topic (reliable/volatile, keep-last 10 for
data; reliable/transient-local, keep-last 1 for latched topics).

Sequence information (depth range etc.) is stored twice, so readers of bare ``.mcap`` files see it
too: as ``custom_data`` in ``metadata.yaml`` (keys :data:`INFO_CUSTOM_KEY` with the JSON and
``zipmvs.depth_min`` / ``zipmvs.depth_max``) and as one latched ``std_msgs/msg/String`` message
holding the same JSON on :data:`INFO_TOPIC`. :func:`read_sequence_info` reads it back.
"""
from __future__ import annotations

import json
import logging
import shutil
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.rosbag2 import CompressionFormat, CompressionMode, Reader, StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.store import Typestore

from zipmvs_ros.core.camera import invert_pose, validate_intrinsics, validate_pose
from zipmvs_ros.core.image_codec import FORMATS, decode_rgb, encode_rgb
from zipmvs_ros.errors import BagError, InputError


class DamagedBagError(BagError):
    """A bag holds chunks whose checksum does not match (damaged data inside an intact structure)."""
from zipmvs_ros.core.frame import Frame
from zipmvs_ros.core.poses import quat_to_rotmat, rotmat_to_quat
from zipmvs_ros.data.mcap_integrity import McapIntegrity, check_mcap, stamp_chunk_crcs

LOG = logging.getLogger(__name__)

INFO_TOPIC = "/zipmvs/info"
#: Pose message types :meth:`BagWriter.write_frame` can write.
POSE_TYPES = ("PoseStamped", "PoseWithCovarianceStamped", "Odometry")
INFO_CUSTOM_KEY = "zipmvs.info"
# rosbag2 writes "infinite" QoS durations as the largest (sec, nsec) an rmw_time_t holds.
_INFINITE = QosTime(9223372036, 854775807)
_NS = 1_000_000_000


def jazzy_typestore() -> Typestore:
    """The ``rosbags`` type store for ROS 2 Jazzy messages (cached by ``rosbags``)."""
    return get_typestore(Stores.ROS2_JAZZY)


def make_qos(latched: bool = False, depth: int | None = None) -> Qos:
    """Offered QoS profile to store in a bag.

    Args:
        latched: True for reliable + transient-local (late joiners get the last message),
            False for reliable + volatile.
        depth: keep-last depth; default 1 when latched, else 10.
    """
    return Qos(
        QosHistory.KEEP_LAST,
        depth if depth is not None else (1 if latched else 10),
        QosReliability.RELIABLE,
        QosDurability.TRANSIENT_LOCAL if latched else QosDurability.VOLATILE,
        _INFINITE,
        _INFINITE,
        QosLiveliness.AUTOMATIC,
        _INFINITE,
        False,
    )


# --------------------------------------------------------------------------------------------
# Message builders (numpy -> rosbags message objects)
# --------------------------------------------------------------------------------------------


def _check_stamp(stamp_ns: int) -> int:
    if not isinstance(stamp_ns, (int, np.integer)) or int(stamp_ns) < 0:
        raise InputError(f"stamp_ns must be a non-negative integer of nanoseconds, got {stamp_ns!r}")
    return int(stamp_ns)


def make_header(ts: Typestore, stamp_ns: int, frame_id: str) -> Any:
    """std_msgs/Header with ``stamp`` = ``stamp_ns`` split into (sec, nanosec)."""
    stamp_ns = _check_stamp(stamp_ns)
    time_cls = ts.types["builtin_interfaces/msg/Time"]
    header_cls = ts.types["std_msgs/msg/Header"]
    return header_cls(stamp=time_cls(sec=stamp_ns // _NS, nanosec=stamp_ns % _NS), frame_id=frame_id)


def stamp_to_ns(stamp: Any) -> int:
    """builtin_interfaces/Time (any object with ``sec``, ``nanosec``) -> integer nanoseconds."""
    return int(stamp.sec) * _NS + int(stamp.nanosec)


def make_image_msg(ts: Typestore, image_hw3: np.ndarray, stamp_ns: int, frame_id: str) -> Any:
    """sensor_msgs/Image, encoding rgb8, from an (H, W, 3) uint8 RGB array."""
    img = np.asarray(image_hw3)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise InputError(f"rgb8 image must be (H, W, 3) uint8, got {img.shape} {img.dtype}")
    h, w = img.shape[:2]
    return ts.types["sensor_msgs/msg/Image"](
        header=make_header(ts, stamp_ns, frame_id), height=h, width=w, encoding="rgb8",
        is_bigendian=0, step=3 * w, data=np.ascontiguousarray(img).reshape(-1),
    )


def make_depth_msg(ts: Typestore, depth_hw: np.ndarray, stamp_ns: int, frame_id: str) -> Any:
    """sensor_msgs/Image, encoding 32FC1 (REP 118: metres along z, NaN invalid), from (H, W)."""
    depth = np.asarray(depth_hw)
    if depth.ndim != 2 or not np.issubdtype(depth.dtype, np.floating):
        raise InputError(f"depth must be a (H, W) float array, got {depth.shape} {depth.dtype}")
    h, w = depth.shape
    data = np.ascontiguousarray(depth, dtype="<f4").view(np.uint8).reshape(-1)
    return ts.types["sensor_msgs/msg/Image"](
        header=make_header(ts, stamp_ns, frame_id), height=h, width=w, encoding="32FC1",
        is_bigendian=0, step=4 * w, data=data,
    )


def make_camera_info_msg(
    ts: Typestore, K: np.ndarray, hw: tuple[int, int], stamp_ns: int, frame_id: str,
    distortion: Sequence[float] | None = None,
) -> Any:
    """sensor_msgs/CameraInfo for a pinhole camera (plumb_bob, P = [K | 0], R = I).

    Args:
        K: (3, 3) intrinsics at image size ``hw`` = (H, W), pixel centres at integers.
        distortion: the 5 plumb_bob coefficients; zeros (undistorted) when None.
    """
    K = validate_intrinsics(K)
    h, w = int(hw[0]), int(hw[1])
    if h <= 0 or w <= 0:
        raise InputError(f"image size must be positive (H, W), got {hw}")
    d = np.zeros(5) if distortion is None else np.asarray(distortion, dtype=np.float64).reshape(-1)
    P = np.zeros((3, 4))
    P[:, :3] = K
    roi = ts.types["sensor_msgs/msg/RegionOfInterest"](
        x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    return ts.types["sensor_msgs/msg/CameraInfo"](
        header=make_header(ts, stamp_ns, frame_id), height=h, width=w,
        distortion_model="plumb_bob", d=d, k=K.reshape(-1).copy(), r=np.eye(3).reshape(-1),
        p=P.reshape(-1), binning_x=0, binning_y=0, roi=roi,
    )


def make_pose_msg(ts: Typestore, world_T_cam: np.ndarray, stamp_ns: int, frame_id: str = "world",
                  pose_type: str = "PoseStamped", child_frame_id: str = "base_link") -> Any:
    """A (4, 4) pose in ``frame_id`` as geometry_msgs/PoseStamped, PoseWithCovarianceStamped or
    nav_msgs/Odometry (``child_frame_id``, zero twist; covariances zero)."""
    T = validate_pose(world_T_cam)
    q = rotmat_to_quat(T[:3, :3])
    pose = ts.types["geometry_msgs/msg/Pose"](
        position=ts.types["geometry_msgs/msg/Point"](x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
        orientation=ts.types["geometry_msgs/msg/Quaternion"](
            x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])),
    )
    header = make_header(ts, stamp_ns, frame_id)
    if pose_type == "PoseStamped":
        return ts.types["geometry_msgs/msg/PoseStamped"](header=header, pose=pose)
    if pose_type not in POSE_TYPES:
        raise InputError(f"pose_type must be one of {POSE_TYPES}, got {pose_type!r}")
    with_cov = ts.types["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36))
    if pose_type == "PoseWithCovarianceStamped":
        return ts.types["geometry_msgs/msg/PoseWithCovarianceStamped"](header=header, pose=with_cov)
    vec = ts.types["geometry_msgs/msg/Vector3"]
    twist = ts.types["geometry_msgs/msg/TwistWithCovariance"](
        twist=ts.types["geometry_msgs/msg/Twist"](linear=vec(x=0.0, y=0.0, z=0.0), angular=vec(x=0.0, y=0.0, z=0.0)),
        covariance=np.zeros(36))
    return ts.types["nav_msgs/msg/Odometry"](header=header, child_frame_id=child_frame_id, pose=with_cov,
                                             twist=twist)


def make_compressed_image_msg(ts: Typestore, image_hw3: np.ndarray, stamp_ns: int, frame_id: str,
                              fmt: str = "jpeg") -> Any:
    """sensor_msgs/CompressedImage (jpeg or png, as image_transport's compressed plugin) of an RGB image."""
    data = np.frombuffer(encode_rgb(image_hw3, fmt), dtype=np.uint8)
    return ts.types["sensor_msgs/msg/CompressedImage"](header=make_header(ts, stamp_ns, frame_id),
                                                       format=f"rgb8; {fmt} compressed bgr8", data=data)


def pack_rgb_float(rgb_n3: np.ndarray) -> np.ndarray:
    """(N, 3) uint8 RGB -> (N,) float32 whose bits are 0x00RRGGBB (PCL's packed ``rgb`` field)."""
    rgb = np.asarray(rgb_n3)
    if rgb.ndim != 2 or rgb.shape[1] != 3 or rgb.dtype != np.uint8:
        raise InputError(f"rgb must be (N, 3) uint8, got {rgb.shape} {rgb.dtype}")
    packed = (rgb[:, 0].astype(np.uint32) << 16) | (rgb[:, 1].astype(np.uint32) << 8) | rgb[:, 2]
    return packed.astype("<u4").view("<f4")


def make_point_cloud_msg(
    ts: Typestore, xyz_n3: np.ndarray, rgb_n3: np.ndarray, stamp_ns: int, frame_id: str,
) -> Any:
    """sensor_msgs/PointCloud2, unordered (height 1), fields x y z rgb float32, point_step 16.

    Args:
        xyz_n3: (N, 3) float points in ``frame_id``.
        rgb_n3: (N, 3) uint8 colours, packed into the float ``rgb`` field.
    """
    xyz = np.asarray(xyz_n3)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise InputError(f"xyz must be (N, 3), got {xyz.shape}")
    rgb = np.asarray(rgb_n3)
    if rgb.shape != xyz.shape:
        raise InputError(f"rgb shape {rgb.shape} must equal xyz shape {xyz.shape}")
    n = xyz.shape[0]
    points = np.empty((n, 4), dtype="<f4")
    points[:, :3] = xyz
    points[:, 3] = pack_rgb_float(rgb)
    field_cls = ts.types["sensor_msgs/msg/PointField"]
    float32 = field_cls.FLOAT32
    fields = [field_cls(name=name, offset=4 * i, datatype=float32, count=1)
              for i, name in enumerate(("x", "y", "z", "rgb"))]
    return ts.types["sensor_msgs/msg/PointCloud2"](
        header=make_header(ts, stamp_ns, frame_id), height=1, width=n, fields=fields,
        is_bigendian=False, point_step=16, row_step=16 * n,
        data=points.view(np.uint8).reshape(-1), is_dense=bool(np.isfinite(xyz).all()),
    )


def make_string_msg(ts: Typestore, text: str) -> Any:
    """std_msgs/String."""
    return ts.types["std_msgs/msg/String"](data=text)


# --------------------------------------------------------------------------------------------
# Message readers (rosbags or rclpy message objects -> numpy); duck-typed on field names
# --------------------------------------------------------------------------------------------


def _byte_array(data: Any) -> np.ndarray:
    """A message's uint8[] field (numpy array, array.array, bytes or list) as a flat uint8 array."""
    if isinstance(data, np.ndarray):
        return data.reshape(-1).view(np.uint8)
    try:
        return np.frombuffer(data, dtype=np.uint8)
    except TypeError:
        return np.asarray(data, dtype=np.uint8).reshape(-1)


def image_from_msg(msg: Any) -> np.ndarray:
    """sensor_msgs/Image rgb8 or bgr8 -> (H, W, 3) uint8 RGB; 32FC1 -> (H, W) float32."""
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    raw = _byte_array(msg.data)
    if raw.size != h * step:
        raise InputError(f"Image data has {raw.size} bytes, expected height*step = {h}*{step}")
    rows = raw.reshape(h, step)
    if msg.encoding in ("rgb8", "bgr8"):
        img = rows[:, : 3 * w].reshape(h, w, 3)
        return np.ascontiguousarray(img[:, :, ::-1] if msg.encoding == "bgr8" else img)
    if msg.encoding == "32FC1":
        dtype = ">f4" if msg.is_bigendian else "<f4"
        return np.ascontiguousarray(rows[:, : 4 * w]).view(dtype).reshape(h, w).astype(np.float32)
    raise InputError(f"unsupported image encoding {msg.encoding!r}; expected rgb8, bgr8 or 32FC1")


def intrinsics_from_msg(msg: Any) -> np.ndarray:
    """sensor_msgs/CameraInfo -> (3, 3) float64 K."""
    return validate_intrinsics(np.asarray(msg.k, dtype=np.float64).reshape(3, 3))


def pose_from_msg(msg: Any) -> np.ndarray:
    """geometry_msgs/PoseStamped, PoseWithCovarianceStamped, nav_msgs/Odometry (or Pose) -> (4, 4) float64."""
    pose = getattr(msg, "pose", msg)
    while hasattr(pose, "pose"):  # PoseWithCovariance -> Pose
        pose = pose.pose
    o, p = pose.orientation, pose.position
    T = np.eye(4)
    T[:3, :3] = quat_to_rotmat(np.array([o.x, o.y, o.z, o.w]))
    T[:3, 3] = [p.x, p.y, p.z]
    return T


def point_cloud_from_msg(msg: Any) -> tuple[np.ndarray, np.ndarray]:
    """PointCloud2 with float32 x, y, z, rgb at offsets 0, 4, 8, 12 -> ((N, 3) f32 xyz, (N, 3) u8 rgb)."""
    offsets = {f.name: int(f.offset) for f in msg.fields}
    if any(offsets.get(k) != 4 * i for i, k in enumerate(("x", "y", "z", "rgb"))):
        raise InputError(f"PointCloud2 fields {offsets} are not x,y,z,rgb at offsets 0,4,8,12")
    n = int(msg.width) * int(msg.height)
    step = int(msg.point_step)
    raw = _byte_array(msg.data)
    if raw.size < n * step or step < 16:
        raise InputError(f"PointCloud2 data has {raw.size} bytes for {n} points of {step} bytes")
    rows = raw[: n * step].reshape(n, step)
    vals = np.ascontiguousarray(rows[:, :16]).view("<f4").reshape(n, 4)
    bits = vals[:, 3].copy().view("<u4")
    rgb = np.stack([(bits >> 16) & 255, (bits >> 8) & 255, bits & 255], axis=1).astype(np.uint8)
    return vals[:, :3].copy(), rgb


# --------------------------------------------------------------------------------------------
# Writer
# --------------------------------------------------------------------------------------------


class BagWriter:
    """Write a rosbag2 MCAP bag directory from numpy data. Use as a context manager.

    Topics are registered on first write (or explicitly with :meth:`add_topic`), each with one
    offered QoS profile from :func:`make_qos`. The log time of every message is its header stamp.

    Example::

        with BagWriter(out_dir) as bag:
            bag.write_image("/camera/image_raw", rgb_hw3, stamp_ns, "camera_optical_frame")
    """

    def __init__(self, path: str | Path, *, overwrite: bool = False, version: int = 9,
                 compress: bool = False, typestore: Typestore | None = None) -> None:
        """Args:
            path: bag directory to create (must not exist unless ``overwrite``).
            overwrite: replace an existing bag directory (one holding metadata.yaml or empty).
            version: rosbag2 metadata version, 8 or 9.
            compress: zstd-compress MCAP chunks (MCAP's own compression, which ``ros2 bag``,
                rosbags and the mcap readers decode transparently; metadata says no compression).
            typestore: message type store; ROS 2 Jazzy by default.
        """
        self.path = Path(path)
        if version not in (8, 9):
            raise BagError(f"rosbag2 writer supports metadata version 8 or 9, got {version}")
        if self.path.exists():
            if not overwrite:
                raise BagError(f"{self.path} exists already; remove it or pass overwrite=True")
            looks_like_bag = self.path.is_dir() and (
                (self.path / "metadata.yaml").exists() or not any(self.path.iterdir()))
            if not looks_like_bag:
                raise BagError(f"refusing to overwrite {self.path}: it is not a rosbag2 directory")
            shutil.rmtree(self.path)
        self.ts = typestore or jazzy_typestore()
        self._writer = Writer(self.path, version=version, storage_plugin=StoragePlugin.MCAP)
        if compress:
            self._writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        self._connections: dict[str, Any] = {}
        self._open = False

    def __enter__(self) -> BagWriter:
        self.open()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: Any) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    def open(self) -> None:
        """Create the bag directory and the MCAP file."""
        try:
            self._writer.open()
        except Exception as err:
            raise BagError(f"cannot create bag {self.path}: {err}") from err
        self._open = True

    def close(self) -> None:
        """Finish the MCAP file (index, summary), write its chunk CRCs and metadata.yaml."""
        if self._open:
            self._writer.close()
            self._open = False
            for mcap in sorted(self.path.glob("*.mcap")):  # rosbags writes CRC 0: "not computed"
                stamp_chunk_crcs(mcap)

    def abort(self) -> None:
        """Drop a partly written bag (used when an exception interrupts writing)."""
        if self._open:
            self._writer.abort()
            self._open = False
        if self.path.exists():
            shutil.rmtree(self.path, ignore_errors=True)
            LOG.warning("writing %s failed; removed the partial bag", self.path)

    def set_custom_data(self, key: str, value: str) -> None:
        """Store a string in metadata.yaml ``custom_data`` (written at close)."""
        if not isinstance(value, str):
            raise InputError(f"custom_data values must be str, got {type(value).__name__} for {key!r}")
        self._writer.set_custom_data(key, value)

    def add_topic(self, topic: str, msgtype: str, *, latched: bool = False, qos: Qos | None = None) -> None:
        """Register ``topic`` with type ``msgtype`` ("pkg/msg/Type") and its offered QoS."""
        if not self._open:
            raise BagError("BagWriter is not open; use it as a context manager or call open()")
        if topic in self._connections:
            if self._connections[topic].msgtype != msgtype:
                raise InputError(f"topic {topic} is already registered with type "
                                 f"{self._connections[topic].msgtype}, not {msgtype}")
            return
        if msgtype not in self.ts.types:
            raise InputError(f"unknown message type {msgtype!r} (not in the ROS 2 Jazzy type store)")
        self._connections[topic] = self._writer.add_connection(
            topic, msgtype, typestore=self.ts, offered_qos_profiles=[qos or make_qos(latched)])

    def write_raw(self, topic: str, stamp_ns: int, data: bytes) -> None:
        """Write already serialised CDR bytes to a registered topic at log time ``stamp_ns``."""
        if topic not in self._connections:
            raise InputError(f"topic {topic} is not registered; call add_topic first")
        self._writer.write(self._connections[topic], _check_stamp(stamp_ns), data)

    def write(self, topic: str, msg: Any, stamp_ns: int, *, latched: bool = False) -> None:
        """Serialise a rosbags message object and write it (registering the topic if new)."""
        msgtype = msg.__msgtype__
        self.add_topic(topic, msgtype, latched=latched)
        self.write_raw(topic, stamp_ns, bytes(self.ts.serialize_cdr(msg, msgtype)))

    def write_image(self, topic: str, image_hw3: np.ndarray, stamp_ns: int, frame_id: str) -> None:
        """Write an (H, W, 3) uint8 RGB image as sensor_msgs/Image rgb8."""
        self.write(topic, make_image_msg(self.ts, image_hw3, stamp_ns, frame_id), stamp_ns)

    def write_depth(self, topic: str, depth_hw: np.ndarray, stamp_ns: int, frame_id: str) -> None:
        """Write an (H, W) depth map as sensor_msgs/Image 32FC1 (metres, NaN invalid)."""
        self.write(topic, make_depth_msg(self.ts, depth_hw, stamp_ns, frame_id), stamp_ns)

    def write_camera_info(self, topic: str, K: np.ndarray, hw: tuple[int, int], stamp_ns: int,
                          frame_id: str, *, latched: bool = False) -> None:
        """Write sensor_msgs/CameraInfo for (3, 3) ``K`` at image size ``hw`` = (H, W)."""
        self.write(topic, make_camera_info_msg(self.ts, K, hw, stamp_ns, frame_id), stamp_ns,
                   latched=latched)

    def write_pose(self, topic: str, world_T_cam: np.ndarray, stamp_ns: int, frame_id: str = "world") -> None:
        """Write a (4, 4) camera pose as geometry_msgs/PoseStamped in ``frame_id``."""
        self.write(topic, make_pose_msg(self.ts, world_T_cam, stamp_ns, frame_id), stamp_ns)

    def write_point_cloud(self, topic: str, xyz_n3: np.ndarray, rgb_n3: np.ndarray, stamp_ns: int,
                          frame_id: str) -> None:
        """Write (N, 3) points with (N, 3) uint8 colours as PointCloud2 (x, y, z, rgb)."""
        self.write(topic, make_point_cloud_msg(self.ts, xyz_n3, rgb_n3, stamp_ns, frame_id), stamp_ns)

    def write_sequence_info(self, info: dict[str, Any], stamp_ns: int, topic: str = INFO_TOPIC) -> None:
        """Store sequence information (JSON-serialisable dict) as custom_data and a latched String.

        ``depth_min`` / ``depth_max`` entries, when present, also get their own custom_data keys.
        """
        try:
            text = json.dumps(info, sort_keys=True)
        except (TypeError, ValueError) as err:
            raise InputError(f"sequence info must be JSON-serialisable: {err}") from err
        self.set_custom_data(INFO_CUSTOM_KEY, text)
        for key in ("depth_min", "depth_max"):
            if key in info:
                self.set_custom_data(f"zipmvs.{key}", repr(float(info[key])))
        self.write(topic, make_string_msg(self.ts, text), stamp_ns, latched=True)

    def write_frame(self, frame: Frame, *, prefix: str = "/camera", world_frame: str = "world",
                    with_depth: bool = True, image_format: str = "raw", pose_type: str = "PoseStamped",
                    body_T_cam: np.ndarray | None = None) -> None:
        """Write one Frame: image, camera_info, pose (and depth_gt) under ``prefix``.

        Args:
            image_format: "raw" (``image_raw``, rgb8) or "jpeg" / "png" (``image_raw/compressed``,
                sensor_msgs/CompressedImage, the topic image_transport's compressed plugin uses).
            pose_type: message type of ``pose`` (see :data:`POSE_TYPES`).
            body_T_cam: (4, 4) body -> camera optical frame; the pose written is then
                ``world_T_body = world_T_cam @ inv(body_T_cam)`` (None: the optical frame's pose).
        """
        stamp = frame.stamp_ns
        if image_format == "raw":
            self.write_image(f"{prefix}/image_raw", frame.image, stamp, frame.frame_id)
        elif image_format in FORMATS:
            self.write(f"{prefix}/image_raw/compressed",
                       make_compressed_image_msg(self.ts, frame.image, stamp, frame.frame_id, image_format), stamp)
        else:
            raise InputError(f"image_format must be raw, jpeg or png, got {image_format!r}")
        self.write_camera_info(f"{prefix}/camera_info", frame.K, frame.hw, stamp, frame.frame_id)
        pose = frame.world_T_cam if body_T_cam is None else frame.world_T_cam @ invert_pose(validate_pose(body_T_cam))
        self.write(f"{prefix}/pose", make_pose_msg(self.ts, pose, stamp, world_frame, pose_type), stamp)
        if with_depth and frame.depth_gt is not None:
            depth = np.asarray(frame.depth_gt, dtype=np.float32).copy()
            depth[~(depth > 0)] = np.nan  # REP 118: NaN marks invalid (0 and NaN in Frame.depth_gt)
            self.write_depth(f"{prefix}/depth_gt", depth, stamp, frame.frame_id)


# --------------------------------------------------------------------------------------------
# Reader
# --------------------------------------------------------------------------------------------


class BagRecord(NamedTuple):
    """One stored message: topic, type ("pkg/msg/Type"), log time (ns) and its CDR bytes."""

    topic: str
    msgtype: str
    stamp_ns: int
    data: bytes


class BagMessage(NamedTuple):
    """One stored message, deserialised into a ``rosbags`` message object."""

    topic: str
    msgtype: str
    stamp_ns: int
    msg: Any


@dataclass(frozen=True)
class TopicInfo:
    """A topic in a bag with its offered QoS profiles (empty when the bag has none)."""

    name: str
    msgtype: str
    message_count: int
    qos: tuple[Qos, ...] = ()


@dataclass(frozen=True)
class BagInfo:
    """Summary of a bag: topics, time range [start_ns, end_ns] of its messages, custom data."""

    path: Path
    topics: dict[str, TopicInfo]
    start_ns: int
    end_ns: int
    message_count: int
    custom_data: dict[str, str] = field(default_factory=dict)


def _resolve(path: str | Path) -> Path:
    p = Path(path)
    if not p.exists():
        raise BagError(f"bag not found: {p} (give a rosbag2 directory or an .mcap file)")
    if p.is_file() and p.name == "metadata.yaml":
        return p.parent
    if p.is_dir() and not (p / "metadata.yaml").exists():
        mcaps = sorted(p.glob("*.mcap"))
        if len(mcaps) == 1:
            LOG.info("%s has no metadata.yaml; reading %s directly", p, mcaps[0].name)
            return mcaps[0]
        raise BagError(f"{p} is not a rosbag2 bag: no metadata.yaml and "
                       f"{len(mcaps)} .mcap files (need exactly one)")
    if p.is_file() and p.suffix not in (".mcap", ".db3"):
        raise BagError(f"{p} is not a bag: expected a rosbag2 directory, an .mcap or a .db3 file")
    return p


def _bag_error(path: Path, err: BaseException) -> BagError:
    reason = str(err) or type(err).__name__
    return BagError(f"cannot read bag {path}: {reason} - the bag is truncated or corrupt "
                    "(e.g. an interrupted recording); re-record or re-generate it")


@contextmanager
def open_bag(path: str | Path) -> Iterator[Reader]:
    """Open a bag directory, bare .mcap file or metadata.yaml; raise :class:`BagError` if unreadable."""
    p = _resolve(path)
    try:
        reader = Reader(p)
        reader.open()
    except BagError:
        raise
    except Exception as err:  # rosbags raises ReaderError, OSError, struct/zstd/assert errors
        raise _bag_error(p, err) from err
    try:
        yield reader
    finally:
        try:
            reader.close()
        except Exception as err:  # closing a damaged file must not hide the original error
            LOG.debug("closing %s failed: %s", p, err)


def _info(reader: Reader, path: Path) -> BagInfo:
    topics: dict[str, TopicInfo] = {}
    for conn in reader.connections:
        qos = tuple(getattr(conn.ext, "offered_qos_profiles", ()) or ())
        prev = topics.get(conn.topic)
        count = conn.msgcount + (prev.message_count if prev else 0)
        topics[conn.topic] = TopicInfo(conn.topic, conn.msgtype, count, (prev.qos if prev else ()) + qos)
    custom = getattr(reader.storage.metadata, "custom", None) or {}
    count = reader.message_count
    return BagInfo(path, topics, reader.start_time if count else 0,
                   reader.end_time - 1 if count else 0, count, dict(custom))


def read_bag_info(path: str | Path) -> BagInfo:
    """Topics, types, QoS, message counts and time range of a bag."""
    with open_bag(path) as reader:
        return _info(reader, Path(path))


def _select(reader: Reader, path: Path, topics: Sequence[str] | None) -> list[Any]:
    if topics is None:
        return list(reader.connections)
    available = sorted({c.topic for c in reader.connections})
    missing = [t for t in topics if t not in available]
    if missing:
        raise BagError(f"bag {path} has no topic(s) {missing}; it has {available}")
    return [c for c in reader.connections if c.topic in set(topics)]


def check_bag(path: str | Path) -> list[McapIntegrity]:
    """Check the chunk CRCs of every .mcap file of a bag (see :mod:`zipmvs_ros.data.mcap_integrity`).

    Raises:
        BagError: missing bag, or a file whose summary cannot be read.
    """
    p = _resolve(path)
    files = [p] if p.is_file() else sorted(p.glob("*.mcap"))
    return [check_mcap(f) for f in files if f.suffix == ".mcap"]


def damaged_ranges(checks: Sequence[McapIntegrity]) -> list[tuple[int, int]]:
    """Log-time ranges [start_ns, end_ns] of the damaged chunks, sorted."""
    return sorted((c.start_ns, c.end_ns) for m in checks for c in m.damaged)


@dataclass(frozen=True)
class DamagePlan:
    """What a reader leaves out of a damaged bag (see :func:`plan_damaged`).

    Attributes:
        exclude: log-time ranges [first, last] (ns) of the damaged chunks, for :func:`iter_bag`.
        chunks: number of damaged chunks.
        messages: messages in them.
        description: one line naming them ("" when none).
    """

    exclude: tuple[tuple[int, int], ...] = ()
    chunks: int = 0
    messages: int = 0
    description: str = ""


def plan_damaged(path: str | Path, skip_damaged: bool) -> DamagePlan:
    """Check a bag's chunk CRCs: raise on damage, or (``skip_damaged``) plan to read around it.

    Chunks without a stored CRC (bags from other writers) cannot be checked: logged once.

    Raises:
        DamagedBagError: a chunk is damaged and ``skip_damaged`` is False; the message names its
            byte and log-time range.
    """
    checks = check_bag(path)
    unchecked = sum(c.unchecked for c in checks)
    if unchecked:
        LOG.warning("%s: %d chunk(s) carry no CRC (written without one): damage inside them cannot be detected",
                    path, unchecked)
    text = "; ".join(c.describe_damage() for c in checks if c.damaged)
    if not text:
        return DamagePlan()
    if not skip_damaged:
        raise DamagedBagError(f"bag {path} is damaged: {text}; copy or record it again, or pass --skip-damaged "
                              "to go on without the messages of those chunks")
    plan = DamagePlan(tuple(damaged_ranges(checks)), sum(len(c.damaged) for c in checks),
                      sum(c.damaged_messages for c in checks), text)
    LOG.warning("skipping %d damaged chunk(s), %d message(s): %s", plan.chunks, plan.messages, text)
    return plan


def _windows(start_ns: int | None, stop_ns: int | None, exclude: Sequence[tuple[int, int]]
             ) -> list[tuple[int | None, int | None]]:
    """[start, stop) windows of log time that avoid every excluded [first, last] range."""
    out: list[tuple[int | None, int | None]] = []
    lo = start_ns
    for first, last in sorted(exclude):
        if lo is None or first > lo:
            out.append((lo, first if stop_ns is None else min(first, stop_ns)))
        lo = last + 1 if lo is None else max(lo, last + 1)
    out.append((lo, stop_ns))
    return [(a, b) for a, b in out if a is None or b is None or a < b]


def iter_bag(path: str | Path, topics: Sequence[str] | None = None, *,
             start_ns: int | None = None, stop_ns: int | None = None,
             exclude: Sequence[tuple[int, int]] = ()) -> Iterator[BagRecord]:
    """Yield the bag's messages in log-time order as raw CDR bytes.

    A chunk whose CRC does not match is an error when read (rosbags checks the stored CRC; every
    writer here stores it). Pass its log-time range in ``exclude`` (see :func:`check_bag`,
    :func:`damaged_ranges`) to read around it.

    Args:
        path: rosbag2 directory, bare .mcap file, or metadata.yaml.
        topics: only these topics (all when None); a topic missing from the bag is an error.
        start_ns, stop_ns: only messages with start_ns <= log time < stop_ns.
        exclude: log-time ranges [first, last] (ns) to leave out, e.g. those of damaged chunks.

    Raises:
        BagError: missing, truncated or corrupt bag, or unknown topic.
    """
    p = Path(path)
    with open_bag(p) as reader:
        conns = _select(reader, p, topics)
        if not conns:
            return
        try:
            for lo, hi in _windows(start_ns, stop_ns, exclude):
                for conn, stamp, data in reader.messages(conns, start=lo, stop=hi):
                    yield BagRecord(conn.topic, conn.msgtype, int(stamp), bytes(data))
        except BagError:
            raise
        except Exception as err:
            raise _bag_error(p, err) from err


def iter_bag_messages(path: str | Path, topics: Sequence[str] | None = None, *,
                      typestore: Typestore | None = None,
                      exclude: Sequence[tuple[int, int]] = ()) -> Iterator[BagMessage]:
    """Like :func:`iter_bag`, with each message deserialised to a ``rosbags`` object."""
    ts = typestore or jazzy_typestore()
    for rec in iter_bag(path, topics, exclude=exclude):
        if rec.msgtype not in ts.types:
            raise BagError(f"message type {rec.msgtype} on {rec.topic} is not in the type store")
        try:
            msg = ts.deserialize_cdr(rec.data, rec.msgtype)
        except Exception as err:
            raise BagError(f"cannot decode a {rec.msgtype} message on {rec.topic} at "
                           f"{rec.stamp_ns} ns in {path}: {err}") from err
        yield BagMessage(rec.topic, rec.msgtype, rec.stamp_ns, msg)


def read_sequence_info(path: str | Path, topic: str = INFO_TOPIC) -> dict[str, Any]:
    """Sequence information written by :meth:`BagWriter.write_sequence_info` ({} if absent)."""
    p = Path(path)
    info = read_bag_info(p)
    text = info.custom_data.get(INFO_CUSTOM_KEY)
    if text is None and topic in info.topics:
        text = next(iter_bag_messages(p, [topic])).msg.data
    if text is None:
        return {}
    try:
        return dict(json.loads(text))
    except (ValueError, TypeError) as err:
        raise BagError(f"sequence info in {p} is not valid JSON: {err}") from err


def read_frames(path: str | Path, prefix: str = "/camera", *, with_depth: bool = True) -> list[Frame]:
    """Rebuild Frames from a bag with ``{prefix}/image_raw``, ``camera_info`` and ``pose``.

    Messages are matched by exact header stamp; images without camera_info and pose at their stamp
    are skipped with a warning. ``depth_gt`` is attached when ``{prefix}/depth_gt`` has it.

    Returns:
        Frames sorted by stamp (image (H, W, 3) uint8, K (3, 3), world_T_cam (4, 4)).
    """
    p = Path(path)
    available = read_bag_info(p).topics
    image_topic = f"{prefix}/image_raw"
    if image_topic not in available and f"{image_topic}/compressed" in available:
        image_topic += "/compressed"
    names = {f"{prefix}/{n}": n for n in ("camera_info", "pose", "depth_gt")}
    names[image_topic] = "image_raw"
    wanted = [t for t, n in names.items() if t in available and (with_depth or n != "depth_gt")]
    for topic in (image_topic, f"{prefix}/camera_info", f"{prefix}/pose"):
        if topic not in available:
            raise BagError(f"bag {p} lacks {topic}; it has {sorted(available)}")
    by_stamp: dict[str, dict[int, Any]] = {n: {} for n in names.values()}
    for m in iter_bag_messages(p, wanted):
        by_stamp[names[m.topic]][stamp_to_ns(m.msg.header.stamp)] = m.msg
    frames: list[Frame] = []
    for stamp, img_msg in sorted(by_stamp["image_raw"].items()):
        info, pose = by_stamp["camera_info"].get(stamp), by_stamp["pose"].get(stamp)
        if info is None or pose is None:
            LOG.warning("image at %d ns has no camera_info/pose with the same stamp; skipped", stamp)
            continue
        depth_msg = by_stamp["depth_gt"].get(stamp)
        image = decode_rgb(img_msg.data, img_msg.format) if hasattr(img_msg, "format") else image_from_msg(img_msg)
        frames.append(Frame(
            image=image, K=intrinsics_from_msg(info), world_T_cam=pose_from_msg(pose),
            stamp_ns=stamp, frame_id=img_msg.header.frame_id, name=f"{len(frames):08d}",
            depth_gt=image_from_msg(depth_msg) if depth_msg is not None else None,
        ))
    return frames


def write_sequence(path: str | Path, frames: Sequence[Frame], info: dict[str, Any] | None = None, *,
                   prefix: str = "/camera", world_frame: str = "world", overwrite: bool = False,
                   compress: bool = False, image_format: str = "raw", pose_type: str = "PoseStamped",
                   body_T_cam: np.ndarray | None = None) -> Path:
    """Write Frames (and optional sequence info) as a bag; return the bag directory.

    Topics: ``{prefix}/image_raw`` (rgb8), ``{prefix}/camera_info``, ``{prefix}/pose``
    (PoseStamped of the optical frame in ``world_frame``), ``{prefix}/depth_gt`` (32FC1, NaN
    invalid) for frames that carry depth, and :data:`INFO_TOPIC` when ``info`` is given. Header
    stamps and log times are the frames' ``stamp_ns``. ``compress``: zstd MCAP chunks.
    ``image_format``, ``pose_type``, ``body_T_cam``: see :meth:`BagWriter.write_frame`.
    """
    if not frames:
        raise InputError("write_sequence needs at least one frame")
    stamps = [f.stamp_ns for f in frames]
    if any(b <= a for a, b in zip(stamps, stamps[1:])):
        raise InputError("frame stamps must be strictly increasing (set Frame.stamp_ns)")
    with BagWriter(path, overwrite=overwrite, compress=compress) as bag:
        if info is not None:
            bag.write_sequence_info(info, stamps[0])
        for frame in frames:
            bag.write_frame(frame, prefix=prefix, world_frame=world_frame, image_format=image_format,
                            pose_type=pose_type, body_T_cam=body_T_cam)
    return Path(path)
