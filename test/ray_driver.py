"""A ``zipmvs-reconstruct --ray`` driver with a fault injected, run by test_distributed_reconstruct.py.

Usage: ``python test/ray_driver.py MODE LOG_JSON -- <zipmvs-reconstruct arguments>``

MODE ``kill``: ``ray.kill`` the actor that returned the first result (its other views must be
retried elsewhere). MODE ``interrupt:N``: raise KeyboardInterrupt after the N-th stored view (an
interrupted run that ``--resume`` continues). LOG_JSON receives the views in the order the
driver stored them and the ids of the killed actors; the exit status is the tool's (130 when
interrupted).
"""
from __future__ import annotations

import json
import os
import sys
from pathlib import Path


def main(argv: list[str]) -> int:
    mode, log_path = argv[0], Path(argv[1])
    if argv[2] != "--":
        raise SystemExit("usage: ray_driver.py MODE LOG_JSON -- ARGS")
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    import ray

    from zipmvs_ros.distributed.job import run_job
    from zipmvs_ros.tools.cli_common import setup_logging
    from zipmvs_ros.tools.reconstruct import build_parser

    args = build_parser().parse_args(argv[3:])
    setup_logging(args.verbose)
    log: dict = {"stored": [], "killed": []}

    def hook(task, view, slot) -> None:
        log["stored"].append([task.job, view.name, slot.id])
        if mode == "kill" and not log["killed"]:
            ray.kill(slot.handle, no_restart=True)
            log["killed"].append(slot.id)
        if mode.startswith("interrupt:") and len(log["stored"]) >= int(mode.split(":")[1]):
            raise KeyboardInterrupt

    try:
        code = run_job(args, on_result=hook).exit_code
    except KeyboardInterrupt:
        code = 130
    log_path.write_text(json.dumps(log))
    return code


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
