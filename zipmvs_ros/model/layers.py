"""Small building blocks shared by the network modules."""
from __future__ import annotations

from contextlib import contextmanager
from typing import Callable, Iterator

import torch
from torch import nn
from torch.nn import functional as F

from zipmvs_ros.model import onednn_fused


def batchnorm_layers(model: nn.Module) -> list[nn.modules.batchnorm._BatchNorm]:
    """Every BatchNorm module of ``model``, in module order."""
    return [m for m in model.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]


@contextmanager
def reestimated_statistics(norms: list[nn.modules.batchnorm._BatchNorm]) -> Iterator[None]:
    """Within the block, ``norms`` forget their running statistics and average (cumulatively,
    momentum None) those of every training-mode forward that passes through them; their momenta
    are restored on exit. Putting the layers in training mode is the caller's choice."""
    momenta = [n.momentum for n in norms]
    for n in norms:
        n.reset_running_stats()
        n.momentum = None
    try:
        yield
    finally:
        for n, momentum in zip(norms, momenta):
            n.momentum = momentum


class ConvBnReLU(nn.Sequential):
    """2D conv (no bias) -> BatchNorm -> ReLU. Input (B, C_in, H, W) -> (B, C_out, H', W')."""

    def __init__(self, c_in: int, c_out: int, kernel: int = 3, stride: int = 1) -> None:
        super().__init__(
            nn.Conv2d(c_in, c_out, kernel, stride=stride, padding=kernel // 2, bias=False),
            nn.BatchNorm2d(c_out),
            nn.ReLU(inplace=True),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # Folded (BatchNorm an Identity) at CPU inference: conv + ReLU as one oneDNN call.
        if isinstance(self[1], nn.Identity) and onednn_fused.applies(x, self):
            return onednn_fused.conv(x, self[0], relu=True)
        return super().forward(x)


def _depth_taps_supported(kernel: tuple[int, ...], padding: tuple[int, ...], dilation: tuple[int, ...], groups: int) -> bool:
    return kernel[0] == 3 and padding[0] == 1 and dilation == (1, 1, 1) and groups == 1


def _per_depth_slice(
    x: torch.Tensor, d_out: int, taps: Callable[[int], tuple[int, int, int]], conv2d: Callable[[torch.Tensor], torch.Tensor]
) -> torch.Tensor:
    """Run a 3-tap-in-depth 3D (transposed) convolution as one 2D op per output depth slice.

    The inference path: the loop keeps the temporary at 3/D of the input. Under autograd the
    slice reads would each create a zero-filled full-size gradient, so training does not use it.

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


def _stack_depth_taps(x: torch.Tensor) -> torch.Tensor:
    """Every output slice's three depth taps at once, folded into the batch (the training path of
    a depth-stride-1 conv).

    Output slice ``o`` stacks the input slices ``o - 1``, ``o``, ``o + 1`` (zeros outside
    [0, D)) on the channel axis, tap-major.

    Args:
        x: (B, C, D, H, W).

    Returns:
        (B * D, 3C, H, W), row ``b * D + o`` for batch element b, output slice o.
    """
    b, c, d, h, w = x.shape
    padded = F.pad(x, (0, 0, 0, 0, 1, 1))
    taps = torch.stack([padded[:, :, k : k + d] for k in range(3)], dim=1)  # (B, 3, C, D, H, W)
    return taps.permute(0, 3, 1, 2, 4, 5).reshape(b * d, 3 * c, h, w)


def _unfold_depth(y: torch.Tensor, b: int) -> torch.Tensor:
    """(B * D, C, H, W) output-slice-major rows -> (B, C, D, H, W)."""
    return y.view(b, y.shape[0] // b, *y.shape[1:]).transpose(1, 2)


def _fold_depth(x: torch.Tensor) -> torch.Tensor:
    """(B, C, D, H, W) -> (B * D, C, H, W), slice-major rows."""
    b, c, d, h, w = x.shape
    return x.transpose(1, 2).reshape(b * d, c, h, w)


class Conv3d(nn.Conv3d):
    """nn.Conv3d with CPU paths for inference and training.

    Inference on the CPU calls oneDNN's convolution directly (``aten.mkldnn_convolution``):
    torch's conv3d dispatch picks its im2col fallback for some volume shapes, whose workspace
    took the level-3 U-Net from 11 MB to 55 MB at 32x40 and from 24 MB to 123 MB at 48x60 (and
    would break the memory model and cap); oneDNN direct kept the slice loop's peak everywhere
    and ran the U-Nets 1.3-5x faster (level 1 at 256x368: 119 vs 151 ms; level 3 at 32x40:
    10 vs 49 ms). Without oneDNN, one 2D conv per output slice over the three input slices
    stacked on the channel axis (the temporary is 3/D of the input).

    Under autograd, the single-output-channel
    probability head runs one conv of every input slice with the taps stacked on the output
    channels (torch's conv3d backward is slow with one output map) and a single-input-channel
    layer stacks the taps on the input channels (all slices folded into the batch, no per-slice
    graph nodes). Everything else is torch's conv3d. Same weights, same result.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.device.type != "cpu" or not _depth_taps_supported(self.kernel_size, self.padding, self.dilation, self.groups):
            return super().forward(x)
        sd = self.stride[0]
        d_out = (x.shape[2] + 2 - 3) // sd + 1
        if torch.is_grad_enabled():
            return self._train_forward(x)
        if torch.backends.mkldnn.is_available() and x.dtype == torch.float32:
            return torch.ops.aten.mkldnn_convolution(
                x.contiguous(), self.weight, self.bias, self.padding, self.stride, self.dilation, self.groups
            )
        weight = torch.cat([self.weight[:, :, k] for k in range(3)], dim=1)  # (Cout, 3C, kh, kw)
        return _per_depth_slice(
            x, d_out, lambda o: (o * sd - 1, o * sd, o * sd + 1),
            lambda s: F.conv2d(s, weight, self.bias, self.stride[1:], self.padding[1:]),
        )

    def _train_forward(self, x: torch.Tensor) -> torch.Tensor:
        """The autograd path, (B, C, D, H, W) -> (B, C_out, D', H', W') (class docstring)."""
        b, c_in, c_out = x.shape[0], self.in_channels, self.out_channels
        if self.stride != (1, 1, 1) or (c_out != 1 and c_in != 1):
            return super().forward(x)
        if c_out == 1:
            taps = torch.cat([self.weight[:, :, k] for k in range(3)], dim=0)  # (3, C, kh, kw)
            z = _unfold_depth(F.conv2d(_fold_depth(x), taps, None, 1, self.padding[1:]), b)  # (B, 3, D, H, W)
            zp = F.pad(z, (0, 0, 0, 0, 1, 1))
            d = x.shape[2]
            y = zp[:, 0:1, 0:d] + zp[:, 1:2, 1 : d + 1] + zp[:, 2:3, 2 : d + 2]
            return y if self.bias is None else y + self.bias.view(1, -1, 1, 1, 1)
        weight = torch.cat([self.weight[:, :, k] for k in range(3)], dim=1)  # (Cout, 3, kh, kw)
        y = F.conv2d(_stack_depth_taps(x), weight, self.bias, 1, self.padding[1:])
        return _unfold_depth(y, b)


class ConvTranspose3d(nn.ConvTranspose3d):
    """nn.ConvTranspose3d with a CPU inference path for depth stride 1 (the (1, 2, 2) decoders):
    out[d] = sum_k convT2d(x[d + 1 - k], W[:, :, k]), the three taps stacked on the channel
    axis, one 2D transposed conv per output slice. Training and depth stride 2 use torch's
    conv_transpose3d (measured faster there)."""

    def forward(self, x: torch.Tensor, output_size: list[int] | None = None) -> torch.Tensor:
        if (
            torch.is_grad_enabled()
            or x.device.type != "cpu"
            or output_size is not None
            or self.stride[0] != 1
            or self.output_padding[0] != 0
            or not _depth_taps_supported(self.kernel_size, self.padding, self.dilation, self.groups)
        ):
            return super().forward(x, output_size)
        weight = torch.cat([self.weight[:, :, k] for k in range(3)], dim=0)  # (3Cin, Cout, kh, kw)
        stride, padding, out_pad = self.stride[1:], self.padding[1:], self.output_padding[1:]
        return _per_depth_slice(
            x, x.shape[2], lambda o: (o + 1, o, o - 1),
            lambda s: F.conv_transpose2d(s, weight, self.bias, stride, padding, out_pad),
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
