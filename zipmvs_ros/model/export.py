"""Export of the ZipMVS network to an ONNX graph for a fixed input size (H, W) and view count N.

The graph takes the network's five tensors and returns (depth, confidence):

    images (1, N, 3, H, W) float32 in [0, 1]; intrinsics (1, N, 3, 3) float32;
    world_T_cam (1, N, 4, 4) float64; depth_min, depth_max (1,) float32
    -> depth (1, 1, H, W) float32, confidence (1, 1, H, W) float32

Two things of the eager forward do not trace into ONNX and are replaced for the export only:

* the value checks of ``ZipMVS._check_inputs`` (``0 < depth_min < depth_max``) branch on tensor
  values; the exported graph keeps the shape checks (a graph has fixed shapes anyway) and the
  caller (``core.onnx_backend``) checks the values on the host before every run;
* ``torch.linalg.inv`` (4x4 poses, 3x3 intrinsics) has no ONNX operator; it is decomposed into
  the adjugate formula (cofactors / determinant), the same inverse to rounding for any
  invertible matrix, with no pivoting and only element-wise operators.
"""
from __future__ import annotations

import copy
import hashlib
import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn
from torch.overrides import TorchFunctionMode

from zipmvs_ros.errors import ConfigError, InputError
from zipmvs_ros.model.zipmvs import ZipMVS

LOG = logging.getLogger(__name__)
FORMAT = "zipmvs_ros.onnx"
VERSION = 1
DEFAULT_OPSET = 18
INPUT_NAMES = ("images", "intrinsics", "world_T_cam", "depth_min", "depth_max")
OUTPUT_NAMES = ("depth", "confidence")


@dataclass(frozen=True)
class ExportSpec:
    """Fixed input size of an exported graph: image (height, width), number of views, batch 1."""

    height: int
    width: int
    views: int

    def __post_init__(self) -> None:
        if min(self.height, self.width) < 16:
            raise ConfigError(f"export size must be at least 16x16, got {self.height}x{self.width}")
        if self.views < 2:
            raise ConfigError(f"export needs at least 2 views (reference + source), got {self.views}")

    def input_shapes(self) -> dict[str, tuple[int, ...]]:
        n = self.views
        return {
            "images": (1, n, 3, self.height, self.width),
            "intrinsics": (1, n, 3, 3),
            "world_T_cam": (1, n, 4, 4),
            "depth_min": (1,),
            "depth_max": (1,),
        }


INPUT_DTYPES = {"images": "float32", "intrinsics": "float32", "world_T_cam": "float64", "depth_min": "float32", "depth_max": "float32"}


class _ShapeCheckedZipMVS(ZipMVS):
    """ZipMVS whose input check reads shapes only (tensor-valued checks cannot be traced)."""

    @staticmethod
    def _check_inputs(
        images: torch.Tensor,
        intrinsics: torch.Tensor,
        world_T_cam: torch.Tensor,
        depth_min: torch.Tensor,
        depth_max: torch.Tensor,
    ) -> None:
        b, v = images.shape[:2]
        if images.dim() != 5 or images.shape[2] != 3 or v < 2:
            raise InputError(f"images must be (B, V>=2, 3, H, W), got {tuple(images.shape)}")
        if tuple(intrinsics.shape) != (b, v, 3, 3) or tuple(world_T_cam.shape) != (b, v, 4, 4):
            raise InputError("intrinsics / world_T_cam do not match the images' (B, V)")
        if depth_min.shape != (b,) or depth_max.shape != (b,):
            raise InputError(f"depth_min/depth_max must be ({b},)")


class DepthConfidenceNet(nn.Module):
    """Tensor-only wrapper for tracing: the five network inputs -> (depth, confidence).

    Args:
        model: a ZipMVS network (usually the BatchNorm-folded inference copy); it is copied,
            the caller's model is not modified.
    """

    def __init__(self, model: ZipMVS) -> None:
        super().__init__()
        net = copy.deepcopy(model).eval()
        # Same modules and weights; only the input check differs (see the module docstring).
        net.__class__ = _ShapeCheckedZipMVS
        net.use_cpu_kernels = False  # the graph holds standard ops only (no custom CPU kernels)
        self.net = net

    def forward(
        self,
        images: torch.Tensor,
        intrinsics: torch.Tensor,
        world_T_cam: torch.Tensor,
        depth_min: torch.Tensor,
        depth_max: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Shapes as in ``ZipMVS.forward``. Returns depth, confidence (B, 1, H, W)."""
        out = self.net(images, intrinsics, world_T_cam, depth_min, depth_max)
        return out.depth, out.confidence


def _det(m: list[list[torch.Tensor]]) -> torch.Tensor:
    """Determinant of a small matrix given as nested lists of (...) tensors (Laplace on row 0)."""
    n = len(m)
    if n == 1:
        return m[0][0]
    if n == 2:
        return m[0][0] * m[1][1] - m[0][1] * m[1][0]
    total = None
    for j in range(n):
        minor = [row[:j] + row[j + 1 :] for row in m[1:]]
        term = m[0][j] * _det(minor)
        total = term if total is None else (total + term if j % 2 == 0 else total - term)
    assert total is not None  # n >= 3 here
    return total


def adjugate_inverse(matrix: torch.Tensor) -> torch.Tensor:
    """Inverse of (..., n, n) matrices, n <= 4, as adjugate / determinant (element-wise ops only).

    No pivoting: exact to rounding for any invertible matrix; singular input gives inf/NaN.
    """
    n = matrix.shape[-1]
    if matrix.shape[-2] != n or not 1 <= n <= 4:
        raise InputError(f"adjugate_inverse needs square matrices up to 4x4, got {tuple(matrix.shape)}")
    m = [[matrix[..., i, j] for j in range(n)] for i in range(n)]
    if n == 1:
        return 1.0 / matrix
    det = _det(m)
    cof = []
    for i in range(n):
        row = []
        for j in range(n):
            minor = [r[:j] + r[j + 1 :] for k, r in enumerate(m) if k != i]
            c = _det(minor)
            row.append(c if (i + j) % 2 == 0 else -c)
        cof.append(torch.stack(row, dim=-1))
    adjugate = torch.stack(cof, dim=-1)  # transpose of the cofactor matrix
    return adjugate / det[..., None, None]


class ExportTraceMode(TorchFunctionMode):
    """While active, ``torch.linalg.inv`` calls run ``adjugate_inverse`` (traceable to ONNX) and,
    with ``float32_poses``, ``Tensor.double()`` keeps float32 (TensorRT has no float64)."""

    def __init__(self, float32_poses: bool = False) -> None:
        super().__init__()
        self.float32_poses = float32_poses

    def __torch_function__(self, func: Any, types: Any, args: tuple = (), kwargs: dict | None = None) -> Any:
        if func is torch.linalg.inv:
            return adjugate_inverse(args[0])
        if self.float32_poses and func is torch.Tensor.double:
            return args[0].float()
        return func(*args, **(kwargs or {}))


def example_inputs(spec: ExportSpec, device: torch.device | str = "cpu") -> tuple[torch.Tensor, ...]:
    """A valid input set of ``spec``'s shapes (random images, a sideways rig, depth 1..10)."""
    shapes = spec.input_shapes()
    gen = torch.Generator().manual_seed(0)
    images = torch.rand(shapes["images"], generator=gen)
    h, w = spec.height, spec.width
    K = torch.tensor([[0.9 * w, 0.0, w / 2], [0.0, 0.9 * w, h / 2], [0.0, 0.0, 1.0]])
    intrinsics = K.expand(shapes["intrinsics"]).clone()
    poses = torch.eye(4, dtype=torch.float64).expand(shapes["world_T_cam"]).clone()
    poses[0, :, 0, 3] = 0.05 * torch.arange(spec.views, dtype=torch.float64)
    tensors = (images, intrinsics, poses, torch.tensor([1.0]), torch.tensor([10.0]))
    return tuple(t.to(device) for t in tensors)


def export_onnx_model(
    model: ZipMVS, spec: ExportSpec, opset: int = DEFAULT_OPSET, optimize: bool = True, float32_poses: bool = False
) -> Any:
    """Trace ``model`` for ``spec`` and convert it. Returns the ``onnx.ModelProto``.

    The caller usually passes the BatchNorm-folded copy (``bn_folding.fold_batchnorm``), which
    is what the eager inference path runs. Export runs on CPU. ``optimize`` runs the ONNX
    optimizer (constant folding, fewer nodes: what a TensorRT build wants; slower to export;
    onnxruntime does the same when it builds a session). ``float32_poses``: world_T_cam is a
    float32 input and the pose algebra runs in float32 (eager runs it in float64), for runtimes
    without float64 such as TensorRT.
    """
    # Traced with autograd on (parameters frozen, so nothing is recorded): the 3D-conv layers then
    # take their batched forms (one 2D conv per layer, not one per depth slice scattered into the
    # output), the same function; at 512x640 with 5 views the export then took 38 s on this
    # project's CPU instead of about 11 minutes.
    wrapper = DepthConfidenceNet(model).cpu().requires_grad_(False)
    inputs = example_inputs(spec)
    if float32_poses:
        inputs = tuple(t.float() for t in inputs)
    with torch.enable_grad(), ExportTraceMode(float32_poses):
        program = torch.export.export(wrapper, inputs, strict=False)
    with torch.no_grad():
        onnx_program = torch.onnx.export(
            program,
            inputs,
            input_names=list(INPUT_NAMES),
            output_names=list(OUTPUT_NAMES),
            opset_version=opset,
            dynamo=True,
            external_data=False,
            optimize=optimize,
            verbose=False,
        )
    return onnx_program.model_proto


def file_sha256(path: str | Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def export_metadata(
    model: ZipMVS, spec: ExportSpec, opset: int, weights: dict[str, Any], float32_poses: bool = False
) -> dict[str, Any]:
    """The sidecar written next to an exported graph: config, weights, input/output spec."""
    shapes = spec.input_shapes()
    dtypes = {**INPUT_DTYPES, "world_T_cam": "float32"} if float32_poses else INPUT_DTYPES
    return {
        "format": FORMAT,
        "version": VERSION,
        "opset": opset,
        "torch": torch.__version__,
        "config": model.config.to_dict(),
        "batchnorm_folded": True,
        "weights": weights,
        "spec": {"height": spec.height, "width": spec.width, "views": spec.views},
        "inputs": [{"name": n, "shape": list(shapes[n]), "dtype": dtypes[n]} for n in INPUT_NAMES],
        "outputs": [{"name": n, "shape": [1, 1, spec.height, spec.width], "dtype": "float32"} for n in OUTPUT_NAMES],
    }


def sidecar_path(onnx_path: str | Path) -> Path:
    """``model.onnx`` -> ``model.onnx.json``."""
    onnx_path = Path(onnx_path)
    return onnx_path.with_name(onnx_path.name + ".json")


def write_export(proto: Any, metadata: dict[str, Any], path: str | Path) -> Path:
    """Write the graph to ``path`` and its metadata to ``sidecar_path(path)``. Returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(proto.SerializeToString())
    sidecar_path(path).write_text(json.dumps(metadata, indent=1) + "\n")
    LOG.info("wrote %s (%.1f MB) and %s", path, path.stat().st_size / 1e6, sidecar_path(path).name)
    return path
