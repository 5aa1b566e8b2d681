"""The CPU fast paths of the 3D convolutions equal torch's conv3d / conv_transpose3d."""
from __future__ import annotations

import pytest
import torch
from torch.nn import functional as F

from zipmvs_ros.model import layers
from zipmvs_ros.model.layers import Conv3d, ConvTranspose3d


@pytest.mark.parametrize("stride", [(1, 1, 1), (1, 2, 2), (2, 2, 2)])
def test_conv3d_matches_reference(stride: tuple[int, int, int]) -> None:
    torch.manual_seed(0)
    conv = Conv3d(4, 6, 3, stride=stride, padding=1)
    x = torch.rand(2, 4, 7, 11, 13)
    expected = F.conv3d(x, conv.weight, conv.bias, stride, 1)
    assert torch.allclose(conv(x), expected, atol=1e-5)


@pytest.mark.parametrize("onednn", [True, False], ids=["onednn", "slice_loop"])
@pytest.mark.parametrize("stride", [(1, 2, 2), (2, 2, 2)])
def test_conv3d_inference_paths_match_reference(onednn: bool, stride: tuple[int, int, int], monkeypatch: pytest.MonkeyPatch) -> None:
    """Inference runs oneDNN directly, or the per-slice loop where torch has no oneDNN."""
    torch.manual_seed(0)
    conv = Conv3d(4, 6, 3, stride=stride, padding=1)
    x = torch.rand(1, 4, 13, 9, 10)
    calls: list[int] = []
    loop = layers._per_depth_slice
    monkeypatch.setattr(layers, "_per_depth_slice", lambda *a: calls.append(1) or loop(*a))
    if not onednn:
        monkeypatch.setattr(torch.backends.mkldnn, "is_available", lambda: False)
    with torch.inference_mode():
        out = conv(x)
        expected = F.conv3d(x, conv.weight, conv.bias, stride, 1)
    assert bool(calls) != onednn
    assert torch.allclose(out, expected, atol=1e-5)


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


def _grads(out: torch.Tensor, params: tuple[torch.Tensor, ...], seed: int = 1) -> tuple[torch.Tensor, ...]:
    g = torch.rand(out.shape, generator=torch.Generator().manual_seed(seed))
    return torch.autograd.grad(out, params, g)


def _assert_close_rel(a: torch.Tensor, b: torch.Tensor, rtol: float = 1e-4) -> None:
    a, b = a.detach(), b.detach()
    scale = float(b.abs().max()) + 1e-6
    assert float((a - b).abs().max()) <= rtol * scale, (float((a - b).abs().max()), scale)


@pytest.mark.parametrize(
    "c_in, c_out, stride, bias",
    [(4, 6, (1, 1, 1), False), (1, 6, (1, 1, 1), True), (1, 6, (1, 1, 1), False), (4, 6, (2, 2, 2), False),
     (4, 6, (1, 2, 2), True), (4, 1, (1, 1, 1), True)],
)
def test_conv3d_training_path_matches_reference(c_in: int, c_out: int, stride: tuple[int, int, int], bias: bool) -> None:
    """Every autograd path of Conv3d (input-stacked taps for one input channel, output-stacked
    taps for one output channel, torch's conv3d otherwise) and the slice-wise inference path
    give torch's conv3d output, and the same gradients for
    input, weight and bias."""
    torch.manual_seed(0)
    conv = Conv3d(c_in, c_out, 3, stride=stride, padding=1, bias=bias)
    x = torch.rand(2, c_in, 7, 11, 13, requires_grad=True)
    params = (x, conv.weight) + ((conv.bias,) if bias else ())
    fast = conv(x)
    ref = F.conv3d(x, conv.weight, conv.bias, stride, 1)
    assert fast.shape == ref.shape
    _assert_close_rel(fast, ref)
    for a, b in zip(_grads(fast, params), _grads(ref, params)):
        _assert_close_rel(a, b)
    with torch.no_grad():
        _assert_close_rel(conv(x), ref)


@pytest.mark.parametrize(
    "stride, out_pad, bias",
    [((1, 2, 2), (0, 1, 1), False), ((1, 2, 2), (0, 1, 1), True), ((2, 2, 2), (1, 1, 1), False), ((2, 2, 2), (1, 1, 1), True)],
)
def test_conv_transpose3d_paths_match_reference(stride: tuple[int, int, int], out_pad: tuple[int, int, int], bias: bool) -> None:
    """The slice-wise inference path (depth stride 1, short depth axis) equals torch's
    conv_transpose3d; training and depth stride 2 are torch's own (gradients checked too)."""
    torch.manual_seed(0)
    deconv = ConvTranspose3d(6, 4, 3, stride=stride, padding=1, output_padding=out_pad, bias=bias)
    x = torch.rand(2, 6, 5, 6, 7, requires_grad=True)
    params = (x, deconv.weight) + ((deconv.bias,) if bias else ())
    fast = deconv(x)
    ref = F.conv_transpose3d(x, deconv.weight, deconv.bias, stride, 1, out_pad)
    assert fast.shape == ref.shape == (2, 4, 5 * stride[0], 12, 14)
    _assert_close_rel(fast, ref)
    for a, b in zip(_grads(fast, params), _grads(ref, params)):
        _assert_close_rel(a, b)
    with torch.no_grad():
        _assert_close_rel(deconv(x), ref)


def test_regularizer_training_gradients_match_torch_3d_convs() -> None:
    """The whole 3D U-Net with the fast layers and with torch's own 3D convs: same logits and
    parameter gradients in training mode (batch statistics)."""
    from torch import nn

    from zipmvs_ros.model.regularization import CostRegularization

    torch.manual_seed(0)
    fast = CostRegularization(1, (8, 16, 32, 32), full_downsampling=True)
    plain = CostRegularization(1, (8, 16, 32, 32), full_downsampling=True)
    plain.load_state_dict(fast.state_dict())
    for module in plain.modules():
        if isinstance(module, ConvTranspose3d):
            module.forward = nn.ConvTranspose3d.forward.__get__(module)  # type: ignore[method-assign]
        elif isinstance(module, Conv3d):
            module.forward = nn.Conv3d.forward.__get__(module)  # type: ignore[method-assign]
    cost = torch.rand(2, 1, 16, 12, 10)
    out_fast, out_plain = fast(cost), plain(cost)
    _assert_close_rel(out_fast, out_plain)
    g_fast = _grads(out_fast, tuple(fast.parameters()))
    g_plain = _grads(out_plain, tuple(plain.parameters()))
    for a, b in zip(g_fast, g_plain):
        _assert_close_rel(a, b, rtol=1e-3)

