"""Pose discontinuities: motion between two consecutive poses that no camera can make in the time between.

SLAM and odometry sources jump when they relocalise, close a loop hard or restart their map: the
trajectory moves by metres (or turns) from one sample to the next and goes on from there. Keyframes
and every estimate derived from them (scene depth, depth ranges, fused views) then mix two
incompatible worlds. :class:`PoseJumpDetector` compares each pose with the previous one and reports
a :class:`PoseJump` when

    distance / max(dt, min_dt_s) > max_speed_mps   or   angle / max(dt, min_dt_s) > max_angular_speed_dps

(``dt`` from the stamps; ``min_dt_s`` keeps pose noise of a fast stream from looking like speed).
A bound of 0 disables that test. No clock is read: stamps are the caller's.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from zipmvs_ros.core.poses import rotation_angle_deg
from zipmvs_ros.errors import ConfigError


@dataclass(frozen=True)
class PoseJump:
    """Motion between two consecutive poses beyond the bounds.

    Attributes:
        dt_s: time between the two stamps (s).
        distance_m: distance between the two positions (pose units).
        angle_deg: rotation between the two orientations (degrees).
        speed_mps, angular_speed_dps: the rates they imply (over ``max(dt, min_dt_s)``).
    """

    dt_s: float
    distance_m: float
    angle_deg: float
    speed_mps: float
    angular_speed_dps: float

    def describe(self) -> str:
        """One line: how far it moved and turned in how long."""
        return (f"moved {self.distance_m:.4g} m and turned {self.angle_deg:.3g} deg in {self.dt_s:.3g} s "
                f"({self.speed_mps:.4g} m/s, {self.angular_speed_dps:.4g} deg/s)")


class PoseJumpDetector:
    """Flags consecutive poses whose implied speed exceeds a bound (see the module docstring).

    Args:
        max_speed_mps: largest plausible speed (pose units / s); 0 disables the test.
        max_angular_speed_dps: largest plausible angular speed (deg / s); 0 disables the test.
        min_dt_s: shortest time the rates are computed over (s, > 0).
    """

    def __init__(self, max_speed_mps: float, max_angular_speed_dps: float, min_dt_s: float = 0.01) -> None:
        for name, value in (("max_speed_mps", max_speed_mps), ("max_angular_speed_dps", max_angular_speed_dps)):
            if not (np.isfinite(value) and value >= 0):
                raise ConfigError(f"{name} must be >= 0 (0 disables the test), got {value}")
        if not (np.isfinite(min_dt_s) and min_dt_s > 0):
            raise ConfigError(f"min_dt_s must be > 0, got {min_dt_s}")
        self.max_speed_mps = float(max_speed_mps)
        self.max_angular_speed_dps = float(max_angular_speed_dps)
        self.min_dt_s = float(min_dt_s)
        self._last: tuple[int, np.ndarray] | None = None

    @property
    def enabled(self) -> bool:
        return self.max_speed_mps > 0 or self.max_angular_speed_dps > 0

    def reset(self) -> None:
        """Forget the previous pose (the next one is compared with nothing)."""
        self._last = None

    def check(self, stamp_ns: int, world_T_body: np.ndarray) -> PoseJump | None:
        """Compare a pose with the previous one and remember it.

        Args:
            stamp_ns: its stamp (ns); a stamp not after the previous one is remembered, never flagged.
            world_T_body: (4, 4) rigid pose.

        Returns:
            The jump, or None when the motion is within the bounds (or there is no previous pose).
        """
        last, self._last = self._last, (int(stamp_ns), np.asarray(world_T_body, dtype=np.float64).copy())
        if last is None or not self.enabled or int(stamp_ns) <= last[0]:
            return None
        dt = (int(stamp_ns) - last[0]) / 1e9
        a, b = last[1], self._last[1]
        distance = float(np.linalg.norm(b[:3, 3] - a[:3, 3]))
        angle = rotation_angle_deg(a[:3, :3].T @ b[:3, :3])
        span = max(dt, self.min_dt_s)
        speed, turn = distance / span, angle / span
        too_fast = self.max_speed_mps > 0 and speed > self.max_speed_mps
        too_quick = self.max_angular_speed_dps > 0 and turn > self.max_angular_speed_dps
        if too_fast or too_quick:
            return PoseJump(dt, distance, angle, speed, turn)
        return None
