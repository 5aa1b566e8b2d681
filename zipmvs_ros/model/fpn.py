"""Feature pyramid (identical to PatchmatchNet's): features at 1/2, 1/4, 1/8 of the input."""
from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from zipmvs_ros.model.cpu_kernels import CpuKernels, planar_block_applies, planar_conv
from zipmvs_ros.model.layers import ConvBnReLU


class FeaturePyramid(nn.Module):
    """Shared-weight FPN.

    Bottom-up: two CBR(3->8) at full resolution, then per scale a 5x5 stride-2 CBR followed by two
    3x3 CBRs (16, 32, 64 channels). Top-down: 1x1 lateral convs into the 64-channel deepest map,
    bilinear x2 upsampling, 1x1 output convs without BN/ReLU (and without bias, unless
    ``coarse_bias`` gives the 1/8 one a bias: ``ZipMVSConfig.coarse_feature_bias``).
    """

    def __init__(self, channels: tuple[int, int, int] = (16, 32, 64), coarse_bias: bool = False) -> None:
        super().__init__()
        c1, c2, c3 = channels
        self.stem = nn.Sequential(ConvBnReLU(3, 8), ConvBnReLU(8, 8))
        self.down1 = nn.Sequential(ConvBnReLU(8, c1, 5, 2), ConvBnReLU(c1, c1), ConvBnReLU(c1, c1))
        self.down2 = nn.Sequential(ConvBnReLU(c1, c2, 5, 2), ConvBnReLU(c2, c2), ConvBnReLU(c2, c2))
        self.down3 = nn.Sequential(ConvBnReLU(c2, c3, 5, 2), ConvBnReLU(c3, c3), ConvBnReLU(c3, c3))
        self.out3 = nn.Conv2d(c3, c3, 1, bias=coarse_bias)
        self.lateral2 = nn.Conv2d(c2, c3, 1, bias=True)
        self.lateral1 = nn.Conv2d(c1, c3, 1, bias=True)
        self.out2 = nn.Conv2d(c3, c2, 1, bias=False)
        self.out1 = nn.Conv2d(c3, c1, 1, bias=False)

    def forward(self, image: torch.Tensor, kernels: CpuKernels | None = None) -> dict[int, torch.Tensor]:
        """Args: image (B, 3, H, W) in [0, 1]; kernels: the fused CPU kernels (inference only): the
        full-resolution stem then runs on ``planar_conv`` and the features come back
        channels-last (what the fused sweep reads; on CPU they are computed that way, so this
        saves two layout copies per feature), else contiguous.

        Returns {1: (B,C1,H/2,W/2), 2: (B,C2,H/4,W/4), 3: (B,C3,H/8,W/8)} (sizes rounded up for
        odd inputs).

        The top-down path is computed factored (same function, training included): the summed
        64-channel maps are only ever read through the 1x1 output convs, and a 1x1 conv commutes
        with bilinear upsampling (a per-pixel linear map; the interpolation weights sum to 1, so
        biases pass through too). Hence

            out2(up(x3) + lat2(x2)) = up(out2(x3)) + (out2 o lat2)(x2)
            out1(up(up(x3) + lat2(x2)) + lat1(x1)) = up(up(out1(x3)) + (out1 o lat2)(x2)) + (out1 o lat1)(x1)

        with (out o lat) one 1x1 conv of weight W_out W_lat and bias W_out b_lat: no 64-channel
        map at 1/4 or 1/2 resolution is ever built.
        """
        x1 = self.down1(self._stem(image, kernels))
        x2 = self.down2(x1)
        x3 = self.down3(x2)
        c2 = self.out2.out_channels
        w_out = torch.cat([self.out2.weight, self.out1.weight], dim=0)[:, :, 0, 0]  # (C2 + C1, C3)
        # Level 3 and the coarse parts of levels 2 and 1, all from x3 at 1/8 resolution.
        feat3 = self.out3(x3)
        coarse = F.conv2d(x3, w_out[:, :, None, None])
        del x3
        lat2_w, lat2_b = _composed_1x1(w_out, self.lateral2)
        mid = F.interpolate(coarse, size=x2.shape[2:], mode="bilinear", align_corners=False)
        mid = mid + F.conv2d(x2, lat2_w, lat2_b)
        del x2, coarse
        lat1_w, lat1_b = _composed_1x1(w_out[c2:], self.lateral1)
        feat1 = F.interpolate(mid[:, c2:], size=x1.shape[2:], mode="bilinear", align_corners=False)
        feat1 = feat1 + F.conv2d(x1, lat1_w, lat1_b)
        feats = {3: feat3, 2: mid[:, :c2], 1: feat1}
        layout = torch.channels_last if kernels is not None else torch.contiguous_format
        return {lvl: f.contiguous(memory_format=layout) for lvl, f in feats.items()}

    def _stem(self, image: torch.Tensor, kernels: CpuKernels | None) -> torch.Tensor:
        """The two full-resolution Conv-BN-ReLUs, (B, 3, H, W) -> (B, 8, H, W) channels-last on the
        CPU. With the kernels and folded BatchNorms: 3 -> 8 from the image's planes into planes,
        then 8 -> 8 into channels-last (oneDNN runs 3- and 8-channel layers at half its rate)."""
        first, second = self.stem[0], self.stem[1]
        # The second block (8 -> 8 by construction) needs only its BatchNorm folded too.
        if planar_block_applies(kernels, image, first) and isinstance(second[1], nn.Identity):
            x = planar_conv(kernels, image, first[0].weight, first[0].bias, relu=True, channels_last=False)
            return planar_conv(kernels, x, second[0].weight, second[0].bias, relu=True, channels_last=True)
        if image.device.type == "cpu":
            # oneDNN's 2D convolutions run markedly faster on channels-last tensors on CPU.
            image = image.contiguous(memory_format=torch.channels_last)
        return self.stem(image)


def _composed_1x1(w_out: torch.Tensor, lateral: nn.Conv2d) -> tuple[torch.Tensor, torch.Tensor]:
    """Weight (O, I, 1, 1) and bias (O,) of ``out o lateral`` for a 1x1 out-conv matrix (O, M)."""
    w_lat = lateral.weight[:, :, 0, 0]  # (M, I)
    bias = w_out @ lateral.bias if lateral.bias is not None else None
    return (w_out @ w_lat)[:, :, None, None], bias
