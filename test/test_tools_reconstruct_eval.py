"""Tests of zipmvs_ros.tools.cloud_eval: nearest-neighbour search, DTU-style metrics, GT clouds, rendering."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from zipmvs_ros.errors import ConfigError, InputError
from zipmvs_ros.core.frame import Frame
from zipmvs_ros.data.bags import write_sequence
from zipmvs_ros.data.ply import write_ply
from zipmvs_ros.tools import cloud_eval
from zipmvs_ros.tools.cloud_eval import (
    evaluate_cloud,
    gt_cloud,
    look_at,
    nearest_distances,
    overview_camera,
    render_cloud,
    scene_size,
)


def _brute(q: np.ndarray, t: np.ndarray) -> np.ndarray:
    return np.sqrt(((q[:, None, :] - t[None, :, :]) ** 2).sum(-1)).min(1)


def _plane(n_side: int = 101, size: float = 10.0) -> np.ndarray:
    """Points on the z = 0 square [0, size]^2, grid spacing size / (n_side - 1)."""
    g = np.linspace(0.0, size, n_side)
    x, y = np.meshgrid(g, g)
    return np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], 1)


class TestNearest:
    def test_matches_brute_force_up_to_max_dist(self) -> None:
        rng = np.random.default_rng(0)
        target = rng.uniform(-5, 5, (800, 3)) * [1, 1, 0.1]
        query = np.concatenate([target[:300] + rng.normal(0, 0.05, (300, 3)), rng.uniform(-8, 8, (200, 3))])
        want = _brute(query, target)
        got = nearest_distances(query, target, max_dist=0.8)
        near = want <= 0.8
        np.testing.assert_allclose(got[near], want[near], rtol=1e-12, atol=1e-12)
        assert np.all(np.isinf(got[~near])) and near.sum() > 300 and (~near).sum() > 20

    def test_far_from_origin_and_large_coordinates(self) -> None:
        target = _plane(21, 2.0) + [1e4, -3e4, 5e3]
        query = target[::7] + [0.0, 0.0, 0.03]
        np.testing.assert_allclose(nearest_distances(query, target, 0.5), 0.03, atol=1e-9)

    def test_bad_input(self) -> None:
        with pytest.raises(InputError, match="empty"):
            nearest_distances(np.zeros((2, 3)), np.zeros((0, 3)), 1.0)
        with pytest.raises(ConfigError):
            nearest_distances(np.zeros((2, 3)), np.zeros((2, 3)), 0.0)
        with pytest.raises(InputError, match="must be"):
            nearest_distances(np.zeros((2, 2)), np.zeros((2, 3)), 1.0)


class TestMetrics:
    def test_offset_plane(self) -> None:
        gt = _plane()
        pred = gt + [0.0, 0.0, 0.02]
        m = evaluate_cloud(pred, gt, max_dist=0.5, voxel=0.05)
        assert m.accuracy_mean == pytest.approx(0.02, abs=1e-6)
        assert m.accuracy_median == pytest.approx(0.02, abs=1e-6)
        assert m.completeness_mean == pytest.approx(0.02, abs=1e-6)
        assert m.overall == pytest.approx(0.02, abs=1e-6)
        assert m.scene_size == pytest.approx(np.hypot(9.8, 9.8), rel=1e-6)
        assert m.relative()["overall"] == pytest.approx(0.02 / m.scene_size)
        # every default threshold (>= 0.25% of 13.9 = 0.035) is above the 0.02 offset
        assert list(m.precision) == ["0.03465", "0.0693", "0.1386", "0.5"]
        assert set(m.precision.values()) == {1.0} and set(m.recall.values()) == {1.0}
        tight = evaluate_cloud(pred, gt, max_dist=0.5, voxel=0.05, thresholds=[0.01])
        assert tight.precision["0.01"] == 0.0 and tight.recall["0.01"] == 0.0

    def test_half_missing_and_outliers_truncated(self) -> None:
        gt = _plane()
        half = gt[gt[:, 0] <= 5.0]
        outliers = np.array([[5.0, 5.0, 100.0], [0.0, 0.0, -50.0]])
        pred = np.concatenate([half, outliers])
        m = evaluate_cloud(pred, gt, max_dist=1.0, voxel=0.05)
        # accuracy: the two outliers count as max_dist, the rest is exact
        assert m.accuracy_mean == pytest.approx(2.0 / pred.shape[0], rel=1e-6)
        assert m.accuracy_median == 0.0
        # completeness: GT points x > 5 are (x - 5) away, truncated at 1
        x = gt[:, 0]
        want = np.minimum(np.maximum(x - 5.0, 0.0), 1.0).mean()
        assert m.completeness_mean == pytest.approx(want, rel=1e-6)
        assert m.recall["1"] < 0.6 and m.precision["1"] > 0.99

    def test_defaults_follow_scene_size(self) -> None:
        gt = _plane()
        m = evaluate_cloud(gt, gt)
        assert m.max_dist == pytest.approx(0.02 * m.scene_size) and m.voxel == pytest.approx(m.scene_size / 1000)
        assert m.accuracy_mean == 0.0 and m.completeness_mean == 0.0
        assert m.n_gt == m.n_pred == gt.shape[0]

    def test_subsampling_bound_and_errors(self) -> None:
        gt = _plane()
        m = evaluate_cloud(gt, gt, voxel=0.01, max_points=500)
        assert m.n_pred == m.n_gt == 500
        with pytest.raises(InputError, match="empty"):
            evaluate_cloud(np.zeros((0, 3)), gt)
        with pytest.raises(InputError, match="zero extent"):
            scene_size(np.ones((5, 3)))


def test_gt_cloud_back_projects_with_pixel_stride() -> None:
    K = np.array([[10.0, 0.0, 3.5], [0.0, 10.0, 2.5], [0.0, 0.0, 1.0]])
    T = np.eye(4)
    T[:3, 3] = [1.0, 2.0, 3.0]
    depth = np.full((6, 8), 2.0, np.float32)
    depth[0, 0] = np.nan
    f = Frame(np.zeros((6, 8, 3), np.uint8), K, T, depth_gt=depth)
    xyz, rgb = gt_cloud([f, Frame(np.zeros((6, 8, 3), np.uint8), K, T)])
    assert xyz.shape == (47, 3) and rgb.shape == (47, 3)
    np.testing.assert_allclose(xyz[:, 2], 5.0)
    xyz2, _ = gt_cloud([f], pixel_stride=2)
    # strided pixel (c, r) is full pixel (2c, 2r): x = (2c - 3.5) / 10 * 2 + 1
    cols = np.arange(0, 8, 2)
    np.testing.assert_allclose(np.unique(np.round(xyz2[:, 0], 6)), np.round((cols - 3.5) / 10 * 2 + 1, 6))
    with pytest.raises(InputError, match="ground-truth"):
        gt_cloud([Frame(np.zeros((6, 8, 3), np.uint8), K, T)])


class TestRender:
    K = np.array([[50.0, 0.0, 31.5], [0.0, 50.0, 23.5], [0.0, 0.0, 1.0]])

    def test_look_at_centres_target(self) -> None:
        T = look_at(np.array([0.0, 0.0, -5.0]), np.zeros(3), np.array([0.0, 1.0, 0.0]))
        np.testing.assert_allclose(T[:3, 2], [0, 0, 1])
        np.testing.assert_allclose(T[:3, 1], [0, -1, 0])  # image down = world -up
        assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0)
        with pytest.raises(InputError):
            look_at(np.zeros(3), np.zeros(3), np.array([0.0, 1.0, 0.0]))

    def test_z_buffer_nearest_wins(self) -> None:
        T = np.eye(4)
        xyz = np.array([[0.0, 0.0, 4.0], [0.0, 0.0, 2.0], [0.0, 0.0, 6.0]])
        rgb = np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255]], np.uint8)
        img = render_cloud(xyz, rgb, self.K, T, (48, 64), radius=1)
        np.testing.assert_array_equal(img[23:26, 31:34].reshape(-1, 3), np.tile([0, 255, 0], (9, 1)))
        assert (img[0, 0] == 255).all()  # background white
        img_rev = render_cloud(xyz[::-1], rgb[::-1], self.K, T, (48, 64), radius=0)
        np.testing.assert_array_equal(img_rev[24, 32], [0, 255, 0])
        behind = render_cloud(np.array([[0.0, 0.0, -1.0]]), rgb[:1], self.K, T, (48, 64))
        assert (behind == 255).all()

    def test_overview_sees_whole_cloud(self) -> None:
        rng = np.random.default_rng(1)
        xyz = rng.normal(0, 1.0, (2000, 3)) + [10.0, 0.0, 0.0]
        cams = []
        for y in (-3.0, 3.0):
            cams.append(look_at(np.array([10.0, y, -8.0]), np.array([10.0, 0.0, 0.0]), np.array([0.0, -1.0, 0.0])))
        K, pose = overview_camera(xyz, cams, (120, 160))
        img = render_cloud(xyz, np.zeros_like(xyz, dtype=np.uint8), K, pose, (120, 160), radius=0)
        dark = np.argwhere(img.sum(-1) == 0)
        assert dark.shape[0] > 500
        assert dark[:, 0].min() > 0 and dark[:, 0].max() < 119 and dark[:, 1].min() > 0 and dark[:, 1].max() < 159
        # it looks from the cameras' side (z < 0)
        assert pose[2, 3] < 0


def test_cli_on_a_result_dir(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Fused cloud = exact GT surface: accuracy and completeness 0; the pictures are written."""
    K = np.array([[20.0, 0.0, 15.5], [0.0, 20.0, 11.5], [0.0, 0.0, 1.0]])
    frames = []
    for i in range(2):
        T = np.eye(4)
        T[0, 3] = 0.2 * i
        depth = np.full((24, 32), 3.0 + 0.01 * np.arange(32), np.float32)
        frames.append(Frame(np.full((24, 32, 3), 120, np.uint8), K, T, stamp_ns=1 + i, name=f"{i:08d}",
                            depth_gt=depth))
    bag = write_sequence(tmp_path / "bag", frames, {"depth_min": 1.0, "depth_max": 5.0})
    xyz, rgb = gt_cloud(frames)
    result = tmp_path / "result"
    result.mkdir()
    write_ply(result / "fused.ply", xyz, rgb)
    (result / "summary.json").write_text(json.dumps({"views": [{"id": f.name} for f in frames]}))
    args = [str(result), str(bag), "--render", str(tmp_path / "c.png"), "--render-error", str(tmp_path / "e.png"),
            "--render-gt", str(tmp_path / "g.png"), "--json", str(tmp_path / "m.json"), "--size", "60x80"]
    assert cloud_eval.main(args) == 0
    metrics = json.loads(capsys.readouterr().out)
    assert metrics["accuracy_mean"] == pytest.approx(0.0, abs=1e-6)
    assert metrics["completeness_mean"] == pytest.approx(0.0, abs=1e-6)
    assert json.loads((tmp_path / "m.json").read_text())["n_gt"] == metrics["n_gt"]
    import cv2

    pictures = [cv2.imread(str(tmp_path / n)) for n in ("c.png", "e.png", "g.png")]
    assert all(p is not None and p.shape == (60, 80, 3) for p in pictures)
    assert all((p < 250).any() for p in pictures)  # something drawn on the white background
    assert cloud_eval.main([str(tmp_path / "none"), str(bag)]) == 1
