"""Training loss: masked relative depth error on every level, the speculative depths and the output.

Each term is the mean over valid pixels of |d - d_gt| / d_gt (the relative error that the
evaluation reports), with the ground truth brought to the term's resolution by nearest
sampling. Weights per term are in ``LossWeights``.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch.nn import functional as F

from zipmvs_ros.errors import ConfigError
from zipmvs_ros.model.zipmvs import ZipMVSOutput


@dataclass(frozen=True)
class LossWeights:
    """Weight of each supervised depth map."""

    level3: float = 0.5
    level2: float = 1.0
    level1: float = 1.0
    speculative2: float = 0.5
    speculative1: float = 0.5
    refined: float = 2.0
    #: GDS candidates: relative L1 of the best of the K direction candidates per pixel
    #: (winner-takes-all), and cross-entropy of the direction scores against that winner
    #: (0: off, the default; zipmvs-train --gds-choice-loss sets 0.5 and 0.1).
    speculative_best: float = 0.0
    speculative_choice: float = 0.0
    #: Levels 2 and 1: cross-entropy of the probabilities over the five hypotheses against the
    #: split of GT between its two bracketing hypotheses (:func:`slot_cross_entropy`; 0: off, the
    #: default; zipmvs-train --slot-loss W sets both).
    slot2: float = 0.0
    slot1: float = 0.0
    #: > 0: the level-1 and refined depth terms leave out pixels whose relative error is at least
    #: this (a truncated L1: their gradient is 0, they still count in the mean's denominator), so
    #: the precision stages learn from the pixels they can make precise rather than from gross
    #: errors the coarse levels made (0: off, the paper's loss).
    fine_inlier_band: float = 0.0
    #: True: the level-1 and refined depth terms leave out pixels whose GT lies outside level 1's
    #: hypothesis span (:func:`reachable_at_level1`): the coarse levels' gross errors, which level
    #: 1 cannot reach, rather than, as the band does, every pixel the network currently gets wrong
    #: (the band also drops the pixels level 1 should learn to recover from an off centre).
    fine_reachable_only: bool = False


#: The :class:`LossWeights` fields that weight a relative-L1 depth term (zipmvs-train
#: --loss-weights reweights these; the other fields have their own flags).
DEPTH_TERMS: tuple[str, ...] = ("level3", "level2", "level1", "speculative2", "speculative1", "refined")

def _gt_at(depth_gt: torch.Tensor, mask: torch.Tensor, size: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """Nearest-resample GT (B, H, W) and its mask to ``size``. Returns (B, 1, h, w) each."""
    gt = depth_gt.unsqueeze(1)
    m = mask.unsqueeze(1).float()
    if tuple(gt.shape[2:]) != tuple(size):
        gt = F.interpolate(gt, size=size, mode="nearest")
        m = F.interpolate(m, size=size, mode="nearest")
    return gt, m > 0.5


def relative_l1(pred: torch.Tensor, depth_gt: torch.Tensor, mask: torch.Tensor, band: float = 0.0,
                keep: torch.Tensor | None = None) -> torch.Tensor:
    """Mean |pred - gt| / gt over valid pixels; with ``band`` > 0 the pixels whose relative
    error is at least ``band`` contribute 0, and so do the pixels where ``keep`` is False (both
    still counted in the mean). pred (B, 1, h, w); depth_gt, mask (B, H, W); keep (B, 1, h, w)
    bool or None."""
    gt, m = _gt_at(depth_gt, mask, tuple(pred.shape[2:]))
    if not bool(m.any()):
        return pred.sum() * 0.0
    err = (pred - gt).abs() / gt.clamp_min(1e-6)
    if keep is not None:
        if keep.shape != err.shape:
            raise ConfigError(f"keep mask {tuple(keep.shape)} does not match the prediction {tuple(err.shape)}")
        err = torch.where(keep, err, torch.zeros_like(err))
    err = err[m]
    if band > 0:
        err = torch.where(err.detach() < band, err, torch.zeros_like(err))
    return err.mean()


def reachable_at_level1(output: ZipMVSOutput, depth_gt: torch.Tensor, mask: torch.Tensor,
                        size: tuple[int, int]) -> torch.Tensor:
    """Pixels whose GT lies inside level 1's hypothesis span (lowest to highest of its sorted
    depths), at ``size`` (level 1's own or the input's; the span is nearest-upsampled).

    Args:
        output: network output; depth_gt, mask: (B, H, W).
    Returns:
        (B, 1, *size) bool, no gradient.
    """
    hyp = output.levels[1].hypotheses.detach()
    lo, hi = hyp[:, :1], hyp[:, -1:]
    if tuple(lo.shape[2:]) != tuple(size):
        lo = F.interpolate(lo, size=size, mode="nearest")
        hi = F.interpolate(hi, size=size, mode="nearest")
    gt, _ = _gt_at(depth_gt, mask, size)
    return (gt >= lo) & (gt <= hi)


def speculation_terms(
    candidates: torch.Tensor, probability: torch.Tensor, depth_gt: torch.Tensor, mask: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Multiple-choice losses of GDS's K candidates.

    The speculated depth alone is supervised through a straight-through soft-argmax, which
    pulls every candidate towards the same value: the candidates then collapse onto the input
    depth. Supervising only the best candidate per pixel lets the directions specialise, and
    the cross-entropy teaches the direction scores to pick it.

    Args:
        candidates, probability: (B, K, h, w) candidate depths and direction probabilities.
        depth_gt, mask: (B, H, W) GT at the input resolution and its validity.

    Returns:
        (mean relative error of the best candidate, mean cross-entropy of the choice).
    """
    gt, m = _gt_at(depth_gt, mask, tuple(candidates.shape[2:]))
    if not bool(m.any()):
        zero = candidates.sum() * 0.0
        return zero, zero
    err = (candidates - gt).abs() / gt.clamp_min(1e-6)  # (B, K, h, w)
    best_err, best = err.min(dim=1, keepdim=True)
    log_p = torch.log(probability.clamp_min(1e-8))
    choice = -torch.gather(log_p, 1, best)
    return best_err[m].mean(), choice[m].mean()


def slot_target(hypotheses: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """The probabilities over sorted hypotheses whose expectation is ``gt``, on its two neighbours.

    GT between hypotheses j and j+1 gets (1 - t, t) there, t = (gt - d_j) / (d_{j+1} - d_j); GT
    outside the hypotheses gets all of it on the nearer end one.

    Args:
        hypotheses: (B, D, h, w) depths sorted increasing along D.
        gt: (B, 1, h, w) GT depth.

    Returns:
        (B, D, h, w) target probabilities (each pixel sums to 1).
    """
    d = hypotheses.shape[1]
    upper = torch.searchsorted(hypotheses.permute(0, 2, 3, 1).contiguous(),
                               gt.permute(0, 2, 3, 1).contiguous()).permute(0, 3, 1, 2)  # (B, 1, h, w) in [0, D]
    hi = upper.clamp(1, d - 1)
    lo = hi - 1
    d_lo, d_hi = hypotheses.gather(1, lo), hypotheses.gather(1, hi)
    t = ((gt - d_lo) / (d_hi - d_lo).clamp_min(1e-12)).clamp(0.0, 1.0)
    target = torch.zeros_like(hypotheses)
    target.scatter_add_(1, lo, 1.0 - t)
    target.scatter_add_(1, hi, t)
    return target


def slot_cross_entropy(probability: torch.Tensor, hypotheses: torch.Tensor, depth_gt: torch.Tensor,
                       mask: torch.Tensor) -> torch.Tensor:
    """Mean cross-entropy of a level's probabilities against :func:`slot_target` over valid pixels.

    The relative-L1 terms only see the regressed expectation, which a network can match on average
    with a fixed blend of slots whatever the cost says (docs/precision.md); this term asks for the
    mass where GT is. The hypotheses are taken as given (no gradient through the target).

    Args:
        probability, hypotheses: (B, D, h, w); depth_gt, mask: (B, H, W).
    """
    gt, m = _gt_at(depth_gt, mask, tuple(probability.shape[2:]))
    if not bool(m.any()):
        return probability.sum() * 0.0
    target = slot_target(hypotheses.detach(), gt)
    ce = -(target * torch.log(probability.clamp_min(1e-8))).sum(dim=1, keepdim=True)
    return ce[m].mean()


def zipmvs_loss(
    output: ZipMVSOutput, depth_gt: torch.Tensor, mask: torch.Tensor, weights: LossWeights | None = None
) -> tuple[torch.Tensor, dict[str, float]]:
    """Total weighted loss and each term's value (floats, for logging).

    Args:
        output: network output in training mode.
        depth_gt: (B, H, W) ground-truth z-depth at the input resolution (any value where invalid).
        mask: (B, H, W) bool, valid GT pixels.
    """
    w = weights or LossWeights()
    level1_keep = refined_keep = None
    if w.fine_reachable_only:
        level1_keep = reachable_at_level1(output, depth_gt, mask, tuple(output.levels[1].depth.shape[2:]))
        refined_keep = reachable_at_level1(output, depth_gt, mask, tuple(output.depth.shape[2:]))
    terms: dict[str, tuple[float, torch.Tensor]] = {
        "level3": (w.level3, relative_l1(output.levels[3].depth, depth_gt, mask)),
        "level2": (w.level2, relative_l1(output.levels[2].depth, depth_gt, mask)),
        "level1": (w.level1, relative_l1(output.levels[1].depth, depth_gt, mask, w.fine_inlier_band, level1_keep)),
        "refined": (w.refined, relative_l1(output.depth, depth_gt, mask, w.fine_inlier_band, refined_keep)),
    }
    for level, weight in ((2, w.speculative2), (1, w.speculative1)):
        lvl = output.levels[level]
        if lvl.speculative is not None:
            terms[f"speculative{level}"] = (weight, relative_l1(lvl.speculative, depth_gt, mask))
        wta_on = w.speculative_best > 0 or w.speculative_choice > 0
        if wta_on and lvl.speculative_candidates is not None and lvl.speculative_probability is not None:
            best, choice = speculation_terms(lvl.speculative_candidates, lvl.speculative_probability, depth_gt, mask)
            terms[f"speculative{level}_best"] = (w.speculative_best, best)
            terms[f"speculative{level}_choice"] = (w.speculative_choice, choice)
    for level, weight in ((2, w.slot2), (1, w.slot1)):
        if weight > 0:
            lvl = output.levels[level]
            terms[f"slot{level}"] = (weight, slot_cross_entropy(lvl.probability, lvl.hypotheses, depth_gt, mask))
    total = sum(weight * value for weight, value in terms.values())
    return total, {name: float(value.detach()) for name, (_, value) in terms.items()}
