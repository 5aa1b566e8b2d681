"""Data-parallel training over several local processes (one CPU core each, gloo over loopback).

On the project's 2-core CPU one training process with two torch threads is no faster than with
one (the step is bound by memory traffic, not by arithmetic), while two processes with one
thread each nearly double the samples per second. This module gives a training loop that:

- starts ``world`` processes (:func:`launch`) that meet through a file in a private folder
  (no TCP rendezvous port) and talk over the loopback interface only;
- keeps every process's weights identical: rank 0's are broadcast at start
  (:func:`broadcast_parameters`), then each step all ranks apply the same averaged gradient
  (:func:`average_gradients`) with the same optimiser; :func:`parameters_in_sync` checks it.

Each rank draws its own batches (the global batch is split between ranks), so the averaged
gradient is that of the global batch's mean loss whenever the per-rank losses weigh their
samples equally; BatchNorm's batch statistics are per rank, as on multi-GPU training without
synchronised BatchNorm.
"""
from __future__ import annotations

import logging
import os
import sys
import tempfile
from datetime import timedelta
from pathlib import Path
from typing import Any, Callable

import torch
import torch.distributed as dist

from zipmvs_ros.errors import ConfigError, ZipMVSError

LOG = logging.getLogger(__name__)

#: gloo binds here unless the caller chose an interface: training traffic never leaves the machine.
LOOPBACK_INTERFACE = "lo"
#: a validation on rank 0 keeps the other ranks waiting in their next all-reduce.
COLLECTIVE_TIMEOUT = timedelta(hours=2)


class DataParallelError(ZipMVSError):
    """A rank failed or the ranks' weights drifted apart."""


def world_size() -> int:
    """Number of processes in the current group (1 outside one)."""
    return dist.get_world_size() if dist.is_available() and dist.is_initialized() else 1


def rank() -> int:
    """This process's rank (0 outside a group)."""
    return dist.get_rank() if dist.is_available() and dist.is_initialized() else 0


def init_group(rank_id: int, world: int, rendezvous: Path) -> None:
    """Join the gloo group of ``world`` local processes meeting through file ``rendezvous``."""
    os.environ.setdefault("GLOO_SOCKET_IFNAME", LOOPBACK_INTERFACE)
    dist.init_process_group("gloo", init_method=f"file://{rendezvous}", rank=rank_id, world_size=world,
                            timeout=COLLECTIVE_TIMEOUT)


def broadcast_parameters(model: torch.nn.Module) -> None:
    """Copy rank 0's parameters and buffers to every rank."""
    for tensor in [*model.parameters(), *model.buffers()]:
        dist.broadcast(tensor.data, src=0)


def average_gradients(model: torch.nn.Module, scalars: torch.Tensor | None = None) -> torch.Tensor | None:
    """Replace every parameter's gradient by its mean over the ranks, in one all-reduce.

    A parameter without a gradient on some rank (a branch the batch did not use) counts as a
    zero gradient there and gets the averaged one everywhere.

    Args:
        scalars: (K,) float values to average alongside (e.g. the loss terms for the log).
    Returns:
        the averaged ``scalars`` (None when none were given).
    """
    params = [p for p in model.parameters() if p.requires_grad]
    pieces = [p.grad.reshape(-1) if p.grad is not None else torch.zeros(p.numel(), dtype=p.dtype, device=p.device)
              for p in params]
    if scalars is not None:
        pieces.append(scalars.detach().reshape(-1).to(pieces[0].dtype))
    flat = torch.cat(pieces)
    dist.all_reduce(flat, op=dist.ReduceOp.SUM)
    flat /= dist.get_world_size()
    offset = 0
    for p in params:
        n = p.numel()
        p.grad = flat[offset:offset + n].view_as(p).clone()
        offset += n
    return flat[offset:].clone() if scalars is not None else None


def parameters_in_sync(model: torch.nn.Module, tolerance: float = 0.0) -> bool:
    """True when every rank holds the same parameters (compared through per-rank checksums)."""
    with torch.no_grad():
        checksum = torch.stack([p.double().sum() for p in model.parameters()]).sum().reshape(1)
        lo, hi = checksum.clone(), checksum.clone()
        dist.all_reduce(lo, op=dist.ReduceOp.MIN)
        dist.all_reduce(hi, op=dist.ReduceOp.MAX)
    return float(hi - lo) <= tolerance * max(1.0, abs(float(checksum)))


def _entry(rank_id: int, world: int, rendezvous: str, fn: Callable[..., Any], args: tuple) -> None:
    init_group(rank_id, world, Path(rendezvous))
    try:
        fn(rank_id, *args)
        dist.barrier()  # the ranks leave together
    finally:
        dist.destroy_process_group()
    # gloo's worker threads may still be releasing their last work (tensors with Python
    # references) while the interpreter finalises; that decref takes the GIL of a dying
    # interpreter and the process aborts (std::terminate, seen in ~1 of 10 two-rank runs). The
    # rank's work is written and logged: leave without finalising.
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


def launch(fn: Callable[..., Any], world: int, args: tuple = ()) -> None:
    """Run ``fn(rank, *args)`` in ``world`` fresh processes joined in one group; wait for all.

    ``fn`` must be importable by name (a module-level function): the processes are spawned,
    not forked, so no OpenMP pool or open file of the caller is inherited.

    Raises:
        ConfigError: ``world`` < 2.
        DataParallelError: a rank raised or died (its error is in its log output).
    """
    import torch.multiprocessing as mp

    if world < 2:
        raise ConfigError(f"data-parallel training needs >= 2 processes, got {world}")
    with tempfile.TemporaryDirectory(prefix="zipmvs_ddp_") as folder:
        rendezvous = str(Path(folder) / "rendezvous")
        try:
            mp.start_processes(_entry, args=(world, rendezvous, fn, args), nprocs=world, join=True,
                               start_method="spawn")
        except mp.ProcessRaisedException as exc:
            raise DataParallelError(f"a training process failed: {exc}") from exc
        except mp.ProcessExitedException as exc:
            raise DataParallelError(f"a training process died: {exc}") from exc
