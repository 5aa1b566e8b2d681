"""Disk cache of training samples, so each synthetic scene is rendered once across epochs.

Samples are dicts of tensors (the training_set contract). Each is stored as one .pt file named
by its dataset index; worker processes of a DataLoader share the cache through the filesystem.
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any

import torch
from torch.utils.data import Dataset

from zipmvs_ros.errors import ConfigError

#: How many following indices are tried when a scene cannot be rendered (e.g. a synthetic seed
#: whose reference view sees too little surface).
FALLBACK_TRIES = 8


class CachedDataset(Dataset):
    """Wrap a map-style dataset; the first access of index i renders it, later ones read it."""

    def __init__(self, base: Dataset, cache_dir: str | Path) -> None:
        self.base = base
        self.cache_dir = Path(cache_dir)
        self.cache_dir.mkdir(parents=True, exist_ok=True)

    def __len__(self) -> int:
        return len(self.base)  # type: ignore[arg-type]

    def __getitem__(self, index: int) -> dict[str, Any]:
        path = self.cache_dir / f"{index:07d}.pt"
        if path.is_file():
            try:
                stored = torch.load(path, weights_only=True)
                stored["images"] = stored["images"].float() / 255.0
                return stored
            except Exception:  # a partial file from an interrupted run: render again
                path.unlink(missing_ok=True)
        sample = self._render(index)
        # Images come from 8-bit renders: store them as uint8 (exact, a quarter of the disk).
        stored = dict(sample)
        stored["images"] = (sample["images"] * 255.0).round().to(torch.uint8)
        fd, tmp = tempfile.mkstemp(dir=self.cache_dir, suffix=".tmp")
        os.close(fd)
        torch.save(stored, tmp)
        os.replace(tmp, path)
        return sample

    def _render(self, index: int) -> dict[str, Any]:
        n = len(self)
        for k in range(FALLBACK_TRIES):
            try:
                return self.base[(index + k) % n]
            except ConfigError:
                continue
        raise ConfigError(f"{FALLBACK_TRIES} consecutive samples from index {index} could not be rendered")
