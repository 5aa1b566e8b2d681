"""The onnxruntime backend of DepthEstimator: an exported ZipMVS graph run by onnxruntime.

An exported graph has a fixed input size and view count (``model.export.ExportSpec``). The
backend either loads a file written by ``zipmvs-export`` (its JSON sidecar gives the spec) or
exports the estimator's network in memory for each (size, views) it is asked for and keeps the
sessions. onnxruntime is an optional dependency (the ``onnx`` extra of setup.py).
"""
from __future__ import annotations

import ctypes
import json
import logging
from pathlib import Path
from typing import Any

import numpy as np
import torch

from zipmvs_ros.errors import ConfigError, InputError
from zipmvs_ros.model.export import FORMAT, INPUT_NAMES, VERSION, ExportSpec, export_onnx_model, sidecar_path
from zipmvs_ros.model.zipmvs import ZipMVS

LOG = logging.getLogger(__name__)
BACKENDS = ("torch", "onnxruntime")


def _onnxruntime() -> Any:
    try:
        import onnxruntime
    except ImportError as exc:
        raise ConfigError("backend onnxruntime needs the onnxruntime package: pip install -e '.[onnx]'") from exc
    return onnxruntime


def read_sidecar(onnx_path: str | Path) -> dict[str, Any]:
    """The metadata written next to an exported graph; ConfigError when missing or foreign."""
    path = sidecar_path(onnx_path)
    if not Path(onnx_path).is_file() or not path.is_file():
        raise ConfigError(f"exported model {onnx_path} or its sidecar {path.name} is missing; run zipmvs-export")
    meta = json.loads(path.read_text())
    if meta.get("format") != FORMAT or meta.get("version") != VERSION:
        raise ConfigError(f"{path} is not a version-{VERSION} {FORMAT} sidecar")
    return meta


class OnnxRuntimeNetwork:
    """One onnxruntime session of an exported graph.

    Args:
        model: serialized ONNX graph (bytes) or the path of a .onnx file.
        spec: the graph's fixed input size and views.
        threads: intra-op threads (0: torch's current thread count, so both backends match).
        device: "cpu", or "cuda" with the onnxruntime-gpu package.
    """

    def __init__(self, model: bytes | str | Path, spec: ExportSpec, threads: int = 0, device: str | torch.device = "cpu") -> None:
        ort = _onnxruntime()
        self.spec = spec
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads if threads > 0 else torch.get_num_threads()
        options.inter_op_num_threads = 1
        options.log_severity_level = 3  # constant-folding notes on CastLike are not errors
        providers = ["CPUExecutionProvider"]
        if torch.device(device).type == "cuda":
            if "CUDAExecutionProvider" not in ort.get_available_providers():
                raise ConfigError("backend onnxruntime on cuda needs the onnxruntime-gpu package")
            providers.insert(0, "CUDAExecutionProvider")
        source = model if isinstance(model, bytes) else str(model)
        self.session = ort.InferenceSession(source, options, providers=providers)
        # world_T_cam is float64, or float32 in a graph exported with float32 poses.
        self._dtypes = [np.float64 if i.type == "tensor(double)" else np.float32 for i in self.session.get_inputs()]

    @classmethod
    def from_file(cls, onnx_path: str | Path, threads: int = 0, device: str | torch.device = "cpu") -> "OnnxRuntimeNetwork":
        """Load a graph written by ``zipmvs-export`` (spec from its sidecar)."""
        spec = ExportSpec(**read_sidecar(onnx_path)["spec"])
        return cls(Path(onnx_path), spec, threads, device)

    @classmethod
    def from_model(cls, model: ZipMVS, spec: ExportSpec, threads: int = 0, device: str | torch.device = "cpu") -> "OnnxRuntimeNetwork":
        """Export ``model`` (the BatchNorm-folded inference copy) for ``spec`` in memory."""
        LOG.info("exporting the network for onnxruntime at %dx%d, %d views", spec.height, spec.width, spec.views)
        # No ONNX optimizer pass (minutes at 512x640): onnxruntime folds and fuses the graph itself.
        proto = export_onnx_model(model, spec, optimize=False)
        return cls(proto.SerializeToString(), spec, threads, device)

    def run(
        self,
        images: torch.Tensor,
        intrinsics: torch.Tensor,
        world_T_cam: torch.Tensor,
        depth_min: torch.Tensor,
        depth_max: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Same inputs as ``ZipMVS.forward`` at the graph's shapes. Returns depth, confidence (1, 1, H, W)."""
        expected = self.spec.input_shapes()
        if tuple(images.shape) != expected["images"]:
            raise InputError(f"this exported graph takes images {expected['images']}, got {tuple(images.shape)}")
        if not bool(((depth_min > 0) & (depth_max > depth_min)).all()):
            raise InputError("need 0 < depth_min < depth_max")
        tensors = (images, intrinsics, world_T_cam, depth_min, depth_max)
        feeds = {n: np.ascontiguousarray(t.detach().cpu().numpy(), dtype=d) for n, t, d in zip(INPUT_NAMES, tensors, self._dtypes)}
        depth, confidence = self.session.run(None, feeds)
        return torch.from_numpy(depth), torch.from_numpy(confidence)


def _proc_status_kb(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise ConfigError(f"/proc/self/status has no {field}")


def measure_rss_peak_mb(fn: Any) -> tuple[Any, float]:
    """Call ``fn()``; return its result and the process's resident-memory growth at its peak (MB).

    onnxruntime's allocations are invisible to torch's profiler, so the peak is read from the
    kernel: freed heap memory is returned first (malloc_trim), the high-water mark is reset
    (/proc/self/clear_refs, Linux) and the peak VmHWM is compared with VmRSS before the call.
    """
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except OSError:
        LOG.debug("no glibc malloc_trim; the RSS peak may read low")
    Path("/proc/self/clear_refs").write_text("5")
    before = _proc_status_kb("VmRSS")
    result = fn()
    peak = _proc_status_kb("VmHWM")
    return result, max(peak - before, 0) / 1024.0
