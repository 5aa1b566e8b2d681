"""zipmvs-bench: recorded hardware facts and the side-by-side backend table."""
from __future__ import annotations

import json
from pathlib import Path

from zipmvs_ros.tools import bench
from zipmvs_ros.tools.bench import markdown_table
from zipmvs_ros.tools.machine import cpu_model_name


def test_cpu_model_name_matches_cpuinfo() -> None:
    name = cpu_model_name()
    cpuinfo = Path("/proc/cpuinfo").read_text()
    model = next(ln.split(":", 1)[1].strip() for ln in cpuinfo.splitlines() if ln.startswith("model name"))
    assert name.startswith(model) and name.endswith(" cores")


def test_table_gives_each_backend_relative_to_the_first() -> None:
    base = {"height": 64, "width": 80, "views": 3, "dtype": "fp32", "device": "cpu", "latency_min_s": 0.1, "latency_max_s": 0.5}
    rows = [
        {**base, "backend": "torch", "latency_s": 0.4, "peak_mb": 10.0},
        {**base, "backend": "onnxruntime", "latency_s": 0.2},
        {**base, "views": 5, "backend": "onnxruntime", "latency_s": 0.3},
    ]
    lines = markdown_table(rows).splitlines()[2:]
    assert "| torch |" in lines[0] and "| 1.00x |" in lines[0] and "| 10.0 |" in lines[0]
    assert "| onnxruntime |" in lines[1] and "| 0.50x |" in lines[1]
    assert "| 1.00x |" in lines[2]  # another case: its own first row


def test_torch_backend_runs_the_cpu_kernels_and_torch_eager_does_not(tmp_path: Path) -> None:
    out = tmp_path / "bench.json"
    for pipeline in ([], ["--pipeline"]):
        rc = bench.main([
            "--sizes", "64x80", "--views", "2", "--repeat", "1", "--warmup", "0", "--no-memory",
            "--backend", "torch,torch-eager", "--json", str(out), *pipeline,
        ])
        assert rc == 0
        records = json.loads(out.read_text())
        assert [(r["backend"], r["cpu_kernels"]) for r in records] == [("torch", True), ("torch-eager", False)]
    assert bench.main(["--sizes", "64x80", "--backend", "torch-fast"]) != 0
