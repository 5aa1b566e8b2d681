"""Does a level's matching cost peak at the true depth? The cost each regulariser receives, swept around GT.

For every pixel of a level with GT, the network's own cost aggregation (:meth:`ZipMVS._aggregate`:
the warp, the group-wise correlation averaged over groups, level 3's view weights reused) is
evaluated at hypotheses placed on GT in inverse depth, 1/d_k = (1/d_gt)(1 + k * step) for
k = -K..K. A cost that carries depth peaks at k = 0. Reported per level:

* ``argmax_at_gt``: share of pixels whose highest cost is at k = 0 (chance: 1 / (2K + 1));
* ``argmax_within_one``: at |k| <= 1;
* ``mean_curve``: the cost z-scored per pixel over the sweep, averaged over pixels (2K + 1
  values; a flat curve: the regulariser is given nothing to choose by);
* ``peak_contrast``: mean_curve at k = 0 minus its mean over |k| = K (the sweep's ends).

Beside it, per level, ``feature_mean_ratio``: the root-mean-square over channels of the reference
feature's per-channel spatial mean, divided by the root-mean-square of the per-channel spatial
standard deviation. The correlation of features f = m + δ is m·m + m·(δ_0 + δ_i) + δ_0·δ_i: when
|m| dominates |δ|, the term m·δ_i(warped), which follows the source's texture and not the
match, drowns the aligned term δ_0·δ_i (docs/precision.md, session 14).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
from torch.nn import functional as F

from zipmvs_ros.errors import ConfigError
from zipmvs_ros.model.hypotheses import uniform_inverse_hypotheses
from zipmvs_ros.model.zipmvs import SourceFeatures, ZipMVS, sources_from_reference

LEVELS = (3, 2, 1)


@dataclass
class CostProfile:
    """Pooled sweep results of one level.

    Attributes:
        step: relative inverse-depth step between hypotheses.
        half_width: K (the sweep has 2K + 1 hypotheses).
        curve_sum: (2K + 1,) sum over pixels of the z-scored cost.
        pixels: number of pixels pooled.
        at_gt: pixels whose cost argmax is k = 0.
        within_one: pixels whose cost argmax has |k| <= 1.
        mean_ratios: per-sample feature_mean_ratio values.
    """

    step: float
    half_width: int
    curve_sum: np.ndarray
    pixels: int = 0
    at_gt: int = 0
    within_one: int = 0
    mean_ratios: list[float] = field(default_factory=list)

    def report(self) -> dict[str, object]:
        if self.pixels == 0:
            raise ConfigError("no pixel with GT was swept")
        curve = self.curve_sum / self.pixels
        k = self.half_width
        return {
            "step": self.step,
            "half_width": k,
            "pixels": self.pixels,
            "argmax_at_gt": self.at_gt / self.pixels,
            "argmax_within_one": self.within_one / self.pixels,
            "chance_at_gt": 1.0 / (2 * k + 1),
            "mean_curve": [round(float(c), 4) for c in curve],
            "peak_contrast": float(curve[k] - 0.5 * (curve[0] + curve[-1])),
            "feature_mean_ratio": float(np.mean(self.mean_ratios)),
        }


def feature_mean_ratio(feature: torch.Tensor) -> float:
    """RMS of per-channel spatial means over RMS of per-channel spatial std. feature: (1, C, h, w)."""
    flat = feature[0].flatten(1)
    return float(flat.mean(1).pow(2).mean().sqrt() / flat.std(1).pow(2).mean().sqrt().clamp_min(1e-12))


def _sweep(cost: torch.Tensor, valid: torch.Tensor, profile: CostProfile) -> None:
    """Pool one level's swept cost (1, 1, 2K+1, h, w) on ``valid`` (h, w) pixels into ``profile``."""
    c = cost[0, 0][:, valid]  # (2K + 1, n)
    if c.shape[1] == 0:
        return
    k = profile.half_width
    offset = c.argmax(0) - k
    z = (c - c.mean(0)) / c.std(0).clamp_min(1e-12)
    profile.curve_sum += z.sum(1).double().numpy()
    profile.pixels += int(c.shape[1])
    profile.at_gt += int((offset == 0).sum())
    profile.within_one += int((offset.abs() <= 1).sum())


def add_sample(model: ZipMVS, batch: dict[str, torch.Tensor], profiles: dict[int, CostProfile]) -> None:
    """Sweep one sample (batched dict of one, ``depth_gt`` (1, H, W), 0 where unknown) at every level."""
    images = batch["images"]
    if images.shape[0] != 1:
        raise ConfigError("the cost profile sweeps one sample at a time")
    Ks = batch["intrinsics"].float()
    src_T_ref = sources_from_reference(batch["world_T_cam"])
    d_min, d_max = batch["depth_min"].float(), batch["depth_max"].float()
    ref = model.fpn(images[:, 0])
    sources = SourceFeatures(model.fpn, images, "cache")
    coarse = uniform_inverse_hypotheses(d_min, d_max, model.config.coarse_hypotheses, tuple(ref[3].shape[2:]))
    _, view_weights = model._aggregate(3, ref[3], coarse, sources, Ks, src_T_ref, None)
    gt_full = batch["depth_gt"][:, None].float()
    for level, profile in profiles.items():
        feat = ref[level]
        gt = F.interpolate(gt_full, size=tuple(feat.shape[2:]), mode="nearest")
        k = torch.arange(-profile.half_width, profile.half_width + 1, dtype=torch.float32, device=gt.device)
        inverse = (1.0 / gt.clamp_min(1e-9)) * (1.0 + k.view(1, -1, 1, 1) * profile.step)
        cost, _ = model._aggregate(level, feat, 1.0 / inverse, sources, Ks, src_T_ref, view_weights)
        _sweep(cost[:, :1], (gt > 0)[0, 0], profile)
        profile.mean_ratios.append(feature_mean_ratio(feat))


def cost_profile(model: ZipMVS, samples, step: float = 0.02, half_width: int = 8,
                 device: str = "cpu") -> dict[str, dict[str, dict[str, object]]]:
    """The module docstring's report per sample group and level.

    Args:
        model: the network (eval mode is set here; its eager path is used).
        samples: (group, training-set dict with ``depth_gt``) pairs, tensors unbatched.
        step: relative inverse-depth step of the sweep (> 0).
        half_width: K (>= 1).

    Returns:
        {group: {"level3" | "level2" | "level1": report}}.
    """
    if step <= 0 or half_width < 1:
        raise ConfigError(f"cost profile needs step > 0 and half_width >= 1, got {step}, {half_width}")
    model.eval()
    kernels_flag = model.use_cpu_kernels
    model.use_cpu_kernels = False
    pools: dict[str, dict[int, CostProfile]] = {}
    try:
        with torch.inference_mode():
            for group, sample in samples:
                batch = {key: v.unsqueeze(0).to(device) for key, v in sample.items()}
                profiles = pools.setdefault(
                    group, {lvl: CostProfile(step, half_width, np.zeros(2 * half_width + 1)) for lvl in LEVELS})
                add_sample(model, batch, profiles)
    finally:
        model.use_cpu_kernels = kernels_flag
    if not pools:
        raise ConfigError("no samples to sweep")
    return {group: {f"level{lvl}": p.report() for lvl, p in profiles.items()} for group, profiles in pools.items()}


__all__ = ["cost_profile", "feature_mean_ratio", "CostProfile", "LEVELS"]
