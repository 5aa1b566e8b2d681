"""Differentiable warping against analytic geometry: textured planes seen by two cameras."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from zipmvs_ros.core.camera import invert_pose
from zipmvs_ros.model.cost_volume import level_intrinsics, make_geometry, warp_features

H, W = 60, 80
K = np.array([[70.0, 0.0, 39.5], [0.0, 70.0, 29.5], [0.0, 0.0, 1.0]])


def texture(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Smooth, non-repeating texture of plane coordinates (a, b) -> (..., 3) in [0, 1]."""
    return np.stack(
        [
            0.5 + 0.25 * np.sin(7.1 * a) + 0.25 * np.cos(5.3 * b),
            0.5 + 0.25 * np.sin(4.3 * a + 3.1 * b) + 0.2 * np.cos(9.7 * b),
            0.5 + 0.3 * np.cos(6.1 * a - 2.3 * b),
        ],
        axis=-1,
    )


def render_plane(world_T_cam: np.ndarray, normal: np.ndarray, offset: float) -> tuple[np.ndarray, np.ndarray]:
    """Ray-cast the plane n.X = offset (world frame). Returns image (H, W, 3), depth (H, W)."""
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    rays_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    R, t = world_T_cam[:3, :3], world_T_cam[:3, 3]
    rays_w = rays_cam @ R.T
    s = (offset - normal @ t) / (rays_w @ normal)  # ray parameter = z-depth since ray z = 1
    pts = t + rays_w * s[..., None]
    return texture(pts[..., 0], pts[..., 1]), s


def pose(yaw_deg: float, tx: float, ty: float = 0.0) -> np.ndarray:
    a = math.radians(yaw_deg)
    T = np.eye(4)
    T[:3, :3] = np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
    T[:3, 3] = [tx, ty, 0.0]
    return T


@pytest.mark.parametrize(
    "normal, offset",
    [(np.array([0.0, 0.0, 1.0]), 2.0), (np.array([0.3, -0.2, 1.0]) / np.linalg.norm([0.3, -0.2, 1.0]), 2.0)],
    ids=["fronto_parallel", "tilted"],
)
def test_warp_matches_at_true_depth(normal: np.ndarray, offset: float) -> None:
    ref_T = pose(0.0, 0.0)
    src_T = pose(-3.0, 0.5, 0.05)
    ref_img, ref_depth = render_plane(ref_T, normal, offset)
    src_img, _ = render_plane(src_T, normal, offset)
    src_T_ref = torch.from_numpy(invert_pose(src_T) @ ref_T).float()[None]
    Kt = torch.from_numpy(K).float()[None]
    geom = make_geometry(Kt, Kt, src_T_ref, (H, W), (H, W))
    src = torch.from_numpy(src_img).float().permute(2, 0, 1)[None]
    depth = torch.from_numpy(ref_depth).float()[None, None]
    hyps = torch.cat([depth, depth * 0.85, depth * 1.2], dim=1)
    warped = warp_features(src, geom, hyps)[0]  # (3, D, H, W)
    ref = torch.from_numpy(ref_img).float().permute(2, 0, 1)
    inside = warped.abs().sum(0) > 0  # zero padding outside the source image
    errors = [(warped[:, j] - ref).abs().mean(0)[inside[j]].mean().item() for j in range(3)]
    assert inside[0].float().mean() > 0.6
    assert errors[0] < 0.01, errors
    assert errors[1] > 6 * errors[0] and errors[2] > 6 * errors[0], errors


def test_points_behind_camera_are_zero() -> None:
    Kt = torch.from_numpy(K).float()[None]
    flip = torch.eye(4)[None]
    flip[0, 2, 2] = -1.0  # source looks the other way: every point is behind it
    flip[0, 0, 0] = -1.0
    geom = make_geometry(Kt, Kt, flip, (H, W), (H, W))
    warped = warp_features(torch.ones(1, 2, H, W), geom, torch.full((1, 2, H, W), 3.0))
    assert warped.abs().max() == 0


def test_level_intrinsics_scale_rows() -> None:
    Kt = torch.from_numpy(K).float()
    K2 = level_intrinsics(Kt, 2)
    assert torch.allclose(K2[0], Kt[0] / 4) and torch.allclose(K2[1], Kt[1] / 4)
    assert torch.equal(K2[2], Kt[2])
