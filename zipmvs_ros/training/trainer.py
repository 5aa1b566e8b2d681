"""Training loop: Adam, the scaled paper schedule, resumable checkpoints, logs, validation;
single-process or data-parallel over local processes (:mod:`training.data_parallel`)."""
from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import random
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import torch
from torch.utils.data import ConcatDataset, DataLoader, Dataset, RandomSampler

from zipmvs_ros.errors import CheckpointError, ConfigError
from zipmvs_ros.data.training_set import MixedBatchSampler
from zipmvs_ros.model.checkpoint import read_checkpoint, save_checkpoint, widen_input_channels
from zipmvs_ros.model.config import ZipMVSConfig
from zipmvs_ros.model.layers import batchnorm_layers, reestimated_statistics
from zipmvs_ros.model.zipmvs import ZipMVS
from zipmvs_ros.training import data_parallel
from zipmvs_ros.training.loss import LossWeights, zipmvs_loss
from zipmvs_ros.training.metrics import depth_metrics
from zipmvs_ros.training.schedule import PAPER_EPOCHS, learning_rate
from zipmvs_ros.training.weight_average import WeightEma

LOG = logging.getLogger(__name__)


@dataclass(frozen=True)
class TrainSettings:
    """Everything that defines a training run (written into the log and the checkpoint)."""

    steps: int = 2000
    batch_size: int = 2  # the global batch: split evenly over ``processes``
    processes: int = 1  # data-parallel training processes (tools/train.py --processes)
    lr: float = 1e-3
    seed: int = 0
    device: str = "cpu"
    threads: int = 0  # 0: leave torch's default
    workers: int = 1
    checkpoint_every: int = 100
    validate_every: int = 0  # 0: once per scaled epoch (steps / 24)
    grad_clip: float = 5.0
    #: with several training parts: the share of batches drawn from each (ConcatDataset order)
    part_weights: tuple[float, ...] = ()
    #: before each validation, re-estimate BatchNorm's running statistics over this many training
    #: batches (0: keep the running averages). With one source per batch the running averages
    #: follow whichever source came last; a fresh pooled estimate serves every source.
    bn_recalibration_batches: int = 0
    loss_weights: LossWeights = field(default_factory=LossWeights)
    #: > 0: keep an exponential moving average of the weights with this decay per step
    #: (:class:`training.weight_average.WeightEma`); validation scores it beside the raw weights and
    #: best.pt / best.json follow the average's score.
    ema_decay: float = 0.0
    #: keep every BatchNorm in inference mode while training: it normalises with the running
    #: statistics the run started from and leaves them unchanged (its scale and shift still train),
    #: so the network trained is the one that runs and is validated as it is saved.
    freeze_batchnorm: bool = False
    #: validate once before the first step (a step-0 record: the starting weights under the run's
    #: own validation, the reference its checkpoints are judged against; best.pt starts as them)
    validate_at_start: bool = False
    #: train only the parameters under these module names (dotted prefixes such as
    #: "regularizers.1" or "refine"); the rest keep the start's values. Empty: train everything.
    train_only: tuple[str, ...] = ()
    #: choose best.pt by the validation sets with these names only (the rest are still scored and
    #: logged, their mean beside it as "score_all"). Empty: every set. Leave out a set that a later
    #: evaluation reports, so that "best" is not chosen on the numbers it is judged by.
    select_on: tuple[str, ...] = ()

    def validate(self) -> None:
        if self.steps < 1 or self.batch_size < 1:
            raise ConfigError("steps and batch_size must be >= 1")
        if self.processes < 1 or self.batch_size % self.processes:
            raise ConfigError(f"batch size {self.batch_size} must split evenly over {self.processes} processes")
        if not self.lr > 0:
            raise ConfigError("lr must be positive")
        if not 0.0 <= self.ema_decay < 1.0:
            raise ConfigError(f"ema_decay must be in [0, 1) (0: off), got {self.ema_decay}")
        if self.freeze_batchnorm and self.bn_recalibration_batches > 0:
            raise ConfigError("freeze_batchnorm keeps the starting BatchNorm statistics: "
                              "bn_recalibration_batches must be 0 with it")


@contextlib.contextmanager
def rng_preserved() -> Iterator[None]:
    """Leave the global random generators (Python's, numpy's, torch's CPU and initialised CUDA
    ones) as they were: what runs inside (a validation's BatchNorm batches, their augmentation)
    does not shift the training stream that follows."""
    py_state, np_state, torch_state = random.getstate(), np.random.get_state(), torch.random.get_rng_state()
    cuda_states = torch.cuda.get_rng_state_all() if torch.cuda.is_available() and torch.cuda.is_initialized() else None
    try:
        yield
    finally:
        random.setstate(py_state)
        np.random.set_state(np_state)
        torch.random.set_rng_state(torch_state)
        if cuda_states is not None:
            torch.cuda.set_rng_state_all(cuda_states)


def seed_everything(seed: int) -> None:
    """Seed python, numpy and torch RNGs."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def _to_device(batch: dict[str, torch.Tensor], device: torch.device) -> dict[str, torch.Tensor]:
    return {k: v.to(device) for k, v in batch.items()}


def forward_batch(model: ZipMVS, batch: dict[str, torch.Tensor]) -> Any:
    """``model`` on a batched training-set dict (images, intrinsics, world_T_cam, depth range)."""
    return model(
        batch["images"], batch["intrinsics"], batch["world_T_cam"].double(), batch["depth_min"], batch["depth_max"]
    )


def evaluate_dataset(model: ZipMVS, dataset: Dataset, device: torch.device, conf_threshold: float = 0.5) -> dict[str, float]:
    """Pixel-weighted metrics of the refined depth over a dataset (eval mode, no grad); samples
    may differ in size and view count."""
    model.eval()
    preds, gts, confs = [], [], []
    with torch.inference_mode():
        for i in range(len(dataset)):  # type: ignore[arg-type]
            sample = dataset[i]
            batch = _to_device({k: v.unsqueeze(0) for k, v in sample.items()}, device)
            out = forward_batch(model, batch)
            preds.append(out.depth[0, 0].cpu().numpy())
            confs.append(out.confidence[0, 0].cpu().numpy())
            gt = sample["depth_gt"].numpy().copy()
            gt[~sample["mask"].numpy()] = np.nan
            gts.append(gt)
    # Samples may differ in size: pool their pixels (pixel-weighted metrics).
    flat = [np.concatenate([a.ravel() for a in arrays]) for arrays in (preds, gts, confs)]
    return depth_metrics(flat[0], flat[1], confidence=flat[2], conf_threshold=conf_threshold)


def _infinite(loader: DataLoader) -> Iterator[dict[str, torch.Tensor]]:
    # Never empty: make_loader refuses an empty set and draws a small one with replacement.
    while True:
        yield from loader


def _drop_records_after(log_path: Path, step: int) -> None:
    """Remove the records of steps after ``step`` from a JSON-lines log: a run stopped between two
    checkpoints logged steps it will train again when resumed. Rewritten atomically; a missing
    log is left missing."""
    if not log_path.is_file():
        return
    lines = log_path.read_text(encoding="utf-8").splitlines()
    kept = [line for line in lines if line.strip() and json.loads(line).get("step", 0) <= step]
    if len(kept) == len(lines):
        return
    tmp = log_path.with_suffix(log_path.suffix + ".tmp")
    tmp.write_text("".join(line + "\n" for line in kept), encoding="utf-8")
    os.replace(tmp, log_path)
    LOG.info("%s: dropped %d records after step %d (resumed there)", log_path.name, len(lines) - len(kept), step)


def selection_score(metrics: dict[str, dict[str, float]], select_on: tuple[str, ...] = ()) -> float:
    """The number the best weights are chosen by: mean "within 2 %" share over validation sets
    (only those named in ``select_on`` when it is not empty)."""
    values = [m["within_2pct"] for name, m in metrics.items()
              if (not select_on or name in select_on) and math.isfinite(m.get("within_2pct", float("nan")))]
    return float(np.mean(values)) if values else float("nan")


#: Added to the run's seed for the batches BatchNorm is recalibrated on (not the training stream).
RECALIBRATION_SEED_OFFSET = 7919
#: Times the rank, added to the run's seed for each data-parallel rank's batch stream.
RANK_SEED_OFFSET = 104729


def make_loader(dataset: Dataset, settings: TrainSettings, start_step: int, seed_offset: int = 0,
                workers: int | None = None) -> DataLoader:
    """The training batches from ``start_step`` on: one source per batch with
    ``settings.part_weights`` over a ConcatDataset (:class:`MixedBatchSampler`), else shuffled
    batches (drawn with replacement when the set is smaller than a batch); deterministic per
    (seed + seed_offset, start_step)."""
    s = settings
    n_workers = s.workers if workers is None else workers
    common: dict[str, Any] = {"num_workers": n_workers, "persistent_workers": n_workers > 0}
    seed = s.seed + seed_offset
    if isinstance(dataset, ConcatDataset) and s.part_weights:
        sizes = [len(d) for d in dataset.datasets]  # type: ignore[arg-type]
        sampler = MixedBatchSampler(sizes, s.part_weights, s.batch_size, seed=seed, start=start_step)
        return DataLoader(dataset, batch_sampler=sampler, **common)
    if len(dataset) == 0:  # type: ignore[arg-type]
        raise ConfigError("the training set is empty")
    gen = torch.Generator().manual_seed(seed + start_step)
    if len(dataset) < s.batch_size:  # type: ignore[arg-type]
        # Fewer samples than a batch (one scene to fine-tune on): draw with replacement; each draw
        # is its own random crop and augmentation, so repeats are not copies.
        sampler = RandomSampler(dataset, replacement=True, num_samples=s.batch_size, generator=gen)
        return DataLoader(dataset, batch_size=s.batch_size, sampler=sampler, drop_last=True, **common)
    return DataLoader(dataset, batch_size=s.batch_size, shuffle=True, drop_last=True, generator=gen, **common)


def select_trainable(model: torch.nn.Module, prefixes: tuple[str, ...]) -> list[torch.nn.Parameter]:
    """The parameters to train: those under the module names ``prefixes`` (all when empty); the
    others get ``requires_grad = False``.

    Raises:
        ConfigError: a prefix that names no parameter.
    """
    if not prefixes:
        return list(model.parameters())
    named = dict(model.named_parameters())

    def under(name: str, prefix: str) -> bool:
        return name == prefix or name.startswith(prefix + ".")

    unknown = [p for p in prefixes if not any(under(n, p) for n in named)]
    if unknown:
        modules = sorted({n.rsplit(".", 2)[0] for n in named})
        raise ConfigError(f"train_only names no parameters: {', '.join(unknown)} (modules: {', '.join(modules[:12])}, ...)")
    chosen = []
    for name, param in named.items():
        keep = any(under(name, p) for p in prefixes)
        param.requires_grad_(keep)
        if keep:
            chosen.append(param)
    return chosen


def _has_module(model: torch.nn.Module, path: str) -> bool:
    """Whether ``model`` has a submodule at dotted ``path``."""
    try:
        model.get_submodule(path)
    except AttributeError:
        return False
    return True


def set_training_mode(model: torch.nn.Module, freeze_batchnorm: bool) -> None:
    """``model.train()``; with ``freeze_batchnorm`` every BatchNorm then goes back to inference
    mode (running statistics used, not updated)."""
    model.train()
    if freeze_batchnorm:
        for norm in batchnorm_layers(model):
            norm.eval()


def recalibrate_batchnorm(model: ZipMVS, loader: DataLoader, batches: int, device: torch.device) -> None:
    """Replace every BatchNorm's running mean/variance by their average over the first
    ``batches`` batches of ``loader`` (forward only, training-mode statistics, no parameter
    change). With one source per batch the running averages follow whichever source came last;
    a fresh pooled estimate serves every source."""
    model.train()
    with reestimated_statistics(batchnorm_layers(model)), torch.no_grad():
        for i, batch in enumerate(loader):
            if i >= batches:
                break
            forward_batch(model, _to_device(batch, device))


class Trainer:
    """Runs and resumes a training job writing into ``run_dir``.

    Files (written by rank 0 alone in data-parallel runs): checkpoint.pt (resumable: weights,
    optimizer, step, the weight average when ``settings.ema_decay`` > 0), train_log.jsonl (one
    record per step with loss per level, averaged over the ranks), val_log.jsonl (validation
    metrics per validation set), best.pt and best.json (the weights with the best
    :func:`selection_score` so far, also copied to ``export_best`` when given), settings.json.

    ``val_set`` is one dataset or a dict of named datasets (samples may differ in size and view
    count between and within them: they are run one at a time).

    Inside a data-parallel group (``settings.processes`` ranks, see
    :func:`training.data_parallel.launch`) every rank builds a Trainer on the same run folder:
    each draws its own share of the global batch, gradients are averaged before every
    optimiser step, and rank 0 alone logs, checkpoints and validates.
    """

    def __init__(
        self,
        run_dir: str | Path,
        train_set: Dataset,
        val_set: Dataset | dict[str, Dataset] | None,
        settings: TrainSettings,
        model_config: ZipMVSConfig | None = None,
        init_weights: str | Path | None = None,
        metadata: dict[str, Any] | None = None,
        export_best: str | Path | None = None,
    ) -> None:
        settings.validate()
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.settings = settings
        self.train_set = train_set
        self.val_sets: dict[str, Dataset] = (
            {} if val_set is None else dict(val_set) if isinstance(val_set, dict) else {"validation": val_set}
        )
        unknown = sorted(set(settings.select_on) - set(self.val_sets))
        if unknown:
            raise ConfigError(f"select_on names {', '.join(unknown)}, which are not validation sets "
                              f"(the run has: {', '.join(self.val_sets) or 'none'})")
        self.export_best = None if export_best is None else Path(export_best)
        self.best_score = float("-inf")
        best_json = self.run_dir / "best.json"
        if best_json.is_file():
            self.best_score = float(json.loads(best_json.read_text())["score"])
        self.device = torch.device(settings.device)
        self.metadata = dict(metadata or {})
        self.rank, self.world = data_parallel.rank(), data_parallel.world_size()
        if self.world != settings.processes:
            raise ConfigError(f"settings ask for {settings.processes} processes, the group has {self.world}")
        if settings.threads > 0:
            torch.set_num_threads(settings.threads)
        seed_everything(settings.seed)
        self.model = ZipMVS(model_config or ZipMVSConfig()).to(self.device)
        trained = select_trainable(self.model, settings.train_only)
        self.optimizer = torch.optim.Adam(trained, lr=settings.lr)
        self.step = 0
        resumed_ema: dict[str, torch.Tensor] | None = None
        ckpt = self.run_dir / "checkpoint.pt"
        if ckpt.is_file():
            resumed_ema = self._resume(ckpt)
            if self.rank == 0:
                for name in ("train_log.jsonl", "val_log.jsonl"):
                    _drop_records_after(self.run_dir / name, self.step)
        elif init_weights is not None:
            self._initialise(init_weights)
        if self.world > 1:
            data_parallel.broadcast_parameters(self.model)
        self.ema: WeightEma | None = None
        if settings.ema_decay > 0:
            self.ema = WeightEma(self.model, settings.ema_decay)
            if resumed_ema is not None:
                self.ema.load_state_dict(resumed_ema)
            elif self.step > 0:
                LOG.warning("%s has no weight average: it starts again from the step-%d weights", ckpt, self.step)
        if self.rank == 0:
            (self.run_dir / "settings.json").write_text(json.dumps(
                {"settings": asdict(settings), "model": self.model.config.to_dict(), "metadata": self.metadata}, indent=2))

    def _initialise(self, path: str | Path) -> None:
        """Start from another run's weights. Parameters of blocks this config drops (e.g. GDS
        for an ablation) are ignored; a parameter the weights lack is an error. A convolution that
        reads more input channels here (``hypothesis_offsets``) gets zero weights on the new ones,
        so training starts from exactly the given network."""
        state = widen_input_channels(read_checkpoint(path)["state_dict"], self.model.state_dict())
        result = self.model.load_state_dict(state, strict=False)
        if result.missing_keys:
            raise CheckpointError(f"{path} lacks {len(result.missing_keys)} parameters of this model, e.g. {result.missing_keys[0]}")
        kept = [k for k in result.unexpected_keys if _has_module(self.model, k.rsplit(".", 1)[0])]
        if kept:
            raise CheckpointError(f"{path} has {len(kept)} parameters this model's layers lack, e.g. {kept[0]}: the "
                                  "weights were built with another architecture flag (e.g. coarse_feature_bias)")
        if result.unexpected_keys:
            LOG.info("initialising from %s without %d parameters of dropped blocks", path, len(result.unexpected_keys))
        LOG.info("initialised from %s", path)

    def _resume(self, path: Path) -> dict[str, torch.Tensor] | None:
        """Load weights, optimizer and step from ``path``; returns its weight average (None if it has none)."""
        payload = read_checkpoint(path)
        if ZipMVSConfig.from_dict(payload["config"]) != self.model.config:
            raise CheckpointError(f"{path} was trained with another model config; use a new run directory")
        self.model.load_state_dict(payload["state_dict"], strict=True)
        if "optimizer" in payload:
            self.optimizer.load_state_dict(payload["optimizer"])
        self.step = int(payload.get("step", 0))
        LOG.info("resumed %s at step %d", path, self.step)
        return payload.get("ema")

    def save(self, path: Path | None = None) -> Path:
        meta = {**self.metadata, "step": self.step, "settings": json.loads(json.dumps(asdict(self.settings)))}
        return save_checkpoint(
            path or self.run_dir / "checkpoint.pt",
            self.model,
            metadata=meta,
            extra={"optimizer": self.optimizer.state_dict(), "step": self.step,
                   **({"ema": self.ema.state_dict()} if self.ema is not None else {})},
        )

    def _loader(self) -> DataLoader:
        """This rank's batches: its share of the global batch, its own seeded stream (one process:
        the whole batch, the run's seed)."""
        per_rank = replace(self.settings, batch_size=self.settings.batch_size // self.world)
        return make_loader(self.train_set, per_rank, self.step, seed_offset=self.rank * RANK_SEED_OFFSET)

    def _check_in_sync(self) -> None:
        if self.world > 1 and not data_parallel.parameters_in_sync(self.model, tolerance=1e-6):
            raise data_parallel.DataParallelError(f"step {self.step}: the ranks' weights differ")

    def recalibrate_batchnorm(self, batches: int, model: ZipMVS | None = None) -> None:
        """Re-estimate BatchNorm statistics of ``model`` (default: the trained one) over ``batches``
        training batches drawn apart from the training stream: the same samples for every model at
        one step, their crops and augmentation drawn from the global RNG (see
        :func:`recalibrate_batchnorm`)."""
        loader = make_loader(self.train_set, self.settings, self.step, seed_offset=RECALIBRATION_SEED_OFFSET, workers=0)
        recalibrate_batchnorm(self.model if model is None else model, loader, batches, self.device)

    def _score(self, model: ZipMVS, label: str) -> dict[str, dict[str, float]]:
        """Every validation set's metrics of ``model`` (BatchNorm re-estimated first when asked)."""
        if self.settings.bn_recalibration_batches > 0:
            self.recalibrate_batchnorm(self.settings.bn_recalibration_batches, model)
        metrics = {name: evaluate_dataset(model, ds, self.device) for name, ds in self.val_sets.items()}
        for name, m in metrics.items():
            LOG.info("step %d %s%s: abs_rel %.4f within_2pct %.3f", self.step, name, label, m["abs_rel"], m["within_2pct"])
        return metrics

    def validate(self) -> dict[str, float]:
        """Score every validation set; keep the weights when the selection score improves. With a
        weight average the average is scored too and is what the record's metrics, the score and
        best.pt are of; the raw weights' metrics go under "raw" and "raw_score".

        Returns:
            the flat metrics of the first set plus "score" and "step".
        """
        metrics = self._score(self.model, "")
        record: dict[str, Any] = {"step": self.step}
        kept = self.model
        if self.ema is not None:
            record.update(raw_score=selection_score(metrics, self.settings.select_on), raw=metrics)
            metrics = self._score(self.ema.model, " (weight average)")
            kept = self.ema.model
        score = selection_score(metrics, self.settings.select_on)
        if self.settings.select_on:
            record["score_all"] = selection_score(metrics)
        record.update(score=score, **{name: m for name, m in metrics.items()})
        with open(self.run_dir / "val_log.jsonl", "a", encoding="utf-8") as vlog:
            vlog.write(json.dumps(record) + "\n")
        if math.isfinite(score) and score > self.best_score:
            self.best_score = score
            meta = {**self.metadata, "step": self.step, "validation": metrics, "selection_score": score}
            save_checkpoint(self.run_dir / "best.pt", kept, metadata=meta)
            if self.export_best is not None:
                save_checkpoint(self.export_best, kept, metadata=meta)
            (self.run_dir / "best.json").write_text(json.dumps(record, indent=2) + "\n")
            LOG.info("step %d: new best selection score %.4f", self.step, score)
        first = next(iter(metrics.values()))
        return {**first, "score": score, "step": self.step}

    def run(self, progress: bool = True) -> dict[str, float]:
        """Train until ``settings.steps``; returns the last validation metrics (or {})."""
        s = self.settings
        epoch_len = max(1, math.ceil(s.steps / PAPER_EPOCHS))
        val_every = s.validate_every or epoch_len
        loader = self._loader()
        bar = None
        lead = self.rank == 0
        if progress and lead:
            from tqdm import tqdm

            bar = tqdm(total=s.steps, initial=self.step, desc="train", unit="it", dynamic_ncols=True)
        last_val: dict[str, float] = {}
        if lead and self.val_sets and s.validate_at_start and self.step == 0:
            with rng_preserved():
                last_val = self.validate()
        batches = _infinite(loader)
        log_path = self.run_dir / "train_log.jsonl" if lead else Path(os.devnull)
        with open(log_path, "a", encoding="utf-8") as log:
            while self.step < s.steps:
                set_training_mode(self.model, s.freeze_batchnorm)
                lr = learning_rate(self.step, s.steps, s.lr)
                for group in self.optimizer.param_groups:
                    group["lr"] = lr
                batch = _to_device(next(batches), self.device)
                t0 = time.perf_counter()
                out = forward_batch(self.model, batch)
                loss, terms = zipmvs_loss(out, batch["depth_gt"], batch["mask"], s.loss_weights)
                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                loss_value = float(loss.detach())
                if self.world > 1:
                    values = torch.tensor([loss_value, *terms.values()], dtype=torch.float64)
                    averaged = data_parallel.average_gradients(self.model, values).tolist()  # type: ignore[union-attr]
                    loss_value, terms = averaged[0], dict(zip(terms, averaged[1:]))
                if s.grad_clip > 0:
                    torch.nn.utils.clip_grad_norm_(self.model.parameters(), s.grad_clip)
                self.optimizer.step()
                if self.ema is not None:
                    self.ema.update(self.model)
                self.step += 1
                record = {"step": self.step, "lr": lr, "loss": loss_value, "time_s": time.perf_counter() - t0, **terms}
                log.write(json.dumps(record) + "\n")
                log.flush()
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(loss=f"{record['loss']:.4f}", refined=f"{terms['refined']:.4f}")
                if self.step % s.checkpoint_every == 0 or self.step == s.steps:
                    self._check_in_sync()
                    if lead:
                        self.save()
                if lead and self.val_sets and (self.step % val_every == 0 or self.step == s.steps):
                    with rng_preserved():  # training continues as if no validation had run
                        last_val = self.validate()
        if bar is not None:
            bar.close()
        return last_val
