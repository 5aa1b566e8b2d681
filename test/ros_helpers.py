"""Helpers shared by the node-level tests (test_ros_*.py): bounded spinning, diagnostics, node and replay processes."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.executors import Executor, SingleThreadedExecutor
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Image, PointCloud2

REPO = Path(__file__).resolve().parents[1]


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


class OutputProbe:
    """Test-side node that collects a zipmvs node's depth, points and /diagnostics.

    Args:
        context: an initialised rclpy context.
        ns: the node's namespace ("" for none).
    """

    def __init__(self, context: rclpy.Context, ns: str = "", name: str = "output_probe") -> None:
        self.node = rclpy.create_node(name, context=context)
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.node)
        self.depth: list[Image] = []
        self.points: list[PointCloud2] = []
        self.diagnostics: list[DiagnosticArray] = []
        qos = QoSProfile(depth=20, reliability=ReliabilityPolicy.RELIABLE)
        self.node.create_subscription(Image, f"{ns}/depth", self.depth.append, qos)
        self.node.create_subscription(PointCloud2, f"{ns}/points", self.points.append, qos)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self.diagnostics.append, QoSProfile(depth=50))

    def spin_until(self, cond: Callable[[], bool], timeout_s: float) -> bool:
        return spin_until(self.executor, cond, timeout_s)

    def values(self) -> dict[str, str]:
        return node_status(self.diagnostics)[2]

    def counter(self, name: str) -> int:
        return int(self.values().get(name, "0"))

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()


def node_args(ns: str, image: str, camera_info: str, pose: str, *params: str) -> list[str]:
    """``--ros-args`` of a zipmvs_node in namespace ``ns`` with the shipped config, its three inputs
    remapped to the given topics and each of ``params`` ("name:=value") as a ``-p`` override."""
    args = ["--ros-args", "-r", f"__ns:={ns}", "--params-file", str(REPO / "config" / "zipmvs.yaml"),
            "-r", f"image:={image}", "-r", f"camera_info:={camera_info}", "-r", f"pose:={pose}"]
    for param in params:
        args += ["-p", param]
    return args


def start_node(args: Sequence[str], log_path: Path, module: str = "zipmvs_ros.ros.node") -> subprocess.Popen[bytes]:
    """Start a node process (``python -m module --ros-args ...``) logging to ``log_path``."""
    with open(log_path, "wb") as log:
        return subprocess.Popen([sys.executable, "-m", module, *args], cwd=REPO, env=dict(os.environ),
                                stdout=log, stderr=subprocess.STDOUT)


def stop_node(proc: subprocess.Popen[bytes], sig: int = signal.SIGINT) -> int:
    """Stop a node process with ``sig`` (killed after 30 s); its exit status."""
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)
    return int(proc.returncode)


def replay(probe: OutputProbe, bag: Path, *extra: str, timeout_s: float = 120.0) -> str:
    """Play ``bag`` with zipmvs-replay (waiting for one subscriber) while the probe spins; its stdout."""
    proc = subprocess.Popen([sys.executable, "-m", "zipmvs_ros.tools.replay", str(bag), "--wait-subscribers", "1",
                             "--wait-timeout", "60", *extra], cwd=REPO, env=dict(os.environ),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert probe.spin_until(lambda: proc.poll() is not None, timeout_s), "replay did not finish"
    finally:
        if proc.poll() is None:
            proc.kill()
        out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    return out
