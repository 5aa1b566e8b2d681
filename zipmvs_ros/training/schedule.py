"""The paper's learning-rate schedule, scaled to an iteration budget.

The paper trains 24 epochs with Adam at 1e-3 and divides the rate by 1.5 after epochs
12, 14, 16, 18, 20 and 22. Here an "epoch" is total_steps / 24 iterations, so the decays happen
at the same fractions of training: 12/24, 14/24, ..., 22/24.
"""
from __future__ import annotations

PAPER_EPOCHS = 24
PAPER_MILESTONES = (12, 14, 16, 18, 20, 22)
PAPER_GAMMA = 1.0 / 1.5


def milestones(total_steps: int) -> list[int]:
    """Iteration indices where the rate is divided by 1.5."""
    return [round(total_steps * m / PAPER_EPOCHS) for m in PAPER_MILESTONES]


def learning_rate(step: int, total_steps: int, base_lr: float = 1e-3) -> float:
    """Rate at iteration ``step`` (0-based) under the scaled paper schedule."""
    decays = sum(1 for m in milestones(total_steps) if step >= m)
    return base_lr * PAPER_GAMMA**decays
