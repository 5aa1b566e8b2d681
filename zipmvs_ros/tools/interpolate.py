"""zipmvs-interpolate: pick the best interpolation between two checkpoints on validation.

For each alpha, the weights (1 - alpha) * A + alpha * B are built (training/weight_average.py),
BatchNorm statistics are re-estimated over --bn-recalibrate training batches, and the model is
scored on the validation sets zipmvs-train builds from the same data flags (synthetic validation
scenes, held-back Middlebury scenes, held-back 7-Scenes block). Every candidate is written to
RUN_DIR/alpha_<alpha>.pt, the scores to RUN_DIR/interpolation.json, and the best (mean
"within 2 %", the training run's selection score) is copied to --export. The network is built
with the first --b checkpoint's config (so a fine-tune's settings such as interval_cap apply to
every alpha); A's weights must fit that architecture.

Example (A = the starting weights, B = a fine-tuned run's best):
    zipmvs-interpolate --a zipmvs_ros/weights/zipmvs.pt --b runs/mixed/best.pt --alphas 0,0.5,1 \\
        --run-dir runs/interp --size 384x512 --crop 128x160 --middlebury DIR --sevenscenes DIR
With a run's data options from its config (flags given here override it):
    zipmvs-interpolate --config docs/training/crop192/config.yaml --run-dir runs/interp \
        --a zipmvs_ros/weights/zipmvs.pt --b runs/crop192/checkpoint.pt
"""
from __future__ import annotations

import argparse
import logging
import shutil
from pathlib import Path

import torch

from zipmvs_ros.errors import ConfigError, ZipMVSError
from zipmvs_ros.model.checkpoint import read_checkpoint, save_checkpoint
from zipmvs_ros.model.config import ZipMVSConfig
from zipmvs_ros.model.zipmvs import ZipMVS
from zipmvs_ros.tools import train as train_tool
from zipmvs_ros.tools.cli_common import fail, setup_logging, strict_json
from zipmvs_ros.tools.run_config import parse_with_config
from zipmvs_ros.training.trainer import (
    RECALIBRATION_SEED_OFFSET,
    TrainSettings,
    evaluate_dataset,
    make_loader,
    recalibrate_batchnorm,
    seed_everything,
    selection_score,
)
from zipmvs_ros.training.weight_average import average_states, interpolate_state

LOG = logging.getLogger("zipmvs.interpolate")


def build_parser() -> argparse.ArgumentParser:
    p = train_tool.build_parser()
    p.prog = "zipmvs-interpolate"
    p.description = __doc__
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.add_argument("--a", type=Path, required=True, help="first checkpoint (alpha = 0)")
    p.add_argument("--b", type=Path, required=True, nargs="+",
                   help="second checkpoint (alpha = 1); several: their uniform average (a weight soup)")
    p.add_argument("--alphas", default="0,0.25,0.5,0.75,1", help="comma-separated interpolation factors in [0, 1]")
    return p


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """The options; ``--config FILE`` (a zipmvs-train run config) supplies the data options of a
    run, the flags given here override them."""
    return parse_with_config(build_parser, argv, extras=(train_tool.INIT_WEIGHTS,)).options


def main(argv: list[str] | None = None) -> int:
    try:
        args = parse_args(argv)
    except ZipMVSError as exc:
        setup_logging()
        return fail(str(exc))
    setup_logging(args.verbose)
    try:
        alphas = [float(a) for a in args.alphas.split(",") if a.strip()]
    except ValueError:
        return fail(f"--alphas must be comma-separated numbers, got {args.alphas!r}")
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    try:
        if not alphas:
            raise ConfigError("give at least one alpha")
        data = train_tool.build_datasets(args)
        if not data.val:
            raise ConfigError("no validation set: give --val-scenes > 0, --middlebury or --sevenscenes")
        state_a = read_checkpoint(args.a)["state_dict"]
        payloads_b = [read_checkpoint(path) for path in args.b]
        state_b = average_states([payload["state_dict"] for payload in payloads_b])
        try:
            config = ZipMVSConfig.from_dict(payloads_b[0]["config"])
        except (ConfigError, TypeError) as exc:
            raise ConfigError(f"{args.b[0]} holds an invalid config: {exc}") from exc
        settings = TrainSettings(steps=1, batch_size=args.batch_size, workers=0, seed=args.seed,
                                 part_weights=tuple(data.weights) if len(data.weights) > 1 else ())
        device = torch.device(args.device)
        model = ZipMVS(config).to(device)
        args.run_dir.mkdir(parents=True, exist_ok=True)
        results: dict[str, dict] = {}
        best: tuple[float, Path] | None = None
        for alpha in alphas:
            try:
                model.load_state_dict(interpolate_state(state_a, state_b, alpha))
            except RuntimeError as exc:
                raise ConfigError(f"the checkpoints do not share one architecture ({args.b[0]}'s config): {exc}") from exc
            if args.bn_recalibrate > 0:
                seed_everything(args.seed)  # the same recalibration batches (crops, sources) for every alpha
                loader = make_loader(data.train, settings, 0, seed_offset=RECALIBRATION_SEED_OFFSET, workers=0)
                recalibrate_batchnorm(model, loader, args.bn_recalibrate, device)
            metrics = {name: evaluate_dataset(model, ds, device) for name, ds in data.val.items()}
            score = selection_score(metrics)
            path = args.run_dir / f"alpha_{alpha}.pt"
            save_checkpoint(path, model, metadata={"interpolation": {"a": str(args.a), "b": [str(b) for b in args.b], "alpha": alpha},
                                                           "validation": metrics, "selection_score": score})
            results[str(alpha)] = {"score": score, **metrics}
            LOG.info("alpha %.2f: score %.4f %s", alpha, score,
                     {k: round(v["within_2pct"], 3) for k, v in metrics.items()})
            if best is None or score > best[0]:
                best = (score, path)
        (args.run_dir / "interpolation.json").write_text(strict_json(results) + "\n")
        if args.export is not None and best is not None:
            shutil.copyfile(best[1], args.export)
            LOG.info("best alpha: %s (score %.4f) -> %s", best[1].name, best[0], args.export)
    except ZipMVSError as exc:
        return fail(str(exc))
    for alpha, r in results.items():
        print(f"alpha {alpha}: score {r['score']:.4f}  " + "  ".join(
            f"{k} {100 * v['within_2pct']:.1f} %" for k, v in r.items() if isinstance(v, dict)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())


__all__ = ["main", "build_parser"]
