"""zipmvs-bench: latency and peak memory of the ZipMVS network (or the whole per-view pipeline).

Records one JSON object per (size, views, dtype): height, width, views, dtype, device,
latency_s (median over --repeat runs after --warmup), latency_min_s/latency_max_s, peak_mb
(CUDA: torch.cuda.max_memory_allocated; CPU: peak of torch's allocations, measured in a separate
profiled run; onnxruntime: the process's resident-memory growth during a fresh session's first
run), rss_mb (CPU process RSS high-water mark), predicted_mb (the memory model), backend, cpu
(model name), torch_threads. With several backends a side-by-side table gives each one's
latency relative to the first, measured in the same run.

    zipmvs-bench --sizes 512x640 --views 2,5,6 --repeat 5 --json out/bench.json
    zipmvs-bench --sizes 512x640 --views 5 --backend torch,torch-eager,onnxruntime --pipeline
    zipmvs-bench --calibrate zipmvs_ros/core/memory_calibration.json   # refit the memory model
"""
from __future__ import annotations

import argparse
import json
import logging
import statistics
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from zipmvs_ros.errors import ZipMVSError
from zipmvs_ros.core.frame import Frame
from zipmvs_ros.core.memory import (
    MemoryCoefficients,
    calibration_key,
    coefficients_for,
    fit_coefficients,
    measure_forward_mb,
    relative_error,
)
from zipmvs_ros.core.memory_probe import measure_peak
from zipmvs_ros.core.onnx_backend import BACKENDS, OnnxRuntimeNetwork, measure_rss_peak_mb
from zipmvs_ros.core.pipeline import DepthEstimator
from zipmvs_ros.model.bn_folding import fold_batchnorm
from zipmvs_ros.model.checkpoint import load_model
from zipmvs_ros.model.config import ZipMVSConfig
from zipmvs_ros.model.cpu_kernels import cpu_kernels_apply
from zipmvs_ros.model.export import ExportSpec
from zipmvs_ros.model.inference import predict
from zipmvs_ros.model.zipmvs import ZipMVS
from zipmvs_ros.tools.cli_common import fail, parse_int_list, setup_logging, strict_json
from zipmvs_ros.tools.machine import cpu_model_name, isa_record
from zipmvs_ros.core.heap import retain_freed_memory

LOG = logging.getLogger("zipmvs.bench")
# "torch" is what DepthEstimator runs (the fused CPU kernels on the CPU in fp32); "torch-eager"
# the same network with standard ops only, to see what the kernels are worth on this machine.
BENCH_BACKENDS = (*BACKENDS, "torch-eager")
DEFAULT_SIZES = "256x320,512x640,1152x1600,1200x1600"


def _runtime(backend: str) -> str:
    """The DepthEstimator backend (and memory calibration) a bench backend runs on."""
    return "torch" if backend == "torch-eager" else backend


def _runs_kernels(backend: str, device: torch.device, dtype: str) -> bool:
    """Whether bench backend ``backend`` runs the fused CPU kernels here ("torch" where they apply)."""
    return backend == "torch" and cpu_kernels_apply(device, dtype)


def parse_sizes(text: str) -> list[tuple[int, int]]:
    out = []
    for part in text.split(","):
        try:
            h, w = (int(v) for v in part.lower().split("x"))
        except ValueError as exc:
            raise argparse.ArgumentTypeError(f"sizes must look like 512x640,1152x1600 (HxW), got {part!r}") from exc
        out.append((h, w))
    return out


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="zipmvs-bench", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cpu")
    p.add_argument("--sizes", type=parse_sizes, default=parse_sizes(DEFAULT_SIZES))
    p.add_argument("--views", type=parse_int_list, default=[2, 3, 4, 5, 6])
    p.add_argument("--dtype", default="fp32", help="comma list of fp32, fp16, bf16 (reduced precision on CUDA)")
    p.add_argument("--repeat", type=int, default=5)
    p.add_argument("--warmup", type=int, default=1)
    p.add_argument("--source-features", choices=("cache", "offload", "recompute"), default=None, help="override the model's mode")
    p.add_argument("--weights", type=Path, default=None, help="checkpoint (default: shipped weights)")
    p.add_argument("--pipeline", action="store_true", help="time DepthEstimator.estimate on Frames (resize, copies) instead of the bare network")
    p.add_argument("--no-memory", action="store_true", help="skip the peak-memory run")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: default); onnxruntime uses the same count")
    p.add_argument(
        "--backend", default="torch",
        help="comma list of torch, torch-eager (without the fused CPU kernels), onnxruntime (the exported graph)",
    )
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--calibrate", type=Path, default=None, help="fit the memory model on this device and write/merge it into this JSON")
    p.add_argument("--calib-sizes", type=parse_sizes, default=parse_sizes("256x320,512x640"), help="sizes measured by --calibrate")
    p.add_argument("-v", "--verbose", action="store_true")
    return p


def synthetic_inputs(hw: tuple[int, int], views: int, device: torch.device) -> tuple[torch.Tensor, ...]:
    """Random images with a plausible rig: (images, K, poses, d_min, d_max)."""
    h, w = hw
    gen = torch.Generator().manual_seed(0)
    images = torch.rand(1, views, 3, h, w, generator=gen).to(device)
    K = torch.tensor([[0.9 * w, 0.0, w / 2], [0.0, 0.9 * w, h / 2], [0.0, 0.0, 1.0]])
    intrinsics = K.expand(1, views, 3, 3).clone().to(device)
    poses = torch.eye(4, dtype=torch.float64).expand(1, views, 4, 4).clone()
    for i in range(views):
        poses[0, i, 0, 3] = 0.05 * i
    return images, intrinsics, poses.to(device), torch.tensor([1.0], device=device), torch.tensor([10.0], device=device)


def synthetic_frames(hw: tuple[int, int], views: int) -> list[Frame]:
    rng = np.random.default_rng(0)
    h, w = hw
    K = np.array([[0.9 * w, 0.0, w / 2], [0.0, 0.9 * w, h / 2], [0.0, 0.0, 1.0]])
    frames = []
    for i in range(views):
        T = np.eye(4)
        T[0, 3] = 0.05 * i
        frames.append(Frame(rng.integers(0, 255, (h, w, 3), dtype=np.uint8), K, T, stamp_ns=i))
    return frames


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _callable(
    model: ZipMVS, hw: tuple[int, int], views: int, dtype: str, device: torch.device, backend: str, pipeline: bool,
    coefficients: MemoryCoefficients | None,
) -> tuple[Callable[[], Any], bool]:
    """One forward of ``backend`` (onnxruntime: a fresh session, exported in memory), and whether
    it runs the fused CPU kernels."""
    kernels = _runs_kernels(backend, device, dtype)
    if pipeline:
        est = DepthEstimator(
            model, device, dtype, inference_hw=hw, coefficients=coefficients or MemoryCoefficients(0, 0, 0),
            backend=_runtime(backend), cpu_kernels=kernels,
        )
        frames = synthetic_frames(hw, views)
        est.prepare(hw, views)  # onnxruntime: export before timing
        return (lambda: est.estimate(frames[0], frames[1:], 1.0, 10.0)), est.model.use_cpu_kernels
    inputs = synthetic_inputs(hw, views, device)
    if backend == "onnxruntime":
        net = OnnxRuntimeNetwork.from_model(model, ExportSpec(hw[0], hw[1], views), device=device)
        return (lambda: net.run(*inputs)), False

    def forward() -> Any:
        model.use_cpu_kernels = kernels
        return predict(model, *inputs, dtype=dtype)

    return forward, kernels


def bench_one(
    model: ZipMVS, hw: tuple[int, int], views: int, dtype: str, device: torch.device, args: argparse.Namespace,
    coefficients: MemoryCoefficients | None, backend: str = "torch",
) -> dict[str, Any]:
    call, kernels = _callable(model, hw, views, dtype, device, backend, args.pipeline, coefficients)
    record: dict[str, Any] = {}
    if backend == "onnxruntime" and not args.no_memory:
        # onnxruntime keeps its arena after the first run: the first run's growth is the peak.
        _, record["peak_mb"] = measure_rss_peak_mb(call)
    for _ in range(args.warmup):
        call()
    times = []
    for _ in range(args.repeat):
        _sync(device)
        t0 = time.perf_counter()
        call()
        _sync(device)
        times.append(time.perf_counter() - t0)
    record.update({
        "height": hw[0], "width": hw[1], "views": views, "dtype": dtype, "device": str(device), "backend": backend,
        "mode": "pipeline" if args.pipeline else "network", "source_features": model.config.source_features,
        "latency_s": statistics.median(times), "latency_min_s": min(times), "latency_max_s": max(times),
        "repeat": args.repeat, "cpu": cpu_model_name(), "isa": isa_record(), "torch_threads": torch.get_num_threads(),
        "cpu_kernels": kernels,
    })
    if backend != "onnxruntime" and not args.no_memory:
        _, peak = measure_peak(call, device)
        record["peak_mb"] = peak.torch_mb
        record["rss_mb"] = peak.rss_mb
    if coefficients is not None:
        record["predicted_mb"] = coefficients.predict_mb(hw, views)
        if "peak_mb" in record:
            record["prediction_error"] = relative_error(record["predicted_mb"], record["peak_mb"])
    return record


def hardware(device: torch.device) -> str:
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return f"{cpu_model_name()}, {torch.get_num_threads()} torch threads"


def markdown_table(records: list[dict[str, Any]]) -> str:
    lines = [
        "| H x W | N | dtype | device | backend | latency s (min-max) | vs first backend | peak MB | predicted MB |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    first: dict[tuple[Any, ...], float] = {}
    for r in records:
        case = (r["height"], r["width"], r["views"], r["dtype"])
        first.setdefault(case, r["latency_s"])
        peak = f"{r['peak_mb']:.1f}" if "peak_mb" in r else "-"
        pred = f"{r['predicted_mb']:.1f}" if "predicted_mb" in r else "-"
        lines.append(
            f"| {r['height']}x{r['width']} | {r['views']} | {r['dtype']} | {r['device']} | {r.get('backend', 'torch')} | "
            f"{r['latency_s']:.3f} ({r['latency_min_s']:.3f}-{r['latency_max_s']:.3f}) | "
            f"{r['latency_s'] / first[case]:.2f}x | {peak} | {pred} |"
        )
    return "\n".join(lines)


def onnxruntime_forward_mb(model: ZipMVS, hw: tuple[int, int], views: int, device: torch.device) -> float:
    """Resident-memory growth of a fresh onnxruntime session's first run (its arena's peak)."""
    net = OnnxRuntimeNetwork.from_model(model, ExportSpec(hw[0], hw[1], views), device=device)
    inputs = synthetic_inputs(hw, views, device)
    return measure_rss_peak_mb(lambda: net.run(*inputs))[1]


def run_calibration(
    model: ZipMVS, device: torch.device, dtypes: list[str], out: Path, sizes: list[tuple[int, int]], backend: str = "torch"
) -> dict[str, Any]:
    """Fit the memory model of ``backend`` (a bench backend: "torch" with the fused CPU kernels
    where they apply, "torch-eager" without, "onnxruntime") and write/merge it into ``out``."""
    table = json.loads(out.read_text()) if out.is_file() else {}
    runtime = _runtime(backend)
    for dtype in dtypes:
        kernels = _runs_kernels(backend, device, dtype)
        if runtime == "onnxruntime":
            samples = [(h, w, n, onnxruntime_forward_mb(model, (h, w), n, device)) for h, w in sizes for n in (2, 5)]
        else:
            model.use_cpu_kernels = kernels
            samples = [(h, w, n, measure_forward_mb(model, (h, w), n, device, dtype)) for h, w in sizes for n in (2, 5)]
        coef = fit_coefficients(samples)
        key = calibration_key(device, dtype, model.config.source_features, runtime, kernels)
        table[key] = {"a": coef.a, "b": coef.b, "c": coef.c, "samples": samples, "hardware": hardware(device), "torch": torch.__version__}
        LOG.info("%s: a=%.4g b=%.4g c=%.2f", key, coef.a, coef.b, coef.c)
    out.write_text(json.dumps(table, indent=1) + "\n")
    return table


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(args.verbose)
    retain_freed_memory()  # forwards back to back reuse their freed pages (core/heap.py)
    try:
        device = torch.device(args.device)
        if device.type == "cuda" and not torch.cuda.is_available():
            return fail("--device cuda given but CUDA is not available")
        if args.threads > 0:
            torch.set_num_threads(args.threads)
        overrides = {"source_features": args.source_features} if args.source_features else None
        try:
            model = load_model(args.weights, device, overrides)
        except ZipMVSError as exc:
            if args.weights is not None:
                raise
            LOG.warning("%s; benchmarking randomly initialised weights (same cost)", exc)
            cfg = ZipMVSConfig(**({"source_features": args.source_features} if args.source_features else {}))
            model = ZipMVS(cfg).to(device).eval()
        model = fold_batchnorm(model)  # what DepthEstimator runs
        dtypes = [d.strip() for d in args.dtype.split(",") if d.strip()]
        backends = [b.strip() for b in args.backend.split(",") if b.strip()]
        unknown = set(backends) - set(BENCH_BACKENDS)
        if unknown:
            return fail(f"--backend must be a comma list of {', '.join(BENCH_BACKENDS)}, got {sorted(unknown)}")
        if args.calibrate is not None:
            for backend in dict.fromkeys(backends):
                run_calibration(model, device, dtypes, args.calibrate, args.calib_sizes, backend)
            print(f"wrote memory calibration to {args.calibrate}")
            return 0
        records = []
        for dtype in dtypes:
            for hw in args.sizes:
                for views in args.views:
                    for backend in backends:
                        kernels = _runs_kernels(backend, device, dtype)
                        coef = coefficients_for(device, dtype, model.config.source_features, _runtime(backend), kernels)
                        rec = bench_one(model, hw, views, dtype, device, args, coef, backend)
                        rec["hardware"] = hardware(device)
                        records.append(rec)
                        LOG.info(
                            "%dx%d N=%d %s %s: %.3f s, peak %s MB", hw[0], hw[1], views, dtype, backend,
                            rec["latency_s"], f"{rec.get('peak_mb', float('nan')):.1f}",
                        )
        print(markdown_table(records))
        if args.json is not None:
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(strict_json(records, indent=1) + "\n")
    except ZipMVSError as exc:
        return fail(str(exc))
    return 0
