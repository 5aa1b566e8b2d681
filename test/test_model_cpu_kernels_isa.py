"""The fused kernels' AVX2 and baseline code, run on whatever x86 machine the suite is on.

``ZIPMVS_CPU_ISA`` caps the kernels' per-ISA versions (its own build), ``ATEN_CPU_CAPABILITY`` and
``ONEDNN_MAX_CPU_ISA`` torch's: with all three an AVX-512 machine runs each lower level's code, and
the kernel equivalence tests (every kernel against the eager ops, the whole network's depth and
confidence against the eager path) must pass there as on the CPU's own level.
"""
from __future__ import annotations

import os
import platform
import subprocess
import sys
from pathlib import Path

import pytest

from zipmvs_ros.errors import ConfigError
from zipmvs_ros.model import cpu_kernels as ck

HERE = Path(__file__).resolve().parent
X86 = platform.machine() in ("x86_64", "AMD64")
# torch's names for each level: ATen's dispatch level and oneDNN's ISA cap.
TORCH_CAPS = {"avx2": ("avx2", "AVX2"), "baseline": ("default", "SSE41")}


def _isa_env(isa: str) -> dict[str, str]:
    aten, onednn = TORCH_CAPS[isa]
    return {**os.environ, ck.ISA_ENV: isa, "ATEN_CPU_CAPABILITY": aten, "ONEDNN_MAX_CPU_ISA": onednn}


def test_isa_cap_reads_the_variable_and_refuses_a_wrong_value(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(ck.ISA_ENV, raising=False)
    assert ck.isa_cap() == "auto"
    monkeypatch.setenv(ck.ISA_ENV, " AVX2 ")
    assert ck.isa_cap() == "avx2"
    monkeypatch.setenv(ck.ISA_ENV, "sse9")
    with pytest.raises(ConfigError, match="ZIPMVS_CPU_ISA='sse9'"):
        ck.isa_cap()


def test_each_cap_has_its_own_build(monkeypatch: pytest.MonkeyPatch) -> None:
    names = {}
    for isa in ("auto", "avx2", "baseline"):
        monkeypatch.setenv(ck.ISA_ENV, isa)
        names[isa] = (ck.library_name(), ck.build_flags()[-1])
    assert len({name for name, _ in names.values()}) == 3
    assert names["avx2"][1] == "-DZIPMVS_ISA_CAP=1" and names["baseline"][1] == "-DZIPMVS_ISA_CAP=0"


@pytest.mark.skipif(not X86, reason="the ISA levels are x86's")
def test_kernel_isa_is_the_capped_best_the_cpu_has(monkeypatch: pytest.MonkeyPatch) -> None:
    flags = ck.cpu_flags()
    monkeypatch.setenv(ck.ISA_ENV, "auto")
    assert ck.kernel_isa() == ("avx512" if "avx512f" in flags else "avx2" if "avx2" in flags else "baseline")
    monkeypatch.setenv(ck.ISA_ENV, "baseline")
    assert ck.kernel_isa() == "baseline"
    assert ck.kernel_isa({ck.ISA_ENV: "avx2"}) == ("avx2" if "avx2" in flags else "baseline")  # another environment


@pytest.mark.skipif(not X86, reason="the ISA levels are x86's")
@pytest.mark.parametrize("isa", ["avx2", "baseline"])
def test_kernel_equivalence_tests_pass_at_a_lower_isa(isa: str) -> None:
    if isa == "avx2" and "avx2" not in ck.cpu_flags():
        pytest.skip("this CPU has no AVX2")
    env = _isa_env(isa)
    probe = subprocess.run(
        [sys.executable, "-c", "from zipmvs_ros.model import cpu_kernels as ck; "
         "print(ck.load_cpu_kernels() is not None, ck.kernel_isa())"],
        env=env, capture_output=True, text=True, timeout=600, check=False,
    )
    assert probe.returncode == 0, probe.stderr[-2000:]
    assert probe.stdout.split() == ["True", isa]
    run = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", str(HERE / "test_model_cpu_kernels.py")],
        env=env, capture_output=True, text=True, timeout=900, check=False, cwd=HERE.parent,
    )
    tail = run.stdout[-3000:] + run.stderr[-2000:]
    assert run.returncode == 0, tail
    assert " passed" in run.stdout and " failed" not in run.stdout and " skipped" not in run.stdout, tail
