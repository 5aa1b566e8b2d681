"""The shipped weights reach a known accuracy on fixed held-out synthetic scenes (CPU, a few s).

The thresholds below were set from what the weights in zipmvs_ros/weights/ reach, with a margin
(measured values in the comments). They are floors against regressions (a broken checkpoint, a
changed convention in warping or pose handling), not the model's quoted accuracy: see
``zipmvs-eval --synthetic-heldout N`` and docs/model.md for that. Tighten them when the weights
are replaced.
"""
from __future__ import annotations

import numpy as np
import pytest

from zipmvs_ros.core.pipeline import DepthEstimator
from zipmvs_ros.data.synthetic import HELDOUT_SEEDS, make_sample
from zipmvs_ros.training.metrics import depth_metrics

HW = (128, 160)
VIEWS = 5
SEED = HELDOUT_SEEDS[1]  #: one fixed held-out scene per family
# shipped weights (phase 3, 4500 iterations; 2026-12-13), measured at 128x160, 5 views, seed HELDOUT_SEEDS[1]:
#   space abs_rel 0.049, within 5 % 0.645; ground 0.222, 0.378; object 0.038, 0.815
MAX_ABS_REL = {"space": 0.09, "ground": 0.30, "object": 0.07}
MIN_WITHIN_5PCT = {"space": 0.50, "ground": 0.30, "object": 0.70}
#: abs rel must be at most this share of a constant guess (the bracket's midpoint); measured 0.07 / 0.28 / 0.12
MAX_RATIO_TO_CONSTANT = 0.4


@pytest.fixture(scope="module")
def results() -> dict[str, tuple[dict[str, float], dict[str, float]]]:
    """Per family: (metrics of the shipped weights, metrics of the constant guess)."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the build machine's cores are shared; one thread is fast enough here
    try:
        est = DepthEstimator.from_weights(None, device="cpu", inference_hw=HW)
        out = {}
        for family in MAX_ABS_REL:
            s = make_sample(SEED, family, HW, VIEWS)
            gt = s.frames[0].depth_gt
            r = est.estimate(s.frames[0], s.frames[1:], s.depth_min, s.depth_max)
            assert r.hw == HW
            constant = np.full(HW, 0.5 * (s.depth_min + s.depth_max), np.float32)
            out[family] = (depth_metrics(r.depth, gt, confidence=r.confidence), depth_metrics(constant, gt))
    finally:
        torch.set_num_threads(threads)
    return out


@pytest.mark.parametrize("family", sorted(MAX_ABS_REL))
def test_accuracy_floor(results: dict, family: str) -> None:
    m, _ = results[family]
    assert m["n_valid"] > 0.05 * HW[0] * HW[1]
    assert m["abs_rel"] <= MAX_ABS_REL[family], f"{family}: abs_rel {m['abs_rel']:.3f}"
    assert m["within_5pct"] >= MIN_WITHIN_5PCT[family], f"{family}: within 5 % {m['within_5pct']:.3f}"


@pytest.mark.parametrize("family", sorted(MAX_ABS_REL))
def test_beats_constant_guess(results: dict, family: str) -> None:
    m, const = results[family]
    assert m["abs_rel"] <= MAX_RATIO_TO_CONSTANT * const["abs_rel"], (
        f"{family}: abs_rel {m['abs_rel']:.3f} vs constant {const['abs_rel']:.3f}"
    )
    assert m["within_5pct"] > const["within_5pct"]
