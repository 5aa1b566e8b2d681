"""Inference-scale crops, per-view photometric augmentation and the mixed-source batch sampler."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from zipmvs_ros.data.augment import PhotometricAugment, gaussian_blur
from zipmvs_ros.data.crops import random_crop, resize_sample
from zipmvs_ros.data.synthetic import make_sample
from zipmvs_ros.data.training_set import CropAugmentDataset, MixedBatchSampler, frames_to_item
from zipmvs_ros.errors import ConfigError


@pytest.fixture(scope="module")
def sample() -> dict[str, torch.Tensor]:
    s = make_sample(11, "object", (96, 128), 3)
    return frames_to_item(s.frames, s.depth_min, s.depth_max)


def _project(item: dict[str, torch.Tensor], view: int, x: float, y: float) -> tuple[float, float]:
    """Pixel of view ``view`` that sees the reference pixel (x, y) at its GT depth."""
    K = item["intrinsics"].double()
    P = item["world_T_cam"].double()
    z = float(item["depth_gt"][int(y), int(x)])
    pt = P[0] @ torch.cat([torch.linalg.inv(K[0]) @ torch.tensor([x, y, 1.0], dtype=torch.float64) * z, torch.ones(1, dtype=torch.float64)])
    uv = K[view] @ (torch.linalg.inv(P[view]) @ pt)[:3]
    return float(uv[0] / uv[2]), float(uv[1] / uv[2])


def test_crop_keeps_the_geometry(sample: dict[str, torch.Tensor]) -> None:
    """A reference pixel of the crop sees the same content and projects to the same source
    content as the corresponding pixel of the full sample."""
    crop = random_crop(sample, (48, 64), np.random.default_rng(3))
    assert crop["images"].shape == (3, 3, 48, 64) and crop["depth_gt"].shape == (48, 64)
    x0 = int(round(float(sample["intrinsics"][0, 0, 2] - crop["intrinsics"][0, 0, 2])))
    y0 = int(round(float(sample["intrinsics"][0, 1, 2] - crop["intrinsics"][0, 1, 2])))
    assert torch.equal(crop["images"][0], sample["images"][0, :, y0 : y0 + 48, x0 : x0 + 64])
    assert torch.equal(crop["depth_gt"], sample["depth_gt"][y0 : y0 + 48, x0 : x0 + 64])
    ys, xs = torch.nonzero(crop["mask"], as_tuple=True)
    x, y = float(xs[len(xs) // 2]), float(ys[len(ys) // 2])
    for view in (1, 2):
        u_c, v_c = _project(crop, view, x, y)
        u_f, v_f = _project(sample, view, x + x0, y + y0)
        sx0 = float(sample["intrinsics"][view, 0, 2] - crop["intrinsics"][view, 0, 2])
        sy0 = float(sample["intrinsics"][view, 1, 2] - crop["intrinsics"][view, 1, 2])
        assert u_c + sx0 == pytest.approx(u_f, abs=1e-6) and v_c + sy0 == pytest.approx(v_f, abs=1e-6)
    assert crop["depth_min"] == sample["depth_min"] and crop["depth_max"] == sample["depth_max"]


def test_crop_centres_sources_on_the_reference_window(sample: dict[str, torch.Tensor]) -> None:
    crop = random_crop(sample, (48, 64), np.random.default_rng(5))
    ys, xs = torch.nonzero(crop["mask"], as_tuple=True)
    inside = 0
    for view in (1, 2):
        u, v = _project(crop, view, float(xs.float().median()), float(ys.float().median()))
        inside += int(0 <= u <= 63 and 0 <= v <= 47)
    assert inside == 2
    with pytest.raises(ConfigError, match="larger than the sample"):
        random_crop(sample, (200, 64), np.random.default_rng(0))


def test_scale_keeps_rays(sample: dict[str, torch.Tensor]) -> None:
    """After scaling by s, pixel (x + 0.5) s - 0.5 has the same ray as pixel x."""
    small = resize_sample(sample, (48, 64))  # s = 0.5 from 96x128
    assert small["images"].shape[2:] == (48, 64) and small["depth_gt"].shape == (48, 64)
    K0, K1 = sample["intrinsics"][0].double(), small["intrinsics"][0].double()
    x = torch.tensor([30.0, 20.0, 1.0], dtype=torch.float64)
    xs = torch.tensor([(30.5) * 0.5 - 0.5, 20.5 * 0.5 - 0.5, 1.0], dtype=torch.float64)
    assert torch.allclose(torch.linalg.inv(K0) @ x, torch.linalg.inv(K1) @ xs)


def test_augment_is_per_view_and_bounded(sample: dict[str, torch.Tensor]) -> None:
    aug = PhotometricAugment(blur_probability=1.0)
    out = aug(sample["images"], np.random.default_rng(0))
    assert out.shape == sample["images"].shape and float(out.min()) >= 0.0 and float(out.max()) <= 1.0
    ratio = [float(out[v].mean() / sample["images"][v].mean()) for v in range(3)]
    assert max(ratio) - min(ratio) > 1e-3  # each view gets its own gain/gamma
    again = aug(sample["images"], np.random.default_rng(0))
    assert torch.equal(out, again)
    flat = torch.full((3, 9, 9), 0.4)
    assert torch.allclose(gaussian_blur(flat, 1.0), flat, atol=1e-6)
    spike = torch.zeros(1, 9, 9)
    spike[0, 4, 4] = 1.0
    blurred = gaussian_blur(spike, 1.0)
    assert blurred.sum() == pytest.approx(1.0, abs=1e-5) and blurred[0, 4, 4] < 0.2


def test_crop_dataset_draws_differ(sample: dict[str, torch.Tensor]) -> None:
    ds = CropAugmentDataset([sample], (48, 64), scale_range=(0.6, 1.0), augment=PhotometricAugment())
    torch.manual_seed(0)
    a, b = ds[0], ds[0]
    assert a["images"].shape == b["images"].shape == (3, 3, 48, 64)
    assert not torch.equal(a["images"], b["images"])


def test_mixed_batch_sampler() -> None:
    sampler = MixedBatchSampler([10, 3, 5], [0.5, 0.25, 0.25], batch_size=4, seed=2)
    it = iter(sampler)
    batches = [next(it) for _ in range(400)]
    parts = []
    for batch in batches:
        assert len(batch) == 4
        part = 0 if batch[0] < 10 else 1 if batch[0] < 13 else 2
        bounds = [(0, 10), (10, 13), (13, 18)][part]
        assert all(bounds[0] <= i < bounds[1] for i in batch)  # one source per batch
        parts.append(part)
    share = np.bincount(parts, minlength=3) / len(parts)
    assert np.allclose(share, [0.5, 0.25, 0.25], atol=0.07)
    resumed = MixedBatchSampler([10, 3, 5], [0.5, 0.25, 0.25], batch_size=4, seed=2, start=100)
    assert next(iter(resumed)) == batches[100]
    with pytest.raises(ConfigError):
        MixedBatchSampler([10, 0], [1, 1], 2)
