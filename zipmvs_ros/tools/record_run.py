"""zipmvs-record-run: copy a training run's record from its run folder into the repository.

    zipmvs-record-run runs/crop192 docs/training/crop192

What a run keeps in the tree (docs/training/README.md): its config.yaml, settings.json,
best.json, val_log.jsonl and the training log compressed (train_log.jsonl.xz). While the run is
unfinished (its checkpoint's step is below its steps), checkpoint.pt and best.pt are copied too,
so another machine resumes it with ``zipmvs-train --config DEST/config.yaml``; once it has
finished they are removed from DEST (the best weights live in zipmvs_ros/weights if shipped).
The comment lines at the top of an existing DEST/config.yaml (the run's description) are kept.
"""
from __future__ import annotations

import argparse
import json
import lzma
import shutil
from pathlib import Path

from zipmvs_ros.errors import InputError, ZipMVSError
from zipmvs_ros.tools.cli_common import fail, setup_logging

#: Copied as they are when present.
RECORD_FILES = ("settings.json", "best.json", "val_log.jsonl")
#: Only while the run is unfinished.
RESUME_FILES = ("checkpoint.pt", "best.pt")


def run_progress(run_dir: Path) -> tuple[int, int]:
    """(step of RUN_DIR/checkpoint.pt, the run's total steps from settings.json)."""
    from zipmvs_ros.model.checkpoint import read_checkpoint

    settings = run_dir / "settings.json"
    ckpt = run_dir / "checkpoint.pt"
    if not settings.is_file() or not ckpt.is_file():
        raise InputError(f"{run_dir} is not a zipmvs-train run folder (no settings.json or checkpoint.pt)")
    steps = int(json.loads(settings.read_text())["settings"]["steps"])
    return int(read_checkpoint(ckpt).get("step", 0)), steps


def _config_text(run_dir: Path, dest: Path) -> str:
    source = run_dir / "config.yaml"
    if not source.is_file():
        raise InputError(f"{source} not found: runs record their options there since zipmvs-train --config")
    body = [line for line in source.read_text(encoding="utf-8").splitlines() if not line.startswith("#")]
    old = dest / "config.yaml"
    if old.is_file():
        header = [line for line in old.read_text(encoding="utf-8").splitlines() if line.startswith("#")]
    else:
        header = [line for line in source.read_text(encoding="utf-8").splitlines() if line.startswith("#")]
    return "".join(line + "\n" for line in [*header, *body])


def record_run(run_dir: Path, dest: Path) -> dict[str, object]:
    """Copy the record (see the module doc); returns what was done: files written and removed,
    whether the run is finished, the record's size in bytes."""
    step, steps = run_progress(run_dir)
    finished = step >= steps
    dest.mkdir(parents=True, exist_ok=True)
    written = ["config.yaml"]
    (dest / "config.yaml").write_text(_config_text(run_dir, dest), encoding="utf-8")
    for name in RECORD_FILES:
        if (run_dir / name).is_file():
            shutil.copyfile(run_dir / name, dest / name)
            written.append(name)
    log = run_dir / "train_log.jsonl"
    if log.is_file():
        (dest / "train_log.jsonl.xz").write_bytes(lzma.compress(log.read_bytes(), preset=9 | lzma.PRESET_EXTREME))
        written.append("train_log.jsonl.xz")
    (dest / "train_log.jsonl").unlink(missing_ok=True)  # the compressed copy replaces a plain one
    removed = []
    for name in RESUME_FILES:
        if not finished and (run_dir / name).is_file():
            shutil.copyfile(run_dir / name, dest / name)
            written.append(name)
        elif finished and (dest / name).exists():
            (dest / name).unlink()
            removed.append(name)
    size = sum(p.stat().st_size for p in dest.iterdir() if p.is_file())
    return {"step": step, "steps": steps, "finished": finished, "written": written, "removed": removed, "bytes": size}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="zipmvs-record-run", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run_dir", type=Path, help="the zipmvs-train --run-dir")
    p.add_argument("dest", type=Path, help="where the record goes, e.g. docs/training/<run>")
    args = p.parse_args(argv)
    setup_logging()
    try:
        done = record_run(args.run_dir, args.dest)
    except ZipMVSError as exc:
        return fail(str(exc))
    state = "finished" if done["finished"] else f"unfinished: resumable from {args.dest}/checkpoint.pt"
    print(f"{args.dest}: step {done['step']} of {done['steps']} ({state}); wrote {', '.join(done['written'])}"
          + (f"; removed {', '.join(done['removed'])}" if done["removed"] else "")
          + f"; {done['bytes'] / 2**20:.2f} MB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
