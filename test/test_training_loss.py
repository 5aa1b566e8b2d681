"""The slot cross-entropy of training/loss.py: its target and its value (the relative-L1 terms are
tested with the trainer)."""
from __future__ import annotations

import pytest
import torch

from zipmvs_ros.training.loss import LossWeights, slot_cross_entropy, slot_target


def test_slot_target_splits_gt_between_its_two_bracketing_hypotheses() -> None:
    hyp = torch.tensor([1.0, 2.0, 4.0, 5.0, 8.0]).view(1, 5, 1, 1).repeat(1, 1, 1, 4)
    gt = torch.tensor([3.0, 2.0, 0.5, 9.0]).view(1, 1, 1, 4)
    target = slot_target(hyp, gt)
    assert torch.allclose(target.sum(dim=1), torch.ones(1, 1, 4))
    # Its expectation is GT wherever GT lies inside the hypotheses.
    assert torch.allclose((target * hyp).sum(dim=1)[0, 0, :2], torch.tensor([3.0, 2.0]))
    assert target[0, :, 0, 0].tolist() == pytest.approx([0.0, 0.5, 0.5, 0.0, 0.0])
    assert target[0, 0, 0, 2] == 1.0 and target[0, 4, 0, 3] == 1.0  # outside: the nearer end


def test_slot_cross_entropy_is_lowest_with_the_mass_at_gt_and_ignores_invalid_pixels() -> None:
    hyp = torch.tensor([1.0, 2.0, 3.0, 4.0, 5.0]).view(1, 5, 1, 1).repeat(1, 1, 2, 2)
    gt = torch.full((1, 2, 2), 3.0)
    mask = torch.ones(1, 2, 2, dtype=torch.bool)
    at_gt = torch.full((1, 5, 2, 2), 0.01)
    at_gt[:, 2] = 0.96
    prior = torch.full((1, 5, 2, 2), 0.01)
    prior[:, 3] = 0.96  # the right expectation could still be reached by blending; the mass is elsewhere
    assert slot_cross_entropy(at_gt, hyp, gt, mask) < slot_cross_entropy(prior, hyp, gt, mask)
    none = torch.zeros_like(mask)
    assert float(slot_cross_entropy(prior, hyp, gt, none)) == 0.0
    # The term is off by default and appears only with a weight.
    assert LossWeights().slot1 == 0.0 and LossWeights().slot2 == 0.0


def test_depth_terms_are_loss_weight_fields() -> None:
    """--loss-weights names LossWeights fields: each of DEPTH_TERMS is one, with a float default."""
    from dataclasses import fields

    from zipmvs_ros.training.loss import DEPTH_TERMS, LossWeights

    defaults = {f.name: f.default for f in fields(LossWeights)}
    assert DEPTH_TERMS and set(DEPTH_TERMS) <= set(defaults)
    assert all(isinstance(defaults[name], float) and defaults[name] > 0 for name in DEPTH_TERMS)


def test_truncated_relative_l1_drops_gross_errors_from_the_gradient() -> None:
    """With a band, pixels at or beyond it add nothing (value or gradient) but still count in the
    mean; without one it is the plain mean relative error."""
    import torch

    from zipmvs_ros.training.loss import relative_l1

    gt = torch.full((1, 1, 2), 2.0)
    mask = torch.ones(1, 1, 2, dtype=torch.bool)
    pred = torch.tensor([[[[2.02, 3.0]]]], requires_grad=True)  # 1 % and 50 % off
    plain = relative_l1(pred, gt, mask)
    assert float(plain.detach()) == pytest.approx((0.01 + 0.5) / 2)
    banded = relative_l1(pred, gt, mask, band=0.1)
    assert float(banded.detach()) == pytest.approx(0.01 / 2)
    banded.backward()
    assert pred.grad[0, 0, 0, 0] > 0 and pred.grad[0, 0, 0, 1] == 0


def _fake_output(level1_depth: torch.Tensor, hypotheses: torch.Tensor, refined: torch.Tensor):
    """A ZipMVSOutput with every level's depth equal to ``level1_depth`` (level-1 size) and the
    given level-1 hypotheses; only what zipmvs_loss reads."""
    from zipmvs_ros.model.zipmvs import LevelOutput, ZipMVSOutput

    def level(depth: torch.Tensor, hyp: torch.Tensor) -> LevelOutput:
        return LevelOutput(depth=depth, confidence=torch.ones_like(depth), hypotheses=hyp,
                           probability=torch.full_like(hyp, 1.0 / hyp.shape[1]))

    return ZipMVSOutput(depth=refined, confidence=torch.ones_like(refined),
                        levels={3: level(level1_depth.detach(), hypotheses), 2: level(level1_depth.detach(), hypotheses),
                                1: level(level1_depth, hypotheses)})


def test_relative_l1_keep_mask_zeroes_left_out_pixels_and_checks_its_shape() -> None:
    from zipmvs_ros.errors import ConfigError
    from zipmvs_ros.training.loss import relative_l1

    gt = torch.full((1, 1, 2), 2.0)
    mask = torch.ones(1, 1, 2, dtype=torch.bool)
    pred = torch.tensor([[[[2.02, 3.0]]]], requires_grad=True)
    keep = torch.tensor([[[[False, True]]]])
    kept = relative_l1(pred, gt, mask, keep=keep)
    assert float(kept.detach()) == pytest.approx(0.5 / 2)  # the left-out pixel still counts in the mean
    kept.backward()
    assert pred.grad[0, 0, 0, 0] == 0 and pred.grad[0, 0, 0, 1] > 0
    with pytest.raises(ConfigError, match="keep mask"):
        relative_l1(pred, gt, mask, keep=torch.ones(1, 1, 1, 1, dtype=torch.bool))


def test_reachable_only_drops_pixels_outside_level1s_span_and_keeps_large_reachable_errors() -> None:
    """Level 1 at 1x4, the input at 2x8. Pixel 0: GT inside the span, prediction 8 % off (the band
    0.05 would drop it; reachable-only keeps it). Pixel 1: GT outside the span (dropped). Pixels 2
    and 3: inside, 1 % off."""
    from zipmvs_ros.training.loss import reachable_at_level1, zipmvs_loss

    hyp = torch.tensor([1.8, 1.9, 2.0, 2.1, 2.2]).view(1, 5, 1, 1).repeat(1, 1, 1, 4)
    gt_full = torch.full((1, 2, 8), 2.0)
    gt_full[:, :, 2:4] = 3.0  # level-1 pixel 1
    mask = torch.ones(1, 2, 8, dtype=torch.bool)
    level1 = torch.tensor([[[[2.16, 2.2, 2.02, 2.02]]]], requires_grad=True)
    refined = torch.nn.functional.interpolate(level1, size=(2, 8), mode="nearest")

    keep1 = reachable_at_level1(_fake_output(level1, hyp, refined), gt_full, mask, (1, 4))
    assert keep1[0, 0, 0].tolist() == [True, False, True, True]
    keep_full = reachable_at_level1(_fake_output(level1, hyp, refined), gt_full, mask, (2, 8))
    assert keep_full.shape == (1, 1, 2, 8) and not bool(keep_full[..., 2:4].any()) and bool(keep_full[..., :2].all())

    only_l1 = {name: 0.0 for name in ("level3", "level2", "refined", "speculative2", "speculative1")}
    reach = LossWeights(fine_reachable_only=True, **only_l1)
    band = LossWeights(fine_inlier_band=0.05, **only_l1)
    grads = {}
    for name, weights in (("reach", reach), ("band", band)):
        level1.grad = None
        total, _ = zipmvs_loss(_fake_output(level1, hyp, refined), gt_full, mask, weights)
        total.backward()
        grads[name] = level1.grad[0, 0, 0].clone()
    assert grads["reach"][0] > 0 and grads["reach"][1] == 0 and bool((grads["reach"][2:] > 0).all())
    assert grads["band"][0] == 0 and grads["band"][1] == 0  # the band drops the reachable 8 % pixel too
    assert LossWeights().fine_reachable_only is False
