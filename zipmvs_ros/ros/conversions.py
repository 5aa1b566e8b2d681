"""Time and header conversions shared by the message modules of ``zipmvs_ros.ros``.

The message conversions themselves live beside this module:

* :mod:`zipmvs_ros.ros.images` — sensor_msgs/Image <-> numpy (colour, mono, 32FC1 depth).
* :mod:`zipmvs_ros.ros.camera_info` — sensor_msgs/CameraInfo <-> :class:`core.rectify.CameraModel`.
* :mod:`zipmvs_ros.ros.poses` — PoseStamped / PoseWithCovarianceStamped / Odometry -> 4x4.
* :mod:`zipmvs_ros.ros.pointcloud` — numpy <-> sensor_msgs/PointCloud2 (x, y, z, rgb).
"""
from __future__ import annotations

from builtin_interfaces.msg import Time
from std_msgs.msg import Header

from zipmvs_ros.errors import InputError

NS_PER_S = 1_000_000_000


def stamp_to_ns(stamp: Time) -> int:
    """builtin_interfaces/Time -> integer nanoseconds."""
    return int(stamp.sec) * NS_PER_S + int(stamp.nanosec)


def ns_to_stamp(stamp_ns: int) -> Time:
    """Integer nanoseconds (>= 0) -> builtin_interfaces/Time."""
    stamp_ns = int(stamp_ns)
    if stamp_ns < 0:
        raise InputError(f"stamp must be >= 0 ns, got {stamp_ns}")
    sec, nanosec = divmod(stamp_ns, NS_PER_S)
    if sec >= 2**31:
        raise InputError(f"stamp {stamp_ns} ns does not fit builtin_interfaces/Time (int32 seconds)")
    return Time(sec=sec, nanosec=nanosec)


def make_header(stamp_ns: int, frame_id: str) -> Header:
    """std_msgs/Header with the given stamp (ns) and frame id."""
    return Header(stamp=ns_to_stamp(stamp_ns), frame_id=str(frame_id))
