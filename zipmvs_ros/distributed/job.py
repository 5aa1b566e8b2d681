"""``zipmvs-reconstruct --ray``: many inputs, their views on Ray actors, fusion in the driver.

The driver loads every input (a bad one is reported and skipped before any network runs), starts
the actor pool (:mod:`.scheduler`), puts each frame into Ray's object store once, and schedules
all reference views of all inputs with their sources. Each finished view is written at once as
an atomic per-view file (:mod:`.view_store`); when an input's last view arrives the driver fuses
its depth maps (in a thread beside the scheduling loop, so the actors keep working) and writes the
same outputs as the single-process run through the same code
(:func:`zipmvs_ros.tools.reconstruct.write_result`). ``<out>/run_summary.json`` describes the run:
inputs and their status, views, failures, retries, wall time, per-worker throughput, driver time.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any, Callable

from zipmvs_ros.core.atomic_io import atomic_write_bytes
from zipmvs_ros.distributed.cluster import connect, parse_spec
from zipmvs_ros.distributed.scheduler import Scheduler, WorkerSlot
from zipmvs_ros.distributed.view_store import VIEW_DIR, ViewStore
from zipmvs_ros.distributed.worker import ViewTask, WorkerSettings
from zipmvs_ros.errors import DistributedError, ZipMVSError
from zipmvs_ros.offline import SUMMARY, ResultDir, ViewEstimate, view_sources
from zipmvs_ros.tools import reconstruct as cli

LOG = logging.getLogger(__name__)

RUN_SUMMARY = "run_summary.json"
ResultHook = Callable[[ViewTask, ViewEstimate, WorkerSlot], None]


@dataclass
class InputJob:
    """One INPUT of the run and how far it got.

    Attributes:
        position: its place among the inputs.
        path, out: the INPUT and its output folder.
        status: "running", "done", "failed" or "complete" (an earlier run's result, with --resume).
        error: why it failed.
        prep: the loaded input (None when loading failed).
        store: its per-view files.
        views: finished views by id (resumed ones included).
        resumed: views taken from an earlier run.
        summary: its summary.json once written.
        t_start: when the driver started loading it (its summary's wall time counts from there).
        fusion_s: driver time fusing and writing its result.
    """

    position: int
    path: Path
    out: Path
    status: str = "running"
    error: str | None = None
    prep: cli.PreparedInput | None = None
    store: ViewStore | None = None
    views: dict[str, ViewEstimate] = field(default_factory=dict)
    resumed: int = 0
    summary: dict[str, Any] | None = None
    t_start: float = 0.0
    fusion_s: float = 0.0

    def fail(self, err: BaseException | str) -> None:
        """Mark failed (once) and log why."""
        if self.status == "failed":
            return
        self.status, self.error = "failed", str(err)
        LOG.error("input %s failed: %s", self.path, self.error)
        kept = "" if self.store is None else f"; finished views stay in {self.store.dir} for --resume"
        LOG.error("no result was written to %s%s", self.out, kept)

    @property
    def total(self) -> int:
        """Reference views of this input (0 when it did not load)."""
        return 0 if self.prep is None else len(self.prep.refs)


@dataclass
class JobReport:
    """What :func:`run_job` returns: the exit status and the run summary it wrote."""

    exit_code: int
    summary: dict[str, Any]
    inputs: list[InputJob]


def _store_settings(args: argparse.Namespace, prep: cli.PreparedInput, weights: dict[str, Any]) -> dict[str, Any]:
    """What a finished view depends on; a --resume run must match it."""
    scene = prep.scene
    return {"weights": weights["path"], "device": args.device, "height": args.height, "width": args.width,
            "max_dim": args.max_dim, "max_memory_mb": args.max_memory_mb, "num_views": args.num_views,
            "frames": [f.name for f in scene.frames],
            "depth_ranges": [[round(float(a), 6), round(float(b), 6)] for a, b in scene.depth_ranges]}


def _load(args: argparse.Namespace, job: InputJob, weights: dict[str, Any]) -> None:
    """Load ``job``'s input, check its output folder, take finished views (--resume)."""
    if args.resume and not args.overwrite and (job.out / SUMMARY).exists() and not (job.out / VIEW_DIR).exists():
        job.status = "complete"
        LOG.info("%s already holds a result (%s); skipped", job.out, SUMMARY)
        return
    ResultDir(job.out, overwrite=args.overwrite)  # refuses an earlier result before any work
    job.prep = cli.prepare_input(args, job.path)
    job.store = ViewStore(job.out, _store_settings(args, job.prep, weights), args.resume, args.overwrite)
    frames = job.prep.scene.frames
    expected = {frames[i].name: view_sources(frames, i, job.prep.ranked, args.num_views) for i in job.prep.refs}
    if args.resume:
        job.views = job.store.load(expected)
        job.resumed = len(job.views)
        if job.resumed:
            LOG.info("%s: %d of %d views kept from the interrupted run", job.path, job.resumed, job.total)


def _tasks(job: InputJob, num_views: int) -> list[ViewTask]:
    if job.prep is None:
        return []
    frames, ranges = job.prep.scene.frames, job.prep.scene.depth_ranges
    out = []
    for i in job.prep.refs:
        if frames[i].name in job.views:
            continue
        sources = tuple(job.prep.ranked[i][: num_views - 1])
        out.append(ViewTask(job=job.position, index=i, name=frames[i].name, sources=sources,
                            depth_range=(float(ranges[i][0]), float(ranges[i][1]))))
    return out


class _FusionTask:
    """:func:`.worker.fuse_and_write` as a Ray task of 1 CPU (``--ray-fusion cluster``)."""

    def __init__(self, ray: ModuleType) -> None:
        from zipmvs_ros.distributed.worker import fuse_and_write

        self.ray = ray
        self.task = ray.remote(num_cpus=1, max_retries=1)(fuse_and_write)


def _worker_count(ray: ModuleType, args: argparse.Namespace, gpus: float) -> int:
    resources = ray.cluster_resources()
    fit = int(resources.get("CPU", 0) // args.ray_cpus)
    if gpus > 0:
        fit = min(fit, int(resources.get("GPU", 0) // gpus))
    wanted = args.ray_workers if args.ray_workers is not None else fit
    if wanted < 1 or wanted > fit:
        raise DistributedError(
            f"the Ray cluster has {resources.get('CPU', 0):g} CPUs and {resources.get('GPU', 0):g} GPUs: room for "
            f"{fit} worker(s) of --ray-cpus {args.ray_cpus:g} / --ray-gpus {gpus:g}, not {wanted}; lower "
            "--ray-workers or the per-worker resources, or add machines")
    return wanted


def _finish(job: InputJob, args: argparse.Namespace, extra: dict[str, Any], remote: Any = None) -> None:
    """Fuse and write ``job``'s result (its views are all there): here, or with the Ray task ``remote``
    (:func:`.worker.fuse_and_write`); adds the time taken to ``job.fusion_s``."""
    if job.prep is None or job.store is None:
        return
    t0 = time.perf_counter()
    frames = job.prep.scene.frames
    views = [job.views[frames[i].name] for i in job.prep.refs]
    info = {**extra, "distributed": {**extra["distributed"], "resumed_views": job.resumed}}
    try:
        if remote is None:
            with ResultDir(job.out, overwrite=args.overwrite) as out:
                job.summary = cli.write_result(out, job.prep, views, args, info, job.t_start)
        else:
            started = time.time() - (time.perf_counter() - job.t_start)
            job.summary = remote.ray.get(remote.task.remote(job.prep, views, args, info, started, job.out.resolve()))
    except (ZipMVSError, OSError) as err:
        job.fail(err)
        return
    except Exception as err:  # noqa: BLE001 - a Ray error of the fusion task (lost worker, ...)
        if remote is None or not isinstance(err, remote.ray.exceptions.RayError):
            raise
        job.fail(f"fusion task: {err}")
        return
    finally:
        job.fusion_s += time.perf_counter() - t0
    job.store.remove()
    job.status = "done"
    job.prep.scene.frames.clear()  # the images are no longer needed in the driver
    print(f"wrote {job.out}: {cli.summary_line(job.summary)}")


def run_job(args: argparse.Namespace, on_result: ResultHook | None = None) -> JobReport:
    """Reconstruct every ``args.input`` with depth maps from Ray actors (``args.ray``); see the module doc.

    Args:
        args: parsed ``zipmvs-reconstruct`` arguments with ``--ray``.
        on_result: called in the driver after each view is stored (tests use it to kill an actor).

    Returns:
        exit code 0 when every input has its result, 1 when some failed; the run summary.

    Raises:
        DistributedError: Ray cannot start, or lost every worker.
        InputError: inconsistent arguments (e.g. two inputs with the same name).
    """
    t_start = time.perf_counter()
    spec = parse_spec(args.ray)
    inference_hw = cli.inference_size(args)
    outs = cli.output_dirs(args.input, args.out)
    weights = cli.weights_info(args.weights)
    gpus = args.ray_gpus if args.ray_gpus is not None else (1.0 if args.device.startswith("cuda") else 0.0)
    threads = args.threads if args.threads is not None else max(1, int(args.ray_cpus))
    settings = WorkerSettings(weights=args.weights, device=args.device, threads=threads,
                              max_memory_mb=args.max_memory_mb, inference_hw=inference_hw, max_dim=args.max_dim,
                              memory=args.memory)
    jobs = [InputJob(position=k, path=p, out=o) for k, (p, o) in enumerate(zip(args.input, outs))]
    for job in jobs:
        job.t_start = time.perf_counter()
        try:
            _load(args, job, weights)
        except (ZipMVSError, OSError) as err:
            job.fail(err)
    tasks = [t for job in jobs if job.status == "running" for t in _tasks(job, args.num_views)]
    total = sum(job.total for job in jobs)
    resumed = sum(job.resumed for job in jobs)
    worker_info: list[dict[str, Any]] = []
    stats = None
    n_workers = 0
    fusion_wait_s = 0.0
    if any(job.status == "running" for job in jobs):
        ray = connect(spec, args.verbose)
        bar = None
        # Fusion runs beside the scheduling loop, so the actors keep getting views meanwhile.
        on_cluster = args.ray_fusion == "cluster"
        remote = _FusionTask(ray) if on_cluster else None
        fusing = ThreadPoolExecutor(max_workers=min(32, len(jobs)) if on_cluster else 1,
                                    thread_name_prefix="zipmvs-fusion")
        scheduler = None
        fusions: list[Future] = []
        finished = False
        try:
            n_workers = _worker_count(ray, args, gpus)
            scheduler = Scheduler(ray, settings, n_workers, args.ray_cpus, gpus, retries=args.ray_retries)
            stats = scheduler.stats
            extra = {"weights": weights, "device": scheduler.slots[0].info.get("device", args.device),
                     "torch_threads": threads, "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
                     "distributed": {"ray": args.ray, "workers": n_workers, "cpus_per_worker": args.ray_cpus,
                                     "gpus_per_worker": gpus, "fusion": args.ray_fusion}}
            for job in jobs:  # every view kept from an earlier run
                if job.status == "running" and len(job.views) == job.total:
                    fusions.append(fusing.submit(_finish, job, args, extra, remote))
            refs: dict[int, list[Any]] = {}
            for job in jobs:
                if job.status == "running":
                    refs[job.position] = [ray.put(dataclasses.replace(f, depth_gt=None)) for f in job.prep.scene.frames]
            bar = cli.progress_bar(total, args.no_progress, initial=resumed)

            def stored(task: ViewTask, view: ViewEstimate, slot: WorkerSlot) -> None:
                job = jobs[task.job]
                try:
                    job.store.save(view)
                except (ZipMVSError, OSError) as err:
                    failed(task, err)
                    return
                job.views[view.name] = view
                bar.update(1)
                if on_result is not None:
                    on_result(task, view, slot)
                if len(job.views) == job.total:
                    refs.pop(job.position, None)
                    fusions.append(fusing.submit(_finish, job, args, extra, remote))

            def failed(task: ViewTask, err: BaseException) -> None:
                jobs[task.job].fail(f"view {task.name}: {err}")
                refs.pop(task.job, None)

            scheduler.run(tasks, frames=lambda t: [refs[t.job][t.index]] + [refs[t.job][j] for j in t.sources],
                          on_result=stored, on_failure=failed, wanted=lambda t: jobs[t.job].status == "running")
            worker_info = scheduler.collect_info()
            finished = True
        finally:
            if bar is not None:
                bar.close()
            if scheduler is not None:
                scheduler.stop()  # every view is in (or the run stops): the actors' CPUs go to fusion tasks
            t_wait = time.perf_counter()
            fusing.shutdown(wait=True, cancel_futures=not finished)  # a fusion under way completes
            fusion_wait_s = time.perf_counter() - t_wait
            ray.shutdown()
        for future in fusions:
            future.result()  # re-raises what is not an input's own failure (those are in job.error)
    summary = _run_summary(args, jobs, total, resumed, stats, worker_info, n_workers, time.perf_counter() - t_start,
                           fusion_wait_s)
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(args.out / RUN_SUMMARY, (json.dumps(summary, indent=1) + "\n").encode())
    bad = [job for job in jobs if job.status not in ("done", "complete")]
    if bad:
        LOG.error("%d of %d inputs failed: %s", len(bad), len(jobs), ", ".join(str(j.path) for j in bad))
    return JobReport(exit_code=1 if bad else 0, summary=summary, inputs=jobs)


def _run_summary(args: argparse.Namespace, jobs: list[InputJob], total: int, resumed: int, stats: Any,
                 workers: list[dict[str, Any]], n_workers: int, wall_s: float,
                 fusion_wait_s: float) -> dict[str, Any]:
    computed = sum(w.get("views", 0) for w in workers)
    run_s = 0.0 if stats is None else stats.run_s
    for w in workers:
        busy = w.get("busy_s")
        w["views_per_busy_s"] = round(w["views"] / busy, 4) if busy else None
        # share of the depth-map phase this worker spent in forwards: < 1 means it waited for the driver
        w["busy_share"] = round(busy / run_s, 3) if busy and run_s > 0 else None
    driver_s = 0.0 if stats is None else stats.driver_s
    fusion_s = sum(j.fusion_s for j in jobs)
    return {
        "ray": args.ray, "workers": n_workers, "cpus_per_worker": args.ray_cpus, "fusion": args.ray_fusion,
        "inputs": [{"path": str(j.path), "out": str(j.out), "status": j.status, "views": j.total,
                    "resumed_views": j.resumed, "error": j.error} for j in jobs],
        "views": total, "views_computed": computed, "views_resumed": resumed,
        "failed_inputs": sum(j.status == "failed" for j in jobs),
        "failures": 0 if stats is None else stats.failures,
        "retries": 0 if stats is None else stats.retries,
        "lost_workers": 0 if stats is None else stats.lost_workers,
        "worker_startup_s": None if stats is None else round(stats.startup_s, 2),
        "driver_s": round(driver_s, 3),
        "driver_overhead_s_per_view": round(driver_s / computed, 4) if computed else None,
        "fusion_s": round(fusion_s, 3),
        "fusion_wait_s": round(fusion_wait_s, 3),
        "wall_time_s": round(wall_s, 2),
        "compute_wall_s": None if stats is None else round(stats.run_s, 3),
        "views_per_s": round(computed / stats.run_s, 4) if computed and stats is not None and stats.run_s > 0 else None,
        "per_worker": workers,
    }
