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
    coefficients_for,
    fit_coefficients,
    load_shipped_coefficients,
    measure_forward_mb,
)
from zipmvs_ros.model.bn_folding import fold_batchnorm
from zipmvs_ros.model.config import ZipMVSConfig
from zipmvs_ros.model.cpu_kernels import cpu_kernels_apply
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
    with pytest.raises(MemoryBudgetError, match="too small") as err:
        MemoryPlanner(coef, max_memory_mb=4.5).plan((480, 640), 5)
    # The numbers say why it is refused: what it needs, what the budget leaves, what would do (issue 21:
    # max_memory_mb=1 once said "needs about 1 MB" and still refused).
    need = coef.predict_mb(candidate_sizes((480, 640))[-1], 5)
    assert f"needs about {need:.3g} MB > 4.05 MB" in str(err.value) and "10% headroom" in str(err.value)
    assert f"at least {need / 0.9:.3g}" in str(err.value) and need > 4.05
    with pytest.raises(ConfigError):
        MemoryPlanner(coef, max_memory_mb=-1.0)


@pytest.mark.parametrize("mode", ["cache", "recompute"])
@pytest.mark.parametrize("kernels", [False, True])
def test_shipped_cpu_calibration_matches_measurement(mode: str, kernels: bool) -> None:
    """Both paths DepthEstimator runs on the CPU: the standard ops and the fused kernels (whose
    peaks are lower and barely grow with the views)."""
    if kernels and not cpu_kernels_apply(torch.device("cpu"), "fp32"):
        pytest.fail("the fused CPU kernels did not build (gcc and ninja are installed by make test)")
    coef = load_shipped_coefficients(calibration_key("cpu", "fp32", mode, kernels=kernels))
    assert coef is not None, "zipmvs_ros/core/memory_calibration.json lacks this key"
    torch.manual_seed(0)
    model = ZipMVS(ZipMVSConfig(source_features=mode)).eval()
    if kernels:
        model = fold_batchnorm(model)  # what DepthEstimator runs
        model.use_cpu_kernels = True
    for hw, views in (((256, 320), 3), ((384, 480), 4)):
        measured = measure_forward_mb(model, hw, views, torch.device("cpu"))
        predicted = coef.predict_mb(hw, views)
        assert abs(predicted - measured) <= 0.15 * measured, (hw, views, predicted, measured)


def test_kernel_path_without_its_own_entry_falls_back_to_the_standard_ops(monkeypatch: pytest.MonkeyPatch) -> None:
    from zipmvs_ros.core import memory

    assert calibration_key("cpu", "fp32", "cache", kernels=True) == "cpu/fp32/cache/kernels"
    assert calibration_key("cpu", "fp32", "cache", "onnxruntime", kernels=True) == "cpu/fp32/cache/onnxruntime"
    eager = load_shipped_coefficients(calibration_key("cpu", "fp32", "cache"))
    own = load_shipped_coefficients(calibration_key("cpu", "fp32", "cache", kernels=True))
    assert eager is not None and own is not None and own != eager
    assert coefficients_for("cpu", "fp32", "cache", kernels=True) == own
    assert coefficients_for("cpu", "fp32", "cache", kernels=False) == eager
    # A calibration file without the kernel entries (an older one, or a device calibrated by hand).
    shipped = memory.load_shipped_coefficients
    monkeypatch.setattr(memory, "load_shipped_coefficients", lambda key: None if key.endswith("/kernels") else shipped(key))
    assert coefficients_for("cpu", "fp32", "cache", kernels=True) == eager
