"""The node's inference thread: a one-slot "newest wins" queue and the worker that drains it.

Callbacks never run the network: they :meth:`InferenceWorker.submit` a job and return. The slot
holds at most one job; a job submitted while another still waits replaces it (the older one is
counted in ``dropped``), so when inference is slower than keyframes arrive the worker always
takes the newest keyframe and memory stays bounded. The job being processed is not interrupted.

No rclpy here: the handler (the node's) does the publishing, so this is testable on its own.
"""
from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Generic, TypeVar

from zipmvs_ros.errors import ConfigError

LOG = logging.getLogger(__name__)

J = TypeVar("J")


class LatestSlot(Generic[J]):
    """Thread-safe queue of capacity one where a new item replaces the waiting one."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._item: J | None = None
        self._closed = False

    def put(self, item: J) -> J | None:
        """Store ``item``; return the waiting item it replaced (None if the slot was empty)."""
        with self._cond:
            old, self._item = self._item, item
            self._cond.notify()
            return old

    def get(self, timeout_s: float | None = None) -> J | None:
        """Take the waiting item, waiting up to ``timeout_s`` (None: until one comes or close)."""
        with self._cond:
            self._cond.wait_for(lambda: self._item is not None or self._closed, timeout=timeout_s)
            item, self._item = self._item, None
            return item

    def close(self) -> None:
        """Wake every waiting :meth:`get` (they return None from now on when empty)."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    @property
    def closed(self) -> bool:
        return self._closed

    def __len__(self) -> int:
        with self._cond:
            return 0 if self._item is None else 1


@dataclass
class WorkerStats:
    """Counters of an :class:`InferenceWorker` (a snapshot copy).

    Attributes:
        submitted: jobs handed to :meth:`InferenceWorker.submit`.
        dropped: jobs replaced by a newer one before the worker took them.
        processed: jobs the handler finished.
        failed: jobs whose handler raised.
        busy: whether a job is being processed now.
    """

    submitted: int = 0
    dropped: int = 0
    processed: int = 0
    failed: int = 0
    busy: bool = False


class InferenceWorker(Generic[J]):
    """Runs ``handler(job)`` on a daemon thread for the newest submitted job.

    Args:
        handler: processes one job (runs on the worker thread).
        on_error: called with the exception when ``handler`` raises (the worker goes on).
        name: thread name.
    """

    def __init__(self, handler: Callable[[J], None], on_error: Callable[[J, Exception], None],
                 name: str = "zipmvs-inference") -> None:
        self._handler = handler
        self._on_error = on_error
        self._slot: LatestSlot[J] = LatestSlot()
        self._lock = threading.Lock()
        self._stats = WorkerStats()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._started = False

    def start(self) -> None:
        """Start the thread (once)."""
        if self._started:
            raise ConfigError("the inference worker was already started")
        self._started = True
        self._thread.start()

    def submit(self, job: J) -> bool:
        """Queue ``job`` for the worker; True when it replaced (dropped) an older waiting job."""
        if self._slot.closed:
            return False
        old = self._slot.put(job)
        with self._lock:
            self._stats.submitted += 1
            if old is not None:
                self._stats.dropped += 1
        return old is not None

    def stats(self) -> WorkerStats:
        """A copy of the counters."""
        with self._lock:
            return WorkerStats(**vars(self._stats))

    @property
    def pending(self) -> int:
        """Jobs waiting (0 or 1)."""
        return len(self._slot)

    def stop(self, timeout_s: float = 10.0) -> bool:
        """Stop taking jobs and wait up to ``timeout_s`` for the current one; True if the thread ended."""
        self._slot.close()
        if not self._started:
            return True
        self._thread.join(timeout_s)
        return not self._thread.is_alive()

    def _run(self) -> None:
        while True:
            job = self._slot.get()
            if job is None:
                if self._slot.closed:
                    return
                continue
            with self._lock:
                self._stats.busy = True
            try:
                self._handler(job)
            except Exception as err:  # noqa: BLE001 - one bad job must not end the worker
                with self._lock:
                    self._stats.failed += 1
                try:
                    self._on_error(job, err)
                except Exception:  # noqa: BLE001
                    LOG.exception("error handler of the inference worker raised")
            else:
                with self._lock:
                    self._stats.processed += 1
            finally:
                with self._lock:
                    self._stats.busy = False
            if self._slot.closed:
                return
