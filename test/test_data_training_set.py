"""Tests of the torch datasets (synthetic and MVSNet folders)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from zipmvs_ros.core.camera import scale_intrinsics
from zipmvs_ros.errors import ConfigError, InputError
from zipmvs_ros.data.mvsnet_format import (
    compute_pairs, load_view, read_cam_file, write_mvsnet_scene, write_sample,
)
from zipmvs_ros.data.synthetic import make_sample, render_sequence
from zipmvs_ros.data.training_set import ROBUST_POOL, MVSNetDataset, SyntheticMVSDataset, frames_to_item


def _check_item(item: dict, v: int, hw: tuple[int, int]) -> None:
    h, w = hw
    assert item["images"].shape == (v, 3, h, w) and item["images"].dtype == torch.float32
    assert 0.0 <= float(item["images"].min()) and float(item["images"].max()) <= 1.0
    assert item["intrinsics"].shape == (v, 3, 3) and item["intrinsics"].dtype == torch.float32
    assert item["world_T_cam"].shape == (v, 4, 4) and item["world_T_cam"].dtype == torch.float32
    for k in ("depth_min", "depth_max"):
        assert item[k].shape == () and item[k].dtype == torch.float32
    assert item["depth_gt"].shape == (h, w) and item["depth_gt"].dtype == torch.float32
    assert item["mask"].dtype == torch.bool
    assert torch.equal(item["mask"], item["depth_gt"] > 0)
    assert torch.all(item["depth_gt"][~item["mask"]] == 0)


@pytest.fixture(scope="module")
def sequence_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    frames, d_min, d_max = render_sequence(2, "object", 12, (32, 40), "orbit")
    root = tmp_path_factory.mktemp("mvs") / "scan1"
    write_mvsnet_scene(root, frames, pairs=compute_pairs(frames, n_best=ROBUST_POOL + 1))
    return root


class TestSynthetic:
    def test_item_matches_sample(self) -> None:
        ds = SyntheticMVSDataset([7, 8], "object", (24, 32), 3)
        assert len(ds) == 2
        item = ds[0]
        _check_item(item, 3, (24, 32))
        s = make_sample(7, "object", (24, 32), 3)
        np.testing.assert_allclose(item["intrinsics"][0].numpy(), s.frames[0].K, rtol=1e-6)
        np.testing.assert_allclose(item["world_T_cam"][2].numpy(), s.frames[2].world_T_cam, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(item["images"][1].permute(1, 2, 0).numpy() * 255, s.frames[1].image, atol=1e-3)
        assert float(item["depth_min"]) == pytest.approx(s.depth_min, rel=1e-6)
        d = s.frames[0].depth_gt
        np.testing.assert_array_equal(item["mask"].numpy(), np.isfinite(d))
        np.testing.assert_allclose(item["depth_gt"].numpy()[np.isfinite(d)], d[np.isfinite(d)])

    def test_space_mask_excludes_background(self) -> None:
        item = SyntheticMVSDataset([3], "space", (32, 40), 2)[0]
        assert 0 < float(item["mask"].float().mean()) < 1

    def test_dataloader_batches(self) -> None:
        batch = next(iter(DataLoader(SyntheticMVSDataset([1, 2], "mixed", (16, 24), 2), batch_size=2)))
        assert batch["images"].shape == (2, 2, 3, 16, 24) and batch["depth_min"].shape == (2,)

    def test_bad_config(self) -> None:
        with pytest.raises(ConfigError, match="family"):
            SyntheticMVSDataset([1], "moon")
        with pytest.raises(ConfigError):
            SyntheticMVSDataset([], "object")


class TestFramesToItem:
    def test_resize_scales_intrinsics_and_depth(self) -> None:
        s = make_sample(5, "ground", (32, 48), 2)
        item = frames_to_item(s.frames, s.depth_min, s.depth_max, (16, 20))
        _check_item(item, 2, (16, 20))
        np.testing.assert_allclose(item["intrinsics"][1].numpy(), scale_intrinsics(s.frames[1].K, (32, 48), (16, 20)),
                                   rtol=1e-6)
        d = item["depth_gt"].numpy()
        src = s.frames[0].depth_gt
        assert set(np.round(d[d > 0], 4)).issubset(set(np.round(src[np.isfinite(src)], 4)))  # nearest: no blending

    def test_view_sets_at_the_pipelines_size(self) -> None:
        """Validation view sets can be brought to the size DepthEstimator runs them at (the
        planner's first candidate: rounded down to a multiple of 8), K scaled with them."""
        from zipmvs_ros.core.memory import candidate_sizes
        from zipmvs_ros.data.training_set import ViewSetDataset, inference_size
        from zipmvs_ros.data.view_set import ViewSet

        s = make_sample(6, "object", (37, 50), 2)
        vs = ViewSet(key="test/odd", dataset="middlebury", group="odd", frames=s.frames, depth_min=s.depth_min, depth_max=s.depth_max)
        assert inference_size((37, 50)) == candidate_sizes((37, 50))[0] == (32, 48)
        native, aligned = ViewSetDataset([vs])[0], ViewSetDataset([vs], at_inference_size=True)[0]
        _check_item(native, 2, (37, 50))
        _check_item(aligned, 2, (32, 48))
        np.testing.assert_allclose(aligned["intrinsics"][0].numpy(), scale_intrinsics(s.frames[0].K, (37, 50), (32, 48)),
                                   rtol=1e-6)

    def test_needs_two_frames(self) -> None:
        s = make_sample(5, "object", (16, 16), 2)
        with pytest.raises(InputError, match="at least one source"):
            frames_to_item(s.frames[:1], 1.0, 2.0)


class TestMVSNetDataset:
    def test_eval_takes_best_sources(self, sequence_root: Path) -> None:
        ds = MVSNetDataset(sequence_root, n_views=4, hw=(32, 40), train=False)
        assert len(ds) == 12
        pairs_0 = [s for s, _ in ds.scenes[0].pairs[0]]
        assert ds.source_ids(0) == pairs_0[:3]
        item = ds[0]
        _check_item(item, 4, (32, 40))
        for slot, vid in enumerate([0] + pairs_0[:3]):
            f, _ = load_view(ds.scenes[0], vid, load_depth=False)
            np.testing.assert_allclose(item["world_T_cam"][slot].numpy(), f.world_T_cam, rtol=1e-5, atol=1e-6)

    def test_train_draws_among_ten_best(self, sequence_root: Path) -> None:
        ds = MVSNetDataset(sequence_root, n_views=5, hw=(32, 40), train=True)
        cands = [s for s, _ in ds.scenes[0].pairs[3]]
        assert len(cands) == ROBUST_POOL + 1
        torch.manual_seed(0)
        draws = [tuple(ds.source_ids(3)) for _ in range(30)]
        assert all(len(set(d)) == 4 and set(d) <= set(cands[:ROBUST_POOL]) for d in draws)
        assert len(set(draws)) > 5
        torch.manual_seed(0)
        assert [tuple(ds.source_ids(3)) for _ in range(30)] == draws

    def test_resize_on_load(self, sequence_root: Path) -> None:
        ds = MVSNetDataset(sequence_root, n_views=3, hw=(16, 24), train=False)
        item = ds[1]
        _check_item(item, 3, (16, 24))
        K = read_cam_file(sequence_root / "cams" / "00000001_cam.txt").K
        np.testing.assert_allclose(item["intrinsics"][0].numpy(), scale_intrinsics(K, (32, 40), (16, 24)), rtol=1e-6)
        assert bool(item["mask"].any())

    def test_folder_of_scenes(self, tmp_path: Path) -> None:
        for i in range(2):
            write_sample(tmp_path / f"scan{i}", make_sample(i, "object", (16, 20), 3))
        ds = MVSNetDataset(tmp_path, n_views=3, hw=(16, 20))
        assert len(ds.scenes) == 2 and len(ds) == 6

    def test_errors(self, tmp_path: Path, sequence_root: Path) -> None:
        with pytest.raises(InputError, match="no MVSNet scene"):
            MVSNetDataset(tmp_path, n_views=3)
        with pytest.raises(InputError, match="sources in pair.txt"):
            MVSNetDataset(sequence_root, n_views=20)
        with pytest.raises(ConfigError):
            MVSNetDataset(sequence_root, n_views=1)
