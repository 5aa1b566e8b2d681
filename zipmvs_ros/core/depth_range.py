"""Depth search range for each inference: fixed, triangulated from features, or from past depth maps.

Three modes:

* ``"fixed"``: every inference searches ``[depth_min, depth_max]`` from the parameters.
* ``"auto"`` (the node's default): the range of each inference comes from features of the
  reference keyframe triangulated with its sources and the known poses
  (:mod:`zipmvs_ros.core.range_from_features`, passed to :meth:`DepthRangeEstimator.current`);
  it does not depend on the network. Sparse features can miss part of the scene (a near table
  under a textured far wall), so the near bound used is the lowest of this keyframe's, the last
  ``history`` trusted triangulated ranges' and the last maps' confident low percentiles, but not
  below ``median / max_near_ratio`` of this keyframe's points (the far bound already carries twice
  the margin). A
  triangulated range is **distrusted** (not used, and not remembered; :attr:`DepthRangeEstimator.note`
  says why) when it comes from fewer than ``trust_min_points`` points, from sources whose largest
  baseline is below ``min_baseline_ratio`` of the median (pose noise dominates: with 7-Scenes poses a
  1 cm baseline put the points at 0.3 m where the scene is at 1.5 m), or its low percentile lies
  more than ``max_near_ratio`` times nearer than its median (a few outlier points would spread
  the 48 hypotheses over a useless near range); the union of the recent ranges is used instead, or,
  with none yet, the triangulated range with its near bound raised to ``median / max_near_ratio``
  (:attr:`DepthRangeEstimator.guessed`: the node then publishes no map for that keyframe; so also
  when nothing at all is known yet and the envelope spans more than ``UNINFORMATIVE_RATIO``).
  Without a triangulated range (textureless images, no baseline) the range of the last maps is
  used, and before any map the envelope ``[depth_min, depth_max]``. Maps whose confidence
  collapsed are not used to narrow the range. The near margin of a triangulated range
  (``p_low / (1 + margin)``) is a margin in inverse depth, where the hypotheses are spaced.
* ``"maps"``: ``[depth_min, depth_max]`` is the outer envelope and the starting range; after each
  depth map, the ``low_percentile`` / ``high_percentile`` of its valid, confident depths
  (``confidence > min_confidence``, at least ``min_valid_pixels`` of them) are stored in a history of
  the last ``history`` maps. The range used next is

      d_min = max(envelope_min, min(lows)  * (1 - margin))
      d_max = min(envelope_max, max(highs) * (1 + margin))

  so a scene that moves closer or further than the last maps saw is still covered by the margin.

Saturation and collapse (``"auto"`` and ``"maps"``): :meth:`DepthRangeEstimator.update` checks each
map against the range it was estimated with. When more than ``saturation_fraction`` of its
confident pixels lie within ``saturation_band`` (relative) of a bound, the scene probably extends
beyond it: that bound is pushed out by ``1 + 2 * margin`` for the following inferences (again at
every saturated map, never beyond the envelope; the push decays back by its square root at every
map that does not saturate; with fewer than ``min_valid_pixels`` confident pixels every valid
pixel counts, since a range that misses the scene piles the depth up at a bound *and* removes the
confidence). When fewer than ``collapse_fraction`` of the valid pixels are confident, the map history is dropped and both bounds are pushed out. A range narrower than
``min_ratio`` (``d_max / d_min``) is widened around its geometric centre.

Mass *beyond* a bound does not pile up at it when the network puts the out-of-range part
elsewhere, so a map is also checked against the triangulated median of its keyframe: a median
more than ``map_disagreement`` times off (either way) marks the map ``disagrees``; it does not
enter the history and both bounds are pushed out as after a saturated map.

The median of the last map's valid depths is also kept (:attr:`DepthRangeEstimator.scene_depth`):
the keyframe buffer uses it to measure translation relative to the scene.
"""
from __future__ import annotations

import dataclasses
import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from zipmvs_ros.core.range_from_features import FeatureRange
from zipmvs_ros.errors import ConfigError, InputError

FIXED = "fixed"
AUTO = "auto"
MAPS = "maps"
MODES = (FIXED, AUTO, MAPS)
#: an envelope wider than this (depth_max / depth_min) spreads the hypotheses too thin to be a range
UNINFORMATIVE_RATIO = 100.0


@dataclass(frozen=True)
class DepthRangeConfig:
    """Settings of :class:`DepthRangeEstimator` (see the module docstring).

    Attributes:
        mode: "fixed", "auto" or "maps".
        depth_min: fixed range start, and the envelope's start otherwise (> 0, scene units).
        depth_max: fixed range end / envelope end (> depth_min).
        margin: relative widening of the estimated range, in [0, 1).
        low_percentile: lower percentile of a map's valid depths, in [0, 50).
        high_percentile: upper percentile, in (50, 100].
        history: number of past maps the estimate spans (>= 1).
        min_confidence: only pixels with a confidence above this count, in [0, 1).
        min_valid_pixels: a map needs at least this many counted pixels to update the range (>= 1).
        min_ratio: smallest ``d_max / d_min`` of an estimated range (> 1).
        saturation_band: relative distance to a bound that counts as "at the bound", in (0, 0.5).
        saturation_fraction: share of confident pixels at a bound that saturates it, in (0, 1).
        collapse_fraction: below this share of confident valid pixels a map has collapsed, in [0, 1).
        trust_min_points: fewest triangulated points of a trusted range (>= 1).
        max_near_ratio: largest median / low-percentile ratio of a trusted range (> 1).
        map_disagreement: largest factor between a map's median and the triangulated median (> 1).
        min_baseline_ratio: smallest baseline / median of a trusted range (>= 0): below, pose noise
            (a 0.1 deg rotation error moves a ray 2.6 mm at 1.5 m) dominates the depths.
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
    saturation_band: float = 0.02
    saturation_fraction: float = 0.1
    collapse_fraction: float = 0.02
    trust_min_points: int = 40
    max_near_ratio: float = 6.0
    map_disagreement: float = 1.6
    min_baseline_ratio: float = 0.04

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
        if not 0.0 < self.saturation_band < 0.5:
            raise ConfigError(f"saturation_band must be in (0, 0.5), got {self.saturation_band}")
        if not 0.0 < self.saturation_fraction < 1.0:
            raise ConfigError(f"saturation_fraction must be in (0, 1), got {self.saturation_fraction}")
        if not 0.0 <= self.collapse_fraction < 1.0:
            raise ConfigError(f"collapse_fraction must be in [0, 1), got {self.collapse_fraction}")
        if not (math.isfinite(self.min_baseline_ratio) and self.min_baseline_ratio >= 0):
            raise ConfigError(f"min_baseline_ratio must be >= 0, got {self.min_baseline_ratio}")
        if self.trust_min_points < 1:
            raise ConfigError(f"trust_min_points must be >= 1, got {self.trust_min_points}")
        for name in ("max_near_ratio", "map_disagreement"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 1.0):
                raise ConfigError(f"{name} must be > 1, got {value}")
        if self.min_ratio > self.depth_max / self.depth_min:
            raise ConfigError(
                f"min_ratio {self.min_ratio} is wider than the envelope depth_max / depth_min = "
                f"{self.depth_max / self.depth_min:.3g}"
            )


@dataclass(frozen=True)
class MapCheck:
    """What :meth:`DepthRangeEstimator.update` found in one depth map.

    Attributes:
        updated: the map had enough confident pixels and entered the history.
        confident_fraction: share of the valid pixels that are confident (NaN: no valid pixel).
        near_fraction, far_fraction: share of the confident pixels (of every valid pixel when fewer
            than ``min_valid_pixels`` are confident) at the near / far bound of the range the map was
            estimated with (NaN when that range was not given or no pixel counts).
        collapsed: ``confident_fraction`` is below ``collapse_fraction``.
        saturation_fraction: the configured threshold of ``near_fraction`` / ``far_fraction``.
        confident_only: the fractions count confident pixels only (else every valid pixel).
        median_ratio: the map's median / the triangulated median of its keyframe (NaN: not known).
        map_disagreement: the configured limit of ``median_ratio`` (either way).
    """

    updated: bool
    confident_fraction: float
    near_fraction: float
    far_fraction: float
    collapsed: bool
    saturation_fraction: float
    confident_only: bool = True
    median_ratio: float = float("nan")
    map_disagreement: float = math.inf

    @property
    def disagrees(self) -> bool:
        """The map's median is far from the triangulated one: part of the scene is outside the range
        (or the map is wrong) even if nothing piles up at a bound."""
        r = self.median_ratio
        return bool(math.isfinite(r) and (r > self.map_disagreement or r * self.map_disagreement < 1.0))

    @property
    def saturated_near(self) -> bool:
        return bool(self.near_fraction > self.saturation_fraction)

    @property
    def saturated_far(self) -> bool:
        return bool(self.far_fraction > self.saturation_fraction)

    @property
    def saturated(self) -> bool:
        """Confident depth piles up at one bound of the range (the scene reaches beyond it)."""
        return self.saturated_near or self.saturated_far


class DepthRangeEstimator:
    """Keeps the depth range of the next inference (see the module docstring). Not thread-safe."""

    def __init__(self, config: DepthRangeConfig) -> None:
        self.config = config
        self._lows: deque[float] = deque(maxlen=config.history)
        self._highs: deque[float] = deque(maxlen=config.history)
        self._scene_depth: float | None = None
        self._push_near = 1.0
        self._push_far = 1.0
        self._trusted: deque[tuple[float, float]] = deque(maxlen=config.history)
        self.updates = 0
        self.note = ""  # why the last triangulated range was distrusted ("" when it was used)
        self.distrusted = 0
        self.guessed = False  # the last range: distrusted with nothing recent to fall back on

    @property
    def scene_depth(self) -> float | None:
        """Median valid depth of the last map that updated the estimate (None before any)."""
        return self._scene_depth

    def reset(self) -> None:
        """Forget every past map (the range goes back to the parameters)."""
        self._lows.clear()
        self._highs.clear()
        self._scene_depth = None
        self._push_near = self._push_far = 1.0
        self._trusted.clear()
        self.note = ""

    def current(self, features: FeatureRange | None = None) -> tuple[float, float]:
        """(d_min, d_max) for the next inference.

        Args:
            features: the range triangulated for this inference's reference (used in "auto" mode).
        """
        cfg = self.config
        if cfg.mode == FIXED:
            return cfg.depth_min, cfg.depth_max
        self.note = ""
        self.guessed = False
        if cfg.mode == AUTO and features is not None:
            self.note = self.distrust(features)
            if self.note:
                self.distrusted += 1
            else:
                self._trusted.append((features.depth_min, features.depth_max))
            ranges = list(self._trusted) + self._map_ranges()
            if self.note and ranges:  # the recent ranges instead
                lo, hi = min(r[0] for r in ranges), max(r[1] for r in ranges)
            elif self.note:  # distrusted and nothing else known: drop the outlying near tail
                lo, hi = max(features.depth_min, features.median / cfg.max_near_ratio), features.depth_max
                self.guessed = True
            else:  # this range, its near bound lowered to the recent ones' (never below median / max_near_ratio)
                lo = max(min(r[0] for r in ranges), features.median / cfg.max_near_ratio)
                lo, hi = min(lo, features.depth_min), features.depth_max
        elif self._lows:
            lo = min(self._lows) * (1.0 - cfg.margin)
            hi = max(self._highs) * (1.0 + cfg.margin)
        else:  # nothing known: the envelope, a guess when it spans more than two decades
            self.guessed = cfg.mode == AUTO and cfg.depth_max > UNINFORMATIVE_RATIO * cfg.depth_min
            return cfg.depth_min, cfg.depth_max
        lo = max(cfg.depth_min, lo / self._push_near)
        hi = min(cfg.depth_max, hi * self._push_far)
        if hi < lo * cfg.min_ratio:
            lo, hi = self._widen(lo, hi)
        return float(lo), float(hi)
    def distrust(self, features: FeatureRange) -> str:
        """Why a triangulated range should not be used ("" when it can be)."""
        cfg = self.config
        if features.points < cfg.trust_min_points:
            return f"only {features.points} triangulated points (< {cfg.trust_min_points})"
        if features.baseline < cfg.min_baseline_ratio * features.median:  # False for NaN (not known)
            return (f"baseline {100 * features.baseline:.3g} cm is {100 * features.baseline / features.median:.2g} % "
                    f"of the triangulated median {features.median:.3g} m (< {100 * cfg.min_baseline_ratio:g} %: "
                    "pose noise dominates)")
        low = features.low if math.isfinite(features.low) else features.depth_min
        if features.median > low * cfg.max_near_ratio:
            return (f"near points at {low:.3g} m are {features.median / low:.1f}x nearer than their median "
                    f"{features.median:.3g} m (> {cfg.max_near_ratio:g}: outliers)")
        return ""

    def _map_ranges(self) -> list[tuple[float, float]]:
        """The last maps' confident percentiles, without the margin (with it, maps that reach a bound
        would ratchet the range out at every keyframe; the saturation push does that job)."""
        return list(zip(self._lows, self._highs))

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

    def update(self, depth_hw: np.ndarray, confidence_hw: np.ndarray | None = None,
               used_range: tuple[float, float] | None = None, features: FeatureRange | None = None) -> MapCheck:
        """Take a new depth map into account.

        Args:
            depth_hw: (H, W) z-depth; NaN, Inf and values <= 0 are invalid.
            confidence_hw: (H, W) in [0, 1] or None (every valid pixel counts).
            used_range: the (d_min, d_max) the map was estimated with, for the saturation check.
            features: the triangulated range of the map's keyframe, for the median check.

        Returns:
            :class:`MapCheck`; ``updated`` when the map had enough valid pixels for the history.
        """
        depth = np.asarray(depth_hw, dtype=np.float64)
        if depth.ndim != 2:
            raise InputError(f"depth must be (H, W), got shape {depth.shape}")
        valid = np.isfinite(depth) & (depth > 0.0)
        if confidence_hw is not None:
            conf = np.asarray(confidence_hw, dtype=np.float64)
            if conf.shape != depth.shape:
                raise InputError(f"confidence shape {conf.shape} != depth shape {depth.shape}")
        all_valid = depth[valid]
        if confidence_hw is not None:
            valid &= np.nan_to_num(conf, nan=0.0) > self.config.min_confidence
        values = depth[valid]
        check = self._check(values, all_valid, used_range)
        if features is not None and features.median > 0:
            counted = values if values.size >= self.config.min_valid_pixels else all_valid
            if counted.size:
                check = dataclasses.replace(check, median_ratio=float(np.median(counted)) / features.median,
                                            map_disagreement=self.config.map_disagreement)
        self._push(check)
        if values.size < self.config.min_valid_pixels or check.collapsed or check.disagrees:
            return check
        lo, med, hi = np.percentile(values, [self.config.low_percentile, 50.0, self.config.high_percentile])
        self._lows.append(float(lo))
        self._highs.append(float(hi))
        self._scene_depth = float(med)
        self.updates += 1
        return dataclasses.replace(check, updated=True)

    def _check(self, values: np.ndarray, all_valid: np.ndarray, used_range: tuple[float, float] | None) -> MapCheck:
        """Saturation on the confident pixels, or on every valid pixel when too few are confident."""
        cfg = self.config
        n_valid = int(all_valid.size)
        confident = values.size / n_valid if n_valid else float("nan")
        near = far = float("nan")
        counted = values if values.size >= cfg.min_valid_pixels else all_valid
        if used_range is not None and counted.size:
            band = cfg.saturation_band
            near = float(np.mean(counted <= used_range[0] * (1.0 + band)))
            far = float(np.mean(counted >= used_range[1] * (1.0 - band)))
        collapsed = bool(n_valid == 0 or confident < cfg.collapse_fraction)
        return MapCheck(False, confident, near, far, collapsed, cfg.saturation_fraction,
                        counted is values)

    def _push(self, check: MapCheck) -> None:
        """Move the bounds out after a saturated or collapsed map; relax them after a good one."""
        if self.config.mode == FIXED:
            return
        step = 1.0 + 2.0 * self.config.margin
        limit = self.config.depth_max / self.config.depth_min
        near = check.saturated_near or check.collapsed or check.disagrees
        far = check.saturated_far or check.collapsed or check.disagrees
        self._push_near = min(limit, self._push_near * step) if near else max(1.0, math.sqrt(self._push_near))
        self._push_far = min(limit, self._push_far * step) if far else max(1.0, math.sqrt(self._push_far))
        if check.collapsed:
            self._lows.clear()
            self._highs.clear()
