"""Tests of zipmvs_ros.core.poses: quaternions, SLERP, PoseBuffer, extrinsics."""
from __future__ import annotations

import logging

import numpy as np
import pytest

from zipmvs_ros.errors import InputError
from zipmvs_ros.core.poses import (
    AddResult,
    PoseBuffer,
    camera_pose,
    extrinsic_from_params,
    interpolate_pose,
    pose_from_xyz_quat,
    pose_to_xyz_quat,
    quat_to_rotmat,
    rotation_angle_deg,
    rotmat_to_quat,
    slerp,
    validate_quaternion,
)


def _axis_angle_quat(axis: list[float], angle_rad: float) -> np.ndarray:
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    return np.concatenate([a * np.sin(angle_rad / 2), [np.cos(angle_rad / 2)]])


def _rot_z(angle_rad: float) -> np.ndarray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class TestQuaternion:
    def test_rotation_about_z_matches_analytic_matrix(self) -> None:
        R = quat_to_rotmat(_axis_angle_quat([0, 0, 1], np.pi / 3))
        np.testing.assert_allclose(R, _rot_z(np.pi / 3), atol=1e-12)

    def test_identity(self) -> None:
        np.testing.assert_allclose(quat_to_rotmat([0, 0, 0, 1]), np.eye(3), atol=0)

    @pytest.mark.parametrize("angle", [0.0, 0.3, np.pi / 2, np.pi - 1e-6, np.pi])
    @pytest.mark.parametrize("axis", [[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, -2, 0.5]])
    def test_round_trip_all_branches(self, axis: list[float], angle: float) -> None:
        q = _axis_angle_quat(axis, angle)
        q_back = rotmat_to_quat(quat_to_rotmat(q))
        # q and -q are the same rotation; rotmat_to_quat returns w >= 0.
        sign = 1.0 if q[3] >= 0 else -1.0
        if abs(q[3]) < 1e-9:
            sign = np.sign(np.dot(q, q_back))
        np.testing.assert_allclose(q_back, sign * q, atol=1e-9)
        assert q_back[3] >= 0

    def test_tiny_norm_error_is_normalised(self) -> None:
        q = validate_quaternion([0.0, 0.0, 0.0, 1.0005])
        np.testing.assert_allclose(q, [0, 0, 0, 1])

    @pytest.mark.parametrize(
        "bad", [[0, 0, 0, 0], [0, 0, 0, 1.01], [np.nan, 0, 0, 1], [0, 0, np.inf, 1], [0, 0, 1]]
    )
    def test_bad_quaternions_rejected(self, bad: list[float]) -> None:
        with pytest.raises(InputError):
            quat_to_rotmat(bad)

    def test_non_rotation_matrix_rejected(self) -> None:
        with pytest.raises(InputError):
            rotmat_to_quat(np.diag([1.0, 1.0, -1.0]))


class TestSlerp:
    def test_midpoint_of_z_rotations(self) -> None:
        q0 = _axis_angle_quat([0, 0, 1], 0.2)
        q1 = _axis_angle_quat([0, 0, 1], 1.0)
        np.testing.assert_allclose(quat_to_rotmat(slerp(q0, q1, 0.5)), _rot_z(0.6), atol=1e-12)

    def test_endpoints(self) -> None:
        q0 = _axis_angle_quat([1, 1, 0], 0.4)
        q1 = _axis_angle_quat([0, 1, 1], 2.0)
        np.testing.assert_allclose(slerp(q0, q1, 0.0), q0, atol=1e-12)
        np.testing.assert_allclose(slerp(q0, q1, 1.0), q1, atol=1e-12)

    def test_takes_shorter_arc(self) -> None:
        q0 = _axis_angle_quat([0, 0, 1], 0.1)
        q1 = -_axis_angle_quat([0, 0, 1], 0.3)  # same rotation as +q, opposite hemisphere
        np.testing.assert_allclose(quat_to_rotmat(slerp(q0, q1, 0.5)), _rot_z(0.2), atol=1e-12)

    def test_constant_angular_rate(self) -> None:
        q0 = _axis_angle_quat([1, 0, 0], 0.0)
        q1 = _axis_angle_quat([1, 0, 0], 1.5)
        for t in (0.1, 0.25, 0.8):
            assert rotation_angle_deg(quat_to_rotmat(slerp(q0, q1, t))) == pytest.approx(np.degrees(1.5 * t))

    def test_nearly_identical_quaternions(self) -> None:
        q0 = _axis_angle_quat([0, 1, 0], 1e-9)
        q1 = _axis_angle_quat([0, 1, 0], 3e-9)
        q = slerp(q0, q1, 0.5)
        assert np.linalg.norm(q) == pytest.approx(1.0)
        np.testing.assert_allclose(q, _axis_angle_quat([0, 1, 0], 2e-9), atol=1e-15)


class TestPoseHelpers:
    def test_interpolate_pose_midpoint(self) -> None:
        T0 = pose_from_xyz_quat([0, 0, 0], _axis_angle_quat([0, 0, 1], 0.0))
        T1 = pose_from_xyz_quat([2, -4, 6], _axis_angle_quat([0, 0, 1], np.pi / 2))
        Tm = interpolate_pose(T0, T1, 0.5)
        np.testing.assert_allclose(Tm[:3, 3], [1, -2, 3], atol=1e-12)
        np.testing.assert_allclose(Tm[:3, :3], _rot_z(np.pi / 4), atol=1e-12)

    def test_xyz_quat_round_trip(self) -> None:
        q = _axis_angle_quat([0.3, -1, 2], 2.5)
        T = pose_from_xyz_quat([1, 2, 3], q)
        xyz, q_back = pose_to_xyz_quat(T)
        np.testing.assert_allclose(xyz, [1, 2, 3])
        np.testing.assert_allclose(q_back, q, atol=1e-12)

    def test_nan_translation_rejected(self) -> None:
        with pytest.raises(InputError):
            pose_from_xyz_quat([0, np.nan, 0], [0, 0, 0, 1])

    def test_extrinsic_of_forward_looking_camera(self) -> None:
        # REP 103: body x forward, y left, z up; optical z forward, x right, y down.
        body_T_cam = extrinsic_from_params([0.1, 0.0, 0.5], [-0.5, 0.5, -0.5, 0.5])
        np.testing.assert_allclose(body_T_cam[:3, 2], [1, 0, 0], atol=1e-12)  # optical z = body x
        np.testing.assert_allclose(body_T_cam[:3, 0], [0, -1, 0], atol=1e-12)  # optical x = -body y
        np.testing.assert_allclose(body_T_cam[:3, 1], [0, 0, -1], atol=1e-12)  # optical y = -body z
        world_T_body = pose_from_xyz_quat([5, 0, 0], _axis_angle_quat([0, 0, 1], np.pi / 2))
        world_T_cam = camera_pose(world_T_body, body_T_cam)
        # Camera 0.1 m ahead of a body facing +y, 0.5 m up: centre at (5, 0.1, 0.5), looking along +y.
        np.testing.assert_allclose(world_T_cam[:3, 3], [5, 0.1, 0.5], atol=1e-12)
        np.testing.assert_allclose(world_T_cam[:3, 2], [0, 1, 0], atol=1e-12)

    def test_extrinsic_param_lengths_checked(self) -> None:
        with pytest.raises(InputError, match="3 values"):
            extrinsic_from_params([0, 0], [0, 0, 0, 1])
        with pytest.raises(InputError, match="4 values"):
            extrinsic_from_params([0, 0, 0], [0, 0, 1])


def _pose_at(x: float, yaw: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = _rot_z(yaw)
    T[0, 3] = x
    return T


class TestPoseBuffer:
    def test_midpoint_interpolation_is_exact(self) -> None:
        buf = PoseBuffer()
        buf.add(1_000, _pose_at(0.0, 0.0))
        buf.add(3_000, _pose_at(4.0, 1.0))
        T = buf.interpolate(2_000, tolerance_ns=10_000)
        assert T is not None
        np.testing.assert_allclose(T, _pose_at(2.0, 0.5), atol=1e-12)
        T = buf.interpolate(1_500, tolerance_ns=10_000)
        np.testing.assert_allclose(T, _pose_at(1.0, 0.25), atol=1e-12)

    def test_exact_stamp_returns_sample(self) -> None:
        buf = PoseBuffer()
        poses = [_pose_at(float(i), 0.1 * i) for i in range(5)]
        for i, T in enumerate(poses):
            buf.add(i * 100, T)
        out = buf.interpolate(300, tolerance_ns=0)
        np.testing.assert_array_equal(out, poses[3])
        out[0, 3] = 99.0  # a copy: the buffer is not changed through it
        np.testing.assert_array_equal(buf.interpolate(300, tolerance_ns=0), poses[3])

    def test_out_of_range_and_gaps_give_none(self) -> None:
        buf = PoseBuffer()
        assert buf.interpolate(5, 10) is None  # empty
        buf.add(100, _pose_at(0.0, 0.0))
        buf.add(200, _pose_at(1.0, 0.0))
        buf.add(1_000, _pose_at(2.0, 0.0))
        assert buf.interpolate(99, 1_000) is None
        assert buf.interpolate(1_001, 1_000) is None
        assert buf.interpolate(150, 100) is not None
        assert buf.interpolate(500, 100) is None  # bracketing gap 800 > 100
        assert buf.interpolate(500, 800) is not None

    def test_bounded_length_drops_oldest(self) -> None:
        buf = PoseBuffer(max_len=3)
        for i in range(5):
            buf.add(i, _pose_at(float(i), 0.0))
        assert len(buf) == 3
        assert buf.time_range_ns == (2, 4)
        assert buf.interpolate(1, 10) is None

    def test_backwards_stamp_resets(self, caplog: pytest.LogCaptureFixture) -> None:
        buf = PoseBuffer()
        for i in range(1, 4):
            buf.add(i * 1_000, _pose_at(float(i), 0.0))
        with caplog.at_level(logging.DEBUG):
            assert buf.add(500, _pose_at(9.0, 0.0)) is AddResult.RESET
        # Said at debug level only: the node reports resets itself, throttled (issue 21).
        assert "went back" in caplog.text and all(r.levelno == logging.DEBUG for r in caplog.records)
        assert buf.resets == 1
        assert len(buf) == 1
        assert buf.interpolate(2_000, 10_000) is None
        assert buf.add(1_500, _pose_at(10.0, 0.0)) is AddResult.APPENDED
        np.testing.assert_allclose(buf.interpolate(1_000, 10_000)[:3, 3], [9.5, 0, 0])

    def test_small_backward_step_inserted_inside_window(self) -> None:
        buf = PoseBuffer(reorder_window_ns=50)
        buf.add(100, _pose_at(0.0, 0.0))
        buf.add(200, _pose_at(2.0, 0.0))
        assert buf.add(160, _pose_at(1.0, 0.0)) is AddResult.INSERTED
        assert buf.resets == 0
        np.testing.assert_allclose(buf.interpolate(130, 100)[:3, 3], [0.5, 0, 0])
        assert buf.add(100, _pose_at(3.0, 0.0)) is AddResult.RESET  # 100 ns back > window

    def test_duplicate_stamp_replaces(self) -> None:
        buf = PoseBuffer()
        buf.add(100, _pose_at(0.0, 0.0))
        buf.add(200, _pose_at(1.0, 0.0))
        assert buf.add(200, _pose_at(5.0, 0.0)) is AddResult.REPLACED
        assert len(buf) == 2
        np.testing.assert_allclose(buf.interpolate(200, 0)[:3, 3], [5, 0, 0])

    def test_invalid_samples_rejected(self) -> None:
        buf = PoseBuffer()
        bad = _pose_at(0.0, 0.0)
        bad[0, 3] = np.nan
        with pytest.raises(InputError):
            buf.add(1, bad)
        scaled = _pose_at(0.0, 0.0)
        scaled[:3, :3] *= 1.1
        with pytest.raises(InputError):
            buf.add(1, scaled)
        with pytest.raises(InputError):
            buf.add_xyz_quat(1, [0, 0, 0], [0, 0, 0, 2])
        with pytest.raises(InputError):
            buf.add(-1, _pose_at(0.0, 0.0))
        assert len(buf) == 0

    def test_bad_construction_rejected(self) -> None:
        with pytest.raises(InputError):
            PoseBuffer(max_len=1)
        with pytest.raises(InputError):
            PoseBuffer(reorder_window_ns=-1)

    def test_circle_orbit_interpolation_close_to_truth(self) -> None:
        # Camera orbiting at radius 2 m, 100 Hz samples; interpolated poses at 30 Hz stamps.
        buf = PoseBuffer()
        period_ns = 10_000_000_000
        for k in range(0, 201):
            t = k * 10_000_000
            a = 2 * np.pi * t / period_ns
            T = np.eye(4)
            T[:3, :3] = _rot_z(a)
            T[:3, 3] = [2 * np.cos(a), 2 * np.sin(a), 0.0]
            buf.add(t, T)
        for t in (33_333_333, 1_234_567_891, 1_999_999_999):
            a = 2 * np.pi * t / period_ns
            T = buf.interpolate(t, tolerance_ns=20_000_000)
            assert T is not None
            np.testing.assert_allclose(T[:3, :3], _rot_z(a), atol=1e-9)  # SLERP exact on one axis
            np.testing.assert_allclose(T[:3, 3], [2 * np.cos(a), 2 * np.sin(a), 0.0], atol=1e-4)
