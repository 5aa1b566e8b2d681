"""Fused CPU kernels for inference (``csrc/``): compiled on first use, eager fallback.

- ``warp_group_correlation`` (csrc/warp_correlation.cpp): the plane-sweep warp and the group-wise
  correlation in one pass. V^g(p, j) for every reference pixel, hypothesis and group comes
  straight from the channels-last source feature, without materialising the (C, D, H, W) warped
  volume that ``warp_features`` + ``group_correlation`` build (same sample positions, same
  bilinear weights, same zero padding; results agree to float rounding).
- ``gds_gru`` (csrc/gds_gru.cpp): one GDS direction, its depth samples (grid_sample's positions
  and weights, border padding) and the convolutional GRU over them, block by block in cache
  instead of ~20 passes over (rows, pixels) matrices plus the eager grid / grid_sample /
  re-layout passes (exp by a polynomial with ~2e-7 relative error instead of torch's; the test
  bounds the effect on the speculative depth). The hidden state comes back as (hd, N) planes.
- ``gds_head`` (csrc/gds_head.cpp): GDS's depth head (3x3 conv + ReLU, 1x1 + ReLU, 1x1 to 2
  channels) from those planes in one pass, the 8 intermediate channels kept in registers.
- ``one_channel_conv`` (csrc/one_channel_conv.cpp): a 3x3(x3) conv to a single output channel
  on a channels-last input (the U-Net probability heads, ARNet's head, the refinement's
  residual), where oneDNN leaves most vector lanes idle.
- ``planar_conv`` (csrc/planar_conv.cpp): a 3x3(x3) conv (+ residual, + ReLU) from 1, 3 or 8
  input channels stored as planes to 8 or 16, written channels-last or as planes: the first
  layer of each U-Net, of ARNet and of the refinement's depth branch (one input channel), and
  the full-resolution layers of the pyramid's stem and of the refinement (3 and 8 channels),
  where oneDNN has few input channels to vectorise over.
- ``view_weights`` (csrc/view_weights.cpp): the folded ViewWeightNet (1x1 MLP, max over depth,
  sigmoid) and the group mean of one source's level-3 correlation volume in one pass.

None has a backward: training keeps the eager path, and the network uses the kernels only
where autograd is off (``ZipMVS.use_cpu_kernels``, set by ``DepthEstimator``).

They are compiled together on first use with torch's C++ extension builder (gcc and ninja; about
10-30 s once, then reused from ``TORCH_EXTENSIONS_DIR``, default ``~/.cache/torch_extensions``).
Where they cannot be built (no compiler on the robot, a read-only home) ``load_cpu_kernels``
returns None with one warning and the eager path runs instead. So it does on a CPU architecture
their equivalence tests have not passed on (``CHECKED_MACHINES``: x86-64 natively, aarch64 under
qemu with ``make check-aarch64``): there a kernel could compile and still answer wrong.
"""
from __future__ import annotations

import contextlib
import functools
import hashlib
import logging
import os
import platform
import shutil
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path

import torch

from zipmvs_ros.errors import ConfigError
from zipmvs_ros.model import onednn_fused

LOGGER = logging.getLogger(__name__)

CSRC = Path(__file__).with_name("csrc")
SOURCES = tuple(
    CSRC / name
    for name in (
        "warp_correlation.cpp",
        "gds_gru.cpp",
        "gds_head.cpp",
        "one_channel_conv.cpp",
        "planar_conv.cpp",
        "view_weights.cpp",
    )
)
HEADERS = (CSRC / "target_clones.h", CSRC / "conv_rows.h", CSRC / "vec.h")
LIBRARY_NAME = "zipmvs_cpu_kernels"
# Portable flags: the build cache may be shared between machines (a container image), so no
# -march=native (the kernels carry one version per x86 ISA, csrc/target_clones.h, picked at load time).
# fp contraction off: the sweep does the same float operations as the eager path. -fopenmp: ATen's
# parallel_for is an inline OpenMP loop, serial when the extension is compiled without it (its
# GOMP symbols resolve to the OpenMP runtime torch has already loaded).
CFLAGS = ("-O3", "-ffp-contract=off", "-fopenmp")

#: Environment variable that caps the x86 versions the kernels are built with (``auto`` or unset:
#: every version, the CPU's best runs). Like oneDNN's ``ONEDNN_MAX_CPU_ISA`` and ATen's
#: ``ATEN_CPU_CAPABILITY``, it lets an AVX-512 machine run, test and time the AVX2 code.
ISA_ENV = "ZIPMVS_CPU_ISA"
#: The values of ``ISA_ENV``, each with its ``ZIPMVS_ISA_CAP`` (csrc/target_clones.h).
ISA_CAPS = {"auto": 2, "avx512": 2, "avx2": 1, "baseline": 0}

# platform.machine() of the architectures test/test_model_cpu_kernels.py passes on: x86-64 (the
# AVX-512 / AVX2 / baseline clones) and aarch64 (NEON through the same vector code; checked under
# qemu by tools/check_aarch64.sh). Anywhere else the loader refuses the kernels.
CHECKED_MACHINES = frozenset(("x86_64", "AMD64", "aarch64", "arm64"))

Op = Callable[..., torch.Tensor]
# (channels, groups) the sweep kernel is compiled for (the default config uses (16|32|64, 8)).
SWEEP_SUPPORTED = frozenset((c, g) for c in (8, 16, 32, 64) for g in (4, 8))
GRU_MAX_HIDDEN = 32
GRU_MAX_SAMPLES = 16
VIEW_WEIGHT_MAX_GROUPS = 16
VIEW_WEIGHT_MAX_HIDDEN = 32
# Input channels the one-output-channel convolution is compiled for.
ONE_CHANNEL_CONV_INPUTS = frozenset((8, 16))
# Hidden sizes the GDS head kernel is compiled for.
GDS_HEAD_HIDDEN = frozenset((8, 16))
# (input, output) channels the planar-input convolution is compiled for.
PLANAR_CONV_CHANNELS = frozenset(((1, 8), (1, 16), (3, 8), (8, 8)))


@dataclass(frozen=True)
class CpuKernels:
    """The compiled ops (signatures in csrc/ and in the wrappers below)."""

    warp_group_correlation: Op
    gds_gru: Op
    gds_head: Op
    one_channel_conv: Op
    planar_conv: Op
    view_weights: Op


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


def isa_cap(environ: Mapping[str, str] | None = None) -> str:
    """The clone cap asked for through ``ZIPMVS_CPU_ISA`` in ``environ`` (default: this process's
    environment); "auto" when unset.

    Raises:
        ConfigError: the variable holds something other than a key of ``ISA_CAPS``.
    """
    value = (os.environ if environ is None else environ).get(ISA_ENV, "").strip().lower() or "auto"
    if value not in ISA_CAPS:
        raise ConfigError(f"{ISA_ENV}={value!r}: use one of {', '.join(ISA_CAPS)} (or leave it unset)")
    return value


def build_flags() -> tuple[str, ...]:
    """Compiler flags of the library: ``CFLAGS`` and the clone cap."""
    return (*CFLAGS, f"-DZIPMVS_ISA_CAP={ISA_CAPS[isa_cap()]}")


def cpu_flags() -> frozenset[str]:
    """The CPU's feature flags from /proc/cpuinfo (empty where there is none)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                return frozenset(line.split(":", 1)[1].split())
    except OSError:
        pass
    return frozenset()


def kernel_isa(environ: Mapping[str, str] | None = None) -> str:
    """The version the kernels run on this machine under the cap of ``environ`` (default: this
    process's environment): "avx512", "avx2" or "baseline" on x86-64 (what GCC's resolver picks
    from the same CPU flags), else the machine ("aarch64": one build, NEON through the vector code)."""
    if platform.machine() not in ("x86_64", "AMD64"):
        return platform.machine() or "unknown"
    cap = ISA_CAPS[isa_cap(environ)]
    flags = cpu_flags()
    if cap >= 2 and "avx512f" in flags:
        return "avx512"
    if cap >= 1 and "avx2" in flags:
        return "avx2"
    return "baseline"


def library_name() -> str:
    """Build name with a digest of the sources and flags: two package versions on one machine
    (or a process still running the old one) never share or rebuild each other's library, and
    each clone cap has its own build."""
    digest = hashlib.sha256()
    for path in (*SOURCES, *HEADERS):
        digest.update(path.read_bytes())
    digest.update(" ".join(build_flags()).encode())
    return f"{LIBRARY_NAME}_{digest.hexdigest()[:12]}"


@functools.lru_cache(maxsize=1)
def load_cpu_kernels() -> CpuKernels | None:
    """Build (or reuse the cached build of) the kernels; None, with a warning, if they can't be
    built or are not checked on this CPU architecture."""
    machine = platform.machine()
    if machine not in CHECKED_MACHINES:
        LOGGER.warning(
            "fused CPU kernels not checked on %s (only on %s); using the eager ops",
            machine or "this architecture",
            ", ".join(sorted(CHECKED_MACHINES)),
        )
        return None
    try:
        from torch.utils import cpp_extension

        t0 = time.perf_counter()
        name = library_name()
        LOGGER.info("loading the fused CPU kernels %s (compiled on first use, 10-30 s)", name)
        with _ninja_on_path():
            cpp_extension.load(
                name=name,
                sources=[str(p) for p in SOURCES],
                extra_cflags=list(build_flags()),
                is_python_module=False,
                verbose=False,
            )
        LOGGER.info("fused CPU kernels ready in %.1f s (%s code)", time.perf_counter() - t0, kernel_isa())
        ops = torch.ops.zipmvs
        return CpuKernels(
            ops.warp_group_correlation, ops.gds_gru, ops.gds_head, ops.one_channel_conv, ops.planar_conv, ops.view_weights
        )
    except (ImportError, OSError, RuntimeError, subprocess.CalledProcessError) as exc:
        LOGGER.warning("fused CPU kernels not available (%s); using the eager ops", exc)
        return None


def cpu_kernels_apply(device: torch.device, dtype: str) -> bool:
    """Whether inference on ``device`` in ``dtype`` ("fp32", ...) can run the kernels (built here)."""
    return device.type == "cpu" and dtype == "fp32" and load_cpu_kernels() is not None


def fused_group_correlation(
    kernels: CpuKernels,
    ref_feature: torch.Tensor,
    src_feature: torch.Tensor,
    rays: torch.Tensor,
    offset: torch.Tensor,
    depth: torch.Tensor,
    groups: int,
    min_z: float,
    reduce_groups: bool = False,
) -> torch.Tensor:
    """Group correlation of the reference with the source warped under ``depth``, via the kernel.

    Args:
        kernels: from ``load_cpu_kernels``.
        ref_feature: (B, C, H, W); src_feature: (B, C, Hs, Ws).
        rays: (B, 3, H*W) and offset (B, 3, 1): the ``WarpGeometry`` terms.
        depth: (B, D, H, W) hypotheses.

    Returns:
        (B, G, D, H, W), as ``group_correlation(ref, warp_features(src, geometry, depth), groups)``;
        with ``reduce_groups`` its mean over the groups, (B, 1, D, H, W).
    """
    b, c, h, w = ref_feature.shape
    d = depth.shape[1]
    ref_hwc = ref_feature.float().permute(0, 2, 3, 1).reshape(b, h * w, c)
    src_hwc = src_feature.float().permute(0, 2, 3, 1)
    out = kernels.warp_group_correlation(
        ref_hwc.contiguous(),
        src_hwc.contiguous(),
        rays.float().contiguous(),
        offset.float().reshape(b, 3).contiguous(),
        depth.float().reshape(b, d, h * w).contiguous(),
        groups,
        min_z,
        reduce_groups,
    )
    return out.view(b, 1 if reduce_groups else groups, d, h, w)


def fused_gru(
    kernels: CpuKernels,
    fx_init: torch.Tensor,
    fx_gates: torch.Tensor,
    w_init_d: torch.Tensor,
    w_gate_d: torch.Tensor,
    w_h_zr: torch.Tensor,
    w_h_c: torch.Tensor,
    norm_depth: torch.Tensor,
    outer: torch.Tensor,
    fractions: torch.Tensor,
) -> torch.Tensor:
    """One GDS direction: its depth samples and the GRU's last hidden state, as the eager path
    in ``DepthSpeculator.forward`` (grid_sample with border padding, then the GRU loop).

    Args:
        fx_init (hd, N), fx_gates (3hd, N): feature parts of the initial state and of the gates,
            N = B H W pixels in (b, y, x) order.
        w_init_d (hd, 1), w_gate_d (3hd, 1): weights of the sampled depth in them.
        w_h_zr (2hd, hd), w_h_c (hd, hd): hidden-state weights of the gates and the candidate.
        norm_depth: (B, 1, H, W) normalised inverse depth to sample.
        outer: (B, 2, H, W) offset (dx, dy) in pixels of the outermost sample.
        fractions: (S,) each sample's fraction of ``outer``, outermost first.

    Returns:
        (hd, N): the last hidden state, rows like ``fx_init``'s (``view(hd, B, H, W)`` gives its planes).
    """
    b, _, h, w = norm_depth.shape
    return kernels.gds_gru(
        fx_init.contiguous(),
        fx_gates.contiguous(),
        w_init_d.reshape(-1).contiguous(),
        w_gate_d.reshape(-1).contiguous(),
        w_h_zr.contiguous(),
        w_h_c.contiguous(),
        norm_depth.reshape(b, h, w).contiguous(),
        outer.contiguous(),
        fractions.float().contiguous(),
        2.0 / max(w - 1, 1),
        2.0 / max(h - 1, 1),
    )


def gds_head_layers(head: torch.nn.Module, hidden: int) -> tuple[torch.nn.Conv2d, torch.nn.Conv2d, torch.nn.Conv2d] | None:
    """The three convs of a GDS depth head that ``gds_head`` computes (3x3 ``hidden`` -> 8 with
    padding 1, ReLU, 1x1 8 -> 8, ReLU, 1x1 8 -> 2, all with bias), else None."""
    layers = list(head) if isinstance(head, torch.nn.Sequential) else []
    kinds = (torch.nn.Conv2d, torch.nn.ReLU) * 2 + (torch.nn.Conv2d,)
    if len(layers) != len(kinds) or not all(isinstance(m, k) for m, k in zip(layers, kinds)):
        return None
    c1, c2, c3 = layers[0], layers[2], layers[4]
    shapes = ((c1.in_channels, c1.out_channels, c1.kernel_size), (c2.in_channels, c2.out_channels, c2.kernel_size),
              (c3.in_channels, c3.out_channels, c3.kernel_size))
    if shapes != ((hidden, 8, (3, 3)), (8, 8, (1, 1)), (8, 2, (1, 1))) or hidden not in GDS_HEAD_HIDDEN:
        return None
    if c1.padding != (1, 1) or c1.stride != (1, 1) or c1.dilation != (1, 1) or c1.groups != 1:
        return None
    if any(c.bias is None for c in (c1, c2, c3)):
        return None
    return c1, c2, c3


def gds_head_weights(layers: tuple[torch.nn.Conv2d, torch.nn.Conv2d, torch.nn.Conv2d]) -> tuple[torch.Tensor, ...]:
    """The head's weights in ``gds_head``'s layout, prepared once per forward for every direction.

    Args:
        layers: from ``gds_head_layers``.

    Returns:
        (w1 (3, 3, hd, 8) as (ky, kx, c, o), b1 (8), w2 (8, 8), b2 (8), w3 (2, 8), b3 (2)), contiguous float32.
    """
    c1, c2, c3 = layers
    return (
        c1.weight.permute(2, 3, 1, 0).float().contiguous(),
        c1.bias.float().contiguous(),
        c2.weight[:, :, 0, 0].float().contiguous(),
        c2.bias.float().contiguous(),
        c3.weight[:, :, 0, 0].float().contiguous(),
        c3.bias.float().contiguous(),
    )


def fused_gds_head(kernels: CpuKernels, planes: torch.Tensor, weights: tuple[torch.Tensor, ...]) -> torch.Tensor:
    """The GDS depth head on the GRU's hidden planes, one pass.

    Args:
        planes: (hd, B, H, W) hidden state (``fused_gru``'s rows viewed so).
        weights: from ``gds_head_weights``.

    Returns:
        (B, 2, H, W) contiguous, ``head(planes.transpose(0, 1))``.
    """
    return kernels.gds_head(planes.float().contiguous(), *weights)


def one_channel_conv_applies(x: torch.Tensor, layer: torch.nn.Module) -> bool:
    """Whether ``one_channel_conv`` computes ``layer(x)``: a 3x3(x3) conv to one channel, stride 1,
    padding 1, on a channels-last float32 input with 8 or 16 channels."""
    if not isinstance(layer, (torch.nn.Conv2d, torch.nn.Conv3d)) or layer.out_channels != 1 or layer.groups != 1:
        return False
    dims = x.dim() - 2
    layout = torch.channels_last if dims == 2 else torch.channels_last_3d
    return (
        x.dtype == torch.float32
        and x.shape[1] in ONE_CHANNEL_CONV_INPUTS
        and x.is_contiguous(memory_format=layout)
        and all(k == 3 for k in layer.kernel_size)
        and all(s == 1 for s in layer.stride)
        and all(p == 1 for p in layer.padding)
        and all(d == 1 for d in layer.dilation)
    )


def one_channel_conv(kernels: CpuKernels, x: torch.Tensor, layer: torch.nn.Conv2d | torch.nn.Conv3d) -> torch.Tensor:
    """``layer(x).squeeze(1)`` for a layer and input that ``one_channel_conv_applies`` accepts.

    Args:
        x: (B, C, H, W) channels-last or (B, C, D, H, W) channels-last-3d.

    Returns:
        (B, H, W) or (B, D, H, W), contiguous.
    """
    weight = layer.weight[0]  # (C, [KD,] 3, 3)
    if x.dim() == 4:
        rows = x.permute(0, 2, 3, 1).unsqueeze(1)  # (B, 1, H, W, C), a view
        taps = weight.permute(1, 2, 0).unsqueeze(0)  # (1, 3, 3, C)
    else:
        rows = x.permute(0, 2, 3, 4, 1)
        taps = weight.permute(1, 2, 3, 0)  # (3, 3, 3, C)
    out = kernels.one_channel_conv(rows.contiguous(), taps.float().contiguous(), layer.bias)
    return out[:, 0] if x.dim() == 4 else out


def one_output_conv(kernels: CpuKernels | None, x: torch.Tensor, layer: torch.nn.Conv2d | torch.nn.Conv3d) -> torch.Tensor:
    """``layer(x)`` for a one-output-channel conv at inference: the ``one_channel_conv`` kernel
    where it applies (loaded, autograd off, a shape it accepts), else oneDNN (CPU fp32 eval), else
    the layer itself.

    Args:
        x: (B, C, H, W) or (B, C, D, H, W).

    Returns:
        (B, 1, H, W) or (B, 1, D, H, W).
    """
    if kernels is not None and not torch.is_grad_enabled() and one_channel_conv_applies(x, layer):
        return one_channel_conv(kernels, x, layer).unsqueeze(1)
    if onednn_fused.applies(x, layer):
        return onednn_fused.conv(x, layer, relu=False)
    return layer(x)

def planar_conv_applies(x: torch.Tensor, layer: torch.nn.Module) -> bool:
    """Whether ``planar_conv`` computes ``layer(x)``: a 3x3(x3) conv, stride 1, padding 1, with
    (input, output) channels it is compiled for, on a float32 CPU input."""
    if not isinstance(layer, (torch.nn.Conv2d, torch.nn.Conv3d)) or layer.groups != 1:
        return False
    return (
        x.dtype == torch.float32
        and x.device.type == "cpu"
        and x.dim() == layer.weight.dim()
        and x.shape[1] == layer.in_channels
        and (layer.in_channels, layer.out_channels) in PLANAR_CONV_CHANNELS
        and all(k == 3 for k in layer.kernel_size)
        and all(s == 1 for s in layer.stride)
        and all(p == 1 for p in layer.padding)
        and all(d == 1 for d in layer.dilation)
    )


def planar_conv(
    kernels: CpuKernels,
    x: torch.Tensor,
    weight: torch.Tensor,
    bias: torch.Tensor | None,
    relu: bool,
    channels_last: bool,
    residual: torch.Tensor | None = None,
) -> torch.Tensor:
    """``relu(conv(x, weight, bias, padding=1) + residual)`` (ReLU with ``relu``, residual if given)
    for a 3x3(x3) weight with channels ``planar_conv_applies`` accepts.

    Args:
        x: (B, C_in, H, W) or (B, C_in, D, H, W), read as planes (made contiguous).
        weight: (C_out, C_in, [3,] 3, 3).
        residual: (B, C_out, [D,] H, W), any layout (read channels-last).
        channels_last: the output's layout (else contiguous planes).

    Returns:
        (B, C_out, [D,] H, W).
    """
    planes = x if x.dim() == 5 else x.unsqueeze(2)  # (B, C_in, D, H, W)
    w = weight if weight.dim() == 5 else weight.unsqueeze(2)  # (C_out, C_in, KD, 3, 3)
    res = None
    if residual is not None:
        res5 = residual if residual.dim() == 5 else residual.unsqueeze(2)
        res = res5.permute(0, 2, 3, 4, 1).float().contiguous()  # (B, D, H, W, C_out)
    out = kernels.planar_conv(
        planes.float().contiguous(), w.permute(2, 3, 4, 1, 0).float().contiguous(), bias, res, relu, channels_last
    )
    if channels_last:
        out = out.permute(0, 4, 1, 2, 3)  # (B, C_out, D, H, W) over (B, D, H, W, C_out) memory
    return out[:, :, 0] if x.dim() == 4 else out


def planar_block_applies(kernels: CpuKernels | None, x: torch.Tensor, block: torch.nn.Sequential) -> bool:
    """Whether ``planar_conv`` may run a Conv-BN-ReLU block (``ConvBnReLU`` / ``ConvBnReLU3d``) on
    ``x``: kernels loaded, autograd off, the BatchNorm folded (an Identity) and a conv the kernel
    accepts."""
    return (
        kernels is not None
        and not torch.is_grad_enabled()
        and isinstance(block[1], torch.nn.Identity)
        and planar_conv_applies(x, block[0])
    )


def one_input_block(kernels: CpuKernels | None, x: torch.Tensor, block: torch.nn.Sequential) -> torch.Tensor:
    """A Conv-BN-ReLU block (``ConvBnReLU`` / ``ConvBnReLU3d``) on a one-channel input, the output
    channels-last on the CPU: the ``planar_conv`` kernel where it applies
    (``planar_block_applies``), else the block itself (oneDNN's fused call when folded).

    Args:
        x: (B, 1, H, W) or (B, 1, D, H, W).

    Returns:
        (B, C_out, H, W) or (B, C_out, D, H, W); channels-last (-3d) on the CPU, else contiguous.
    """
    conv = block[0]
    if planar_block_applies(kernels, x, block):
        return planar_conv(kernels, x, conv.weight, conv.bias, relu=True, channels_last=True)
    if isinstance(block[1], torch.nn.Identity) and onednn_fused.applies(x, block):
        y = onednn_fused.conv(x, conv, relu=True)
    else:
        y = block(x)
    if y.device.type != "cpu":
        return y.contiguous()
    return y.contiguous(memory_format=torch.channels_last if y.dim() == 4 else torch.channels_last_3d)


def view_weight_layers(net: torch.nn.Module) -> tuple[torch.nn.Conv2d, torch.nn.Conv2d, torch.nn.Conv2d] | None:
    """The three 1x1 convs of a BatchNorm-folded ``ViewWeightNet`` (conv, Identity, ReLU, conv,
    Identity, ReLU, conv), or None when its layers are not that (not folded, other shapes)."""
    layers = list(getattr(net, "net", []))
    kinds = (torch.nn.Conv2d, torch.nn.Identity, torch.nn.ReLU) * 2 + (torch.nn.Conv2d,)
    if len(layers) != len(kinds) or not all(isinstance(m, k) for m, k in zip(layers, kinds)):
        return None
    convs = (layers[0], layers[3], layers[6])
    if any(c.bias is None or c.kernel_size != (1, 1) for c in convs) or convs[2].out_channels != 1:
        return None
    if convs[0].in_channels > VIEW_WEIGHT_MAX_GROUPS or max(convs[0].out_channels, convs[1].out_channels) > VIEW_WEIGHT_MAX_HIDDEN:
        return None
    return convs


def fused_view_weights(
    kernels: CpuKernels,
    correlation: torch.Tensor,
    convs: tuple[torch.nn.Conv2d, torch.nn.Conv2d, torch.nn.Conv2d],
    want_mean: bool,
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """``ViewWeightNet(correlation)`` and ``correlation.mean(dim=1, keepdim=True)`` in one pass.

    Args:
        correlation: (B, G, D, H, W) one source's group correlation.
        convs: from ``view_weight_layers``.
        want_mean: also return the group mean.

    Returns:
        weight (B, 1, H, W) in (0, 1); mean (B, 1, D, H, W) or None.
    """
    b, g, d, h, w = correlation.shape
    c1, c2, c3 = convs
    weight, mean = kernels.view_weights(
        correlation.float().reshape(b, g, d, h * w).contiguous(),
        c1.weight[:, :, 0, 0].contiguous(),
        c1.bias.contiguous(),
        c2.weight[:, :, 0, 0].contiguous(),
        c2.bias.contiguous(),
        c3.weight.reshape(-1).contiguous(),
        float(c3.bias),
        want_mean,
    )
    return weight.view(b, 1, h, w), (mean.view(b, 1, d, h, w) if want_mean else None)
