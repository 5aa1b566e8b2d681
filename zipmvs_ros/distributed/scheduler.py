"""Keep a pool of :class:`~.worker.DepthWorker` actors busy with views; retry the views of a lost actor.

Each actor has up to ``per_worker`` calls in flight (the next view is already queued on it while
the driver handles a result). When an actor dies (``ray.kill``, a crashed process, a lost
machine) its calls fail with ``RayActorError``: those views go back to the front of the queue
for the other actors, and a replacement actor is started while replacements remain (at most
one per original actor). A view whose actor died more than ``retries`` times, or whose
estimate raised, is reported through ``on_failure``.
"""
from __future__ import annotations

import logging
import time
from collections import deque
from dataclasses import dataclass, field
from types import ModuleType
from typing import Any, Callable, Sequence

from zipmvs_ros.distributed.worker import DepthWorker, ViewTask, WorkerSettings
from zipmvs_ros.errors import DistributedError
from zipmvs_ros.offline import ViewEstimate

LOG = logging.getLogger(__name__)


@dataclass
class WorkerSlot:
    """One actor of the pool.

    Attributes:
        id: its number in this run (replacements get new numbers).
        handle: the Ray actor handle.
        in_flight: calls submitted and not yet answered.
        alive: False once a call reported it dead.
        ready: True once its network is loaded (a replacement gets views only then).
        views: results it returned.
        info: :meth:`DepthWorker.info` (host, pid, ...) once known.
    """

    id: int
    handle: Any
    in_flight: int = 0
    alive: bool = True
    ready: bool = False
    views: int = 0
    info: dict[str, Any] = field(default_factory=dict)


@dataclass
class SchedulerStats:
    """Counts of one :meth:`Scheduler.run`.

    Attributes:
        retries: views submitted again after their actor died.
        lost_workers: actors that died.
        failures: views reported through ``on_failure``.
        driver_s: driver time outside waiting for results (submitting, receiving, callbacks).
        wait_s: driver time blocked waiting for results.
        startup_s: time until the first actors answered (network loaded).
        run_s: wall time of :meth:`Scheduler.run` (first view submitted to last result).
    """

    retries: int = 0
    lost_workers: int = 0
    failures: int = 0
    driver_s: float = 0.0
    wait_s: float = 0.0
    startup_s: float = 0.0
    run_s: float = 0.0


class Scheduler:
    """A pool of ``workers`` actors of ``cpus`` CPUs and ``gpus`` GPUs each.

    Raises (constructor):
        DistributedError: the actors cannot start (e.g. the weights are missing on a worker).
    """

    def __init__(self, ray: ModuleType, settings: WorkerSettings, workers: int, cpus: float, gpus: float,
                 retries: int = 3, per_worker: int = 2) -> None:
        self.ray = ray
        self.settings = settings
        self.retries = retries
        self.per_worker = per_worker
        self.stats = SchedulerStats()
        self._actor = ray.remote(DepthWorker).options(num_cpus=cpus, num_gpus=gpus, max_restarts=0,
                                                       max_task_retries=0)
        self._replacements = workers
        t0 = time.perf_counter()
        self.slots = [self._start(i) for i in range(workers)]
        try:
            infos = ray.get([s.handle.info.remote() for s in self.slots])
        except ray.exceptions.RayError as err:
            raise DistributedError(f"the Ray workers cannot start: {err}") from err
        for slot, info in zip(self.slots, infos):
            slot.info, slot.ready = info, True
        self._probes: dict[Any, WorkerSlot] = {}  # replacements still loading the network
        self.stats.startup_s = time.perf_counter() - t0
        LOG.info("%d Ray workers ready in %.1f s", workers, self.stats.startup_s)

    def _start(self, number: int) -> WorkerSlot:
        return WorkerSlot(id=number, handle=self._actor.remote(self.settings))

    def _replace(self, slot: WorkerSlot) -> None:
        slot.alive = False
        self.stats.lost_workers += 1
        if self._replacements > 0:
            self._replacements -= 1
            self.slots.append(self._start(len(self.slots)))
            self._probes[self.slots[-1].handle.info.remote()] = self.slots[-1]
            LOG.warning("Ray worker %d died; its views go to the others, worker %d replaces it", slot.id,
                        self.slots[-1].id)
        else:
            LOG.warning("Ray worker %d died; its views go to the others (no replacement left)", slot.id)

    def run(self, tasks: Sequence[ViewTask], frames: Callable[[ViewTask], list[Any]],
            on_result: Callable[[ViewTask, ViewEstimate, WorkerSlot], None],
            on_failure: Callable[[ViewTask, BaseException], None],
            wanted: Callable[[ViewTask], bool] = lambda task: True) -> None:
        """Estimate every task; call ``on_result`` or ``on_failure`` once per task (in the driver).

        Args:
            tasks: the views, in the order they should start.
            frames: object refs of a task's reference and source frames (``ray.put`` once each).
            on_result: a finished view and the slot that made it.
            on_failure: a view that cannot be made, with the reason.
            wanted: False for a task that is no longer needed (its input failed): not started,
                and its result is dropped.

        Raises:
            DistributedError: every actor died and none is left to replace them.
        """
        ray = self.ray
        queue: deque[ViewTask] = deque(tasks)
        pending: dict[Any, tuple[ViewTask, WorkerSlot]] = {}
        lost: dict[ViewTask, int] = {}
        t_mark = t_begin = time.perf_counter()
        while queue or pending:
            for slot in [s for s in self.slots if s.alive and s.ready]:
                while queue and slot.in_flight < self.per_worker:
                    task = queue.popleft()
                    if not wanted(task):
                        continue
                    pending[slot.handle.estimate.remote(task, *frames(task))] = (task, slot)
                    slot.in_flight += 1
            if not pending and not (queue and self._probes):
                if queue:
                    raise DistributedError(f"every Ray worker died; {len(queue)} view(s) were not computed")
                continue
            t_wait = time.perf_counter()
            self.stats.driver_s += t_wait - t_mark
            done, _ = ray.wait([*pending, *self._probes], num_returns=1)
            t_mark = time.perf_counter()
            self.stats.wait_s += t_mark - t_wait
            if done[0] in self._probes:
                self._probe_done(done[0])
                continue
            task, slot = pending.pop(done[0])
            slot.in_flight -= 1
            try:
                view = ray.get(done[0])
            except ray.exceptions.RayTaskError as err:  # the estimate itself raised
                self.stats.failures += 1
                on_failure(task, err.cause if getattr(err, "cause", None) is not None else err)
                continue
            except ray.exceptions.RayError as err:  # the actor is gone
                if slot.alive:
                    self._replace(slot)
                lost[task] = lost.get(task, 0) + 1
                if lost[task] > self.retries:
                    self.stats.failures += 1
                    on_failure(task, DistributedError(f"view {task.name}: its Ray worker died {lost[task]} times "
                                                      f"(last: {type(err).__name__})"))
                elif wanted(task):
                    self.stats.retries += 1
                    queue.appendleft(task)
                continue
            slot.views += 1
            if wanted(task):
                on_result(task, view, slot)
        self.stats.driver_s += time.perf_counter() - t_mark
        self.stats.run_s += time.perf_counter() - t_begin

    def stop(self) -> None:
        """End every actor (frees their CPUs and GPUs, e.g. for fusion tasks)."""
        for slot in self.slots:
            if slot.alive:
                self.ray.kill(slot.handle)
                slot.alive = False
        self._probes.clear()

    def _probe_done(self, ref: Any) -> None:
        """A replacement answered its first call: ready for views, or dead."""
        slot = self._probes.pop(ref)
        try:
            slot.info = self.ray.get(ref)
        except self.ray.exceptions.RayError as err:
            LOG.warning("replacement Ray worker %d cannot start: %s", slot.id, err)
            self._replace(slot)
            return
        slot.ready = True
        LOG.info("Ray worker %d ready", slot.id)

    def collect_info(self) -> list[dict[str, Any]]:
        """Per actor: id, alive, views returned, and its own figures (host, pid, busy seconds) where alive."""
        ray = self.ray
        out = []
        for slot in self.slots:
            entry: dict[str, Any] = {"id": slot.id, **slot.info}
            if slot.alive and slot.ready:
                try:
                    entry.update(ray.get(slot.handle.info.remote(), timeout=30))
                except ray.exceptions.RayError:
                    slot.alive = False
            entry.update(alive=slot.alive, ready=slot.ready, views=slot.views)  # views: results received
            out.append(entry)
        return out
