"""Score the node's depth maps of a 7-Scenes bag against GT and against the offline network.

Used by ``zipmvs-bench-node --gt DIR`` on a bag written by ``zipmvs-make-bag --sevenscenes``:
the bag info names the sequence positions of its frames, in stamp order, so each published
map (keyed by its stamp) finds its 7-Scenes frame. Per map:

* **node**: the map against the frame's GT depth (registered to the colour grid and
  nearest-resized to the map), within 1 / 2 / 5 % and abs rel (:func:`training.metrics.depth_metrics`;
  a pixel without depth counts as an error outside every threshold).
* **offline**: the same network (:class:`core.pipeline.DepthEstimator`, same weights, the map's
  size, same view count) on the same reference with the recorded range (the GT's robust range
  widened by :data:`data.sevenscenes.RANGE_MARGIN`, as ``zipmvs-eval``) and the best sources
  among the bag's frames (``zipmvs-eval``'s choice by baseline and overlap): before and after the
  reference (``sources="both"``, what an offline tool can use) or only before it (``"past"``,
  what a live node can have).
* **meets target**: node within 2 % at least the offline one minus ``TARGET_POINTS`` and node abs
  rel at most ``1 + TARGET_ABS_REL`` times the offline one.
"""
from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from zipmvs_ros.errors import InputError

LOG = logging.getLogger(__name__)

TARGET_POINTS = 0.01  #: node within 2 % may be this much (share) below the offline network's
TARGET_ABS_REL = 0.10  #: node abs rel may be this much (relative) above the offline network's
METRICS = ("within_1pct", "within_2pct", "within_5pct", "abs_rel")


@dataclass
class FrameScore:
    """One reference frame the node published a map for."""

    position: int
    number: int
    hw: tuple[int, int]
    node: dict[str, float]
    offline: dict[str, float] = field(default_factory=dict)
    offline_sources: list[int] = field(default_factory=list)  # frame numbers
    offline_range: tuple[float, float] = (float("nan"), float("nan"))

    @property
    def meets_target(self) -> bool:
        if not self.offline:
            return False
        return bool(self.node["within_2pct"] >= self.offline["within_2pct"] - TARGET_POINTS
                    and self.node["abs_rel"] <= self.offline["abs_rel"] * (1.0 + TARGET_ABS_REL))


@dataclass
class GTReport:
    """The per-frame scores and their summary."""

    frames_in_bag: int
    frames: list[FrameScore]
    unmatched_maps: int = 0

    def summary(self) -> dict[str, float]:
        """Means over the covered frames (node and offline), coverage and the target share."""
        out: dict[str, float] = {"frames_in_bag": self.frames_in_bag, "refs_covered": len(self.frames),
                                 "coverage": len(self.frames) / max(1, self.frames_in_bag),
                                 "unmatched_maps": self.unmatched_maps}
        if not self.frames:
            return out
        for key in METRICS:
            out[f"node_{key}"] = float(np.mean([f.node[key] for f in self.frames]))
        scored = [f for f in self.frames if f.offline]
        if scored:
            for key in METRICS:
                out[f"offline_{key}"] = float(np.mean([f.offline[key] for f in scored]))
            out["meets_target"] = float(np.mean([f.meets_target for f in scored]))
        return out


def bag_positions(bag: Path) -> tuple[Path, dict[int, int]]:
    """(7-Scenes folder, {stamp_ns: position}) of a bag written by ``zipmvs-make-bag --sevenscenes``."""
    from zipmvs_ros.data.bags import iter_bag, read_sequence_info

    info = read_sequence_info(bag)
    positions = info.get("positions")
    if not positions:
        raise InputError(f"{bag}: the bag info has no 'positions'; write it with zipmvs-make-bag --sevenscenes")
    stamps = sorted({rec.stamp_ns for rec in iter_bag(bag, ["/camera/camera_info"])})
    if len(stamps) != len(positions):
        raise InputError(f"{bag}: {len(stamps)} CameraInfo stamps but {len(positions)} positions in the info")
    return Path(info.get("sevenscenes_root", "")), dict(zip(stamps, (int(p) for p in positions)))


def score_map(depth_hw: np.ndarray, gt_HW: np.ndarray) -> dict[str, float]:
    """Metrics of one (h, w) depth map against an (H, W) GT map (nearest-resized, NaN invalid)."""
    from zipmvs_ros.data.mvsnet_format import resize_nearest
    from zipmvs_ros.training.metrics import depth_metrics

    gt = gt_HW if gt_HW.shape == depth_hw.shape else resize_nearest(gt_HW, depth_hw.shape)
    m = depth_metrics(depth_hw, gt)
    return {k: float(m[k]) for k in ("n_valid", *METRICS)}


def score_maps(maps: Mapping[int, np.ndarray], bag: Path, gt_root: Path | None = None,
               offline: bool = True, n_views: int = 5, device: str = "cpu",
               weights: str | None = None, cache: Path | None = None, cpu_kernels: bool = True,
               sources: str = "both") -> GTReport:
    """Score the node's maps ({stamp_ns: (h, w) depth}) of a 7-Scenes bag (see the module docstring).

    Args:
        gt_root: the 7-Scenes folder (default: the one the bag info names).
        offline: also run the offline network on every covered reference.
        n_views: views of the offline network (reference + sources).
        cache: JSON file of offline scores by (frame, size, views): read, extended and written
            back, so repeated benchmarks with the same weights run the offline network once per frame.
        sources: "both" or "past": where the offline network's sources may come from.
        cpu_kernels: let the offline network use the fused CPU kernels (same results, faster;
            compiled on first use).
    """
    import json
    from zipmvs_ros.data.sevenscenes import load_view_set, open_sequence

    if sources not in ("both", "past"):
        raise InputError(f"sources must be 'both' or 'past', got {sources!r}")
    info_root, positions = bag_positions(bag)
    seq = open_sequence(gt_root or info_root)
    allowed = set(positions.values())
    estimators: dict[tuple[int, int], object] = {}
    frames: list[FrameScore] = []
    unmatched = 0
    cached: dict[str, dict[str, object]] = json.loads(cache.read_text()) if cache and cache.is_file() else {}
    for stamp in sorted(maps):
        pos = positions.get(stamp)
        if pos is None:
            unmatched += 1
            continue
        depth = maps[stamp]
        hw = (int(depth.shape[0]), int(depth.shape[1]))
        score = FrameScore(pos, seq.numbers[pos], hw, score_map(depth, seq.depth(pos)))
        key = f"{seq.numbers[pos]}:{hw[0]}x{hw[1]}:{n_views}:{weights or 'shipped'}:{sources}"
        if offline and key in cached:
            hit = cached[key]
            score.offline = dict(hit["offline"])  # type: ignore[arg-type]
            score.offline_sources = list(hit["sources"])  # type: ignore[arg-type]
            score.offline_range = tuple(hit["range"])  # type: ignore[assignment]
        elif offline:
            usable = allowed if sources == "both" else {p for p in allowed if p < pos}
            try:
                view_set = load_view_set(seq, pos, n_views, allowed=usable)
            except InputError as err:  # e.g. the first frames have no earlier sources
                LOG.info("frame %06d: no offline score (%s)", score.number, err)
                frames.append(score)
                continue
            est = estimators.get(hw)
            if est is None:
                from zipmvs_ros.core.pipeline import DepthEstimator

                est = estimators[hw] = DepthEstimator.from_weights(weights, device=device, inference_hw=hw,
                                                                           cpu_kernels=cpu_kernels)
            result = est.estimate(view_set.frames[0], view_set.frames[1:], view_set.depth_min,  # type: ignore[attr-defined]
                                  view_set.depth_max)
            score.offline = score_map(result.depth, view_set.frames[0].depth_gt)
            score.offline_sources = [int(f.name) for f in view_set.frames[1:]]
            score.offline_range = (float(view_set.depth_min), float(view_set.depth_max))
            cached[key] = {"offline": score.offline, "sources": score.offline_sources,
                           "range": list(score.offline_range)}
        LOG.info("frame %06d: node within 2 %% %.3f abs rel %.3f; offline %s", score.number,
                 score.node["within_2pct"], score.node["abs_rel"],
                 f"{score.offline['within_2pct']:.3f} / {score.offline['abs_rel']:.3f}" if score.offline else "-")
        frames.append(score)
    if cache is not None and offline:
        cache.write_text(json.dumps(cached, indent=1, sort_keys=True))
    return GTReport(len(positions), frames, unmatched)


def format_gt_report(report: GTReport) -> str:
    """A few lines: coverage, node and offline means, the target share, the worst frames."""
    s = report.summary()
    lines = [f"GT: {s['refs_covered']} of {s['frames_in_bag']} frames have a node map (coverage "
             f"{s['coverage']:.0%}); {report.unmatched_maps} maps matched no frame of the bag"]
    if report.frames:
        lines.append("node    (mean over maps): within 1/2/5 % " + " / ".join(
            f"{100 * s[f'node_{k}']:.1f}" for k in METRICS[:3]) + f", abs rel {s['node_abs_rel']:.3f}")
    if "offline_abs_rel" in s:
        lines.append("offline (same refs):      within 1/2/5 % " + " / ".join(
            f"{100 * s[f'offline_{k}']:.1f}" for k in METRICS[:3]) + f", abs rel {s['offline_abs_rel']:.3f}")
        lines.append(f"refs within {100 * TARGET_POINTS:g} point of offline within 2 % and within "
                     f"{100 * TARGET_ABS_REL:g} % of its abs rel: {s['meets_target']:.0%}")
        worst = sorted((f for f in report.frames if f.offline),
                       key=lambda f: f.node["abs_rel"] / max(f.offline["abs_rel"], 1e-9))[-3:]
        lines.append("worst abs rel ratio: " + ", ".join(
            f"{f.number:06d} {f.node['abs_rel']:.3f} vs {f.offline['abs_rel']:.3f}" for f in reversed(worst)))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """``python -m zipmvs_ros.tools.node_gt --bag B --maps M.npz``: rescore maps saved by
    ``zipmvs-bench-node --save-maps`` (e.g. against the past-only offline network)."""
    import argparse
    import sys
    from dataclasses import asdict

    from zipmvs_ros.errors import ZipMVSError
    from zipmvs_ros.tools.cli_common import setup_logging, strict_json

    p = argparse.ArgumentParser(prog="python -m zipmvs_ros.tools.node_gt", description=main.__doc__)
    p.add_argument("--bag", type=Path, required=True, help="the zipmvs-make-bag --sevenscenes bag")
    p.add_argument("--maps", type=Path, required=True, help="NPZ from zipmvs-bench-node --save-maps")
    p.add_argument("--gt", type=Path, default=None, help="7-Scenes folder (default: the one in the bag info)")
    p.add_argument("--offline-sources", choices=("both", "past"), default="both")
    p.add_argument("--views", type=int, default=5, help="views of the offline network")
    p.add_argument("--offline-cache", type=Path, default=None)
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--eager", action="store_true", help="offline network without the fused CPU kernels")
    p.add_argument("-v", "--verbose", action="store_true")
    args = p.parse_args(argv)
    setup_logging(args.verbose)
    try:
        with np.load(args.maps) as z:
            maps = {int(k): z[k] for k in z.files}
        report = score_maps(maps, args.bag, args.gt, n_views=args.views, cache=args.offline_cache,
                            sources=args.offline_sources, cpu_kernels=not args.eager)
    except (OSError, ValueError, ZipMVSError) as err:
        print(f"node_gt: error: {err}", file=sys.stderr)
        return 1
    print(format_gt_report(report))
    if args.json:
        args.json.write_text(strict_json({"offline_sources": args.offline_sources, "summary": report.summary(),
                                         "frames": [asdict(f) | {"meets_target": f.meets_target}
                                                    for f in report.frames]}) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
