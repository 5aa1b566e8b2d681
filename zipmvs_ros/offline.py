"""Offline reconstruction: view selection, one depth map per reference view, fusion, files.

The same per-view pipeline as the node (:class:`zipmvs_ros.core.pipeline.DepthEstimator`) and
the same fusion (:func:`zipmvs_ros.core.fusion.fuse_depth_maps`), run over a recorded set of
posed frames:

1. rank the sources of every frame: the input's own pair list (MVSNet ``pair.txt``) or
   :func:`zipmvs_ros.core.keyframes.pair_scores` at the geometric mean of the depth range;
2. for each reference view, estimate depth from its best ``num_views - 1`` sources (any input
   frame may be a source), and bring depth and confidence to the input image's resolution
   (nearest, so no value mixes across depth edges);
3. fuse the reference depth maps, each checked against its best ``fusion_sources`` other
   reference views; optional voxel downsampling;
4. write the results into an output directory (:class:`ResultDir`): files are staged in a
   hidden directory and moved into place only when everything succeeded, ``summary.json`` last,
   so a directory with a ``summary.json`` always holds a complete result.

Peak memory: on CUDA every view is measured (cheap); on the CPU the measurement runs the torch
profiler, which about doubles a forward, so by default only the first view of each (inference
size, view count) configuration is measured and the others report that value (the allocation
pattern of a forward depends only on those shapes). ``mean_runtime_s`` in the summary excludes
measured views where unmeasured ones exist, so it is the plain network time.

No rclpy or message packages here; the rosbag2 result file is written by
:mod:`zipmvs_ros.data.result_bag`.
"""
from __future__ import annotations

import json
import logging
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Protocol, Sequence

import cv2
import numpy as np

from zipmvs_ros.core.camera import backproject
from zipmvs_ros.errors import ConfigError, InputError
from zipmvs_ros.core.frame import Frame
from zipmvs_ros.core.fusion import DepthView, FusionConfig, FusionResult, fuse_depth_maps, voxel_downsample
from zipmvs_ros.core.keyframes import pair_scores
from zipmvs_ros.core.pipeline import DepthResult
from zipmvs_ros.core.preview import compose_preview, save_png, trusted_depth
from zipmvs_ros.core.range_from_features import FeatureRangeConfig, estimate_frame_ranges
from zipmvs_ros.data.ply import write_ply

LOG = logging.getLogger(__name__)

#: Names this tool owns inside an output directory (nothing else there is touched).
OUTPUT_ENTRIES: tuple[str, ...] = ("depth", "confidence", "mask", "preview", "fused.ply", "result.mcap",
                                   "summary.json")
SUMMARY = "summary.json"
MEMORY_MODES: tuple[str, ...] = ("auto", "all", "first", "off")


class Estimator(Protocol):
    """What the offline pipeline needs of a depth estimator (``DepthEstimator`` fits)."""

    measure_memory: bool

    def plan(self, image_hw: tuple[int, int], n_views: int) -> tuple[int, int]:
        """Inference size for ``n_views`` images of ``image_hw``."""

    def estimate(self, ref: Frame, sources: Sequence[Frame], depth_min: float, depth_max: float) -> DepthResult:
        """Depth of ``ref`` from ``sources``."""


@dataclass(frozen=True)
class OfflineConfig:
    """Settings of one reconstruction.

    Attributes:
        num_views: images per depth map, reference included (>= 2; the paper uses 5).
        references: output ids of the reference views; None = every frame.
        fusion: fusion thresholds (confidence, reprojection, relative depth, k).
        fusion_sources: other reference views each view is checked against in fusion (>= 1).
        voxel: voxel edge for downsampling the fused cloud (scene units); None = no downsampling.
        memory: peak-memory measurement, one of :data:`MEMORY_MODES` (see the module docstring).
        normals: estimate per-point normals from the fused depth maps (dropped by ``voxel``).
        min_intensity: pixels whose 3x3 neighbourhood has no channel value above this (0-255)
            are not fused (e.g. black sky: no texture, so no depth to trust); 0 turns it off.
            The saved depth and confidence are not changed.
    """

    num_views: int = 5
    references: tuple[str, ...] | None = None
    fusion: FusionConfig = field(default_factory=FusionConfig)
    fusion_sources: int = 10
    voxel: float | None = None
    memory: str = "auto"
    normals: bool = True
    min_intensity: int = 0

    def __post_init__(self) -> None:
        if isinstance(self.num_views, bool) or not isinstance(self.num_views, int) or self.num_views < 2:
            raise ConfigError(f"num_views must be an integer >= 2 (reference + sources), got {self.num_views!r}")
        if self.fusion_sources < 1:
            raise ConfigError(f"fusion_sources must be >= 1, got {self.fusion_sources}")
        if self.voxel is not None and not (np.isfinite(self.voxel) and self.voxel > 0):
            raise ConfigError(f"voxel must be a positive size in scene units, got {self.voxel}")
        if self.memory not in MEMORY_MODES:
            raise ConfigError(f"memory must be one of {MEMORY_MODES}, got {self.memory!r}")
        if isinstance(self.min_intensity, bool) or not 0 <= int(self.min_intensity) <= 254:
            raise ConfigError(f"min_intensity must be an integer in [0, 254], got {self.min_intensity!r}")
        if self.references is not None and len(self.references) == 0:
            raise ConfigError("references is empty; give at least one view id or None for all")


@dataclass
class ViewEstimate:
    """The network's output for one reference view, at the input image's resolution.

    Attributes:
        index: frame index of the reference.
        name: its output id.
        sources: frame indices of the sources used, best first.
        depth: (H, W) float32 z-depth, NaN only where the network has no estimate.
        confidence: (H, W) float32 in [0, 1].
        K: (3, 3) intrinsics at (H, W) (the frame's own K).
        inference_hw: (h, w) the network ran at.
        runtime_s: network wall time of this view.
        peak_mb: peak torch allocation of the forward (None when not measured).
        peak_measured: True when this view's forward was measured (else copied, see module doc).
    """

    index: int
    name: str
    sources: list[int]
    depth: np.ndarray
    confidence: np.ndarray
    K: np.ndarray
    inference_hw: tuple[int, int]
    runtime_s: float
    peak_mb: float | None
    peak_measured: bool


@dataclass
class Reconstruction:
    """Everything one run produced.

    Attributes:
        views: the reference views, in input order.
        fusion: per-view masks / fused depths / kept counts (indices follow ``views``).
        fusion_sources: per view, the indices into ``views`` it was checked against.
        xyz: (M, 3) float32 world points of the (optionally downsampled) fused cloud.
        rgb: (M, 3) uint8 colours.
        normals: (M, 3) float32 unit normals, or None (no normals requested or voxel downsampling).
        fused_points: number of fused points before voxel downsampling.
    """

    views: list[ViewEstimate]
    fusion: FusionResult
    fusion_sources: list[list[int]]
    xyz: np.ndarray
    rgb: np.ndarray
    normals: np.ndarray | None
    fused_points: int


# --------------------------------------------------------------------------------------------
# view selection
# --------------------------------------------------------------------------------------------


def rank_sources(frames: Sequence[Frame], depth_ranges: Sequence[tuple[float, float]],
                 pairs: Sequence[Sequence[tuple[int, float]]] | None = None) -> list[list[int]]:
    """Candidate sources of every frame, best first.

    Args:
        frames: the N input frames.
        depth_ranges: (d_min, d_max) per frame.
        pairs: the input's own ranking (index, score) per frame; None computes MVSNet-style
            scores with :func:`pair_scores` at each frame's sqrt(d_min * d_max).

    Returns:
        N lists of frame indices (no self, no duplicates). A frame that no other frame scores
        above zero gets its neighbours in input order (nearest first), with a warning.
    """
    n = len(frames)
    if n < 2:
        raise InputError(f"need at least 2 frames for multi-view stereo, got {n}")
    if len(depth_ranges) != n:
        raise InputError(f"got {len(depth_ranges)} depth ranges for {n} frames")
    if pairs is None:
        depths = [float(np.sqrt(lo * hi)) for lo, hi in depth_ranges]
        scored = pair_scores(frames, depths, n_src=None)
        ranked = [[j for j, _ in s] for s in scored]
    else:
        if len(pairs) != n:
            raise InputError(f"pairs has {len(pairs)} entries for {n} frames")
        ranked = []
        for i, lst in enumerate(pairs):
            seen: list[int] = []
            for j, _ in lst:
                if not 0 <= int(j) < n:
                    raise InputError(f"pair list of frame {i} names frame {j}, outside [0, {n})")
                if int(j) != i and int(j) not in seen:
                    seen.append(int(j))
            ranked.append(seen)
    for i, lst in enumerate(ranked):
        if not lst:
            LOG.warning("view %s: no frame scores as a source; using its neighbours in input order",
                        frames[i].name)
            lst.extend(sorted((j for j in range(n) if j != i), key=lambda j: (abs(j - i), j)))
    return ranked


def estimate_depth_ranges(frames: Sequence[Frame], config: FeatureRangeConfig | None = None,
                          neighbours: int = 4) -> list[tuple[float, float]]:
    """Depth range of every frame of a recording that carries none (e.g. a real robot's bag).

    Features of each frame are triangulated against its ``neighbours`` nearest frames on each side
    with the known poses (:func:`zipmvs_ros.core.range_from_features.estimate_frame_ranges`; no
    network). A frame with too few points gets the range spanning all the others.

    Raises:
        InputError: no frame gave enough points (textureless images or no camera motion).
    """
    found = estimate_frame_ranges(frames, config, neighbours)
    good = [r for r in found if r is not None]
    if not good:
        raise InputError("cannot estimate the depth range: no frame has enough features triangulated with "
                         "its neighbours (textureless images or no camera motion); pass --depth-min and "
                         "--depth-max")
    span = (min(r.depth_min for r in good), max(r.depth_max for r in good))
    if len(good) < len(found):
        LOG.warning("%d of %d frames gave too few triangulated features; they use %.4g..%.4g",
                    len(found) - len(good), len(found), *span)
    LOG.info("depth ranges from triangulated features: %.4g..%.4g over %d frames (median %d points)",
             *span, len(found), int(np.median([r.points for r in good])))
    return [(r.depth_min, r.depth_max) if r is not None else span for r in found]


def select_references(frames: Sequence[Frame], references: Sequence[str] | None) -> list[int]:
    """Frame indices of the requested reference ids (all frames when None), in input order."""
    names = [f.name for f in frames]
    if references is None:
        return list(range(len(frames)))
    index = {name: i for i, name in enumerate(names)}
    missing = [r for r in references if r not in index]
    if missing:
        shown = ", ".join(names[:5]) + (", ..." if len(names) > 5 else "")
        raise InputError(f"unknown view id(s) {missing}; the input's ids are {shown} ({len(names)} views)")
    return sorted({index[r] for r in references})


def fusion_source_lists(refs: Sequence[int], ranked: Sequence[Sequence[int]], limit: int) -> list[list[int]]:
    """For each reference (position k in ``refs``) its best ``limit`` other references, as positions."""
    position = {idx: k for k, idx in enumerate(refs)}
    out = []
    for idx in refs:
        lst = [position[j] for j in ranked[idx] if j in position and j != idx]
        out.append(lst[:limit])
    return out


# --------------------------------------------------------------------------------------------
# estimation and fusion
# --------------------------------------------------------------------------------------------


def measure_mode(config: OfflineConfig, estimator: Estimator) -> str:
    if config.memory != "auto":
        return config.memory
    device = getattr(estimator, "device", None)
    return "all" if getattr(device, "type", "cpu") == "cuda" else "first"


def view_sources(frames: Sequence[Frame], idx: int, ranked: Sequence[Sequence[int]], num_views: int) -> list[int]:
    """The frame indices of the best ``num_views - 1`` sources of frame ``idx`` (warns when fewer exist)."""
    sources = list(ranked[idx][: num_views - 1])
    if len(sources) < num_views - 1:
        LOG.warning("view %s: only %d source(s) available of the %d requested", frames[idx].name, len(sources),
                    num_views - 1)
    return sources


def estimate_view(estimator: Estimator, idx: int, ref: Frame, source_frames: Sequence[Frame], sources: Sequence[int],
                  depth_range: tuple[float, float], mode: str,
                  measured: dict[tuple[tuple[int, int], int], float | None]) -> ViewEstimate:
    """Run the network on one reference view (the step :func:`estimate_views` repeats; Ray workers call it too).

    Args:
        estimator: the depth estimator.
        idx: frame index of the reference; ``ref`` its frame.
        source_frames: the source frames, best first; ``sources`` their frame indices.
        depth_range: (d_min, d_max) of the reference.
        mode: peak-memory measurement, "all", "first" or "off" (see the module docstring).
        measured: peak per (inference size, view count) measured so far by this estimator; updated.

    Returns:
        The view at the reference image's resolution: depth and confidence (H, W) float32.
    """
    key = (tuple(estimator.plan(ref.hw, 1 + len(sources))), 1 + len(sources))
    measure = mode == "all" or (mode == "first" and key not in measured)
    estimator.measure_memory = measure
    try:
        res = estimator.estimate(ref, list(source_frames), depth_range[0], depth_range[1])
    finally:
        estimator.measure_memory = False
    if measure:
        measured[key] = res.peak_mb
    peak = res.peak_mb if measure else measured.get(key)
    depth, conf, K = res.resized(ref.hw)
    view = ViewEstimate(index=idx, name=ref.name, sources=list(sources),
                        depth=np.ascontiguousarray(depth, dtype=np.float32),
                        confidence=np.ascontiguousarray(conf, dtype=np.float32), K=K,
                        inference_hw=(int(res.hw[0]), int(res.hw[1])), runtime_s=float(res.runtime_s),
                        peak_mb=None if peak is None else float(peak), peak_measured=measure)
    LOG.debug("view %s: %d sources, %dx%d, %.2f s", ref.name, len(sources), *view.inference_hw, view.runtime_s)
    return view


def estimate_views(estimator: Estimator, frames: Sequence[Frame], depth_ranges: Sequence[tuple[float, float]],
                   refs: Sequence[int], ranked: Sequence[Sequence[int]], config: OfflineConfig,
                   on_view: Callable[[ViewEstimate], None] | None = None) -> list[ViewEstimate]:
    """Run the network on every reference view.

    Args:
        estimator: the depth estimator.
        frames, depth_ranges: the input.
        refs: reference frame indices.
        ranked: per frame, candidate sources best first (:func:`rank_sources`).
        config: settings (num_views, memory).
        on_view: called after each view (progress display).

    Returns:
        One :class:`ViewEstimate` per reference, in ``refs`` order.
    """
    mode = measure_mode(config, estimator)
    measured: dict[tuple[tuple[int, int], int], float | None] = {}
    out: list[ViewEstimate] = []
    for idx in refs:
        sources = view_sources(frames, idx, ranked, config.num_views)
        view = estimate_view(estimator, idx, frames[idx], [frames[j] for j in sources], sources, depth_ranges[idx],
                             mode, measured)
        out.append(view)
        if on_view is not None:
            on_view(view)
    estimator.measure_memory = False
    return out


def _difference(pts: np.ndarray, axis: int) -> np.ndarray:
    """(H, W, 3) differences along ``axis`` (1 = columns, 0 = rows): central where both
    neighbours are finite, else forward, else backward (NaN when none is)."""
    fwd = np.full_like(pts, np.nan)
    bwd = np.full_like(pts, np.nan)
    n = pts.shape[axis]
    head = [slice(None)] * 3
    tail = [slice(None)] * 3
    head[axis], tail[axis] = slice(0, n - 1), slice(1, n)
    step = pts[tuple(tail)] - pts[tuple(head)]
    fwd[tuple(head)] = step
    bwd[tuple(tail)] = step
    central = 0.5 * (fwd + bwd)
    out = np.where(np.isfinite(central), central, fwd)
    return np.where(np.isfinite(out), out, bwd)


def depth_normals(depth_hw: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Unit surface normals of a depth map in its camera frame, facing the camera.

    Args:
        depth_hw: (H, W) z-depth, NaN invalid.
        K: (3, 3) intrinsics.

    Returns:
        (H, W, 3) float32 normals from differences of the back-projected points (central, or
        one-sided at image borders and next to holes); where both neighbours along an axis are
        missing, the unit vector from the point towards the camera.
    """
    pts = backproject(np.asarray(depth_hw, dtype=np.float64), K)
    du = _difference(pts, axis=1)
    dv = _difference(pts, axis=0)
    n = np.cross(du, dv)
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    facing = -pts / np.maximum(np.linalg.norm(pts, axis=-1, keepdims=True), 1e-12)
    ok = np.isfinite(norm) & (norm > 1e-12)
    n = np.where(ok, n / np.where(ok, norm, 1.0), facing)
    flip = np.sum(n * pts, axis=-1, keepdims=True) > 0
    return np.where(flip, -n, n).astype(np.float32)


def bright_mask(image: np.ndarray, min_intensity: int, radius: int = 1) -> np.ndarray:
    """(H, W) bool: some channel of some pixel within ``radius`` (square) exceeds ``min_intensity``.

    Args:
        image: (H, W, 3) uint8 RGB.
        min_intensity: threshold in [0, 255).
        radius: half-size of the neighbourhood, so dark pixels at an object's rim stay.
    """
    bright = (np.asarray(image).max(axis=2) > min_intensity).astype(np.uint8)
    kernel = np.ones((2 * radius + 1, 2 * radius + 1), np.uint8)
    return cv2.dilate(bright, kernel).astype(bool)


def fusion_confidence(frame: Frame, view: ViewEstimate, config: OfflineConfig) -> np.ndarray:
    """(H, W) float32: the view's confidence as fusion sees it, 0 where ``config.min_intensity``
    finds the image dark (:func:`bright_mask`)."""
    if config.min_intensity <= 0:
        return view.confidence
    return np.where(bright_mask(frame.image, config.min_intensity), view.confidence, 0.0).astype(np.float32)


def empty_cloud_reason(rec: Reconstruction, config: OfflineConfig) -> str:
    """Why fusion kept no point: too few reconstructed neighbours per view, or every pixel failed the checks."""
    need = config.fusion.min_consistent
    short = sum(len(s) < need for s in rec.fusion_sources)
    if short == len(rec.views):
        most = max((len(s) for s in rec.fusion_sources), default=0)
        return (f"every view has fewer reconstructed neighbours ({most} at most among the {len(rec.views)} "
                f"views estimated) than --min-consistent={need}: add reference views (--views) or lower "
                "--min-consistent")
    return (f"no pixel of the {len(rec.views) - short} views with {need}+ neighbours passed confidence > "
            f"{config.fusion.conf_threshold:g} and the consistency checks (--geo-pixel, --geo-depth) with "
            f"{need} of them")


def fuse_views(frames: Sequence[Frame], views: Sequence[ViewEstimate], ranked: Sequence[Sequence[int]],
               config: OfflineConfig) -> Reconstruction:
    """Fuse the estimated depth maps with :func:`fuse_depth_maps` (+ normals, voxel downsampling)."""
    if not views:
        raise InputError("nothing to fuse: no reference view was estimated")
    refs = [v.index for v in views]
    src_lists = fusion_source_lists(refs, ranked, config.fusion_sources)
    short = [v.name for v, s in zip(views, src_lists) if len(s) < config.fusion.min_consistent]
    if short:
        LOG.warning("%d view(s) have fewer fusion sources than min_consistent=%d and keep no points "
                    "(e.g. %s); add reference views or lower --min-consistent", len(short),
                    config.fusion.min_consistent, short[0])
    depth_views = []
    for v in views:
        conf = fusion_confidence(frames[v.index], v, config)
        depth_views.append(DepthView(depth=v.depth, confidence=conf, K=v.K,
                                     world_T_cam=frames[v.index].world_T_cam, image=frames[v.index].image))
    fused = fuse_depth_maps(depth_views, src_lists, config.fusion)
    normals = None
    if config.normals and config.voxel is None:
        parts = []
        for v, mask in zip(views, fused.masks):
            n_cam = depth_normals(v.depth, v.K)[mask]  # the network's depth: defined beyond the mask rim
            parts.append(n_cam @ frames[v.index].world_T_cam[:3, :3].T)
        normals = np.concatenate(parts, axis=0).astype(np.float32) if parts else np.zeros((0, 3), np.float32)
    xyz, rgb = fused.xyz, fused.rgb
    if config.voxel is not None:
        xyz, rgb = voxel_downsample(xyz, rgb, config.voxel)
        LOG.info("voxel %.4g: %d -> %d points", config.voxel, fused.xyz.shape[0], xyz.shape[0])
    return Reconstruction(views=list(views), fusion=fused, fusion_sources=src_lists, xyz=xyz, rgb=rgb,
                          normals=normals, fused_points=int(fused.xyz.shape[0]))


def reconstruct(estimator: Estimator, frames: Sequence[Frame], depth_ranges: Sequence[tuple[float, float]],
                pairs: Sequence[Sequence[tuple[int, float]]] | None = None, config: OfflineConfig | None = None,
                on_view: Callable[[ViewEstimate], None] | None = None) -> Reconstruction:
    """View selection, per-view depth and fusion of a recorded set of frames (no files written)."""
    cfg = OfflineConfig() if config is None else config
    ranked = rank_sources(frames, depth_ranges, pairs)
    refs = select_references(frames, cfg.references)
    views = estimate_views(estimator, frames, depth_ranges, refs, ranked, cfg, on_view)
    return fuse_views(frames, views, ranked, cfg)


# --------------------------------------------------------------------------------------------
# output directory
# --------------------------------------------------------------------------------------------


class ResultDir:
    """An output directory that only ever shows complete results.

    Files go to a hidden staging directory inside ``root``; :meth:`commit` moves them into
    ``root`` (replacing this tool's entries of an earlier run when ``overwrite``), the summary
    last. :meth:`discard` removes the staging directory. Use as a context manager: an exception
    discards, a normal exit without :meth:`commit` discards too.
    """

    def __init__(self, root: str | Path, overwrite: bool = False) -> None:
        self.root = Path(root)
        if self.root.exists() and not self.root.is_dir():
            raise InputError(f"output {self.root} exists and is not a directory")
        if (self.root / SUMMARY).exists() and not overwrite:
            raise InputError(f"{self.root} already holds a reconstruction ({SUMMARY}); pass --overwrite "
                             "or choose another --out")
        self.overwrite = overwrite
        self.staging: Path | None = None
        self.committed = False

    def __enter__(self) -> "ResultDir":
        self.open()
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        if not self.committed:
            self.discard()

    def open(self) -> Path:
        """Create ``root`` and the staging directory; return the staging path."""
        try:
            self.root.mkdir(parents=True, exist_ok=True)
            self.staging = Path(tempfile.mkdtemp(prefix=".zipmvs-partial-", dir=self.root))
        except OSError as err:
            raise InputError(f"cannot create output directory {self.root}: {err}") from err
        for sub in ("depth", "confidence", "mask", "preview"):
            (self.staging / sub).mkdir()
        return self.staging

    def path(self, relative: str) -> Path:
        """Staging path of an output entry (e.g. ``"depth/00000000.npy"``)."""
        if self.staging is None:
            raise InputError("ResultDir is not open")
        return self.staging / relative

    def commit(self) -> None:
        """Move the staged entries into ``root``; ``summary.json`` (if staged) goes last."""
        if self.staging is None:
            raise InputError("ResultDir is not open")
        old_summary = self.root / SUMMARY
        if old_summary.exists():
            old_summary.unlink()  # an earlier result stops being one before any entry changes
        staged = [e for e in OUTPUT_ENTRIES if (self.staging / e).exists()]
        for entry in sorted(staged, key=lambda e: e == SUMMARY):
            target = self.root / entry
            if target.is_dir() and not target.is_symlink():
                shutil.rmtree(target)
            elif target.exists() or target.is_symlink():
                target.unlink()
            os.replace(self.staging / entry, target)
        for entry in OUTPUT_ENTRIES:  # entries of an earlier run this run did not produce
            target = self.root / entry
            if self.overwrite and entry not in staged and target.exists():
                shutil.rmtree(target) if target.is_dir() else target.unlink()
        shutil.rmtree(self.staging, ignore_errors=True)
        self.staging = None
        self.committed = True

    def discard(self) -> None:
        """Remove the staging directory (and ``root`` when it is left empty)."""
        if self.staging is not None:
            shutil.rmtree(self.staging, ignore_errors=True)
            self.staging = None
            try:
                self.root.rmdir()
            except OSError:
                pass


def _save_npy(path: Path, array: np.ndarray) -> None:
    with open(path, "wb") as fh:
        np.save(fh, np.ascontiguousarray(array, dtype=np.float32), allow_pickle=False)


def write_view_files(out: ResultDir, frames: Sequence[Frame], rec: Reconstruction,
                     config: OfflineConfig | None = None) -> None:
    """depth/, confidence/ (.npy float32), mask/ (.png 0/255) and preview/ (.png) of every view.

    The preview's depth panel shows in colour only the pixels with a trustworthy depth: confidence
    above the fusion threshold, not dark (``min_intensity``) and textured
    (:func:`zipmvs_ros.core.preview.trusted_depth`); the others are neutral grey."""
    cfg = OfflineConfig() if config is None else config
    for k, view in enumerate(rec.views):
        frame = frames[view.index]
        _save_npy(out.path(f"depth/{view.name}.npy"), view.depth)
        _save_npy(out.path(f"confidence/{view.name}.npy"), view.confidence)
        mask = rec.fusion.masks[k].astype(np.uint8) * 255
        if not cv2.imwrite(str(out.path(f"mask/{view.name}.png")), mask):
            raise InputError(f"cannot write the mask of view {view.name}")
        keep = trusted_depth(view.depth, fusion_confidence(frame, view, cfg), cfg.fusion.conf_threshold, frame.image)
        save_png(out.path(f"preview/{view.name}.png"),
                 compose_preview(frame.image, view.depth, view.confidence, keep=keep))


def write_cloud(out: ResultDir, rec: Reconstruction) -> Path:
    """fused.ply: binary little-endian x y z (+ nx ny nz) + red green blue."""
    return write_ply(out.path("fused.ply"), rec.xyz, rec.rgb, rec.normals)


def summary_dict(frames: Sequence[Frame], depth_ranges: Sequence[tuple[float, float]], rec: Reconstruction,
                 config: OfflineConfig, extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """The content of summary.json: per view and global figures plus the settings."""
    per_view = []
    for k, v in enumerate(rec.views):
        per_view.append({
            "id": v.name, "stamp_ns": int(frames[v.index].stamp_ns),
            "sources": [frames[j].name for j in v.sources],
            "fusion_sources": [rec.views[j].name for j in rec.fusion_sources[k]],
            "depth_range": [float(x) for x in depth_ranges[v.index]],
            "image_hw": list(frames[v.index].hw), "inference_hw": list(v.inference_hw),
            "runtime_s": round(v.runtime_s, 4),
            "peak_mb": None if v.peak_mb is None else round(v.peak_mb, 2), "peak_measured": v.peak_measured,
            "valid_depth_fraction": round(float(np.isfinite(v.depth).mean()), 4),
            "kept_points": int(rec.fusion.kept_counts[k]),
        })
    runtimes = np.array([v.runtime_s for v in rec.views])
    plain = np.array([not v.peak_measured for v in rec.views])
    timed = runtimes[plain] if plain.any() else runtimes
    peaks = [v.peak_mb for v in rec.views if v.peak_mb is not None]
    fusion = config.fusion
    summary: dict[str, Any] = {
        "views": per_view,
        "num_views": len(rec.views),
        "total_points": int(rec.xyz.shape[0]),
        "fused_points": rec.fused_points,
        "empty_reason": empty_cloud_reason(rec, config) if rec.xyz.shape[0] == 0 else "",
        "mean_runtime_s": round(float(timed.mean()), 4),
        "mean_runtime_views": int(timed.size),
        "total_runtime_s": round(float(runtimes.sum()), 3),
        "max_peak_mb": round(max(peaks), 2) if peaks else None,
        "settings": {
            "num_views": config.num_views, "fusion_sources": config.fusion_sources, "voxel": config.voxel,
            "memory": config.memory, "normals": rec.normals is not None, "min_intensity": config.min_intensity,
            "conf_threshold": fusion.conf_threshold, "geo_pixel": fusion.geo_pixel,
            "geo_depth": fusion.geo_depth, "min_consistent": fusion.min_consistent,
        },
    }
    if extra:
        summary.update(extra)
    return summary


def write_summary(out: ResultDir, summary: dict[str, Any]) -> Path:
    """summary.json (staged; :meth:`ResultDir.commit` moves it into place last)."""
    path = out.path(SUMMARY)
    try:
        text = json.dumps(summary, indent=1, sort_keys=False, allow_nan=False)
    except (TypeError, ValueError) as err:
        raise InputError(f"summary is not JSON-serialisable: {err}") from err
    path.write_text(text + "\n", encoding="utf-8")
    return path
