"""zipmvs-gds-report: does the GDS speculative hypothesis help these weights?

Runs the network on Middlebury stereo scenes, 7-Scenes references (the held-back block) and/or
synthetic validation scenes and prints :func:`training.speculator_report.speculator_report`
per level (how far the speculation moves from its input depth, whether it lands nearer GT, how
often it is the best hypothesis and how much probability the regulariser gives it), and the final
depth's accuracy as trained against the same network with each speculation replaced by its input
depth (what the learned speculation adds over a hypothesis at the previous estimate).

Example:
    zipmvs-gds-report --middlebury ../shared/data/middlebury_eval3_q --scenes Adirondack,Pipes,Vintage
"""
from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path
from typing import Iterator

import torch

from zipmvs_ros.data import middlebury_stereo
from zipmvs_ros.data.training_set import SyntheticMVSDataset, frames_to_item, inference_size
from zipmvs_ros.errors import ZipMVSError
from zipmvs_ros.model.checkpoint import load_model
from zipmvs_ros.tools.cli_common import fail, parse_size, setup_logging
from zipmvs_ros.tools.evaluate import sevenscenes_cases
from zipmvs_ros.tools.train import VALIDATION_SEED_START
from zipmvs_ros.training.speculator_report import speculator_report

LOG = logging.getLogger("zipmvs.gds_report")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="zipmvs-gds-report", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--weights", type=Path, default=None, help="checkpoint (default: the shipped weights)")
    p.add_argument("--middlebury", type=Path, default=None, help="Middlebury 2014 stereo folder")
    p.add_argument("--scenes", default="", help="comma-separated Middlebury scenes (default: all)")
    p.add_argument("--sevenscenes", type=Path, default=None, help="7-Scenes sequence folder")
    p.add_argument("--sevenscenes-frames", type=int, default=4)
    p.add_argument("--synthetic", type=int, default=0, help="synthetic validation scenes (seeds from 900000)")
    p.add_argument("--size", type=parse_size, default=(256, 320), help="synthetic render size")
    p.add_argument("--threads", type=int, default=0)
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("-v", "--verbose", action="store_true")
    return p


def _samples(args: argparse.Namespace) -> Iterator[dict[str, torch.Tensor]]:
    if args.middlebury is not None:
        for vs in middlebury_stereo.load_scenes(args.middlebury, [n for n in args.scenes.split(",") if n] or None):
            yield frames_to_item(vs.frames, vs.depth_min, vs.depth_max, inference_size(vs.frames[0].hw))
    if args.sevenscenes is not None:
        for vs in sevenscenes_cases(args.sevenscenes, args.sevenscenes_frames, 5):
            yield frames_to_item(vs.frames, vs.depth_min, vs.depth_max, inference_size(vs.frames[0].hw))
    if args.synthetic > 0:
        ds = SyntheticMVSDataset(range(VALIDATION_SEED_START, VALIDATION_SEED_START + args.synthetic), "mixed", args.size, 5)
        for i in range(len(ds)):
            yield ds[i]


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(args.verbose)
    if args.middlebury is None and args.sevenscenes is None and args.synthetic <= 0:
        return fail("nothing to analyse: give --middlebury, --sevenscenes and/or --synthetic N")
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    try:
        report = speculator_report(load_model(args.weights), _samples(args))
    except ZipMVSError as exc:
        return fail(str(exc))
    if args.json is not None:
        args.json.write_text(json.dumps(report, indent=2) + "\n")
    for level in ("level2", "level1"):
        stats = report[level]
        print(f"{level}: moved {100 * stats['moved']:.2f} % (median), abs rel spec {stats['spec_abs_rel']:.4f} vs input "
              f"{stats['input_abs_rel']:.4f}, spec closer {100 * stats['spec_closer']:.1f} %, spec is the nearest "
              f"hypothesis on {100 * stats['spec_nearest']:.1f} % (random: {100 / stats['hypotheses']:.0f} %), "
              f"probability on spec {stats['spec_probability']:.3f}")
    final = report["final"]
    print(f"final depth: within 2 % {100 * final['within_2pct']:.1f} % (speculation replaced by its input depth: "
          f"{100 * final['within_2pct_input_copy']:.1f} %), abs rel {final['abs_rel']:.4f} "
          f"({final['abs_rel_input_copy']:.4f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())


__all__ = ["main", "build_parser"]
