"""Every hyper-parameter of the ZipMVS network, with the paper's defaults.

Levels follow the paper: level l has resolution 1/2^l of the input (level 3 = 1/8, coarsest).
Tuples indexed "(l1, l2, l3)" hold one value per level, "(l2, l1)" one per DDR/GDS level.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any

from zipmvs_ros.errors import ConfigError

GROUP_REDUCTIONS = ("mean", "keep")
DDR_SPACINGS: tuple[str, ...] = ("adaptive", "fixed")
SOURCE_FEATURE_MODES = ("cache", "offload", "recompute")


@dataclass(frozen=True)
class ZipMVSConfig:
    """Architecture and inference settings. Frozen: build a new one with ``replace``."""

    # Feature pyramid channels at levels 1, 2, 3 (1/2, 1/4, 1/8 resolution).
    feature_channels: tuple[int, int, int] = (16, 32, 64)
    # The pyramid's 1x1 output conv at 1/8 carries a bias. PatchmatchNet's has none, so the
    # level-3 features keep whatever channel mean the ReLU'd deepest map gives them, and in the
    # group-wise correlation that mean buries the aligned term (docs/precision.md, session 14:
    # `zipmvs-centre-features --levels 3` sets the bias to minus the mean). False: PatchmatchNet's.
    coarse_feature_bias: bool = False
    # Level 3: hypotheses uniform in inverse depth over [d_min, d_max].
    coarse_hypotheses: int = 48
    # Levels 2 and 1: DDR hypotheses n per pixel (Central-Densely spaced); GDS adds one more.
    ddr_hypotheses: tuple[int, int] = (4, 4)
    # Group-wise correlation groups at levels 1, 2, 3.
    groups: tuple[int, int, int] = (8, 8, 8)
    # "mean": average the group dimension away before regularisation (the paper's reading);
    # "keep": regularise the G-channel volume.
    group_reduction: str = "mean"
    # DDR: initial learnable interval scale theta at levels 2, 1 and the clamp of ARNet's output.
    theta_init: tuple[float, float] = (0.05, 0.02)
    # "adaptive": the paper's DDR (Central-Densely offsets scaled by the learned theta and
    # ARNet's per-pixel A); "fixed": uniform offsets at the initial theta, A = 1 (the ablation).
    ddr_spacing: str = "adaptive"
    zeta_min: float = 0.5
    zeta_max: float = 5.0
    # DDR's base interval is theta_l (1/d_min - 1/d_max): a share of the inverse depth bracket the
    # caller gives, so a loose bracket widens every level-2/1 interval whatever the network's
    # uncertainty (Middlebury's calibrated ranges span 0.6-2.1 times a scene's median inverse
    # depth). With interval_cap > 0 the bracket term is capped, per image, at interval_cap times
    # the mean inverse depth of the level's centre; brackets below that keep the paper's unit.
    # 0: the paper's unit everywhere (docs/precision.md).
    interval_cap: float = 0.0
    # The same cap in pixels: per pixel, the bracket term is at most the inverse-depth step that
    # moves the pixel's projection interval_cap_px input pixels in its most sensitive source view
    # (at the centre's depth). Scale-aware where interval_cap is not: a smaller input has fewer
    # pixels per bracket. 0: off.
    interval_cap_px: float = 0.0
    # Levels 2 and 1: give the regulariser, beside the cost, each hypothesis's inverse-depth
    # offset from the level's centre in units of the level's base interval (A_l * o_s for the DDR
    # hypotheses, wherever the GDS one falls). The 5 hypotheses are unevenly and per-pixel
    # spaced, so without it the 3D U-Net sees costs at sorted slots whose depths it cannot know
    # (docs/precision.md). False: the paper's cost-only input.
    hypothesis_offsets: bool = False
    # GDS: directions and radius (pixels at that level) at levels 2, 1; samples per direction.
    use_gds: bool = True
    gds_directions: tuple[int, int] = (8, 4)
    gds_radius: tuple[float, float] = (6.0, 4.0)
    gds_samples: int = 4
    gds_hidden: int = 8
    # Cost-volume regulariser (3D U-Net) channels, finest to deepest.
    regularizer_channels: tuple[int, int, int, int] = (8, 16, 32, 32)
    # View-weight network hidden channels (1x1x1 3D convs G -> 16 -> 8 -> 1).
    view_weight_channels: tuple[int, int] = (16, 8)
    # Confidence = summed probability of this many hypotheses nearest the regressed depth.
    confidence_neighbours: int = 3
    # Inference memory knobs (no effect on the result):
    # "cache" keeps every source view's features on the device; "offload" keeps them in host
    # memory and streams one view at a time to the device (CUDA: device peak flat in N at cache
    # speed; on CPU it equals "cache"); "recompute" re-runs the pyramid for each source view at
    # each level so peak memory does not depend on the number of views on any device.
    source_features: str = "cache"
    # Upper bound on the warped-feature chunk, in MB, when warping many hypotheses at once.
    warp_chunk_mb: float = 8.0

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise ConfigError if any value is out of range or inconsistent."""
        if any(c <= 0 for c in self.feature_channels):
            raise ConfigError("feature_channels must be positive")
        for c, g in zip(self.feature_channels, self.groups):
            if g <= 0 or c % g != 0:
                raise ConfigError(f"groups {self.groups} must divide feature_channels {self.feature_channels}")
        if self.coarse_hypotheses < 2:
            raise ConfigError("coarse_hypotheses must be >= 2")
        if any(n < 2 for n in self.ddr_hypotheses):
            raise ConfigError("ddr_hypotheses must be >= 2 per level")
        if self.ddr_spacing not in DDR_SPACINGS:
            raise ConfigError(f"ddr_spacing must be one of {DDR_SPACINGS}")
        if self.group_reduction not in GROUP_REDUCTIONS:
            raise ConfigError(f"group_reduction must be one of {GROUP_REDUCTIONS}")
        if self.source_features not in SOURCE_FEATURE_MODES:
            raise ConfigError(f"source_features must be one of {SOURCE_FEATURE_MODES}")
        if not 0.0 < self.zeta_min <= self.zeta_max:
            raise ConfigError("need 0 < zeta_min <= zeta_max")
        for name in ("interval_cap", "interval_cap_px"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ConfigError(f"{name} must be finite and >= 0 (0: off), got {value}")
        if any(t <= 0 for t in self.theta_init):
            raise ConfigError("theta_init must be positive")
        if any(d < 1 for d in self.gds_directions) or self.gds_samples < 2:
            raise ConfigError("gds_directions must be >= 1 and gds_samples >= 2")
        if any(r <= 0 for r in self.gds_radius):
            raise ConfigError("gds_radius must be positive")
        if self.confidence_neighbours < 1:
            raise ConfigError("confidence_neighbours must be >= 1")
        if self.warp_chunk_mb <= 0:
            raise ConfigError("warp_chunk_mb must be positive")

    def hypotheses_at(self, level: int) -> int:
        """Number of depth hypotheses per pixel at ``level`` (3: coarse, 2/1: DDR + GDS)."""
        if level == 3:
            return self.coarse_hypotheses
        n = self.ddr_hypotheses[2 - level]
        return n + (1 if self.use_gds else 0)

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (tuples become lists) for checkpoints and JSON."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "ZipMVSConfig":
        """Inverse of ``to_dict``; unknown keys are an error."""
        names = {f.name for f in fields(cls)}
        unknown = set(data) - names
        if unknown:
            raise ConfigError(f"unknown ZipMVSConfig keys: {sorted(unknown)}")
        kwargs = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
        return cls(**kwargs)
