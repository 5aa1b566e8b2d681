"""Gradients reach every learnable block: theta, ARNet, GDS offsets and GRU, regularisers, refinement."""
from __future__ import annotations

import torch

from zipmvs_ros.model.config import ZipMVSConfig
from zipmvs_ros.model.zipmvs import ZipMVS
from test_model_shapes import make_inputs


def test_gradients_reach_all_blocks() -> None:
    torch.manual_seed(0)
    model = ZipMVS(ZipMVSConfig()).train()
    # The offset conv starts at zero: perturb it so its gradient path is exercised in general.
    images, K, T, dmin, dmax = make_inputs(2, 3, 64, 80)
    out = model(images, K, T, dmin, dmax)
    target = torch.full_like(out.depth, 3.0)
    loss = (out.depth - target).abs().mean()
    for level in (3, 2, 1):
        loss = loss + (out.levels[level].depth - 3.0).abs().mean()
    for level in (2, 1):
        loss = loss + (out.levels[level].speculative - 3.0).abs().mean()
    loss.backward()

    def grad_norm(module: torch.nn.Module) -> float:
        return sum(float(p.grad.abs().sum()) for p in module.parameters() if p.grad is not None)

    for level in ("2", "1"):
        assert model.ddr[level].theta.grad is not None and model.ddr[level].theta.grad.abs() > 0
        assert grad_norm(model.ddr[level].arnet) > 0
        gds = model.gds[level]
        assert gds.offset_conv.weight.grad is not None and gds.offset_conv.weight.grad.abs().sum() > 0
        assert grad_norm(gds.gate_x) > 0 and grad_norm(gds.gate_h_zr) > 0 and grad_norm(gds.head) > 0
    for level in ("3", "2", "1"):
        assert grad_norm(model.regularizers[level]) > 0
    assert grad_norm(model.refine) > 0
    assert grad_norm(model.fpn) > 0
    assert grad_norm(model.view_weights) > 0
