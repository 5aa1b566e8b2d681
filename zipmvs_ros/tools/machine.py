"""What a benchmark ran on: the CPU's model name and the vector ISA each part of the network used.

The three parts pick their instructions separately: ATen's elementwise and reduction ops
(``ATEN_CPU_CAPABILITY`` caps them), oneDNN's convolutions (``ONEDNN_MAX_CPU_ISA``) and this
package's fused kernels (``ZIPMVS_CPU_ISA``, model/cpu_kernels.py). Setting all three to AVX2 on
an AVX-512 machine runs the AVX2 code of each, which is how that code is tested and profiled where
no AVX2-only machine is at hand (the timing of such a run is not an AVX2 machine's timing).
"""
from __future__ import annotations

import os
import platform
import subprocess
from collections.abc import Mapping
from pathlib import Path

import torch

from zipmvs_ros.model.cpu_kernels import cpu_flags, kernel_isa

#: The environment variables that cap each part's ISA, for the record.
ISA_VARIABLES = ("ATEN_CPU_CAPABILITY", "ONEDNN_MAX_CPU_ISA", "ZIPMVS_CPU_ISA")


def cpu_model_name() -> str:
    """The CPU's model name (/proc/cpuinfo, else lscpu, else the platform string) and core count."""
    name = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                name = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    if not name:
        try:
            out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10, check=False).stdout
            name = next((ln.split(":", 1)[1].strip() for ln in out.splitlines() if ln.startswith("Model name")), "")
        except (OSError, subprocess.SubprocessError):
            pass
    return f"{name or platform.processor() or platform.machine()}, {os.cpu_count()} cores"


def cpu_isa_summary() -> str:
    """The widest x86 vector extensions the CPU has ("avx512f avx2 amx" ...), or its machine name."""
    flags = cpu_flags()
    wanted = ("avx512f", "avx512_bf16", "avx2", "fma", "amx_tile", "asimd", "sve")
    present = [f for f in wanted if f in flags]
    return " ".join(present) if present else platform.machine()


def isa_record(environ: Mapping[str, str] | None = None) -> dict[str, str]:
    """The ISA each part ran: CPU flags, ATen's dispatch level (this process's), the kernels'
    version and the cap variables, under ``environ`` (default: this process's environment)."""
    env = os.environ if environ is None else environ
    record = {
        "cpu_flags": cpu_isa_summary(),
        "aten": torch.backends.cpu.get_cpu_capability(),
        "kernels": kernel_isa(env),
    }
    for name in ISA_VARIABLES:
        if env.get(name):
            record[name] = env[name]
    return record


__all__ = ["ISA_VARIABLES", "cpu_isa_summary", "cpu_model_name", "isa_record"]
