"""Peak-memory measurement of a callable: CUDA allocator peak, or torch's CPU allocations.

On CUDA the peak is ``torch.cuda.max_memory_allocated`` above the memory already allocated when
the call starts. On CPU, torch keeps no allocator statistics, so the call runs under the
profiler with memory tracking and the peak of the running sum of allocations and frees is
taken (allocations made before the call are not counted, as on CUDA). The profiler's C++
backend writes a ``USDT: ... profiler_start`` / ``profiler_stop`` line to the process's stderr
each time it starts and stops; those two calls run with file descriptor 2 captured
(:func:`filtered_stderr`), so only that noise is dropped and anything else written meanwhile
is passed on.
"""
from __future__ import annotations

import contextlib
import os
import re
import resource
import sys
import tempfile
from dataclasses import dataclass
from typing import Any, Callable, Iterator

import torch


@dataclass(frozen=True)
class PeakMemory:
    """Peak bytes allocated by torch during the call, and the process RSS high-water mark."""

    torch_bytes: int
    rss_bytes: int

    @property
    def torch_mb(self) -> float:
        return self.torch_bytes / 2**20

    @property
    def rss_mb(self) -> float:
        return self.rss_bytes / 2**20


def _rss_high_water() -> int:
    # ru_maxrss is KiB on Linux.
    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024


#: A line the profiler's backend prints on every start / stop (e.g.
#: ``USDT:2026-12-18 14:33:08 6063:6063 SyncActivityProfilerHandler.cpp:52] profiler_start``).
PROFILER_NOISE = re.compile(rb"^USDT:.*\] profiler_(start|stop)\s*$")


@contextlib.contextmanager
def filtered_stderr(noise: re.Pattern[bytes] = PROFILER_NOISE) -> Iterator[None]:
    """Capture file descriptor 2 (what C++ code writes, below Python's ``sys.stderr``) for the
    duration of the block, then write back every captured line that ``noise`` does not match.

    Keep the block short: output of other threads in that time is held back until it ends."""
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as capture:
        os.dup2(capture.fileno(), 2)
        try:
            yield
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
            capture.seek(0)
            kept = [line for line in capture.read().splitlines(keepends=True) if not noise.match(line)]
            if kept:
                os.write(2, b"".join(kept))


def _cpu_peak(fn: Callable[[], Any]) -> tuple[Any, int]:
    from torch.profiler import ProfilerActivity, profile

    prof = profile(activities=[ProfilerActivity.CPU], profile_memory=True)
    with filtered_stderr():
        prof.start()
    try:
        result = fn()
    finally:
        with filtered_stderr():
            prof.stop()
    events = [e for e in prof.profiler.kineto_results.events() if e.name() == "[memory]"]
    events.sort(key=lambda e: e.start_ns())
    current = peak = 0
    for event in events:
        if event.device_type() != torch.autograd.DeviceType.CPU:
            continue
        current += int(event.nbytes())
        peak = max(peak, current)
    return result, peak


def measure_peak(fn: Callable[[], Any], device: torch.device | str = "cpu") -> tuple[Any, PeakMemory]:
    """Call ``fn()`` and return (its result, PeakMemory) on ``device``."""
    device = torch.device(device)
    if device.type == "cuda":
        torch.cuda.synchronize(device)
        base = torch.cuda.memory_allocated(device)
        torch.cuda.reset_peak_memory_stats(device)
        result = fn()
        torch.cuda.synchronize(device)
        peak = torch.cuda.max_memory_allocated(device) - base
        return result, PeakMemory(int(peak), _rss_high_water())
    result, peak = _cpu_peak(fn)
    return result, PeakMemory(int(peak), _rss_high_water())
