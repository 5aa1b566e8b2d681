"""Image <-> pose time association with a bounded buffer of images that wait for their pose.

:class:`FrameSync` keeps the pose stream in a :class:`zipmvs_ros.core.poses.PoseBuffer` and the
images that arrived before a pose bracketing their stamp in a small pending buffer. Rules:

* An image is *ready* when ``PoseBuffer.interpolate(stamp, tolerance)`` gives a pose: linear +
  SLERP between the two samples that bracket the stamp, at most ``tolerance_ns`` apart (an exact
  stamp match needs no bracket). No extrapolation.
* An image bracketed by poses further apart than the tolerance can never get a pose: it is dropped
  at once (``NO_POSE``). An image before the first or after the last pose waits, at most
  ``max_wait_s`` of arrival time (``EXPIRED``); more than ``max_pending`` waiting images drop the
  oldest (``OVERFLOW``).
* An image whose stamp equals a waiting or recently released one is a duplicate (not queued).
  A stamp older than the last released image (a looping bag, a restarted driver) clears the waiting
  images and the duplicate memory and starts again (``RESET``, the image is queued).

Times: stamps are integer nanoseconds; arrival times are seconds of a monotonic clock supplied by the
caller, so the class itself reads no clock and is deterministic under test.
"""
from __future__ import annotations

import enum
import logging
from collections import deque
from dataclasses import dataclass, field
from typing import Generic, TypeVar

import numpy as np

from zipmvs_ros.errors import ConfigError
from zipmvs_ros.core.poses import AddResult, PoseBuffer

LOG = logging.getLogger(__name__)

T = TypeVar("T")


class ImageEvent(enum.Enum):
    """What :meth:`FrameSync.add_image` did, or why a waiting image was dropped."""

    QUEUED = "queued"
    RESET = "time went backwards: waiting images cleared, image queued"
    DUPLICATE = "duplicate stamp: dropped"
    OVERFLOW = "too many images waiting for a pose: oldest dropped"
    EXPIRED = "no pose arrived in time"
    NO_POSE = "the poses around the image stamp are further apart than the tolerance"


@dataclass
class PendingImage(Generic[T]):
    """An image waiting for its pose.

    Attributes:
        stamp_ns: image stamp (ns).
        arrival_s: monotonic arrival time (s).
        item: whatever the caller stores with it (e.g. the decoded image).
    """

    stamp_ns: int
    arrival_s: float
    item: T


@dataclass
class ImageAdmission(Generic[T]):
    """Result of :meth:`FrameSync.add_image`.

    Attributes:
        event: QUEUED, RESET (queued after a reset) or DUPLICATE (not queued).
        dropped: waiting images pushed out to make room (OVERFLOW), oldest first.
    """

    event: ImageEvent
    dropped: list[PendingImage[T]] = field(default_factory=list)

    @property
    def queued(self) -> bool:
        """True when the image now waits in the buffer."""
        return self.event in (ImageEvent.QUEUED, ImageEvent.RESET)


@dataclass
class SyncOutput(Generic[T]):
    """Result of :meth:`FrameSync.pop_ready`.

    Attributes:
        ready: (image, world_T_body (4, 4)) pairs, oldest stamp first.
        dropped: (image, EXPIRED or NO_POSE) pairs.
    """

    ready: list[tuple[PendingImage[T], np.ndarray]] = field(default_factory=list)
    dropped: list[tuple[PendingImage[T], ImageEvent]] = field(default_factory=list)


class FrameSync(Generic[T]):
    """Associates images with interpolated poses (see the module docstring). Not thread-safe.

    Args:
        tolerance_ns: largest gap between the two poses an image stamp is interpolated between (>= 0).
        max_pending: most images waiting for a pose (>= 1).
        max_wait_s: longest an image waits for a pose, in arrival time (> 0).
        pose_history: most pose samples kept (>= 2).
        recent_stamps: how many released image stamps are remembered to catch duplicates (>= 1).
    """

    def __init__(self, tolerance_ns: int, max_pending: int = 10, max_wait_s: float = 1.0,
                 pose_history: int = 2000, recent_stamps: int = 64) -> None:
        if tolerance_ns < 0:
            raise ConfigError(f"pose tolerance must be >= 0 ns, got {tolerance_ns}")
        if max_pending < 1:
            raise ConfigError(f"max_pending must be >= 1, got {max_pending}")
        if not max_wait_s > 0:
            raise ConfigError(f"max_wait_s must be > 0, got {max_wait_s}")
        if recent_stamps < 1:
            raise ConfigError(f"recent_stamps must be >= 1, got {recent_stamps}")
        self.tolerance_ns = int(tolerance_ns)
        self.max_pending = int(max_pending)
        self.max_wait_s = float(max_wait_s)
        self.poses = PoseBuffer(max_len=pose_history)
        self._pending: list[PendingImage[T]] = []
        self._recent: deque[int] = deque(maxlen=recent_stamps)
        self._last_released: int | None = None
        self.resets = 0

    def __len__(self) -> int:
        """Number of images waiting."""
        return len(self._pending)

    def add_pose(self, stamp_ns: int, world_T_body: np.ndarray) -> AddResult:
        """Store a pose sample ((4, 4), validated by PoseBuffer; InputError when not rigid/finite)."""
        return self.poses.add(stamp_ns, world_T_body)

    def add_image(self, stamp_ns: int, item: T, arrival_s: float) -> ImageAdmission[T]:
        """Queue an image until its pose is known.

        Args:
            stamp_ns: image stamp (ns).
            item: caller data kept with the image.
            arrival_s: monotonic arrival time (s).
        """
        stamp_ns = int(stamp_ns)
        event = ImageEvent.QUEUED
        if self._last_released is not None and stamp_ns < self._last_released:
            LOG.info("image stamp %d ns is older than the last released %d ns: clearing %d waiting images",
                     stamp_ns, self._last_released, len(self._pending))
            self._pending.clear()
            self._recent.clear()
            self._last_released = None
            self.resets += 1
            event = ImageEvent.RESET
        elif stamp_ns in self._recent or any(p.stamp_ns == stamp_ns for p in self._pending):
            return ImageAdmission(ImageEvent.DUPLICATE)
        self._pending.append(PendingImage(stamp_ns, float(arrival_s), item))
        self._pending.sort(key=lambda p: p.stamp_ns)
        dropped: list[PendingImage[T]] = []
        while len(self._pending) > self.max_pending:
            dropped.append(self._pending.pop(0))
        return ImageAdmission(event, dropped)

    def pop_ready(self, now_s: float) -> SyncOutput[T]:
        """Release the images that have a pose and drop those that can't get one.

        Args:
            now_s: current monotonic time (s), same clock as the arrival times.
        """
        out: SyncOutput[T] = SyncOutput()
        keep: list[PendingImage[T]] = []
        span = self.poses.time_range_ns
        for pending in self._pending:
            pose = self.poses.interpolate(pending.stamp_ns, self.tolerance_ns)
            if pose is not None:
                out.ready.append((pending, pose))
            elif span is not None and span[0] <= pending.stamp_ns <= span[1]:
                out.dropped.append((pending, ImageEvent.NO_POSE))
            elif now_s - pending.arrival_s > self.max_wait_s:
                out.dropped.append((pending, ImageEvent.EXPIRED))
            else:
                keep.append(pending)
        self._pending = keep
        for pending, _ in out.ready:
            self._recent.append(pending.stamp_ns)
            if self._last_released is None or pending.stamp_ns > self._last_released:
                self._last_released = pending.stamp_ns
        return out

    def drop_waiting(self) -> int:
        """Drop the waiting images and the duplicate memory, keep the poses; how many images were dropped."""
        n = len(self._pending)
        self._pending.clear()
        self._recent.clear()
        self._last_released = None
        return n

    def clear(self) -> None:
        """Drop waiting images, poses and the duplicate memory."""
        self._pending.clear()
        self._recent.clear()
        self._last_released = None
        self.poses.clear()
