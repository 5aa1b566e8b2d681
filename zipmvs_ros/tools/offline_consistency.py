"""How well the offline network agrees with itself per reference frame under another source choice.

The node benchmark (tools/node_gt.py) says a reference *meets the target* when the node's within-2 %
is at most 1 point below the offline network's and its abs rel at most 10 % above it, the offline
network using the best sources of the 7-Scenes frames (``load_view_set``: ranked by baseline and
overlap with the GT depth, near-duplicates skipped). This tool scores the same criterion for the
offline network against itself: the same references, the same recorded range, sources chosen in
another way that is just as entitled (the ranking's top ones without the spread; a random draw of
the needed count among the 8 best, two seeds). The share of references that "meet the target"
then is the floor any other choice of sources, the node's included, can be expected to reach.

    python -m zipmvs_ros.tools.offline_consistency --sevenscenes ../shared/data/sevenscenes_seq \\
        --refs 400:500:2 --json docs/bench/sevenscenes_offline_consistency.json
"""
from __future__ import annotations

import argparse
import json
import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from zipmvs_ros.core.pipeline import DepthEstimator
from zipmvs_ros.data.sevenscenes import SevenScenesSequence, heldback_positions, load_view_set, open_sequence
from zipmvs_ros.data.view_set import ViewSet
from zipmvs_ros.errors import InputError, ZipMVSError
from zipmvs_ros.tools.cli_common import fail, parse_size, setup_logging, strict_json
from zipmvs_ros.tools.node_gt import METRICS, FrameScore, score_map

LOG = logging.getLogger("zipmvs.offline_consistency")
#: Candidates a random source draw picks among.
POOL = 8

Chooser = Callable[[SevenScenesSequence, int, int, set[int]], ViewSet]


def choosers() -> dict[str, Chooser]:
    """The source choices: "best" (the benchmark's), "ranked" (no spread), "pool8_a" / "pool8_b"."""

    def best(seq: SevenScenesSequence, ref: int, views: int, allowed: set[int]) -> ViewSet:
        return load_view_set(seq, ref, views, allowed=allowed)

    def ranked(seq: SevenScenesSequence, ref: int, views: int, allowed: set[int]) -> ViewSet:
        return load_view_set(seq, ref, views, allowed=allowed, spread=False)

    def pool(seed: int) -> Chooser:
        def draw(seq: SevenScenesSequence, ref: int, views: int, allowed: set[int]) -> ViewSet:
            rng = np.random.default_rng(seed * 100_003 + ref)
            return load_view_set(seq, ref, views, allowed=allowed, pool=POOL, rng=rng)
        return draw

    return {"best": best, "ranked": ranked, "pool8_a": pool(1), "pool8_b": pool(2)}


def parse_refs(text: str) -> tuple[int, int, int]:
    """START:STOP[:STEP] of the reference positions."""
    try:
        parts = [int(p) for p in text.split(":")]
    except ValueError:
        parts = []
    if len(parts) not in (2, 3) or parts[0] < 0 or parts[1] <= parts[0] or (len(parts) == 3 and parts[2] < 1):
        raise InputError(f"--refs {text!r}: write START:STOP or START:STOP:STEP with STOP > START >= 0")
    return parts[0], parts[1], parts[2] if len(parts) == 3 else 1


def run(seq: SevenScenesSequence, refs: list[int], allowed: set[int], hw: tuple[int, int], views: int,
        weights: str | None = None) -> dict[str, Any]:
    """Per reference and choice: metrics and sources; per choice: means and the target share
    against "best". Raises InputError when no reference has every choice."""
    estimator = DepthEstimator.from_weights(weights, inference_hw=hw)
    per_ref: dict[int, dict[str, dict[str, Any]]] = {}
    for ref in refs:
        row: dict[str, dict[str, Any]] = {}
        for name, choose in choosers().items():
            try:
                view_set = choose(seq, ref, views, allowed)
            except InputError as err:
                LOG.info("position %d, %s: %s", ref, name, err)
                continue
            result = estimator.estimate(view_set.frames[0], view_set.frames[1:], view_set.depth_min, view_set.depth_max)
            row[name] = {**score_map(result.depth, view_set.frames[0].depth_gt),
                         "sources": [f.name for f in view_set.frames[1:]]}
        if len(row) == len(choosers()):
            per_ref[ref] = row
            LOG.info("position %d: %s", ref, {k: round(v["within_2pct"], 3) for k, v in row.items()})
    if not per_ref:
        raise InputError("no reference frame had sources for every choice; widen --allowed or --refs")
    summary: dict[str, dict[str, float]] = {}
    for name in choosers():
        rows = [r[name] for r in per_ref.values()]
        entry = {f"mean_{k}": float(np.mean([r[k] for r in rows])) for k in METRICS}
        if name != "best":
            scores = [FrameScore(ref, ref, hw, node=r[name], offline=r["best"]) for ref, r in per_ref.items()]
            entry["meets_target_vs_best"] = float(np.mean([s.meets_target for s in scores]))
            entry["same_sources_as_best"] = float(np.mean([r[name]["sources"] == r["best"]["sources"]
                                                           for r in per_ref.values()]))
        summary[name] = entry
    return {"refs": len(per_ref), "size": list(hw), "views": views, "summary": summary,
            "per_ref": {str(k): v for k, v in per_ref.items()}}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m zipmvs_ros.tools.offline_consistency", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sevenscenes", type=Path, required=True, help="7-Scenes sequence folder")
    p.add_argument("--refs", default=None, help="reference positions START:STOP[:STEP] (default: the held-back block)")
    p.add_argument("--allowed", default=None, help="positions sources may come from, START:STOP (default: the held-back block)")
    p.add_argument("--size", type=parse_size, default=(480, 640), help="inference HxW")
    p.add_argument("--views", type=int, default=5)
    p.add_argument("--weights", default=None, help="checkpoint (default: shipped weights)")
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("-v", "--verbose", action="store_true")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(args.verbose)
    try:
        seq = open_sequence(args.sevenscenes)
        held = heldback_positions(seq)
        refs = list(range(*parse_refs(args.refs))) if args.refs else held
        allowed = set(range(*parse_refs(args.allowed)[:2])) if args.allowed else set(held)
        if args.views < 2:
            raise InputError("--views must be at least 2")
        result = run(seq, refs, allowed, args.size, args.views, args.weights)
    except ZipMVSError as exc:
        return fail(str(exc))
    for name, entry in result["summary"].items():
        LOG.info("%s: within 2 %% %.1f, abs rel %.3f%s", name, 100 * entry["mean_within_2pct"], entry["mean_abs_rel"],
                 f", meets the node target against best on {100 * entry['meets_target_vs_best']:.0f} %"
                 if "meets_target_vs_best" in entry else "")
    print(json.dumps({k: {m: round(v, 4) for m, v in e.items()} for k, e in result["summary"].items()}))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(strict_json(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
