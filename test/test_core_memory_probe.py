"""Tests of zipmvs_ros.core.memory_probe: the CPU peak and the profiler's console noise."""
from __future__ import annotations

import os

import pytest
import torch

from zipmvs_ros.core.memory_probe import filtered_stderr, measure_peak


def test_filtered_stderr_drops_only_the_profiler_lines(capfd: pytest.CaptureFixture[str]) -> None:
    with filtered_stderr():
        os.write(2, b"USDT:2026-12-18 14:33:08 6063:6063 SyncActivityProfilerHandler.cpp:52] profiler_start\n")
        os.write(2, b"a real warning\n")
        os.write(2, b"USDT:2026-12-18 14:33:09 6063:6063 SyncActivityProfilerHandler.cpp:59] profiler_stop\n")
    os.write(2, b"after\n")
    assert capfd.readouterr().err == "a real warning\nafter\n"


def test_filtered_stderr_passes_output_on_when_the_block_raises(capfd: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(RuntimeError):
        with filtered_stderr():
            os.write(2, b"why it failed\n")
            raise RuntimeError("boom")
    assert capfd.readouterr().err == "why it failed\n"


def test_cpu_peak_is_measured_without_console_noise(capfd: pytest.CaptureFixture[str]) -> None:
    n = 1 << 20  # 4 MiB of float32
    result, peak = measure_peak(lambda: float(torch.ones(n).sum()), "cpu")
    assert result == float(n)
    assert n * 4 <= peak.torch_bytes < n * 4 + (1 << 20)
    captured = capfd.readouterr()
    assert "USDT" not in captured.err and "profiler_" not in captured.err + captured.out
