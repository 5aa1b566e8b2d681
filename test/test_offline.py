"""Tests of zipmvs_ros.offline with a stub estimator that returns analytic plane depth.

Five cameras look at the world plane n . X = c; the stub "network" returns the exact depth
(optionally with an injected outlier block), so fusion results can be checked analytically.
"""
from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np
import pytest
from plyfile import PlyData

from zipmvs_ros.core.camera import scale_intrinsics
from zipmvs_ros.errors import ConfigError, InputError
from zipmvs_ros.core.frame import Frame
from zipmvs_ros.core.fusion import FusionConfig
from zipmvs_ros.offline import (
    OfflineConfig,
    ResultDir,
    bright_mask,
    depth_normals,
    rank_sources,
    reconstruct,
    select_references,
    summary_dict,
    write_cloud,
    write_summary,
    write_view_files,
)
from zipmvs_ros.core.pipeline import DepthResult
from zipmvs_ros.core.preview import UNTRUSTED

H, W = 24, 32
K = np.array([[30.0, 0.0, 15.5], [0.0, 30.0, 11.5], [0.0, 0.0, 1.0]])
PLANE_N = np.array([-0.1, -0.05, 1.0])
PLANE_C = 4.0
OFFSETS = [(0.0, 0.0), (0.2, 0.0), (-0.2, 0.0), (0.0, 0.15), (0.0, -0.15)]


def plane_depth(world_T_cam: np.ndarray, K_: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """(h, w) float32 exact z-depth of the plane."""
    h, w = hw
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays = np.stack([(u - K_[0, 2]) / K_[0, 0], (v - K_[1, 2]) / K_[1, 1], np.ones_like(u)], -1)
    R, t = world_T_cam[:3, :3], world_T_cam[:3, 3]
    return ((PLANE_C - PLANE_N @ t) / (rays @ R.T @ PLANE_N)).astype(np.float32)


def make_frames() -> list[Frame]:
    rng = np.random.default_rng(0)
    frames = []
    for i, (ox, oy) in enumerate(OFFSETS):
        T = np.eye(4)
        T[:3, 3] = [ox, oy, 0.0]
        img = rng.integers(40, 256, (H, W, 3), dtype=np.uint8)
        frames.append(Frame(img, K, T, stamp_ns=1000 + i, name=f"{i:08d}"))
    return frames


class PlaneEstimator:
    """Stub with the Estimator protocol: exact plane depth at ``scale`` of the image size."""

    def __init__(self, scale: int = 1, outlier_view: str | None = None, conf: float = 0.9) -> None:
        self.scale = scale
        self.outlier_view = outlier_view
        self.conf = conf
        self.measure_memory = False
        self.calls: list[tuple[str, list[str], bool]] = []

    def plan(self, image_hw: tuple[int, int], n_views: int) -> tuple[int, int]:
        return image_hw[0] // self.scale, image_hw[1] // self.scale

    def estimate(self, ref: Frame, sources: Sequence[Frame], depth_min: float, depth_max: float) -> DepthResult:
        hw = self.plan(ref.hw, 1 + len(sources))
        Ks = scale_intrinsics(ref.K, ref.hw, hw)
        depth = plane_depth(ref.world_T_cam, Ks, hw)
        if ref.name == self.outlier_view:
            depth[4:10, 4:12] *= 1.3
        depth[0, 0] = np.nan  # "no estimate" must survive to depth/<id>.npy
        conf = np.full(hw, self.conf, np.float32)
        self.calls.append((ref.name, [s.name for s in sources], self.measure_memory))
        return DepthResult(depth, conf, Ks, hw, 0.25 if self.measure_memory else 0.1,
                           12.5 if self.measure_memory else None)


@pytest.fixture
def frames() -> list[Frame]:
    return make_frames()


RANGES = [(2.0, 8.0)] * len(OFFSETS)


class TestViewSelection:
    def test_scored_sources(self, frames: list[Frame]) -> None:
        ranked = rank_sources(frames, RANGES)
        assert len(ranked) == 5
        for i, lst in enumerate(ranked):
            assert i not in lst and len(lst) == len(set(lst)) == 4

    def test_pairs_are_used_in_order(self, frames: list[Frame]) -> None:
        pairs = [[(3, 1.0), (1, 0.5), (3, 0.2)], [(0, 1.0)], [(4, 1.0), (2, 0.9)], [(0, 1.0)], [(2, 1.0)]]
        ranked = rank_sources(frames, RANGES, pairs)
        assert ranked[0] == [3, 1]  # duplicates dropped
        assert ranked[2] == [4]  # self dropped

    def test_empty_pair_list_falls_back_to_neighbours(self, frames: list[Frame],
                                                      caplog: pytest.LogCaptureFixture) -> None:
        pairs = [[], [(0, 1.0)], [(0, 1.0)], [(0, 1.0)], [(0, 1.0)]]
        with caplog.at_level(logging.WARNING):
            ranked = rank_sources(frames, RANGES, pairs)
        assert ranked[0] == [1, 2, 3, 4] and "neighbours" in caplog.text

    def test_bad_pairs_and_sizes(self, frames: list[Frame]) -> None:
        with pytest.raises(InputError, match="outside"):
            rank_sources(frames, RANGES, [[(7, 1.0)]] + [[(0, 1.0)]] * 4)
        with pytest.raises(InputError, match="at least 2 frames"):
            rank_sources(frames[:1], RANGES[:1])
        with pytest.raises(InputError, match="depth ranges"):
            rank_sources(frames, RANGES[:2])

    def test_select_references(self, frames: list[Frame]) -> None:
        assert select_references(frames, None) == [0, 1, 2, 3, 4]
        assert select_references(frames, ("00000003", "00000001")) == [1, 3]
        with pytest.raises(InputError, match="unknown view id.*00000009"):
            select_references(frames, ("00000009",))


class TestConfig:
    @pytest.mark.parametrize("kwargs", [{"num_views": 1}, {"fusion_sources": 0}, {"voxel": -1.0},
                                        {"memory": "sometimes"}, {"references": ()}, {"min_intensity": 300}])
    def test_rejects(self, kwargs: dict) -> None:
        with pytest.raises(ConfigError):
            OfflineConfig(**kwargs)


class TestReconstruct:
    def test_plane_fused_outlier_removed(self, frames: list[Frame]) -> None:
        est = PlaneEstimator(outlier_view="00000000")
        cfg = OfflineConfig(num_views=3, fusion=FusionConfig(min_consistent=2))
        rec = reconstruct(est, frames, RANGES, config=cfg)
        assert [v.name for v in rec.views] == [f.name for f in frames]
        assert all(len(v.sources) == 2 for v in rec.views)
        # every fused point lies on the plane
        residual = np.abs(rec.xyz.astype(np.float64) @ PLANE_N - PLANE_C) / np.linalg.norm(PLANE_N)
        assert rec.xyz.shape[0] > 0 and residual.max() < 1e-3
        mask0 = rec.fusion.masks[0]
        assert not mask0[4:10, 4:12].any(), "the injected outlier block must be filtered"
        assert mask0[12:20, 14:28].all(), "consistent pixels away from borders are kept"
        assert not mask0[0, 0]  # NaN depth is never fused
        assert int(rec.fusion.kept_counts.sum()) == rec.xyz.shape[0] == rec.fused_points
        assert rec.normals is not None and rec.normals.shape == rec.xyz.shape
        n_true = PLANE_N / np.linalg.norm(PLANE_N)
        cos = np.abs(rec.normals @ n_true)
        k0 = int(rec.fusion.kept_counts[0])
        assert cos[k0:].min() > 0.999  # exact plane normal in the views without outliers
        assert np.mean(cos[:k0] > 0.999) > 0.9  # view 0: wrong only next to the outlier block
        assert (rec.normals[:, 2] < 0).mean() > 0.99  # facing the cameras (looking along +z)

    def test_depth_at_input_resolution(self, frames: list[Frame]) -> None:
        rec = reconstruct(PlaneEstimator(scale=2), frames, RANGES, config=OfflineConfig(num_views=2))
        v = rec.views[0]
        assert v.depth.shape == (H, W) and v.depth.dtype == np.float32 and v.inference_hw == (H // 2, W // 2)
        np.testing.assert_allclose(v.K, frames[0].K)
        assert np.isnan(v.depth[:2, :2]).all() and np.isfinite(v.depth).sum() == H * W - 4

    def test_thresholds_respected(self, frames: list[Frame], caplog: pytest.LogCaptureFixture) -> None:
        high_conf = OfflineConfig(num_views=2, fusion=FusionConfig(conf_threshold=0.95, min_consistent=1))
        assert reconstruct(PlaneEstimator(conf=0.9), frames, RANGES, config=high_conf).xyz.shape[0] == 0
        few = OfflineConfig(num_views=2, fusion_sources=2, fusion=FusionConfig(min_consistent=3))
        with caplog.at_level(logging.WARNING):
            assert reconstruct(PlaneEstimator(), frames, RANGES, config=few).xyz.shape[0] == 0
        assert "fewer fusion sources than min_consistent=3" in caplog.text
        k0 = OfflineConfig(num_views=2, fusion=FusionConfig(min_consistent=0))
        assert reconstruct(PlaneEstimator(), frames, RANGES, config=k0).xyz.shape[0] == 5 * (H * W - 1)

    def test_references_subset_and_fusion_sources(self, frames: list[Frame]) -> None:
        cfg = OfflineConfig(num_views=5, references=("00000001", "00000002", "00000003"),
                            fusion=FusionConfig(min_consistent=1))
        rec = reconstruct(PlaneEstimator(), frames, RANGES, config=cfg)
        assert [v.name for v in rec.views] == ["00000001", "00000002", "00000003"]
        assert all(len(v.sources) == 4 for v in rec.views)  # any frame may be a source
        assert all(sorted(s) == sorted(set(range(3)) - {k}) for k, s in enumerate(rec.fusion_sources))

    def test_memory_first_measures_once(self, frames: list[Frame]) -> None:
        est = PlaneEstimator()
        rec = reconstruct(est, frames, RANGES, config=OfflineConfig(num_views=3, memory="first"))
        assert [c[2] for c in est.calls] == [True, False, False, False, False]
        assert [v.peak_measured for v in rec.views] == [True, False, False, False, False]
        assert all(v.peak_mb == 12.5 for v in rec.views)
        est_off = PlaneEstimator()
        rec_off = reconstruct(est_off, frames, RANGES, config=OfflineConfig(num_views=3, memory="off"))
        assert all(v.peak_mb is None for v in rec_off.views)
        summary = summary_dict(frames, RANGES, rec, OfflineConfig(num_views=3))
        assert summary["mean_runtime_s"] == pytest.approx(0.1)  # profiled view excluded
        assert summary["max_peak_mb"] == 12.5

    def test_voxel_drops_normals(self, frames: list[Frame]) -> None:
        cfg = OfflineConfig(num_views=3, voxel=0.5, fusion=FusionConfig(min_consistent=2))
        rec = reconstruct(PlaneEstimator(), frames, RANGES, config=cfg)
        assert rec.normals is None and 0 < rec.xyz.shape[0] < rec.fused_points

    def test_min_intensity_skips_dark_pixels(self, frames: list[Frame]) -> None:
        for f in frames:
            f.image[:, :12] = 0
        cfg = OfflineConfig(num_views=3, min_intensity=10, fusion=FusionConfig(min_consistent=1))
        rec = reconstruct(PlaneEstimator(), frames, RANGES, config=cfg)
        assert not rec.fusion.masks[0][:, :11].any() and rec.fusion.masks[0][5:20, 14:30].all()
        assert np.isfinite(rec.views[0].depth[1:, :11]).all()  # the saved depth is untouched


def test_bright_mask_keeps_rim() -> None:
    img = np.zeros((5, 5, 3), np.uint8)
    img[2, 2] = (0, 0, 50)
    m = bright_mask(img, 10)
    assert m[1:4, 1:4].all() and m.sum() == 9


def test_depth_normals_fronto_parallel() -> None:
    depth = np.full((6, 8), 3.0, np.float32)
    depth[3, 4] = np.nan
    n = depth_normals(depth, K)
    ok = np.isfinite(depth)
    np.testing.assert_allclose(n[ok], np.broadcast_to([0.0, 0.0, -1.0], (int(ok.sum()), 3)), atol=1e-6)
    assert np.all(np.sum(n[ok] * [0, 0, 1], axis=-1) < 0)  # facing the camera, also next to the hole


class TestResultDir:
    def _run(self, frames: list[Frame], out: ResultDir) -> dict:
        cfg = OfflineConfig(num_views=3, fusion=FusionConfig(min_consistent=2))
        rec = reconstruct(PlaneEstimator(), frames, RANGES, config=cfg)
        write_view_files(out, frames, rec)
        write_cloud(out, rec)
        summary = summary_dict(frames, RANGES, rec, cfg)
        write_summary(out, summary)
        return {"rec": rec, "summary": summary}

    def test_files_and_readback(self, tmp_path: Path, frames: list[Frame]) -> None:
        root = tmp_path / "out"
        with ResultDir(root) as out:
            res = self._run(frames, out)
            assert not (root / "summary.json").exists(), "nothing is visible before commit"
            out.commit()
        rec = res["rec"]
        assert sorted(p.name for p in root.iterdir()) == ["confidence", "depth", "fused.ply", "mask", "preview",
                                                          "summary.json"]
        for k, v in enumerate(rec.views):
            depth = np.load(root / "depth" / f"{v.name}.npy")
            assert depth.dtype == np.float32
            np.testing.assert_array_equal(depth, v.depth)
            np.testing.assert_array_equal(np.load(root / "confidence" / f"{v.name}.npy"), v.confidence)
            mask = cv2.imread(str(root / "mask" / f"{v.name}.png"), cv2.IMREAD_UNCHANGED)
            np.testing.assert_array_equal(mask > 0, rec.fusion.masks[k])
            preview = cv2.imread(str(root / "preview" / f"{v.name}.png"))
            assert preview is not None and preview.shape[1] > 3 * W
        ply = PlyData.read(str(root / "fused.ply"))
        vert = ply["vertex"]
        assert ply.text is False and ply.byte_order == "<"
        assert [p.name for p in vert.properties] == ["x", "y", "z", "nx", "ny", "nz", "red", "green", "blue"]
        np.testing.assert_allclose(np.stack([vert["x"], vert["y"], vert["z"]], 1), rec.xyz)
        np.testing.assert_array_equal(np.stack([vert["red"], vert["green"], vert["blue"]], 1), rec.rgb)
        summary = json.loads((root / "summary.json").read_text())
        assert summary["num_views"] == 5 and summary["total_points"] == rec.xyz.shape[0]
        assert [v["kept_points"] for v in summary["views"]] == rec.fusion.kept_counts.tolist()
        assert summary["views"][0]["inference_hw"] == [H, W] and summary["settings"]["min_consistent"] == 2
        assert not list(root.glob(".zipmvs-partial-*"))

    def test_preview_shows_dark_and_unconfident_pixels_neutral(self, tmp_path: Path, frames: list[Frame]) -> None:
        frames[0].image[:, :8] = 0  # a black sky over the left quarter of view 0
        cfg = OfflineConfig(num_views=3, fusion=FusionConfig(min_consistent=2), min_intensity=10)
        rec = reconstruct(PlaneEstimator(), frames, RANGES, config=cfg)
        rec.views[1].confidence[12:, :] = 0.2  # below the fusion threshold (0.3) in view 1's lower half
        root = tmp_path / "out"
        with ResultDir(root) as out:
            write_view_files(out, frames, rec, cfg)
            out.commit()

        def depth_panel(name: str) -> np.ndarray:  # image panel (W x 10 at 240 rows), 4-column separator
            rgb = cv2.cvtColor(cv2.imread(str(root / "preview" / f"{name}.png")), cv2.COLOR_BGR2RGB)
            return rgb[:, 10 * W + 4: 20 * W + 4]

        grey = (depth_panel("00000000") == UNTRUSTED).all(axis=2)
        assert grey[10:, :70].all()  # columns 0-6 (column 7 borders the lit part: kept)
        assert not grey[:, 80:].any()
        grey = (depth_panel("00000001") == UNTRUSTED).all(axis=2)
        assert grey[120:].all() and not grey[10:120].any()

    def test_failure_leaves_nothing(self, tmp_path: Path, frames: list[Frame]) -> None:
        root = tmp_path / "out"
        with pytest.raises(RuntimeError):
            with ResultDir(root) as out:
                self._run(frames, out)
                raise RuntimeError("disk full")
        assert not root.exists()

    def test_existing_result_needs_overwrite(self, tmp_path: Path, frames: list[Frame]) -> None:
        root = tmp_path / "out"
        (root / "depth").mkdir(parents=True)
        (root / "depth" / "stale.npy").write_bytes(b"old")
        (root / "result.mcap").write_bytes(b"old")
        (root / "summary.json").write_text("{}")
        (root / "notes.txt").write_text("mine")
        with pytest.raises(InputError, match="--overwrite"):
            ResultDir(root)
        with ResultDir(root, overwrite=True) as out:
            self._run(frames, out)
            out.commit()
        assert not (root / "depth" / "stale.npy").exists() and not (root / "result.mcap").exists()
        assert (root / "notes.txt").read_text() == "mine"  # not ours: untouched
        assert json.loads((root / "summary.json").read_text())["num_views"] == 5
