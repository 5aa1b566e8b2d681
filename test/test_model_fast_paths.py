"""The fast forms of the pyramid, GDS and refinement compute the textbook function, gradients too.

Each reference below is written the direct way (concatenations, full-size sums, NCHW tensors);
the modules' forwards are the factored / channels-last / transposed-GRU forms. Both run in
training mode (BatchNorm on batch statistics) and are compared in value and in the gradients
of every parameter and input. They run in float64: the fast and direct forms sum in different
orders, and in float32 that rounding depends on the thread count (a suite that had set one thread
earlier made the pyramid's values differ by 2e-5), while in float64 it is 1e-14 and the tolerances
can be tight enough to catch a wrong term.
"""
from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from zipmvs_ros.model.cost_volume import ViewWeightNet
from zipmvs_ros.model.fpn import FeaturePyramid
from zipmvs_ros.model.gds import DepthSpeculator, _from_normalised_inverse, _to_normalised_inverse
from zipmvs_ros.model.refine import DepthRefinement

F64 = torch.float64
VALUE_TOL = 1e-10  # absolute, on outputs of order 1
GRAD_TOL = 1e-9  # relative to each gradient's largest entry


def _grads(module: nn.Module, inputs: list[torch.Tensor], loss: torch.Tensor) -> list[torch.Tensor]:
    params = [p for p in module.parameters() if p.requires_grad]
    return list(torch.autograd.grad(loss, params + inputs, allow_unused=False))


def _assert_close(a: list[torch.Tensor], b: list[torch.Tensor], tol: float) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b):
        scale = max(float(y.abs().max()), 1e-6)
        assert float((x - y).abs().max()) <= tol * scale


def reference_pyramid(fpn: FeaturePyramid, image: torch.Tensor) -> dict[int, torch.Tensor]:
    """PatchmatchNet's top-down path as written: 64-channel sums at every scale."""
    x1 = fpn.down1(fpn.stem(image))
    x2 = fpn.down2(x1)
    x3 = fpn.down3(x2)
    inter2 = F.interpolate(x3, size=x2.shape[2:], mode="bilinear", align_corners=False) + fpn.lateral2(x2)
    inter1 = F.interpolate(inter2, size=x1.shape[2:], mode="bilinear", align_corners=False) + fpn.lateral1(x1)
    return {3: fpn.out3(x3), 2: fpn.out2(inter2), 1: fpn.out1(inter1)}


def test_factored_pyramid_equals_reference_with_gradients() -> None:
    torch.manual_seed(0)
    fpn = FeaturePyramid().double().train()
    image = torch.rand(2, 3, 44, 60, dtype=F64, requires_grad=True)  # odd level sizes: 22x30, 11x15, 6x8
    weights = {lvl: torch.randn(f.shape, dtype=F64) for lvl, f in reference_pyramid(fpn, image).items()}

    def loss(feats: dict[int, torch.Tensor]) -> torch.Tensor:
        return sum((feats[lvl] * weights[lvl]).sum() for lvl in (1, 2, 3))

    ref, fast = reference_pyramid(fpn, image), fpn(image)
    for lvl in (1, 2, 3):
        assert fast[lvl].shape == ref[lvl].shape
        assert torch.allclose(fast[lvl], ref[lvl], rtol=0.0, atol=VALUE_TOL)
    _assert_close(_grads(fpn, [image], loss(fast)), _grads(fpn, [image], loss(ref)), GRAD_TOL)


def reference_speculator(gds: DepthSpeculator, feature: torch.Tensor, depth_up: torch.Tensor,
                         d_min: torch.Tensor, d_max: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """GDS with the GRU's 1x1 convs applied to the concatenation [h, feature, depth] per step."""
    b, _, h, w = feature.shape
    norm = _to_normalised_inverse(depth_up, d_min, d_max)
    learned = gds.offset_conv(feature)
    ys, xs = torch.meshgrid(torch.arange(h, dtype=feature.dtype), torch.arange(w, dtype=feature.dtype), indexing="ij")
    hd = gds.hidden
    outs = []
    for k in range(gds.directions):
        off = gds.sample_offsets(learned, k)
        grid = torch.stack([(xs + off[..., 0]) * 2 / (w - 1) - 1, (ys + off[..., 1]) * 2 / (h - 1) - 1], dim=-1)
        sampled = F.grid_sample(norm, grid.view(b, -1, w, 2), padding_mode="border", align_corners=True)
        steps = sampled.view(b, gds.samples, h, w)
        x = [torch.cat([feature, steps[:, s : s + 1]], dim=1) for s in range(gds.samples)]
        hid = torch.tanh(gds.init_x(x[0]))
        for s in range(1, gds.samples):
            gates = gds.gate_x(x[s])
            zr = torch.sigmoid(gates[:, : 2 * hd] + gds.gate_h_zr(hid))
            z, r = zr[:, :hd], zr[:, hd:]
            cand = torch.tanh(gates[:, 2 * hd :] + gds.gate_h_c(r * hid))
            hid = (1 - z) * hid + z * cand
        outs.append(gds.head(hid))
    out = torch.stack(outs, dim=1)
    cand_norm = (norm + out[:, :, 0]).clamp(0.0, 1.0)
    prob = torch.softmax(out[:, :, 1], dim=1)
    hard = torch.gather(cand_norm, 1, out[:, :, 1].argmax(dim=1, keepdim=True))
    soft = (prob * cand_norm).sum(dim=1, keepdim=True)
    spec = _from_normalised_inverse(hard + soft - soft.detach(), d_min, d_max)
    return spec, _from_normalised_inverse(cand_norm, d_min, d_max), prob


def test_speculator_equals_concatenated_gru_with_gradients() -> None:
    torch.manual_seed(1)
    gds = DepthSpeculator(16, directions=4, radius=3.0, samples=4, hidden=8).double().train()
    nn.init.normal_(gds.offset_conv.weight, std=0.05)  # learned offsets away from zero
    feature = torch.randn(2, 16, 12, 18, dtype=F64, requires_grad=True)
    depth_up = (torch.rand(2, 1, 12, 18, dtype=F64) * 3 + 1.5).requires_grad_()
    d_min, d_max = torch.tensor([1.0, 1.2], dtype=F64), torch.tensor([5.0, 6.0], dtype=F64)
    ref = reference_speculator(gds, feature, depth_up, d_min, d_max)
    fast = gds(feature, depth_up, d_min, d_max)
    for a, r in zip(fast, ref):
        assert torch.allclose(a, r, rtol=0.0, atol=VALUE_TOL)
    weights = [torch.randn(t.shape, dtype=F64) for t in ref]

    def loss(outs: tuple[torch.Tensor, ...]) -> torch.Tensor:
        return sum((o * wt).sum() for o, wt in zip(outs, weights))

    _assert_close(_grads(gds, [feature, depth_up], loss(fast)), _grads(gds, [feature, depth_up], loss(ref)), GRAD_TOL)


def reference_refinement(ref: DepthRefinement, image: torch.Tensor, depth: torch.Tensor,
                         d_min: torch.Tensor, d_max: torch.Tensor) -> torch.Tensor:
    """PatchmatchNet's refinement with the 16-channel concatenation, all NCHW."""
    h, w = image.shape[2:]
    lo, span = d_min.view(-1, 1, 1, 1), (d_max - d_min).view(-1, 1, 1, 1)
    norm = (depth - lo) / span
    up = ref.depth_up(ref.depth_branch(norm))[:, :, :h, :w]
    res = ref.residual(ref.fuse(torch.cat([up, ref.image_branch(image)], dim=1)))
    return (F.interpolate(norm, scale_factor=2, mode="nearest")[:, :, :h, :w] + res) * span + lo


def test_channels_last_refinement_equals_reference_with_gradients() -> None:
    torch.manual_seed(2)
    refine = DepthRefinement().double().train()
    image = torch.rand(2, 3, 24, 32, dtype=F64, requires_grad=True)
    depth = (torch.rand(2, 1, 12, 16, dtype=F64) * 3 + 1).requires_grad_()
    d_min, d_max = torch.tensor([1.0, 0.8], dtype=F64), torch.tensor([4.0, 5.0], dtype=F64)
    ref = reference_refinement(refine, image, depth, d_min, d_max)
    fast = refine(image, depth, d_min, d_max)
    assert fast.is_contiguous() and torch.allclose(fast, ref, rtol=0.0, atol=VALUE_TOL)
    weight = torch.randn(ref.shape, dtype=F64)
    _assert_close(
        _grads(refine, [image, depth], (fast * weight).sum()), _grads(refine, [image, depth], (ref * weight).sum()),
        GRAD_TOL,
    )


def test_view_weights_as_matrix_products_equal_1x1_convs_with_gradients() -> None:
    torch.manual_seed(3)
    net = ViewWeightNet(8).double().train()
    corr = torch.randn(2, 8, 5, 6, 7, dtype=F64, requires_grad=True)

    def reference(c: torch.Tensor) -> torch.Tensor:
        b, g, d, h, w = c.shape
        return torch.sigmoid(net.net(c.reshape(b, g, d * h, w)).reshape(b, 1, d, h, w).amax(dim=2))

    ref, fast = reference(corr), net(corr)
    assert fast.shape == (2, 1, 6, 7) and torch.allclose(fast, ref, rtol=0.0, atol=VALUE_TOL)
    weight = torch.randn(ref.shape, dtype=F64)
    _assert_close(_grads(net, [corr], (fast * weight).sum()), _grads(net, [corr], (ref * weight).sum()), GRAD_TOL)
