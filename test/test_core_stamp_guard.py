"""BackwardStampGuard: one stray old stamp is dropped; a coherent run of older stamps is a new timeline."""
from __future__ import annotations

import pytest

from zipmvs_ros.core.stamp_guard import BackwardStampGuard, StampVerdict
from zipmvs_ros.errors import ConfigError

A, D, R = StampVerdict.ACCEPT, StampVerdict.DROP, StampVerdict.RESET


def test_isolated_old_stamps_are_dropped_without_a_reset() -> None:
    g = BackwardStampGuard(confirm=3)
    assert [g.check(s) for s in (100, 200, 0, 300, 0, 0, 400, 400)] == [A, A, D, A, D, D, A, A]
    assert g.newest_ns == 400 and g.backward_run == 0


def test_a_sustained_jump_back_resets_at_the_confirming_stamp() -> None:
    g = BackwardStampGuard(confirm=3)
    assert [g.check(s) for s in (1000, 1100, 10, 20, 30, 40)] == [A, A, D, D, R, A]
    assert g.newest_ns == 40


def test_backward_stamps_that_do_not_go_forward_never_reset() -> None:
    g = BackwardStampGuard(confirm=2)
    assert [g.check(s) for s in (1000, 50, 40, 30, 20)] == [A, D, D, D, D]
    assert g.check(25) is R  # 20 then 25: two going forward


def test_confirm_one_resets_at_once_and_reset_forgets() -> None:
    g = BackwardStampGuard(confirm=1)
    assert [g.check(s) for s in (5, 3)] == [A, R]
    g.reset()
    assert g.newest_ns is None and g.check(1) is A
    with pytest.raises(ConfigError):
        BackwardStampGuard(confirm=0)
