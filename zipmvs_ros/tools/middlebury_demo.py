"""Run ZipMVS on real photographs: the Middlebury temple and dino sparse rings.

For each chosen reference view, the sources are the best views by
:func:`core.keyframes.pair_scores` at the depth of the bounding-box centre (ring neighbours when
too few score), all views upright (see :mod:`data.middlebury`). Writes one preview per reference
into --out: [image | depth | confidence] over [depth where confidence > threshold | points
inside the bounding box], plus ``middlebury_summary.json``.

There is no public ground truth, so the printed numbers are proxies: ``in_bbox`` is the share of
confident pixels whose 3D point lies inside the README bounding box (enlarged by --bbox-margin);
``bright_conf`` / ``dark_conf`` are the shares of bright (object) and dark (background) pixels
the network marks confident; ``bright_depth_p5/p50/p95`` show how much depth relief the object
gets (compare with the bounding-box depth span of the view, ``bbox_depth``).

Example:
    python -m zipmvs_ros.tools.middlebury_demo --data ../shared/data/middlebury_sparse_ring --out docs/img
"""
from __future__ import annotations

import argparse
import logging
from pathlib import Path
from typing import Any

import numpy as np

from zipmvs_ros.core.camera import backproject
from zipmvs_ros.errors import InputError, ZipMVSError
from zipmvs_ros.core.frame import Frame
from zipmvs_ros.core.keyframes import pair_scores
from zipmvs_ros.core.preview import compose_preview, depth_panel, map_panel, save_png
from zipmvs_ros.data.middlebury import MiddleburySet, load_set, project
from zipmvs_ros.tools.cli_common import fail, parse_size, setup_logging, strict_json
from zipmvs_ros.core.heap import retain_freed_memory

LOG = logging.getLogger("zipmvs.middlebury")
SET_FOLDERS: dict[str, str] = {"temple": "templeSparseRing", "dino": "dinoSparseRing"}
#: default reference views per set
DEFAULT_REFS: dict[str, tuple[str, ...]] = {"temple": ("templeSR0003", "templeSR0008"),
                                            "dino": ("dinoSR0004", "dinoSR0012")}
#: pixels whose brightest channel is above this (0-255) count as "bright" (object, roughly)
BRIGHT_LEVEL: int = 40


def choose_sources(mset: MiddleburySet, ref_index: int, n_src: int) -> list[int]:
    """``n_src`` source indices for a reference: pair_scores order, then nearest ring neighbours.

    Views at the reference's own position (e.g. templeSR0011 for templeSR0001) score ~0 and are
    left out.
    """
    if n_src < 1:
        raise InputError(f"need at least one source, got {n_src}")
    if n_src > len(mset.frames) - 1:
        raise InputError(f"asked for {n_src} sources but the set has {len(mset.frames)} views")
    ref = mset.frames[ref_index]
    depth = float(project(ref, mset.bbox_center[None])[1][0])
    scored = pair_scores(mset.frames, depth, n_src=None)[ref_index]
    picked = [j for j, s in scored if s > 1e-3][:n_src]
    if len(picked) < n_src:
        c0 = ref.world_T_cam[:3, 3]
        by_distance = sorted((j for j in range(len(mset.frames)) if j != ref_index and j not in picked),
                             key=lambda j: float(np.linalg.norm(mset.frames[j].world_T_cam[:3, 3] - c0)))
        picked += [j for j in by_distance
                   if np.linalg.norm(mset.frames[j].world_T_cam[:3, 3] - c0) > 1e-3][: n_src - len(picked)]
    if len(picked) < n_src:
        raise InputError(f"{ref.name}: only {len(picked)} usable sources")
    return picked


def inside_box(depth_hw: np.ndarray, K: np.ndarray, world_T_cam: np.ndarray, lo: np.ndarray,
               hi: np.ndarray) -> np.ndarray:
    """(H, W) bool: pixels whose back-projected world point lies in the box [lo, hi] (NaN -> False)."""
    pts = backproject(depth_hw, K).reshape(-1, 3)
    world = pts @ world_T_cam[:3, :3].T + world_T_cam[:3, 3]
    with np.errstate(invalid="ignore"):
        ok = np.all((world >= lo) & (world <= hi), axis=1)
    return ok.reshape(depth_hw.shape)


def view_stats(ref: Frame, depth: np.ndarray, conf: np.ndarray, K: np.ndarray, mset: MiddleburySet,
               conf_threshold: float, margin: float) -> tuple[dict[str, float], np.ndarray]:
    """Proxy accuracy numbers of one depth map (see module doc) and the in-box mask (h, w)."""
    import cv2

    h, w = depth.shape
    small = cv2.resize(ref.image, (w, h), interpolation=cv2.INTER_AREA) if ref.hw != (h, w) else ref.image
    bright = small.max(axis=2) > BRIGHT_LEVEL
    confident = conf > conf_threshold
    in_box = inside_box(depth, K, ref.world_T_cam, mset.bbox_min - margin, mset.bbox_max + margin)
    stats = {
        "confident": float(confident.mean()),
        "in_bbox": float((in_box & confident).sum() / max(int(confident.sum()), 1)),
        "bright_share": float(bright.mean()),
        "bright_conf": float((bright & confident).sum() / max(int(bright.sum()), 1)),
        "dark_conf": float((~bright & confident).sum() / max(int((~bright).sum()), 1)),
        "bright_in_bbox": float((bright & in_box).sum() / max(int(bright.sum()), 1)),
    }
    # spread of the object's depth: a flat map (no geometry recovered) has a narrow one
    d_obj = depth[bright & np.isfinite(depth)]
    for q in (5, 50, 95):
        stats[f"bright_depth_p{q}"] = float(np.percentile(d_obj, q)) if d_obj.size else float("nan")
    return stats, in_box


def preview(ref: Frame, depth: np.ndarray, conf: np.ndarray, in_box: np.ndarray, depth_range: tuple[float, float],
            conf_threshold: float) -> np.ndarray:
    """[image | depth | confidence] over [confident depth | in-box mask] (uint8 RGB)."""
    top = compose_preview(ref.image, depth, conf, depth_range=depth_range)
    height = top.shape[0]
    filtered = np.where(conf > conf_threshold, depth, np.nan)
    box = np.where(conf > conf_threshold, in_box.astype(np.float64), np.nan)
    bottom = np.concatenate([
        depth_panel(filtered, depth_range, height=height), np.zeros((height, 4, 3), np.uint8),
        map_panel(box, (0.0, 1.0), label="in bbox", height=height),
    ], axis=1)
    width = max(top.shape[1], bottom.shape[1])
    rows = [np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0))) for r in (top, bottom)]
    return np.concatenate([rows[0], np.zeros((4, width, 3), np.uint8), rows[1]], axis=0)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="zipmvs-middlebury-demo", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, required=True, help="folder holding templeSparseRing/ and dinoSparseRing/")
    p.add_argument("--out", type=Path, required=True, help="folder for the PNGs and the JSON summary")
    p.add_argument("--sets", nargs="+", default=sorted(SET_FOLDERS), choices=sorted(SET_FOLDERS))
    p.add_argument("--refs", nargs="+", default=None, metavar="NAME",
                   help="reference views by name (e.g. templeSR0003); default: two per set")
    p.add_argument("--weights", type=Path, default=None, help="checkpoint (default: the shipped weights)")
    p.add_argument("--size", type=parse_size, default=(480, 640), help="inference size HxW (default native 480x640)")
    p.add_argument("--views", type=int, default=5, help="reference + sources (default 5)")
    p.add_argument("--conf-threshold", type=float, default=0.5)
    p.add_argument("--bbox-margin", type=float, default=0.005, help="metres added to the bounding box (default 0.005)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    p.add_argument("-v", "--verbose", action="store_true")
    return p


def run(args: argparse.Namespace) -> list[dict[str, Any]]:
    """Process every chosen reference; returns one record per reference."""
    import torch

    from zipmvs_ros.core.pipeline import DepthEstimator

    if args.views < 2:
        raise InputError(f"--views must be >= 2, got {args.views}")
    if not args.out.is_dir():
        args.out.mkdir(parents=True, exist_ok=True)
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    estimator = DepthEstimator.from_weights(args.weights, device=args.device, inference_hw=args.size)
    records: list[dict[str, Any]] = []
    for kind in args.sets:
        root = args.data / SET_FOLDERS[kind]
        if not root.is_dir():
            raise InputError(f"{root} is missing; --data must hold {SET_FOLDERS[kind]}/")
        mset = load_set(root)
        names = [r for r in (args.refs or DEFAULT_REFS[kind]) if r.startswith(kind)]
        for name in names:
            i = mset.index(name)
            src = choose_sources(mset, i, args.views - 1)
            ref = mset.frames[i]
            out = estimator.estimate(ref, [mset.frames[j] for j in src], mset.depth_min, mset.depth_max)
            stats, in_box = view_stats(ref, out.depth, out.confidence, out.K, mset, args.conf_threshold,
                                       args.bbox_margin)
            z = project(ref, mset.bbox_corners())[1]
            pic = preview(ref, out.depth, out.confidence, in_box, (float(z.min()), float(z.max())),
                          args.conf_threshold)
            path = save_png(args.out / f"middlebury_{ref.name}.png", pic)
            rec = {"set": kind, "reference": ref.name, "sources": [mset.frames[j].name for j in src],
                   "flipped": mset.flipped[i], "hw": list(out.hw), "runtime_s": out.runtime_s,
                   "depth_range": [mset.depth_min, mset.depth_max], "bbox_depth": [float(z.min()), float(z.max())],
                   "picture": str(path), **stats}
            records.append(rec)
            print(f"{ref.name}: sources {','.join(rec['sources'])}  {out.runtime_s:.2f} s  "
                  f"confident {100 * stats['confident']:.0f}%  in bbox {100 * stats['in_bbox']:.0f}%  "
                  f"bright conf {100 * stats['bright_conf']:.0f}%  dark conf {100 * stats['dark_conf']:.0f}%  "
                  f"object depth p5/50/95 {stats['bright_depth_p5']:.3f}/{stats['bright_depth_p50']:.3f}/"
                  f"{stats['bright_depth_p95']:.3f} m (bbox {z.min():.3f}-{z.max():.3f})  -> {path}")
    if not records:
        raise InputError(f"no reference view selected; --refs {args.refs} match none of the sets {args.sets}")
    return records


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(args.verbose)
    retain_freed_memory()  # forwards back to back reuse their freed pages (core/heap.py)
    try:
        records = run(args)
    except ZipMVSError as exc:
        return fail(str(exc))
    summary = {"settings": {"size": list(args.size), "views": args.views, "conf_threshold": args.conf_threshold,
                            "weights": str(args.weights) if args.weights else "shipped",
                            "bbox_margin": args.bbox_margin},
               "views": records}
    (args.out / "middlebury_summary.json").write_text(strict_json(summary) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())


__all__ = ["choose_sources", "inside_box", "view_stats", "preview", "build_parser", "run", "main"]
