"""The fused CPU kernels (sweep, GDS GRU) against the eager ops, and where they are used."""
from __future__ import annotations

import dataclasses
import logging

import numpy as np
import pytest
import torch

from zipmvs_ros.core.frame import Frame
from zipmvs_ros.core.pipeline import DepthEstimator
from zipmvs_ros.model import cpu_kernels as ck
from zipmvs_ros.model import onednn_fused
from zipmvs_ros.model.bn_folding import fold_batchnorm
from zipmvs_ros.model.config import ZipMVSConfig
from zipmvs_ros.model.cost_volume import MIN_Z, ViewWeightNet, group_correlation, make_geometry, warp_features
from zipmvs_ros.model.export import DepthConfidenceNet
from zipmvs_ros.model.inference import predict
from zipmvs_ros.model import zipmvs as zipmvs_module
from zipmvs_ros.model.zipmvs import ZipMVS


@pytest.fixture(scope="module")
def kernels() -> ck.CpuKernels:
    ops = ck.load_cpu_kernels()
    if ops is None:
        pytest.fail("the fused CPU kernels did not build (gcc and ninja are installed by make test)")
    return ops


def _geometry(b: int, h: int, w: int, hs: int, ws: int, seed: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-batch cameras with a sideways and forward baseline: some projections leave the source
    image, and with a source camera placed in front of part of the scene some points fall behind it."""
    g = torch.Generator().manual_seed(seed)
    K_ref = torch.tensor([[w * 0.9, 0.0, (w - 1) / 2], [0.0, w * 0.9, (h - 1) / 2], [0.0, 0.0, 1.0]]).repeat(b, 1, 1)
    K_src = torch.tensor([[ws * 0.8, 0.0, (ws - 1) / 2], [0.0, ws * 0.8, (hs - 1) / 2], [0.0, 0.0, 1.0]]).repeat(b, 1, 1)
    T = torch.eye(4).repeat(b, 1, 1)
    T[:, 0, 3] = -0.4 + 0.2 * torch.rand(b, generator=g)
    T[:, 1, 3] = 0.1 * torch.rand(b, generator=g)
    T[:, 2, 3] = -1.5  # source camera 1.5 in front of the reference: depths below 1.5 are behind it
    yaw = 0.1 * torch.rand(b, generator=g)
    T[:, 0, 0], T[:, 0, 2], T[:, 2, 0], T[:, 2, 2] = yaw.cos(), yaw.sin(), -yaw.sin(), yaw.cos()
    return K_ref, K_src, T


@pytest.mark.parametrize("c, groups, d", [(64, 8, 12), (32, 8, 5), (16, 8, 5), (16, 4, 3), (8, 8, 2)])
def test_kernel_equals_eager_warp_and_correlation(kernels: ck.CpuKernels, c: int, groups: int, d: int) -> None:
    b, h, w, hs, ws = 2, 12, 37, 14, 15  # 444 pixels: not a multiple of the kernel's pixel block
    g = torch.Generator().manual_seed(c * 10 + groups)
    ref = torch.randn(b, c, h, w, generator=g)
    src = torch.randn(b, c, hs, ws, generator=g)
    K_ref, K_src, T = _geometry(b, h, w, hs, ws, seed=c)
    geom = make_geometry(K_ref, K_src, T, (h, w), (hs, ws))
    depth = 0.5 + 6.0 * torch.rand(b, d, h, w, generator=g)
    with torch.inference_mode():
        expected = group_correlation(ref, warp_features(src, geom, depth), groups)
        got = ck.fused_group_correlation(kernels, ref, src, geom.rays, geom.offset, depth, groups, MIN_Z)
    assert got.shape == (b, groups, d, h, w)
    # The geometry covers all three cases the kernel distinguishes.
    z = (geom.rays.unsqueeze(2) * depth.reshape(b, 1, d, h * w) + geom.offset.unsqueeze(3))[:, 2]
    assert bool((z <= MIN_Z).any()) and bool((z > MIN_Z).any())
    assert bool((expected == 0).any()) and bool((expected != 0).float().mean() > 0.3)
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-5)
    with torch.inference_mode():
        mean = ck.fused_group_correlation(kernels, ref, src, geom.rays, geom.offset, depth, groups, MIN_Z, True)
    torch.testing.assert_close(mean, expected.mean(dim=1, keepdim=True), rtol=1e-5, atol=1e-5)


def test_kernel_accepts_channels_last_inputs(kernels: ck.CpuKernels) -> None:
    b, c, h, w = 1, 32, 10, 13
    g = torch.Generator().manual_seed(3)
    ref = torch.randn(b, c, h, w, generator=g).contiguous(memory_format=torch.channels_last)
    src = torch.randn(b, c, h, w, generator=g).contiguous(memory_format=torch.channels_last)
    K_ref, K_src, T = _geometry(b, h, w, h, w, seed=4)
    geom = make_geometry(K_ref, K_src, T, (h, w), (h, w))
    depth = 2.0 + torch.rand(b, 5, h, w, generator=g)
    with torch.inference_mode():
        expected = group_correlation(ref, warp_features(src, geom, depth), 8)
        got = ck.fused_group_correlation(kernels, ref, src, geom.rays, geom.offset, depth, 8, MIN_Z)
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("hidden, samples", [(8, 4), (5, 3), (16, 2)])
def test_gru_kernel_equals_eager_sampling_and_loop(kernels: ck.CpuKernels, hidden: int, samples: int) -> None:
    """Pixel counts that are not a multiple of the kernel's block, two batch elements, samples
    off every image border (border padding), large pre-activations (the exp clamp) and every
    hidden size up to the config's."""
    g = torch.Generator().manual_seed(hidden)
    b, h, w = 2, 13, 37 + hidden
    n = b * h * w
    fx_init = 3.0 * torch.randn(hidden, n, generator=g)
    fx_gates = 3.0 * torch.randn(3 * hidden, n, generator=g)
    fx_gates[:, :7] *= 40.0
    w_init_d, w_gate_d = torch.randn(hidden, 1, generator=g), torch.randn(3 * hidden, 1, generator=g)
    # Hidden weights of a trained GRU's size (|W| ~ 0.3): with N(0, 1) ones the recurrence
    # amplifies float rounding of the samples ~1000x over three steps.
    w_zr, w_c = 0.3 * torch.randn(2 * hidden, hidden, generator=g), 0.3 * torch.randn(hidden, hidden, generator=g)
    norm_depth = torch.rand(b, 1, h, w, generator=g)
    outer = 6.0 * torch.randn(b, 2, h, w, generator=g)  # many samples leave the image
    fractions = torch.arange(samples, 0, -1, dtype=torch.float32) / samples
    # The eager path of DepthSpeculator: grid in [-1, 1], grid_sample with border padding.
    ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32), indexing="ij")
    offsets = outer.permute(0, 2, 3, 1).unsqueeze(1) * fractions.view(1, -1, 1, 1, 1)  # (B, S, H, W, 2)
    gx = (xs + offsets[..., 0]) * (2.0 / (w - 1)) - 1.0
    gy = (ys + offsets[..., 1]) * (2.0 / (h - 1)) - 1.0
    assert bool((gx.abs() > 1).any()) and bool((gy.abs() > 1).any())
    grid = torch.stack([gx, gy], dim=-1).view(b, samples * h, w, 2)
    sampled = torch.nn.functional.grid_sample(norm_depth, grid, mode="bilinear", padding_mode="border", align_corners=True)
    sampled = sampled.view(b, samples, h * w).transpose(0, 1).reshape(samples, 1, n)
    hid = torch.tanh(torch.addcmul(fx_init, w_init_d, sampled[0]))
    for step in range(1, samples):
        gates = torch.addcmul(fx_gates, w_gate_d, sampled[step])
        zr = torch.sigmoid(torch.addmm(gates[: 2 * hidden], w_zr, hid))
        cand = torch.tanh(torch.addmm(gates[2 * hidden :], w_c, zr[hidden:] * hid))
        hid = torch.lerp(hid, cand, zr[:hidden])
    got = ck.fused_gru(kernels, fx_init, fx_gates, w_init_d, w_gate_d, w_zr, w_c, norm_depth, outer, fractions)
    assert got.shape == (hidden, n)
    torch.testing.assert_close(got, hid, rtol=0, atol=2e-6)


@pytest.mark.parametrize("hidden, b, h, w", [(8, 1, 5, 37), (8, 2, 3, 16), (16, 1, 4, 17), (8, 1, 1, 1), (8, 1, 6, 50)])
def test_gds_head_kernel_equals_the_head(kernels: ck.CpuKernels, hidden: int, b: int, h: int, w: int) -> None:
    """Both hidden sizes, two batch elements, widths below, at and around the 16-pixel chunks,
    a single pixel (only the centre tap)."""
    from zipmvs_ros.model.gds import DepthSpeculator

    torch.manual_seed(hidden + h * w)
    head = DepthSpeculator(16, 4, 4.0, hidden=hidden).head.eval()
    for p in head.parameters():
        torch.nn.init.normal_(p, std=0.4)
    layers = ck.gds_head_layers(head, hidden)
    assert layers is not None
    planes = torch.randn(hidden, b, h, w)
    with torch.inference_mode():
        expected = head(planes.transpose(0, 1))
        got = ck.fused_gds_head(kernels, planes, ck.gds_head_weights(layers))
    assert got.shape == (b, 2, h, w) and got.is_contiguous()
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-5)


def test_gds_head_kernel_declines_other_heads() -> None:
    from zipmvs_ros.model.gds import DepthSpeculator

    head = DepthSpeculator(16, 4, 4.0, hidden=8).head
    assert ck.gds_head_layers(head, 8) is not None
    assert ck.gds_head_layers(head, 16) is None  # not the hidden size it reads
    assert ck.gds_head_layers(DepthSpeculator(16, 4, 4.0, hidden=5).head, 5) is None
    assert ck.gds_head_layers(torch.nn.Sequential(*list(head)[:3]), 8) is None


@pytest.mark.parametrize(
    "shape",
    [(1, 8, 5, 13, 37), (2, 16, 3, 4, 9), (1, 8, 1, 3, 1), (1, 8, 4, 2, 2), (2, 8, 17, 23), (1, 16, 5, 1), (1, 8, 6, 11)],
)
@pytest.mark.parametrize("bias", [True, False])
def test_one_channel_conv_equals_torch(kernels: ck.CpuKernels, shape: tuple[int, ...], bias: bool) -> None:
    """2D and 3D, 8 and 16 channels, widths below, at and above the kernel's 8-voxel batches, and
    single-pixel rows/columns/slices (only border taps)."""
    torch.manual_seed(len(shape) * 100 + shape[-1])
    conv = (torch.nn.Conv3d if len(shape) == 5 else torch.nn.Conv2d)(shape[1], 1, 3, padding=1, bias=bias)
    layout = torch.channels_last_3d if len(shape) == 5 else torch.channels_last
    x = torch.randn(shape).contiguous(memory_format=layout)
    assert ck.one_channel_conv_applies(x, conv)
    with torch.inference_mode():
        expected = conv(x).squeeze(1)
        got = ck.one_channel_conv(kernels, x, conv)
    assert got.shape == expected.shape and got.is_contiguous()
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-5)


def test_one_channel_conv_declines_what_it_does_not_compute() -> None:
    x = torch.randn(1, 8, 3, 6, 7).contiguous(memory_format=torch.channels_last_3d)
    assert not ck.one_channel_conv_applies(x.contiguous(), torch.nn.Conv3d(8, 1, 3, padding=1))  # layout
    assert not ck.one_channel_conv_applies(x, torch.nn.Conv3d(8, 2, 3, padding=1))  # two outputs
    assert not ck.one_channel_conv_applies(x, torch.nn.Conv3d(8, 1, 3, padding=1, stride=2))
    assert not ck.one_channel_conv_applies(x, torch.nn.Conv3d(8, 1, 5, padding=2))
    y = torch.randn(1, 4, 6, 7).contiguous(memory_format=torch.channels_last)
    assert not ck.one_channel_conv_applies(y, torch.nn.Conv2d(4, 1, 3, padding=1))  # 4 channels


_PLANAR_SHAPES_3D = [(1, 5, 13, 37), (2, 3, 4, 16), (1, 1, 3, 1), (1, 4, 2, 17)]
_PLANAR_SHAPES_2D = [(2, 17, 33), (1, 5, 1), (1, 6, 50)]
# (C_in, C_out, relu, channels_last, residual); 3D volumes come with one channel only (the cost).
_PLANAR_3D = [(1, 8, True, True, False), (1, 16, True, True, False), (1, 8, False, False, False)]
_PLANAR_2D = _PLANAR_3D + [(3, 8, True, False, False), (3, 8, True, True, False), (8, 8, True, True, True), (8, 8, False, False, True)]
_PLANAR_CASES = [(s, *c) for s in _PLANAR_SHAPES_3D for c in _PLANAR_3D] + [(s, *c) for s in _PLANAR_SHAPES_2D for c in _PLANAR_2D]


@pytest.mark.parametrize("shape, c_in, c_out, relu, channels_last, residual", _PLANAR_CASES)
def test_planar_conv_equals_torch(
    kernels: ck.CpuKernels, shape: tuple[int, ...], c_in: int, c_out: int, relu: bool, channels_last: bool, residual: bool
) -> None:
    """2D and 3D (3D only from one channel, as used), every compiled channel pair, both output
    layouts, with and without a residual, widths below, at and around the kernel's 16-voxel
    chunks (the borders take the padded path), single-pixel rows/columns/slices."""
    torch.manual_seed(len(shape) * 100 + shape[-1] + c_out + c_in)
    conv = (torch.nn.Conv3d if len(shape) == 4 else torch.nn.Conv2d)(c_in, c_out, 3, padding=1)
    x = torch.randn(shape[0], c_in, *shape[1:])
    assert ck.planar_conv_applies(x, conv)
    extra = torch.randn(shape[0], c_out, *shape[1:]) if residual else None
    with torch.inference_mode():
        expected = conv(x) + (extra if residual else 0.0)
        expected = torch.relu(expected) if relu else expected
        got = ck.planar_conv(kernels, x, conv.weight, conv.bias, relu, channels_last, extra)
    layout = (torch.channels_last_3d if len(shape) == 4 else torch.channels_last) if channels_last else torch.contiguous_format
    assert got.shape == expected.shape and got.is_contiguous(memory_format=layout)
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-5)


def test_planar_conv_declines_what_it_does_not_compute() -> None:
    x = torch.randn(1, 1, 3, 6, 7)
    assert ck.planar_conv_applies(x, torch.nn.Conv3d(1, 8, 3, padding=1))
    assert not ck.planar_conv_applies(x, torch.nn.Conv3d(1, 4, 3, padding=1))  # 4 outputs
    assert not ck.planar_conv_applies(x, torch.nn.Conv3d(1, 8, 3, padding=1, stride=2))
    assert not ck.planar_conv_applies(x, torch.nn.Conv3d(1, 8, 5, padding=2))
    assert not ck.planar_conv_applies(x.double(), torch.nn.Conv3d(1, 8, 3, padding=1).double())
    y = torch.randn(1, 2, 6, 7)
    assert not ck.planar_conv_applies(y, torch.nn.Conv2d(2, 8, 3, padding=1))  # 2 inputs
    assert not ck.planar_conv_applies(torch.randn(1, 8, 6, 7), torch.nn.Conv2d(8, 16, 3, padding=1))  # 8 -> 16


def test_one_input_block_folds_only_what_it_may(kernels: ck.CpuKernels) -> None:
    """An unfolded block (BatchNorm still there) keeps its own forward; a folded one takes the
    kernel; both come back channels-last with the block's values."""
    from zipmvs_ros.model.layers import ConvBnReLU

    torch.manual_seed(3)
    block = ConvBnReLU(1, 8).eval()
    block[1].running_mean.uniform_(-0.5, 0.5)
    block[1].running_var.uniform_(0.5, 2.0)
    x = torch.randn(2, 1, 9, 21)
    with torch.inference_mode():
        expected = block(x)
        unfolded = ck.one_input_block(kernels, x, block)
        folded_block = fold_batchnorm(block)
        folded = ck.one_input_block(kernels, x, folded_block)
        without = ck.one_input_block(None, x, folded_block)
    for got in (unfolded, folded, without):
        assert got.is_contiguous(memory_format=torch.channels_last)
        torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("b, g, d, h, w", [(1, 8, 48, 6, 11), (2, 4, 3, 5, 29), (1, 16, 2, 1, 1)])
def test_view_weight_kernel_equals_the_folded_net_and_the_group_mean(
    kernels: ck.CpuKernels, b: int, g: int, d: int, h: int, w: int
) -> None:
    """Pixel counts around the kernel's 64-pixel blocks, two batch elements, trained-like BatchNorm
    statistics folded into the convs."""
    torch.manual_seed(g * 10 + d)
    net = ViewWeightNet(g, (16, 8))
    with torch.no_grad():
        for m in net.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.3, 0.3)
                m.running_var.uniform_(0.5, 2.0)
                m.weight.uniform_(0.5, 1.5)
                m.bias.uniform_(-0.2, 0.2)
    folded = fold_batchnorm(net)
    convs = ck.view_weight_layers(folded)
    assert convs is not None and ck.view_weight_layers(net.eval()) is None  # unfolded: not its layers
    corr = torch.randn(b, g, d, h, w)
    with torch.inference_mode():
        expected = net.eval()(corr)
        weight, mean = ck.fused_view_weights(kernels, corr, convs, True)
        weight_only, none = ck.fused_view_weights(kernels, corr, convs, False)
    assert none is None and weight.shape == (b, 1, h, w) and mean is not None
    assert bool((expected > 0.05).any()) and bool((expected < 0.95).any())
    torch.testing.assert_close(weight, expected, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(weight_only, weight, rtol=0, atol=0)
    torch.testing.assert_close(mean, corr.mean(dim=1, keepdim=True), rtol=1e-5, atol=1e-6)


def test_speculator_with_kernel_gives_the_eager_speculation(kernels: ck.CpuKernels) -> None:
    torch.manual_seed(0)
    model = ZipMVS(ZipMVSConfig()).eval()
    gds = model.gds["1"]
    torch.nn.init.normal_(gds.offset_conv.weight, std=0.3)
    g = torch.Generator().manual_seed(1)
    feature = torch.randn(2, 16, 30, 41, generator=g)
    depth = 1.0 + 3.0 * torch.rand(2, 1, 30, 41, generator=g)
    lo, hi = torch.tensor([0.5, 0.8]), torch.tensor([5.0, 6.0])
    with torch.inference_mode():
        eager = gds(feature, depth, lo, hi)
        fused = gds(feature, depth, lo, hi, kernels)
    for a, b in zip(fused, eager):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


def _inputs(v: int = 3, h: int = 64, w: int = 80) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(0)
    images = torch.rand(1, v, 3, h, w, generator=g)
    K = torch.tensor([[70.0, 0.0, (w - 1) / 2], [0.0, 70.0, (h - 1) / 2], [0.0, 0.0, 1.0]]).expand(1, v, 3, 3).clone()
    poses = torch.eye(4, dtype=torch.float64).expand(1, v, 4, 4).clone()
    for i in range(v):
        poses[0, i, 0, 3] = 0.08 * i
    return images, K, poses, torch.tensor([0.5]), torch.tensor([6.0])


def _fused_matches_eager(model: ZipMVS):  # noqa: ANN202 - test helper
    """``model``'s eager output on the default inputs, after checking that the fused kernels
    (``use_cpu_kernels``, left on) give the same depth and confidence."""
    eager = predict(model, *_inputs())
    model.use_cpu_kernels = True
    fused = predict(model, *_inputs())
    torch.testing.assert_close(fused.depth, eager.depth, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(fused.confidence, eager.confidence, rtol=1e-4, atol=1e-4)
    return eager


def test_network_with_kernel_gives_the_eager_depth(kernels: ck.CpuKernels) -> None:
    torch.manual_seed(0)
    _fused_matches_eager(ZipMVS(ZipMVSConfig()).eval())


def test_folded_network_with_kernels_gives_the_folded_eager_depth(
    kernels: ck.CpuKernels, monkeypatch: pytest.MonkeyPatch
) -> None:
    """What DepthEstimator runs (BatchNorm folded: the fused U-Nets, whose heads and the
    refinement's residual then go through one_channel_conv, and whose first layers, ARNet's, the
    refinement's and the pyramid stem's through planar_conv) against the same network without
    the kernels."""
    torch.manual_seed(0)
    model = fold_batchnorm(ZipMVS(ZipMVSConfig()).eval())
    eager = predict(model, *_inputs())
    calls: list[int] = []
    planar: list[tuple[int, int]] = []

    def counted(*args: object) -> torch.Tensor:
        calls.append(args[0].dim())
        return kernels.one_channel_conv(*args)

    def counted_planar(*args: torch.Tensor) -> torch.Tensor:
        planar.append((args[0].shape[1], args[0].shape[2]))  # (C_in, D)
        return kernels.planar_conv(*args)

    heads: list[int] = []

    def counted_head(*args: torch.Tensor) -> torch.Tensor:
        heads.append(args[0].shape[0])
        return kernels.gds_head(*args)

    replaced = dataclasses.replace(kernels, one_channel_conv=counted, planar_conv=counted_planar, gds_head=counted_head)
    monkeypatch.setattr(zipmvs_module, "load_cpu_kernels", lambda: replaced)
    model.use_cpu_kernels = True
    fused = predict(model, *_inputs())
    # The three U-Net heads (3D); the two ARNet heads and the refinement's residual (2D) where
    # oneDNN's fused convs hand them channels-last inputs (x86-64; elsewhere torch's layers give
    # NCHW and the head runs as the layer itself).
    assert len(calls) == (6 if onednn_fused.available() else 3)
    # From one channel: three U-Net first layers (48, 5, 5 hypotheses), two ARNet first layers
    # and the refinement's depth branch; the stem of each view's pyramid (3 -> 8, 8 -> 8) and the
    # refinement's image branch and image half of its fusion (3 -> 8, 8 -> 8).
    n_views = _inputs()[0].shape[1]
    # The U-Nets' first layers take the kernel on their oneDNN path (x86-64); elsewhere the
    # U-Nets run their plain forward, the first layer as the block itself.
    unet_first = [(1, 5), (1, 5), (1, 48)] if onednn_fused.available() else []
    expected = [(1, 1)] * 3 + unet_first + [(3, 1), (8, 1)] * (n_views + 1)
    assert sorted(planar) == sorted(expected)
    assert len(heads) == sum(ZipMVSConfig().gds_directions)  # every GDS direction's head
    assert ck.view_weight_layers(model.view_weights) is not None  # level 3 took the view-weight kernel
    torch.testing.assert_close(fused.depth, eager.depth, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(fused.confidence, eager.confidence, rtol=1e-4, atol=1e-4)


def test_kernel_is_not_used_under_autograd(monkeypatch: pytest.MonkeyPatch) -> None:
    """Training keeps the eager path (the kernel has no backward), even with the switch on."""
    torch.manual_seed(0)
    model = ZipMVS(ZipMVSConfig())
    model.use_cpu_kernels = True

    def refuse() -> None:
        raise AssertionError("the kernel was requested under autograd")

    monkeypatch.setattr("zipmvs_ros.model.zipmvs.load_cpu_kernels", refuse)
    out = model(*_inputs(h=32, w=48))
    out.depth.mean().backward()
    assert model.fpn.parameters().__next__().grad is not None


def test_kernels_only_for_float32_cpu_inference() -> None:
    model = ZipMVS(ZipMVSConfig())
    images = torch.zeros(1, 2, 3, 8, 8)
    with torch.inference_mode():
        assert model._cpu_kernels(images) is None  # switched off
        model.use_cpu_kernels = True
        assert model._cpu_kernels(images) is not None
        assert model._cpu_kernels(images.double()) is None
    assert model._cpu_kernels(images) is None  # autograd on


def test_unsupported_channel_counts_use_the_eager_sweep(kernels: ck.CpuKernels) -> None:
    """A config whose (channels, groups) the kernel is not compiled for still runs (eager sweep)."""
    torch.manual_seed(0)
    model = ZipMVS(ZipMVSConfig(feature_channels=(12, 24, 48), groups=(4, 4, 4))).eval()
    assert (48, 4) not in ck.SWEEP_SUPPORTED
    eager = predict(model, *_inputs(h=32, w=48))
    model.use_cpu_kernels = True
    torch.testing.assert_close(predict(model, *_inputs(h=32, w=48)).depth, eager.depth, rtol=1e-4, atol=1e-5)


def test_build_failure_is_a_warning_and_none(monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture) -> None:
    from torch.utils import cpp_extension

    def broken(*args: object, **kwargs: object) -> None:
        raise RuntimeError("Error building extension 'zipmvs_cpu_kernels'")

    monkeypatch.setattr(cpp_extension, "load", broken)
    with caplog.at_level(logging.WARNING):
        assert ck.load_cpu_kernels.__wrapped__() is None
    assert "eager" in caplog.text


def test_ninja_of_this_environment_is_put_on_path(monkeypatch: pytest.MonkeyPatch) -> None:
    import os
    import sys
    from pathlib import Path

    monkeypatch.setattr(ck.shutil, "which", lambda name: None)
    monkeypatch.setenv("PATH", "/nowhere")
    with ck._ninja_on_path():
        assert os.environ["PATH"].split(os.pathsep)[0] == str(Path(sys.executable).parent)
    assert os.environ["PATH"] == "/nowhere"


def _frames() -> list[Frame]:
    images, K, poses, _, _ = _inputs(v=3, h=48, w=64)
    return [
        Frame((images[0, i].permute(1, 2, 0).numpy() * 255).astype(np.uint8), K[0, i].double().numpy(), poses[0, i].numpy())
        for i in range(3)
    ]


def test_depth_estimator_uses_the_kernels_on_cpu_and_can_do_without(kernels: ck.CpuKernels, monkeypatch: pytest.MonkeyPatch) -> None:
    torch.manual_seed(0)
    model = ZipMVS(ZipMVSConfig()).eval()
    fused = DepthEstimator(model, inference_hw=(48, 64))
    eager = DepthEstimator(model, inference_hw=(48, 64), cpu_kernels=False)
    assert fused.model.use_cpu_kernels and not eager.model.use_cpu_kernels
    frames = _frames()
    a = fused.estimate(frames[0], frames[1:], 0.5, 6.0)
    b = eager.estimate(frames[0], frames[1:], 0.5, 6.0)
    np.testing.assert_allclose(a.depth, b.depth, rtol=1e-4)
    # No compiler on the robot: the estimator runs the eager path.
    monkeypatch.setattr("zipmvs_ros.model.cpu_kernels.load_cpu_kernels", lambda: None)
    without = DepthEstimator(model, inference_hw=(48, 64))
    assert not without.model.use_cpu_kernels
    np.testing.assert_allclose(without.estimate(frames[0], frames[1:], 0.5, 6.0).depth, b.depth, rtol=1e-6)


def test_exported_graph_never_holds_the_kernel() -> None:
    model = ZipMVS(ZipMVSConfig())
    model.use_cpu_kernels = True
    assert DepthConfidenceNet(model).net.use_cpu_kernels is False


def test_library_name_follows_sources_and_flags(monkeypatch: pytest.MonkeyPatch) -> None:
    """Another version of the kernels (sources or flags) builds under another name."""
    name = ck.library_name()
    assert name.startswith(ck.LIBRARY_NAME + "_") and name == ck.library_name()
    monkeypatch.setattr(ck, "CFLAGS", ck.CFLAGS + ("-g",))
    assert ck.library_name() != name


def test_folded_network_with_hypothesis_offsets_gives_the_eager_depth(kernels: ck.CpuKernels) -> None:
    """With ``hypothesis_offsets`` the level-2/1 U-Nets read two channels (cost, offset): their
    first layer leaves the one-input kernel for oneDNN; the result is still the eager one."""
    torch.manual_seed(0)
    model = ZipMVS(ZipMVSConfig(hypothesis_offsets=True)).eval()
    for level in ("1", "2"):
        torch.nn.init.normal_(model.regularizers[level].enc0[0].weight, std=0.3)
    _fused_matches_eager(fold_batchnorm(model))


@pytest.mark.parametrize("cap", [{"interval_cap": 1.0}, {"interval_cap_px": 5.0}], ids=["relative", "pixels"])
def test_network_with_an_interval_cap_gives_the_eager_depth_on_the_kernels(kernels: ck.CpuKernels, cap: dict) -> None:
    """The capped DDR unit (Python beside ARNet's kernel head) gives the same depth on both paths,
    and with this loose bracket (0.5-6 m, about 20 px of disparity) the cap is active."""
    torch.manual_seed(0)
    plain = fold_batchnorm(ZipMVS(ZipMVSConfig()).eval())
    capped = fold_batchnorm(ZipMVS(ZipMVSConfig(**cap)).eval())
    capped.load_state_dict(plain.state_dict())
    eager = _fused_matches_eager(capped)
    assert not torch.allclose(eager.depth, predict(plain, *_inputs()).depth)


def test_network_with_a_coarse_feature_bias_gives_the_eager_depth_on_the_kernels(kernels: ck.CpuKernels) -> None:
    """``coarse_feature_bias`` (a bias on the pyramid's 1/8 output conv) is honoured on both paths:
    the bias changes the result, and the fused path gives the eager one."""
    torch.manual_seed(0)
    plain = fold_batchnorm(ZipMVS(ZipMVSConfig()).eval())
    biased = fold_batchnorm(ZipMVS(ZipMVSConfig(coarse_feature_bias=True)).eval())
    state = plain.state_dict()
    state["fpn.out3.bias"] = torch.linspace(-0.5, 0.5, biased.fpn.out3.out_channels)
    biased.load_state_dict(state)
    eager = _fused_matches_eager(biased)
    assert not torch.allclose(eager.depth, predict(plain, *_inputs()).depth)
