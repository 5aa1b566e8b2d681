"""zipmvs-train: train ZipMVS on synthetic scenes and/or MVSNet-layout folders.

Example (the command behind the shipped weights is in docs/model.md):
    zipmvs-train --run-dir runs/synth --steps 3000 --size 128x160 --train-scenes 1500
"""
from __future__ import annotations

import argparse
import logging
from pathlib import Path

from torch.utils.data import ConcatDataset, Dataset

from zipmvs_ros.errors import ZipMVSError
from zipmvs_ros.data.synthetic import training_seeds
from zipmvs_ros.data.training_set import MVSNetDataset, SyntheticMVSDataset
from zipmvs_ros.model.checkpoint import load_model, save_checkpoint
from zipmvs_ros.tools.cli_common import fail, parse_size, setup_logging
from zipmvs_ros.training.sample_cache import CachedDataset
from zipmvs_ros.training.trainer import Trainer, TrainSettings

LOG = logging.getLogger("zipmvs.train")
#: Validation scenes come from here: ordinary (non-held-out) seeds that training never draws
#: as long as --train-start + --train-scenes stays below it.
VALIDATION_SEED_START = 900_000


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="zipmvs-train", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run-dir", type=Path, required=True, help="output folder; an existing checkpoint there is resumed")
    p.add_argument("--steps", type=int, default=3000, help="total iterations (the paper's 24 epochs are scaled to this)")
    p.add_argument("--batch-size", type=int, default=2)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--size", type=parse_size, default=(128, 160), help="training resolution HxW")
    p.add_argument("--views", type=int, default=5, help="views per sample (reference + sources)")
    p.add_argument("--family", default="mixed", help="synthetic scene family: space, ground, object or mixed")
    p.add_argument("--train-scenes", type=int, default=1500, help="number of distinct synthetic training scenes")
    p.add_argument("--train-start", type=int, default=0, help="first training seed")
    p.add_argument("--val-scenes", type=int, default=16, help="validation scenes (not the held-out split)")
    p.add_argument("--mvsnet", type=Path, action="append", default=[], help="MVSNet/DTU folder with GT depth (repeatable)")
    p.add_argument("--no-synthetic", action="store_true", help="train on --mvsnet folders only")
    p.add_argument("--cache-dir", type=Path, default=None, help="where rendered samples are kept (default RUN_DIR/cache)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: default)")
    p.add_argument("--workers", type=int, default=1, help="DataLoader worker processes")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--checkpoint-every", type=int, default=100)
    p.add_argument("--init", type=Path, default=None, help="start from these weights (fine-tuning)")
    p.add_argument("--export", type=Path, default=None, help="write the final weights (no optimizer state) here")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("-v", "--verbose", action="store_true")
    return p


def build_datasets(args: argparse.Namespace) -> tuple[Dataset, Dataset | None]:
    parts: list[Dataset] = []
    cache_dir = args.cache_dir or args.run_dir / "cache"
    if not args.no_synthetic:
        seeds = training_seeds(args.train_scenes, args.train_start)
        if seeds[-1] >= VALIDATION_SEED_START:
            raise ZipMVSError(f"training seeds reach {seeds[-1]}, into the validation seeds from {VALIDATION_SEED_START}")
        synth = SyntheticMVSDataset(seeds, args.family, args.size, args.views)
        tag = f"{args.family}_{args.size[0]}x{args.size[1]}_v{args.views}_s{args.train_start}"
        parts.append(CachedDataset(synth, cache_dir / tag))
    for folder in args.mvsnet:
        parts.append(MVSNetDataset(folder, n_views=args.views, hw=args.size, train=True))
    if not parts:
        raise ZipMVSError("no training data: drop --no-synthetic or give --mvsnet folders")
    train = parts[0] if len(parts) == 1 else ConcatDataset(parts)
    val = None
    if args.val_scenes > 0:
        val_seeds = training_seeds(args.val_scenes, VALIDATION_SEED_START)
        val = CachedDataset(
            SyntheticMVSDataset(val_seeds, args.family, args.size, args.views),
            cache_dir / f"val_{args.family}_{args.size[0]}x{args.size[1]}_v{args.views}",
        )
    return train, val


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(args.verbose)
    try:
        train, val = build_datasets(args)
        settings = TrainSettings(
            steps=args.steps,
            batch_size=args.batch_size,
            lr=args.lr,
            seed=args.seed,
            device=args.device,
            threads=args.threads,
            workers=args.workers,
            checkpoint_every=args.checkpoint_every,
        )
        metadata = {
            "data": "synthetic" if not args.no_synthetic else "mvsnet",
            "family": args.family,
            "train_scenes": args.train_scenes,
            "train_size": list(args.size),
            "views": args.views,
            "mvsnet": [str(p) for p in args.mvsnet],
        }
        trainer = Trainer(args.run_dir, train, val, settings, init_weights=args.init, metadata=metadata)
        metrics = trainer.run(progress=not args.no_progress)
        if args.export is not None:
            model = load_model(args.run_dir / "checkpoint.pt")
            save_checkpoint(args.export, model, metadata={**metadata, "step": trainer.step, "validation": metrics})
            LOG.info("exported weights to %s", args.export)
    except ZipMVSError as exc:
        return fail(str(exc))
    except KeyboardInterrupt:
        LOG.warning("interrupted; the last checkpoint in %s can be resumed", args.run_dir)
        return 130
    if metrics:
        print(f"validation abs_rel {metrics['abs_rel']:.4f}  within 2% {100 * metrics['within_2pct']:.1f}%")
    return 0


__all__ = ["main", "build_parser"]
