"""Differentiable warping, group-wise correlation, pixel-wise view weights and aggregation.

Geometry: for reference pixel p = (u, v, 1) (pixel centres at integers) and hypothesis depth d,
the point in the source camera is X = R K_ref^-1 p d + t with [R | t] = src_T_ref, and its source
pixel is K_src X / X_z. Source features are sampled bilinearly, zero outside the image.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional as F

MIN_Z = 1e-4  # points nearer the source camera's plane than this are invalid


@dataclass
class WarpGeometry:
    """Per-source, per-level projection terms reused by every hypothesis chunk.

    Attributes:
        rays: (B, 3, H*W) K_src R K_ref^-1 p for every reference pixel.
        offset: (B, 3, 1) K_src t.
        hw_ref: (H, W) of the reference feature.
        hw_src: (H, W) of the source feature.
    """

    rays: torch.Tensor
    offset: torch.Tensor
    hw_ref: tuple[int, int]
    hw_src: tuple[int, int]


def pixel_grid(h: int, w: int, device: torch.device, dtype: torch.dtype) -> torch.Tensor:
    """Homogeneous pixel centres (3, H*W): rows u (column index), v (row index), 1."""
    ys, xs = torch.meshgrid(
        torch.arange(h, device=device, dtype=dtype), torch.arange(w, device=device, dtype=dtype), indexing="ij"
    )
    return torch.stack([xs.reshape(-1), ys.reshape(-1), torch.ones(h * w, device=device, dtype=dtype)])


def make_geometry(
    K_ref: torch.Tensor,
    K_src: torch.Tensor,
    src_T_ref: torch.Tensor,
    hw_ref: tuple[int, int],
    hw_src: tuple[int, int],
) -> WarpGeometry:
    """Args: K_ref, K_src (B, 3, 3) at this level; src_T_ref (B, 4, 4). Returns WarpGeometry."""
    dtype = torch.float32
    pix = pixel_grid(hw_ref[0], hw_ref[1], K_ref.device, dtype)
    rot = src_T_ref[:, :3, :3].to(dtype)
    trans = src_T_ref[:, :3, 3:4].to(dtype)
    K_src = K_src.to(dtype)
    proj = K_src @ rot @ torch.linalg.inv(K_ref.to(dtype))
    return WarpGeometry(rays=proj @ pix, offset=K_src @ trans, hw_ref=hw_ref, hw_src=hw_src)


def warp_features(src_feature: torch.Tensor, geometry: WarpGeometry, depth: torch.Tensor) -> torch.Tensor:
    """Warp source features onto the reference view under per-pixel depth hypotheses.

    Args:
        src_feature: (B, C, Hs, Ws).
        geometry: from ``make_geometry``.
        depth: (B, D, H, W) hypotheses.

    Returns:
        (B, C, D, H, W) warped features (zero where the projection leaves the source image or
        falls behind the source camera).
    """
    b, d, h, w = depth.shape
    hs, ws = geometry.hw_src
    pts = geometry.rays.unsqueeze(2) * depth.reshape(b, 1, d, h * w).float() + geometry.offset.unsqueeze(3)
    z = pts[:, 2]
    valid = z > MIN_Z
    z = torch.where(valid, z, torch.ones_like(z))
    u = pts[:, 0] / z
    v = pts[:, 1] / z
    gx = torch.where(valid, u * (2.0 / max(ws - 1, 1)) - 1.0, torch.full_like(u, -3.0))
    gy = torch.where(valid, v * (2.0 / max(hs - 1, 1)) - 1.0, torch.full_like(v, -3.0))
    grid = torch.stack([gx, gy], dim=-1).view(b, d * h, w, 2).to(src_feature.dtype)
    warped = F.grid_sample(src_feature, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    return warped.view(b, -1, d, h, w)


def group_correlation(ref_feature: torch.Tensor, warped: torch.Tensor, groups: int) -> torch.Tensor:
    """V^g(p, j) = (G / C) <F_0^g(p), F_i^g(p_ij)>.

    Args:
        ref_feature: (B, C, H, W); warped: (B, C, D, H, W); groups: G dividing C.

    Returns:
        (B, G, D, H, W).
    """
    b, c, d, h, w = warped.shape
    # The pyramid's maps are channels-last on CPU; broadcasting one against the contiguous
    # volume makes the product (and its backward) walk memory out of order, about twice as
    # slow as a contiguous copy of the small (B, C, H, W) reference.
    ref = ref_feature.contiguous().view(b, groups, c // groups, 1, h, w)
    grouped = warped.view(b, groups, c // groups, d, h, w)
    # Without autograd the warped chunk is a temporary: multiply in place (no new allocation).
    product = grouped * ref if torch.is_grad_enabled() else grouped.mul_(ref)
    return product.mean(dim=2)


class ViewWeightNet(nn.Module):
    """Pixel-wise view weight from one source view's group-correlation volume.

    1x1x1 3D convs G -> 16 -> 8 -> 1 (BN + ReLU between), sigmoid, max over hypotheses. A 1x1x1
    3D conv is a per-voxel linear map: it runs as one matrix product of the weight with the
    (C, D*H*W) rows of the volume, which is the NCHW layout as it is (no layout copy; on CPU
    about twice as fast as channels-last 1x1 convs). BatchNorm and ReLU see (B, C, D*H, W).
    """

    def __init__(self, groups: int, hidden: tuple[int, int] = (16, 8)) -> None:
        super().__init__()
        h1, h2 = hidden
        self.net = nn.Sequential(
            nn.Conv2d(groups, h1, 1, bias=False),
            nn.BatchNorm2d(h1),
            nn.ReLU(inplace=True),
            nn.Conv2d(h1, h2, 1, bias=False),
            nn.BatchNorm2d(h2),
            nn.ReLU(inplace=True),
            nn.Conv2d(h2, 1, 1),
        )

    def forward(self, correlation: torch.Tensor) -> torch.Tensor:
        """Args: correlation (B, G, D, H, W). Returns (B, 1, H, W) in (0, 1)."""
        b, g, d, h, w = correlation.shape
        x = correlation.reshape(b, g, d * h, w)
        for layer in self.net:
            x = pointwise_conv(x, layer) if isinstance(layer, nn.Conv2d) else layer(x)
        return torch.sigmoid(x.reshape(b, 1, d, h, w).amax(dim=2))


def pointwise_conv(x: torch.Tensor, conv: nn.Conv2d) -> torch.Tensor:
    """A 1x1 ``conv`` (stride 1, no groups) as a matrix product. x (B, C, H, W) -> (B, C_out, H, W)."""
    b, c, hh, ww = x.shape
    rows = x.reshape(b, c, hh * ww)
    weight = conv.weight[:, :, 0, 0]
    if conv.bias is None:
        out = torch.matmul(weight, rows)
    else:
        out = torch.baddbmm(conv.bias.view(1, -1, 1), weight.expand(b, -1, -1), rows)
    return out.view(b, -1, hh, ww)


def chunk_size(channels: int, hw: tuple[int, int], batch: int, budget_mb: float) -> int:
    """Number of hypotheses warped at once so one warped chunk stays under ``budget_mb``."""
    per_hyp = batch * channels * hw[0] * hw[1] * 4
    return max(1, int(budget_mb * 1e6 // max(per_hyp, 1)))


def level_intrinsics(K: torch.Tensor, level: int) -> torch.Tensor:
    """Intrinsics of the level-``level`` feature map (stride 2^level).

    A stride-2 convolution centres output pixel i on input pixel 2i, so feature coordinates are
    input coordinates divided by the stride: rows 0 and 1 of K are scaled by 1 / 2^level (the
    principal point included, without the half-pixel shift used for image resizing).

    Args: K (..., 3, 3) at input resolution. Returns (..., 3, 3).
    """
    scale = torch.ones(3, 1, dtype=K.dtype, device=K.device)
    scale[:2] = 1.0 / (2**level)
    return K * scale
