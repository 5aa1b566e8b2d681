"""Small building blocks shared by the network modules."""
from __future__ import annotations

from typing import Callable

import torch
from torch import nn
from torch.nn import functional as F


class ConvBnReLU(nn.Sequential):
    """2D conv (no bias) -> BatchNorm -> ReLU. Input (B, C_in, H, W) -> (B, C_out, H', W')."""

    def __init__(self, c_in: int, c_out: int, kernel: int = 3, stride: int = 1) -> None:
        super().__init__(
            nn.Conv2d(c_in, c_out, kernel, stride=stride, padding=kernel // 2, bias=False),
            nn.BatchNorm2d(c_out),
            nn.ReLU(inplace=True),
        )


def _depth_taps_supported(kernel: tuple[int, ...], padding: tuple[int, ...], dilation: tuple[int, ...], groups: int) -> bool:
    return kernel[0] == 3 and padding[0] == 1 and dilation == (1, 1, 1) and groups == 1


def _per_depth_slice(
    x: torch.Tensor, d_out: int, taps: Callable[[int], tuple[int, int, int]], conv2d: Callable[[torch.Tensor], torch.Tensor]
) -> torch.Tensor:
    """Run a 3-tap-in-depth 3D (transposed) convolution as one 2D op per output depth slice.

    Args:
        x: (B, C, D, H, W).
        d_out: output depth.
        taps: output slice index -> the three input slice indices stacked on the channel axis
            (indices outside [0, D) read zeros).
        conv2d: the 2D op on the stacked (B, 3C, H, W) slices.

    Returns:
        (B, C_out, d_out, H', W').
    """
    b, c, d, h, w = x.shape
    zeros = x.new_zeros(b, c, h, w)
    out: torch.Tensor | None = None
    for o in range(d_out):
        stacked = torch.cat([x[:, :, i] if 0 <= i < d else zeros for i in taps(o)], dim=1)
        y = conv2d(stacked.contiguous(memory_format=torch.channels_last))
        if out is None:
            out = x.new_empty(b, y.shape[1], d_out, y.shape[2], y.shape[3])
        out[:, :, o] = y
    if out is None:
        raise ValueError("empty depth axis")
    return out


class Conv3d(nn.Conv3d):
    """nn.Conv3d whose CPU forward runs as 2D convolutions (same weights, same result).

    PyTorch's CPU conv3d falls back to a slow im2col kernel; a 3-tap depth kernel is instead
    computed per output depth slice as one 2D conv over the three input slices stacked on the
    channel axis. The loop over slices also keeps the temporary at 3/D of the input.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.device.type != "cpu" or not _depth_taps_supported(self.kernel_size, self.padding, self.dilation, self.groups):
            return super().forward(x)
        sd = self.stride[0]
        d_out = (x.shape[2] + 2 - 3) // sd + 1
        weight = torch.cat([self.weight[:, :, k] for k in range(3)], dim=1)  # (Cout, 3C, kh, kw)
        return _per_depth_slice(
            x,
            d_out,
            lambda o: (o * sd - 1, o * sd, o * sd + 1),
            lambda s: F.conv2d(s, weight, self.bias, self.stride[1:], self.padding[1:]),
        )


class ConvTranspose3d(nn.ConvTranspose3d):
    """nn.ConvTranspose3d with a fast CPU path for depth stride 1 (the (1, 2, 2) decoders)."""

    def forward(self, x: torch.Tensor, output_size: list[int] | None = None) -> torch.Tensor:
        if (
            x.device.type != "cpu"
            or output_size is not None
            or self.stride[0] != 1
            or self.output_padding[0] != 0
            or not _depth_taps_supported(self.kernel_size, self.padding, self.dilation, self.groups)
        ):
            return super().forward(x, output_size)
        # out[d] = sum_k convT2d(x[d + 1 - k], W[:, :, k]); stack taps k = 0, 1, 2 on channels.
        weight = torch.cat([self.weight[:, :, k] for k in range(3)], dim=0)  # (3Cin, Cout, kh, kw)
        return _per_depth_slice(
            x,
            x.shape[2],
            lambda o: (o + 1, o, o - 1),
            lambda s: F.conv_transpose2d(s, weight, self.bias, self.stride[1:], self.padding[1:], self.output_padding[1:]),
        )


class ConvBnReLU3d(nn.Sequential):
    """3D conv (no bias) -> BatchNorm -> ReLU. Input (B, C_in, D, H, W)."""

    def __init__(
        self,
        c_in: int,
        c_out: int,
        kernel: int = 3,
        stride: int | tuple[int, int, int] = 1,
    ) -> None:
        super().__init__(
            Conv3d(c_in, c_out, kernel, stride=stride, padding=kernel // 2, bias=False),
            nn.BatchNorm3d(c_out),
            nn.ReLU(inplace=True),
        )


def resize_to(x: torch.Tensor, size: tuple[int, ...], mode: str = "nearest") -> torch.Tensor:
    """Interpolate the spatial dims of ``x`` to ``size`` when they differ (no-op otherwise)."""
    if tuple(x.shape[2:]) == tuple(size):
        return x
    if mode == "nearest":
        return nn.functional.interpolate(x, size=size, mode="nearest")
    return nn.functional.interpolate(x, size=size, mode=mode, align_corners=False)
