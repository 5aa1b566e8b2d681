"""zipmvs-train: train ZipMVS on synthetic scenes, real photographs (Middlebury 2014 stereo,
7-Scenes) and/or MVSNet-layout folders.

With --crop, every training sample is a random window of a full-size sample (synthetic scenes
rendered at --size, real photographs at their native size, both optionally rescaled by
--scale-range first), so the network sees inference-scale pixels; --mix sets the share of
batches drawn from each source (each batch comes from one source). Validation runs every
--validate-every steps on the synthetic validation scenes, the held-back Middlebury scenes and
the held-back 7-Scenes block; the weights with the best mean "within 2 %" are kept in
RUN_DIR/best.pt (and --export-best). --processes N trains data-parallel in N local processes
(each with --threads threads and --workers data workers, the batch split between them): on a
2-core CPU, 2 processes of 1 thread give more samples per second than 1 process of 2 threads.

A run is a config file: --config FILE reads every option from a YAML file (option names are
the long flags without '--'; flags on the command line override it), plus ``init-weights``:
the commit, path and sha256 of the starting weights, fetched with ``git show`` into --init
when that file is missing and checked against the hash either way (not needed, so not
fetched, when the run resumes a checkpoint). When the config's folder
holds a resumable checkpoint.pt (an unfinished run committed to the tree) and --run-dir has
none, the run folder is seeded from it. Every run writes its options to RUN_DIR/config.yaml;
running again with that file (or the same flags) resumes the run. The records of the shipped
weights are docs/training/<run>/config.yaml.

Examples (run from the repository root):
    zipmvs-train --config docs/training/crop192/config.yaml
    zipmvs-train --run-dir runs/mixed --steps 4000 --size 384x512 --crop 128x160 \
        --middlebury ../shared/data/middlebury_eval3_q --sevenscenes ../shared/data/sevenscenes_seq
"""
from __future__ import annotations

import argparse
import hashlib
import json
import logging
import lzma
import math
import shutil
import subprocess
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, NamedTuple

from torch.utils.data import ConcatDataset, Dataset

from zipmvs_ros.data import middlebury_stereo
from zipmvs_ros.data.augment import PhotometricAugment
from zipmvs_ros.data.sevenscenes import open_sequence, split_positions
from zipmvs_ros.data.synthetic import training_seeds
from zipmvs_ros.data.training_set import (
    CropAugmentDataset,
    MVSNetDataset,
    SevenScenesDataset,
    SyntheticMVSDataset,
    ViewSetDataset,
)
from zipmvs_ros.errors import ConfigError, ZipMVSError
from zipmvs_ros.model.checkpoint import load_model, read_checkpoint, save_checkpoint
from zipmvs_ros.model.config import ZipMVSConfig
from zipmvs_ros.tools.cli_common import fail, format_size, parse_size, setup_logging
from zipmvs_ros.tools.run_config import ParsedRun, dump_config, load_config, options_to_config, parse_with_config
from zipmvs_ros.training.data_parallel import launch
from zipmvs_ros.training.loss import DEPTH_TERMS, LossWeights
from zipmvs_ros.training.sample_cache import CachedDataset
from zipmvs_ros.training.trainer import Trainer, TrainSettings

LOG = logging.getLogger("zipmvs.train")
#: Validation scenes come from here: ordinary (non-held-out) seeds that training never draws
#: as long as --train-start + --train-scenes stays below it.
VALIDATION_SEED_START = 900_000
#: Middlebury scenes held back for validation (never trained on); no scene of a pair
#: (Piano/PianoL, Playtable/PlaytableP) is split across training and validation.
DEFAULT_MIDDLEBURY_VAL = "Adirondack,Pipes,Vintage"
SOURCES = ("synthetic", "middlebury", "sevenscenes", "mvsnet")
#: Config key (not an option) naming the starting weights: {commit, path, sha256}.
INIT_WEIGHTS = "init-weights"
#: Files of a run folder that make up its resumable state (train_log.jsonl may be committed
#: compressed, as train_log.jsonl.xz).
RUN_STATE_FILES = ("checkpoint.pt", "best.pt", "best.json", "train_log.jsonl", "val_log.jsonl")


def _parse_named_weights(text: str, names: tuple[str, ...], flag: str, what: str) -> dict[str, float]:
    """"a=0.3,b=2" -> {"a": 0.3, "b": 2.0}; names outside ``names`` and weights that are negative
    or not finite are refused with an argparse error naming ``flag``."""
    out: dict[str, float] = {}
    for part in filter(None, (p.strip() for p in text.split(","))):
        name, _, value = part.partition("=")
        if name not in names:
            raise argparse.ArgumentTypeError(f"unknown {what} {name!r} in {flag} (use {', '.join(names)})")
        try:
            out[name] = float(value)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(f"{flag} {part!r}: expected NAME=WEIGHT") from exc
        if not (out[name] >= 0 and math.isfinite(out[name])):
            raise argparse.ArgumentTypeError(f"{flag} {part!r}: weights must be finite and >= 0")
    return out


def parse_mix(text: str) -> dict[str, float]:
    """"synthetic=0.3,middlebury=0.35" -> {"synthetic": 0.3, "middlebury": 0.35}."""
    return _parse_named_weights(text, SOURCES, "--mix", "source")


def format_mix(mix: dict[str, float]) -> str:
    """{"synthetic": 0.5, "middlebury": 0.25} -> "synthetic=0.5,middlebury=0.25" (read by :func:`parse_mix`)."""
    return ",".join(f"{name}={weight!r}" for name, weight in mix.items())


def parse_prefixes(text: str) -> tuple[str, ...]:
    """"regularizers.1, refine" -> ("regularizers.1", "refine"); "" -> ()."""
    return tuple(part.strip() for part in text.split(",") if part.strip())


def format_prefixes(prefixes: tuple[str, ...]) -> str:
    """("regularizers.1", "refine") -> "regularizers.1,refine" (read by :func:`parse_prefixes`)."""
    return ",".join(prefixes)


def parse_loss_weights(text: str) -> dict[str, float]:
    """"refined=4,level3=0.25" -> {"refined": 4.0, "level3": 0.25} (terms of :data:`DEPTH_TERMS`)."""
    return _parse_named_weights(text, DEPTH_TERMS, "--loss-weights", "loss term")


#: How parsed values of this parser's own types are written into a config file.
FORMATTERS = {parse_size: format_size, parse_mix: format_mix, parse_loss_weights: format_mix,
              parse_prefixes: format_prefixes}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="zipmvs-train", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", type=Path, default=None,
                   help="YAML file of options (names: the long flags without '--'); flags given here override it")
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
    p.add_argument("--no-synthetic", action="store_true", help="no synthetic scenes (real and --mvsnet data only)")
    p.add_argument("--middlebury", type=Path, default=None, help="Middlebury 2014 stereo folder (MiddEval3 layout)")
    p.add_argument("--middlebury-val", default=DEFAULT_MIDDLEBURY_VAL,
                   help=f"comma-separated Middlebury scenes held back for validation (default {DEFAULT_MIDDLEBURY_VAL})")
    p.add_argument("--sevenscenes", type=Path, default=None, help="7-Scenes sequence folder")
    p.add_argument("--sevenscenes-val", type=int, default=8,
                   help="7-Scenes validation references, spread over the held-back last 20 %% (default 8)")
    p.add_argument("--crop", type=parse_size, default=None,
                   help="train on random HxW windows of full-size samples (synthetic rendered at --size)")
    p.add_argument("--scale-range", type=float, nargs=2, default=(1.0, 1.0), metavar=("LO", "HI"),
                   help="with --crop: rescale each sample by a factor in [LO, HI] before cropping")
    p.add_argument("--no-augment", action="store_true", help="no photometric augmentation")
    p.add_argument("--mix", type=parse_mix, default={},
                   help="share of batches per source, e.g. synthetic=0.3,middlebury=0.35,sevenscenes=0.35 "
                        "(default: proportional to size)")
    p.add_argument("--val-size", type=parse_size, default=None,
                   help="size of the synthetic validation scenes (default: --crop or --size)")
    p.add_argument("--validate-every", type=int, default=0, help="steps between validations (0: once per scaled epoch)")
    p.add_argument("--validate-start", action="store_true",
                   help="also validate the starting weights before the first step (a step-0 record to judge against)")
    p.add_argument("--no-gds", action="store_true", help="ablation: the network without GDS (use_gds=False)")
    p.add_argument("--ddr-spacing", choices=("adaptive", "fixed"), default="adaptive",
                   help="ablation: 'fixed' replaces DDR's learned spacing by a fixed uniform band")
    p.add_argument("--hypothesis-offsets", action="store_true",
                   help="levels 2 and 1: the regulariser also reads each hypothesis's offset from the centre "
                        "(ZipMVSConfig.hypothesis_offsets; with --init the new input channel starts at zero)")
    p.add_argument("--interval-cap", type=float, default=None, metavar="C",
                   help="levels 2 and 1: cap DDR's bracket term 1/d_min - 1/d_max at C times the image's mean inverse "
                        "centre depth (ZipMVSConfig.interval_cap; 0: the paper's unit; default: the --init "
                        "checkpoint's value, else 0)")
    p.add_argument("--interval-cap-px", type=float, default=None, metavar="P",
                   help="levels 2 and 1: cap DDR's bracket term per pixel at P input pixels of disparity in the most "
                        "sensitive source view (ZipMVSConfig.interval_cap_px; 0: off; default: the --init "
                        "checkpoint's value, else 0)")
    p.add_argument("--bn-recalibrate", type=int, default=0, metavar="N",
                   help="before each validation, re-estimate BatchNorm statistics over N training batches")
    p.add_argument("--train-only", type=parse_prefixes, default=(), metavar="MODULE,...",
                   help="train only the parameters under these module names, e.g. regularizers.1,refine (the rest "
                        "keep the start's values; default: everything)")
    p.add_argument("--select-on", type=parse_prefixes, default=(), metavar="SET,...",
                   help="choose best.pt by these validation sets only (synthetic, middlebury, sevenscenes; the "
                        "others are still scored and logged). Default: all. Leave out a set you will report, "
                        "e.g. --select-on synthetic,sevenscenes when zipmvs-eval's held-back Middlebury is the judge")
    p.add_argument("--freeze-batchnorm", action="store_true",
                   help="train with every BatchNorm in inference mode: the starting running statistics are used "
                        "and kept (fine-tuning; incompatible with --bn-recalibrate)")
    p.add_argument("--gds-choice-loss", action="store_true",
                   help="supervise GDS's best candidate per pixel and its direction choice (see training/loss.py)")
    p.add_argument("--slot-loss", type=float, default=0.0, metavar="W",
                   help="levels 2 and 1: weight of the cross-entropy of the hypothesis probabilities against GT's "
                        "two bracketing hypotheses (training/loss.py: slot_cross_entropy; 0: off)")
    p.add_argument("--loss-weights", type=parse_loss_weights, default={}, metavar="TERM=W,...",
                   help=f"weights of the depth terms ({', '.join(DEPTH_TERMS)}; unnamed ones keep "
                        "training/loss.py's defaults: level3 0.5, refined 2, speculative 0.5, the others 1)")
    p.add_argument("--fine-inlier-band", type=float, default=0.0, metavar="B",
                   help="level-1 and refined loss terms: leave out pixels with relative error >= B (a truncated L1; "
                        "training/loss.py LossWeights.fine_inlier_band; 0: off)")
    p.add_argument("--fine-reachable-only", action="store_true",
                   help="level-1 and refined loss terms: leave out pixels whose GT lies outside level 1's hypothesis "
                        "span, the coarse levels' errors level 1 cannot reach (training/loss.py "
                        "LossWeights.fine_reachable_only; combines with --fine-inlier-band)")
    p.add_argument("--ema-decay", type=float, default=0.0, metavar="D",
                   help="keep an exponential moving average of the weights (decay D per step, e.g. 0.99); "
                        "validation scores it beside the raw weights and best.pt is the average (0: off)")
    p.add_argument("--export-best", type=Path, default=None,
                   help="copy the best-validating weights here whenever they improve")
    p.add_argument("--cache-dir", type=Path, default=None, help="where rendered samples are kept (default RUN_DIR/cache)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads per process (0: default)")
    p.add_argument("--processes", type=int, default=1,
                   help="data-parallel training processes (local, gloo over loopback); --batch-size is split between them")
    p.add_argument("--workers", type=int, default=1, help="DataLoader worker processes")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--checkpoint-every", type=int, default=100)
    p.add_argument("--init", type=Path, default=None, help="start from these weights (fine-tuning)")
    p.add_argument("--export", type=Path, default=None, help="write the final weights (no optimizer state) here")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("-v", "--verbose", action="store_true")
    return p


def _wrap(ds: Dataset, args: argparse.Namespace) -> Dataset:
    if args.crop is None:
        return ds
    augment = None if args.no_augment else PhotometricAugment()
    return CropAugmentDataset(ds, args.crop, tuple(args.scale_range), augment)


class TrainingData(NamedTuple):
    """What :func:`build_datasets` makes: the training parts (concatenated when several), the
    named validation sets, and per part its source name and batch share (ConcatDataset order)."""

    train: Dataset
    val: dict[str, Dataset]
    weights: list[float]
    names: list[str]


def build_datasets(args: argparse.Namespace) -> TrainingData:
    """Training parts, validation sets and batch shares from the command line."""
    parts: list[tuple[str, Dataset]] = []
    val: dict[str, Dataset] = {}
    cache_dir = args.cache_dir or args.run_dir / "cache"
    val_hw = args.val_size or args.crop or args.size
    if not args.no_synthetic:
        seeds = training_seeds(args.train_scenes, args.train_start)
        if seeds[-1] >= VALIDATION_SEED_START:
            raise ZipMVSError(f"training seeds reach {seeds[-1]}, into the validation seeds from {VALIDATION_SEED_START}")
        synth = SyntheticMVSDataset(seeds, args.family, args.size, args.views)
        tag = f"{args.family}_{args.size[0]}x{args.size[1]}_v{args.views}_s{args.train_start}"
        parts.append(("synthetic", _wrap(CachedDataset(synth, cache_dir / tag), args)))
        if args.val_scenes > 0:
            val_seeds = training_seeds(args.val_scenes, VALIDATION_SEED_START)
            val["synthetic"] = CachedDataset(
                SyntheticMVSDataset(val_seeds, args.family, val_hw, args.views),
                cache_dir / f"val_{args.family}_{val_hw[0]}x{val_hw[1]}_v{args.views}",
            )
    if args.middlebury is not None:
        train_names, held = middlebury_split(args.middlebury, args.middlebury_val)
        if not train_names:
            raise ConfigError("every Middlebury scene is held back for validation")
        parts.append(("middlebury", _wrap(ViewSetDataset(middlebury_stereo.load_scenes(args.middlebury, train_names)), args)))
        if held:
            val["middlebury"] = ViewSetDataset(middlebury_stereo.load_scenes(args.middlebury, held), at_inference_size=True)
    if args.sevenscenes is not None:
        n_frames = len(open_sequence(args.sevenscenes).numbers)
        train_pos, val_pos = split_positions(n_frames)
        parts.append(("sevenscenes", _wrap(SevenScenesDataset(args.sevenscenes, train_pos, args.views, train=True), args)))
        if args.sevenscenes_val > 0:
            step = max(1, len(val_pos) // args.sevenscenes_val)
            val["sevenscenes"] = SevenScenesDataset(args.sevenscenes, val_pos[::step][: args.sevenscenes_val], args.views)
    for folder in args.mvsnet:
        parts.append(("mvsnet", _wrap(MVSNetDataset(folder, n_views=args.views, hw=args.size, train=True), args)))
    if not parts:
        raise ZipMVSError("no training data: drop --no-synthetic or give --middlebury, --sevenscenes or --mvsnet")
    unknown = set(args.mix) - {name for name, _ in parts}
    if unknown:
        raise ConfigError(f"--mix names sources without data: {', '.join(sorted(unknown))}")
    weights = [args.mix.get(name, 0.0) if args.mix else float(len(ds)) for name, ds in parts]  # type: ignore[arg-type]
    if sum(weights) <= 0:
        raise ConfigError("--mix gives every source weight 0")
    datasets = [ds for _, ds in parts]
    train = datasets[0] if len(datasets) == 1 else ConcatDataset(datasets)
    return TrainingData(train, val, weights, [name for name, _ in parts])


def _settings(args: argparse.Namespace, data: TrainingData) -> TrainSettings:
    return TrainSettings(
        steps=args.steps,
        batch_size=args.batch_size,
        processes=args.processes,
        lr=args.lr,
        seed=args.seed,
        device=args.device,
        threads=args.threads,
        workers=args.workers,
        checkpoint_every=args.checkpoint_every,
        validate_every=args.validate_every,
        validate_at_start=args.validate_start,
        bn_recalibration_batches=args.bn_recalibrate,
        freeze_batchnorm=args.freeze_batchnorm,
        train_only=tuple(args.train_only),
        select_on=tuple(args.select_on),
        ema_decay=args.ema_decay,
        loss_weights=_loss_weights(args),
        part_weights=tuple(data.weights) if isinstance(data.train, ConcatDataset) else (),
    )


def _loss_weights(args: argparse.Namespace) -> LossWeights:
    """The loss weights the flags ask for (--gds-choice-loss, --slot-loss, --loss-weights)."""
    if args.slot_loss < 0 or not math.isfinite(args.slot_loss):
        raise ConfigError(f"--slot-loss must be a finite weight >= 0, got {args.slot_loss}")
    gds = {"speculative_best": 0.5, "speculative_choice": 0.1} if args.gds_choice_loss else {}
    if not 0.0 <= args.fine_inlier_band < math.inf:
        raise ConfigError(f"--fine-inlier-band must be a finite share >= 0 (0: off), got {args.fine_inlier_band}")
    return LossWeights(**gds, slot2=args.slot_loss, slot1=args.slot_loss, fine_inlier_band=args.fine_inlier_band,
                       fine_reachable_only=args.fine_reachable_only, **args.loss_weights)


def _metadata(args: argparse.Namespace, data: TrainingData) -> dict:
    return {
        "data": [name for name in SOURCES if name in data.names],
        "mix": dict(zip(data.names, data.weights)),
        "crop": list(args.crop) if args.crop else None,
        "middlebury_val": args.middlebury_val if args.middlebury else None,
        "family": args.family,
        "train_scenes": args.train_scenes,
        "train_size": list(args.size),
        "views": args.views,
        "gds_choice_loss": bool(args.gds_choice_loss),
        "mvsnet": [str(p) for p in args.mvsnet],
        "processes": args.processes,
    }


def middlebury_split(root: Path, held_back: str) -> tuple[list[str], list[str]]:
    """(training, held-back) Middlebury scene names under ``root``; ``held_back`` is the
    comma-separated --middlebury-val list."""
    held = [n for n in held_back.split(",") if n]
    return [p.name for p in middlebury_stereo.scene_folders(root) if p.name not in held], held


def _inherited_config(args: argparse.Namespace) -> dict[str, float | bool]:
    """Config fields weights carry into a fine-tune: interval_cap and interval_cap_px, each
    from its flag when given, else the --init checkpoint's value (weights that carry a cap keep
    it when fine-tuned), else 0; coarse_feature_bias from the --init checkpoint (its out3 bias is
    a parameter of those weights: zipmvs-centre-features --levels 3), else off."""
    init = read_checkpoint(args.init)["config"] if args.init is not None and Path(args.init).is_file() else {}
    flags = {"interval_cap": args.interval_cap, "interval_cap_px": args.interval_cap_px}
    fields: dict[str, float | bool] = {name: float(flag if flag is not None else init.get(name, 0.0))
                                       for name, flag in flags.items()}
    fields["coarse_feature_bias"] = bool(init.get("coarse_feature_bias", False))
    return fields


def _train(args: argparse.Namespace, data: TrainingData) -> dict[str, float]:
    """Build the Trainer for these arguments (in this process) and run it; returns the last
    validation metrics (empty on data-parallel ranks other than 0)."""
    config = ZipMVSConfig(use_gds=not args.no_gds, ddr_spacing=args.ddr_spacing,
                          hypothesis_offsets=args.hypothesis_offsets, **_inherited_config(args))
    trainer = Trainer(args.run_dir, data.train, data.val or None, _settings(args, data), model_config=config,
                      init_weights=args.init, metadata=_metadata(args, data), export_best=args.export_best)
    return trainer.run(progress=not args.no_progress)


def train_rank(rank: int, args: argparse.Namespace) -> None:
    """One data-parallel rank (runs in a spawned process): rebuild the data (the parent has
    rendered every cache already) and train; only rank 0 logs below WARNING."""
    if rank == 0:
        setup_logging(args.verbose)
    else:
        logging.basicConfig(level=logging.WARNING, format=f"rank {rank} %(levelname)s %(name)s: %(message)s")
    _train(args, build_datasets(args))


def _last_validation(run_dir: Path) -> dict[str, float]:
    path = run_dir / "val_log.jsonl"
    lines = path.read_text().strip().splitlines() if path.is_file() else []
    if not lines:
        return {}
    record = json.loads(lines[-1])
    first = next((v for v in record.values() if isinstance(v, dict)), {})
    return {**first, "score": record.get("score"), "step": record.get("step")}


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def fetch_init_weights(init: Path | None, spec: Any, repo: Path) -> None:
    """Put the weights named by a config's ``init-weights`` ({commit, path, sha256}) at ``init``
    (``git show COMMIT:PATH`` in ``repo`` when the file is missing) and check their sha256."""
    if not isinstance(spec, dict) or set(spec) - {"commit", "path", "sha256"} or "sha256" not in spec:
        raise ConfigError(f"{INIT_WEIGHTS} must be a mapping with sha256 (and commit, path), got {spec!r}")
    if init is None:
        raise ConfigError(f"{INIT_WEIGHTS} is given but init is not: set init to the file that holds them")
    if not init.is_file():
        if not spec.get("commit") or not spec.get("path"):
            raise ConfigError(f"{init} is missing and {INIT_WEIGHTS} names no commit and path to get it from")
        ref = f"{spec['commit']}:{spec['path']}"
        try:
            shown = subprocess.run(["git", "-C", str(repo), "show", ref], capture_output=True, check=False)
        except OSError as exc:
            raise ConfigError(f"cannot run git to get the initial weights {ref}: {exc}") from exc
        if shown.returncode != 0:
            raise ConfigError(f"git show {ref} failed ({shown.stderr.decode(errors='replace').strip()}); "
                              f"fetch that commit (git fetch --unshallow) or put the weights at {init}")
        init.parent.mkdir(parents=True, exist_ok=True)
        tmp = init.with_name(init.name + ".tmp")
        tmp.write_bytes(shown.stdout)
        tmp.replace(init)
        LOG.info("initial weights %s written to %s", ref, init)
    digest = _sha256(init)
    if digest != str(spec["sha256"]).lower():
        raise ConfigError(f"{init} has sha256 {digest}, the config names {spec['sha256']} "
                          f"({spec.get('commit', '?')}:{spec.get('path', '?')}); remove the file to fetch it again")


def seed_from_committed_state(config_dir: Path, run_dir: Path) -> bool:
    """Copy an unfinished run's committed state (checkpoint.pt beside its config) into a run
    folder that has no checkpoint yet; a compressed train_log.jsonl.xz is unpacked. Returns
    whether anything was copied."""
    if not (config_dir / "checkpoint.pt").is_file() or (run_dir / "checkpoint.pt").exists():
        return False
    if config_dir.resolve() == run_dir.resolve():
        return False
    run_dir.mkdir(parents=True, exist_ok=True)
    for name in RUN_STATE_FILES:
        src = config_dir / name
        if src.is_file():
            shutil.copyfile(src, run_dir / name)
        elif name.endswith(".jsonl") and (config_dir / f"{name}.xz").is_file():
            (run_dir / name).write_bytes(lzma.decompress((config_dir / f"{name}.xz").read_bytes()))
    LOG.info("resuming from the state committed in %s", config_dir)
    return True


def write_run_config(run: ParsedRun) -> Path:
    """RUN_DIR/config.yaml: every option as this run uses it (and the file's ``init-weights``);
    a changed option of an earlier start in the same folder is logged."""
    args = run.options
    mapping = {**options_to_config(build_parser(), args, FORMATTERS), **run.extras}
    target = Path(args.run_dir) / "config.yaml"
    if target.is_file():
        try:
            before = load_config(target)
        except ConfigError:
            before = {}
        changed = sorted(k for k in mapping if k in before and before[k] != mapping[k])
        if changed:
            LOG.warning("options changed since the last start of %s: %s", args.run_dir,
                        ", ".join(f"{k} {before[k]!r} -> {mapping[k]!r}" for k in changed))
    stamp = datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    header = (f"zipmvs-train options of this run (last started {stamp}"
              + (f" from {run.path}" if run.path else "") + "). Resume: zipmvs-train --config THIS_FILE")
    target.parent.mkdir(parents=True, exist_ok=True)
    target.write_text(dump_config(mapping, header), encoding="utf-8")
    return target


def parse_run(argv: list[str] | None = None) -> ParsedRun:
    """The run's options from the command line and its --config file (see the module doc)."""
    return parse_with_config(build_parser, argv, extras=(INIT_WEIGHTS,))


def main(argv: list[str] | None = None) -> int:
    try:
        run = parse_run(argv)
    except ZipMVSError as exc:
        setup_logging()
        return fail(str(exc))
    args = run.options
    setup_logging(args.verbose)
    try:
        if run.path is not None:
            seed_from_committed_state(run.path.parent, args.run_dir)
            resuming = (Path(args.run_dir) / "checkpoint.pt").is_file()  # the initial weights are not read then
            if INIT_WEIGHTS in run.extras and not resuming:
                fetch_init_weights(args.init, run.extras[INIT_WEIGHTS], run.path.parent)
        write_run_config(run)
        data = build_datasets(args)  # in the parent too: caches are rendered once, before any rank starts
        settings = _settings(args, data)
        settings.validate()
        if args.processes > 1:
            launch(train_rank, args.processes, (args,))
            metrics = _last_validation(args.run_dir)
        else:
            metrics = _train(args, data)
        if args.export is not None:
            model = load_model(args.run_dir / "checkpoint.pt")
            step = int(read_checkpoint(args.run_dir / "checkpoint.pt").get("step", 0))
            save_checkpoint(args.export, model, metadata={**_metadata(args, data), "step": step, "validation": metrics})
            LOG.info("exported weights to %s", args.export)
    except ZipMVSError as exc:
        return fail(str(exc))
    except KeyboardInterrupt:
        LOG.warning("interrupted; the last checkpoint in %s can be resumed", args.run_dir)
        return 130
    if metrics:
        print(f"validation abs_rel {metrics['abs_rel']:.4f}  within 2% {100 * metrics['within_2pct']:.1f}%")
    return 0


__all__ = ["main", "build_parser", "build_datasets", "parse_run", "train_rank", "FORMATTERS"]

if __name__ == "__main__":
    raise SystemExit(main())
