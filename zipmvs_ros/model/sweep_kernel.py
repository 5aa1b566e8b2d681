"""The fused plane-sweep kernel: warp + group-wise correlation in one pass, CPU inference only.

``csrc/warp_correlation.cpp`` computes V^g(p, j) for every reference pixel, hypothesis and group
directly from the channels-last source feature, without materialising the (C, D, H, W) warped
volume that ``warp_features`` + ``group_correlation`` build (same sample positions, same bilinear
weights, same zero padding; results agree to float rounding). It has no backward: training
keeps the eager path, and the network uses the kernel only where autograd is off.

The kernel is compiled on first use with torch's C++ extension builder (gcc and ninja; about
10-30 s once, then reused from ``TORCH_EXTENSIONS_DIR``, default ``~/.cache/torch_extensions``).
Where it cannot be built (no compiler on the robot, a read-only home) ``load_sweep_kernel``
returns None with one warning and the eager path runs instead.
"""
from __future__ import annotations

import contextlib
import functools
import logging
import os
import shutil
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import torch

LOGGER = logging.getLogger(__name__)

SOURCE = Path(__file__).with_name("csrc") / "warp_correlation.cpp"
LIBRARY_NAME = "zipmvs_sweep_kernel"
# Portable flags: the build cache may be shared between machines (a container image), so no
# -march=native. fp contraction off: the same float operations as the eager path.
CFLAGS = ("-O3", "-ffp-contract=off")

SweepKernel = Callable[..., torch.Tensor]
# (channels, groups) the kernel is compiled for (the default config uses (16|32|64, 8)).
SUPPORTED = frozenset((c, g) for c in (8, 16, 32, 64) for g in (4, 8))


@contextlib.contextmanager
def _ninja_on_path() -> Iterator[None]:
    """Put the ninja of this Python's environment (PyPI ``ninja``) on PATH while building."""
    if shutil.which("ninja") is not None:
        yield
        return
    old = os.environ.get("PATH", "")
    os.environ["PATH"] = os.pathsep.join([str(Path(sys.executable).parent), old])
    try:
        yield
    finally:
        os.environ["PATH"] = old


@functools.lru_cache(maxsize=1)
def load_sweep_kernel() -> SweepKernel | None:
    """Build (or reuse the cached build of) the kernel and return its op; None if it can't be built.

    The op: ``(ref_hwc (B, H*W, C), src_hwc (B, Hs, Ws, C), rays (B, 3, H*W), offset (B, 3),
    depth (B, D, H*W), groups, min_z) -> (B, G, D, H*W)``, float32 CPU tensors.
    """
    try:
        from torch.utils import cpp_extension

        with _ninja_on_path():
            cpp_extension.load(
                name=LIBRARY_NAME,
                sources=[str(SOURCE)],
                extra_cflags=list(CFLAGS),
                is_python_module=False,
                verbose=False,
            )
        return torch.ops.zipmvs.warp_group_correlation
    except (ImportError, OSError, RuntimeError, subprocess.CalledProcessError) as exc:
        LOGGER.warning("fused sweep kernel not available (%s); using the eager warp + correlation", exc)
        return None


def fused_group_correlation(
    kernel: SweepKernel,
    ref_feature: torch.Tensor,
    src_feature: torch.Tensor,
    rays: torch.Tensor,
    offset: torch.Tensor,
    depth: torch.Tensor,
    groups: int,
    min_z: float,
) -> torch.Tensor:
    """Group correlation of the reference with the source warped under ``depth``, via the kernel.

    Args:
        kernel: from ``load_sweep_kernel``.
        ref_feature: (B, C, H, W); src_feature: (B, C, Hs, Ws).
        rays: (B, 3, H*W) and offset (B, 3, 1): the ``WarpGeometry`` terms.
        depth: (B, D, H, W) hypotheses.

    Returns:
        (B, G, D, H, W), as ``group_correlation(ref, warp_features(src, geometry, depth), groups)``.
    """
    b, c, h, w = ref_feature.shape
    d = depth.shape[1]
    ref_hwc = ref_feature.float().permute(0, 2, 3, 1).reshape(b, h * w, c)
    src_hwc = src_feature.float().permute(0, 2, 3, 1)
    out = kernel(
        ref_hwc.contiguous(),
        src_hwc.contiguous(),
        rays.float().contiguous(),
        offset.float().reshape(b, 3).contiguous(),
        depth.float().reshape(b, d, h * w).contiguous(),
        groups,
        min_z,
    )
    return out.view(b, groups, d, h, w)
