"""Feature pyramid (identical to PatchmatchNet's): features at 1/2, 1/4, 1/8 of the input."""
from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from zipmvs_ros.model.layers import ConvBnReLU


class FeaturePyramid(nn.Module):
    """Shared-weight FPN.

    Bottom-up: two CBR(3->8) at full resolution, then per scale a 5x5 stride-2 CBR followed by two
    3x3 CBRs (16, 32, 64 channels). Top-down: 1x1 lateral convs into the 64-channel deepest map,
    bilinear x2 upsampling, 1x1 output convs without BN/ReLU.
    """

    def __init__(self, channels: tuple[int, int, int] = (16, 32, 64)) -> None:
        super().__init__()
        c1, c2, c3 = channels
        self.stem = nn.Sequential(ConvBnReLU(3, 8), ConvBnReLU(8, 8))
        self.down1 = nn.Sequential(ConvBnReLU(8, c1, 5, 2), ConvBnReLU(c1, c1), ConvBnReLU(c1, c1))
        self.down2 = nn.Sequential(ConvBnReLU(c1, c2, 5, 2), ConvBnReLU(c2, c2), ConvBnReLU(c2, c2))
        self.down3 = nn.Sequential(ConvBnReLU(c2, c3, 5, 2), ConvBnReLU(c3, c3), ConvBnReLU(c3, c3))
        self.out3 = nn.Conv2d(c3, c3, 1, bias=False)
        self.lateral2 = nn.Conv2d(c2, c3, 1, bias=True)
        self.lateral1 = nn.Conv2d(c1, c3, 1, bias=True)
        self.out2 = nn.Conv2d(c3, c2, 1, bias=False)
        self.out1 = nn.Conv2d(c3, c1, 1, bias=False)

    def forward(self, image: torch.Tensor) -> dict[int, torch.Tensor]:
        """Args: image (B, 3, H, W) in [0, 1]. Returns {1: (B,C1,H/2,W/2), 2: (B,C2,H/4,W/4),
        3: (B,C3,H/8,W/8)} (sizes rounded up for odd inputs)."""
        if image.device.type == "cpu":
            # oneDNN's 2D convolutions run markedly faster on channels-last tensors on CPU.
            image = image.contiguous(memory_format=torch.channels_last)
        x1 = self.down1(self.stem(image))
        x2 = self.down2(x1)
        x3 = self.down3(x2)
        feats = {3: self.out3(x3)}
        # In-place sums: the 64-channel maps at 1/2 resolution dominate the pyramid's memory.
        inter = F.interpolate(x3, size=x2.shape[2:], mode="bilinear", align_corners=False)
        inter += self.lateral2(x2)
        del x2, x3
        feats[2] = self.out2(inter)
        inter = F.interpolate(inter, size=x1.shape[2:], mode="bilinear", align_corners=False)
        inter += self.lateral1(x1)
        del x1
        feats[1] = self.out1(inter)
        return {lvl: f.contiguous() for lvl, f in feats.items()}
