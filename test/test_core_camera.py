"""Pixel-centre convention of K scaling, pose inversion and back-projection."""
from __future__ import annotations

import numpy as np
import pytest

from zipmvs_ros.core.camera import backproject, invert_pose, scale_intrinsics, validate_intrinsics, validate_pose
from zipmvs_ros.errors import InputError


def test_scale_intrinsics_maps_pixel_edges_and_centres() -> None:
    K = np.array([[100.0, 0.0, 31.5], [0.0, 100.0, 23.5], [0.0, 0.0, 1.0]])  # centred, 64 x 48
    K2 = scale_intrinsics(K, (48, 64), (24, 32))
    # The image centre stays the centre: (31.5 + 0.5) / 2 - 0.5 = 15.5 = (32 - 1) / 2.
    assert K2[0, 2] == pytest.approx(15.5) and K2[1, 2] == pytest.approx(11.5)
    assert K2[0, 0] == pytest.approx(50.0) and K2[1, 1] == pytest.approx(50.0)
    # A 3D point projects to the same relative position in both images (edge -0.5 maps to -0.5).
    X = np.array([0.1, -0.05, 1.0])
    p = K @ X / X[2]
    p2 = K2 @ X / X[2]
    assert (p2[0] + 0.5) == pytest.approx((p[0] + 0.5) * 0.5)
    assert (p2[1] + 0.5) == pytest.approx((p[1] + 0.5) * 0.5)
    # Round trip.
    assert np.allclose(scale_intrinsics(K2, (24, 32), (48, 64)), K)


def test_invert_and_validate_pose() -> None:
    a = 0.3
    T = np.eye(4)
    T[:3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
    T[:3, 3] = [1.0, 2.0, 3.0]
    assert np.allclose(invert_pose(T) @ T, np.eye(4))
    bad = T.copy()
    bad[0, 0] = np.nan
    with pytest.raises(InputError, match="NaN"):
        validate_pose(bad)
    bad = T.copy()
    bad[:3, :3] *= 2
    with pytest.raises(InputError, match="orthonormal"):
        validate_pose(bad)


def test_validate_intrinsics_rejects_zero_k() -> None:
    with pytest.raises(InputError, match="focal"):
        validate_intrinsics(np.zeros((3, 3)) + np.diag([0, 0, 1]))


def test_backproject_reprojects_to_pixel() -> None:
    K = np.array([[80.0, 0.0, 20.0], [0.0, 80.0, 15.0], [0.0, 0.0, 1.0]])
    depth = np.full((30, 40), 2.0)
    pts = backproject(depth, K)
    proj = pts @ K.T
    uv = proj[..., :2] / proj[..., 2:]
    assert np.allclose(uv[7, 11], [11.0, 7.0])
    assert np.allclose(pts[..., 2], 2.0)


def test_depth_agreement_is_exact_for_consistent_maps_and_sees_a_pose_error() -> None:
    """A fronto-parallel plane seen by two cameras 0.2 m apart: the reference's depth moved into
    the source agrees with the source's own depth to rounding; a source pose 5 cm too far along
    z shows as a 2.5 % disagreement at 2 m; points that fall outside the source are left out."""
    from zipmvs_ros.core.camera import depth_agreement

    K = np.array([[100.0, 0, 32.0], [0, 100.0, 24.0], [0, 0, 1]])
    depth = np.full((48, 64), 2.0)
    depth[0, 0] = np.nan
    ref, src = np.eye(4), np.eye(4)
    src[0, 3] = 0.2  # 10 px of disparity at 2 m: a strip of the reference falls outside
    rel = depth_agreement(depth, K, ref, depth, K, src)
    assert 0 < rel.size < 48 * 64 - 1
    assert np.abs(rel).max() < 1e-9
    wrong = src.copy()
    wrong[2, 3] = -0.05  # the source really stood 5 cm further back
    rel = depth_agreement(depth, K, ref, depth, K, wrong)
    assert np.allclose(rel, 0.05 / 2.05)
    assert depth_agreement(depth, K, ref, np.full((48, 64), np.nan), K, src).size == 0
