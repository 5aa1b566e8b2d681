"""zipmvs-centre-features: take the channel mean out of a checkpoint's level-1 (and level-3) features.

The level-1 matching cost of weights trained without this does not peak at the true depth: the
features' channel means dominate the correlation (``model/feature_centring.py``,
docs/precision.md). This tool estimates the mean on training data only (the Middlebury scenes
not held back, 7-Scenes references from the training block, synthetic training seeds), edits
the biases so the level-1 features lose it (same architecture, levels 2 and 3 and the GDS inputs
unchanged), re-estimates the BatchNorm statistics of the level-1 regulariser on the same
full-size samples (its input changed) and writes a new checkpoint. With ``--levels 1,3`` the
level-3 features lose theirs too: the network gains a bias on the 1/8 output conv
(``ZipMVSConfig.coarse_feature_bias``, 64 weights, set to minus the mean) and the view-weight
network's and level-3 regulariser's statistics are re-estimated as well. The regularisers whose
cost changed must then be fine-tuned to read it, e.g.

    zipmvs-centre-features --weights zipmvs_ros/weights/zipmvs.pt --out runs/centred.pt \\
        --middlebury ../shared/data/middlebury_eval3_q --sevenscenes ../shared/data/sevenscenes_seq --synthetic 8
    zipmvs-train --init runs/centred.pt --train-only regularizers.1,refine --freeze-batchnorm ...
"""
from __future__ import annotations

import argparse
import logging
from pathlib import Path
from typing import Iterator

import numpy as np
import torch

from zipmvs_ros.data import middlebury_stereo
from zipmvs_ros.data.sevenscenes import load_view_set, open_sequence, split_positions
from zipmvs_ros.data.training_set import SyntheticMVSDataset, frames_to_item, inference_size
from zipmvs_ros.errors import ConfigError, ZipMVSError
from zipmvs_ros.model.checkpoint import load_model, read_checkpoint, save_checkpoint
from zipmvs_ros.model.feature_centring import (
    feature_means,
    remove_level1_feature_mean,
    remove_level3_feature_mean,
    with_coarse_feature_bias,
)
from zipmvs_ros.model.layers import batchnorm_layers, reestimated_statistics
from zipmvs_ros.model.zipmvs import ZipMVS
from zipmvs_ros.tools.cli_common import fail, parse_size, setup_logging
from zipmvs_ros.tools.train import DEFAULT_MIDDLEBURY_VAL, middlebury_split
from zipmvs_ros.training.trainer import forward_batch

LOG = logging.getLogger("zipmvs.centre_features")
#: Per centred level, the modules whose input the edit changes (BatchNorm statistics re-estimated).
RECALIBRATED = {1: ("regularizers.1",), 3: ("view_weights", "regularizers.3")}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="zipmvs-centre-features", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--weights", type=Path, default=None, help="checkpoint to edit (default: the shipped weights)")
    p.add_argument("--out", type=Path, required=True, help="where to write the edited checkpoint")
    p.add_argument("--levels", default="1", help="comma-separated levels to centre, of 1 and 3 (default 1)")
    p.add_argument("--middlebury", type=Path, default=None, help="Middlebury 2014 stereo folder (training scenes used)")
    p.add_argument("--middlebury-val", default=DEFAULT_MIDDLEBURY_VAL,
                   help=f"held-back scenes, left out (default {DEFAULT_MIDDLEBURY_VAL})")
    p.add_argument("--sevenscenes", type=Path, default=None, help="7-Scenes sequence folder")
    p.add_argument("--sevenscenes-frames", type=int, default=12, help="references spread over the training block")
    p.add_argument("--synthetic", type=int, default=0, help="synthetic training scenes (seeds 0..N-1)")
    p.add_argument("--size", type=parse_size, default=(384, 512), help="synthetic render size")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: default)")
    p.add_argument("-v", "--verbose", action="store_true")
    return p


def training_samples(args: argparse.Namespace) -> Iterator[dict[str, torch.Tensor]]:
    """Full-size training samples (never the held-back scenes or the 7-Scenes validation block)."""
    if args.middlebury is not None:
        train_names, _ = middlebury_split(args.middlebury, args.middlebury_val)
        for vs in middlebury_stereo.load_scenes(args.middlebury, train_names):
            yield frames_to_item(vs.frames, vs.depth_min, vs.depth_max, inference_size(vs.frames[0].hw))
    if args.sevenscenes is not None:
        seq = open_sequence(args.sevenscenes)
        train, _ = split_positions(len(seq.numbers))
        for pos in np.linspace(train[0], train[-1], args.sevenscenes_frames).round().astype(int):
            vs = load_view_set(seq, int(pos), 5)
            yield frames_to_item(vs.frames, vs.depth_min, vs.depth_max, inference_size(vs.frames[0].hw))
    if args.synthetic > 0:
        ds = SyntheticMVSDataset(range(args.synthetic), "mixed", args.size, 5)
        for i in range(len(ds)):
            yield ds[i]


def reestimate_batchnorm(model: ZipMVS, modules: tuple[str, ...], samples: list[dict[str, torch.Tensor]]) -> int:
    """Running statistics of the BatchNorms inside ``modules`` := their average over ``samples``
    (forward only, every other layer in inference mode). Returns the number of layers reset."""
    norms = [n for name in modules for n in batchnorm_layers(model.get_submodule(name))]
    model.eval()
    for n in norms:
        n.train()
    try:
        with reestimated_statistics(norms), torch.no_grad():
            for s in samples:
                forward_batch(model, {k: v.unsqueeze(0) for k, v in s.items()})
    finally:
        model.eval()
    return len(norms)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(args.verbose)
    if args.middlebury is None and args.sevenscenes is None and args.synthetic <= 0:
        return fail("no training data named: give --middlebury, --sevenscenes and/or --synthetic N")
    try:
        levels = sorted({int(x) for x in args.levels.split(",") if x.strip()})
    except ValueError:
        return fail(f"--levels must be comma-separated level numbers, got {args.levels!r}")
    if not levels or not set(levels) <= set(RECALIBRATED):
        return fail(f"--levels must name levels among {sorted(RECALIBRATED)}, got {args.levels!r}")
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    try:
        source = args.weights
        model = load_model(source)
        model.use_cpu_kernels = False
        samples = list(training_samples(args))
        if not samples:
            raise ConfigError("the data named holds no training sample")
        means = feature_means(model, [s["images"][0] for s in samples])
        record: dict[str, object] = {"source": str(source or "shipped"), "samples": len(samples), "levels": levels}
        if 1 in levels:
            record["residual"] = remove_level1_feature_mean(model, means[1])
        if 3 in levels:
            model = with_coarse_feature_bias(model)
            remove_level3_feature_mean(model, means[3])
        removed = {level: float(means[level].pow(2).mean().sqrt()) for level in levels}
        for level, rms in removed.items():
            record[f"removed_mean_rms_level{level}"] = rms
        modules = tuple(m for level in levels for m in RECALIBRATED[level])
        layers = reestimate_batchnorm(model, modules, samples)
        record["batchnorm_reestimated"] = list(modules)
        metadata = dict(read_checkpoint(source)["metadata"]) if source is not None else {}
        metadata["feature_centring"] = record
        save_checkpoint(args.out, model, metadata)
    except ZipMVSError as exc:
        return fail(str(exc))
    LOG.info("centred the features of level(s) %s over %d training samples (%s); %d BatchNorm layers re-estimated; "
             "wrote %s", ",".join(map(str, levels)), len(samples),
             ", ".join(f"level {lvl} mean rms {rms:.3f}" for lvl, rms in removed.items()),
             layers, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())


__all__ = ["main", "build_parser", "training_samples", "reestimate_batchnorm"]
