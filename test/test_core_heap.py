"""The glibc heap settings the node and the tools apply."""
from __future__ import annotations

import ctypes

import pytest

from zipmvs_ros.core import heap


def test_settings_apply_on_glibc() -> None:
    assert heap.retain_freed_memory() is True


class _NoMallopt:
    """A C library without mallopt (musl, macOS)."""


def test_other_c_libraries_are_left_alone(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(ctypes, "CDLL", lambda name: _NoMallopt())
    assert heap.retain_freed_memory() is False


def test_a_refused_value_reports_false(monkeypatch: pytest.MonkeyPatch) -> None:
    class Refusing:
        @staticmethod
        def mallopt(param: int, value: int) -> int:
            return 0

    monkeypatch.setattr(ctypes, "CDLL", lambda name: Refusing())
    assert heap.retain_freed_memory() is False
