"""Memory model: fitting, planning under a budget, and the shipped CPU calibration vs measurement."""
from __future__ import annotations

import pytest
import torch

from zipmvs_ros.errors import ConfigError, MemoryBudgetError
from zipmvs_ros.core.memory import (
    MemoryCoefficients,
    MemoryPlanner,
    calibration_key,
    candidate_sizes,
    fit_coefficients,
    load_shipped_coefficients,
    measure_forward_mb,
)
from zipmvs_ros.model.config import ZipMVSConfig
from zipmvs_ros.model.zipmvs import ZipMVS


def test_fit_recovers_linear_model() -> None:
    true = MemoryCoefficients(a=2e-4, b=3e-5, c=5.0)
    samples = [(h, w, n, true.predict_mb((h, w), n)) for h, w in ((100, 120), (300, 400)) for n in (2, 6)]
    coef = fit_coefficients(samples)
    assert coef.a == pytest.approx(true.a, rel=1e-6)
    assert coef.b == pytest.approx(true.b, rel=1e-6)
    assert coef.c == pytest.approx(true.c, rel=1e-6)
    with pytest.raises(ConfigError):
        fit_coefficients(samples[:1])


def test_candidate_sizes_keep_aspect_and_step() -> None:
    sizes = candidate_sizes((480, 640))
    assert sizes[0] == (480, 640)
    assert all(h % 8 == 0 and w % 8 == 0 for h, w in sizes)
    assert all(abs(w / h - 640 / 480) < 0.1 for h, w in sizes)
    assert [h for h, _ in sizes] == sorted((h for h, _ in sizes), reverse=True)
    assert candidate_sizes((1200, 1600), max_dim=800)[0] == (600, 800)


def test_planner_picks_largest_fitting_and_refuses_too_small_budget() -> None:
    coef = MemoryCoefficients(a=2e-4, b=0.0, c=4.0)
    planner = MemoryPlanner(coef, max_memory_mb=40.0, headroom=1.0)
    hw = planner.plan((480, 640), 5)
    assert coef.predict_mb(hw, 5) <= 40.0
    bigger = candidate_sizes((480, 640))[candidate_sizes((480, 640)).index(hw) - 1]
    assert coef.predict_mb(bigger, 5) > 40.0
    assert MemoryPlanner(coef, None).plan((480, 640), 5) == (480, 640)
    with pytest.raises(MemoryBudgetError, match="too small"):
        MemoryPlanner(coef, max_memory_mb=4.5).plan((480, 640), 5)
    with pytest.raises(ConfigError):
        MemoryPlanner(coef, max_memory_mb=-1.0)


@pytest.mark.parametrize("mode", ["cache", "recompute"])
def test_shipped_cpu_calibration_matches_measurement(mode: str) -> None:
    coef = load_shipped_coefficients(calibration_key("cpu", "fp32", mode))
    assert coef is not None, "zipmvs_ros/core/memory_calibration.json lacks this key"
    torch.manual_seed(0)
    model = ZipMVS(ZipMVSConfig(source_features=mode)).eval()
    for hw, views in (((256, 320), 3), ((384, 480), 4)):
        measured = measure_forward_mb(model, hw, views, torch.device("cpu"))
        predicted = coef.predict_mb(hw, views)
        assert abs(predicted - measured) <= 0.15 * measured, (hw, views, predicted, measured)
