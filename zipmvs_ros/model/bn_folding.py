"""Fold eval-mode BatchNorm into the preceding convolution for inference.

conv -> BN(gamma, beta, mean, var) equals one conv with weight * s and bias (b - mean) * s + beta,
s = gamma / sqrt(var + eps). Folding removes one full-size temporary per layer (memory) and a
pass over it (time). Works on a copy; the original (trainable, checkpointable) model is untouched.
"""
from __future__ import annotations

import copy

import torch
from torch import nn

_CONVS = (nn.Conv2d, nn.Conv3d, nn.ConvTranspose2d, nn.ConvTranspose3d)
_BNS = (nn.BatchNorm2d, nn.BatchNorm3d)


def _fold(conv: nn.Module, bn: nn.Module) -> None:
    scale = bn.weight.detach() / torch.sqrt(bn.running_var + bn.eps)
    shape = [1] * conv.weight.dim()
    # Output channels are dim 0 for convs and dim 1 for transposed convs.
    out_dim = 1 if isinstance(conv, (nn.ConvTranspose2d, nn.ConvTranspose3d)) else 0
    shape[out_dim] = -1
    with torch.no_grad():
        conv.weight.mul_(scale.view(shape))
        bias = conv.bias.detach() if conv.bias is not None else torch.zeros_like(bn.running_mean)
        new_bias = (bias - bn.running_mean) * scale + bn.bias.detach()
        conv.bias = nn.Parameter(new_bias)


def fold_batchnorm(model: nn.Module) -> nn.Module:
    """Return an eval-mode copy of ``model`` with every (conv, BatchNorm) pair folded.

    Pairs are found as consecutive children of an nn.Sequential and as the ``deconv``/``bn``
    attributes of the U-Net decoders; each folded BatchNorm becomes an Identity.
    """
    folded = copy.deepcopy(model).eval()
    for module in folded.modules():
        if isinstance(module, nn.Sequential):
            names = list(module._modules.keys())
            for a, b in zip(names, names[1:]):
                conv, bn = module._modules[a], module._modules[b]
                if isinstance(conv, _CONVS) and isinstance(bn, _BNS):
                    _fold(conv, bn)
                    module._modules[b] = nn.Identity()
        deconv, bn = getattr(module, "deconv", None), getattr(module, "bn", None)
        if isinstance(deconv, _CONVS) and isinstance(bn, _BNS):
            _fold(deconv, bn)
            module.bn = nn.Identity()
    return folded
