"""Tests of the synthetic generator: analytic ray casting, determinism, geometric consistency."""
from __future__ import annotations

import numpy as np
import pytest

from zipmvs_ros.core.camera import backproject
from zipmvs_ros.errors import ConfigError
from zipmvs_ros.core.frame import Frame
from zipmvs_ros.data.render import (
    Box, Cylinder, HeightField, Material, Quad, Scene, Sphere, ViewLighting, render_view,
)
from zipmvs_ros.data.scenes import pose, rotation
from zipmvs_ros.data.synthetic import (
    FAMILIES, FRAME_PERIOD_NS, HELDOUT_SEEDS, is_heldout, look_at, make_sample, render_sequence,
    training_seeds,
)
from zipmvs_ros.data.textures import Uniform

HW = (96, 128)


def _bilinear_valid(depth: np.ndarray, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear sample of depth at (u, v); ok is False where any of the 4 neighbours is invalid."""
    h, w = depth.shape
    u0 = np.clip(np.floor(u).astype(int), 0, w - 2)
    v0 = np.clip(np.floor(v).astype(int), 0, h - 2)
    fu, fv = u - u0, v - v0
    n = [depth[v0, u0], depth[v0, u0 + 1], depth[v0 + 1, u0], depth[v0 + 1, u0 + 1]]
    ok = np.all([np.isfinite(x) for x in n], axis=0)
    val = (n[0] * (1 - fu) + n[1] * fu) * (1 - fv) + (n[2] * (1 - fu) + n[3] * fu) * fv
    return val, ok


def reprojection_agreement(ref: Frame, src: Frame) -> tuple[float, float, int]:
    """Warp the reference GT depth into the source; compare with the source GT depth.

    Returns (fraction of compared pixels within 1% relative depth, median relative error, count).
    Occluded pixels disagree, so the fraction is below 1 but high when cameras are consistent.
    """
    d = ref.depth_gt.astype(np.float64)
    pts = backproject(d, ref.K).reshape(-1, 3)
    keep = np.isfinite(pts[:, 2])
    pts = pts[keep]
    src_T_ref = np.linalg.inv(src.world_T_cam) @ ref.world_T_cam
    p = pts @ src_T_ref[:3, :3].T + src_T_ref[:3, 3]
    z = p[:, 2]
    front = z > 1e-6
    u = src.K[0, 0] * p[:, 0] / np.where(front, z, 1) + src.K[0, 2]
    v = src.K[1, 1] * p[:, 1] / np.where(front, z, 1) + src.K[1, 2]
    h, w = src.hw
    inside = front & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
    val, ok = _bilinear_valid(src.depth_gt.astype(np.float64), u[inside], v[inside])
    rel = np.abs(val[ok] - z[inside][ok]) / z[inside][ok]
    if rel.size == 0:
        return 0.0, np.inf, 0
    return float(np.mean(rel < 0.01)), float(np.median(rel)), int(rel.size)


def _scene(prims: list, background: str = "black") -> Scene:
    return Scene(primitives=prims, sun=np.array([0.0, 0.0, 1.0]), ambient=0.5, background=background)


def _K(hw: tuple[int, int], f: float = 50.0) -> np.ndarray:
    return np.array([[f, 0, (hw[1] - 1) / 2], [0, f, (hw[0] - 1) / 2], [0, 0, 1.0]])


def _render(scene: Scene, K: np.ndarray, T: np.ndarray, hw: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    return render_view(scene, K, T, hw, ViewLighting(sun=scene.sun, noise_sigma=0.0), np.random.default_rng(0))


MAT = Material(Uniform((0.5, 0.5, 0.5)))


class TestAnalyticRayCasting:
    def test_plane_seen_from_above_has_constant_depth(self) -> None:
        hw = (21, 31)
        ground = Quad(pose(np.eye(3), [0, 0, 0]), MAT, half=(np.inf, np.inf))
        T = look_at(np.array([0.3, -0.2, 2.0]), np.array([0.3, -0.2, 0.0]), np.array([0.0, 1.0, 0.0]))
        _, depth = _render(_scene([ground]), _K(hw), T, hw)
        np.testing.assert_allclose(depth, 2.0, rtol=1e-6)

    def test_tilted_plane_depth_is_analytic(self) -> None:
        # Plane z = 0 seen from height h with the optical axis pitched: depth = h / (ray . -up).
        hw = (15, 19)
        h = 1.5
        ground = Quad(pose(np.eye(3), [0, 0, 0]), MAT, half=(np.inf, np.inf))
        T = look_at(np.array([0, 0, h]), np.array([3.0, 0, 0]), np.array([0, 0, 1.0]))
        K = _K(hw, 20.0)
        _, depth = _render(_scene([ground]), K, T, hw)
        u, v = np.meshgrid(np.arange(hw[1]), np.arange(hw[0]))
        rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones(u.shape)], -1) @ T[:3, :3].T
        expected = np.where(rays[..., 2] < 0, h / -rays[..., 2], np.nan)
        np.testing.assert_allclose(depth, expected, rtol=1e-5)

    @pytest.mark.parametrize("prim,dist,expected", [
        (Sphere(pose(np.eye(3), [0, 0, 0]), MAT, radius=1.0), 5.0, 4.0),
        (Box(pose(np.eye(3), [0, 0, 0]), MAT, half=(0.5, 0.7, 0.9)), 5.0, 4.5),
        (Cylinder(pose(np.eye(3), [0, 0, 0]), MAT, radius=0.25, half_length=1.0), 5.0, 4.75),
        (Box(pose(rotation([0, 0, 1], np.pi / 4), [0, 0, 0]), MAT, half=(1.0, 1.0, 1.0)), 5.0, 5.0 - np.sqrt(2)),
    ])
    def test_centre_pixel_depth(self, prim, dist: float, expected: float) -> None:
        hw = (11, 11)  # principal point exactly on the centre pixel
        T = look_at(np.array([dist, 0, 0]), np.zeros(3), np.array([0, 0, 1.0]))
        _, depth = _render(_scene([prim]), _K(hw, 5.0), T, hw)  # wide angle: corners look past it
        assert depth[5, 5] == pytest.approx(expected, rel=1e-6)
        assert np.isnan(depth[0, 0])  # corners miss the small shape

    def test_cylinder_cap_seen_along_axis(self) -> None:
        hw = (11, 11)
        cyl = Cylinder(pose(np.eye(3), [0, 0, 0]), MAT, radius=0.5, half_length=1.0)
        T = look_at(np.array([0, 0, 4.0]), np.zeros(3), np.array([0, 1.0, 0]))
        _, depth = _render(_scene([cyl]), _K(hw), T, hw)
        assert depth[5, 5] == pytest.approx(3.0, rel=1e-6)

    def test_height_field_peak_depth(self) -> None:
        hw = (11, 11)
        hf = HeightField(pose(np.eye(3), [0, 0, 0]), MAT, half=(2.0, 2.0), bumps=np.array([[0, 0, 0.5, 0.4]]))
        T = look_at(np.array([0, 0, 3.0]), np.zeros(3), np.array([0, 1.0, 0]))
        _, depth = _render(_scene([hf]), _K(hw), T, hw)
        assert depth[5, 5] == pytest.approx(3.0 - 0.4, abs=1e-4)
        # Off-centre pixels lie on the surface: z_world = h(x, y).
        K = _K(hw)
        for (r, c) in [(2, 3), (8, 7), (5, 0)]:
            x_cam = (c - K[0, 2]) / K[0, 0] * depth[r, c]
            y_cam = (r - K[1, 2]) / K[1, 1] * depth[r, c]
            p = T[:3, :3] @ np.array([x_cam, y_cam, depth[r, c]]) + T[:3, 3]
            assert p[2] == pytest.approx(float(hf.height(p[0], p[1])), abs=1e-4)

    def test_nearer_primitive_occludes(self) -> None:
        hw = (11, 11)
        far = Sphere(pose(np.eye(3), [0, 0, 0]), MAT, radius=1.0)
        near = Box(pose(np.eye(3), [2.0, 0, 0]), MAT, half=(0.1, 0.1, 0.1))
        T = look_at(np.array([5.0, 0, 0]), np.zeros(3), np.array([0, 0, 1.0]))
        _, depth = _render(_scene([far, near]), _K(hw), T, hw)
        assert depth[5, 5] == pytest.approx(2.9, rel=1e-6)

    def test_lambert_shading_brightness(self) -> None:
        hw = (5, 5)
        ground = Quad(pose(np.eye(3), [0, 0, 0]), MAT, half=(np.inf, np.inf))
        T = look_at(np.array([0, 0, 2.0]), np.zeros(3), np.array([0, 1.0, 0]))
        scene = Scene(primitives=[ground], sun=np.array([0, 0, 1.0]), ambient=0.2)
        img_overhead, _ = render_view(scene, _K(hw), T, hw, ViewLighting(np.array([0, 0, 1.0]), 1.0, 0.0),
                                      np.random.default_rng(0))
        img_grazing, _ = render_view(scene, _K(hw), T, hw, ViewLighting(np.array([1.0, 0, 0.2]), 1.0, 0.0),
                                     np.random.default_rng(0))
        # albedo 0.5 * (ambient 0.2 + cos 1) = 0.6 -> 153 (no highlight: specular 0.1 on top of it)
        assert 150 <= int(img_overhead[2, 2, 0]) <= 185
        assert int(img_grazing[2, 2, 0]) < int(img_overhead[2, 2, 0]) - 40


class TestSamples:
    def test_deterministic_per_seed(self) -> None:
        a = make_sample(11, "mixed", (32, 40), 3)
        b = make_sample(11, "mixed", (32, 40), 3)
        c = make_sample(14, "mixed", (32, 40), 3)
        for fa, fb in zip(a.frames, b.frames):
            np.testing.assert_array_equal(fa.image, fb.image)
            np.testing.assert_array_equal(fa.depth_gt, fb.depth_gt)
            np.testing.assert_array_equal(fa.world_T_cam, fb.world_T_cam)
        assert (a.depth_min, a.depth_max) == (b.depth_min, b.depth_max)
        assert a.family == c.family  # 11 % 3 == 14 % 3
        assert not np.array_equal(a.frames[0].image, c.frames[0].image)

    def test_mixed_picks_family_from_seed(self) -> None:
        for seed in (3, 4, 5):
            s = make_sample(seed, "mixed", (16, 20), 2)
            assert s.family == FAMILIES[seed % 3]
            assert s.seed == seed
            t = make_sample(seed, FAMILIES[seed % 3], (16, 20), 2)
            np.testing.assert_array_equal(s.frames[0].image, t.frames[0].image)

    @pytest.mark.parametrize("family,seed", [("space", 0), ("space", 1), ("ground", 0), ("ground", 1),
                                             ("object", 0), ("object", 1)])
    def test_gt_depth_consistent_across_views(self, family: str, seed: int) -> None:
        s = make_sample(seed, family, HW, 3)
        ref = s.frames[0]
        for src in s.frames[1:]:
            frac, med, count = reprojection_agreement(ref, src)
            assert count > 200
            assert frac > 0.8, f"{family}/{seed}: only {frac:.2f} of pixels agree"
            assert med < 1e-3

    def test_consistency_check_detects_a_wrong_pose(self) -> None:
        s = make_sample(1, "object", HW, 2)
        ref, src = s.frames
        bad = src.world_T_cam.copy()
        bad[:3, 3] += 0.05 * np.linalg.norm(bad[:3, 3] - ref.world_T_cam[:3, 3]) + 0.03
        wrong = Frame(image=src.image, K=src.K, world_T_cam=bad, depth_gt=src.depth_gt)
        assert reprojection_agreement(ref, wrong)[0] < 0.5

    @pytest.mark.parametrize("family", FAMILIES)
    def test_frames_cameras_and_depth_bracket(self, family: str) -> None:
        s = make_sample(2, family, (48, 64), 5)
        assert len(s.frames) == 5
        ref = s.frames[0]
        d = ref.depth_gt[np.isfinite(ref.depth_gt)]
        assert ref.depth_gt.dtype == np.float32
        assert s.depth_min <= d.min() and s.depth_min >= 0.9 * d.min()
        assert s.depth_max >= d.max() and s.depth_max <= 1.1 * d.max()
        for f in s.frames:
            assert f.image.shape == (48, 64, 3) and f.image.dtype == np.uint8
            assert 0.8 * 64 <= f.K[0, 0] <= 1.2 * 64
        # Sources best first: the two nearest come before the two farthest.
        c0 = ref.world_T_cam[:3, 3]
        dist = [np.linalg.norm(f.world_T_cam[:3, 3] - c0) for f in s.frames[1:]]
        assert max(dist[:2]) < min(dist[2:])
        # Baseline to the nearest source: 5-15% of the scene depth, allowing for the jitter.
        ratio = min(dist) / float(np.median(d))
        assert 0.02 < ratio < 0.3

    def test_space_has_black_background_with_nan_depth(self) -> None:
        s = make_sample(5, "space", HW, 2)
        for f in s.frames:
            bg = ~np.isfinite(f.depth_gt)
            assert 0.2 < bg.mean() < 0.97
            assert np.all(f.image[bg] == 0)
            assert f.image[~bg].mean() > 5

    def test_bad_arguments_raise(self) -> None:
        with pytest.raises(ConfigError, match="family"):
            make_sample(0, "moon")
        with pytest.raises(ConfigError, match="hw"):
            make_sample(0, "object", (4, 4))
        with pytest.raises(ConfigError, match="views"):
            make_sample(0, "object", (16, 16), 1)
        with pytest.raises(ConfigError, match="motion"):
            render_sequence(0, "object", 3, (16, 16), motion="spin")


class TestSeeds:
    def test_heldout_split(self) -> None:
        assert is_heldout(HELDOUT_SEEDS.start) and is_heldout(HELDOUT_SEEDS.stop - 1)
        assert not is_heldout(HELDOUT_SEEDS.start - 1) and not is_heldout(HELDOUT_SEEDS.stop)
        seeds = training_seeds(10, start=HELDOUT_SEEDS.start - 4)
        assert len(seeds) == 10 and len(set(seeds)) == 10
        assert not any(is_heldout(s) for s in seeds)
        assert seeds[:4] == list(range(HELDOUT_SEEDS.start - 4, HELDOUT_SEEDS.start))
        assert seeds[4] == HELDOUT_SEEDS.stop
        assert training_seeds(3) == [0, 1, 2]
        assert not any(is_heldout(s) for s in training_seeds(5, start=HELDOUT_SEEDS.start + 7))
        with pytest.raises(ConfigError):
            training_seeds(-1)


class TestSequence:
    @pytest.mark.parametrize("family,motion", [("ground", "forward"), ("object", "orbit"), ("space", "sideways")])
    def test_sequence_is_continuous_and_consistent(self, family: str, motion: str) -> None:
        frames, d_min, d_max = render_sequence(4, family, 4, (48, 64), motion)
        assert [f.stamp_ns for f in frames] == [k * FRAME_PERIOD_NS for k in range(4)]
        assert FRAME_PERIOD_NS == 200_000_000
        steps = [np.linalg.norm(b.world_T_cam[:3, 3] - a.world_T_cam[:3, 3]) for a, b in zip(frames, frames[1:])]
        assert max(steps) < 1.5 * min(steps) and min(steps) > 0
        for f in frames:
            d = f.depth_gt[np.isfinite(f.depth_gt)]
            if d.size:
                assert d_min <= d.min() and d.max() <= d_max
        frac, med, count = reprojection_agreement(frames[1], frames[2])
        assert count > 100 and frac > 0.8 and med < 1e-3
