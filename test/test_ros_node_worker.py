"""The node's worker thread (newest wins, bounded, error isolation) and output helpers."""
from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticStatus

from zipmvs_ros.errors import ConfigError, InputError
from zipmvs_ros.ros.node_outputs import LatencyWindow, depth_points, diagnostics_message, process_rss_mb
from zipmvs_ros.ros.node_worker import InferenceWorker, LatestSlot
from zipmvs_ros.ros.conversions import ns_to_stamp

WAIT_S = 10.0


def _wait(cond, timeout_s: float = WAIT_S) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.005)
    return cond()


def test_latest_slot_keeps_only_the_newest() -> None:
    slot: LatestSlot[int] = LatestSlot()
    assert slot.put(1) is None
    assert slot.put(2) == 1 and slot.put(3) == 2 and len(slot) == 1
    assert slot.get(0.0) == 3 and slot.get(0.0) is None
    slot.close()
    assert slot.get(None) is None  # closed: returns at once instead of blocking


def test_slow_worker_processes_the_newest_and_counts_drops() -> None:
    gate = threading.Event()
    started = threading.Event()
    done: list[int] = []

    def handler(job: int) -> None:
        started.set()
        gate.wait(WAIT_S)
        done.append(job)

    worker: InferenceWorker[int] = InferenceWorker(handler, lambda job, err: None)
    worker.start()
    try:
        assert not worker.submit(0)
        assert started.wait(WAIT_S)  # job 0 is running; the next ones queue up in the slot of one
        drops = [worker.submit(i) for i in range(1, 6)]
        assert drops == [False, True, True, True, True]
        assert worker.pending == 1
        gate.set()
        assert _wait(lambda: worker.stats().processed == 2)
        assert done == [0, 5]
        s = worker.stats()
        assert (s.submitted, s.dropped, s.processed, s.failed) == (6, 4, 2, 0)
    finally:
        gate.set()
        assert worker.stop(WAIT_S)


def test_a_failing_job_is_reported_and_the_worker_goes_on() -> None:
    errors: list[tuple[int, str]] = []
    done: list[int] = []

    def handler(job: int) -> None:
        if job == 1:
            raise InputError("bad job")
        done.append(job)

    worker: InferenceWorker[int] = InferenceWorker(handler, lambda job, err: errors.append((job, str(err))))
    worker.start()
    try:
        worker.submit(1)
        assert _wait(lambda: worker.stats().failed == 1)
        worker.submit(2)
        assert _wait(lambda: done == [2])
        assert errors == [(1, "bad job")] and worker.stats().processed == 1
    finally:
        assert worker.stop(WAIT_S)
    assert not worker.submit(3)  # stopped: nothing is queued any more
    with pytest.raises(ConfigError):
        worker.start()


def test_depth_points_lift_confident_pixels_into_the_world() -> None:
    h, w = 4, 6
    K = np.array([[10.0, 0.0, 2.5], [0.0, 10.0, 1.5], [0.0, 0.0, 1.0]])
    depth = np.full((h, w), 2.0, np.float32)
    depth[0, 0] = np.nan
    conf = np.full((h, w), 0.9, np.float32)
    conf[1, 1] = 0.2
    T = np.eye(4)
    T[:3, 3] = [1.0, 2.0, 3.0]
    image = np.zeros((h, w, 3), np.uint8)
    image[..., 0] = np.arange(w, dtype=np.uint8)[None, :] * 10
    xyz, rgb = depth_points(depth, conf, K, T, image, min_confidence=0.5)
    assert xyz.shape == (h * w - 2, 3) and rgb.shape == (h * w - 2, 3) and xyz.dtype == np.float32
    # Pixel (row 0, col 1) -> camera ((1 - 2.5) / 10 * 2, (0 - 1.5) / 10 * 2, 2) -> world + t.
    np.testing.assert_allclose(xyz[0], [1.0 - 0.3, 2.0 - 0.3, 5.0], atol=1e-6)
    assert rgb[0].tolist() == [10, 0, 0]
    xyz2, _ = depth_points(depth, conf, K, T, image, min_confidence=0.5, stride=2)
    # rows 0, 2 and cols 0, 2, 4 minus the NaN at (0, 0)
    assert xyz2.shape == (5, 3)
    with pytest.raises(InputError):
        depth_points(depth, conf[:2], K, T, image, 0.5)
    with pytest.raises(ConfigError):
        depth_points(depth, conf, K, T, image, 0.5, stride=0)


def test_depth_points_resize_colours_to_the_depth_resolution() -> None:
    K = np.array([[5.0, 0.0, 1.5], [0.0, 5.0, 1.5], [0.0, 0.0, 1.0]])
    image = np.full((8, 8, 3), 200, np.uint8)
    xyz, rgb = depth_points(np.ones((4, 4)), np.ones((4, 4)), K, np.eye(4), image, 0.0)
    assert xyz.shape == (16, 3) and np.all(rgb == 200)


def test_latency_window_and_diagnostics_message() -> None:
    lat = LatencyWindow(size=3)
    assert np.isnan(lat.percentile(50))
    for v in (10.0, 1.0, 2.0, 3.0):
        lat.add(v)
    assert len(lat) == 3 and lat.count == 4 and lat.last == 3.0 and lat.percentile(50) == 2.0
    msg = diagnostics_message(ns_to_stamp(5), "zipmvs_node: depth", "/zipmvs_node", DiagnosticStatus.WARN,
                              "drops", {"latency_median_s": 0.123456, "dropped": 3, "peak": float("nan")})
    st = msg.status[0]
    assert st.level == DiagnosticStatus.WARN and st.hardware_id == "/zipmvs_node"
    assert {kv.key: kv.value for kv in st.values} == {"latency_median_s": "0.1235", "dropped": "3", "peak": "nan"}
    rss, peak = process_rss_mb()
    assert 0 < rss <= peak * 1.5
