"""Inference entry point: eval mode, no autograd, optional reduced precision on CUDA."""
from __future__ import annotations

import contextlib

import torch

from zipmvs_ros.errors import ConfigError
from zipmvs_ros.model.zipmvs import ZipMVS, ZipMVSOutput

DTYPES = {"fp32": torch.float32, "fp16": torch.float16, "bf16": torch.bfloat16}


def autocast_context(device: torch.device, dtype: str) -> contextlib.AbstractContextManager:
    """Autocast for fp16/bf16 on CUDA; fp32 everywhere else. Unknown dtypes are an error."""
    if dtype not in DTYPES:
        raise ConfigError(f"dtype must be one of {sorted(DTYPES)}, got {dtype!r}")
    if dtype == "fp32":
        return contextlib.nullcontext()
    if device.type != "cuda":
        raise ConfigError(f"dtype {dtype} is supported on CUDA only (device is {device})")
    return torch.autocast(device_type="cuda", dtype=DTYPES[dtype])


def predict(
    model: ZipMVS,
    images: torch.Tensor,
    intrinsics: torch.Tensor,
    world_T_cam: torch.Tensor,
    depth_min: torch.Tensor,
    depth_max: torch.Tensor,
    dtype: str = "fp32",
) -> ZipMVSOutput:
    """Run the network for inference on the model's device.

    Shapes as in ``ZipMVS.forward``: images (B, V, 3, H, W) in [0, 1], intrinsics (B, V, 3, 3),
    world_T_cam (B, V, 4, 4), depth_min/depth_max (B,). Inputs are moved to the model's device.
    Returns depth and confidence in float32.
    """
    device = next(model.parameters()).device
    model.eval()
    with torch.inference_mode(), autocast_context(device, dtype):
        out = model(
            images.to(device, torch.float32),
            intrinsics.to(device, torch.float32),
            world_T_cam.to(device, torch.float64),
            depth_min.to(device, torch.float32),
            depth_max.to(device, torch.float32),
        )
    out.depth = out.depth.float()
    out.confidence = out.confidence.float()
    return out
