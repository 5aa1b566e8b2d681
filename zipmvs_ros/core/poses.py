"""Rigid-pose utilities: quaternions, SLERP, a time-indexed pose buffer and camera extrinsics.

Conventions:

* Quaternions are ``(x, y, z, w)`` as in ROS ``geometry_msgs/Quaternion``; Hamilton product,
  the rotation matrix maps body coordinates into the parent frame.
* Poses are 4x4 float64 matrices named ``parent_T_child`` (see ``core/camera.py``).
* Stamps are integer nanoseconds.

Quaternion validation: a quaternion whose norm differs from 1 by less than
``QUAT_NORM_TOLERANCE`` (1e-3) is silently renormalised (float32 round-trips and printed
calibration values drift by that much); a larger deviation, a zero quaternion or NaN/Inf is
rejected with :class:`InputError`, since it almost always means an uninitialised or
corrupted message.
"""
from __future__ import annotations

import bisect
import enum
import logging
from collections import deque
from collections.abc import Sequence

import numpy as np

from zipmvs_ros.core.camera import validate_pose
from zipmvs_ros.errors import InputError

LOG = logging.getLogger(__name__)

QUAT_NORM_TOLERANCE = 1e-3


def validate_quaternion(q_xyzw: Sequence[float] | np.ndarray, tolerance: float = QUAT_NORM_TOLERANCE) -> np.ndarray:
    """Check a quaternion and return it normalised.

    Args:
        q_xyzw: (4,) quaternion (x, y, z, w).
        tolerance: largest accepted ``|1 - |q||``; smaller deviations are renormalised.

    Returns:
        (4,) float64 unit quaternion.

    Raises:
        InputError: wrong shape, NaN/Inf, or norm off by ``tolerance`` or more.
    """
    q = np.asarray(q_xyzw, dtype=np.float64)
    if q.shape != (4,):
        raise InputError(f"quaternion must have 4 components (x, y, z, w), got shape {q.shape}")
    if not np.all(np.isfinite(q)):
        raise InputError(f"quaternion contains NaN or Inf: {q.tolist()}")
    norm = float(np.linalg.norm(q))
    if abs(1.0 - norm) >= tolerance:
        raise InputError(
            f"quaternion {q.tolist()} has norm {norm:.6f}; a unit quaternion (x, y, z, w) is required "
            f"(deviations below {tolerance} are renormalised)"
        )
    return q / norm


def quat_to_rotmat(q_xyzw: Sequence[float] | np.ndarray) -> np.ndarray:
    """Rotation matrix of a unit quaternion.

    Args:
        q_xyzw: (4,) quaternion (x, y, z, w); validated with :func:`validate_quaternion`.

    Returns:
        (3, 3) float64 rotation matrix.
    """
    x, y, z, w = validate_quaternion(q_xyzw)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotmat_to_quat(R: np.ndarray) -> np.ndarray:
    """Unit quaternion of a rotation matrix (Shepperd's method, stable for every angle).

    Args:
        R: (3, 3) rotation matrix (orthonormal, det +1 within 1e-4).

    Returns:
        (4,) float64 quaternion (x, y, z, w) with w >= 0.
    """
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3):
        raise InputError(f"rotation matrix must be 3x3, got shape {R.shape}")
    T = np.eye(4)
    T[:3, :3] = R
    validate_pose(T, name="rotation matrix")
    trace = R[0, 0] + R[1, 1] + R[2, 2]
    diag = np.array([R[0, 0], R[1, 1], R[2, 2], trace])
    k = int(np.argmax(diag))
    if k == 3:
        s = 2.0 * np.sqrt(1.0 + trace)
        q = np.array([(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, 0.25 * s])
    elif k == 0:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = np.array([0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s, (R[2, 1] - R[1, 2]) / s])
    elif k == 1:
        s = 2.0 * np.sqrt(1.0 - R[0, 0] + R[1, 1] - R[2, 2])
        q = np.array([(R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s, (R[0, 2] - R[2, 0]) / s])
    else:
        s = 2.0 * np.sqrt(1.0 - R[0, 0] - R[1, 1] + R[2, 2])
        q = np.array([(R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s, (R[1, 0] - R[0, 1]) / s])
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q


def slerp(q0_xyzw: np.ndarray, q1_xyzw: np.ndarray, t: float) -> np.ndarray:
    """Spherical linear interpolation along the shorter arc.

    Args:
        q0_xyzw: (4,) start quaternion (x, y, z, w).
        q1_xyzw: (4,) end quaternion.
        t: fraction in [0, 1] (values outside extrapolate along the same arc).

    Returns:
        (4,) unit quaternion; ``t=0`` gives q0, ``t=1`` gives q1 (up to sign).
    """
    q0 = validate_quaternion(q0_xyzw)
    q1 = validate_quaternion(q1_xyzw)
    dot = float(np.dot(q0, q1))
    if dot < 0.0:
        q1 = -q1
        dot = -dot
    if dot > 1.0 - 1e-10:
        # Angles below ~1e-5 rad: the chord is the arc to machine precision.
        q = q0 + t * (q1 - q0)
        return q / np.linalg.norm(q)
    theta = np.arccos(min(dot, 1.0))
    sin_theta = np.sin(theta)
    q = (np.sin((1.0 - t) * theta) * q0 + np.sin(t * theta) * q1) / sin_theta
    return q / np.linalg.norm(q)


def pose_from_xyz_quat(xyz: Sequence[float] | np.ndarray, q_xyzw: Sequence[float] | np.ndarray) -> np.ndarray:
    """Build a 4x4 ``parent_T_child`` from a translation (3,) and a quaternion (4,) (x, y, z, w)."""
    t = np.asarray(xyz, dtype=np.float64)
    if t.shape != (3,):
        raise InputError(f"translation must have 3 components (x, y, z), got shape {t.shape}")
    if not np.all(np.isfinite(t)):
        raise InputError(f"translation contains NaN or Inf: {t.tolist()}")
    T = np.eye(4)
    T[:3, :3] = quat_to_rotmat(q_xyzw)
    T[:3, 3] = t
    return T


def pose_to_xyz_quat(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split a rigid 4x4 into translation (3,) and quaternion (4,) (x, y, z, w), w >= 0."""
    T = validate_pose(T, name="pose")
    return T[:3, 3].copy(), rotmat_to_quat(T[:3, :3])


def interpolate_pose(a_T_b0: np.ndarray, a_T_b1: np.ndarray, t: float) -> np.ndarray:
    """Interpolate two rigid poses: linear in translation, SLERP in rotation.

    Args:
        a_T_b0: (4, 4) pose at t=0.
        a_T_b1: (4, 4) pose at t=1.
        t: fraction in [0, 1].

    Returns:
        (4, 4) float64 pose.
    """
    x0, q0 = pose_to_xyz_quat(a_T_b0)
    x1, q1 = pose_to_xyz_quat(a_T_b1)
    return pose_from_xyz_quat(x0 + t * (x1 - x0), slerp(q0, q1, t))


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle of a (3, 3) rotation matrix in degrees, in [0, 180]."""
    R = np.asarray(R, dtype=np.float64)
    c = (np.trace(R) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def camera_pose(world_T_body: np.ndarray, body_T_cam: np.ndarray) -> np.ndarray:
    """Compose a body pose with the fixed body -> camera-optical extrinsic.

    Args:
        world_T_body: (4, 4) pose of the body (e.g. ``base_link`` or the odometry child frame).
        body_T_cam: (4, 4) pose of the camera optical frame in the body frame.

    Returns:
        (4, 4) ``world_T_cam``.
    """
    return validate_pose(world_T_body, "world_T_body") @ validate_pose(body_T_cam, "body_T_cam")


def extrinsic_from_params(xyz: Sequence[float], q_xyzw: Sequence[float]) -> np.ndarray:
    """``body_T_cam`` from node parameters: translation [x, y, z] (m) and quaternion [x, y, z, w].

    Example: a camera looking along the body's +x with REP 103 axes (body x forward, y left, z up)
    has ``q_xyzw = [-0.5, 0.5, -0.5, 0.5]``.
    """
    if len(xyz) != 3:
        raise InputError(f"extrinsic translation needs 3 values [x, y, z], got {list(xyz)}")
    if len(q_xyzw) != 4:
        raise InputError(f"extrinsic rotation needs 4 values [x, y, z, w], got {list(q_xyzw)}")
    return pose_from_xyz_quat(xyz, q_xyzw)


class AddResult(enum.Enum):
    """What :meth:`PoseBuffer.add` did with a sample."""

    APPENDED = "appended"
    INSERTED = "inserted"  # slightly out of order, inside the reorder window
    REPLACED = "replaced"  # same stamp as a stored sample: the newer value wins
    RESET = "reset"  # time jumped backwards: buffer cleared, sample starts a new history


class PoseBuffer:
    """Bounded, time-ordered history of ``(stamp_ns, world_T_body)`` samples.

    Stamps going backwards by more than ``reorder_window_ns`` (a looping bag, a restarted
    driver, sim time reset) clear the history: the sample starts a new one, ``resets`` is
    incremented (logged at debug level: the caller says it, throttled) and :meth:`add` returns ``AddResult.RESET``. Smaller
    backward steps are inserted in order. A stamp equal to a stored one replaces it.
    """

    def __init__(self, max_len: int = 2000, reorder_window_ns: int = 0) -> None:
        """Args:
            max_len: most samples kept; the oldest is dropped beyond it (>= 2).
            reorder_window_ns: largest backward step treated as reordering rather than a reset.
        """
        if max_len < 2:
            raise InputError(f"PoseBuffer max_len must be >= 2, got {max_len}")
        if reorder_window_ns < 0:
            raise InputError(f"reorder_window_ns must be >= 0, got {reorder_window_ns}")
        self._max_len = int(max_len)
        self._reorder_window_ns = int(reorder_window_ns)
        self._stamps: deque[int] = deque()
        self._poses: deque[np.ndarray] = deque()
        self.resets = 0

    def __len__(self) -> int:
        return len(self._stamps)

    @property
    def time_range_ns(self) -> tuple[int, int] | None:
        """(first, last) stamp held, or None when empty."""
        if not self._stamps:
            return None
        return self._stamps[0], self._stamps[-1]

    def clear(self) -> None:
        """Drop every sample (``resets`` is left as is)."""
        self._stamps.clear()
        self._poses.clear()

    def add(self, stamp_ns: int, world_T_body: np.ndarray) -> AddResult:
        """Store one sample.

        Args:
            stamp_ns: sample time (ns, >= 0).
            world_T_body: (4, 4) rigid pose; validated (finite, orthonormal rotation).

        Returns:
            What happened to the sample (see :class:`AddResult`).
        """
        stamp_ns = int(stamp_ns)
        if stamp_ns < 0:
            raise InputError(f"pose stamp must be >= 0 ns, got {stamp_ns}")
        T = validate_pose(world_T_body, name="world_T_body").copy()
        if not self._stamps or stamp_ns > self._stamps[-1]:
            self._append(stamp_ns, T)
            return AddResult.APPENDED
        if stamp_ns == self._stamps[-1]:
            self._poses[-1] = T
            return AddResult.REPLACED
        if self._stamps[-1] - stamp_ns > self._reorder_window_ns:
            LOG.debug(  # the caller reports it, throttled (a looping bag does this every pass)
                "pose stamps went back from %d ns to %d ns (looping bag or restarted source): "
                "clearing %d buffered poses",
                self._stamps[-1], stamp_ns, len(self._stamps),
            )
            self.clear()
            self.resets += 1
            self._append(stamp_ns, T)
            return AddResult.RESET
        i = bisect.bisect_left(self._stamps, stamp_ns)
        if self._stamps[i] == stamp_ns:
            self._poses[i] = T
            return AddResult.REPLACED
        self._stamps.insert(i, stamp_ns)
        self._poses.insert(i, T)
        self._trim()
        return AddResult.INSERTED

    def add_xyz_quat(self, stamp_ns: int, xyz: Sequence[float], q_xyzw: Sequence[float]) -> AddResult:
        """:meth:`add` from a translation (3,) and a quaternion (x, y, z, w)."""
        return self.add(stamp_ns, pose_from_xyz_quat(xyz, q_xyzw))

    def interpolate(self, stamp_ns: int, tolerance_ns: int) -> np.ndarray | None:
        """Pose at ``stamp_ns`` from the two samples that bracket it.

        Args:
            stamp_ns: query time (ns).
            tolerance_ns: largest gap between the bracketing samples that is interpolated.

        Returns:
            (4, 4) pose (a copy; exact sample when a stamp matches), or None when the query is
            before the first / after the last sample or the bracketing gap exceeds
            ``tolerance_ns``. No extrapolation is done.
        """
        if tolerance_ns < 0:
            raise InputError(f"tolerance_ns must be >= 0, got {tolerance_ns}")
        stamp_ns = int(stamp_ns)
        if not self._stamps or stamp_ns < self._stamps[0] or stamp_ns > self._stamps[-1]:
            return None
        i = bisect.bisect_left(self._stamps, stamp_ns)
        if self._stamps[i] == stamp_ns:
            return self._poses[i].copy()
        t0, t1 = self._stamps[i - 1], self._stamps[i]
        if t1 - t0 > tolerance_ns:
            return None
        return interpolate_pose(self._poses[i - 1], self._poses[i], (stamp_ns - t0) / (t1 - t0))

    def _append(self, stamp_ns: int, T: np.ndarray) -> None:
        self._stamps.append(stamp_ns)
        self._poses.append(T)
        self._trim()

    def _trim(self) -> None:
        while len(self._stamps) > self._max_len:
            self._stamps.popleft()
            self._poses.popleft()
