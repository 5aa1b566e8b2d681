"""The CPU fast paths of the 3D convolutions equal torch's conv3d / conv_transpose3d."""
from __future__ import annotations

import pytest
import torch
from torch.nn import functional as F

from zipmvs_ros.model.layers import Conv3d, ConvTranspose3d


@pytest.mark.parametrize("stride", [(1, 1, 1), (1, 2, 2), (2, 2, 2)])
def test_conv3d_matches_reference(stride: tuple[int, int, int]) -> None:
    torch.manual_seed(0)
    conv = Conv3d(4, 6, 3, stride=stride, padding=1)
    x = torch.rand(2, 4, 7, 11, 13)
    expected = F.conv3d(x, conv.weight, conv.bias, stride, 1)
    assert torch.allclose(conv(x), expected, atol=1e-5)


def test_conv_transpose3d_matches_reference() -> None:
    torch.manual_seed(0)
    deconv = ConvTranspose3d(6, 4, 3, stride=(1, 2, 2), padding=1, output_padding=(0, 1, 1))
    x = torch.rand(2, 6, 5, 6, 7)
    expected = F.conv_transpose3d(x, deconv.weight, deconv.bias, (1, 2, 2), 1, (0, 1, 1))
    out = deconv(x)
    assert out.shape == (2, 4, 5, 12, 14)
    assert torch.allclose(out, expected, atol=1e-5)


def test_fast_path_gradients_match() -> None:
    torch.manual_seed(0)
    conv = Conv3d(3, 5, 3, stride=(1, 2, 2), padding=1)
    x = torch.rand(1, 3, 5, 8, 9, requires_grad=True)
    conv(x).square().sum().backward()
    g_fast, gw_fast = x.grad.clone(), conv.weight.grad.clone()
    x.grad = None
    conv.weight.grad = None
    F.conv3d(x, conv.weight, conv.bias, (1, 2, 2), 1).square().sum().backward()
    assert torch.allclose(g_fast, x.grad, atol=1e-4) and torch.allclose(gw_fast, conv.weight.grad, atol=1e-4)
