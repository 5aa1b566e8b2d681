"""zipmvs-export: write the ZipMVS network as an ONNX graph for a fixed size and view count.

    zipmvs-export --format onnx --size 512x640 --views 5 --out out/zipmvs_512x640_n5.onnx

Writes the graph (BatchNorm folded, fp32, batch 1) and a sidecar ``<out>.json`` with the
config, the weights' file, hash and metadata, and the input/output names, shapes and dtypes.
``--check`` runs the graph once with onnxruntime and compares it with the PyTorch forward.
"""
from __future__ import annotations

import argparse
import logging
from pathlib import Path
from typing import Any

import numpy as np
import torch

from zipmvs_ros.errors import ZipMVSError
from zipmvs_ros.model.bn_folding import fold_batchnorm
from zipmvs_ros.model.checkpoint import default_weights_path, load_model, read_checkpoint
from zipmvs_ros.model.export import DEFAULT_OPSET, ExportSpec, example_inputs, export_metadata, export_onnx_model, file_sha256, write_export
from zipmvs_ros.model.inference import predict
from zipmvs_ros.model.zipmvs import ZipMVS
from zipmvs_ros.tools.cli_common import fail, parse_size, setup_logging

LOG = logging.getLogger("zipmvs.export")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="zipmvs-export", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--format", choices=("onnx",), default="onnx")
    p.add_argument("--size", type=parse_size, default=(512, 640), help="input H x W (default 512x640)")
    p.add_argument("--views", type=int, default=5, help="views N, reference included (default 5)")
    p.add_argument("--weights", type=Path, default=None, help="checkpoint (default: shipped weights)")
    p.add_argument("--opset", type=int, default=DEFAULT_OPSET)
    p.add_argument("--no-optimize", action="store_true", help="skip the ONNX optimizer (faster export, more nodes)")
    p.add_argument("--float32-poses", action="store_true", help="world_T_cam as float32 and pose algebra in float32 (TensorRT has no float64)")
    p.add_argument("--check", action="store_true", help="compare onnxruntime with PyTorch on a random input")
    p.add_argument("--out", type=Path, required=True, help="the .onnx file to write")
    p.add_argument("-v", "--verbose", action="store_true")
    return p


def export_to_file(
    model: ZipMVS, spec: ExportSpec, out: Path, weights: dict[str, Any], opset: int = DEFAULT_OPSET,
    optimize: bool = True, float32_poses: bool = False,
) -> Path:
    """Export the BatchNorm-folded copy of ``model`` to ``out`` plus its sidecar."""
    folded = fold_batchnorm(model)
    proto = export_onnx_model(folded, spec, opset, optimize, float32_poses)
    return write_export(proto, export_metadata(folded, spec, opset, weights, float32_poses), out)


def weights_record(path: Path | None) -> dict[str, Any]:
    """File name, sha256 and training metadata of the checkpoint an export was made from."""
    path = default_weights_path() if path is None else path
    return {"file": path.name, "sha256": file_sha256(path), "metadata": read_checkpoint(path).get("metadata", {})}


def compare_with_torch(model: ZipMVS, onnx_path: Path, spec: ExportSpec) -> dict[str, float]:
    """Max relative depth difference and max confidence difference, onnxruntime vs PyTorch."""
    from zipmvs_ros.core.onnx_backend import OnnxRuntimeNetwork

    inputs = example_inputs(spec)
    depth, conf = OnnxRuntimeNetwork.from_file(onnx_path).run(*inputs)
    ref = predict(fold_batchnorm(model), *inputs)
    rel = (depth - ref.depth).abs() / ref.depth
    return {"max_rel_depth": float(rel.max()), "frac_over_0.5pct": float((rel > 0.005).float().mean()),
            "max_abs_confidence": float(np.abs((conf - ref.confidence).numpy()).max())}


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(args.verbose)
    try:
        spec = ExportSpec(args.size[0], args.size[1], args.views)
        model = load_model(args.weights, "cpu")
        with torch.no_grad():
            out = export_to_file(
                model, spec, args.out, weights_record(args.weights), args.opset, not args.no_optimize, args.float32_poses
            )
        print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB) for {spec.views} views at {spec.height}x{spec.width}")
        if args.check:
            print("onnxruntime vs PyTorch:", compare_with_torch(model, out, spec))
    except ZipMVSError as exc:
        return fail(str(exc))
    return 0
