"""Atomic file writes: a temporary file in the target's folder, fsync, then rename over the target.

A reader never sees a half-written file, and a failed write leaves any previous file intact.
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path


def atomic_write_bytes(target: str | Path, payload: bytes, fsync: bool = True) -> Path:
    """Write ``payload`` to ``target`` atomically; returns the target path."""
    target = Path(target)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(payload)
            if fsync:
                fh.flush()
                os.fsync(fh.fileno())
        os.chmod(tmp_name, 0o644)
        os.replace(tmp_name, target)
    except BaseException:
        try:
            os.unlink(tmp_name)
        except FileNotFoundError:
            pass
        raise
    return target
