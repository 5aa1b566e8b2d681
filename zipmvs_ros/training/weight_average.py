"""Interpolating two checkpoints of the same architecture (weight-space ensembling).

theta = (1 - alpha) * theta_a + alpha * theta_b for every floating-point tensor (BatchNorm
running statistics included, which are then best re-estimated); integer buffers (BatchNorm's
batch counters) are taken from ``b``. For a fine-tuned model ``b`` and its starting point ``a``
this trades what fine-tuning gained on the new data against what it lost on the old (Wortsman
et al., "Robust fine-tuning of zero-shot models", CVPR 2022). :class:`WeightEma` keeps an
exponential moving average of the weights during training instead.
"""
from __future__ import annotations

import copy

import torch

from zipmvs_ros.errors import CheckpointError, ConfigError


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


class WeightEma:
    """An exponential moving average of a model's parameters during training, kept in a copy of
    the model: after every optimiser step ``theta_ema = decay * theta_ema + (1 - decay) * theta``
    (the average covers about 1 / (1 - decay) steps). It starts from the model as given (the run's
    initial or resumed weights). Buffers (BatchNorm's running statistics) are copied from the
    model at each update; validation re-estimates them for the averaged weights anyway.

    Args:
        model: the model being trained (not modified).
        decay: in (0, 1).

    Raises:
        ConfigError: ``decay`` outside (0, 1).
    """

    def __init__(self, model: torch.nn.Module, decay: float) -> None:
        if not 0.0 < decay < 1.0:
            raise ConfigError(f"EMA decay must be in (0, 1), got {decay}")
        self.decay = decay
        self.model = copy.deepcopy(model)
        for p in self.model.parameters():
            p.requires_grad_(False)

    @torch.no_grad()
    def update(self, model: torch.nn.Module) -> None:
        """One averaging step from ``model``'s current weights."""
        for avg, cur in zip(self.model.parameters(), model.parameters()):
            avg.mul_(self.decay).add_(cur.detach(), alpha=1.0 - self.decay)
        for avg, cur in zip(self.model.buffers(), model.buffers()):
            avg.copy_(cur)

    def state_dict(self) -> dict[str, torch.Tensor]:
        """The averaged model's state (for the checkpoint)."""
        return self.model.state_dict()

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        """Restore an average saved by :meth:`state_dict`."""
        self.model.load_state_dict(state, strict=True)
