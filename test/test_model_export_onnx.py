"""ONNX export: onnxruntime runs the exported graph and matches the PyTorch forward.

One export (64x80, 3 views, a network with 8 coarse hypotheses so tracing stays short) is shared
by the tests of this module.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from zipmvs_ros.core.frame import Frame
from zipmvs_ros.core.memory import MemoryCoefficients
from zipmvs_ros.core.onnx_backend import OnnxRuntimeNetwork
from zipmvs_ros.core.pipeline import DepthEstimator
from zipmvs_ros.errors import InputError
from zipmvs_ros.model.bn_folding import fold_batchnorm
from zipmvs_ros.model.config import ZipMVSConfig
from zipmvs_ros.model.export import ExportSpec, ExportTraceMode, adjugate_inverse, example_inputs, sidecar_path
from zipmvs_ros.model.inference import predict
from zipmvs_ros.model.zipmvs import ZipMVS
from zipmvs_ros.tools.export import export_to_file

SPEC = ExportSpec(64, 80, 3)
COEF = MemoryCoefficients(a=2.6e-4, b=2.8e-5, c=2.0)


@pytest.fixture(scope="module")
def model() -> ZipMVS:
    torch.manual_seed(0)
    net = ZipMVS(ZipMVSConfig(coarse_hypotheses=8)).eval()
    # Non-trivial BatchNorm statistics, so folding them into the graph is exercised.
    for m in net.modules():
        if isinstance(m, (torch.nn.BatchNorm2d, torch.nn.BatchNorm3d)):
            m.running_mean.uniform_(-0.2, 0.2)
            m.running_var.uniform_(0.5, 2.0)
    return net


@pytest.fixture(scope="module")
def exported(model: ZipMVS, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("onnx") / "zipmvs.onnx"
    return export_to_file(model, SPEC, out, {"file": "random-init"}, optimize=False)


def rotated_inputs() -> tuple[torch.Tensor, ...]:
    """Inputs unlike the ones traced: other images, a rotating rig, another depth range."""
    images, intrinsics, poses, _, _ = example_inputs(SPEC)
    images = torch.rand(images.shape, generator=torch.Generator().manual_seed(5))
    for i in range(SPEC.views):
        a = 0.04 * i
        poses[0, i, :3, :3] = torch.tensor(
            [[math.cos(a), 0.0, math.sin(a)], [0.0, 1.0, 0.0], [-math.sin(a), 0.0, math.cos(a)]], dtype=torch.float64
        )
        poses[0, i, :3, 3] = torch.tensor([-0.3 * i, 0.02 * i, 0.05 * i], dtype=torch.float64)
    intrinsics[0, 1, 0, 0] *= 1.1
    return images, intrinsics, poses, torch.tensor([0.5]), torch.tensor([4.0])


@pytest.mark.parametrize("which", ["traced", "other"])
def test_onnxruntime_matches_pytorch(model: ZipMVS, exported: Path, which: str) -> None:
    inputs = example_inputs(SPEC) if which == "traced" else rotated_inputs()
    depth, conf = OnnxRuntimeNetwork.from_file(exported, threads=1).run(*inputs)
    ref = predict(fold_batchnorm(model), *inputs)
    assert depth.shape == ref.depth.shape == (1, 1, 64, 80)
    rel = ((depth - ref.depth).abs() / ref.depth).flatten()
    assert float(rel.max()) < 1e-4
    assert float((conf - ref.confidence).abs().max()) < 1e-4
    # The graph follows its inputs: the depth range it was traced with is not baked in.
    lo, hi = float(inputs[3]), float(inputs[4])
    assert float(depth.min()) >= lo - 1e-4 and float(depth.max()) <= hi + 1e-4
    assert float(depth.std()) > 0


def test_sidecar_describes_the_graph(model: ZipMVS, exported: Path) -> None:
    meta = json.loads(sidecar_path(exported).read_text())
    assert meta["spec"] == {"height": 64, "width": 80, "views": 3}
    assert meta["config"] == model.config.to_dict()
    shapes = {i["name"]: i["shape"] for i in meta["inputs"]}
    assert shapes["images"] == [1, 3, 3, 64, 80] and shapes["world_T_cam"] == [1, 3, 4, 4]
    assert [o["name"] for o in meta["outputs"]] == ["depth", "confidence"]
    assert meta["weights"] == {"file": "random-init"}


def frames(n: int) -> list[Frame]:
    rng = np.random.default_rng(3)
    K = np.array([[70.0, 0.0, 39.5], [0.0, 70.0, 31.5], [0.0, 0.0, 1.0]])
    out = []
    for i in range(n):
        T = np.eye(4)
        T[0, 3] = 0.08 * i
        out.append(Frame(rng.integers(0, 255, (64, 80, 3), dtype=np.uint8), K, T, stamp_ns=i))
    return out


def test_depth_estimator_onnxruntime_backend(model: ZipMVS, exported: Path) -> None:
    fs = frames(3)
    onnx = DepthEstimator(model, coefficients=COEF, backend="onnxruntime", onnx_path=exported, threads=1)
    eager = DepthEstimator(model, coefficients=COEF, inference_hw=(64, 80))
    a = onnx.estimate(fs[0], fs[1:], 1.0, 6.0)
    b = eager.estimate(fs[0], fs[1:], 1.0, 6.0)
    assert a.hw == b.hw == (64, 80)
    assert np.allclose(a.depth, b.depth, rtol=1e-4) and np.allclose(a.confidence, b.confidence, atol=1e-4)
    with pytest.raises(InputError, match="3 views"):
        onnx.estimate(fs[0], fs[1:2], 1.0, 6.0)


@pytest.mark.parametrize("n", [3, 4])
def test_adjugate_inverse_equals_linalg_inv(n: int) -> None:
    gen = torch.Generator().manual_seed(n)
    a = torch.randn(5, 2, n, n, generator=gen, dtype=torch.float64) + 2.0 * torch.eye(n, dtype=torch.float64)
    a[0, 0] = torch.eye(n, dtype=torch.float64)[torch.randperm(n, generator=gen)]  # zero diagonal possible
    assert torch.allclose(adjugate_inverse(a), torch.linalg.inv(a), atol=1e-9)


def test_export_mode_replaces_inverse_and_optionally_float64() -> None:
    a = torch.tensor([[0.0, 2.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 4.0]])
    with ExportTraceMode():
        inv = torch.linalg.inv(a)
        kept = a.double()
    assert torch.allclose(inv @ a, torch.eye(3)) and kept.dtype == torch.float64
    with ExportTraceMode(float32_poses=True):
        assert a.double().dtype == torch.float32
