"""The shipped weights reach a known accuracy on fixed held-out synthetic scenes, a held-back
Middlebury scene and a held-back 7-Scenes frame (CPU, a few s).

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
# shipped weights (zipmvs.pt of session 8: the midpoint of session 7's weights and the soup of the
# 192x256-window run's steps 1,600-2,400, BatchNorm re-estimated; 2026-12-18), measured at 128x160,
# 5 views, seed HELDOUT_SEEDS[1]:
#   space abs_rel 0.051, within 5 % 0.589; ground 0.196, 0.441; object 0.035, 0.824
#   (session 7: space 0.052, 0.573; ground 0.189, 0.412; object 0.036, 0.826;
#   session 6: space 0.052, 0.583; ground 0.198, 0.374; object 0.034, 0.820;
#   session 5: space 0.059, 0.547; ground 0.219, 0.392; object 0.035, 0.820;
#   session 4: space 0.073, 0.453; ground 0.197, 0.415; object 0.036, 0.789;
#   session 3: space 0.080, 0.351; ground 0.183, 0.365; object 0.034, 0.823)
MAX_ABS_REL = {"space": 0.07, "ground": 0.25, "object": 0.05}
MIN_WITHIN_5PCT = {"space": 0.55, "ground": 0.40, "object": 0.75}
#: abs rel must be at most this share of a constant guess (the bracket's midpoint); measured 0.07 / 0.25 / 0.10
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


def _shipped_metrics(vs) -> dict[str, float]:  # type: ignore[no-untyped-def]
    """Metrics of the shipped weights on a view set at its native size (one torch thread), against
    its reference GT (resized with nearest neighbour where the network's output size differs)."""
    import torch

    from zipmvs_ros.data.mvsnet_format import resize_nearest

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        est = DepthEstimator.from_weights(None, device="cpu")
        r = est.estimate(vs.frames[0], vs.frames[1:], vs.depth_min, vs.depth_max)
    finally:
        torch.set_num_threads(threads)
    gt = vs.frames[0].depth_gt
    return depth_metrics(r.depth, gt if gt.shape == r.depth.shape else resize_nearest(gt, r.depth.shape))


#: A Middlebury 2014 validation scene (never trained on), two views at its native size.
MIDDLEBURY_SCENE = "Adirondack"
# measured with the shipped weights (2026-12-18, session 8): within 2 % 0.806, abs rel 0.028
# (session 7: 0.803, 0.028; session 6: 0.791, 0.029; session 5: 0.784, 0.029; session 4: 0.779, 0.031; session 3: 0.767, 0.032; session 2: 0.706, 0.038; synthetic-only
# weights: 0.539, 0.070)
MIDDLEBURY_MIN_WITHIN_2PCT = 0.79
MIDDLEBURY_MAX_ABS_REL = 0.04


def test_middlebury_validation_scene_floor(shared_data) -> None:  # type: ignore[no-untyped-def]
    """Real photographs: the shipped weights' share of GT pixels within 2 % on a held-back scene."""
    from zipmvs_ros.data.middlebury_stereo import load_scenes

    root = shared_data / "middlebury_eval3_q"
    if not root.exists():
        pytest.skip("middlebury_eval3_q is not in ../shared/data")
    (vs,) = load_scenes(root, [MIDDLEBURY_SCENE])
    m = _shipped_metrics(vs)
    assert m["within_2pct"] >= MIDDLEBURY_MIN_WITHIN_2PCT, f"within 2 % {m['within_2pct']:.3f}"
    assert m["abs_rel"] <= MIDDLEBURY_MAX_ABS_REL, f"abs rel {m['abs_rel']:.3f}"


#: A 7-Scenes reference of the held-back block (never trained on), 5 views at 640x480.
SEVENSCENES_POSITION = 470
# measured with the shipped weights (2026-12-18, session 8): abs rel 0.078, within 5 % 0.411
# (session 7: 0.080, 0.399; session 6: 0.082, 0.387; session 5: 0.081, 0.390; session 4: 0.078, 0.420; session 3: 0.080, 0.424)
SEVENSCENES_MAX_ABS_REL = 0.10
SEVENSCENES_MIN_WITHIN_5PCT = 0.38


def test_sevenscenes_validation_frame_floor(shared_data) -> None:  # type: ignore[no-untyped-def]
    """Real RGB-D video: abs rel and share within 5 % of Kinect GT on a held-back frame, read
    through the colour camera's intrinsics (data/sevenscenes.py)."""
    from zipmvs_ros.data.sevenscenes import load_view_set, open_sequence

    root = shared_data / "sevenscenes_seq"
    if not root.exists():
        pytest.skip("sevenscenes_seq is not in ../shared/data")
    m = _shipped_metrics(load_view_set(open_sequence(root), SEVENSCENES_POSITION, VIEWS))
    assert m["abs_rel"] <= SEVENSCENES_MAX_ABS_REL, f"abs rel {m['abs_rel']:.3f}"
    assert m["within_5pct"] >= SEVENSCENES_MIN_WITHIN_5PCT, f"within 5 % {m['within_5pct']:.3f}"
