"""Cost profile: the sweep is centred on GT, pools only valid pixels, and finds a real peak."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from zipmvs_ros.data.synthetic import make_sample
from zipmvs_ros.data.training_set import frames_to_item
from zipmvs_ros.errors import ConfigError
from zipmvs_ros.model.checkpoint import load_model
from zipmvs_ros.model.zipmvs import ZipMVS
from zipmvs_ros.training.cost_profile import CostProfile, _sweep, cost_profile, feature_mean_ratio


def _item(seed: int, hw: tuple[int, int] = (64, 80)) -> dict[str, torch.Tensor]:
    s = make_sample(seed, "object", hw, 3)
    return frames_to_item(s.frames, s.depth_min, s.depth_max)


def test_feature_mean_ratio_is_mean_over_std() -> None:
    torch.manual_seed(0)
    x = torch.randn(1, 4, 50, 60)
    x = (x - x.mean((2, 3), keepdim=True)) / x.std((2, 3), keepdim=True)  # zero mean, unit std per channel
    assert feature_mean_ratio(x) == pytest.approx(0.0, abs=1e-6)
    assert feature_mean_ratio(x + 3.0) == pytest.approx(3.0, rel=1e-5)


def test_sweep_counts_the_argmax_offset_on_valid_pixels_only() -> None:
    k = 3
    profile = CostProfile(0.02, k, np.zeros(2 * k + 1))
    cost = torch.zeros(1, 1, 2 * k + 1, 2, 2)
    cost[0, 0, k, 0, 0] = 1.0        # peak at GT
    cost[0, 0, k + 1, 0, 1] = 1.0    # one step off
    cost[0, 0, 0, 1, 0] = 1.0        # at the sweep's end
    cost[0, 0, k, 1, 1] = 5.0        # peak at GT, but not a valid pixel
    valid = torch.tensor([[True, True], [True, False]])
    _sweep(cost, valid, profile)
    rep = profile.__class__(**{**profile.__dict__, "mean_ratios": [1.0]}).report()
    assert rep["pixels"] == 3
    assert rep["argmax_at_gt"] == pytest.approx(1 / 3)
    assert rep["argmax_within_one"] == pytest.approx(2 / 3)
    assert len(rep["mean_curve"]) == 2 * k + 1
    assert rep["chance_at_gt"] == pytest.approx(1 / 7)


def test_shipped_weights_level2_cost_peaks_at_gt_on_a_synthetic_scene() -> None:
    # The trained network's level-2 cost, z-scored over a sweep of +-16 % of inverse depth around
    # GT, is on average more than half a standard deviation higher at GT than at the sweep's ends.
    model = load_model()
    report = cost_profile(model, [("synthetic", _item(11, (128, 160)))], step=0.02, half_width=8)["synthetic"]
    assert set(report) == {"level3", "level2", "level1"}
    assert report["level2"]["peak_contrast"] > 0.5
    assert int(np.argmax(report["level2"]["mean_curve"])) in (7, 8, 9)
    for level in report.values():
        assert 0.0 <= level["argmax_at_gt"] <= level["argmax_within_one"] <= 1.0
        assert level["pixels"] > 0 and level["feature_mean_ratio"] >= 0.0


def test_cost_profile_refuses_bad_arguments() -> None:
    with pytest.raises(ConfigError, match="step > 0"):
        cost_profile(ZipMVS(), [("x", _item(1))], step=0.0)
    with pytest.raises(ConfigError, match="no samples"):
        cost_profile(ZipMVS(), [])
    item = _item(2)
    item["depth_gt"] = torch.zeros_like(item["depth_gt"])
    with pytest.raises(ConfigError, match="no pixel with GT"):
        cost_profile(ZipMVS(), [("x", item)])
