"""Training loss: masked relative depth error on every level, the speculative depths and the output.

Each term is the mean over valid pixels of |d - d_gt| / d_gt (the relative error that the
evaluation reports), with the ground truth brought to the term's resolution by nearest
sampling. Weights per term are in ``LossWeights``.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch.nn import functional as F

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


def _gt_at(depth_gt: torch.Tensor, mask: torch.Tensor, size: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """Nearest-resample GT (B, H, W) and its mask to ``size``. Returns (B, 1, h, w) each."""
    gt = depth_gt.unsqueeze(1)
    m = mask.unsqueeze(1).float()
    if tuple(gt.shape[2:]) != tuple(size):
        gt = F.interpolate(gt, size=size, mode="nearest")
        m = F.interpolate(m, size=size, mode="nearest")
    return gt, m > 0.5


def relative_l1(pred: torch.Tensor, depth_gt: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean |pred - gt| / gt over valid pixels. pred (B, 1, h, w); depth_gt, mask (B, H, W)."""
    gt, m = _gt_at(depth_gt, mask, tuple(pred.shape[2:]))
    if not bool(m.any()):
        return pred.sum() * 0.0
    err = (pred - gt).abs() / gt.clamp_min(1e-6)
    return err[m].mean()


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
    terms: dict[str, tuple[float, torch.Tensor]] = {
        "level3": (w.level3, relative_l1(output.levels[3].depth, depth_gt, mask)),
        "level2": (w.level2, relative_l1(output.levels[2].depth, depth_gt, mask)),
        "level1": (w.level1, relative_l1(output.levels[1].depth, depth_gt, mask)),
        "refined": (w.refined, relative_l1(output.depth, depth_gt, mask)),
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
    total = sum(weight * value for weight, value in terms.values())
    return total, {name: float(value.detach()) for name, (_, value) in terms.items()}
