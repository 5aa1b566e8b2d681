"""3D U-Net cost-volume regulariser: aggregated cost (B, C, D, H, W) -> logits (B, D, H, W).

Three downsampling stages, one strided 3x3x3 Conv-BN-ReLU each (the paper fixes kernels and
strides, not the depth of each stage; one conv per stage keeps the 5 x H/2 x W/2 volume of
level 1 affordable on an embedded CPU), transposed-conv decoders with skip connections. At level 3 the kernels are 3x3x3 with stride 2 in every dimension;
at levels 2 and 1 (5 hypotheses) the stride is (1, 2, 2) so the depth axis is kept. Decoder
outputs are resized (nearest) to their skip connection when sizes differ, so any input size
works without resizing the images (e.g. 1200 x 1600, whose level maps are not divisible by 8).
"""
from __future__ import annotations

import torch
from torch import nn

from zipmvs_ros.model import onednn_fused
from zipmvs_ros.model.cpu_kernels import CpuKernels, one_input_block, one_output_conv
from zipmvs_ros.model.layers import Conv3d, ConvBnReLU3d, ConvTranspose3d, resize_to


class _Up(nn.Module):
    """Transposed 3D conv + BN + ReLU, resized onto the skip tensor's size, plus the skip."""

    def __init__(self, c_in: int, c_out: int, stride: tuple[int, int, int]) -> None:
        super().__init__()
        out_pad = tuple(s - 1 for s in stride)
        self.deconv = ConvTranspose3d(c_in, c_out, 3, stride=stride, padding=1, output_padding=out_pad, bias=False)
        self.bn = nn.BatchNorm3d(c_out)

    def forward(self, x: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        y = resize_to(torch.relu(self.bn(self.deconv(x))), tuple(skip.shape[2:]))
        # In place only without autograd: ReLU's backward needs its output intact.
        return y + skip if torch.is_grad_enabled() else y.add_(skip)

    def fused_forward(self, x: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        """``forward`` for a folded decoder (``bn`` is Identity) at CPU inference: the transposed
        conv and its ReLU in one oneDNN call (channels-last-3d in and out)."""
        y = resize_to(onednn_fused.conv_transpose(x, self.deconv, relu=True), tuple(skip.shape[2:]))
        return y.add_(skip)


class CostRegularization(nn.Module):
    """3-stage 3D U-Net.

    Args:
        in_channels: channels of the aggregated cost (1 with group averaging, G otherwise).
        channels: (c0, c1, c2, c3) per U-Net stage, finest first.
        full_downsampling: stride 2 on the depth axis too (level 3) or (1, 2, 2) (levels 2, 1).
    """

    def __init__(self, in_channels: int, channels: tuple[int, int, int, int], full_downsampling: bool) -> None:
        super().__init__()
        c0, c1, c2, c3 = channels
        stride = (2, 2, 2) if full_downsampling else (1, 2, 2)
        self.enc0 = ConvBnReLU3d(in_channels, c0)
        self.enc1 = ConvBnReLU3d(c0, c1, stride=stride)
        self.enc2 = ConvBnReLU3d(c1, c2, stride=stride)
        self.enc3 = ConvBnReLU3d(c2, c3, stride=stride)
        self.up3 = _Up(c3, c2, stride)
        self.up2 = _Up(c2, c1, stride)
        self.up1 = _Up(c1, c0, stride)
        self.prob = Conv3d(c0, 1, 3, padding=1)

    def _folded(self) -> bool:
        """Every BatchNorm folded into its convolution (``bn_folding.fold_batchnorm``)."""
        encoders = (self.enc0, self.enc1, self.enc2, self.enc3)
        decoders = (self.up3, self.up2, self.up1)
        return all(isinstance(e[1], nn.Identity) for e in encoders) and all(isinstance(u.bn, nn.Identity) for u in decoders)

    def _fused_forward(self, cost: torch.Tensor, kernels: CpuKernels | None) -> torch.Tensor:
        """The folded network at CPU inference, every volume channels-last-3d, each conv (or
        transposed conv) with its ReLU one oneDNN call: the same function as ``forward`` (the
        decoders 3-4x faster than the per-slice path, the U-Net of level 1 at 5 x 256 x 368
        65 -> 44 ms on this project's 2-core Xeon)."""
        # The first layer reads the 1-channel cost: the one-input kernel where loaded (it writes
        # channels-last-3d; oneDNN's output is converted), the rest then stays channels-last.
        x0 = one_input_block(kernels, cost, self.enc0)
        x1 = onednn_fused.conv(x0, self.enc1[0], relu=True)
        x2 = onednn_fused.conv(x1, self.enc2[0], relu=True)
        x3 = onednn_fused.conv(x2, self.enc3[0], relu=True)
        y = self.up3.fused_forward(x3, x2)
        del x3, x2
        y = self.up2.fused_forward(y, x1)
        del x1
        y = self.up1.fused_forward(y, x0)
        del x0
        # The one-output-channel head: oneDNN leaves most vector lanes idle there; the fused
        # kernel (cpu_kernels.py) is 4-5x faster where it is loaded.
        return one_output_conv(kernels, y, self.prob).squeeze(1).contiguous()

    def forward(self, cost: torch.Tensor, kernels: CpuKernels | None = None) -> torch.Tensor:
        """Args: cost (B, C_in, D, H, W); kernels: the fused CPU kernels (inference only).
        Returns logits (B, D, H, W)."""
        if onednn_fused.applies(cost, self) and self._folded():
            return self._fused_forward(cost, kernels)
        x0 = self.enc0(cost)
        x1 = self.enc1(x0)
        x2 = self.enc2(x1)
        x3 = self.enc3(x2)
        y = self.up3(x3, x2)
        del x3, x2
        y = self.up2(y, x1)
        del x1
        y = self.up1(y, x0)
        return self.prob(y).squeeze(1)
