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
import logging
from pathlib import Path


from zipmvs_ros.errors import ZipMVSError
from zipmvs_ros.model.checkpoint import load_model
from zipmvs_ros.tools.analysis_samples import add_sample_arguments, grouped_samples, prepare
from zipmvs_ros.tools.cli_common import fail, setup_logging, strict_json
from zipmvs_ros.training.speculator_report import speculator_report

LOG = logging.getLogger("zipmvs.gds_report")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="zipmvs-gds-report", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--weights", type=Path, default=None, help="checkpoint (default: the shipped weights)")
    add_sample_arguments(p, sevenscenes_frames=4)
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("-v", "--verbose", action="store_true")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(args.verbose)
    refusal = prepare(args)
    if refusal is not None:
        return fail(refusal)
    try:
        report = speculator_report(load_model(args.weights), (sample for _, sample in grouped_samples(args)))
    except ZipMVSError as exc:
        return fail(str(exc))
    if args.json is not None:
        args.json.write_text(strict_json(report) + "\n")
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
