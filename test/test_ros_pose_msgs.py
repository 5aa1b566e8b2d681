"""Tests of zipmvs_ros.ros.poses: pose messages -> (stamp, 4x4) and back."""
from __future__ import annotations

import numpy as np
import pytest
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped, TransformStamped
from nav_msgs.msg import Odometry
from rclpy.serialization import deserialize_message, serialize_message

from zipmvs_ros.errors import InputError
from zipmvs_ros.ros.conversions import ns_to_stamp
from zipmvs_ros.ros.poses import matrix_to_pose, matrix_to_pose_stamped, pose_msg_to_matrix, pose_to_matrix

# 90 degrees about z, then translation (1, 2, 3).
Q90Z = (0.0, 0.0, np.sqrt(0.5), np.sqrt(0.5))
T90Z = np.array([[0.0, -1.0, 0.0, 1.0], [1.0, 0.0, 0.0, 2.0], [0.0, 0.0, 1.0, 3.0], [0.0, 0.0, 0.0, 1.0]])


def _fill(pose: object, q: tuple[float, float, float, float] = Q90Z,
          xyz: tuple[float, float, float] = (1.0, 2.0, 3.0)) -> None:
    pose.position.x, pose.position.y, pose.position.z = xyz
    pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w = q


def _messages() -> list[object]:
    ps = PoseStamped()
    _fill(ps.pose)
    pc = PoseWithCovarianceStamped()
    _fill(pc.pose.pose)
    od = Odometry(child_frame_id="base_link")
    _fill(od.pose.pose)
    for m in (ps, pc, od):
        m.header.stamp = ns_to_stamp(12_345_678_901)
        m.header.frame_id = "odom"
    return [ps, pc, od]


class TestPoseMessages:
    @pytest.mark.parametrize("index", [0, 1, 2])
    def test_each_type(self, index: int) -> None:
        msg = _messages()[index]
        msg = deserialize_message(serialize_message(msg), type(msg))
        stamp, T = pose_msg_to_matrix(msg)
        assert stamp == 12_345_678_901
        np.testing.assert_allclose(T, T90Z, atol=1e-12)

    def test_round_trip(self) -> None:
        T = T90Z.copy()
        msg = matrix_to_pose_stamped(T, 5, "map")
        assert msg.header.frame_id == "map" and msg.pose.orientation.w >= 0
        stamp, back = pose_msg_to_matrix(msg)
        assert stamp == 5
        np.testing.assert_allclose(back, T, atol=1e-12)

    def test_tiny_quaternion_drift_normalised(self) -> None:
        pose = matrix_to_pose(np.eye(4))
        pose.orientation.w = 1.0 + 5e-4
        np.testing.assert_allclose(pose_to_matrix(pose), np.eye(4), atol=1e-12)

    @pytest.mark.parametrize(
        "q", [(0.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.01), (np.nan, 0.0, 0.0, 1.0), (0.0, np.inf, 0.0, 1.0)]
    )
    def test_bad_quaternion_rejected(self, q: tuple[float, float, float, float]) -> None:
        msg = PoseStamped()
        _fill(msg.pose, q=q)
        with pytest.raises(InputError, match="invalid pose message"):
            pose_msg_to_matrix(msg)

    def test_nan_position_rejected(self) -> None:
        msg = Odometry()
        _fill(msg.pose.pose, xyz=(0.0, float("nan"), 0.0))
        with pytest.raises(InputError, match="NaN"):
            pose_msg_to_matrix(msg)

    def test_unsupported_type(self) -> None:
        with pytest.raises(InputError, match="TransformStamped"):
            pose_msg_to_matrix(TransformStamped())
