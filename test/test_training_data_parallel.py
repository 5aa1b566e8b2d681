"""Data-parallel training: two local processes compute the gradient of the global batch, stay in
sync, and zipmvs-train --processes 2 trains, logs once, validates and resumes."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from zipmvs_ros.data.synthetic import make_sample
from zipmvs_ros.data.training_set import frames_to_item
from zipmvs_ros.errors import ConfigError
from zipmvs_ros.model.zipmvs import ZipMVS
from zipmvs_ros.training import data_parallel
from zipmvs_ros.training.loss import LossWeights, zipmvs_loss
from zipmvs_ros.training.trainer import TrainSettings

WEIGHTS = LossWeights(speculative_best=0.5, speculative_choice=0.1)


def _batch(seeds: list[int]) -> dict[str, torch.Tensor]:
    """Samples with GT on every pixel (invalid pixels filled with the median), so the mean loss
    of a batch is the mean of its samples' losses."""
    items = []
    for seed in seeds:
        s = make_sample(seed, "object", (48, 64), 3)
        item = frames_to_item(s.frames, s.depth_min, s.depth_max)
        gt = item["depth_gt"]
        item["depth_gt"] = torch.where(gt > 0, gt, gt[gt > 0].median())
        item["mask"] = torch.ones_like(item["mask"])
        items.append(item)
    return {k: torch.stack([it[k] for it in items]) for k in items[0]}


def _model() -> ZipMVS:
    torch.manual_seed(0)
    model = ZipMVS()
    model.train()
    for m in model.modules():  # batch statistics would couple the samples of a batch
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.eval()
    return model


def _gradients(model: ZipMVS, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    out = model(batch["images"], batch["intrinsics"], batch["world_T_cam"].double(), batch["depth_min"], batch["depth_max"])
    loss, _ = zipmvs_loss(out, batch["depth_gt"], batch["mask"], WEIGHTS)
    loss.backward()
    return {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}


def grad_rank(rank: int, out: str) -> None:
    """Rank ``rank`` takes sample ``rank``; rank 0 saves the averaged gradients."""
    torch.set_num_threads(1)
    model = _model()
    if rank == 1:  # a different start: broadcast_parameters must replace it with rank 0's
        with torch.no_grad():
            next(model.parameters()).add_(1.0)
    data_parallel.broadcast_parameters(model)
    _gradients(model, _batch([11 + rank]))
    data_parallel.average_gradients(model)
    assert data_parallel.parameters_in_sync(model)
    if rank == 0:
        torch.save({n: p.grad for n, p in model.named_parameters() if p.grad is not None}, out)


def test_averaged_gradients_equal_the_global_batch_gradient(tmp_path: Path) -> None:
    torch.set_num_threads(1)
    out = tmp_path / "grads.pt"
    data_parallel.launch(grad_rank, 2, (str(out),))
    averaged = torch.load(out)
    whole = _gradients(_model(), _batch([11, 12]))
    assert set(averaged) == set(whole)
    # Float sums in another order: each tensor agrees to 1e-4 of its own norm plus a rounding
    # floor of 1e-7 of the largest gradient norm. The floor matters for gradients that are sums
    # with heavy cancellation (a BatchNorm bias behind a residual sum): their rounding error
    # follows the size of the terms, not of the result (measured on an AMD EPYC: 1.1e-7 on a
    # norm of 1e-3, largest norm ~9). A wrong average (a sum, one rank's gradient) is off by
    # the order of the norm itself. Tensors whose gradient is zero up to rounding (a softmax's
    # bias; zero-initialised last layers) agree in absolute terms.
    scale = max(float(g.norm()) for g in whole.values())
    checked = 0
    for name, g in whole.items():
        diff = float((averaged[name] - g).norm())
        if float(g.norm()) > 1e-6 * scale:
            assert diff <= 1e-4 * float(g.norm()) + 1e-7 * scale, (name, diff, float(g.norm()))
            checked += 1
        else:
            assert diff <= 1e-7 * scale, (name, diff)
    assert checked > 0.5 * len(whole)


def test_settings_refuse_a_batch_that_does_not_split() -> None:
    with pytest.raises(ConfigError, match="split evenly"):
        TrainSettings(batch_size=3, processes=2).validate()
    with pytest.raises(ConfigError, match=">= 2 processes"):
        data_parallel.launch(grad_rank, 1)


def _train(run_dir: Path, steps: int) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "zipmvs_ros.tools.train", "--run-dir", str(run_dir), "--steps", str(steps),
           "--processes", "2", "--batch-size", "2", "--size", "48x64", "--views", "3", "--family", "object",
           "--train-scenes", "4", "--val-scenes", "1", "--workers", "0", "--threads", "1",
           "--checkpoint-every", "1", "--validate-every", "2", "--no-progress"]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=600)


def test_train_with_two_processes_logs_once_and_resumes(tmp_path: Path) -> None:
    run = tmp_path / "run"
    first = _train(run, 3)
    assert first.returncode == 0, first.stderr[-3000:]
    steps = [json.loads(line)["step"] for line in (run / "train_log.jsonl").read_text().splitlines()]
    assert steps == [1, 2, 3]  # rank 0 alone writes the log
    assert [json.loads(line)["step"] for line in (run / "val_log.jsonl").read_text().splitlines()] == [2, 3]
    assert json.loads((run / "settings.json").read_text())["settings"]["processes"] == 2
    # Resume from the run's own config file (every option as run), one flag overriding it.
    again = subprocess.run([sys.executable, "-m", "zipmvs_ros.tools.train", "--config", str(run / "config.yaml"),
                            "--steps", "4"], capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stderr[-3000:]
    assert "resumed" in again.stderr and "steps 3 -> 4" in again.stderr
    steps = [json.loads(line)["step"] for line in (run / "train_log.jsonl").read_text().splitlines()]
    assert steps == [1, 2, 3, 4]


@pytest.mark.parametrize("processes", [1, 2])
def test_bench_train_times_single_and_data_parallel_steps(processes: int, tmp_path: Path) -> None:
    out = tmp_path / "bench.json"
    proc = subprocess.run([sys.executable, "-m", "zipmvs_ros.tools.bench_train", "--size", "32x48", "--batch-size", "2",
                           "--views", "3", "--steps", "2", "--warmup", "0", "--processes", str(processes),
                           "--json", str(out)], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(out.read_text())
    assert result["processes"] == processes and result["batch_size"] == 2
    assert result["samples_per_s"] == pytest.approx(2 / result["step_s_median"])
    assert result["step_s_min"] <= result["step_s_median"]
