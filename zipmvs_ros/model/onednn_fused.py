"""oneDNN convolutions with the ReLU fused in, for CPU inference of BatchNorm-folded layers.

PyTorch's CPU convolution runs conv, then ReLU as a second pass over the output; oneDNN can
apply the ReLU as a post-op while the output is still in registers. Its transposed 3D
convolution on channels-last-3d volumes is also several times faster than torch's
``slow_conv_transpose3d`` / per-slice fallback (the U-Net decoders: 31 -> 7 ms for the level-1
(16 -> 8, stride (1, 2, 2)) decoder at 5 x 128 x 184, this project's 2-core Xeon).

The ops are ``torch.ops.mkldnn._convolution_pointwise`` and
``torch.ops.mkldnn._convolution_transpose_pointwise``, which torch's inductor uses for the same
fusion. They are not a public API, so ``available()`` checks that they exist (x86 builds with
oneDNN) and every caller keeps its plain path for when they do not. The arithmetic is the same
convolution (results agree with the unfused layers to float rounding; the tests compare).
They are used on x86-64 only (``CHECKED_MACHINES``): on aarch64 (torch 2.10.0's PyPI wheel,
under qemu 7.2) the 2D transposed op died with SIGILL where torch's own ConvTranspose2d ran, so
elsewhere ``available()`` is False, with one warning, and the plain layers run.

Used only where autograd is off, the module is in eval mode and its BatchNorm has been folded
into the convolution (``bn_folding.fold_batchnorm``, what ``DepthEstimator`` runs), on float32
CPU tensors: ``applies(x, module)``.
"""
from __future__ import annotations

import functools
import logging
import platform

import torch
from torch import nn

LOGGER = logging.getLogger(__name__)

# platform.machine() where the fused ops are checked against the plain layers.
CHECKED_MACHINES = frozenset(("x86_64", "AMD64"))


@functools.lru_cache(maxsize=1)
def available() -> bool:
    """True when this torch build has oneDNN and both fused convolution ops, on x86-64."""
    machine = platform.machine()
    if machine not in CHECKED_MACHINES:
        LOGGER.warning(
            "oneDNN fused convolutions not used on %s (checked on x86-64 only); using torch's layers",
            machine or "this architecture",
        )
        return False
    if not torch.backends.mkldnn.is_available():
        return False
    try:
        ops = torch.ops.mkldnn
        return ops._convolution_pointwise is not None and ops._convolution_transpose_pointwise is not None
    except (AttributeError, RuntimeError):
        return False


def applies(x: torch.Tensor, module: nn.Module) -> bool:
    """Whether the fused path may run ``module`` on ``x`` (CPU fp32 inference, eval mode)."""
    return (
        not torch.is_grad_enabled()
        and not module.training
        and x.device.type == "cpu"
        and x.dtype == torch.float32
        and available()
    )


def conv(x: torch.Tensor, layer: nn.Conv2d | nn.Conv3d, relu: bool) -> torch.Tensor:
    """``relu(layer(x))`` (or ``layer(x)``) in one oneDNN call.

    Args:
        x: (B, C_in, H, W) or (B, C_in, D, H, W); channels-last input gives channels-last output.
        layer: the convolution (its bias holds the folded BatchNorm shift).
        relu: apply ReLU as a post-op.

    Returns:
        (B, C_out, H', W') or (B, C_out, D', H', W').
    """
    return torch.ops.mkldnn._convolution_pointwise(
        x,
        layer.weight,
        layer.bias,
        list(layer.padding),
        list(layer.stride),
        list(layer.dilation),
        layer.groups,
        "relu" if relu else "none",
        [],
        "",
    )


def conv_transpose(x: torch.Tensor, layer: nn.ConvTranspose2d | nn.ConvTranspose3d, relu: bool) -> torch.Tensor:
    """``relu(layer(x))`` (or ``layer(x)``) for a transposed convolution, one oneDNN call.

    Args:
        x: (B, C_in, [D,] H, W).
        layer: the transposed convolution (weight (C_in, C_out, k...)).
        relu: apply ReLU as a post-op.

    Returns:
        (B, C_out, [D',] H', W') as torch's transposed convolution sizes it (no ``output_size``).
    """
    return torch.ops.mkldnn._convolution_transpose_pointwise(
        x,
        layer.weight,
        layer.bias,
        list(layer.padding),
        list(layer.output_padding),
        list(layer.stride),
        list(layer.dilation),
        layer.groups,
        "relu" if relu else "none",
        [],
        "",
    )
