"""The Ray actor of ``--ray``: one network per process, one reference view per call.

:class:`DepthWorker` is a plain class; :mod:`.scheduler` turns it into an actor with
``ray.remote(DepthWorker).options(num_cpus=..., num_gpus=...)``, so this module needs no Ray.
"""
from __future__ import annotations

import os
import socket
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from zipmvs_ros.core.frame import Frame
from zipmvs_ros.offline import ViewEstimate, estimate_view


@dataclass(frozen=True)
class WorkerSettings:
    """How each actor builds its estimator.

    Attributes:
        weights: checkpoint path (None: the shipped weights); must exist where the actor runs.
        device: torch device of the actor.
        threads: torch CPU threads of the actor.
        max_memory_mb, inference_hw, max_dim: as ``DepthEstimator.from_weights`` takes them.
        memory: peak-memory mode ("auto", "all", "first", "off"); "first" is per actor.
    """

    weights: Path | None
    device: str
    threads: int
    max_memory_mb: float | None
    inference_hw: tuple[int, int] | None
    max_dim: int | None
    memory: str


@dataclass(frozen=True)
class ViewTask:
    """One reference view to estimate.

    Attributes:
        job: position of its input in the run.
        index: frame index of the reference in that input.
        name: its output id.
        sources: frame indices of its sources, best first.
        depth_range: (d_min, d_max) of the reference.
    """

    job: int
    index: int
    name: str
    sources: tuple[int, ...]
    depth_range: tuple[float, float]


class DepthWorker:
    """Loads the network once; :meth:`estimate` runs it on one view."""

    def __init__(self, settings: WorkerSettings) -> None:
        # Before torch loads: sleeping OpenMP waits, and freed pages kept for the next forward.
        os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
        from zipmvs_ros.core.heap import retain_freed_memory
        from zipmvs_ros.tools.reconstruct import load_estimator

        import torch

        retain_freed_memory()
        torch.set_num_threads(settings.threads)
        self.estimator = load_estimator(settings.weights, settings.device, settings.max_memory_mb,
                                        settings.inference_hw, settings.max_dim)
        self.mode = settings.memory
        if self.mode == "auto":
            self.mode = "all" if self.estimator.device.type == "cuda" else "first"
        self.measured: dict[tuple[tuple[int, int], int], float | None] = {}
        self.views = 0
        self.busy_s = 0.0
        self.cpu_s = 0.0

    def estimate(self, task: ViewTask, ref: Frame, *sources: Frame) -> ViewEstimate:
        """Depth of ``task``'s reference ``ref`` from ``sources`` (the frames of ``task.sources``)."""
        t0, c0 = time.perf_counter(), time.process_time()
        view = estimate_view(self.estimator, task.index, ref, sources, task.sources, task.depth_range, self.mode,
                             self.measured)
        self.views += 1
        self.busy_s += time.perf_counter() - t0
        self.cpu_s += time.process_time() - c0
        return view

    def info(self) -> dict[str, Any]:
        """Where the actor runs and what it did: host, pid, device, threads, views, busy seconds and CPU
        seconds (all threads of the process) in forwards."""
        import torch

        return {"host": socket.gethostname(), "pid": os.getpid(), "device": str(self.estimator.device),
                "torch_threads": torch.get_num_threads(), "views": self.views, "busy_s": round(self.busy_s, 3),
                "cpu_s": round(self.cpu_s, 3)}



def fuse_and_write(prep: Any, views: list[ViewEstimate], args: Any, extra: dict[str, Any], started: float,
                   out_dir: Path) -> dict[str, Any]:
    """``--ray-fusion cluster``: one input's fusion and outputs, as a Ray task; returns its summary.

    ``started`` is the input's start on ``time.time`` (the task may run on another machine);
    ``out_dir`` must be reachable at the same path here.
    """
    from zipmvs_ros.offline import ResultDir
    from zipmvs_ros.tools.reconstruct import write_result

    with ResultDir(out_dir, overwrite=args.overwrite) as out:
        return write_result(out, prep, views, args, extra, started, clock=time.time)
