"""``result.mcap``: the offline reconstruction as one rosbag2 MCAP file (opens in Foxglove).

Topics (every message stamped with its input image's stamp; log time = header stamp):

==============================  ============================  ==========================================
topic                           type                          content
==============================  ============================  ==========================================
``/camera/image_raw``           sensor_msgs/msg/Image         every input image, rgb8
``/camera/camera_info``         sensor_msgs/msg/CameraInfo    its pinhole intrinsics (undistorted)
``/camera/pose``                geometry_msgs/msg/PoseStamped world_T_cam of the optical frame
``/tf``                         tf2_msgs/msg/TFMessage        world -> optical frame, per image
``/zipmvs/depth``               sensor_msgs/msg/Image         32FC1 z-depth (REP 118, NaN invalid)
``/zipmvs/depth/camera_info``   sensor_msgs/msg/CameraInfo    intrinsics at the depth resolution
``/zipmvs/confidence``          sensor_msgs/msg/Image         32FC1 confidence in [0, 1]
``/zipmvs/points``              sensor_msgs/msg/PointCloud2   the view's fused points, world frame
``/zipmvs/map_points``          sensor_msgs/msg/PointCloud2   the whole fused cloud, latched, once
==============================  ============================  ==========================================

The topic names follow the node's outputs (``depth``, ``depth/camera_info``, ``confidence``,
``points``, ``map_points`` in the ``/zipmvs`` namespace). The file is written with
:class:`zipmvs_ros.data.bags.BagWriter` (rosbags, Jazzy types, zstd chunks) into a temporary
bag directory next to the target; only the finished ``.mcap`` is moved to the target name, so a
failure leaves nothing behind. ``ros2 bag`` (Jazzy) reads a bare ``.mcap`` too.
"""
from __future__ import annotations

import logging
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from zipmvs_ros.core.camera import validate_pose
from zipmvs_ros.errors import BagError, InputError
from zipmvs_ros.core.frame import Frame
from zipmvs_ros.core.poses import rotmat_to_quat
from zipmvs_ros.data.bags import BagWriter, make_header

LOG = logging.getLogger(__name__)


@dataclass(frozen=True)
class ResultTopics:
    """Topic names of the result file."""

    image: str = "/camera/image_raw"
    camera_info: str = "/camera/camera_info"
    pose: str = "/camera/pose"
    tf: str = "/tf"
    depth: str = "/zipmvs/depth"
    depth_info: str = "/zipmvs/depth/camera_info"
    confidence: str = "/zipmvs/confidence"
    points: str = "/zipmvs/points"
    map_points: str = "/zipmvs/map_points"


@dataclass
class ResultView:
    """One reference view's results.

    Attributes:
        frame_index: index of its frame in the frame list.
        depth: (H, W) float32 z-depth, NaN invalid.
        confidence: (H, W) float32.
        K: (3, 3) intrinsics at (H, W).
        xyz: (M, 3) float32 world points the view contributed to the fused cloud.
        rgb: (M, 3) uint8 their colours.
    """

    frame_index: int
    depth: np.ndarray
    confidence: np.ndarray
    K: np.ndarray
    xyz: np.ndarray
    rgb: np.ndarray


def make_tf_msg(ts: Any, world_T_cam: np.ndarray, stamp_ns: int, world_frame: str, child_frame: str) -> Any:
    """tf2_msgs/TFMessage with one TransformStamped ``world_frame`` -> ``child_frame``."""
    T = validate_pose(world_T_cam)
    q = rotmat_to_quat(T[:3, :3])
    transform = ts.types["geometry_msgs/msg/Transform"](
        translation=ts.types["geometry_msgs/msg/Vector3"](x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
        rotation=ts.types["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]), z=float(q[2]),
                                                           w=float(q[3])),
    )
    stamped = ts.types["geometry_msgs/msg/TransformStamped"](
        header=make_header(ts, stamp_ns, world_frame), child_frame_id=child_frame, transform=transform)
    return ts.types["tf2_msgs/msg/TFMessage"](transforms=[stamped])


def write_result_mcap(path: str | Path, frames: Sequence[Frame], views: Sequence[ResultView],
                      map_xyz: np.ndarray, map_rgb: np.ndarray, world_frame: str = "world",
                      topics: ResultTopics = ResultTopics(), compress: bool = True) -> Path:
    """Write the reconstruction as one MCAP file.

    Args:
        path: target ``.mcap`` file; its directory must exist; an existing file is replaced.
        frames: all input frames (their images, intrinsics and poses are written).
        views: the reference views' results.
        map_xyz: (N, 3) fused world points; map_rgb: (N, 3) uint8 colours.
        world_frame: frame id of poses and points.
        topics: topic names.
        compress: zstd-compress the MCAP chunks.

    Returns:
        The path written.
    """
    target = Path(path)
    if not target.parent.is_dir():
        raise InputError(f"cannot write {target}: directory {target.parent} does not exist")
    if not frames:
        raise InputError("write_result_mcap needs at least one frame")
    for v in views:
        if not 0 <= v.frame_index < len(frames):
            raise InputError(f"view frame_index {v.frame_index} is outside [0, {len(frames)})")
    stamps = [f.stamp_ns for f in frames]
    if len(set(stamps)) != len(stamps):
        raise InputError("frames need distinct stamps to be written as a bag (set Frame.stamp_ns)")
    by_frame = {v.frame_index: v for v in views}
    work = Path(tempfile.mkdtemp(prefix=".result-bag-", dir=target.parent))
    try:
        bag_dir = work / "result"
        with BagWriter(bag_dir, compress=compress) as bag:
            order = sorted(range(len(frames)), key=lambda i: frames[i].stamp_ns)
            for i in order:
                f = frames[i]
                bag.write_image(topics.image, f.image, f.stamp_ns, f.frame_id)
                bag.write_camera_info(topics.camera_info, f.K, f.hw, f.stamp_ns, f.frame_id)
                bag.write_pose(topics.pose, f.world_T_cam, f.stamp_ns, world_frame)
                bag.write(topics.tf, make_tf_msg(bag.ts, f.world_T_cam, f.stamp_ns, world_frame, f.frame_id),
                          f.stamp_ns)
                view = by_frame.get(i)
                if view is None:
                    continue
                hw = (int(view.depth.shape[0]), int(view.depth.shape[1]))
                bag.write_depth(topics.depth, view.depth, f.stamp_ns, f.frame_id)
                bag.write_camera_info(topics.depth_info, view.K, hw, f.stamp_ns, f.frame_id)
                bag.write_depth(topics.confidence, view.confidence, f.stamp_ns, f.frame_id)
                bag.write_point_cloud(topics.points, view.xyz, view.rgb, f.stamp_ns, world_frame)
            last = max(stamps)
            bag.add_topic(topics.map_points, "sensor_msgs/msg/PointCloud2", latched=True)
            bag.write_point_cloud(topics.map_points, map_xyz, map_rgb, last, world_frame)
        mcaps = sorted(bag_dir.glob("*.mcap"))
        if len(mcaps) != 1:
            raise BagError(f"expected one .mcap file in {bag_dir}, found {len(mcaps)}")
        os.replace(mcaps[0], target)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    LOG.info("wrote %s (%d images, %d depth maps, %d map points)", target, len(frames), len(views),
             int(np.asarray(map_xyz).shape[0]))
    return target
