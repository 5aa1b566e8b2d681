"""The shipped weights reach a known accuracy on fixed held-out synthetic scenes and a held-back
Middlebury scene (CPU, a few s).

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
# shipped weights (zipmvs.pt: synthetic phases + mixed real-data run, interpolated α = 0.6; 2026-12-15),
# measured at 128x160, 5 views, seed HELDOUT_SEEDS[1]:
#   space abs_rel 0.077, within 5 % 0.420; ground 0.225, 0.372; object 0.039, 0.812
MAX_ABS_REL = {"space": 0.10, "ground": 0.30, "object": 0.06}
MIN_WITHIN_5PCT = {"space": 0.35, "ground": 0.30, "object": 0.72}
#: abs rel must be at most this share of a constant guess (the bracket's midpoint); measured 0.11 / 0.28 / 0.12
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


#: A Middlebury 2014 validation scene (never trained on), two views at its native size.
MIDDLEBURY_SCENE = "Adirondack"
# measured with the shipped weights (2026-12-15): within 2 % 0.706, abs rel 0.038 (before: 0.539, 0.070)
MIDDLEBURY_MIN_WITHIN_2PCT = 0.62
MIDDLEBURY_MAX_ABS_REL = 0.055


def test_middlebury_validation_scene_floor(shared_data) -> None:  # type: ignore[no-untyped-def]
    """Real photographs: the shipped weights' share of GT pixels within 2 % on a held-back scene."""
    import torch

    from zipmvs_ros.data.middlebury_stereo import load_scenes

    root = shared_data / "middlebury_eval3_q"
    if not root.exists():
        pytest.skip("middlebury_eval3_q is not in ../shared/data")
    (vs,) = load_scenes(root, [MIDDLEBURY_SCENE])
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        est = DepthEstimator.from_weights(None, device="cpu")
        r = est.estimate(vs.frames[0], vs.frames[1:], vs.depth_min, vs.depth_max)
    finally:
        torch.set_num_threads(threads)
    gt = vs.frames[0].depth_gt
    if gt.shape != r.depth.shape:
        from zipmvs_ros.data.mvsnet_format import resize_nearest

        gt = resize_nearest(gt, r.depth.shape)
    m = depth_metrics(r.depth, gt)
    assert m["within_2pct"] >= MIDDLEBURY_MIN_WITHIN_2PCT, f"within 2 % {m['within_2pct']:.3f}"
    assert m["abs_rel"] <= MIDDLEBURY_MAX_ABS_REL, f"abs rel {m['abs_rel']:.3f}"
