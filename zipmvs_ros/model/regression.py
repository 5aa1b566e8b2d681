"""Probability volume -> depth and confidence."""
from __future__ import annotations

import torch


def regress_depth(probability: torch.Tensor, hypotheses: torch.Tensor) -> torch.Tensor:
    """D(p) = sum_j d_j P(p, j). Args: probability, hypotheses (B, D, H, W). Returns (B, 1, H, W)."""
    return (probability * hypotheses).sum(dim=1, keepdim=True)


def hypothesis_confidence(
    probability: torch.Tensor, hypotheses: torch.Tensor, depth: torch.Tensor, neighbours: int = 3
) -> torch.Tensor:
    """Summed probability of the ``neighbours`` hypotheses closest to the regressed depth.

    Hypotheses are unevenly spaced at levels 2 and 1, so "closest" is by depth distance, not
    by index.

    Args:
        probability, hypotheses: (B, D, H, W); depth: (B, 1, H, W).

    Returns:
        (B, 1, H, W) confidence in [0, 1].
    """
    k = min(neighbours, probability.shape[1])
    idx = (hypotheses - depth).abs().topk(k, dim=1, largest=False).indices
    return probability.gather(1, idx).sum(dim=1, keepdim=True).clamp(0.0, 1.0)
