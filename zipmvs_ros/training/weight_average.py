"""Interpolating two checkpoints of the same architecture (weight-space ensembling).

theta = (1 - alpha) * theta_a + alpha * theta_b for every floating-point tensor (BatchNorm
running statistics included, which are then best re-estimated); integer buffers (BatchNorm's
batch counters) are taken from ``b``. For a fine-tuned model ``b`` and its starting point ``a``
this trades what fine-tuning gained on the new data against what it lost on the old (Wortsman
et al., "Robust fine-tuning of zero-shot models", CVPR 2022).
"""
from __future__ import annotations

import torch

from zipmvs_ros.errors import CheckpointError


def interpolate_state(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor], alpha: float) -> dict[str, torch.Tensor]:
    """(1 - alpha) * a + alpha * b for float tensors; ``b``'s value for the others.

    Raises:
        CheckpointError: the two states do not have the same keys and shapes.
    """
    if set(a) != set(b):
        raise CheckpointError(f"states differ in keys: {sorted(set(a) ^ set(b))[:3]}")
    if not 0.0 <= alpha <= 1.0:
        raise CheckpointError(f"alpha must be in [0, 1], got {alpha}")
    out = {}
    for key, vb in b.items():
        va = a[key]
        if va.shape != vb.shape:
            raise CheckpointError(f"{key}: shapes {tuple(va.shape)} and {tuple(vb.shape)} differ")
        out[key] = torch.lerp(va.float(), vb.float(), alpha).to(vb.dtype) if vb.is_floating_point() else vb.clone()
    return out


def average_states(states: list[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """Uniform average of several states of one architecture (a "weight soup", Wortsman et al.,
    ICML 2022) for float tensors (a running mean of float32 lerps); the last state's value for the
    others.

    Raises:
        CheckpointError: no states, or states that differ in keys or shapes.
    """
    if not states:
        raise CheckpointError("average_states needs at least one state")
    out = dict(states[0])
    for n, state in enumerate(states[1:], start=2):
        out = interpolate_state(out, state, 1.0 / n)  # running mean: checks keys and shapes too
    return out
