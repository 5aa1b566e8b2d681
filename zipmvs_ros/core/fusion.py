"""Multi-view depth fusion: geometric consistency filtering and a coloured world point cloud.

This is the one fusion implementation of zipmvs_ros; the offline tool fuses a whole scene with
:func:`fuse_depth_maps`, the running node fuses each new reference with :func:`fuse_view` and
accumulates the result in a :class:`zipmvs_ros.core.voxel_map.VoxelMap`.

Algorithm (as in MVSNet / PatchmatchNet evaluation), for every reference pixel p with depth d:

1. lift p with d into the world and project it into a source view at p_s (depth z_s > 0 and p_s
   inside the source image, else that source is not consistent);
2. read the source depth d_s at p_s bilinearly (NaN neighbours get zero weight, see
   :func:`sample_bilinear`);
3. lift p_s with d_s and reproject into the reference at p' with depth d';
4. the source is consistent when ``|p' - p| < geo_pixel`` and ``|d' - d| / d < geo_depth``.

A pixel is kept when its confidence is ``> conf_threshold`` and at least ``min_consistent``
sources are consistent. Its fused depth is the mean of d and the consistent d'; it is lifted at
p to the world and coloured from the view's image (resized to the depth resolution).

Conventions follow :mod:`zipmvs_ros.core.camera` (pixel centres at integers, ``world_T_cam``
poses, z-depth).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Sequence

import cv2
import numpy as np

from zipmvs_ros.core.camera import invert_pose, validate_intrinsics, validate_pose
from zipmvs_ros.errors import ConfigError, InputError
from zipmvs_ros.core.voxel_map import check_cloud

LOGGER = logging.getLogger(__name__)

#: Points closer to a camera than this (in scene units) are treated as behind it.
_MIN_Z = 1e-6


@dataclass(frozen=True)
class FusionConfig:
    """Thresholds of the fusion.

    Attributes:
        conf_threshold: keep a pixel only when its confidence is strictly above this, in [0, 1).
        geo_pixel: largest reprojection error in reference pixels for a consistent source (> 0).
        geo_depth: largest relative depth difference |d' - d| / d for a consistent source (> 0).
        min_consistent: least number of consistent sources a kept pixel needs (>= 0; 0 turns the
            geometric check off and keeps every confident pixel). Typical: 3 of 4 sources on DTU.
        min_sample_weight: bilinear reads of the source depth need at least this share of the
            interpolation weight on valid (finite, positive) neighbours, in (0, 1].
    """

    conf_threshold: float = 0.3
    geo_pixel: float = 1.0
    geo_depth: float = 0.01
    min_consistent: int = 3
    min_sample_weight: float = 0.5

    def __post_init__(self) -> None:
        if not (np.isfinite(self.conf_threshold) and 0.0 <= self.conf_threshold < 1.0):
            raise ConfigError(f"conf_threshold must be in [0, 1), got {self.conf_threshold}")
        if not (np.isfinite(self.geo_pixel) and self.geo_pixel > 0.0):
            raise ConfigError(f"geo_pixel must be a positive number of pixels, got {self.geo_pixel}")
        if not (np.isfinite(self.geo_depth) and self.geo_depth > 0.0):
            raise ConfigError(f"geo_depth must be a positive relative difference, got {self.geo_depth}")
        if isinstance(self.min_consistent, bool) or not isinstance(self.min_consistent, (int, np.integer)):
            raise ConfigError(f"min_consistent must be an integer, got {self.min_consistent!r}")
        if self.min_consistent < 0:
            raise ConfigError(f"min_consistent must be >= 0, got {self.min_consistent}")
        if not (np.isfinite(self.min_sample_weight) and 0.0 < self.min_sample_weight <= 1.0):
            raise ConfigError(f"min_sample_weight must be in (0, 1], got {self.min_sample_weight}")


@dataclass
class DepthView:
    """One estimated depth map with its camera, ready for fusion.

    Attributes:
        depth: (H, W) z-depth; NaN, Inf or <= 0 means no estimate. Stored as float32.
        confidence: (H, W) in [0, 1] (NaN counts as 0); None means all ones. Stored as float32.
        K: (3, 3) intrinsics at the depth resolution (H, W).
        world_T_cam: (4, 4) camera optical frame -> world.
        image: (h, w, 3) uint8 RGB colours, any resolution (resized to (H, W) for colouring).
    """

    depth: np.ndarray
    confidence: np.ndarray | None
    K: np.ndarray
    world_T_cam: np.ndarray
    image: np.ndarray

    def __post_init__(self) -> None:
        depth = np.asarray(self.depth)
        if depth.ndim != 2 or depth.shape[0] < 1 or depth.shape[1] < 1:
            raise InputError(f"depth must be a non-empty (H, W) array, got shape {depth.shape}")
        if not np.issubdtype(depth.dtype, np.floating):
            raise InputError(f"depth must be floating point (NaN = no estimate), got {depth.dtype}")
        self.depth = depth.astype(np.float32, copy=False)
        if self.confidence is None:
            self.confidence = np.ones(depth.shape, dtype=np.float32)
        conf = np.asarray(self.confidence, dtype=np.float32)
        if conf.shape != depth.shape:
            raise InputError(f"confidence shape {conf.shape} != depth shape {depth.shape}")
        finite = conf[np.isfinite(conf)]
        if finite.size and (finite.min() < 0.0 or finite.max() > 1.0):
            raise InputError(
                f"confidence must lie in [0, 1], got range [{finite.min()}, {finite.max()}]")
        self.confidence = conf
        self.K = validate_intrinsics(self.K)
        self.world_T_cam = validate_pose(self.world_T_cam)
        img = np.asarray(self.image)
        if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
            raise InputError(f"image must be (h, w, 3) uint8 RGB, got {img.shape} {img.dtype}")
        self.image = img

    @property
    def hw(self) -> tuple[int, int]:
        """(H, W) of the depth map."""
        return int(self.depth.shape[0]), int(self.depth.shape[1])


@dataclass
class ViewFusion:
    """Fusion result of one reference view.

    Attributes:
        mask: (H, W) bool, pixels kept.
        depth: (H, W) float32 fused depth, NaN where not kept.
        num_consistent: (H, W) int32 number of consistent sources per pixel.
        xyz: (M, 3) float32 world points of the kept pixels (row-major pixel order).
        rgb: (M, 3) uint8 colours of those points.
    """

    mask: np.ndarray
    depth: np.ndarray
    num_consistent: np.ndarray
    xyz: np.ndarray
    rgb: np.ndarray


@dataclass
class FusionResult:
    """Fusion result of a set of views.

    Attributes:
        masks: per view, (H_i, W_i) bool pixels kept.
        depths: per view, (H_i, W_i) float32 fused depth, NaN where not kept.
        xyz: (M, 3) float32 world points, view 0's first, then view 1's, ...
        rgb: (M, 3) uint8 colours.
        kept_counts: (V,) int64 points each view contributed (sums to M).
    """

    masks: list[np.ndarray]
    depths: list[np.ndarray]
    xyz: np.ndarray
    rgb: np.ndarray
    kept_counts: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))


def sample_bilinear(values_hw: np.ndarray, u: np.ndarray, v: np.ndarray,
                    min_weight: float = 0.5) -> np.ndarray:
    """Bilinearly read a map that has holes, at continuous pixel coordinates.

    Pixel (c, r) has its centre at (u, v) = (c, r). Only coordinates in [0, W - 1] x [0, H - 1]
    (between the outermost pixel centres) are read; outside that the result is NaN, so nothing
    is extrapolated past the image border (a replicated border would bias the fused depth by
    the depth gradient). Neighbours that are NaN, Inf or <= 0 get zero weight and the others are
    renormalised; when the valid share of the weight is below ``min_weight`` the result is NaN.

    Args:
        values_hw: (H, W) map (e.g. depth), invalid entries NaN / Inf / <= 0.
        u: (N,) column coordinates.
        v: (N,) row coordinates.
        min_weight: least valid interpolation weight, in (0, 1].

    Returns:
        (N,) float64 samples, NaN where no valid value could be read.
    """
    vals = np.asarray(values_hw, dtype=np.float64)
    if vals.ndim != 2:
        raise InputError(f"values_hw must be (H, W), got shape {vals.shape}")
    u = np.asarray(u, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    if u.shape != v.shape:
        raise InputError(f"u and v must have the same shape, got {u.shape} and {v.shape}")
    h, w = vals.shape
    out = np.full(u.shape, np.nan)
    inside = (u >= 0.0) & (u <= w - 1.0) & (v >= 0.0) & (v <= h - 1.0)
    if not np.any(inside):
        return out
    uc = u[inside]
    vc = v[inside]
    u0 = np.minimum(np.floor(uc).astype(np.int64), max(w - 2, 0))
    v0 = np.minimum(np.floor(vc).astype(np.int64), max(h - 2, 0))
    u1 = np.minimum(u0 + 1, w - 1)
    v1 = np.minimum(v0 + 1, h - 1)
    fu = uc - u0
    fv = vc - v0
    total = np.zeros(uc.shape)
    weight_sum = np.zeros(uc.shape)
    for rows, cols, wgt in ((v0, u0, (1 - fu) * (1 - fv)), (v0, u1, fu * (1 - fv)),
                            (v1, u0, (1 - fu) * fv), (v1, u1, fu * fv)):
        val = vals[rows, cols]
        ok = np.isfinite(val) & (val > 0.0)
        wgt = np.where(ok, wgt, 0.0)
        total += wgt * np.where(ok, val, 0.0)
        weight_sum += wgt
    good = weight_sum >= min_weight - 1e-12
    res = np.full(uc.shape, np.nan)
    res[good] = total[good] / weight_sum[good]
    out[inside] = res
    return out


def _pixel_rays(K: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(N,) pixel coordinates -> (N, 3) camera rays with z = 1 (K^-1 [u, v, 1])."""
    fx, fy, cx, cy, skew = K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]
    y = (v - cy) / fy
    x = (u - cx - skew * y) / fx
    return np.stack([x, y, np.ones_like(x)], axis=-1)


def _project(K: np.ndarray, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N, 3) camera points -> pixel (u, v) and depth z; u, v are NaN where z <= _MIN_Z."""
    z = pts[:, 2]
    front = z > _MIN_Z
    zs = np.where(front, z, np.nan)
    uvw = pts @ K.T
    return uvw[:, 0] / zs, uvw[:, 1] / zs, z


def _source_consistency(ref: DepthView, src: DepthView, u: np.ndarray, v: np.ndarray,
                        d: np.ndarray, config: FusionConfig) -> tuple[np.ndarray, np.ndarray]:
    """Forward-backward check of reference pixels against one source view.

    Args:
        ref, src: the two views.
        u, v: (N,) reference pixel coordinates.
        d: (N,) their reference depths (valid, > 0).
        config: thresholds.

    Returns:
        consistent: (N,) bool.
        depth_back: (N,) float64 source depth reprojected into the reference (NaN if unusable).
    """
    src_T_ref = invert_pose(src.world_T_cam) @ ref.world_T_cam
    ref_T_src = invert_pose(src_T_ref)
    pts_ref = _pixel_rays(ref.K, u, v) * d[:, None]
    pts_src = pts_ref @ src_T_ref[:3, :3].T + src_T_ref[:3, 3]
    us, vs, _ = _project(src.K, pts_src)
    d_src = sample_bilinear(src.depth, us, vs, config.min_sample_weight)
    usable = np.isfinite(d_src)
    d_src_safe = np.where(usable, d_src, 1.0)
    us_safe = np.where(usable, us, 0.0)
    vs_safe = np.where(usable, vs, 0.0)
    back_src = _pixel_rays(src.K, us_safe, vs_safe) * d_src_safe[:, None]
    back_ref = back_src @ ref_T_src[:3, :3].T + ref_T_src[:3, 3]
    ur, vr, zr = _project(ref.K, back_ref)
    usable &= np.isfinite(ur)
    reproj_err = np.hypot(np.where(usable, ur - u, np.inf), np.where(usable, vr - v, np.inf))
    rel_depth = np.abs(zr - d) / d
    consistent = usable & (reproj_err < config.geo_pixel) & (rel_depth < config.geo_depth)
    return consistent, np.where(usable, zr, np.nan)


def view_colours(view: DepthView) -> np.ndarray:
    """The view's image at the depth resolution.

    Returns:
        (H, W, 3) uint8 RGB; area interpolation when shrinking, bilinear when enlarging (both
        follow the pixel-centre convention of :mod:`zipmvs_ros.core.camera`).
    """
    h, w = view.hw
    img = view.image
    if img.shape[:2] == (h, w):
        return img
    shrink = img.shape[0] >= h and img.shape[1] >= w
    interp = cv2.INTER_AREA if shrink else cv2.INTER_LINEAR
    return cv2.resize(img, (w, h), interpolation=interp)


def fuse_view(ref: DepthView, sources: Sequence[DepthView],
              config: FusionConfig | None = None) -> ViewFusion:
    """Filter one reference depth map against its sources and lift the kept pixels to the world.

    Args:
        ref: reference view, depth (H, W).
        sources: its source views (any resolutions).
        config: thresholds; defaults to ``FusionConfig()``.

    Returns:
        A :class:`ViewFusion` with (H, W) mask / fused depth / consistent counts and the
        (M, 3) world points with colours.
    """
    cfg = FusionConfig() if config is None else config
    h, w = ref.hw
    depth = ref.depth.astype(np.float64)
    conf = np.nan_to_num(ref.confidence, nan=0.0)
    candidates = np.isfinite(depth) & (depth > 0.0) & (conf > cfg.conf_threshold)
    rows, cols = np.nonzero(candidates)
    u = cols.astype(np.float64)
    v = rows.astype(np.float64)
    d = depth[rows, cols]
    count = np.zeros(d.shape, dtype=np.int32)
    depth_sum = d.copy()
    if d.size:
        for src in sources:
            consistent, d_back = _source_consistency(ref, src, u, v, d, cfg)
            count += consistent
            depth_sum += np.where(consistent, d_back, 0.0)
    keep = count >= cfg.min_consistent
    fused = depth_sum[keep] / (1.0 + count[keep])
    k_rows, k_cols = rows[keep], cols[keep]
    pts_cam = _pixel_rays(ref.K, k_cols.astype(np.float64), k_rows.astype(np.float64)) * fused[:, None]
    pts_world = pts_cam @ ref.world_T_cam[:3, :3].T + ref.world_T_cam[:3, 3]
    mask = np.zeros((h, w), dtype=bool)
    mask[k_rows, k_cols] = True
    fused_map = np.full((h, w), np.nan, dtype=np.float32)
    fused_map[k_rows, k_cols] = fused
    count_map = np.zeros((h, w), dtype=np.int32)
    count_map[rows, cols] = count
    rgb = view_colours(ref)[k_rows, k_cols]
    return ViewFusion(mask=mask, depth=fused_map, num_consistent=count_map,
                      xyz=pts_world.astype(np.float32), rgb=np.ascontiguousarray(rgb, dtype=np.uint8))


def _check_sources(sources: Sequence[Sequence[int]] | None, num_views: int) -> list[list[int]]:
    """Validate per-reference source index lists (default: every other view)."""
    if sources is None:
        return [[j for j in range(num_views) if j != i] for i in range(num_views)]
    if len(sources) != num_views:
        raise InputError(f"sources must have one list per view ({num_views}), got {len(sources)}")
    checked: list[list[int]] = []
    for i, lst in enumerate(sources):
        ids: list[int] = []
        for j in lst:
            if isinstance(j, bool) or not isinstance(j, (int, np.integer)):
                raise InputError(f"source index {j!r} of view {i} is not an integer")
            if not 0 <= j < num_views:
                raise InputError(f"source index {j} of view {i} is outside [0, {num_views})")
            if j == i:
                raise InputError(f"view {i} lists itself as a source")
            if int(j) in ids:
                raise InputError(f"view {i} lists source {j} twice")
            ids.append(int(j))
        checked.append(ids)
    return checked


def fuse_depth_maps(views: Sequence[DepthView], sources: Sequence[Sequence[int]] | None = None,
                    config: FusionConfig | None = None) -> FusionResult:
    """Fuse a set of depth maps into one coloured world point cloud.

    Args:
        views: V >= 1 depth views.
        sources: for each view the indices of its source views (e.g. from pair.txt, best first);
            None uses every other view.
        config: thresholds; defaults to ``FusionConfig()``.

    Returns:
        A :class:`FusionResult` (per-view masks, fused depths and kept counts; concatenated
        (M, 3) float32 xyz and (M, 3) uint8 rgb).
    """
    if len(views) == 0:
        raise InputError("fuse_depth_maps needs at least one view")
    for i, view in enumerate(views):
        if not isinstance(view, DepthView):
            raise InputError(f"views[{i}] must be a DepthView, got {type(view).__name__}")
    cfg = FusionConfig() if config is None else config
    src_ids = _check_sources(sources, len(views))
    masks, depths, xyzs, rgbs, counts = [], [], [], [], []
    for i, view in enumerate(views):
        res = fuse_view(view, [views[j] for j in src_ids[i]], cfg)
        masks.append(res.mask)
        depths.append(res.depth)
        xyzs.append(res.xyz)
        rgbs.append(res.rgb)
        counts.append(res.xyz.shape[0])
        LOGGER.debug("fusion: view %d kept %d of %d pixels", i, res.xyz.shape[0], res.mask.size)
    LOGGER.info("fusion: %d views -> %d points", len(views), int(sum(counts)))
    return FusionResult(masks=masks, depths=depths, xyz=np.concatenate(xyzs, axis=0),
                        rgb=np.concatenate(rgbs, axis=0), kept_counts=np.asarray(counts, dtype=np.int64))


def voxel_downsample(xyz: np.ndarray, rgb: np.ndarray, voxel: float) -> tuple[np.ndarray, np.ndarray]:
    """Replace the points of each voxel by their mean position and mean colour.

    Voxels are the cells ``floor(xyz / voxel)`` of a grid anchored at the origin.

    Args:
        xyz: (N, 3) finite points.
        rgb: (N, 3) uint8 colours.
        voxel: edge length of a voxel (> 0, scene units).

    Returns:
        xyz: (V, 3) float32 mean point per occupied voxel, ordered by voxel index (x, then y, z).
        rgb: (V, 3) uint8 mean colour, rounded to nearest.
    """
    if not (np.isfinite(voxel) and voxel > 0.0):
        raise ConfigError(f"voxel size must be positive, got {voxel}")
    pts, cols = check_cloud(xyz, rgb)
    if not np.all(np.isfinite(pts)):
        raise InputError("xyz contains NaN or Inf; drop invalid points before downsampling")
    if pts.shape[0] == 0:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8)
    cells = np.floor(pts / voxel).astype(np.int64)
    _, inverse, counts = np.unique(cells, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    n = counts.shape[0]
    sums = np.stack([np.bincount(inverse, weights=pts[:, k], minlength=n) for k in range(3)], axis=1)
    csums = np.stack([np.bincount(inverse, weights=cols[:, k].astype(np.float64), minlength=n)
                      for k in range(3)], axis=1)
    mean_xyz = sums / counts[:, None]
    mean_rgb = np.clip(np.rint(csums / counts[:, None]), 0, 255).astype(np.uint8)
    return mean_xyz.astype(np.float32), mean_rgb
