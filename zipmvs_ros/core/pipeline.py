"""DepthEstimator: the one per-view pipeline behind the node, the offline tool, eval and bench.

Frames in (reference + sources, any resolution), depth + confidence out at the inference
resolution chosen by the memory planner, with the intrinsics at that resolution.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np
import torch

from zipmvs_ros.core.camera import scale_intrinsics
from zipmvs_ros.errors import ConfigError, InputError, MemoryBudgetError
from zipmvs_ros.core.frame import Frame
from zipmvs_ros.core.memory import MemoryCoefficients, MemoryPlanner, calibrate, calibration_key, coefficients_for
from zipmvs_ros.core.memory_probe import measure_peak
from zipmvs_ros.core.onnx_backend import BACKENDS, OnnxRuntimeNetwork, measure_rss_peak_mb, read_sidecar
from zipmvs_ros.model.bn_folding import fold_batchnorm
from zipmvs_ros.model.checkpoint import load_model
from zipmvs_ros.model.export import ExportSpec
from zipmvs_ros.model.inference import DTYPES, predict
from zipmvs_ros.model.cpu_kernels import cpu_kernels_apply
from zipmvs_ros.model.zipmvs import ZipMVS

LOG = logging.getLogger(__name__)


@dataclass
class DepthResult:
    """Output for one reference frame.

    Attributes:
        depth: (h, w) float32 z-depth in the input's units, NaN where the network has none.
        confidence: (h, w) float32 in [0, 1].
        K: (3, 3) intrinsics at (h, w).
        hw: inference resolution (h, w).
        runtime_s: wall time of the network call (resize and copies included).
        peak_mb: measured peak torch allocation of the call (None unless measured).
    """

    depth: np.ndarray
    confidence: np.ndarray
    K: np.ndarray
    hw: tuple[int, int]
    runtime_s: float
    peak_mb: float | None = None

    def resized(self, hw: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Depth and confidence resized (nearest, no mixing across depth edges) and K for ``hw``."""
        if tuple(hw) == tuple(self.hw):
            return self.depth, self.confidence, self.K
        size = (int(hw[1]), int(hw[0]))
        depth = cv2.resize(self.depth, size, interpolation=cv2.INTER_NEAREST)
        conf = cv2.resize(self.confidence, size, interpolation=cv2.INTER_NEAREST)
        return depth, conf, scale_intrinsics(self.K, self.hw, hw)


def resize_frame(frame: Frame, hw: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Frame image as float32 (3, h, w) in [0, 1] and its K at ``hw``."""
    if frame.hw == tuple(hw):
        img = frame.image
    else:
        shrink = hw[0] < frame.hw[0]
        img = cv2.resize(frame.image, (hw[1], hw[0]), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
    chw = np.ascontiguousarray(img.transpose(2, 0, 1), dtype=np.float32) / 255.0
    return chw, scale_intrinsics(frame.K, frame.hw, hw)


class DepthEstimator:
    """Runs ZipMVS on posed frames under a memory budget.

    Args:
        model: a ZipMVS network (an eval-mode copy with BatchNorm folded is used).
        device: torch device to run on.
        dtype: "fp32", or "fp16"/"bf16" on CUDA.
        max_memory_mb: peak budget for one forward; None for no cap.
        inference_hw: fixed inference size (H, W); None lets the planner choose.
        max_dim: cap of the long side when the planner chooses (None: the image's size).
        coefficients: memory model; None loads the shipped calibration for this device, or
            measures one when ``calibrate_if_missing`` (e.g. on a CUDA device).
        measure_memory: also measure each call's peak (CUDA cheap; CPU runs the profiler;
            onnxruntime: the process's resident-memory growth during the call, which is near zero
            once the session's arena has grown; its first run gives the peak).
        backend: "torch" (eager PyTorch) or "onnxruntime" (the exported graph).
        onnx_path: onnxruntime only: a graph written by ``zipmvs-export`` (fixes the inference
            size and view count); None exports the network in memory per (size, views).
        threads: onnxruntime intra-op threads (0: torch's thread count).
        cpu_kernels: torch backend on the CPU in fp32: run warp + group correlation and the GDS
            GRU as fused kernels (model/cpu_kernels.py; compiled on first use, eager where they
            can't be built).
    """

    def __init__(
        self,
        model: ZipMVS,
        device: str | torch.device = "cpu",
        dtype: str = "fp32",
        max_memory_mb: float | None = None,
        inference_hw: tuple[int, int] | None = None,
        max_dim: int | None = None,
        coefficients: MemoryCoefficients | None = None,
        calibrate_if_missing: bool = True,
        measure_memory: bool = False,
        backend: str = "torch",
        onnx_path: str | Path | None = None,
        threads: int = 0,
        cpu_kernels: bool = True,
    ) -> None:
        if backend not in BACKENDS:
            raise ConfigError(f"backend must be one of {BACKENDS}, got {backend!r}")
        if backend == "onnxruntime" and dtype != "fp32":
            raise ConfigError("backend onnxruntime runs the fp32 graph only")
        if dtype not in DTYPES:
            raise ConfigError(f"dtype must be one of {sorted(DTYPES)}, got {dtype!r}")
        self.device = torch.device(device)
        if self.device.type == "cuda" and not torch.cuda.is_available():
            raise ConfigError("device is cuda but CUDA is not available; use device=cpu")
        if dtype != "fp32" and self.device.type != "cuda":
            raise ConfigError(f"dtype {dtype} needs a CUDA device")
        if inference_hw is not None and min(inference_hw) < 16:
            raise ConfigError(f"inference size must be at least 16x16, got {inference_hw}")
        # Inference copy with BatchNorm folded into the convolutions (same result, less work).
        self.model = fold_batchnorm(model).to(self.device)
        self.model.use_cpu_kernels = cpu_kernels and backend == "torch" and cpu_kernels_apply(self.device, dtype)
        self.dtype = dtype
        self.inference_hw = tuple(inference_hw) if inference_hw is not None else None
        self.max_dim = max_dim
        self.measure_memory = measure_memory
        self.backend = backend
        self.threads = threads
        self._sessions: dict[ExportSpec, OnnxRuntimeNetwork] = {}
        self._fixed_spec: ExportSpec | None = None
        if onnx_path is not None:
            if backend != "onnxruntime":
                raise ConfigError("onnx_path needs backend onnxruntime")
            meta = read_sidecar(onnx_path)
            if meta["config"] != model.config.to_dict():
                raise ConfigError(f"{onnx_path} was exported from a network with another config than the model given")
            self._fixed_spec = ExportSpec(**meta["spec"])
            self._sessions[self._fixed_spec] = OnnxRuntimeNetwork.from_file(onnx_path, threads, self.device)
            if self.inference_hw is None:
                self.inference_hw = (self._fixed_spec.height, self._fixed_spec.width)
        kernels = self.model.use_cpu_kernels
        key = calibration_key(self.device, dtype, model.config.source_features, backend, kernels)
        if coefficients is None:
            coefficients = coefficients_for(self.device, dtype, model.config.source_features, backend, kernels)
        if coefficients is None:
            if not calibrate_if_missing or backend != "torch":
                raise ConfigError(f"no memory calibration for {key}; run zipmvs-bench --calibrate")
            coefficients, _ = calibrate(self.model, self.device, dtype)
        self.planner = MemoryPlanner(coefficients, max_memory_mb)

    @classmethod
    def from_weights(cls, weights: str | Path | None = None, device: str = "cpu", source_features: str | None = None, **kwargs: object) -> "DepthEstimator":
        """Load a checkpoint (default: shipped weights) and build the estimator."""
        overrides = {"source_features": source_features} if source_features else None
        return cls(load_model(weights, device, overrides), device=device, **kwargs)  # type: ignore[arg-type]

    def plan(self, image_hw: tuple[int, int], n_views: int) -> tuple[int, int]:
        """Inference size for images of ``image_hw`` with ``n_views`` views (MemoryBudgetError if none fits)."""
        if self.inference_hw is not None:
            if self.planner.max_memory_mb is not None:
                need = self.planner.predict_mb(self.inference_hw, n_views)
                budget = self.planner.max_memory_mb * self.planner.headroom
                if need > budget:
                    raise MemoryBudgetError(
                        f"inference size {self.inference_hw} needs about {need:.3g} MB > {budget:.3g} MB (max_memory_mb="
                        f"{self.planner.max_memory_mb:g} less {100 * (1 - self.planner.headroom):.0f}% headroom); "
                        f"lower the size or raise max_memory_mb to at least {need / self.planner.headroom:.3g}"
                    )
            return self.inference_hw  # type: ignore[return-value]
        return self.planner.plan(image_hw, n_views, self.max_dim)

    def _session(self, hw: tuple[int, int], n_views: int) -> OnnxRuntimeNetwork:
        spec = ExportSpec(int(hw[0]), int(hw[1]), n_views)
        if self._fixed_spec is not None and spec != self._fixed_spec:
            raise InputError(
                f"the exported graph takes {self._fixed_spec.views} views at {self._fixed_spec.height}x"
                f"{self._fixed_spec.width}, got {n_views} views at {hw[0]}x{hw[1]}"
            )
        if spec not in self._sessions:
            self._sessions[spec] = OnnxRuntimeNetwork.from_model(self.model, spec, self.threads, self.device)
        return self._sessions[spec]

    def prepare(self, image_hw: tuple[int, int], n_views: int) -> tuple[int, int]:
        """Plan the size for ``image_hw`` and ``n_views`` and, with onnxruntime, build its session
        now (an in-memory export takes tens of seconds) instead of on the first frame."""
        hw = self.plan(image_hw, n_views)
        if self.backend == "onnxruntime":
            self._session(hw, n_views)
        return hw

    def estimate(self, ref: Frame, sources: Sequence[Frame], depth_min: float, depth_max: float) -> DepthResult:
        """Depth of ``ref`` from ``sources`` (best first) within [depth_min, depth_max]."""
        if not sources:
            raise InputError("need at least one source frame")
        if not (np.isfinite(depth_min) and np.isfinite(depth_max) and 0 < depth_min < depth_max):
            raise InputError(f"need 0 < depth_min < depth_max, got {depth_min}, {depth_max}")
        frames = [ref, *sources]
        hw = self.plan(ref.hw, len(frames))
        # The first call at a new size exports the graph (onnxruntime without onnx_path): not timed.
        session = self._session(hw, len(frames)) if self.backend == "onnxruntime" else None
        t0 = time.perf_counter()
        arrays = [resize_frame(f, hw) for f in frames]
        images = torch.from_numpy(np.stack([a[0] for a in arrays]))[None]
        intrinsics = torch.from_numpy(np.stack([a[1] for a in arrays]).astype(np.float32))[None]
        poses = torch.from_numpy(np.stack([f.world_T_cam for f in frames]))[None]
        d_min = torch.tensor([depth_min], dtype=torch.float32)
        d_max = torch.tensor([depth_max], dtype=torch.float32)

        def run() -> tuple[np.ndarray, np.ndarray]:
            if session is not None:
                depth, conf = session.run(images, intrinsics, poses, d_min, d_max)
            else:
                out = predict(self.model, images, intrinsics, poses, d_min, d_max, self.dtype)
                depth, conf = out.depth, out.confidence
            return depth[0, 0].cpu().numpy(), conf[0, 0].cpu().numpy()

        peak_mb = None
        if self.measure_memory and self.backend == "onnxruntime":
            (depth, conf), peak_mb = measure_rss_peak_mb(run)
        elif self.measure_memory:
            (depth, conf), peak = measure_peak(run, self.device)
            peak_mb = peak.torch_mb
        else:
            depth, conf = run()
        runtime = time.perf_counter() - t0
        depth = depth.astype(np.float32)
        depth[~np.isfinite(depth)] = np.nan
        return DepthResult(depth, conf.astype(np.float32), arrays[0][1], hw, runtime, peak_mb)
