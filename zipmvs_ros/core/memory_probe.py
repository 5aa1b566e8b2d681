"""Peak-memory measurement of a callable: CUDA allocator peak, or torch's CPU allocations.

On CUDA the peak is ``torch.cuda.max_memory_allocated`` above the memory already allocated when
the call starts. On CPU, torch keeps no allocator statistics, so the call runs under the
profiler with memory tracking and the peak of the running sum of allocations and frees is
taken (allocations made before the call are not counted, as on CUDA).
"""
from __future__ import annotations

import resource
from dataclasses import dataclass
from typing import Any, Callable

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


def _cpu_peak(fn: Callable[[], Any]) -> tuple[Any, int]:
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU], profile_memory=True) as prof:
        result = fn()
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
