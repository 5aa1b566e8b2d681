"""zipmvs-precision-report: where do given weights lose the share of pixels within 1-2 %?

Runs :func:`training.precision_budget.precision_budget` on Middlebury stereo scenes (default:
the three held back from training), 7-Scenes references from the held-back block and/or
synthetic validation scenes, prints one table per data group (each stage's share within
1 / 2 / 5 / 10 %, the counterfactuals with a GT centre, the sensitivities to the DDR interval
width and to BatchNorm statistics, the oracle hypothesis, the level-1 interval and the slot
probabilities with symmetric hypotheses, and each level's matching cost swept around GT:
:func:`training.cost_profile.cost_profile`) and writes the whole report as JSON with ``--json``. What each entry means is in the module docstring of
``zipmvs_ros/training/precision_budget.py`` and in docs/precision.md.

Example:
    zipmvs-precision-report --middlebury ../shared/data/middlebury_eval3_q \\
        --sevenscenes ../shared/data/sevenscenes_seq --json docs/bench/precision_budget.json
"""
from __future__ import annotations

import argparse
import logging
from pathlib import Path
from typing import Iterable

import numpy as np

from zipmvs_ros.data.sevenscenes import open_sequence, view_set_gt_agreement
from zipmvs_ros.data.view_set import ViewSet
from zipmvs_ros.errors import ZipMVSError
from zipmvs_ros.model.checkpoint import load_model
from zipmvs_ros.tools.analysis_samples import (add_sample_arguments, grouped_view_sets, prepare, synthetic_samples,
                                               view_set_sample)
from zipmvs_ros.tools.cli_common import fail, setup_logging, strict_json
from zipmvs_ros.tools.train import DEFAULT_MIDDLEBURY_VAL
from zipmvs_ros.training.cost_profile import cost_profile
from zipmvs_ros.training.photometric_agreement import NccSweep, summarise, view_set_photometric_agreement
from zipmvs_ros.training.precision_budget import precision_budget, within_shares

LOG = logging.getLogger("zipmvs.precision_report")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="zipmvs-precision-report", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--weights", type=Path, default=None, help="checkpoint (default: the shipped weights)")
    add_sample_arguments(p, sevenscenes_frames=8, default_scenes=DEFAULT_MIDDLEBURY_VAL)
    p.add_argument("--json", type=Path, default=None, help="write the report here")
    p.add_argument("-v", "--verbose", action="store_true")
    return p


def _row(name: str, shares: dict[str, float]) -> str:
    cells = " | ".join(f"{100 * shares[k]:.1f}" for k in ("within_1pct", "within_2pct", "within_5pct", "within_10pct"))
    return f"| {name} | {cells} |"


def format_report(report: dict[str, dict[str, object]]) -> str:
    """Markdown tables of a :func:`precision_budget` report."""
    lines: list[str] = []
    for group, entry in report.items():
        lines += [f"### {group} ({entry['pixels']} GT pixels)", "",
                  "| depth | within 1 % | 2 % | 5 % | 10 % |", "|---|---|---|---|---|"]
        for stage, shares in entry["stages"].items():  # type: ignore[attr-defined]
            lines.append(_row(stage, shares))
        for cf, stages in entry["counterfactual"].items():  # type: ignore[attr-defined]
            for stage, shares in stages.items():
                lines.append(_row(f"{cf}: {stage}", shares))
        for name, stages in entry.get("sensitivity", {}).items():  # type: ignore[attr-defined]
            for stage, shares in stages.items():
                lines.append(_row(f"sensitivity {name}: {stage}", shares))
        for name, shares in entry["ceiling"].items():  # type: ignore[attr-defined]
            if name != "photometric_agreement":
                lines.append(_row(f"ceiling (GT only): {name}", shares))
        lines.append("")
        photo = entry["ceiling"].get("photometric_agreement")  # type: ignore[attr-defined]
        if photo is not None:
            lines.append(f"- photographs against GT ({photo['pairs']} pairs, NCC swept around GT): mean curve peaks within "
                         f"1 / 2 % of GT on {100 * photo['pairs_peak_within_1pct']:.0f} / "
                         f"{100 * photo['pairs_peak_within_2pct']:.0f} % of pairs, median |peak offset| "
                         f"{100 * photo['median_abs_peak_offset']:.1f} %, sharpness {photo['mean_sharpness']:.3f}, "
                         f"pixel maximum within one step {100 * photo['pixel_argmax_within_one_step']:.1f} %")
        for level, oracle in entry["oracle"].items():  # type: ignore[attr-defined]
            lines.append(f"- {level} oracle: nearest hypothesis within 1/2/5 % on "
                         f"{100 * oracle['best_within_1pct']:.1f} / {100 * oracle['best_within_2pct']:.1f} / "
                         f"{100 * oracle['best_within_5pct']:.1f} %, GT in span {100 * oracle['gt_in_span']:.1f} %")
        interval = entry["interval"]
        lines.append(f"- level-1 half-span / depth (median) {100 * interval['half_span_rel']['q50']:.1f} %, centre error "
                     f"(median) {100 * interval['centre_error_rel']['q50']:.1f} %, out of reach {100 * interval['out_of_reach']:.1f} %")
        for level, key in ((1, "recovery"), (2, "recovery_level2")):
            for row in entry.get(key, []):  # type: ignore[attr-defined]
                upper = row["centre_error_to"]
                span = (f"{100 * row['centre_error_from']:.1f}-{100 * upper:.1f} %" if upper is not None
                        else f">= {100 * row['centre_error_from']:.1f} %")
                lines.append(f"- level {level}, centre error {span} "
                             f"({100 * row['share']:.1f} % of level-{level} pixels): level {level} within 2 % on "
                             f"{100 * row[f'level{level}_within_2pct']:.1f} %, "
                             f"GDS {100 * row['speculative_within_2pct']:.1f} %, "
                             f"nearest hypothesis {100 * row['oracle_within_2pct']:.1f} %")
        bracketed = entry["bracketed"]
        lines.append(f"- GT between two level-1 hypotheses on {100 * bracketed['share_of_pixels']:.1f} %: gap (median) "
                     f"{100 * bracketed['gap_rel']['q50']:.2f} %, regressed within 2 % on {100 * bracketed['within_2pct']:.1f} %")
        for level, prof in entry.get("cost_profile", {}).items():  # type: ignore[attr-defined]
            lines.append(f"- {level} cost swept around GT (step {100 * prof['step']:.0f} %): argmax at GT on "
                         f"{100 * prof['argmax_at_gt']:.1f} % (chance {100 * prof['chance_at_gt']:.1f} %), within one step "
                         f"{100 * prof['argmax_within_one']:.1f} %, peak contrast {prof['peak_contrast']:+.2f}, "
                         f"feature mean/std {prof['feature_mean_ratio']:.2f}")
        if "slots" in entry:
            slots = entry["slots"]
            lines.append("- hypotheses symmetric about GT (slot 2 = GT): most probable slot "
                         + " / ".join(f"{100 * s:.0f}" for s in slots["argmax_share"]) + " %, mean probability "
                         + " / ".join(f"{p:.2f}" for p in slots["mean_probability"]))
        lines.append("")
    return "\n".join(lines)


def sevenscenes_gt_agreement(root: Path, view_sets: Iterable[ViewSet]) -> dict[str, float]:
    """Share of the 7-Scenes references' GT pixels that agree with their sources' own GT within
    1 / 2 / 5 / 10 % (:func:`data.sevenscenes.view_set_gt_agreement`; ``view_sets`` are the
    sequence's under ``root``, those the budget and zipmvs-eval use): the data's own ceiling."""
    seq = open_sequence(root)
    return within_shares(np.concatenate([view_set_gt_agreement(seq, vs) for vs in view_sets]))


def photometric_ceilings(view_sets: Iterable[tuple[str, ViewSet]]) -> dict[str, dict[str, object]]:
    """Per group of photographs (Middlebury, 7-Scenes): do the images agree with their GT through
    the poses? (:mod:`training.photometric_agreement`; no network.) The pooled summary of every
    (reference, source) pair and each reference's own summary."""
    pairs: dict[str, list[NccSweep]] = {}
    per_reference: dict[str, list[dict[str, object]]] = {}
    for group, vs in view_sets:
        sweeps = view_set_photometric_agreement(vs.frames)
        pairs.setdefault(group, []).extend(sweeps)
        per_reference.setdefault(group, []).append({"key": vs.key, **summarise(sweeps),
                                                    "peak_offsets": [s.peak_offset for s in sweeps]})
    return {group: {**summarise(found), "per_reference": per_reference[group]} for group, found in pairs.items()}


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(args.verbose)
    refusal = prepare(args)
    if refusal is not None:
        return fail(refusal)
    try:
        model = load_model(args.weights)
        # Photographs are read once: the network's samples and both data ceilings use the same view sets.
        view_sets = list(grouped_view_sets(args))
        samples = [(group, view_set_sample(vs)) for group, vs in view_sets] + list(synthetic_samples(args))
        report = precision_budget(model, samples)
        for group, profile in cost_profile(model, samples).items():
            report[group]["cost_profile"] = profile
        for group, agreement in photometric_ceilings(view_sets).items():
            report[group]["ceiling"]["photometric_agreement"] = agreement  # type: ignore[index]
        if args.sevenscenes is not None:
            ceiling = report["sevenscenes"]["ceiling"]
            ceiling["gt_agreement_across_views"] = sevenscenes_gt_agreement(  # type: ignore[index]
                args.sevenscenes, [vs for group, vs in view_sets if group == "sevenscenes"])
    except ZipMVSError as exc:
        return fail(str(exc))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        # Strict JSON: shares of empty bins (NaN) are written as null.
        args.json.write_text(strict_json({"weights": str(args.weights or "shipped"), "report": report}) + "\n")
    print(format_report(report))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())


__all__ = ["main", "build_parser", "format_report"]
