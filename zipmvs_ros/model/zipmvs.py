"""ZipMVS: wiring of the feature pyramid, hypotheses, cost volumes, regularisers and refinement.

Inputs (view 0 is the reference):
    images (B, V, 3, H, W) float in [0, 1], RGB;
    intrinsics (B, V, 3, 3) at the input resolution (pixel centres at integer coordinates);
    world_T_cam (B, V, 4, 4) camera optical frame -> world;
    depth_min, depth_max (B,) z-depth bounds.
"""
from __future__ import annotations

from dataclasses import dataclass, field
import torch
from torch import nn
from torch.nn import functional as F

from zipmvs_ros.errors import InputError
from zipmvs_ros.model.config import ZipMVSConfig
from zipmvs_ros.model.cost_volume import (
    MIN_Z,
    ViewWeightNet,
    chunk_size,
    group_correlation,
    level_intrinsics,
    make_geometry,
    warp_features,
)
from zipmvs_ros.model.fpn import FeaturePyramid
from zipmvs_ros.model.gds import DepthSpeculator
from zipmvs_ros.model.hypotheses import DifferentiableDepthRange, disparity_gain, uniform_inverse_hypotheses
from zipmvs_ros.model.refine import DepthRefinement
from zipmvs_ros.model.regression import hypothesis_confidence, regress_depth
from zipmvs_ros.model.regularization import CostRegularization
from zipmvs_ros.model.cpu_kernels import (
    SWEEP_SUPPORTED,
    CpuKernels,
    fused_group_correlation,
    fused_view_weights,
    load_cpu_kernels,
    view_weight_layers,
)

def sources_from_reference(world_T_cam: torch.Tensor) -> torch.Tensor:
    """(B, V, 4, 4) camera-to-world poses, reference first -> (B, V-1, 4, 4) src_T_ref, float32
    (inverted in float64)."""
    poses = world_T_cam.double()
    return (torch.linalg.inv(poses[:, 1:]) @ poses[:, :1]).float()


class SourceFeatures:
    """Source-view pyramid features per the config's ``source_features`` mode.

    ``get(i, level)`` returns source i's feature at ``level``; ``release(level)`` drops what is
    kept for a level that is done (the coarse levels are finished before the finest starts).
    ``kernels``: the fused CPU kernels the pyramid runs with (``FeaturePyramid.forward``).
    """

    def __init__(self, fpn: nn.Module, images: torch.Tensor, mode: str, kernels: CpuKernels | None = None) -> None:
        self._fpn = fpn
        self._kernels = kernels
        self._images = images
        self._device = images.device
        self._mode = "cache" if mode == "offload" and images.device.type == "cpu" else mode
        self._kept: list[dict[int, torch.Tensor]] = []
        if self._mode in ("cache", "offload"):
            for i in range(images.shape[1] - 1):
                feats = fpn(images[:, i + 1], kernels)
                if self._mode == "offload":
                    feats = {lvl: f.to("cpu", non_blocking=True) for lvl, f in feats.items()}
                self._kept.append(feats)

    def get(self, i: int, level: int) -> torch.Tensor:
        if self._mode == "recompute":
            return self._fpn(self._images[:, i + 1], self._kernels)[level]
        return self._kept[i][level].to(self._device, non_blocking=True)

    def release(self, level: int) -> None:
        for feats in self._kept:
            feats.pop(level, None)


@dataclass
class LevelOutput:
    """Results of one level (all at that level's resolution h x w).

    Attributes:
        depth: (B, 1, h, w) regressed depth.
        confidence: (B, 1, h, w).
        hypotheses: (B, D, h, w) depths the cost volume was built on (sorted increasing at 2, 1).
        probability: (B, D, h, w).
        speculative: (B, 1, h, w) GDS depth (levels 2, 1 with GDS on), else None.
        range_coefficient: (B, 1, h, w) ARNet's A_l (levels 2, 1), else None.
        speculative_candidates: (B, K, h, w) GDS's per-direction candidate depths, else None.
        speculative_probability: (B, K, h, w) GDS's direction probabilities, else None.
    """

    depth: torch.Tensor
    confidence: torch.Tensor
    hypotheses: torch.Tensor
    probability: torch.Tensor
    speculative: torch.Tensor | None = None
    range_coefficient: torch.Tensor | None = None
    speculative_candidates: torch.Tensor | None = None
    speculative_probability: torch.Tensor | None = None


@dataclass
class ZipMVSOutput:
    """Final outputs: depth (B, 1, H, W) refined, confidence (B, 1, H, W) (the product of the
    per-level confidences, nearest-upsampled), and every level."""

    depth: torch.Tensor
    confidence: torch.Tensor
    levels: dict[int, LevelOutput] = field(default_factory=dict)


class ZipMVS(nn.Module):
    """The ZipMVS network, built from a ZipMVSConfig. Weights are loaded separately."""

    def __init__(self, config: ZipMVSConfig | None = None) -> None:
        super().__init__()
        self.config = config or ZipMVSConfig()
        cfg = self.config
        self.fpn = FeaturePyramid(cfg.feature_channels, coarse_bias=cfg.coarse_feature_bias)
        self.view_weights = ViewWeightNet(cfg.groups[2], cfg.view_weight_channels)
        reg_in = {lvl: (1 if cfg.group_reduction == "mean" else cfg.groups[lvl - 1]) for lvl in (1, 2, 3)}
        if cfg.hypothesis_offsets:
            # Levels 2 and 1 also read each hypothesis's offset from the centre (one channel).
            reg_in = {lvl: c + (1 if lvl < 3 else 0) for lvl, c in reg_in.items()}
        self.regularizers = nn.ModuleDict(
            {
                str(lvl): CostRegularization(reg_in[lvl], cfg.regularizer_channels, full_downsampling=(lvl == 3))
                for lvl in (1, 2, 3)
            }
        )
        self.ddr = nn.ModuleDict(
            {
                str(lvl): DifferentiableDepthRange(
                    cfg.ddr_hypotheses[2 - lvl], cfg.theta_init[2 - lvl], cfg.zeta_min, cfg.zeta_max, cfg.ddr_spacing,
                    cfg.interval_cap, cfg.interval_cap_px,
                )
                for lvl in (2, 1)
            }
        )
        self.gds = nn.ModuleDict()
        if cfg.use_gds:
            for lvl in (2, 1):
                self.gds[str(lvl)] = DepthSpeculator(
                    cfg.feature_channels[lvl - 1],
                    cfg.gds_directions[2 - lvl],
                    cfg.gds_radius[2 - lvl],
                    cfg.gds_samples,
                    cfg.gds_hidden,
                )
        self.refine = DepthRefinement()
        # Inference on the CPU may run the fused kernels of cpu_kernels.py (warp + correlation,
        # the GDS GRU); set by DepthEstimator, used only where autograd is off. Training never
        # sees them.
        self.use_cpu_kernels = False

    # ------------------------------------------------------------------ helpers
    @staticmethod
    def _check_inputs(
        images: torch.Tensor,
        intrinsics: torch.Tensor,
        world_T_cam: torch.Tensor,
        depth_min: torch.Tensor,
        depth_max: torch.Tensor,
    ) -> None:
        if images.dim() != 5 or images.shape[2] != 3:
            raise InputError(f"images must be (B, V, 3, H, W), got {tuple(images.shape)}")
        b, v = images.shape[:2]
        if v < 2:
            raise InputError(f"need a reference and at least one source view, got V={v}")
        if tuple(intrinsics.shape) != (b, v, 3, 3):
            raise InputError(f"intrinsics must be ({b}, {v}, 3, 3), got {tuple(intrinsics.shape)}")
        if tuple(world_T_cam.shape) != (b, v, 4, 4):
            raise InputError(f"world_T_cam must be ({b}, {v}, 4, 4), got {tuple(world_T_cam.shape)}")
        if depth_min.shape != (b,) or depth_max.shape != (b,):
            raise InputError(f"depth_min/depth_max must be ({b},)")
        if not bool(((depth_min > 0) & (depth_max > depth_min)).all()):
            raise InputError("need 0 < depth_min < depth_max for every batch element")
        if min(images.shape[3:]) < 16:
            raise InputError(f"images must be at least 16 x 16 pixels, got {tuple(images.shape[3:])}")

    def _aggregate(
        self,
        level: int,
        ref_feature: torch.Tensor,
        hypotheses: torch.Tensor,
        src_features: SourceFeatures,
        Ks: torch.Tensor,
        src_T_ref: torch.Tensor,
        view_weights: list[torch.Tensor] | None,
        kernels: CpuKernels | None = None,
    ) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """Incremental weighted aggregation over source views (running sums: memory flat in N).

        Returns:
            cost (B, C_cost, D, h, w) and the per-source view weights (B, 1, h, w) used.
        """
        cfg = self.config
        groups = cfg.groups[level - 1]
        b, d, h, w = hypotheses.shape
        K_l = level_intrinsics(Ks, level)
        if kernels is not None and (ref_feature.shape[1], groups) not in SWEEP_SUPPORTED:
            kernels = None
        # Where only the group mean is needed (view weights given), the kernel averages the groups.
        reduce_in_kernel = kernels is not None and view_weights is not None and cfg.group_reduction == "mean"
        weight_layers = view_weight_layers(self.view_weights) if kernels is not None and view_weights is None else None
        # The fused kernel writes G channels per hypothesis, the eager warp C.
        step = chunk_size(groups if kernels is not None else ref_feature.shape[1], (h, w), b, cfg.warp_chunk_mb)
        weighted_sum: torch.Tensor | None = None
        weight_sum: torch.Tensor | None = None
        used_weights: list[torch.Tensor] = []
        for i in range(src_T_ref.shape[1]):
            src = src_features.get(i, level)
            geom = make_geometry(K_l[:, 0], K_l[:, i + 1], src_T_ref[:, i], (h, w), tuple(src.shape[2:]))
            parts: list[torch.Tensor] = []
            weight: torch.Tensor | None = None
            for start in range(0, d, step):
                hyp = hypotheses[:, start : start + step]
                if kernels is not None:
                    corr = fused_group_correlation(
                        kernels, ref_feature, src, geom.rays, geom.offset, hyp, groups, MIN_Z, reduce_in_kernel
                    )
                else:
                    warped = warp_features(src, geom, hyp)
                    corr = group_correlation(ref_feature, warped, groups)
                    del warped
                group_mean = cfg.group_reduction == "mean" and not reduce_in_kernel
                if view_weights is None:
                    if weight_layers is not None:
                        # View weight and group mean from the kernel, in one pass over the volume.
                        wpart, mean = fused_view_weights(kernels, corr, weight_layers, group_mean)
                        if mean is not None:
                            corr, group_mean = mean, False
                    else:
                        wpart = self.view_weights(corr)
                    weight = wpart if weight is None else torch.maximum(weight, wpart)
                if group_mean:
                    corr = corr.mean(dim=1, keepdim=True)
                parts.append(corr)
                del corr
            volume = parts[0] if len(parts) == 1 else torch.cat(parts, dim=2)
            del parts
            if view_weights is not None:
                weight = F.interpolate(view_weights[i], size=(h, w), mode="bilinear", align_corners=False)
            assert weight is not None  # set by either branch above
            used_weights.append(weight)
            contrib = volume * weight.unsqueeze(2)
            del volume
            if weighted_sum is None:
                weighted_sum, weight_sum = contrib, weight
            else:
                weighted_sum += contrib
                weight_sum = weight_sum + weight
            # Drop this view's feature and geometry before the next view's are made (with
            # "recompute" they would otherwise overlap the next pyramid pass).
            del contrib, src, geom
        assert weighted_sum is not None and weight_sum is not None
        return weighted_sum / weight_sum.clamp_min(1e-6).unsqueeze(2), used_weights

    @staticmethod
    def _disparity_gain(level: int, depth_up: torch.Tensor, Ks: torch.Tensor, src_T_ref: torch.Tensor) -> torch.Tensor:
        """Input pixels per unit inverse depth at each level pixel's centre depth, largest over
        the source views (:func:`hypotheses.disparity_gain`). Returns (B, 1, h, w)."""
        size = tuple(depth_up.shape[2:])
        K_l = level_intrinsics(Ks, level)
        inv = 1.0 / depth_up.detach().clamp_min(1e-6)
        gain = torch.zeros_like(inv)
        for i in range(src_T_ref.shape[1]):
            geom = make_geometry(K_l[:, 0], K_l[:, i + 1], src_T_ref[:, i], size, size)
            gain = torch.maximum(gain, disparity_gain(geom.rays, geom.offset, inv, float(2**level)))
        return gain

    def _cpu_kernels(self, images: torch.Tensor) -> CpuKernels | None:
        """The fused CPU kernels when enabled and applicable to this forward, else None."""
        if not self.use_cpu_kernels or torch.is_grad_enabled():
            return None
        if images.device.type != "cpu" or images.dtype != torch.float32:
            return None
        return load_cpu_kernels()

    def _regress(
        self, level: int, cost: torch.Tensor, hypotheses: torch.Tensor, kernels: CpuKernels | None
    ) -> tuple[torch.Tensor, ...]:
        logits = self.regularizers[str(level)](cost, kernels)
        prob = torch.softmax(logits, dim=1)
        depth = regress_depth(prob, hypotheses)
        conf = hypothesis_confidence(prob, hypotheses, depth, self.config.confidence_neighbours)
        return depth, conf, prob

    # ------------------------------------------------------------------ forward
    def forward(
        self,
        images: torch.Tensor,
        intrinsics: torch.Tensor,
        world_T_cam: torch.Tensor,
        depth_min: torch.Tensor,
        depth_max: torch.Tensor,
    ) -> ZipMVSOutput:
        """Estimate the reference view's depth. Shapes in the module docstring.

        Returns:
            ZipMVSOutput with depth/confidence (B, 1, H, W) and per-level outputs.
        """
        self._check_inputs(images, intrinsics, world_T_cam, depth_min, depth_max)
        cfg = self.config
        d_min = depth_min.float()
        d_max = depth_max.float()
        src_T_ref = sources_from_reference(world_T_cam)
        Ks = intrinsics.float()

        kernels = self._cpu_kernels(images)
        # With the kernels the pyramid keeps its own channels-last layout (what the fused sweep reads).
        ref_feats = self.fpn(images[:, 0], kernels)
        src_features = SourceFeatures(self.fpn, images, cfg.source_features, kernels)
        levels: dict[int, LevelOutput] = {}

        # Level 3: uniform inverse-depth sweep; view weights computed here and reused below.
        f3 = ref_feats[3]
        hyp = uniform_inverse_hypotheses(d_min, d_max, cfg.coarse_hypotheses, tuple(f3.shape[2:]))
        cost, weights = self._aggregate(3, f3, hyp, src_features, Ks, src_T_ref, None, kernels)
        src_features.release(3)
        depth, conf, prob = self._regress(3, cost, hyp, kernels)
        del cost
        levels[3] = LevelOutput(depth, conf, hyp, prob)

        for level in (2, 1):
            feat = ref_feats[level]
            size = tuple(feat.shape[2:])
            depth_up = F.interpolate(depth, size=size, mode="bilinear", align_corners=False)
            conf_up = F.interpolate(conf, size=size, mode="bilinear", align_corners=False)
            gain = self._disparity_gain(level, depth_up, Ks, src_T_ref) if cfg.interval_cap_px > 0 else None
            hyp, coeff = self.ddr[str(level)](depth_up, conf_up, d_min, d_max, kernels, gain)
            spec = candidates = direction_prob = None
            if cfg.use_gds:
                spec, candidates, direction_prob = self.gds[str(level)](feat, depth_up, d_min, d_max, kernels)
                hyp = torch.cat([hyp, spec], dim=1)
            hyp = hyp.sort(dim=1).values
            cost, _ = self._aggregate(level, feat, hyp, src_features, Ks, src_T_ref, weights, kernels)
            src_features.release(level)
            if cfg.hypothesis_offsets:
                offsets = self.ddr[str(level)].offsets_of(hyp, depth_up, d_min, d_max, gain)
                cost = torch.cat([cost, offsets.to(cost.dtype)], dim=1)
                del offsets
            depth, conf, prob = self._regress(level, cost, hyp, kernels)
            del cost
            levels[level] = LevelOutput(depth, conf, hyp, prob, spec, coeff, candidates, direction_prob)

        # Source and reference features are no longer needed: free them before the
        # full-resolution refinement, where the forward's memory peaks.
        del src_features, ref_feats, feat
        full = self.refine(images[:, 0], depth, d_min, d_max, kernels)
        full = torch.maximum(torch.minimum(full, d_max.view(-1, 1, 1, 1)), d_min.view(-1, 1, 1, 1))
        # Output confidence: the product of the three levels' confidences. Level 3 is the only
        # stage that sees the whole depth range (3 of 48 hypotheses); at levels 2 and 1, 3 of 5
        # hypotheses hold nearly all the mass by construction, so alone they cannot flag a wrong
        # coarse estimate. A pixel is trusted when every stage was sure of it.
        conf_full = torch.ones_like(full)
        for level_out in levels.values():
            conf_full = conf_full * F.interpolate(level_out.confidence, size=full.shape[2:], mode="nearest")
        return ZipMVSOutput(depth=full, confidence=conf_full, levels=levels)
