"""Folding BatchNorm into convolutions keeps the network's output and leaves the original intact."""
from __future__ import annotations

import torch

from zipmvs_ros.model.bn_folding import fold_batchnorm
from zipmvs_ros.model.config import ZipMVSConfig
from zipmvs_ros.model.zipmvs import ZipMVS
from test_model_shapes import make_inputs


def test_folded_model_matches_and_has_no_batchnorm() -> None:
    torch.manual_seed(0)
    model = ZipMVS(ZipMVSConfig())
    # Non-trivial running statistics, as after training.
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
                m.running_mean.uniform_(-0.2, 0.2)
                m.running_var.uniform_(0.5, 2.0)
                m.weight.uniform_(0.5, 1.5)
                m.bias.uniform_(-0.1, 0.1)
    model.eval()
    folded = fold_batchnorm(model)
    assert not any(isinstance(m, torch.nn.modules.batchnorm._BatchNorm) for m in folded.modules())
    assert any(isinstance(m, torch.nn.modules.batchnorm._BatchNorm) for m in model.modules())
    inputs = make_inputs(1, 3, 64, 80)
    with torch.inference_mode():
        a, b = model(*inputs), folded(*inputs)
    assert torch.allclose(a.depth, b.depth, rtol=1e-4, atol=1e-4)
    assert torch.allclose(a.confidence, b.confidence, atol=1e-3)
