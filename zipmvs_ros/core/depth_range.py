"""Depth search range for each inference: fixed from parameters, or estimated from past depth maps.

Two modes:

* ``"fixed"``: every inference searches ``[depth_min, depth_max]`` from the parameters.
* ``"auto"``: ``[depth_min, depth_max]`` is the outer envelope and the starting range; after each
  depth map, the ``low_percentile`` / ``high_percentile`` of its valid, confident depths
  (``confidence > min_confidence``, at least ``min_valid_pixels`` of them) are stored in a history of
  the last ``history`` maps. The range used next is

      d_min = max(envelope_min, min(lows)  * (1 - margin))
      d_max = min(envelope_max, max(highs) * (1 + margin))

  so a scene that moves closer or further than the last maps saw is still covered by the margin.
  When the true scene is beyond the current range, the network's depths pile up at the range's end;
  that end then moves out by the margin at every new map until the scene is covered again (it never
  leaves the envelope). Maps with too few valid pixels leave the history unchanged. A range
  narrower than ``min_ratio`` (``d_max / d_min``) is widened around its geometric centre.

The median of the last map's valid depths is also kept (:attr:`DepthRangeEstimator.scene_depth`):
the keyframe buffer uses it to measure translation relative to the scene.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from zipmvs_ros.errors import ConfigError, InputError

FIXED = "fixed"
AUTO = "auto"
MODES = (FIXED, AUTO)


@dataclass(frozen=True)
class DepthRangeConfig:
    """Settings of :class:`DepthRangeEstimator` (see the module docstring).

    Attributes:
        mode: "fixed" or "auto".
        depth_min: fixed range start, and the envelope's start in auto mode (> 0, scene units).
        depth_max: fixed range end / envelope end (> depth_min).
        margin: relative widening of the estimated range, in [0, 1).
        low_percentile: lower percentile of a map's valid depths, in [0, 50).
        high_percentile: upper percentile, in (50, 100].
        history: number of past maps the estimate spans (>= 1).
        min_confidence: only pixels with a confidence above this count, in [0, 1).
        min_valid_pixels: a map needs at least this many counted pixels to update the range (>= 1).
        min_ratio: smallest ``d_max / d_min`` of an estimated range (> 1).
    """

    mode: str = FIXED
    depth_min: float = 0.5
    depth_max: float = 10.0
    margin: float = 0.2
    low_percentile: float = 2.0
    high_percentile: float = 98.0
    history: int = 3
    min_confidence: float = 0.3
    min_valid_pixels: int = 100
    min_ratio: float = 1.2

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ConfigError(f"depth range mode must be one of {MODES}, got {self.mode!r}")
        finite = math.isfinite(self.depth_min) and math.isfinite(self.depth_max)
        if not (finite and 0 < self.depth_min < self.depth_max):
            raise ConfigError(
                f"need 0 < depth_min < depth_max (finite), got depth_min={self.depth_min}, depth_max={self.depth_max}"
            )
        if not 0.0 <= self.margin < 1.0:
            raise ConfigError(f"depth margin must be in [0, 1), got {self.margin}")
        if not 0.0 <= self.low_percentile < 50.0:
            raise ConfigError(f"low_percentile must be in [0, 50), got {self.low_percentile}")
        if not 50.0 < self.high_percentile <= 100.0:
            raise ConfigError(f"high_percentile must be in (50, 100], got {self.high_percentile}")
        if self.history < 1:
            raise ConfigError(f"depth range history must be >= 1, got {self.history}")
        if not 0.0 <= self.min_confidence < 1.0:
            raise ConfigError(f"min_confidence must be in [0, 1), got {self.min_confidence}")
        if self.min_valid_pixels < 1:
            raise ConfigError(f"min_valid_pixels must be >= 1, got {self.min_valid_pixels}")
        if not (math.isfinite(self.min_ratio) and self.min_ratio > 1.0):
            raise ConfigError(f"min_ratio must be > 1, got {self.min_ratio}")
        if self.min_ratio > self.depth_max / self.depth_min:
            raise ConfigError(
                f"min_ratio {self.min_ratio} is wider than the envelope depth_max / depth_min = "
                f"{self.depth_max / self.depth_min:.3g}"
            )


class DepthRangeEstimator:
    """Keeps the depth range of the next inference (see the module docstring). Not thread-safe."""

    def __init__(self, config: DepthRangeConfig) -> None:
        self.config = config
        self._lows: deque[float] = deque(maxlen=config.history)
        self._highs: deque[float] = deque(maxlen=config.history)
        self._scene_depth: float | None = None
        self.updates = 0

    @property
    def scene_depth(self) -> float | None:
        """Median valid depth of the last map that updated the estimate (None before any)."""
        return self._scene_depth

    def reset(self) -> None:
        """Forget every past map (the range goes back to the parameters)."""
        self._lows.clear()
        self._highs.clear()
        self._scene_depth = None

    def current(self) -> tuple[float, float]:
        """(d_min, d_max) for the next inference."""
        cfg = self.config
        if cfg.mode == FIXED or not self._lows:
            return cfg.depth_min, cfg.depth_max
        lo = max(cfg.depth_min, min(self._lows) * (1.0 - cfg.margin))
        hi = min(cfg.depth_max, max(self._highs) * (1.0 + cfg.margin))
        if hi < lo * cfg.min_ratio:
            lo, hi = self._widen(lo, hi)
        return float(lo), float(hi)

    def _widen(self, lo: float, hi: float) -> tuple[float, float]:
        """Widen [lo, hi] to ratio min_ratio around its geometric centre, shifted into the envelope."""
        cfg = self.config
        centre = math.sqrt(max(lo, 1e-12) * hi)
        half = math.sqrt(cfg.min_ratio)
        lo, hi = centre / half, centre * half
        if lo < cfg.depth_min:
            lo, hi = cfg.depth_min, cfg.depth_min * cfg.min_ratio
        elif hi > cfg.depth_max:
            lo, hi = cfg.depth_max / cfg.min_ratio, cfg.depth_max
        return lo, hi

    def update(self, depth_hw: np.ndarray, confidence_hw: np.ndarray | None = None) -> bool:
        """Take a new depth map into account.

        Args:
            depth_hw: (H, W) z-depth; NaN, Inf and values <= 0 are invalid.
            confidence_hw: (H, W) in [0, 1] or None (every valid pixel counts).

        Returns:
            True when the map had enough valid pixels and updated the estimate.
        """
        depth = np.asarray(depth_hw, dtype=np.float64)
        if depth.ndim != 2:
            raise InputError(f"depth must be (H, W), got shape {depth.shape}")
        valid = np.isfinite(depth) & (depth > 0.0)
        if confidence_hw is not None:
            conf = np.asarray(confidence_hw, dtype=np.float64)
            if conf.shape != depth.shape:
                raise InputError(f"confidence shape {conf.shape} != depth shape {depth.shape}")
            valid &= np.nan_to_num(conf, nan=0.0) > self.config.min_confidence
        values = depth[valid]
        if values.size < self.config.min_valid_pixels:
            return False
        lo, med, hi = np.percentile(values, [self.config.low_percentile, 50.0, self.config.high_percentile])
        self._lows.append(float(lo))
        self._highs.append(float(hi))
        self._scene_depth = float(med)
        self.updates += 1
        return True
