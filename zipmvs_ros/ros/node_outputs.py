"""What ``zipmvs_node`` publishes, built from one depth result: points, diagnostics, statistics.

* :func:`depth_points`: confidence-filtered, strided world points of a depth map with colours.
* :class:`LatencyWindow`: bounded window of latencies with median / p90.
* :func:`diagnostics_message`: a diagnostic_msgs/DiagnosticArray with one status.
* :func:`process_rss_mb`: resident memory of this process.
"""
from __future__ import annotations

import os
import resource
from collections import deque
from collections.abc import Mapping

import cv2
import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from std_msgs.msg import Header

from zipmvs_ros.core.camera import backproject, validate_intrinsics, validate_pose
from zipmvs_ros.errors import ConfigError, InputError


def depth_points(depth_hw: np.ndarray, confidence_hw: np.ndarray, K: np.ndarray, world_T_cam: np.ndarray,
                 image_rgb: np.ndarray, min_confidence: float, stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """World points of the confident pixels of a depth map.

    Args:
        depth_hw: (h, w) z-depth, NaN / <= 0 invalid.
        confidence_hw: (h, w) in [0, 1]; pixels with confidence <= ``min_confidence`` are dropped.
        K: (3, 3) intrinsics at (h, w).
        world_T_cam: (4, 4) optical frame -> world.
        image_rgb: (H, W, 3) uint8 colours of the reference image (any size; resized to (h, w)).
        min_confidence: threshold in [0, 1).
        stride: keep pixels whose row and column are multiples of ``stride`` (>= 1).

    Returns:
        xyz: (N, 3) float32 world points (row-major pixel order); rgb: (N, 3) uint8.
    """
    depth = np.asarray(depth_hw, dtype=np.float32)
    conf = np.asarray(confidence_hw, dtype=np.float32)
    if depth.ndim != 2 or conf.shape != depth.shape:
        raise InputError(f"depth {depth.shape} and confidence {conf.shape} must be the same (h, w)")
    if stride < 1:
        raise ConfigError(f"stride must be >= 1, got {stride}")
    img = np.asarray(image_rgb)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise InputError(f"image must be (H, W, 3) uint8 RGB, got {img.shape} {img.dtype}")
    K = validate_intrinsics(K)
    T = validate_pose(world_T_cam)
    h, w = depth.shape
    if img.shape[:2] != (h, w):
        interp = cv2.INTER_AREA if img.shape[0] >= h else cv2.INTER_LINEAR
        img = cv2.resize(img, (w, h), interpolation=interp)
    keep = np.isfinite(depth) & (depth > 0.0) & (np.nan_to_num(conf, nan=0.0) > min_confidence)
    if stride > 1:
        grid = np.zeros_like(keep)
        grid[::stride, ::stride] = True
        keep &= grid
    pts_cam = backproject(np.where(keep, depth, np.nan), K)[keep]
    xyz = pts_cam @ T[:3, :3].T + T[:3, 3]
    return xyz.astype(np.float32), np.ascontiguousarray(img[keep], dtype=np.uint8)


class LatencyWindow:
    """The last ``size`` latencies (s) with median and 90th percentile."""

    def __init__(self, size: int = 200) -> None:
        if size < 1:
            raise ConfigError(f"latency window size must be >= 1, got {size}")
        self._values: deque[float] = deque(maxlen=size)
        self.count = 0

    def add(self, seconds: float) -> None:
        self._values.append(float(seconds))
        self.count += 1

    def __len__(self) -> int:
        return len(self._values)

    def percentile(self, q: float) -> float:
        """q-th percentile of the window (NaN when empty)."""
        if not self._values:
            return float("nan")
        return float(np.percentile(np.fromiter(self._values, float), q))

    @property
    def last(self) -> float:
        return self._values[-1] if self._values else float("nan")


def _fmt(value: object) -> str:
    if isinstance(value, float):
        return "nan" if not np.isfinite(value) else f"{value:.4g}"
    return str(value)


def diagnostics_message(stamp: Time, name: str, hardware_id: str, level: bytes, message: str,
                        values: Mapping[str, object]) -> DiagnosticArray:
    """DiagnosticArray with one DiagnosticStatus whose key/values are ``values`` (formatted)."""
    status = DiagnosticStatus(level=level, name=name, message=message, hardware_id=hardware_id,
                              values=[KeyValue(key=str(k), value=_fmt(v)) for k, v in values.items()])
    return DiagnosticArray(header=Header(stamp=stamp), status=[status])


def process_rss_mb() -> tuple[float, float]:
    """(current, peak) resident set size of this process in MB (current NaN where /proc is absent)."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # kB on Linux
    try:
        with open("/proc/self/statm", encoding="ascii") as f:
            pages = int(f.read().split()[1])
        current = pages * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):
        current = float("nan")
    return current, peak
