"""FrameSync: interpolated poses at image stamps, waiting images, expiry, duplicates, loops."""
from __future__ import annotations

import numpy as np
import pytest

from zipmvs_ros.errors import ConfigError, InputError
from zipmvs_ros.core.frame_sync import FrameSync, ImageEvent
from zipmvs_ros.core.poses import AddResult, pose_from_xyz_quat

MS = 1_000_000


def _pose(x: float, yaw_deg: float = 0.0) -> np.ndarray:
    half = np.radians(yaw_deg) / 2.0
    return pose_from_xyz_quat([x, 0.0, 0.0], [0.0, 0.0, np.sin(half), np.cos(half)])


def test_image_between_poses_gets_the_interpolated_pose() -> None:
    sync: FrameSync[str] = FrameSync(tolerance_ns=100 * MS)
    sync.add_pose(0, _pose(0.0, 0.0))
    sync.add_pose(100 * MS, _pose(1.0, 90.0))
    assert sync.add_image(25 * MS, "a", arrival_s=0.0).event is ImageEvent.QUEUED
    out = sync.pop_ready(now_s=0.0)
    assert len(out.ready) == 1 and not out.dropped and len(sync) == 0
    pending, pose = out.ready[0]
    assert pending.item == "a"
    np.testing.assert_allclose(pose, _pose(0.25, 22.5), atol=1e-12)


def test_image_waits_for_a_later_pose_then_is_released_in_stamp_order() -> None:
    sync: FrameSync[int] = FrameSync(tolerance_ns=100 * MS, max_wait_s=1.0)
    sync.add_pose(0, _pose(0.0))
    sync.add_image(80 * MS, 2, arrival_s=0.0)
    sync.add_image(50 * MS, 1, arrival_s=0.0)
    assert not sync.pop_ready(now_s=0.5).ready and len(sync) == 2
    sync.add_pose(100 * MS, _pose(1.0))
    out = sync.pop_ready(now_s=0.6)
    assert [p.item for p, _ in out.ready] == [1, 2]
    assert out.ready[0][1][0, 3] == pytest.approx(0.5)


def test_exact_stamp_needs_no_bracket() -> None:
    sync: FrameSync[str] = FrameSync(tolerance_ns=0)
    sync.add_pose(7 * MS, _pose(3.0))
    sync.add_image(7 * MS, "x", arrival_s=0.0)
    out = sync.pop_ready(0.0)
    assert out.ready[0][1][0, 3] == 3.0


def test_gap_wider_than_tolerance_drops_at_once() -> None:
    sync: FrameSync[str] = FrameSync(tolerance_ns=50 * MS)
    sync.add_pose(0, _pose(0.0))
    sync.add_pose(200 * MS, _pose(1.0))
    sync.add_image(100 * MS, "gap", arrival_s=0.0)
    out = sync.pop_ready(now_s=0.0)
    assert not out.ready and [(p.item, e) for p, e in out.dropped] == [("gap", ImageEvent.NO_POSE)]


def test_image_without_pose_expires_after_max_wait() -> None:
    sync: FrameSync[str] = FrameSync(tolerance_ns=50 * MS, max_wait_s=0.5)
    sync.add_image(10 * MS, "late", arrival_s=1.0)
    assert not sync.pop_ready(now_s=1.4).dropped
    out = sync.pop_ready(now_s=1.6)
    assert [(p.item, e) for p, e in out.dropped] == [("late", ImageEvent.EXPIRED)] and len(sync) == 0


def test_pending_buffer_is_bounded_and_drops_the_oldest() -> None:
    sync: FrameSync[int] = FrameSync(tolerance_ns=MS, max_pending=3)
    for i in range(3):
        assert not sync.add_image(i * MS, i, arrival_s=0.0).dropped
    adm = sync.add_image(3 * MS, 3, arrival_s=0.0)
    assert adm.queued and [p.item for p in adm.dropped] == [0] and len(sync) == 3


def test_duplicates_of_waiting_and_released_images_are_rejected() -> None:
    sync: FrameSync[str] = FrameSync(tolerance_ns=MS)
    sync.add_image(5 * MS, "first", arrival_s=0.0)
    assert sync.add_image(5 * MS, "again", arrival_s=0.0).event is ImageEvent.DUPLICATE
    sync.add_pose(5 * MS, _pose(0.0))
    assert len(sync.pop_ready(0.0).ready) == 1
    adm = sync.add_image(5 * MS, "released twice", arrival_s=0.1)
    assert adm.event is ImageEvent.DUPLICATE and not adm.queued and len(sync) == 0


def test_backwards_stamps_reset_and_the_new_pass_works() -> None:
    sync: FrameSync[str] = FrameSync(tolerance_ns=100 * MS)
    for t in (0, 100, 200):
        sync.add_pose(t * MS, _pose(t / 100.0))
    sync.add_image(150 * MS, "end of pass", arrival_s=0.0)
    assert len(sync.pop_ready(0.0).ready) == 1
    sync.add_image(180 * MS, "waiting", arrival_s=0.0)
    sync.add_image(190 * MS, "waiting too", arrival_s=0.0)
    adm = sync.add_image(0, "loop start", arrival_s=0.1)   # stamps went back: a looping bag
    assert adm.event is ImageEvent.RESET and adm.queued and len(sync) == 1 and sync.resets == 1
    assert sync.add_pose(0, _pose(5.0)) is AddResult.RESET   # the pose buffer restarts too
    out = sync.pop_ready(0.1)
    assert [p.item for p, _ in out.ready] == ["loop start"] and out.ready[0][1][0, 3] == 5.0
    # After the reset, the earlier pass's stamps are no longer duplicates.
    sync.add_pose(150 * MS, _pose(6.0))
    assert sync.add_image(150 * MS, "second pass", arrival_s=0.2).event is ImageEvent.QUEUED


def test_bad_poses_and_config_are_rejected() -> None:
    sync: FrameSync[str] = FrameSync(tolerance_ns=MS)
    bad = np.eye(4)
    bad[0, 3] = np.nan
    with pytest.raises(InputError):
        sync.add_pose(0, bad)
    with pytest.raises(InputError):
        sync.add_pose(0, np.diag([2.0, 1.0, 1.0, 1.0]))
    assert len(sync.poses) == 0
    for kwargs in ({"tolerance_ns": -1}, {"tolerance_ns": 0, "max_pending": 0},
                   {"tolerance_ns": 0, "max_wait_s": 0.0}, {"tolerance_ns": 0, "recent_stamps": 0}):
        with pytest.raises(ConfigError):
            FrameSync(**kwargs)
