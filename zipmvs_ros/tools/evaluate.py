"""zipmvs-eval: depth accuracy of ZipMVS weights on the synthetic held-out split, MVSNet folders,
Middlebury 2014 stereo scenes (two views, left = reference) and 7-Scenes sequences.

Every scene runs through :class:`core.pipeline.DepthEstimator` (the node's pipeline) at --size
(``native``: each scene at its own size; Middlebury and 7-Scenes default to native);
the reference GT depth is brought to that size with nearest-neighbour resizing. Metrics come from
:func:`training.metrics.depth_metrics`: mean absolute error (scene units, metres), abs rel, and
the share of pixels within 1 %, 2 % and 5 % of GT, on all valid GT pixels and on the pixels whose
confidence passes --conf-threshold ("conf_*", with the share kept). A pixel where the network
gives no depth (NaN) counts as an error outside every threshold.

Valid pixels are those with finite positive GT: for the "space" family these are the object
pixels (the black sky has none). ``background_conf_kept`` is the share of the pixels without GT
(sky, or masked-out MVSNet background) that the network still marks confident.

Aggregates ("all", "synthetic", "synthetic/<family>", "mvsnet", "mvsnet/<scene>") are
pixel-weighted: the metrics of the union of the valid pixels of the scenes in the group, so a
scene counts in proportion to its valid pixels (a space scene with a small object counts little).
MAE aggregated over families mixes metre scales (space scenes are tens of metres deep); abs rel
and the within-x% shares are scale free.

Middlebury: every scene under --middlebury (or --middlebury-scenes), depth bracket from the
calibration's disparity range; all GT-valid pixels count, occluded ones included. 7-Scenes:
--sevenscenes-frames references spread over the sequence's held-back last 20 % (the block
zipmvs-train validates on), 5 views by default, sources by baseline and overlap.

Example:
    zipmvs-eval --synthetic-heldout 20 --family all --size 256x320 --json eval.json --pictures eval_pics
    zipmvs-eval --middlebury ../shared/data/middlebury_eval3_q --sevenscenes ../shared/data/sevenscenes_seq
"""
from __future__ import annotations

import argparse
import logging
import math
import statistics
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np

from zipmvs_ros.errors import ConfigError, InputError, ZipMVSError
from zipmvs_ros.core.preview import compose_preview, depth_panel, map_panel, robust_range, save_png
from zipmvs_ros.data import middlebury_stereo
from zipmvs_ros.data.mvsnet_format import load_view, open_scene, resize_nearest
from zipmvs_ros.data.sevenscenes import load_view_set, open_sequence, split_positions
from zipmvs_ros.data.synthetic import FAMILIES, HELDOUT_SEEDS, make_sample
from zipmvs_ros.data.training_set import find_scenes
from zipmvs_ros.data.view_set import ViewSet
from zipmvs_ros.tools.cli_common import fail, parse_size, setup_logging, strict_json
from zipmvs_ros.training.metrics import THRESHOLDS, depth_metrics
from zipmvs_ros.core.heap import retain_freed_memory

LOG = logging.getLogger("zipmvs.eval")
FAMILY_CHOICES: tuple[str, ...] = FAMILIES + ("mixed", "all")
#: abs rel error mapped to the top of the error picture's colour scale
ERROR_PICTURE_MAX: float = 0.10


#: One reference view to evaluate (key e.g. "synthetic/space/1000000", "mvsnet/scan1/00000003",
#: "middlebury/Teddy"; dataset "synthetic", "mvsnet", "middlebury" or "sevenscenes").
EvalCase = ViewSet


@dataclass
class CaseResult:
    """Metrics of one case plus the valid pixels needed for pixel-weighted aggregates.

    Attributes:
        pred, gt, conf: (P,) float32 values at the P valid GT pixels (inference resolution).
        n_background: pixels without GT; n_background_kept: of those, confident ones.
    """

    key: str
    dataset: str
    group: str
    hw: tuple[int, int]
    depth_min: float
    depth_max: float
    metrics: dict[str, float]
    runtime_s: float
    n_background: int
    n_background_kept: int
    pred: np.ndarray = field(repr=False)
    gt: np.ndarray = field(repr=False)
    conf: np.ndarray = field(repr=False)

    def groups(self) -> list[str]:
        """Aggregate groups this case belongs to."""
        return ["all", self.dataset, f"{self.dataset}/{self.group}"]

    def record(self) -> dict[str, Any]:
        """JSON-ready per-scene entry."""
        rec: dict[str, Any] = {
            "key": self.key, "dataset": self.dataset, "group": self.group, "hw": list(self.hw),
            "depth_range": [self.depth_min, self.depth_max], "runtime_s": self.runtime_s, **self.metrics,
        }
        if self.n_background:
            rec["background_conf_kept"] = self.n_background_kept / self.n_background
        return rec


# ------------------------------------------------------------------------------------------------
# cases
# ------------------------------------------------------------------------------------------------

def synthetic_cases(n: int, family: str, hw: tuple[int, int], n_views: int) -> Iterator[EvalCase]:
    """The first ``n`` held-out seeds, rendered at ``hw``.

    Args:
        family: one of FAMILIES, "mixed" (family = FAMILIES[seed % 3]) or "all" (every family
            with the same ``n`` seeds, 3n cases).
    """
    if family not in FAMILY_CHOICES:
        raise ConfigError(f"unknown family {family!r}; use one of {FAMILY_CHOICES}")
    if not 1 <= n <= len(HELDOUT_SEEDS):
        raise ConfigError(f"--synthetic-heldout must be in 1..{len(HELDOUT_SEEDS)}, got {n}")
    families = list(FAMILIES) if family == "all" else [family]
    for fam in families:
        for seed in HELDOUT_SEEDS[:n]:
            try:
                s = make_sample(seed, fam, hw, n_views)
            except ConfigError as exc:
                LOG.warning("skipping held-out seed %d (%s): %s", seed, fam, exc)
                continue
            yield EvalCase(f"synthetic/{s.family}/{seed}", "synthetic", s.family, s.frames, s.depth_min, s.depth_max)


def mvsnet_cases(root: str | Path, n_views: int) -> Iterator[EvalCase]:
    """Every view of the MVSNet scene(s) under ``root`` with GT depth and n_views - 1 sources."""
    root = Path(root)
    if not root.exists():
        raise InputError(f"MVSNet folder {root} does not exist")
    found = 0
    for folder in find_scenes(root):
        scene = open_scene(folder)
        for vid in scene.view_ids:
            sources = [s for s, _ in scene.pairs[vid]][: n_views - 1]
            if scene.depth_path(vid) is None or len(sources) < n_views - 1:
                LOG.debug("skipping %s view %d (no GT depth or fewer than %d sources)", folder, vid, n_views - 1)
                continue
            ref, (d_min, d_max) = load_view(scene, vid, load_depth=True)
            frames = [ref] + [load_view(scene, s, load_depth=False)[0] for s in sources]
            found += 1
            yield EvalCase(f"mvsnet/{folder.name}/{vid:08d}", "mvsnet", folder.name, frames, d_min, d_max)
    if not found:
        raise InputError(f"{root}: no view has GT depth (depth_gt/ or depth/ .pfm|.npy) and {n_views - 1} sources")


def middlebury_cases(root: str | Path, names: Sequence[str] | None = None) -> Iterator[EvalCase]:
    """The Middlebury stereo scenes under ``root`` (all, or ``names``) as two-view cases."""
    yield from middlebury_stereo.load_scenes(root, list(names) if names else None)


def sevenscenes_cases(root: str | Path, count: int, n_views: int) -> Iterator[EvalCase]:
    """``count`` references spread evenly over the held-back block of a 7-Scenes sequence."""
    seq = open_sequence(root)
    _, val = split_positions(len(seq.numbers))
    if not 1 <= count <= len(val):
        raise ConfigError(f"--sevenscenes-frames must be in 1..{len(val)}, got {count}")
    for pos in np.linspace(val[0], val[-1], count).round().astype(int):
        yield load_view_set(seq, int(pos), n_views)


# ------------------------------------------------------------------------------------------------
# metrics
# ------------------------------------------------------------------------------------------------

def score_case(case: EvalCase, depth: np.ndarray, confidence: np.ndarray, runtime_s: float,
               conf_threshold: float) -> tuple[CaseResult, np.ndarray]:
    """Metrics of one prediction.

    Args:
        depth, confidence: (h, w) network outputs at the inference size.

    Returns:
        (result, gt_hw) with gt_hw the (h, w) GT used (NaN invalid).
    """
    ref = case.frames[0]
    if ref.depth_gt is None:
        raise InputError(f"{case.key}: the reference view has no GT depth")
    gt = np.asarray(ref.depth_gt, dtype=np.float32)
    if gt.shape != depth.shape:
        gt = resize_nearest(gt, depth.shape)
    gt = np.where(np.isfinite(gt) & (gt > 0), gt, np.nan).astype(np.float32)
    metrics = depth_metrics(depth, gt, confidence=confidence, conf_threshold=conf_threshold)
    valid = np.isfinite(gt)
    background = ~valid
    result = CaseResult(
        key=case.key, dataset=case.dataset, group=case.group, hw=(int(depth.shape[0]), int(depth.shape[1])),
        depth_min=float(case.depth_min), depth_max=float(case.depth_max), metrics=metrics, runtime_s=float(runtime_s),
        n_background=int(background.sum()), n_background_kept=int((background & (confidence > conf_threshold)).sum()),
        pred=depth[valid].astype(np.float32), gt=gt[valid], conf=confidence[valid].astype(np.float32),
    )
    return result, gt


def aggregate(results: Sequence[CaseResult], conf_threshold: float) -> dict[str, float]:
    """Pixel-weighted metrics of a group: :func:`depth_metrics` on the union of valid pixels."""
    if not results:
        raise InputError("aggregate needs at least one result")
    pred = np.concatenate([r.pred for r in results])
    gt = np.concatenate([r.gt for r in results])
    conf = np.concatenate([r.conf for r in results])
    out: dict[str, float] = {"n_scenes": len(results)}
    out.update(depth_metrics(pred, gt, confidence=conf, conf_threshold=conf_threshold))
    n_bg = sum(r.n_background for r in results)
    if n_bg:
        out["background_conf_kept"] = sum(r.n_background_kept for r in results) / n_bg
    out["runtime_mean_s"] = float(np.mean([r.runtime_s for r in results]))
    return out


def summarize(results: Sequence[CaseResult], conf_threshold: float) -> dict[str, dict[str, float]]:
    """Aggregates per group: "all", then each dataset followed by its groups (sorted)."""
    members: dict[str, list[CaseResult]] = {}
    for r in results:
        for g in r.groups():
            members.setdefault(g, []).append(r)
    datasets = sorted({r.dataset for r in results})
    order = ["all"]
    for ds in datasets:
        order.append(ds)
        order.extend(sorted(g for g in members if g.startswith(f"{ds}/")))
    return {g: aggregate(members[g], conf_threshold) for g in order if g in members}


# ------------------------------------------------------------------------------------------------
# output
# ------------------------------------------------------------------------------------------------

def error_picture(image: np.ndarray, depth: np.ndarray, confidence: np.ndarray, gt: np.ndarray,
                  min_height: int = 240) -> np.ndarray:
    """Two-row picture: [image | predicted depth | confidence] over [GT depth | abs rel error].

    Args:
        image: (H, W, 3) uint8 reference image (any size).
        depth, confidence, gt: (h, w) maps at the inference size (NaN invalid); depth and GT share
            the colour range (2nd-98th percentile of GT).
        min_height: row height at least this (legible colour bars).

    Returns:
        (2 * rows' height, width, 3) uint8 RGB; rows padded with black to one width.
    """
    rng = robust_range(gt if np.isfinite(gt).any() else depth)
    top = compose_preview(image, depth, confidence, depth_range=rng, min_height=min_height)
    height = top.shape[0]
    with np.errstate(invalid="ignore", divide="ignore"):
        rel = np.abs(depth - gt) / gt
    rel = np.where(np.isfinite(gt), np.where(np.isfinite(rel), rel, ERROR_PICTURE_MAX), np.nan)
    gap = np.zeros((height, 4, 3), np.uint8)
    bottom = np.concatenate([
        depth_panel(gt, rng, height=height), gap,
        map_panel(rel, (0.0, ERROR_PICTURE_MAX), label="abs rel error", height=height),
    ], axis=1)
    width = max(top.shape[1], bottom.shape[1])

    def pad(row: np.ndarray) -> np.ndarray:
        return np.pad(row, ((0, 0), (0, width - row.shape[1]), (0, 0)))

    return np.concatenate([pad(top), np.zeros((4, width, 3), np.uint8), pad(bottom)], axis=0)


def _fmt(value: float, pct: bool = False) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    return f"{100.0 * value:.1f}" if pct else f"{value:.4g}"


def format_table(summary: dict[str, dict[str, float]]) -> str:
    """Fixed-width text table of the group aggregates (shares in %)."""
    inl = [f"<{round(t * 100)}%" for t in THRESHOLDS]
    head = ["group", "scenes", "pixels", "MAE", "AbsRel", *inl, "kept%", "cAbsRel", *[f"c{s}" for s in inl], "bg conf%"]
    rows = [head]
    for name, m in summary.items():
        rows.append([
            name, str(m["n_scenes"]), str(m["n_valid"]), _fmt(m["mae"]), _fmt(m["abs_rel"]),
            *[_fmt(m[f"within_{round(t * 100)}pct"], True) for t in THRESHOLDS],
            _fmt(m["conf_kept"], True), _fmt(m["conf_abs_rel"]),
            *[_fmt(m[f"conf_within_{round(t * 100)}pct"], True) for t in THRESHOLDS],
            _fmt(m.get("background_conf_kept", float("nan")), True),
        ])
    widths = [max(len(r[i]) for r in rows) for i in range(len(head))]
    lines = ["  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths))) for r in rows]
    lines.insert(1, "-" * len(lines[0]))
    return "\n".join(lines)


def _picture_name(key: str) -> str:
    return key.replace("/", "_") + ".png"


# ------------------------------------------------------------------------------------------------
# command line
# ------------------------------------------------------------------------------------------------

def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="zipmvs-eval", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--weights", type=Path, default=None, help="checkpoint (default: the shipped weights)")
    p.add_argument("--synthetic-heldout", type=int, default=0, metavar="N",
                   help="evaluate the first N seeds of the synthetic held-out split")
    p.add_argument("--family", default="all", choices=FAMILY_CHOICES,
                   help="synthetic family; 'all' runs the N seeds in every family, 'mixed' picks seed %% 3")
    p.add_argument("--mvsnet", type=Path, action="append", default=[], metavar="DIR",
                   help="MVSNet-layout scene folder (or folder of scenes) with GT depth; repeatable")
    p.add_argument("--middlebury", type=Path, default=None, metavar="DIR",
                   help="Middlebury 2014 stereo folder (MiddEval3 layout: scene folders with calib.txt)")
    p.add_argument("--middlebury-scenes", default="", help="comma-separated scene names (default: all)")
    p.add_argument("--sevenscenes", type=Path, default=None, metavar="DIR", help="7-Scenes sequence folder")
    p.add_argument("--sevenscenes-frames", type=int, default=20,
                   help="7-Scenes references from the held-back block (default 20)")
    p.add_argument("--size", type=_parse_eval_size, default=None,
                   help="inference size HxW or 'native' (default 256x320 for synthetic/MVSNet, native for "
                        "Middlebury/7-Scenes)")
    p.add_argument("--views", type=int, default=5, help="views per depth map: reference + sources (default 5)")
    p.add_argument("--conf-threshold", type=float, default=0.5, help="confidence filter (default 0.5)")
    p.add_argument("--json", type=Path, default=None, metavar="OUT.json", help="write the summary here")
    p.add_argument("--pictures", type=Path, default=None, metavar="DIR", help="write per-scene pictures here")
    p.add_argument("--max-pictures", type=int, default=24, help="at most this many pictures (default 24)")
    p.add_argument("--device", default="cpu", help="torch device, e.g. cpu or cuda:0")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    p.add_argument("-v", "--verbose", action="store_true")
    return p


def _parse_eval_size(text: str) -> tuple[int, int] | str:
    return "native" if text.strip().lower() == "native" else parse_size(text)


def _check_args(p: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    if args.synthetic_heldout <= 0 and not args.mvsnet and args.middlebury is None and args.sevenscenes is None:
        p.error("nothing to evaluate: give --synthetic-heldout N, --mvsnet DIR, --middlebury DIR and/or --sevenscenes DIR")
    if args.size is None:
        args.size = "native" if args.synthetic_heldout <= 0 and not args.mvsnet else (256, 320)
    if args.size == "native" and args.synthetic_heldout > 0:
        p.error("--size native needs a render size for synthetic scenes: give HxW")
    if args.synthetic_heldout < 0:
        p.error("--synthetic-heldout must be >= 0")
    if args.views < 2:
        p.error(f"--views must be >= 2, got {args.views}")
    if not 0.0 <= args.conf_threshold < 1.0:
        p.error(f"--conf-threshold must be in [0, 1), got {args.conf_threshold}")
    if args.max_pictures < 0:
        p.error("--max-pictures must be >= 0")


def _weights_info(path: Path | None) -> dict[str, Any]:
    from zipmvs_ros.model.checkpoint import default_weights_path, read_checkpoint

    resolved = default_weights_path() if path is None else Path(path)
    meta = read_checkpoint(resolved).get("metadata", {})
    return {"path": str(resolved.resolve()), "shipped": path is None, "step": meta.get("step"),
            "metadata": {k: v for k, v in meta.items() if k != "settings"}}


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Evaluate as ``args`` says; returns the JSON summary (pictures written on the way)."""
    import torch

    from zipmvs_ros.core.pipeline import DepthEstimator

    for folder in args.mvsnet:
        if not folder.is_dir():
            raise InputError(f"MVSNet folder {folder} does not exist or is not a folder")
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    weights = _weights_info(args.weights)
    native = args.size == "native"
    estimator = DepthEstimator.from_weights(args.weights, device=args.device, inference_hw=None if native else args.size)
    if args.pictures is not None:
        args.pictures.mkdir(parents=True, exist_ok=True)

    def cases() -> Iterator[EvalCase]:
        if args.synthetic_heldout > 0:
            yield from synthetic_cases(args.synthetic_heldout, args.family, args.size, args.views)
        for folder in args.mvsnet:
            yield from mvsnet_cases(folder, args.views)
        if args.middlebury is not None:
            yield from middlebury_cases(args.middlebury, [n for n in args.middlebury_scenes.split(",") if n])
        if args.sevenscenes is not None:
            yield from sevenscenes_cases(args.sevenscenes, args.sevenscenes_frames, args.views)

    t_start = time.perf_counter()
    results: list[CaseResult] = []
    pictures: list[str] = []
    load_s = 0.0
    t_load = time.perf_counter()
    for case in cases():
        load_s += time.perf_counter() - t_load
        out = estimator.estimate(case.frames[0], case.frames[1:], case.depth_min, case.depth_max)
        result, gt = score_case(case, out.depth, out.confidence, out.runtime_s, args.conf_threshold)
        results.append(result)
        LOG.info("%s: abs_rel %.4f within_2pct %.3f (%.2f s)", case.key, result.metrics["abs_rel"],
                 result.metrics["within_2pct"], out.runtime_s)
        if args.pictures is not None and len(pictures) < args.max_pictures:
            pic = error_picture(case.frames[0].image, out.depth, out.confidence, gt)
            pictures.append(str(save_png(args.pictures / _picture_name(case.key), pic)))
        t_load = time.perf_counter()
    if not results:
        raise InputError("no scene could be evaluated")
    runtimes = [r.runtime_s for r in results]
    settings = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}
    settings["mvsnet"] = [str(p) for p in args.mvsnet]
    settings["size"] = args.size if native else list(args.size)
    for key in ("middlebury", "sevenscenes"):
        settings[key] = None if getattr(args, key) is None else str(getattr(args, key))
    return {
        "settings": settings,
        "weights": weights,
        "device": str(estimator.device),
        "torch": torch.__version__,
        "aggregation": "pixel-weighted: metrics of the union of the valid GT pixels of a group's scenes",
        "aggregate": summarize(results, args.conf_threshold),
        "scenes": [r.record() for r in results],
        "pictures": pictures,
        "timings": {
            "total_s": time.perf_counter() - t_start,
            "data_s": load_s,
            "forward_total_s": float(sum(runtimes)),
            "forward_mean_s": float(np.mean(runtimes)),
            "forward_median_s": float(statistics.median(runtimes)),
            "note": "forward = DepthEstimator.estimate wall time (resize and copies included); the first call warms up",
        },
    }


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    _check_args(parser, args)
    setup_logging(args.verbose)
    retain_freed_memory()  # forwards back to back reuse their freed pages (core/heap.py)
    try:
        summary = run(args)
    except ZipMVSError as exc:
        return fail(str(exc))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(strict_json(summary) + "\n")
        LOG.info("wrote %s", args.json)
    weights = summary["weights"]
    size = "native" if args.size == "native" else f"{args.size[0]}x{args.size[1]}"
    print(f"weights {weights['path']} (step {weights['step']}), size {size}, "
          f"{args.views} views, confidence > {args.conf_threshold:g}; pixel-weighted aggregates")
    print(format_table(summary["aggregate"]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())


__all__ = [
    "EvalCase", "CaseResult", "synthetic_cases", "mvsnet_cases", "middlebury_cases", "sevenscenes_cases", "score_case", "aggregate", "summarize",
    "error_picture", "format_table", "build_parser", "run", "main",
]
