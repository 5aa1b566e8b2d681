"""Output shapes and value ranges of the full network at awkward sizes and N = 2..6."""
from __future__ import annotations

import pytest
import torch

from zipmvs_ros.errors import InputError
from zipmvs_ros.model.config import ZipMVSConfig
from zipmvs_ros.model.zipmvs import ZipMVS


def make_inputs(b: int, v: int, h: int, w: int, seed: int = 0) -> tuple[torch.Tensor, ...]:
    gen = torch.Generator().manual_seed(seed)
    images = torch.rand(b, v, 3, h, w, generator=gen)
    K = torch.tensor([[0.9 * w, 0.0, w / 2], [0.0, 0.9 * w, h / 2], [0.0, 0.0, 1.0]])
    intrinsics = K.expand(b, v, 3, 3).clone()
    poses = torch.eye(4, dtype=torch.float64).expand(b, v, 4, 4).clone()
    for i in range(v):
        poses[:, i, 0, 3] = 0.05 * i
    return images, intrinsics, poses, torch.full((b,), 1.0), torch.full((b,), 8.0)


@pytest.fixture(scope="module")
def model() -> ZipMVS:
    torch.manual_seed(0)
    return ZipMVS(ZipMVSConfig()).eval()


@pytest.mark.parametrize("hw", [(150, 200), (300, 400), (600, 800)])
def test_shapes_at_sizes_not_divisible_by_64(model: ZipMVS, hw: tuple[int, int]) -> None:
    h, w = hw
    with torch.inference_mode():
        out = model(*make_inputs(1, 3, h, w))
    assert out.depth.shape == (1, 1, h, w)
    assert out.confidence.shape == (1, 1, h, w)
    for level, lo in out.levels.items():
        expect = (-(-h // 2**level), -(-w // 2**level))
        assert lo.depth.shape[2:] == expect
        assert lo.hypotheses.shape[1] == model.config.hypotheses_at(level)
        assert lo.probability.shape == lo.hypotheses.shape


@pytest.mark.parametrize("views", [2, 3, 4, 5, 6])
def test_views_two_to_six_and_ranges(model: ZipMVS, views: int) -> None:
    with torch.inference_mode():
        out = model(*make_inputs(2, views, 64, 96, seed=views))
    assert out.depth.shape == (2, 1, 64, 96)
    assert torch.isfinite(out.depth).all()
    assert (out.depth >= 1.0 - 1e-4).all() and (out.depth <= 8.0 + 1e-4).all()
    assert (out.confidence >= 0).all() and (out.confidence <= 1).all()
    for level in (2, 1):
        lo = out.levels[level]
        assert lo.speculative is not None and lo.speculative.shape == lo.depth.shape
        # Hypotheses are sorted along D so the 3D U-Net sees an ordered depth axis.
        assert (lo.hypotheses[:, 1:] >= lo.hypotheses[:, :-1]).all()


def test_probability_sums_to_one(model: ZipMVS) -> None:
    with torch.inference_mode():
        out = model(*make_inputs(1, 3, 64, 64))
    for lo in out.levels.values():
        assert torch.allclose(lo.probability.sum(1), torch.ones(1), atol=1e-5)


def test_group_keep_config_runs() -> None:
    model = ZipMVS(ZipMVSConfig(group_reduction="keep")).eval()
    with torch.inference_mode():
        out = model(*make_inputs(1, 3, 64, 80))
    assert out.depth.shape == (1, 1, 64, 80)


def test_bad_inputs_are_rejected(model: ZipMVS) -> None:
    images, K, T, dmin, dmax = make_inputs(1, 3, 64, 64)
    with pytest.raises(InputError, match="at least one source"):
        model(images[:, :1], K[:, :1], T[:, :1], dmin, dmax)
    with pytest.raises(InputError, match="depth_min < depth_max"):
        model(images, K, T, dmax, dmin)
    with pytest.raises(InputError, match="intrinsics"):
        model(images, K[:, :2], T, dmin, dmax)
