"""The oneDNN conv + ReLU paths (onednn_fused.py) compute what the plain layers compute, and run
only for folded, eval-mode, float32 CPU inference."""
from __future__ import annotations

import pytest
import torch

from zipmvs_ros.model import onednn_fused
from zipmvs_ros.model.bn_folding import fold_batchnorm
from zipmvs_ros.model.config import ZipMVSConfig
from zipmvs_ros.model.gds import DepthSpeculator
from zipmvs_ros.model.layers import ConvBnReLU
from zipmvs_ros.model.regularization import CostRegularization
from zipmvs_ros.model.zipmvs import ZipMVS
from test_model_shapes import make_inputs


@pytest.fixture(autouse=True)
def _need_onednn() -> None:
    if not onednn_fused.available():
        pytest.fail("this torch build has no oneDNN fused convolutions (the CPU wheel make test installs has them)")


def _randomise_batchnorm(module: torch.nn.Module, seed: int) -> None:
    """Running statistics and affine terms as after training (folding then changes the weights)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in module.modules():
            if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
                m.running_mean.copy_(0.4 * torch.rand(m.running_mean.shape, generator=g) - 0.2)
                m.running_var.copy_(0.5 + 1.5 * torch.rand(m.running_var.shape, generator=g))
                m.weight.copy_(0.5 + torch.rand(m.weight.shape, generator=g))
                m.bias.copy_(0.2 * torch.rand(m.bias.shape, generator=g) - 0.1)


class _Counter:
    """Counts the calls of one onednn_fused function while delegating to it."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch, name: str) -> None:
        self.calls = 0
        original = getattr(onednn_fused, name)

        def counted(*args: object, **kwargs: object) -> torch.Tensor:
            self.calls += 1
            return original(*args, **kwargs)

        monkeypatch.setattr(onednn_fused, name, counted)


# Level 3 (stride 2 everywhere, 48 hypotheses) and levels 2/1 (stride (1, 2, 2), 5 hypotheses);
# odd sizes make the decoders resize onto their skip connections.
@pytest.mark.parametrize(
    "full, shape",
    [(True, (1, 1, 48, 16, 20)), (True, (2, 1, 12, 13, 17)), (False, (1, 1, 5, 32, 46)), (False, (2, 8, 5, 15, 23))],
)
def test_folded_regularizer_on_the_fused_path_equals_the_plain_network(
    full: bool, shape: tuple[int, ...], monkeypatch: pytest.MonkeyPatch
) -> None:
    torch.manual_seed(1)
    net = CostRegularization(shape[1], (8, 16, 32, 32), full_downsampling=full)
    _randomise_batchnorm(net, 2)
    net.eval()
    cost = torch.randn(shape, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        expected = net(cost)  # BatchNorm not folded: the plain layers
    folded = fold_batchnorm(net)
    deconvs = _Counter(monkeypatch, "conv_transpose")
    with torch.inference_mode():
        got = folded(cost)
    assert deconvs.calls == 3  # the three decoders ran fused
    assert got.shape == expected.shape == (shape[0], shape[2], shape[3], shape[4])
    assert got.is_contiguous()
    torch.testing.assert_close(got, expected, rtol=1e-4, atol=1e-4)


def test_fused_path_is_not_taken_under_autograd_in_training_or_unfolded(monkeypatch: pytest.MonkeyPatch) -> None:
    net = fold_batchnorm(CostRegularization(1, (8, 16, 32, 32), full_downsampling=False))
    cost = torch.randn(1, 1, 5, 16, 20)
    deconvs = _Counter(monkeypatch, "conv_transpose")
    net(cost)  # autograd on
    with torch.no_grad():
        net.train()
        net(cost)  # training mode (e.g. BatchNorm re-estimation runs without autograd)
        net.eval()
        CostRegularization(1, (8, 16, 32, 32), full_downsampling=False).eval()(cost)  # BatchNorm not folded
    assert deconvs.calls == 0
    with torch.no_grad():
        net(cost.double().float())
    assert deconvs.calls == 3


def test_fused_path_is_off_where_onednn_is_missing(monkeypatch: pytest.MonkeyPatch) -> None:
    torch.manual_seed(4)
    layer = ConvBnReLU(3, 8)
    _randomise_batchnorm(layer, 5)
    folded = fold_batchnorm(layer)
    x = torch.rand(1, 3, 20, 24)
    with torch.inference_mode():
        fused = folded(x)
        monkeypatch.setattr(onednn_fused, "available", lambda: False)
        convs = _Counter(monkeypatch, "conv")
        plain = folded(x)
    assert convs.calls == 0
    torch.testing.assert_close(fused, plain, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("channels_last", [False, True])
def test_folded_conv_bn_relu_equals_the_plain_layer(channels_last: bool, monkeypatch: pytest.MonkeyPatch) -> None:
    torch.manual_seed(6)
    layer = ConvBnReLU(8, 16, kernel=5, stride=2)
    _randomise_batchnorm(layer, 7)
    layer.eval()
    x = torch.randn(2, 8, 31, 40)
    if channels_last:
        x = x.contiguous(memory_format=torch.channels_last)
    with torch.no_grad():
        expected = layer(x)
    folded = fold_batchnorm(layer)
    convs = _Counter(monkeypatch, "conv")
    with torch.inference_mode():
        got = folded(x)
    assert convs.calls == 1
    assert bool((got == 0).any()) and bool((got > 0).any())  # the ReLU clipped part of the output
    torch.testing.assert_close(got, expected, rtol=1e-4, atol=1e-5)


def test_speculator_head_on_the_fused_path_equals_the_plain_head(monkeypatch: pytest.MonkeyPatch) -> None:
    torch.manual_seed(8)
    gds = DepthSpeculator(16, 4, 4.0).eval()
    hidden = torch.randn(1, gds.hidden, 17, 23).contiguous(memory_format=torch.channels_last)
    with torch.no_grad():
        expected = gds.head(hidden)
    convs = _Counter(monkeypatch, "conv")
    with torch.inference_mode():
        got = gds._head(hidden)
    assert convs.calls == 3
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-6)


def test_network_on_the_fused_paths_equals_the_unfolded_network() -> None:
    """The whole forward: folded (fused conv + ReLU, fused U-Nets) against the plain eval network."""
    torch.manual_seed(0)
    model = ZipMVS(ZipMVSConfig())
    _randomise_batchnorm(model, 9)
    model.eval()
    inputs = make_inputs(1, 3, 64, 80)
    with torch.no_grad():
        plain = model(*inputs)
    with torch.inference_mode():
        fused = fold_batchnorm(model)(*inputs)
    torch.testing.assert_close(fused.depth, plain.depth, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(fused.confidence, plain.confidence, rtol=1e-3, atol=1e-3)
