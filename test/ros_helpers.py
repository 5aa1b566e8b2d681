"""Helpers shared by the node-level tests (test_ros_*.py): bounded spinning and diagnostics reading."""
from __future__ import annotations

import time
from collections.abc import Callable, Sequence

from diagnostic_msgs.msg import DiagnosticArray
from rclpy.executors import Executor


def spin_until(executor: Executor, cond: Callable[[], bool], timeout_s: float) -> bool:
    """Spin ``executor`` until ``cond()`` holds or ``timeout_s`` passes; the final ``cond()``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        executor.spin_once(timeout_sec=0.05)
    return cond()


def node_status(diagnostics: Sequence[DiagnosticArray], prefix: str = "zipmvs_node") -> tuple[int, str, dict[str, str]]:
    """(level, message, key/values) of the newest status named ``prefix...`` ((0, "", {}) before any)."""
    for msg in reversed(diagnostics):
        for st in msg.status:
            if st.name.startswith(prefix):
                return int.from_bytes(st.level, "little"), st.message, {kv.key: kv.value for kv in st.values}
    return 0, "", {}
