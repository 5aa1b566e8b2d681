"""Pose messages -> (stamp_ns, 4x4) and back.

Accepted: geometry_msgs/PoseStamped, geometry_msgs/PoseWithCovarianceStamped and
nav_msgs/Odometry. The matrix is ``header.frame_id _T_ pose frame``: for Odometry that is
``header.frame_id _T_ child_frame_id`` (e.g. ``odom_T_base_link``); covariance and twist are
ignored. Quaternions are checked by ``core.poses.validate_quaternion``: NaN/Inf or a norm off by
1e-3 or more raise :class:`InputError`, smaller deviations are renormalised.
"""
from __future__ import annotations

import numpy as np
from geometry_msgs.msg import Point, Pose, PoseStamped, PoseWithCovarianceStamped, Quaternion
from nav_msgs.msg import Odometry

from zipmvs_ros.errors import InputError
from zipmvs_ros.core.poses import pose_from_xyz_quat, pose_to_xyz_quat
from zipmvs_ros.ros.conversions import make_header, stamp_to_ns

PoseMessage = PoseStamped | PoseWithCovarianceStamped | Odometry


def pose_to_matrix(pose: Pose) -> np.ndarray:
    """geometry_msgs/Pose -> (4, 4) float64 rigid transform (validated)."""
    p, q = pose.position, pose.orientation
    try:
        return pose_from_xyz_quat([p.x, p.y, p.z], [q.x, q.y, q.z, q.w])
    except InputError as err:
        raise InputError(f"invalid pose message: {err}") from err


def matrix_to_pose(T: np.ndarray) -> Pose:
    """(4, 4) rigid transform -> geometry_msgs/Pose (quaternion with w >= 0)."""
    xyz, q = pose_to_xyz_quat(T)
    return Pose(
        position=Point(x=float(xyz[0]), y=float(xyz[1]), z=float(xyz[2])),
        orientation=Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])),
    )


def pose_msg_to_matrix(msg: PoseMessage) -> tuple[int, np.ndarray]:
    """(stamp_ns, parent_T_child 4x4) of a PoseStamped, PoseWithCovarianceStamped or Odometry.

    Raises:
        InputError: unsupported message type, NaN/Inf values, non-unit quaternion.
    """
    if isinstance(msg, PoseStamped):
        pose = msg.pose
    elif isinstance(msg, (PoseWithCovarianceStamped, Odometry)):
        pose = msg.pose.pose
    else:
        raise InputError(
            f"pose topic type {type(msg).__name__} is not supported; use PoseStamped, "
            "PoseWithCovarianceStamped or nav_msgs/Odometry"
        )
    return stamp_to_ns(msg.header.stamp), pose_to_matrix(pose)


def matrix_to_pose_stamped(T: np.ndarray, stamp_ns: int, frame_id: str) -> PoseStamped:
    """(4, 4) pose -> PoseStamped in ``frame_id``."""
    return PoseStamped(header=make_header(stamp_ns, frame_id), pose=matrix_to_pose(T))
