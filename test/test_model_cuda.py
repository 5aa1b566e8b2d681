"""CUDA checks (run on a GPU machine; on a CPU-only machine there is nothing to check and they skip).

CPU vs CUDA agreement, reduced precision, and the memory cap measured with the CUDA allocator.
"""
from __future__ import annotations

import pytest
import torch

from zipmvs_ros.core.memory_probe import measure_peak
from zipmvs_ros.core.pipeline import DepthEstimator
from zipmvs_ros.model.config import ZipMVSConfig
from zipmvs_ros.model.inference import predict
from zipmvs_ros.model.zipmvs import ZipMVS
from test_core_pipeline import frames
from test_model_shapes import make_inputs

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")


def test_cuda_matches_cpu() -> None:
    torch.manual_seed(0)
    model = ZipMVS(ZipMVSConfig()).eval()
    inputs = make_inputs(1, 4, 128, 160)
    cpu = predict(model, *inputs)
    gpu = predict(model.to("cuda"), *inputs)
    assert torch.allclose(cpu.depth, gpu.depth.cpu(), rtol=1e-3, atol=1e-3)


@pytest.mark.parametrize("dtype", ["fp16", "bf16"])
def test_reduced_precision_close_to_fp32(dtype: str) -> None:
    torch.manual_seed(0)
    model = ZipMVS(ZipMVSConfig()).eval().to("cuda")
    inputs = make_inputs(1, 4, 128, 160)
    ref = predict(model, *inputs)
    low = predict(model, *inputs, dtype=dtype)
    rel = ((low.depth - ref.depth).abs() / ref.depth).median()
    assert torch.isfinite(low.depth).all() and rel < 0.02


@pytest.mark.parametrize("mode", ["offload", "recompute"])
def test_cuda_peak_flat_in_views(mode: str) -> None:
    model = ZipMVS(ZipMVSConfig(source_features=mode)).eval().to("cuda")
    peaks = []
    for views in (2, 6):
        inputs = make_inputs(1, views, 256, 320)
        predict(model, *inputs)
        _, peak = measure_peak(lambda: predict(model, *inputs), "cuda")
        peaks.append(peak.torch_mb)
    assert peaks[1] <= 1.05 * peaks[0], peaks


def test_memory_cap_respected_on_cuda() -> None:
    model = ZipMVS(ZipMVSConfig()).eval()
    est = DepthEstimator(model, device="cuda", max_memory_mb=120.0, measure_memory=True)  # calibrates on the GPU
    fs = frames((480, 640), 5)
    result = est.estimate(fs[0], fs[1:], 1.0, 5.0)
    assert result.peak_mb is not None and result.peak_mb <= 120.0, (result.hw, result.peak_mb)
