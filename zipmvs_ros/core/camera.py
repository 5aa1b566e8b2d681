"""Pinhole camera conventions used everywhere in zipmvs_ros.

Conventions (decided once, tested in test_core_camera.py):

* Pixel centres: the pixel with integer index (u, v) (column, row) has its centre at the
  continuous image coordinate (u, v), as in OpenCV and ROS CameraInfo. An image of width W
  spans [-0.5, W - 0.5].
* Resizing an image from (H, W) to (h, w) maps a coordinate x to (x + 0.5) * w / W - 0.5, so
  K scales as fx' = fx * w / W, cx' = (cx + 0.5) * w / W - 0.5 (same for rows with h / H).
* Poses are named by frame: ``world_T_cam`` maps points in the camera optical frame
  (x right, y down, z forward, REP 103) into the world frame. MVSNet ``extrinsic`` is
  ``cam_T_world``.
* Depth is the z coordinate in the optical frame, in the scene's units (metres for ROS).
"""
from __future__ import annotations

import numpy as np

from zipmvs_ros.errors import InputError


def scale_intrinsics(K: np.ndarray, src_hw: tuple[int, int], dst_hw: tuple[int, int]) -> np.ndarray:
    """Rescale a 3x3 intrinsic matrix from image size ``src_hw`` to ``dst_hw`` (H, W).

    Args:
        K: (3, 3) or (..., 3, 3) intrinsics valid at ``src_hw``.
        src_hw: (H, W) of the image K describes.
        dst_hw: (h, w) of the resized image.

    Returns:
        K' of the same shape, valid at ``dst_hw`` under the pixel-centre convention above.
    """
    K = np.asarray(K, dtype=np.float64)
    if K.shape[-2:] != (3, 3):
        raise InputError(f"K must be (..., 3, 3), got {K.shape}")
    sy = dst_hw[0] / src_hw[0]
    sx = dst_hw[1] / src_hw[1]
    out = K.copy()
    out[..., 0, 0] *= sx
    out[..., 0, 1] *= sx
    out[..., 0, 2] = (K[..., 0, 2] + 0.5) * sx - 0.5
    out[..., 1, 1] *= sy
    out[..., 1, 2] = (K[..., 1, 2] + 0.5) * sy - 0.5
    return out


def validate_intrinsics(K: np.ndarray) -> np.ndarray:
    """Check that ``K`` is a finite, invertible pinhole matrix; return it as float64 (3, 3)."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise InputError(f"K must be 3x3, got shape {K.shape}")
    if not np.all(np.isfinite(K)):
        raise InputError("K contains NaN or Inf")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputError(f"K has non-positive focal lengths fx={K[0, 0]}, fy={K[1, 1]}")
    if abs(K[2, 2] - 1.0) > 1e-6 or abs(K[2, 0]) > 1e-9 or abs(K[2, 1]) > 1e-9:
        raise InputError(f"K's last row must be [0, 0, 1], got {K[2].tolist()}")
    return K


def validate_pose(world_T_cam: np.ndarray, name: str = "world_T_cam") -> np.ndarray:
    """Check a 4x4 rigid transform (finite, orthonormal rotation, det +1); return float64."""
    T = np.asarray(world_T_cam, dtype=np.float64)
    if T.shape != (4, 4):
        raise InputError(f"{name} must be 4x4, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise InputError(f"{name} contains NaN or Inf")
    R = T[:3, :3]
    if np.abs(R @ R.T - np.eye(3)).max() > 1e-4 or np.linalg.det(R) < 0.0:
        raise InputError(f"{name} rotation is not orthonormal with det +1")
    if np.abs(T[3] - np.array([0.0, 0.0, 0.0, 1.0])).max() > 1e-9:
        raise InputError(f"{name} last row must be [0, 0, 0, 1]")
    return T


def invert_pose(T: np.ndarray) -> np.ndarray:
    """Invert a rigid 4x4 transform (a_T_b -> b_T_a)."""
    T = np.asarray(T, dtype=np.float64)
    out = np.eye(4)
    R = T[:3, :3]
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ T[:3, 3]
    return out


def backproject(depth_hw: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Lift a depth map to camera-frame points.

    Args:
        depth_hw: (H, W) z-depth.
        K: (3, 3) intrinsics at the depth map's resolution.

    Returns:
        (H, W, 3) points in the optical frame (NaN where depth is NaN).
    """
    h, w = depth_hw.shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    x = (u - K[0, 2]) / K[0, 0]
    y = (v - K[1, 2]) / K[1, 1]
    d = depth_hw.astype(np.float64)
    return np.stack([x * d, y * d, d], axis=-1)


def depth_agreement(ref_depth: np.ndarray, ref_K: np.ndarray, world_T_ref: np.ndarray,
                    src_depth: np.ndarray, src_K: np.ndarray, world_T_src: np.ndarray) -> np.ndarray:
    """How well two depth maps of one scene agree: every reference pixel with a depth is lifted,
    moved into the source camera and projected; where it lands inside the source (nearest pixel)
    on a valid source depth, the relative difference |z_src - z| / z between that depth and the
    point's own z in the source is returned. Occluded points count as disagreeing, so on a
    perfect pair the share that agrees is the share the source sees.

    Args:
        ref_depth, src_depth: (H, W) / (H', W') z-depth, NaN or <= 0 where unknown.
        ref_K, src_K: (3, 3) intrinsics at each map's resolution.
        world_T_ref, world_T_src: (4, 4) camera -> world.

    Returns:
        (n,) float64 relative differences, one per reference pixel that lands on a valid
        source depth.
    """
    pts = backproject(ref_depth, ref_K).reshape(-1, 3)
    pts = pts[np.isfinite(pts[:, 2]) & (pts[:, 2] > 0)]
    src_T_ref = invert_pose(world_T_src) @ np.asarray(world_T_ref, dtype=np.float64)
    cam = pts @ src_T_ref[:3, :3].T + src_T_ref[:3, 3]
    z = cam[:, 2]
    front = z > 1e-9
    cam, z = cam[front], z[front]
    uv = cam @ np.asarray(src_K, dtype=np.float64).T
    u = np.rint(uv[:, 0] / z).astype(np.int64)
    v = np.rint(uv[:, 1] / z).astype(np.int64)
    h, w = src_depth.shape
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    seen = src_depth[v[inside], u[inside]].astype(np.float64)
    z = z[inside]
    valid = np.isfinite(seen) & (seen > 0)
    return np.abs(seen[valid] - z[valid]) / z[valid]
