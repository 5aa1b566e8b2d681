"""The worker process of ``zipmvs-bench-trees``: runs ``DepthEstimator.estimate`` of one source tree.

Started as a script (``python tree_worker.py TREE CASES.npz WEIGHTS THREADS HEAP EAGER``) so that the
package it imports is the one in TREE, which may be an older checkout: it uses only APIs that have
stood since the first timed tree (``Frame``, ``DepthEstimator.from_weights(..., inference_hw=)``,
``estimate``, ``core.heap``; with EAGER 1 ``cpu_kernels=False``). It reads one case name a line on stdin, answers one JSON line on
stdout ({"case", "seconds"}), and on "save PATH" writes each case's last depth map to PATH (npz).
"""
from __future__ import annotations

import json
import sys
import time


def _frames(cases: dict, name: str, frame_cls: type) -> tuple[list, float, float, tuple[int, int]]:
    """The case's frames, depth bracket and inference size from the driver's npz."""
    n = int(cases[f"{name}/n"])
    frames = [
        frame_cls(image=cases[f"{name}/image{i}"], K=cases[f"{name}/K{i}"], world_T_cam=cases[f"{name}/pose{i}"], name=f"{name}{i}")
        for i in range(n)
    ]
    d_min, d_max = (float(v) for v in cases[f"{name}/range"])
    hw = tuple(int(v) for v in cases[f"{name}/hw"])
    return frames, d_min, d_max, hw


def main(argv: list[str]) -> int:
    tree, cases_path, weights, threads, heap, eager = argv[1], argv[2], argv[3], int(argv[4]), argv[5] == "1", argv[6] == "1"
    # The script's own folder (this tree's tools/) must not shadow anything; the tree goes first.
    sys.path[:] = [tree] + [p for p in sys.path[1:] if p != tree]
    import numpy as np
    import torch

    import zipmvs_ros
    from zipmvs_ros.core.frame import Frame
    from zipmvs_ros.core.pipeline import DepthEstimator

    torch.set_num_threads(threads)
    if heap:
        from zipmvs_ros.core.heap import retain_freed_memory

        retain_freed_memory()
    with np.load(cases_path) as data:
        cases = {k: data[k] for k in data.files}
    estimators: dict[tuple[int, int], DepthEstimator] = {}
    last: dict[str, np.ndarray] = {}
    print(json.dumps({"ready": zipmvs_ros.__file__, "aten": torch.backends.cpu.get_cpu_capability()}), flush=True)
    for line in sys.stdin:
        request = line.strip()
        if not request:
            continue
        if request.startswith("save "):
            np.savez(request[5:], **last)
            print(json.dumps({"saved": request[5:]}), flush=True)
            continue
        frames, d_min, d_max, hw = _frames(cases, request, Frame)
        if hw not in estimators:
            options = {"cpu_kernels": False} if eager else {}
            estimators[hw] = DepthEstimator.from_weights(weights, inference_hw=hw, **options)
        t0 = time.perf_counter()
        result = estimators[hw].estimate(frames[0], frames[1:], d_min, d_max)
        seconds = time.perf_counter() - t0
        last[request] = result.depth
        print(json.dumps({"case": request, "seconds": seconds}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv))
