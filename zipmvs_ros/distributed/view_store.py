"""Finished views of a ``--ray`` run, one atomic file each, so an interrupted run can ``--resume``.

``<out>/.zipmvs-views/`` holds ``settings.json`` (what the views depend on) and one
``<view id>.npz`` per finished view: depth and confidence (H, W) float32, K (3, 3) and a JSON
header (frame index, sources, inference size, runtime, peak memory). Every file is written with
:func:`zipmvs_ros.core.atomic_io.atomic_write_bytes` (temporary file, fsync, rename), so a file
that exists is complete, and a view is written once: a second result for it is refused. The
folder is removed once the input's result is committed.
"""
from __future__ import annotations

import io
import json
import logging
import shutil
import zipfile
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from zipmvs_ros.core.atomic_io import atomic_write_bytes
from zipmvs_ros.errors import InputError
from zipmvs_ros.offline import ViewEstimate

LOG = logging.getLogger(__name__)

VIEW_DIR = ".zipmvs-views"
SETTINGS = "settings.json"


def _encode(view: ViewEstimate) -> bytes:
    header = {"index": view.index, "name": view.name, "sources": list(view.sources),
              "inference_hw": list(view.inference_hw), "runtime_s": view.runtime_s, "peak_mb": view.peak_mb,
              "peak_measured": view.peak_measured}
    buf = io.BytesIO()
    np.savez(buf, depth=view.depth, confidence=view.confidence, K=view.K,
             header=np.frombuffer(json.dumps(header).encode(), dtype=np.uint8))
    return buf.getvalue()


def _decode(payload: Path) -> ViewEstimate:
    with np.load(payload, allow_pickle=False) as data:
        header = json.loads(bytes(data["header"]).decode())
        return ViewEstimate(index=int(header["index"]), name=str(header["name"]),
                            sources=[int(j) for j in header["sources"]],
                            depth=np.ascontiguousarray(data["depth"], dtype=np.float32),
                            confidence=np.ascontiguousarray(data["confidence"], dtype=np.float32),
                            K=np.asarray(data["K"], dtype=np.float64),
                            inference_hw=(int(header["inference_hw"][0]), int(header["inference_hw"][1])),
                            runtime_s=float(header["runtime_s"]),
                            peak_mb=None if header["peak_mb"] is None else float(header["peak_mb"]),
                            peak_measured=bool(header["peak_measured"]))


class ViewStore:
    """The per-view files of one input's output folder.

    Args:
        root: the input's output folder.
        settings: JSON-serialisable description of everything a view depends on (weights,
            inference size, view selection); a resumed run must match it.
        resume: keep the views an earlier run left; False refuses them (unless ``overwrite``).
        overwrite: delete the views an earlier run left.

    Raises:
        InputError: views of an earlier run exist and neither ``resume`` nor ``overwrite``, or
            they were made with other settings.
    """

    def __init__(self, root: Path, settings: dict[str, Any], resume: bool, overwrite: bool) -> None:
        self.dir = Path(root) / VIEW_DIR
        self.written: list[str] = []
        settings_text = json.dumps(settings, sort_keys=True)
        if self.dir.exists():
            if overwrite:
                shutil.rmtree(self.dir)
            elif not resume:
                raise InputError(f"{self.dir} holds the views of an interrupted run; pass --resume to continue "
                                 "it or --overwrite to start again")
            else:
                old = self.dir / SETTINGS
                try:
                    old_text = json.dumps(json.loads(old.read_text(encoding="utf-8")), sort_keys=True)
                except (OSError, ValueError):
                    old_text = None
                if old_text != settings_text:
                    raise InputError(f"the views in {self.dir} were made with other settings (or its {SETTINGS} "
                                     "is missing); rerun with the same options, or --overwrite to start again")
        self.dir.mkdir(parents=True, exist_ok=True)
        if not (self.dir / SETTINGS).exists():
            atomic_write_bytes(self.dir / SETTINGS, (settings_text + "\n").encode())

    def path(self, name: str) -> Path:
        """File of view ``name``."""
        return self.dir / f"{name}.npz"

    def load(self, expected: dict[str, Sequence[int]]) -> dict[str, ViewEstimate]:
        """The finished views whose id is in ``expected`` and whose sources match it (id -> view).

        A file that cannot be read or disagrees is deleted with a warning (its view is recomputed).
        """
        done: dict[str, ViewEstimate] = {}
        for name, sources in expected.items():
            path = self.path(name)
            if not path.exists():
                continue
            try:
                view = _decode(path)
            except (OSError, ValueError, KeyError, zipfile.BadZipFile) as err:
                LOG.warning("%s cannot be read (%s); view %s is computed again", path, err, name)
                path.unlink()
                continue
            if view.name != name or list(view.sources) != list(sources):
                LOG.warning("%s belongs to another view selection; view %s is computed again", path, name)
                path.unlink()
                continue
            done[name] = view
        return done

    def save(self, view: ViewEstimate) -> Path:
        """Write ``view`` atomically (InputError if it was already written: a view is written once)."""
        path = self.path(view.name)
        if path.exists():
            raise InputError(f"view {view.name} was already written to {path}")
        atomic_write_bytes(path, _encode(view))
        self.written.append(view.name)
        return path

    def remove(self) -> None:
        """Delete the folder (after the input's result is committed)."""
        shutil.rmtree(self.dir, ignore_errors=True)
