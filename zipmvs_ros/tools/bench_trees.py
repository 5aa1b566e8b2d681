"""zipmvs-bench-trees: the same depth estimates timed in two or more source trees, taking turns.

Each tree (this checkout, an older commit's worktree, ...) gets a warm worker process
(tools/tree_worker.py) that loads the same weights; the driver asks them in turn, round after
round (the first tree to go rotates each round), for one ``DepthEstimator.estimate`` of a case,
and takes each tree's time over the first tree's pair by pair: the ratio holds while a shared
host's speed drifts. At the end every tree's last depth map is compared with the first tree's
(share of pixels within 0.5 %). A tree given with --eager-tree runs with the fused kernels off
(``DepthEstimator(cpu_kernels=False)``), the reference the kernels' depth must match.

Cases (real photographs, the issue's two sizes):
  sevenscenes  7-Scenes frame at position 100 (000200) with its 4 best spread sources, 512x640, N = 5
  playroom     Middlebury Playroom stereo pair, 512x736, N = 2

    zipmvs-bench-trees --tree d461594=../trees/d461594 --tree now=. \\
        --sevenscenes ../shared/data/sevenscenes_seq --middlebury ../shared/data/middlebury_eval3_q \\
        --rounds 8 --json out/trees.json
    # the AVX2 code of every part on an AVX-512 machine:
    zipmvs-bench-trees ... --env ATEN_CPU_CAPABILITY=avx2 --env ONEDNN_MAX_CPU_ISA=AVX2 --env ZIPMVS_CPU_ISA=avx2
"""
from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import statistics
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np

from zipmvs_ros.data.middlebury_stereo import load_scene
from zipmvs_ros.data.sevenscenes import load_view_set, open_sequence
from zipmvs_ros.data.view_set import ViewSet
from zipmvs_ros.errors import InputError, ZipMVSError
from zipmvs_ros.model.checkpoint import default_weights_path
from zipmvs_ros.tools.cli_common import fail, setup_logging, strict_json
from zipmvs_ros.tools.machine import cpu_model_name, isa_record

LOG = logging.getLogger("zipmvs.bench_trees")
WORKER = Path(__file__).with_name("tree_worker.py")
#: Relative depth difference under which two trees' pixels agree.
AGREEMENT_TOLERANCE = 0.005


@dataclass(frozen=True)
class Case:
    """One timed problem: its frames (reference first), depth bracket and inference size."""

    name: str
    view_set: ViewSet
    hw: tuple[int, int]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="zipmvs-bench-trees", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tree", action="append", required=True, metavar="NAME=PATH",
                   help="a source tree to time (its root, holding zipmvs_ros/); the first is the reference of the ratios")
    p.add_argument("--eager-tree", action="append", default=[], metavar="NAME=PATH",
                   help="a tree timed with the fused kernels off (after the --tree ones)")
    p.add_argument("--sevenscenes", type=Path, default=None, help="7-Scenes sequence folder: times the sevenscenes case")
    p.add_argument("--middlebury", type=Path, default=None, help="Middlebury stereo folder with Playroom: times the playroom case")
    p.add_argument("--weights", type=Path, default=None, help="checkpoint every tree loads (default: this tree's shipped weights)")
    p.add_argument("--rounds", type=int, default=8)
    p.add_argument("--warmup", type=int, default=1, help="untimed estimates per tree and case first")
    p.add_argument("--threads", type=int, default=2, help="torch threads of each worker")
    p.add_argument("--no-heap", action="store_true", help="leave glibc's heap settings (the node applies core/heap.py)")
    p.add_argument("--env", action="append", default=[], metavar="KEY=VALUE", help="environment of every worker")
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("-v", "--verbose", action="store_true")
    return p


def parse_pairs(items: list[str], what: str) -> list[tuple[str, str]]:
    """``NAME=VALUE`` items as pairs; InputError naming the bad one."""
    pairs = []
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not name or not value:
            raise InputError(f"{what} {item!r}: write it as NAME=VALUE")
        pairs.append((name, value))
    return pairs


def load_cases(sevenscenes: Path | None, middlebury: Path | None) -> list[Case]:
    """The cases whose data folders are given."""
    cases = []
    if sevenscenes is not None:
        seq = open_sequence(sevenscenes)
        cases.append(Case("sevenscenes", load_view_set(seq, 100, 5), (512, 640)))
    if middlebury is not None:
        cases.append(Case("playroom", load_scene(Path(middlebury) / "Playroom"), (512, 736)))
    if not cases:
        raise InputError("no case: give --sevenscenes and/or --middlebury")
    return cases


def write_cases(cases: list[Case], path: Path) -> None:
    """The cases' arrays in the npz layout tree_worker.py reads."""
    arrays: dict[str, np.ndarray] = {}
    for case in cases:
        frames = case.view_set.frames
        arrays[f"{case.name}/n"] = np.array(len(frames))
        arrays[f"{case.name}/range"] = np.array([case.view_set.depth_min, case.view_set.depth_max])
        arrays[f"{case.name}/hw"] = np.array(case.hw)
        for i, frame in enumerate(frames):
            arrays[f"{case.name}/image{i}"] = frame.image
            arrays[f"{case.name}/K{i}"] = frame.K
            arrays[f"{case.name}/pose{i}"] = frame.world_T_cam
    np.savez(path, **arrays)


class Worker:
    """One tree's warm process."""

    def __init__(self, name: str, tree: Path, eager: bool, cases: Path, weights: Path, threads: int, heap: bool,
                 env: dict[str, str]) -> None:
        self.name = name
        self.process = subprocess.Popen(
            [sys.executable, str(WORKER), str(tree), str(cases), str(weights), str(threads), "1" if heap else "0",
             "1" if eager else "0"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env,
        )
        self.ready = self._reply()
        LOG.info("%s: %s", name, self.ready.get("ready"))

    def _reply(self) -> dict[str, Any]:
        out: IO[str] | None = self.process.stdout
        line = out.readline() if out is not None else ""
        if not line:
            raise ZipMVSError(f"worker {self.name} exited (code {self.process.poll()}); see its stderr above")
        return json.loads(line)

    def ask(self, request: str) -> dict[str, Any]:
        stdin = self.process.stdin
        if stdin is None:
            raise ZipMVSError(f"worker {self.name} has no stdin")
        stdin.write(request + "\n")
        stdin.flush()
        return self._reply()

    def close(self) -> None:
        if self.process.stdin is not None:
            self.process.stdin.close()
        try:
            self.process.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.process.kill()


@contextlib.contextmanager
def workers(trees: list[tuple[str, Path, bool]], cases: Path, weights: Path, threads: int, heap: bool,
            env: dict[str, str]) -> Iterator[list[Worker]]:
    """A started worker per (name, tree, eager), closed on exit."""
    started: list[Worker] = []
    try:
        for name, tree, eager in trees:
            started.append(Worker(name, tree, eager, cases, weights, threads, heap, env))
        yield started
    finally:
        for worker in started:
            worker.close()


def agreement(reference: np.ndarray, other: np.ndarray) -> float:
    """Share of the reference's finite pixels where ``other`` is within the tolerance."""
    valid = np.isfinite(reference) & (reference > 0)
    rel = np.abs(other[valid] - reference[valid]) / reference[valid]
    return float(np.mean(np.nan_to_num(rel, nan=np.inf) <= AGREEMENT_TOLERANCE)) if valid.any() else float("nan")


def summarise(times: dict[str, dict[str, list[float]]], names: list[str]) -> dict[str, Any]:
    """Per case and tree: median/min/max seconds, and the ratio to the first tree pair by pair."""
    summary: dict[str, Any] = {}
    for case, per_tree in times.items():
        base = per_tree[names[0]]
        rows = {}
        for name in names:
            ratios = [t / b for t, b in zip(per_tree[name], base)]
            rows[name] = {
                "seconds_median": statistics.median(per_tree[name]), "seconds_min": min(per_tree[name]),
                "ratio_median": statistics.median(ratios), "ratio_min": min(ratios), "ratio_max": max(ratios),
                "seconds": per_tree[name],
            }
        summary[case] = rows
    return summary


def run(args: argparse.Namespace) -> dict[str, Any]:
    trees = [(name, Path(path).resolve(), False) for name, path in parse_pairs(args.tree, "--tree")]
    trees += [(name, Path(path).resolve(), True) for name, path in parse_pairs(args.eager_tree, "--eager-tree")]
    names = [name for name, _, _ in trees]
    if len(set(names)) != len(names):
        raise InputError(f"tree names must differ: {names}")
    for name, tree, _ in trees:
        if not (tree / "zipmvs_ros" / "core" / "pipeline.py").is_file():
            raise InputError(f"--tree {name}={tree}: no zipmvs_ros/core/pipeline.py there")
    if args.rounds < 1 or args.warmup < 0 or args.threads < 1:
        raise InputError("need --rounds >= 1, --warmup >= 0 and --threads >= 1")
    weights = args.weights or default_weights_path()
    overrides = dict(parse_pairs(args.env, "--env"))
    env = {**os.environ, **overrides}
    cases = load_cases(args.sevenscenes, args.middlebury)
    times: dict[str, dict[str, list[float]]] = {c.name: {n: [] for n in names} for c in cases}
    with tempfile.TemporaryDirectory() as folder:
        case_file = Path(folder) / "cases.npz"
        write_cases(cases, case_file)
        with workers(trees, case_file, weights, args.threads, not args.no_heap, env) as started:
            for worker in started:
                for case in cases:
                    for _ in range(args.warmup):
                        worker.ask(case.name)
            for r in range(args.rounds):
                order = started[r % len(started):] + started[:r % len(started)]
                for case in cases:
                    for worker in order:
                        times[case.name][worker.name].append(worker.ask(case.name)["seconds"])
                LOG.info("round %d/%d: %s", r + 1, args.rounds, {
                    c.name: {n: round(times[c.name][n][-1], 3) for n in names} for c in cases})
            depths = {}
            for worker in started:
                path = Path(folder) / f"{worker.name}.npz"
                worker.ask(f"save {path}")
                with np.load(path) as data:
                    depths[worker.name] = {k: data[k] for k in data.files}
            packages = {w.name: w.ready for w in started}
    summary = summarise(times, names)
    for case in summary:
        for name in names:
            summary[case][name]["depth_within_0.5%"] = agreement(depths[names[0]][case], depths[name][case])
    isa = isa_record(env)
    isa["aten"] = str(next(iter(packages.values())).get("aten", ""))  # the workers', not this process's
    return {"cpu": cpu_model_name(), "isa": isa, "threads": args.threads, "rounds": args.rounds,
            "heap": not args.no_heap, "env": overrides, "packages": packages,
            "trees": {name: {"path": str(tree), "eager": eager} for name, tree, eager in trees},
            "cases": summary}


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(args.verbose)
    try:
        result = run(args)
    except ZipMVSError as exc:
        return fail(str(exc))
    for case, rows in result["cases"].items():
        for name, row in rows.items():
            LOG.info("%s %s: median %.3f s, ratio %.3f (%.3f-%.3f), depth within 0.5 %% of %s: %.4f", case, name,
                     row["seconds_median"], row["ratio_median"], row["ratio_min"], row["ratio_max"],
                     next(iter(rows)), row["depth_within_0.5%"])
    print(json.dumps({c: {n: round(r["ratio_median"], 3) for n, r in rows.items()} for c, rows in result["cases"].items()}))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(strict_json(result) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
