"""GRU-based Depth Speculator (GDS): one speculative depth hypothesis per pixel.

For each pixel and each of K directions, the previous-level depth is sampled at ``samples``
equally spaced points on the segment from the pixel to the (learned) outermost point at
``radius`` pixels; the outermost point's 2D offset is predicted from the reference features like
a deformable convolution's offsets, and the inner points stay equally spaced on the segment to
it. A convolutional GRU reads x_k = [pixel feature, sampled depth] from the outermost sample
inwards; a depth head on the last hidden state gives one candidate per direction plus a score;
softmax over directions and winner-take-all select the speculative depth.

Gradient through the selection: the forward value is the winner-take-all candidate; the
backward pass uses the softmax-weighted mean of the candidates (straight-through estimator),
so the direction scores, the GRU and the offsets all receive gradients.

Depths enter and leave the GRU as normalised inverse depth n = (1/d - 1/d_max) /
(1/d_min - 1/d_max) in [0, 1], so the module is independent of the scene's scale.

The GRU gates use 1x1 convolutions over [h, x]; the feature part of x is identical for every
step and direction, so its contribution is computed once per level (exactly equal to the
concatenation, at a fraction of the cost).
"""
from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F

from zipmvs_ros.model import onednn_fused
from zipmvs_ros.model.cpu_kernels import (
    GRU_MAX_HIDDEN,
    GRU_MAX_SAMPLES,
    CpuKernels,
    fused_gds_head,
    fused_gru,
    gds_head_layers,
    gds_head_weights,
)


def _to_normalised_inverse(depth: torch.Tensor, d_min: torch.Tensor, d_max: torch.Tensor) -> torch.Tensor:
    shape = (-1,) + (1,) * (depth.dim() - 1)
    inv_near = (1.0 / d_min).reshape(shape)
    inv_far = (1.0 / d_max).reshape(shape)
    return (1.0 / depth.clamp_min(1e-6) - inv_far) / (inv_near - inv_far)


def _from_normalised_inverse(n: torch.Tensor, d_min: torch.Tensor, d_max: torch.Tensor) -> torch.Tensor:
    shape = (-1,) + (1,) * (n.dim() - 1)
    inv_near = (1.0 / d_min).reshape(shape)
    inv_far = (1.0 / d_max).reshape(shape)
    return 1.0 / (inv_far + n.clamp(0.0, 1.0) * (inv_near - inv_far))


class DepthSpeculator(nn.Module):
    """GDS for one level.

    Args:
        feat_channels: C of the reference feature at this level.
        directions: K sampling directions (8 at level 2, 4 at level 1).
        radius: distance of the outermost sample, in pixels of this level.
        samples: points per direction (4).
        hidden: GRU hidden channels.
    """

    def __init__(self, feat_channels: int, directions: int, radius: float, samples: int = 4, hidden: int = 16) -> None:
        super().__init__()
        self.directions = directions
        self.radius = float(radius)
        self.samples = samples
        self.hidden = hidden
        # Deformable-conv-style offsets of the outermost sample, (dx, dy) per direction.
        self.offset_conv = nn.Conv2d(feat_channels, 2 * directions, 3, padding=1)
        nn.init.zeros_(self.offset_conv.weight)
        nn.init.zeros_(self.offset_conv.bias)
        # GRU: gates z, r and candidate h^ from [h, x], x = [feature, depth].
        self.init_x = nn.Conv2d(feat_channels + 1, hidden, 1)
        self.gate_x = nn.Conv2d(feat_channels + 1, 3 * hidden, 1)
        self.gate_h_zr = nn.Conv2d(hidden, 2 * hidden, 1, bias=False)
        self.gate_h_c = nn.Conv2d(hidden, hidden, 1, bias=False)
        # Depth head: three 2D convs -> (residual in normalised inverse depth, direction score).
        self.head = nn.Sequential(
            nn.Conv2d(hidden, 8, 3, padding=1),
            nn.ReLU(inplace=True),
            nn.Conv2d(8, 8, 1),
            nn.ReLU(inplace=True),
            nn.Conv2d(8, 2, 1),
        )
        angles = torch.arange(directions, dtype=torch.float32) * (2.0 * math.pi / directions)
        self.register_buffer("unit_dirs", torch.stack([torch.cos(angles), torch.sin(angles)], dim=1), persistent=False)
        fractions = torch.arange(samples, 0, -1, dtype=torch.float32) / samples  # outermost first
        self.register_buffer("fractions", fractions, persistent=False)

    def _outer_offsets(self, learned: torch.Tensor, k: int) -> torch.Tensor:
        """(B, 2, H, W) offset (dx, dy) in pixels of direction ``k``'s outermost sample, from the
        learned offsets (B, 2K, H, W)."""
        base = (self.unit_dirs[k] * self.radius).to(learned.dtype).view(1, 2, 1, 1)
        return base + learned[:, 2 * k : 2 * k + 2]

    def _head(self, hid_map: torch.Tensor) -> torch.Tensor:
        """Depth head on a hidden map (B, hd, H, W) -> (B, 2, H, W); at CPU inference each conv
        with its ReLU is one oneDNN call (same function)."""
        if not onednn_fused.applies(hid_map, self):
            return self.head(hid_map)
        x = onednn_fused.conv(hid_map, self.head[0], relu=True)
        x = onednn_fused.conv(x, self.head[2], relu=True)
        return onednn_fused.conv(x, self.head[4], relu=False)

    def sample_offsets(self, learned: torch.Tensor, k: int) -> torch.Tensor:
        """Pixel offsets of direction ``k``'s samples.

        Args:
            learned: (B, 2K, H, W) learned offsets of the outermost samples (dx, dy per direction).
            k: direction index.

        Returns:
            (B, S, H, W, 2) offsets (dx, dy) in pixels, outermost sample first (index 0).
        """
        outer = self._outer_offsets(learned, k).permute(0, 2, 3, 1)  # (B, H, W, 2)
        frac = self.fractions.to(learned.dtype).view(1, -1, 1, 1, 1)
        return outer.unsqueeze(1) * frac

    def forward(
        self,
        feature: torch.Tensor,
        depth_up: torch.Tensor,
        d_min: torch.Tensor,
        d_max: torch.Tensor,
        kernels: CpuKernels | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Args:
            feature: (B, C, H, W) reference feature at this level.
            depth_up: (B, 1, H, W) previous-level depth upsampled to this level.
            d_min, d_max: (B,).
            kernels: fused CPU kernels (inference only: the GRU then runs as ``gds_gru``).

        Returns:
            speculative depth (B, 1, H, W), candidate depths (B, K, H, W), direction
            probabilities (B, K, H, W).
        """
        b, c, h, w = feature.shape
        norm_depth = _to_normalised_inverse(depth_up, d_min, d_max)  # (B,1,H,W)
        # oneDNN's 3x3 convolutions are several times faster on channels-last input on CPU (the
        # copy is a temporary, freed before the GRU's buffers exist).
        layout = torch.channels_last if feature.device.type == "cpu" else torch.contiguous_format
        learned = self.offset_conv(feature.contiguous(memory_format=layout)).contiguous()  # (B, 2K, H, W)
        # The 1x1-conv GRU runs on a (channels, pixels) matrix: the same arithmetic as the convs;
        # every gate slice is a contiguous block of rows, the pre-activations are single addmm /
        # addcmul calls, and for B = 1 the feature and the hidden map are views (no copies).
        n_pix = b * h * w
        feat_cols = feature.transpose(0, 1).reshape(c, n_pix)

        # Feature contribution to the gates, once for all steps and directions.
        fx_gates = torch.addmm(self.gate_x.bias[:, None], self.gate_x.weight[:, :c, 0, 0], feat_cols)  # (3hd, N)
        fx_init = torch.addmm(self.init_x.bias[:, None], self.init_x.weight[:, :c, 0, 0], feat_cols)  # (hd, N)
        w_gate_d = self.gate_x.weight[:, c, 0, 0][:, None]
        w_init_d = self.init_x.weight[:, c, 0, 0][:, None]
        w_h_zr = self.gate_h_zr.weight[:, :, 0, 0]
        w_h_c = self.gate_h_c.weight[:, :, 0, 0]
        hd = self.hidden
        # The kernel has no backward; ZipMVS passes kernels only for float32 CPU inference.
        use_kernel = (
            kernels is not None and not torch.is_grad_enabled() and hd <= GRU_MAX_HIDDEN and self.samples <= GRU_MAX_SAMPLES
        )
        head_layers = gds_head_layers(self.head, hd) if use_kernel else None
        head_weights = gds_head_weights(head_layers) if head_layers is not None else None
        if not use_kernel:
            ys, xs = torch.meshgrid(
                torch.arange(h, device=feature.device, dtype=feature.dtype),
                torch.arange(w, device=feature.device, dtype=feature.dtype),
                indexing="ij",
            )
        outs = []
        # One direction at a time: memory holds a single hidden state, not K of them.
        for k in range(self.directions):
            if use_kernel:
                # Sampling and GRU in one pass, the hidden state as (hd, B, H, W) planes; the
                # head kernel reads those and writes (B, 2, H, W) in one more pass.
                outer = self._outer_offsets(learned, k)
                rows = fused_gru(kernels, fx_init, fx_gates, w_init_d, w_gate_d, w_h_zr, w_h_c, norm_depth, outer, self.fractions)
                planes = rows.view(hd, b, h, w)
                if head_weights is not None:
                    outs.append(fused_gds_head(kernels, planes, head_weights))
                    continue
                hid_map = planes.transpose(0, 1).contiguous(memory_format=layout)
            else:
                offsets = self.sample_offsets(learned, k)  # (B, S, H, W, 2)
                gx = (xs + offsets[..., 0]) * (2.0 / max(w - 1, 1)) - 1.0
                gy = (ys + offsets[..., 1]) * (2.0 / max(h - 1, 1)) - 1.0
                del offsets
                grid = torch.stack([gx, gy], dim=-1).view(b, self.samples * h, w, 2)
                sampled = F.grid_sample(norm_depth, grid, mode="bilinear", padding_mode="border", align_corners=True)
                # (S, 1, N): step-major rows of sampled normalised inverse depth.
                sampled = sampled.view(b, self.samples, h * w).transpose(0, 1).reshape(self.samples, 1, n_pix)
                hid = torch.tanh(torch.addcmul(fx_init, w_init_d, sampled[0]))
                for step in range(1, self.samples):
                    gates = torch.addcmul(fx_gates, w_gate_d, sampled[step])
                    zr = torch.sigmoid(torch.addmm(gates[: 2 * hd], w_h_zr, hid))
                    z, r = zr[:hd], zr[hd:]
                    cand = torch.tanh(torch.addmm(gates[2 * hd :], w_h_c, r * hid))
                    hid = torch.lerp(hid, cand, z)
                hid_map = hid.view(hd, b, h, w).transpose(0, 1).contiguous(memory_format=layout)
            outs.append(self._head(hid_map).contiguous())
        out = torch.stack(outs, dim=1)  # (B, K, 2, H, W)
        cand_norm = (norm_depth + out[:, :, 0]).clamp(0.0, 1.0)  # (B,K,H,W)
        scores = out[:, :, 1]
        prob = torch.softmax(scores, dim=1)
        idx = scores.max(dim=1, keepdim=True).indices
        hard = torch.gather(cand_norm, 1, idx)
        if torch.is_grad_enabled():
            soft = (prob * cand_norm).sum(dim=1, keepdim=True)
            hard = hard + soft - soft.detach()
        spec = _from_normalised_inverse(hard, d_min, d_max)
        candidates = _from_normalised_inverse(cand_norm, d_min, d_max)
        return spec, candidates, prob
