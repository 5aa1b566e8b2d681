"""DepthEstimator: resolution planning, K scaling, outputs, and input errors."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from zipmvs_ros.core.camera import scale_intrinsics
from zipmvs_ros.errors import ConfigError, InputError, MemoryBudgetError
from zipmvs_ros.core.frame import Frame
from zipmvs_ros.core.memory import MemoryCoefficients
from zipmvs_ros.core.pipeline import DepthEstimator
from zipmvs_ros.model.config import ZipMVSConfig
from zipmvs_ros.model.zipmvs import ZipMVS

COEF = MemoryCoefficients(a=2.6e-4, b=2.8e-5, c=2.0)


def frames(hw: tuple[int, int] = (120, 160), n: int = 3) -> list[Frame]:
    rng = np.random.default_rng(1)
    K = np.array([[150.0, 0.0, 79.5], [0.0, 150.0, 59.5], [0.0, 0.0, 1.0]])
    out = []
    for i in range(n):
        T = np.eye(4)
        T[0, 3] = 0.1 * i
        out.append(Frame(rng.integers(0, 255, (*hw, 3), dtype=np.uint8), K, T, stamp_ns=i))
    return out


@pytest.fixture(scope="module")
def model() -> ZipMVS:
    torch.manual_seed(0)
    return ZipMVS(ZipMVSConfig()).eval()


def test_estimate_at_planned_size(model: ZipMVS) -> None:
    est = DepthEstimator(model, coefficients=COEF, max_memory_mb=None, max_dim=80)
    fs = frames()
    res = est.estimate(fs[0], fs[1:], 1.0, 5.0)
    assert res.hw == (56, 80)  # 120x160 scaled to a long side of 80, rounded down to multiples of 8
    assert res.depth.shape == (56, 80) and res.confidence.shape == (56, 80)
    assert res.depth.dtype == np.float32
    assert np.allclose(res.K, scale_intrinsics(fs[0].K, (120, 160), (56, 80)))
    assert np.nanmin(res.depth) >= 1.0 - 1e-4 and np.nanmax(res.depth) <= 5.0 + 1e-4
    depth, conf, K = res.resized((120, 160))
    assert depth.shape == (120, 160) and np.allclose(K, fs[0].K)


def test_budget_limits_resolution_and_refuses(model: ZipMVS) -> None:
    est = DepthEstimator(model, coefficients=COEF, max_memory_mb=8.0)
    hw = est.plan((480, 640), 3)
    assert COEF.predict_mb(hw, 3) <= 8.0 * 0.9
    tiny = DepthEstimator(model, coefficients=COEF, max_memory_mb=2.0)
    with pytest.raises(MemoryBudgetError, match="max_memory_mb"):
        tiny.plan((480, 640), 3)
    fixed = DepthEstimator(model, coefficients=COEF, max_memory_mb=8.0, inference_hw=(480, 640))
    with pytest.raises(MemoryBudgetError):
        fixed.plan((480, 640), 3)


def test_bad_inputs(model: ZipMVS) -> None:
    est = DepthEstimator(model, coefficients=COEF, inference_hw=(64, 80))
    fs = frames()
    with pytest.raises(InputError, match="source"):
        est.estimate(fs[0], [], 1.0, 5.0)
    with pytest.raises(InputError, match="depth_min"):
        est.estimate(fs[0], fs[1:], 5.0, 1.0)
    with pytest.raises(ConfigError, match="CUDA"):
        DepthEstimator(model, coefficients=COEF, dtype="fp16")
