"""Out-of-order stamps: one stray old stamp is dropped, a timeline that really went back restarts.

A looping bag or a restarted driver sends stamps older than the newest one seen and then goes on
forward from there; a driver glitch, an uninitialised header (stamp 0) or a message from another
source sends one old stamp among good ones. :class:`BackwardStampGuard` tells the two apart: a
stamp older than the newest accepted one is dropped unless it is the ``confirm``-th of a run of
backward stamps, each later than the one before (a new timeline), which answers RESET and follows
the new timeline from there. A stamp at or after the newest accepted one ends a backward run. No
clock is read: the stamps are the caller's.
"""
from __future__ import annotations

import enum

from zipmvs_ros.errors import ConfigError


class StampVerdict(enum.Enum):
    """What to do with a stamp (see :class:`BackwardStampGuard`)."""

    ACCEPT = "accept"
    DROP = "drop: older than the newest stamp, not (yet) a new timeline"
    RESET = "reset: a sustained backward jump, a new timeline starts here"


class BackwardStampGuard:
    """Drops isolated old stamps; confirms a reset after ``confirm`` coherent backward stamps.

    Args:
        confirm: backward stamps in a row, each later than the one before, that make a reset (>= 1;
            1 resets at the first older stamp).
    """

    def __init__(self, confirm: int = 3) -> None:
        if confirm < 1:
            raise ConfigError(f"confirm must be >= 1, got {confirm}")
        self.confirm = int(confirm)
        self._newest: int | None = None
        self._run: list[int] = []

    @property
    def newest_ns(self) -> int | None:
        """Newest accepted stamp (None before any, or after :meth:`reset`)."""
        return self._newest

    @property
    def backward_run(self) -> int:
        """Backward stamps in the current run (0 when the last stamp was accepted)."""
        return len(self._run)

    def reset(self) -> None:
        """Forget the timeline: the next stamp is accepted whatever it is."""
        self._newest = None
        self._run = []

    def check(self, stamp_ns: int) -> StampVerdict:
        """Judge one stamp (ns) and update the state."""
        stamp = int(stamp_ns)
        if self._newest is None or stamp >= self._newest:
            self._newest = stamp
            self._run = []
            return StampVerdict.ACCEPT
        if self._run and stamp <= self._run[-1]:
            self._run = []  # not going forward among themselves: no coherent new timeline
        self._run.append(stamp)
        if len(self._run) < self.confirm:
            return StampVerdict.DROP
        self._newest = stamp
        self._run = []
        return StampVerdict.RESET
