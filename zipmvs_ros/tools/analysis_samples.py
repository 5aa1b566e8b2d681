"""The GT-scored samples the analysis tools (zipmvs-gds-report, zipmvs-precision-report) run on:
Middlebury stereo scenes, 7-Scenes references from the held-back block, synthetic validation
scenes, each as a training-set dict at the size the pipeline runs it (``inference_size``)."""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import Iterator

import torch

from zipmvs_ros.data import middlebury_stereo
from zipmvs_ros.data.training_set import SyntheticMVSDataset, frames_to_item, inference_size
from zipmvs_ros.data.view_set import ViewSet
from zipmvs_ros.tools.cli_common import parse_size
from zipmvs_ros.tools.evaluate import sevenscenes_cases
from zipmvs_ros.tools.train import VALIDATION_SEED_START


def add_sample_arguments(p: argparse.ArgumentParser, sevenscenes_frames: int, default_scenes: str = "") -> None:
    """The data options shared by the analysis tools."""
    p.add_argument("--middlebury", type=Path, default=None, help="Middlebury 2014 stereo folder")
    p.add_argument("--scenes", default=default_scenes,
                   help=f"comma-separated Middlebury scenes (default: {default_scenes or 'all'})")
    p.add_argument("--sevenscenes", type=Path, default=None, help="7-Scenes sequence folder")
    p.add_argument("--sevenscenes-frames", type=int, default=sevenscenes_frames,
                   help="references spread over the held-back block")
    p.add_argument("--synthetic", type=int, default=0, help=f"synthetic validation scenes (seeds from {VALIDATION_SEED_START})")
    p.add_argument("--size", type=parse_size, default=(256, 320), help="synthetic render size")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: default)")


def prepare(args: argparse.Namespace) -> str | None:
    """Apply ``--threads``; the reason to refuse ``args`` (no data named), else None."""
    if args.middlebury is None and args.sevenscenes is None and args.synthetic <= 0:
        return "nothing to analyse: give --middlebury, --sevenscenes and/or --synthetic N"
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    return None


def grouped_view_sets(args: argparse.Namespace) -> Iterator[tuple[str, ViewSet]]:
    """(group, view set) of the photographs ``args`` name, at their own size: groups "middlebury"
    and "sevenscenes" (the synthetic scenes are rendered as samples only)."""
    if args.middlebury is not None:
        for vs in middlebury_stereo.load_scenes(args.middlebury, [n for n in args.scenes.split(",") if n] or None):
            yield "middlebury", vs
    if args.sevenscenes is not None:
        for vs in sevenscenes_cases(args.sevenscenes, args.sevenscenes_frames, 5):
            yield "sevenscenes", vs


def view_set_sample(vs: ViewSet) -> dict[str, torch.Tensor]:
    """The network's input sample of one view set, at the pipeline's size for its images."""
    return frames_to_item(vs.frames, vs.depth_min, vs.depth_max, inference_size(vs.frames[0].hw))


def synthetic_samples(args: argparse.Namespace) -> Iterator[tuple[str, dict[str, torch.Tensor]]]:
    """("synthetic", sample) for ``args.synthetic`` validation scenes (none when it is 0)."""
    if args.synthetic > 0:
        seeds = range(VALIDATION_SEED_START, VALIDATION_SEED_START + args.synthetic)
        ds = SyntheticMVSDataset(seeds, "mixed", args.size, 5)
        for i in range(len(ds)):
            yield "synthetic", ds[i]


def grouped_samples(args: argparse.Namespace) -> Iterator[tuple[str, dict[str, torch.Tensor]]]:
    """(group, sample) for the data ``args`` name; groups "middlebury", "sevenscenes", "synthetic"."""
    for group, vs in grouped_view_sets(args):
        yield group, view_set_sample(vs)
    yield from synthetic_samples(args)
