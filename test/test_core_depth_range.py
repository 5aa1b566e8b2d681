"""DepthRangeEstimator: fixed mode, percentile + margin estimate, history, envelope, widening."""
from __future__ import annotations

import numpy as np
import pytest

from zipmvs_ros.core.depth_range import DepthRangeConfig, DepthRangeEstimator
from zipmvs_ros.errors import ConfigError, InputError


def _ramp(lo: float, hi: float, n: int = 1001) -> np.ndarray:
    """(1, n) depth map whose values are evenly spread over [lo, hi]: percentiles are analytic."""
    return np.linspace(lo, hi, n, dtype=np.float64)[None, :]


def test_fixed_mode_ignores_depth_maps() -> None:
    est = DepthRangeEstimator(DepthRangeConfig(mode="fixed", depth_min=1.0, depth_max=20.0))
    assert est.update(_ramp(4.0, 6.0))
    assert est.current() == (1.0, 20.0)
    assert est.scene_depth == pytest.approx(5.0)


def test_auto_starts_from_parameters_then_uses_percentiles_with_margin() -> None:
    cfg = DepthRangeConfig(mode="auto", depth_min=1.0, depth_max=100.0, margin=0.2,
                           low_percentile=10.0, high_percentile=90.0, min_valid_pixels=10)
    est = DepthRangeEstimator(cfg)
    assert est.current() == (1.0, 100.0)
    assert est.update(_ramp(10.0, 20.0))
    lo, hi = est.current()
    # 10th / 90th percentile of an even ramp over [10, 20] are 11 and 19.
    assert lo == pytest.approx(11.0 * 0.8)
    assert hi == pytest.approx(19.0 * 1.2)
    assert est.scene_depth == pytest.approx(15.0)


def test_history_spans_the_last_maps_and_forgets_older_ones() -> None:
    cfg = DepthRangeConfig(mode="auto", depth_min=1.0, depth_max=100.0, margin=0.0,
                           low_percentile=0.0, high_percentile=100.0, history=2, min_valid_pixels=1)
    est = DepthRangeEstimator(cfg)
    est.update(_ramp(10.0, 20.0))
    est.update(_ramp(30.0, 40.0))
    assert est.current() == pytest.approx((10.0, 40.0))
    est.update(_ramp(30.0, 35.0))  # the [10, 20] map falls out of the history of 2
    assert est.current() == pytest.approx((30.0, 40.0))
    est.reset()
    assert est.current() == (1.0, 100.0) and est.scene_depth is None


def test_envelope_clamps_and_saturated_maps_grow_the_range_by_the_margin() -> None:
    cfg = DepthRangeConfig(mode="auto", depth_min=5.0, depth_max=50.0, margin=0.25,
                           low_percentile=0.0, high_percentile=100.0, history=1, min_valid_pixels=1)
    est = DepthRangeEstimator(cfg)
    est.update(_ramp(4.0, 60.0))
    assert est.current() == pytest.approx((5.0, 50.0))
    # The scene is at ~30 m but the range was [10, 12]: the network saturates at 12, the range grows.
    est.update(_ramp(10.0, 12.0))
    lo, hi = est.current()
    assert hi == pytest.approx(15.0) and lo == pytest.approx(7.5)
    est.update(np.full((5, 5), hi))
    assert est.current()[1] == pytest.approx(hi * 1.25)


def test_invalid_and_unconfident_pixels_do_not_count() -> None:
    cfg = DepthRangeConfig(mode="auto", depth_min=1.0, depth_max=100.0, margin=0.0, low_percentile=0.0,
                           high_percentile=100.0, min_valid_pixels=3, min_confidence=0.5)
    est = DepthRangeEstimator(cfg)
    depth = np.array([[np.nan, np.inf, -1.0, 0.0, 90.0, 10.0, 20.0, 30.0]])
    conf = np.array([[1.0, 1.0, 1.0, 1.0, 0.2, 0.9, 0.9, np.nan]])
    assert not est.update(depth, conf)  # only 10 and 20 are valid and confident: below 3 pixels
    assert est.current() == (1.0, 100.0)
    conf[0, 7] = 0.9
    assert est.update(depth, conf)
    assert est.current() == pytest.approx((10.0, 30.0))


def test_narrow_range_is_widened_to_min_ratio() -> None:
    cfg = DepthRangeConfig(mode="auto", depth_min=1.0, depth_max=100.0, margin=0.0, low_percentile=0.0,
                           high_percentile=100.0, min_valid_pixels=1, min_ratio=1.44, history=1)
    est = DepthRangeEstimator(cfg)
    est.update(np.full((4, 4), 10.0))
    lo, hi = est.current()
    assert lo == pytest.approx(10.0 / 1.2) and hi == pytest.approx(12.0)
    est.update(np.full((4, 4), 99.0))  # near the envelope end: shifted inside it
    assert est.current() == pytest.approx((100.0 / 1.44, 100.0))


@pytest.mark.parametrize("kwargs", [
    {"mode": "sometimes"}, {"depth_min": 0.0}, {"depth_min": 5.0, "depth_max": 5.0},
    {"depth_max": float("inf")}, {"margin": 1.0}, {"margin": -0.1}, {"low_percentile": 50.0},
    {"high_percentile": 50.0}, {"history": 0}, {"min_confidence": 1.0}, {"min_valid_pixels": 0},
    {"min_ratio": 1.0}, {"depth_min": 1.0, "depth_max": 1.1, "min_ratio": 1.2},
])
def test_bad_config_is_rejected(kwargs: dict) -> None:
    with pytest.raises(ConfigError):
        DepthRangeConfig(**kwargs)


def test_bad_maps_are_rejected() -> None:
    est = DepthRangeEstimator(DepthRangeConfig(mode="auto"))
    with pytest.raises(InputError):
        est.update(np.ones(5))
    with pytest.raises(InputError):
        est.update(np.ones((2, 2)), np.ones((3, 3)))
