"""Tests of zipmvs_ros.core.fusion on a tilted plane seen by five cameras (analytic depth)."""
from __future__ import annotations

import numpy as np
import pytest

from zipmvs_ros.errors import ConfigError, InputError
from zipmvs_ros.core.fusion import (
    DepthView,
    FusionConfig,
    fuse_depth_maps,
    fuse_view,
    sample_bilinear,
    voxel_downsample,
)

H, W = 48, 64
K = np.array([[50.0, 0.0, 31.5], [0.0, 50.0, 23.5], [0.0, 0.0, 1.0]])
# World plane n . X = c: z = 5 + 0.2 x + 0.1 y.
PLANE_N = np.array([-0.2, -0.1, 1.0])
PLANE_C = 5.0
COLOURS = [(255, 0, 0), (0, 255, 0), (0, 0, 255), (255, 255, 0), (0, 255, 255)]


def _rot_y(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _poses() -> list[np.ndarray]:
    """Five cameras around the origin, each turned slightly towards the plane centre."""
    offsets = [(0.0, 0.0), (0.25, 0.0), (-0.25, 0.0), (0.0, 0.2), (0.0, -0.2)]
    poses = []
    for ox, oy in offsets:
        T = np.eye(4)
        T[:3, :3] = _rot_y(-ox * 0.1)
        T[:3, 3] = [ox, oy, 0.0]
        poses.append(T)
    return poses


def _plane_depth(world_T_cam: np.ndarray) -> np.ndarray:
    """(H, W) float32 exact z-depth of the plane seen from world_T_cam."""
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    R, t = world_T_cam[:3, :3], world_T_cam[:3, 3]
    s = (PLANE_C - PLANE_N @ t) / (rays @ R.T @ PLANE_N)
    return s.astype(np.float32)


def _views(noise: float = 0.0, seed: int = 0) -> list[DepthView]:
    rng = np.random.default_rng(seed)
    views = []
    for i, T in enumerate(_poses()):
        depth = _plane_depth(T)
        if noise:
            depth = (depth * (1.0 + noise * rng.standard_normal(depth.shape))).astype(np.float32)
        image = np.zeros((H, W, 3), np.uint8)
        image[:] = COLOURS[i]
        views.append(DepthView(depth=depth, confidence=np.full((H, W), 0.9, np.float32), K=K,
                               world_T_cam=T, image=image))
    return views


def _plane_distance(xyz: np.ndarray) -> np.ndarray:
    return np.abs(xyz.astype(np.float64) @ PLANE_N - PLANE_C) / np.linalg.norm(PLANE_N)


class TestFusionConfig:
    def test_defaults(self) -> None:
        cfg = FusionConfig()
        assert (cfg.geo_pixel, cfg.geo_depth) == (1.0, 0.01)

    @pytest.mark.parametrize("kwargs", [
        {"geo_pixel": 0.0}, {"geo_depth": -0.1}, {"conf_threshold": 1.0},
        {"conf_threshold": float("nan")}, {"min_consistent": -1}, {"min_consistent": 1.5},
        {"min_sample_weight": 0.0},
    ])
    def test_invalid(self, kwargs: dict) -> None:
        with pytest.raises(ConfigError):
            FusionConfig(**kwargs)

    def test_frozen(self) -> None:
        with pytest.raises(AttributeError):
            FusionConfig().geo_pixel = 2.0  # type: ignore[misc]


class TestSampleBilinear:
    def test_linear_function_exact(self) -> None:
        rows, cols = np.mgrid[0:5, 0:6].astype(np.float64)
        field = 1.0 + 2.0 * cols + 3.0 * rows
        u = np.array([0.0, 2.25, 4.5, 5.0])
        v = np.array([0.0, 1.75, 3.5, 4.0])
        np.testing.assert_allclose(sample_bilinear(field, u, v), 1.0 + 2.0 * u + 3.0 * v)

    def test_nan_neighbour_renormalised_or_rejected(self) -> None:
        field = np.array([[1.0, np.nan], [1.0, 1.0]])
        # 3/4 of the weight valid -> mean of the valid neighbours.
        assert sample_bilinear(field, np.array([0.5]), np.array([0.5]))[0] == pytest.approx(1.0)
        # Close to the NaN corner: valid weight 0.19 < 0.5 -> NaN.
        assert np.isnan(sample_bilinear(field, np.array([0.9]), np.array([0.1]))[0])

    def test_outside_is_nan(self) -> None:
        field = np.ones((3, 3))
        out = sample_bilinear(field, np.array([-0.1, 2.1, 1.0, 0.0, 2.0]),
                              np.array([1.0, 1.0, 2.01, 0.0, 2.0]))
        assert np.isnan(out[:3]).all() and out[3:] == pytest.approx([1.0, 1.0])


class TestFuseDepthMaps:
    def test_exact_plane_kept_and_on_plane(self) -> None:
        res = fuse_depth_maps(_views(), config=FusionConfig(min_consistent=3))
        assert len(res.masks) == 5 and res.kept_counts.shape == (5,)
        assert res.xyz.shape == (int(res.kept_counts.sum()), 3) and res.xyz.dtype == np.float32
        assert res.rgb.shape == res.xyz.shape and res.rgb.dtype == np.uint8
        for mask in res.masks:
            assert mask.shape == (H, W) and mask.mean() > 0.85
        assert _plane_distance(res.xyz).max() < 1e-4
        # Fused depth equals the true depth where kept, NaN elsewhere.
        truth = _plane_depth(_poses()[0])
        np.testing.assert_allclose(res.depths[0][res.masks[0]], truth[res.masks[0]], rtol=1e-5)
        assert np.isnan(res.depths[0][~res.masks[0]]).all()

    def test_colours_follow_view_order(self) -> None:
        res = fuse_depth_maps(_views())
        start = 0
        for i, n in enumerate(res.kept_counts):
            assert n > 0
            assert (res.rgb[start:start + n] == COLOURS[i]).all()
            start += n

    def test_outlier_patch_removed(self) -> None:
        views = _views()
        views[0].depth[10:20, 20:30] *= 1.08
        res = fuse_depth_maps(views, config=FusionConfig(min_consistent=2))
        assert not res.masks[0][10:20, 20:30].any()
        assert res.masks[0][30:, :].mean() > 0.9
        # Other views that read the patch edge (a blend of good and bad depth) may still pass the
        # 1 % test; their error is bounded by geo_depth, and most points stay exact.
        dist = _plane_distance(res.xyz)
        assert dist.max() < 0.01 * 6.5 and np.median(dist) < 1e-4

    def test_geo_depth_threshold_vs_noise(self) -> None:
        views = _views(noise=0.002, seed=1)
        loose = fuse_depth_maps(views, config=FusionConfig(geo_depth=0.02, min_consistent=3))
        tight = fuse_depth_maps(views, config=FusionConfig(geo_depth=0.0005, min_consistent=3))
        assert loose.masks[0].mean() > 0.8
        assert tight.masks[0].mean() < 0.1
        # Fusion averages the noise: fused points are nearer the plane than the raw noise.
        raw_err = 5.0 * 0.002
        assert np.median(_plane_distance(loose.xyz)) < 0.6 * raw_err

    def test_min_consistent_above_sources_removes_all(self) -> None:
        res = fuse_depth_maps(_views(), config=FusionConfig(min_consistent=5))
        assert res.xyz.shape == (0, 3) and not any(m.any() for m in res.masks)
        assert res.kept_counts.tolist() == [0] * 5

    def test_confidence_threshold(self) -> None:
        views = _views()
        views[0].confidence[:, : W // 2] = 0.2
        res = fuse_depth_maps(views, config=FusionConfig(conf_threshold=0.5, min_consistent=2))
        assert not res.masks[0][:, : W // 2].any()
        assert res.masks[0][:, W // 2:].mean() > 0.9

    def test_explicit_sources(self) -> None:
        views = _views()
        sources = [[1, 2], [0], [0], [0, 1], [2]]
        res = fuse_depth_maps(views, sources, FusionConfig(min_consistent=2))
        assert res.masks[0].any() and res.masks[3].any()
        assert not res.masks[1].any() and not res.masks[4].any()

    def test_nan_depth_and_colour_resize(self) -> None:
        views = _views()
        views[1].depth[:, :8] = np.nan
        # Image at twice the depth resolution, 2x2 blocks of one colour per depth pixel.
        small = np.zeros((H, W, 3), np.uint8)
        small[..., 0] = np.arange(W, dtype=np.uint8)[None, :] * 3
        small[..., 1] = np.arange(H, dtype=np.uint8)[:, None] * 5
        views[0].image = np.repeat(np.repeat(small, 2, axis=0), 2, axis=1)
        res = fuse_view(views[0], views[1:], FusionConfig(min_consistent=1))
        n = int(res.mask.sum())
        np.testing.assert_array_equal(res.rgb, small[res.mask])
        assert res.xyz.shape == (n, 3)
        res1 = fuse_view(views[1], [views[0]], FusionConfig(min_consistent=0))
        assert not res1.mask[:, :8].any() and res1.mask[:, 8:].all()

    def test_bad_inputs(self) -> None:
        views = _views()
        with pytest.raises(InputError):
            fuse_depth_maps([])
        with pytest.raises(InputError):
            fuse_depth_maps(views, [[1]] * 4)
        with pytest.raises(InputError):
            fuse_depth_maps(views, [[0], [0], [0], [0], [0]])
        with pytest.raises(InputError):
            fuse_depth_maps(views, [[1, 1], [0], [0], [0], [0]])
        with pytest.raises(InputError):
            fuse_depth_maps(views, [[7], [0], [0], [0], [0]])
        with pytest.raises(InputError):
            DepthView(depth=np.ones((4, 4), np.float32), confidence=np.ones((4, 5)), K=K,
                      world_T_cam=np.eye(4), image=np.zeros((4, 4, 3), np.uint8))
        with pytest.raises(InputError):
            DepthView(depth=np.ones((4, 4), np.float32), confidence=np.full((4, 4), 1.5), K=K,
                      world_T_cam=np.eye(4), image=np.zeros((4, 4, 3), np.uint8))
        with pytest.raises(InputError):
            DepthView(depth=np.ones((4, 4), np.uint16), confidence=None, K=K,
                      world_T_cam=np.eye(4), image=np.zeros((4, 4, 3), np.uint8))
        with pytest.raises(InputError):
            DepthView(depth=np.ones((4, 4), np.float32), confidence=None, K=K,
                      world_T_cam=np.eye(4), image=np.zeros((4, 4), np.uint8))


class TestVoxelDownsample:
    def test_exact_means(self) -> None:
        xyz = np.array([[0.1, 0.1, 0.1], [0.3, 0.2, 0.4], [1.2, 0.1, 0.1], [-0.1, 0.0, 0.0]])
        rgb = np.array([[10, 20, 30], [20, 40, 61], [5, 5, 5], [1, 2, 3]], np.uint8)
        out_xyz, out_rgb = voxel_downsample(xyz, rgb, 0.5)
        # Voxels (-1,0,0), (0,0,0), (2,0,0) in lexicographic order.
        np.testing.assert_allclose(out_xyz, [[-0.1, 0.0, 0.0], [0.2, 0.15, 0.25], [1.2, 0.1, 0.1]],
                                   rtol=1e-6)
        np.testing.assert_array_equal(out_rgb, [[1, 2, 3], [15, 30, 46], [5, 5, 5]])
        assert out_xyz.dtype == np.float32 and out_rgb.dtype == np.uint8

    def test_empty_and_errors(self) -> None:
        xyz, rgb = voxel_downsample(np.zeros((0, 3)), np.zeros((0, 3), np.uint8), 0.1)
        assert xyz.shape == (0, 3) and rgb.shape == (0, 3)
        with pytest.raises(ConfigError):
            voxel_downsample(np.zeros((1, 3)), np.zeros((1, 3), np.uint8), 0.0)
        with pytest.raises(InputError):
            voxel_downsample(np.full((1, 3), np.nan), np.zeros((1, 3), np.uint8), 0.1)
        with pytest.raises(InputError):
            voxel_downsample(np.zeros((2, 3)), np.zeros((2, 3), np.float32), 0.1)
