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
