"""Memory model of a ZipMVS forward and the planner that honours ``max_memory_mb``.

The peak of a forward is modelled as linear in the number of input pixels P = H * W:

    peak_MB = a * P + b * P * (N - 1) + c

``a`` covers everything that scales with the reference image (pyramid activations, cost volumes,
regularisers, refinement), ``b`` the source features the "cache" mode keeps (zero in
"recompute" mode) and ``c`` a constant. Coefficients are fitted by least squares to measured
peaks (core.memory_probe) for one (device type, dtype, source_features) key. The package ships
coefficients measured on this project's CPU (memory_calibration.json, written by
``zipmvs-bench --calibrate``); on another device ``calibrate`` measures them on start-up.
"""
from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
import torch

from zipmvs_ros.errors import ConfigError, MemoryBudgetError
from zipmvs_ros.core.memory_probe import measure_peak

LOG = logging.getLogger(__name__)
CALIBRATION_FILE = "memory_calibration.json"
#: Inference sizes are multiples of this (keeps every pyramid level aligned).
SIZE_STEP = 8
#: Smallest inference size (short side) the planner will consider.
MIN_SHORT_SIDE = 64


@dataclass(frozen=True)
class MemoryCoefficients:
    """peak_MB = a * P + b * P * (N - 1) + c for P = H * W pixels, N views."""

    a: float
    b: float
    c: float

    def predict_mb(self, hw: tuple[int, int], n_views: int) -> float:
        pixels = float(hw[0] * hw[1])
        return self.a * pixels + self.b * pixels * (n_views - 1) + self.c


def calibration_key(
    device: str | torch.device, dtype: str, source_features: str, backend: str = "torch", kernels: bool = False
) -> str:
    """Key of a coefficient set: 'cpu/fp32/cache' (torch with standard ops), 'cpu/fp32/cache/kernels'
    (torch with the fused CPU kernels, model/cpu_kernels.py, whose peaks are lower) or
    'cpu/fp32/cache/onnxruntime'."""
    key = f"{torch.device(device).type}/{dtype}/{source_features}"
    if backend != "torch":
        return f"{key}/{backend}"
    return f"{key}/kernels" if kernels else key


def fit_coefficients(samples: Sequence[tuple[int, int, int, float]]) -> MemoryCoefficients:
    """Least-squares fit from (H, W, N, measured_MB) samples; needs two sizes (and two N for b)."""
    if len(samples) < 2:
        raise ConfigError("need at least two measurements to fit the memory model")
    rows = np.array([[h * w, h * w * (n - 1), 1.0] for h, w, n, _ in samples], dtype=np.float64)
    y = np.array([m for *_, m in samples], dtype=np.float64)
    vary_n = len({n for _, _, n, _ in samples}) > 1
    if not vary_n:
        rows = rows[:, [0, 2]]
    coef, *_ = np.linalg.lstsq(rows, y, rcond=None)
    if vary_n:
        a, b, c = coef
    else:
        a, c = coef
        b = 0.0
    return MemoryCoefficients(float(a), float(max(b, 0.0)), float(c))


def coefficients_for(
    device: str | torch.device, dtype: str, source_features: str, backend: str = "torch", kernels: bool = False
) -> MemoryCoefficients | None:
    """The shipped coefficients for this configuration; for the kernel path without its own entry,
    those of the standard ops (which peak higher: the cap then errs on the safe side)."""
    coef = load_shipped_coefficients(calibration_key(device, dtype, source_features, backend, kernels))
    if coef is None and kernels:
        coef = load_shipped_coefficients(calibration_key(device, dtype, source_features, backend))
    return coef


def load_shipped_coefficients(key: str, path: str | Path | None = None) -> MemoryCoefficients | None:
    """Coefficients for ``key`` from the shipped (or given) calibration file, None if absent."""
    if path is None:
        path = Path(str(resources.files("zipmvs_ros.core") / CALIBRATION_FILE))
    path = Path(path)
    if not path.is_file():
        return None
    table = json.loads(path.read_text())
    entry = table.get(key)
    if entry is None:
        return None
    return MemoryCoefficients(float(entry["a"]), float(entry["b"]), float(entry["c"]))


def candidate_sizes(image_hw: tuple[int, int], max_dim: int | None = None) -> list[tuple[int, int]]:
    """Inference sizes with the image's aspect ratio, largest first, multiples of SIZE_STEP.

    The largest is the image itself (rounded down to SIZE_STEP) or capped at ``max_dim`` on the
    long side; then scales shrink by 1/8 steps down to MIN_SHORT_SIDE on the short side.
    """
    h, w = image_hw
    top = 1.0 if max_dim is None else min(1.0, max_dim / max(h, w))
    sizes: list[tuple[int, int]] = []
    scale = top
    while True:
        hh = max(SIZE_STEP, int(h * scale) // SIZE_STEP * SIZE_STEP)
        ww = max(SIZE_STEP, int(w * scale) // SIZE_STEP * SIZE_STEP)
        if min(hh, ww) < MIN_SHORT_SIDE and sizes:
            break
        if not sizes or sizes[-1] != (hh, ww):
            sizes.append((hh, ww))
        if min(hh, ww) <= MIN_SHORT_SIDE:
            break
        scale *= 0.875
    return sizes


class MemoryPlanner:
    """Picks the largest inference size whose predicted peak fits a budget."""

    def __init__(self, coefficients: MemoryCoefficients, max_memory_mb: float | None, headroom: float = 0.9) -> None:
        if max_memory_mb is not None and not max_memory_mb > 0:
            raise ConfigError(f"max_memory_mb must be positive, got {max_memory_mb}")
        if not 0 < headroom <= 1:
            raise ConfigError("headroom must be in (0, 1]")
        self.coefficients = coefficients
        self.max_memory_mb = max_memory_mb
        self.headroom = headroom

    def predict_mb(self, hw: tuple[int, int], n_views: int) -> float:
        return self.coefficients.predict_mb(hw, n_views)

    def plan(self, image_hw: tuple[int, int], n_views: int, max_dim: int | None = None) -> tuple[int, int]:
        """Largest candidate size that fits; MemoryBudgetError when even the smallest does not."""
        sizes = candidate_sizes(image_hw, max_dim)
        if self.max_memory_mb is None:
            return sizes[0]
        budget = self.max_memory_mb * self.headroom
        for hw in sizes:
            if self.predict_mb(hw, n_views) <= budget:
                return hw
        smallest = sizes[-1]
        raise MemoryBudgetError(
            f"max_memory_mb={self.max_memory_mb:g} is too small: even {smallest[0]}x{smallest[1]} with "
            f"{n_views} views needs about {self.predict_mb(smallest, n_views):.3g} MB > {budget:.3g} MB (the "
            f"planner keeps {100 * (1 - self.headroom):.0f}% headroom); raise max_memory_mb to at least "
            f"{self.predict_mb(smallest, n_views) / self.headroom:.3g} or use fewer views"
        )


def measure_forward_mb(
    model: torch.nn.Module, hw: tuple[int, int], n_views: int, device: torch.device, dtype: str = "fp32"
) -> float:
    """Measured peak MB of one inference forward on synthetic input of size ``hw``."""
    from zipmvs_ros.model.inference import predict

    h, w = hw
    images = torch.rand(1, n_views, 3, h, w, device=device)
    K = torch.tensor([[0.9 * w, 0.0, w / 2], [0.0, 0.9 * w, h / 2], [0.0, 0.0, 1.0]], device=device)
    intrinsics = K.expand(1, n_views, 3, 3).clone()
    poses = torch.eye(4, dtype=torch.float64, device=device).expand(1, n_views, 4, 4).clone()
    for i in range(n_views):
        poses[0, i, 0, 3] = 0.05 * i
    d_min = torch.tensor([1.0], device=device)
    d_max = torch.tensor([10.0], device=device)
    predict(model, images, intrinsics, poses, d_min, d_max, dtype)  # warm-up (allocator, kernels)
    _, peak = measure_peak(lambda: predict(model, images, intrinsics, poses, d_min, d_max, dtype), device)
    return peak.torch_mb


def calibrate(
    model: torch.nn.Module,
    device: torch.device | str,
    dtype: str = "fp32",
    sizes: Iterable[tuple[int, int]] = ((96, 128), (160, 224)),
    views: Iterable[int] = (2, 4),
) -> tuple[MemoryCoefficients, list[tuple[int, int, int, float]]]:
    """Measure small forwards on ``device`` and fit the coefficients. Returns (coef, samples)."""
    device = torch.device(device)
    samples = [(h, w, n, measure_forward_mb(model, (h, w), n, device, dtype)) for h, w in sizes for n in views]
    coef = fit_coefficients(samples)
    LOG.info("memory model on %s/%s: a=%.3g MB/px b=%.3g MB/px/src c=%.1f MB", device.type, dtype, coef.a, coef.b, coef.c)
    return coef, samples


def relative_error(predicted: float, measured: float) -> float:
    """(predicted - measured) / measured, NaN for a zero measurement."""
    return (predicted - measured) / measured if measured else math.nan
