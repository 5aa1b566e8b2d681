"""zipmvs-bench-train: training throughput (samples per second) of one optimiser step.

Times forward + loss + backward + Adam steps on fixed synthetic batches (rendered once, before
timing) at --size with --views views, after --warmup steps, and prints the median step time
and samples/s. The data pipeline is not timed (it runs in a worker process beside training).
With --processes N the step is data-parallel (training/data_parallel.py): N processes of
--threads threads each take --batch-size / N samples and average their gradients before the
optimiser step; the time is rank 0's and samples/s counts the whole batch.

Example:
    zipmvs-bench-train --size 128x160 --batch-size 4 --views 5 --threads 1 --steps 6
"""
from __future__ import annotations

import argparse
import json
import logging
import platform
import statistics
import time
from pathlib import Path

import torch

from zipmvs_ros.tools.cli_common import strict_json

LOG = logging.getLogger("zipmvs.bench_train")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="zipmvs-bench-train", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--size", default="128x160", help="HxW of the training samples")
    p.add_argument("--batch-size", type=int, default=4)
    p.add_argument("--views", type=int, default=5)
    p.add_argument("--threads", type=int, default=1, help="torch threads per process")
    p.add_argument("--processes", type=int, default=1, help="data-parallel processes (the batch is split)")
    p.add_argument("--steps", type=int, default=6, help="timed steps")
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--json", type=Path, default=None)
    return p


def cpu_model() -> str:
    """The CPU model name (from /proc/cpuinfo where it exists)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _time_steps(rank: int, args: argparse.Namespace, hw: tuple[int, int], out: str | None) -> list[float]:
    """Warm-up then timed optimiser steps on this rank's share of the batch; rank 0 writes the
    step times to ``out`` (JSON) when given."""
    # Imports that only the timed code needs: this script also runs against older checkouts
    # (PYTHONPATH) for before/after comparisons, so it uses only long-standing APIs.
    from zipmvs_ros.data.training_set import SyntheticMVSDataset
    from zipmvs_ros.model.zipmvs import ZipMVS
    from zipmvs_ros.training.loss import zipmvs_loss

    parallel = args.processes > 1
    if parallel:
        from zipmvs_ros.training.data_parallel import average_gradients, broadcast_parameters
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    per_rank = args.batch_size // args.processes
    seeds = list(range(rank * per_rank, (rank + 1) * per_rank))
    ds = SyntheticMVSDataset(seeds, "mixed", hw, args.views)
    items = [ds[i] for i in range(per_rank)]
    batch = {k: torch.stack([it[k] for it in items]) for k in items[0]}
    model = ZipMVS()
    model.train()
    if parallel:
        broadcast_parameters(model)
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-4)

    def step() -> float:
        t0 = time.perf_counter()
        out = model(batch["images"], batch["intrinsics"], batch["world_T_cam"].double(), batch["depth_min"], batch["depth_max"])
        loss, _ = zipmvs_loss(out, batch["depth_gt"], batch["mask"])
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if parallel:
            average_gradients(model)
        optimizer.step()
        return time.perf_counter() - t0

    for _ in range(args.warmup):
        step()
    times = [step() for _ in range(args.steps)]
    if rank == 0 and out is not None:
        Path(out).write_text(json.dumps(times))
    return times


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    try:
        h, w = (int(v) for v in args.size.lower().split("x"))
    except ValueError:
        LOG.error("--size must look like 128x160")
        return 2
    if min(args.batch_size, args.views - 1, args.steps, args.processes) < 1:
        LOG.error("need --batch-size >= 1, --views >= 2, --steps >= 1 and --processes >= 1")
        return 2
    if args.batch_size % args.processes:
        LOG.error("--batch-size %d does not split evenly over %d processes", args.batch_size, args.processes)
        return 2
    if args.processes > 1:
        import tempfile

        from zipmvs_ros.training.data_parallel import launch

        with tempfile.TemporaryDirectory() as folder:
            out = str(Path(folder) / "times.json")
            launch(_time_steps, args.processes, (args, (h, w), out))
            times = json.loads(Path(out).read_text())
    else:
        times = _time_steps(0, args, (h, w), None)
    median = statistics.median(times)
    result = {
        "cpu": cpu_model(), "torch": torch.__version__, "threads": args.threads, "processes": args.processes,
        "size": [h, w], "batch_size": args.batch_size, "views": args.views, "step_s_median": median,
        "step_s_min": min(times), "samples_per_s": args.batch_size / median,
    }
    print(json.dumps(result))
    if args.json is not None:
        args.json.write_text(strict_json(result) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())


__all__ = ["main", "build_parser", "cpu_model"]
