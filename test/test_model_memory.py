"""Peak memory of a forward does not grow with the number of views (incremental aggregation)."""
from __future__ import annotations

import torch

from zipmvs_ros.core.memory_probe import measure_peak
from zipmvs_ros.model.config import ZipMVSConfig
from zipmvs_ros.model.zipmvs import ZipMVS
from test_model_shapes import make_inputs


def peak_mb(model: ZipMVS, views: int) -> float:
    inputs = make_inputs(1, views, 128, 160)
    with torch.inference_mode():
        _, peak = measure_peak(lambda: model(*inputs), "cpu")
    return peak.torch_mb


def test_peak_flat_in_views_with_recompute() -> None:
    model = ZipMVS(ZipMVSConfig(source_features="recompute")).eval()
    p2, p6 = peak_mb(model, 2), peak_mb(model, 6)
    assert p2 > 1.0  # the probe really measured something
    assert p6 <= 1.05 * p2, (p2, p6)


def test_cache_mode_grows_and_is_measured() -> None:
    # The cache mode keeps every source's features: the probe must see that growth.
    model = ZipMVS(ZipMVSConfig(source_features="cache")).eval()
    p2, p6 = peak_mb(model, 2), peak_mb(model, 6)
    assert p6 > 1.1 * p2, (p2, p6)


def test_modes_give_identical_depth() -> None:
    torch.manual_seed(0)
    cache = ZipMVS(ZipMVSConfig(source_features="cache")).eval()
    recompute = ZipMVS(ZipMVSConfig(source_features="recompute")).eval()
    recompute.load_state_dict(cache.state_dict())
    inputs = make_inputs(1, 4, 96, 128)
    with torch.inference_mode():
        a, b = cache(*inputs), recompute(*inputs)
    assert torch.allclose(a.depth, b.depth, atol=1e-5)
