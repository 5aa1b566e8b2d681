"""DepthRangeEstimator: fixed mode, percentile + margin estimate, history, envelope, widening."""
from __future__ import annotations

import numpy as np
import pytest

from zipmvs_ros.core.depth_range import DepthRangeConfig, DepthRangeEstimator
from zipmvs_ros.core.range_from_features import FeatureRange
from zipmvs_ros.errors import ConfigError, InputError


def _ramp(lo: float, hi: float, n: int = 1001) -> np.ndarray:
    """(1, n) depth map whose values are evenly spread over [lo, hi]: percentiles are analytic."""
    return np.linspace(lo, hi, n, dtype=np.float64)[None, :]


def test_fixed_mode_ignores_depth_maps() -> None:
    est = DepthRangeEstimator(DepthRangeConfig(mode="fixed", depth_min=1.0, depth_max=20.0))
    assert est.update(_ramp(4.0, 6.0)).updated
    assert est.current() == (1.0, 20.0)
    assert est.scene_depth == pytest.approx(5.0)


def test_auto_starts_from_parameters_then_uses_percentiles_with_margin() -> None:
    cfg = DepthRangeConfig(mode="maps", depth_min=1.0, depth_max=100.0, margin=0.2,
                           low_percentile=10.0, high_percentile=90.0, min_valid_pixels=10)
    est = DepthRangeEstimator(cfg)
    assert est.current() == (1.0, 100.0)
    assert est.update(_ramp(10.0, 20.0)).updated
    lo, hi = est.current()
    # 10th / 90th percentile of an even ramp over [10, 20] are 11 and 19.
    assert lo == pytest.approx(11.0 * 0.8)
    assert hi == pytest.approx(19.0 * 1.2)
    assert est.scene_depth == pytest.approx(15.0)


def test_history_spans_the_last_maps_and_forgets_older_ones() -> None:
    cfg = DepthRangeConfig(mode="maps", depth_min=1.0, depth_max=100.0, margin=0.0,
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
    cfg = DepthRangeConfig(mode="maps", depth_min=5.0, depth_max=50.0, margin=0.25,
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
    cfg = DepthRangeConfig(mode="maps", depth_min=1.0, depth_max=100.0, margin=0.0, low_percentile=0.0,
                           high_percentile=100.0, min_valid_pixels=3, min_confidence=0.5)
    est = DepthRangeEstimator(cfg)
    depth = np.array([[np.nan, np.inf, -1.0, 0.0, 90.0, 10.0, 20.0, 30.0]])
    conf = np.array([[1.0, 1.0, 1.0, 1.0, 0.2, 0.9, 0.9, np.nan]])
    assert not est.update(depth, conf).updated  # only 10 and 20 are valid and confident: below 3 pixels
    assert est.current() == (1.0, 100.0)
    conf[0, 7] = 0.9
    assert est.update(depth, conf).updated
    assert est.current() == pytest.approx((10.0, 30.0))


def test_narrow_range_is_widened_to_min_ratio() -> None:
    cfg = DepthRangeConfig(mode="maps", depth_min=1.0, depth_max=100.0, margin=0.0, low_percentile=0.0,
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
    {"saturation_band": 0.0}, {"saturation_fraction": 1.0}, {"collapse_fraction": -0.1},
])
def test_bad_config_is_rejected(kwargs: dict) -> None:
    with pytest.raises(ConfigError):
        DepthRangeConfig(**kwargs)


def test_bad_maps_are_rejected() -> None:
    est = DepthRangeEstimator(DepthRangeConfig(mode="maps"))
    with pytest.raises(InputError):
        est.update(np.ones(5))
    with pytest.raises(InputError):
        est.update(np.ones((2, 2)), np.ones((3, 3)))


def _features(lo: float, hi: float, median: float | None = None, points: int = 100) -> FeatureRange:
    return FeatureRange(lo, hi, median if median is not None else (lo * hi) ** 0.5, points)


def test_auto_takes_the_triangulated_range_and_falls_back_to_the_maps_then_the_envelope() -> None:
    cfg = DepthRangeConfig(mode="auto", depth_min=0.1, depth_max=1000.0, margin=0.0, low_percentile=0.0,
                           high_percentile=100.0, min_valid_pixels=1)
    est = DepthRangeEstimator(cfg)
    assert est.current() == (0.1, 1000.0)
    assert est.current(_features(70.0, 180.0)) == pytest.approx((70.0, 180.0))
    est.update(_ramp(80.0, 150.0), used_range=(70.0, 180.0))
    assert est.current() == pytest.approx((80.0, 150.0))  # no features this time: the last map's range
    assert est.current(_features(60.0, 200.0)) == pytest.approx((60.0, 200.0))  # wider than the map: it wins
    # A range outside the envelope is clamped into it, keeping the minimum ratio.
    fresh = DepthRangeEstimator(cfg)
    assert fresh.current(_features(2000.0, 3000.0)) == pytest.approx((1000.0 / 1.2, 1000.0))
    # "maps" mode ignores features.
    maps = DepthRangeEstimator(DepthRangeConfig(mode="maps", depth_min=0.1, depth_max=1000.0))
    assert maps.current(_features(70.0, 180.0)) == (0.1, 1000.0)


def test_saturated_bound_is_pushed_out_and_relaxes_after_good_maps() -> None:
    cfg = DepthRangeConfig(mode="auto", depth_min=0.1, depth_max=1000.0, margin=0.25, min_valid_pixels=1)
    est = DepthRangeEstimator(cfg)
    feats = _features(10.0, 20.0)
    # Half the confident pixels sit at the far bound: the scene goes beyond 20.
    depth = np.concatenate([_ramp(11.0, 15.0, 500), np.full((1, 500), 20.0)], axis=1)
    check = est.update(depth, np.ones_like(depth), used_range=est.current(feats))
    assert check.saturated_far and not check.saturated_near and check.far_fraction == pytest.approx(0.5)
    lo, hi = est.current(feats)
    assert lo == pytest.approx(10.0) and hi == pytest.approx(20.0 * 1.5)
    est.update(depth * 1.5, np.ones_like(depth), used_range=(lo, hi))  # saturates again: pushed further
    assert est.current(feats)[1] == pytest.approx(20.0 * 1.5**2)
    check = est.update(_ramp(11.0, 18.0), used_range=(10.0, 45.0))
    assert not check.saturated
    assert est.current(feats)[1] == pytest.approx(20.0 * 1.5)  # the push decays by its square root
    # Fixed mode reports saturation but never moves.
    fixed = DepthRangeEstimator(DepthRangeConfig(mode="fixed", depth_min=0.3, depth_max=20.0))
    assert fixed.update(np.full((4, 4), 20.0), used_range=(0.3, 20.0)).saturated_far
    assert fixed.current() == (0.3, 20.0)


def test_collapsed_confidence_drops_the_history_and_widens_both_bounds() -> None:
    cfg = DepthRangeConfig(mode="auto", depth_min=0.1, depth_max=1000.0, margin=0.25, low_percentile=0.0,
                           high_percentile=100.0, min_valid_pixels=1, min_confidence=0.5)
    est = DepthRangeEstimator(cfg)
    est.update(_ramp(10.0, 20.0))
    depth = _ramp(10.0, 20.0)
    conf = np.zeros_like(depth)
    conf[0, :5] = 0.9  # 0.5 % confident: collapsed
    check = est.update(depth, conf, used_range=(7.5, 25.0))
    assert check.collapsed and not check.updated
    assert est.current() == (0.1, 1000.0)  # the history is gone and no features: the envelope
    lo, hi = est.current(_features(10.0, 20.0))
    assert lo == pytest.approx(10.0 / 1.5) and hi == pytest.approx(30.0)


def test_auto_near_bound_is_the_lowest_of_the_recent_trusted_ranges() -> None:
    """A keyframe whose features miss the near part of the scene still gets the near bound that the
    last keyframes found (history 2: the oldest range is forgotten), never below median / 6."""
    cfg = DepthRangeConfig(mode="auto", depth_min=0.1, depth_max=100.0, history=2, min_valid_pixels=1)
    est = DepthRangeEstimator(cfg)
    assert est.current(_features(0.6, 4.0)) == pytest.approx((0.6, 4.0))
    assert est.current(_features(1.2, 3.0)) == pytest.approx((0.6, 3.0))  # near part from the last one
    assert est.current(_features(1.3, 5.5)) == pytest.approx((1.2, 5.5))  # 0.6 is 2 keyframes old
    assert est.note == "" and est.distrusted == 0
    assert est.current(_features(9.0, 20.0, median=12.0)) == pytest.approx((2.0, 20.0))  # 12 / 6


@pytest.mark.parametrize("features, says", [
    (_features(0.5, 8.0, median=2.0, points=12), "only 12 triangulated points (< 40)"),
    (FeatureRange(0.1, 9.0, 2.2, 200, 0.156, 4.5), "14.1x nearer than their median 2.2 m"),
    (FeatureRange(0.2, 0.9, 0.32, 309, 0.3, 0.45, 0.01), "baseline 1 cm is 3.1 % of the triangulated median 0.32 m"),
])
def test_distrusted_triangulation_falls_back_to_recent_ranges(features: FeatureRange, says: str) -> None:
    """Too few points, or a near tail far in front of the median (the issue's 0.156 m near bound with the
    scene at 2.2 m): the range is not used nor remembered, the note says why."""
    cfg = DepthRangeConfig(mode="auto", depth_min=0.1, depth_max=100.0, min_valid_pixels=1)
    est = DepthRangeEstimator(cfg)
    assert est.current(_features(1.0, 5.0)) == pytest.approx((1.0, 5.0))
    assert est.current(features) == pytest.approx((1.0, 5.0))
    assert says in est.note and est.distrusted == 1
    assert est.current(_features(1.1, 5.2)) == pytest.approx((1.0, 5.2)) and est.note == ""
    # Nothing trusted yet: the triangulated range with its near tail cut at median / max_near_ratio.
    alone = DepthRangeEstimator(cfg)
    lo, hi = alone.current(features)
    assert lo == pytest.approx(max(features.depth_min, features.median / cfg.max_near_ratio))
    assert hi == pytest.approx(features.depth_max) and alone.note and alone.guessed
    assert not est.guessed


def test_map_far_from_the_triangulated_median_is_flagged_and_widens_the_next_range() -> None:
    """Mass beyond the bounds that does not pile up at them: the map's median is 2x the triangulated one."""
    cfg = DepthRangeConfig(mode="auto", depth_min=0.1, depth_max=100.0, margin=0.2, min_valid_pixels=1)
    est = DepthRangeEstimator(cfg)
    feats = _features(1.0, 4.0, median=1.2)
    used = est.current(feats)
    check = est.update(_ramp(2.0, 3.0), used_range=used, features=feats)
    assert check.median_ratio == pytest.approx(2.5 / 1.2) and check.disagrees and not check.updated
    assert not check.saturated
    lo, hi = est.current(feats)
    assert lo == pytest.approx(1.0 / 1.4) and hi == pytest.approx(4.0 * 1.4)  # both bounds pushed out
    good = est.update(_ramp(1.0, 1.5), used_range=(lo, hi), features=feats)
    assert not good.disagrees and good.updated


def test_an_uninformative_envelope_is_a_guess_in_auto_mode() -> None:
    """Nothing known and 0.1..1000 m: the node makes no map from it; a narrow envelope is used."""
    wide = DepthRangeEstimator(DepthRangeConfig(mode="auto", depth_min=0.1, depth_max=1000.0))
    assert wide.current() == (0.1, 1000.0) and wide.guessed
    narrow = DepthRangeEstimator(DepthRangeConfig(mode="auto", depth_min=60.0, depth_max=200.0))
    assert narrow.current() == (60.0, 200.0) and not narrow.guessed
    assert wide.current(_features(1.0, 4.0)) == pytest.approx((1.0, 4.0)) and not wide.guessed
