"""``zipmvs-bench-ray``: throughput of ``zipmvs-reconstruct`` in one process and on 1..N Ray workers.

Runs the same reconstruction of INPUTs several ways, one after the other, each as its own
``zipmvs-reconstruct`` process: once without ``--ray`` (``--threads`` torch threads), then with
``--ray local:C --ray-workers W`` for each W of ``--workers`` (C = the largest W, one CPU and one
torch thread per worker). Ray runs on this machine's loopback; to keep it off every other
interface, run the benchmark inside a private network namespace (as root)::

    unshare -n sh -c 'ip link set lo up && exec zipmvs-bench-ray bags/space_flyaround bags/ground_robot \\
        --height 256 --width 320 --workers 1,2 --json docs/bench/ray_scaling.json'

Figures per configuration: views, wall time of the whole process, compute wall time (Ray: first
view submitted to last result, fusion in the driver included; single process: the network time
of its views only), views per second over that, mean network time per view, driver time per view outside waiting (receiving a result,
storing it, scheduling the next; fusion runs in its own driver thread and is reported apart), the
share of the depth-map phase each worker spent in forwards, the CPU seconds per forward (which,
unlike wall times, other load on the machine barely changes: equal CPU per view with 1 and 2
workers means two workers on two free cores give twice the views), and the data each view moves
(frames in, depth and confidence out). ``--workers 1,2,1,2`` alternates the configurations, which evens
out a machine whose load changes.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from zipmvs_ros.tools.cli_common import parse_int_list, setup_logging, strict_json

LOG = logging.getLogger("zipmvs.bench_ray")


def build_parser() -> argparse.ArgumentParser:
    """Command-line interface of zipmvs-bench-ray."""
    p = argparse.ArgumentParser(prog="zipmvs-bench-ray", description=__doc__.split("\n\n")[0])
    p.add_argument("inputs", type=Path, nargs="+", help="bags / MVSNet folders (as zipmvs-reconstruct takes)")
    p.add_argument("--height", type=int, default=256)
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--num-views", type=int, default=5)
    p.add_argument("--threads", type=int, default=1, help="torch threads of the single-process run")
    p.add_argument("--workers", type=parse_int_list, default=[1, 2], help="Ray worker counts, e.g. 1,2")
    p.add_argument("--max-frames", type=int, default=None)
    p.add_argument("--json", type=Path, default=None, help="write the results here")
    return p


def _reconstruct(argv: list[str]) -> float:
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "zipmvs_ros.tools.reconstruct", *argv], capture_output=True,
                          text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"zipmvs-reconstruct failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    return time.perf_counter() - t0


def _view_bytes(summary: dict[str, Any], num_views: int) -> dict[str, int]:
    h, w = summary["views"][0]["image_hw"]
    return {"frames_in": num_views * h * w * 3, "depth_confidence_out": 2 * h * w * 4}


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Every configuration once; the figures as a dict."""
    common = [*map(str, args.inputs), "--height", str(args.height), "--width", str(args.width),
              "--num-views", str(args.num_views), "--memory", "off", "--no-progress", "--no-result-bag"]
    if args.max_frames:
        common += ["--max-frames", str(args.max_frames)]
    results: list[dict[str, Any]] = []
    load_before = list(os.getloadavg())
    with tempfile.TemporaryDirectory(prefix="zipmvs-bench-ray-") as tmp:
        out = Path(tmp) / "single"
        wall = _reconstruct([*common, "--out", str(out), "--threads", str(args.threads)])
        summaries = [json.loads(p.read_text()) for p in sorted(out.glob("**/summary.json"))]
        views = sum(s["num_views"] for s in summaries)
        network = sum(s["total_runtime_s"] for s in summaries)
        results.append({"config": f"single process, {args.threads} thread(s)", "workers": 0, "views": views,
                        "process_wall_s": round(wall, 2), "compute_wall_s": round(network, 2),
                        "views_per_s": round(views / network, 4),
                        "mean_forward_s": round(network / views, 4), "driver_overhead_s_per_view": None})
        cpus = max(args.workers)
        for k, workers in enumerate(args.workers):
            out = Path(tmp) / f"ray{k}-{workers}"
            wall = _reconstruct([*common, "--out", str(out), "--ray", f"local:{cpus}", "--ray-workers", str(workers),
                                 "--threads", "1"])
            run_summary = json.loads((out / "run_summary.json").read_text())
            summaries = [json.loads(p.read_text()) for p in sorted(out.glob("**/summary.json"))]
            network = sum(s["total_runtime_s"] for s in summaries)
            views = run_summary["views_computed"]
            results.append({
                "config": f"Ray, {workers} worker(s) x 1 thread", "workers": workers, "views": views,
                "process_wall_s": round(wall, 2), "compute_wall_s": run_summary["compute_wall_s"],
                "views_per_s": run_summary["views_per_s"], "mean_forward_s": round(network / views, 4),
                "driver_overhead_s_per_view": run_summary["driver_overhead_s_per_view"],
                "fusion_s": run_summary["fusion_s"], "fusion_wait_s": run_summary["fusion_wait_s"],
                "worker_startup_s": run_summary["worker_startup_s"],
                "per_worker_views": [w["views"] for w in run_summary["per_worker"]],
                "per_worker_busy_share": [w.get("busy_share") for w in run_summary["per_worker"]],
                "cpu_s_per_view": round(sum(w.get("cpu_s", 0.0) for w in run_summary["per_worker"]) / views, 4),
            })
        moved = _view_bytes(summaries[0], args.num_views)
    base = next((r for r in results if r["workers"] == 1), results[0])
    for r in results:
        r["throughput_vs_1_worker"] = round(r["views_per_s"] / base["views_per_s"], 3)
        if r["driver_overhead_s_per_view"] is not None:
            r["driver_overhead_vs_forward"] = round(r["driver_overhead_s_per_view"] / r["mean_forward_s"], 4)
    return {"inputs": [str(p) for p in args.inputs], "inference_hw": [args.height, args.width],
            "num_views": args.num_views, "bytes_per_view": moved, "cpu_count": os.cpu_count(),
            "load_average_before": load_before, "results": results}


def main(argv: list[str] | None = None) -> int:
    """Entry point of zipmvs-bench-ray (0 ok, 1 a run failed)."""
    args = build_parser().parse_args(argv)
    setup_logging()
    os.environ["RAY_USAGE_STATS_ENABLED"] = "0"
    try:
        report = run(args)
    except RuntimeError as err:
        LOG.error("%s", err)
        return 1
    report["load_average_after"] = list(os.getloadavg())
    text = strict_json(report, indent=1)
    if args.json is not None:
        args.json.write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
