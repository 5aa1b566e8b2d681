"""Incremental, memory-bounded voxel map of fused points for a running node.

Each occupied voxel keeps the weighted running mean of the positions and colours inserted into
it, its accumulated weight and the insertion call that last touched it. Voxels are keyed by a
perfect hash of their integer coordinates ``floor(xyz / voxel_size)``: the three coordinates,
offset by 2**20, are packed into 21 bits each of one int64, which covers +-2**20 voxels per
axis (+-10 km at 1 cm voxels). Keys are kept sorted so an insertion is a vectorised merge.

Memory bound: after every insertion, when more than ``max_voxels`` voxels are occupied, the
least recently updated voxels (lowest last-insertion index) are evicted until ``max_voxels``
remain; among voxels updated equally recently, the ones with the smallest accumulated weight go
first. A voxel hit again is "refreshed", so what the camera keeps seeing stays in the map.

``max_weight`` (optional) caps the accumulated weight so that the mean keeps following new
data (a bounded-memory moving average) instead of freezing after many observations.

Not thread-safe: call from one thread (or guard with a lock).
"""
from __future__ import annotations

import numpy as np

from zipmvs_ros.errors import ConfigError, InputError

_BITS = 21
_OFFSET = 1 << (_BITS - 1)
_MASK = (1 << _BITS) - 1


def pack_voxel_keys(cells: np.ndarray) -> np.ndarray:
    """Pack integer voxel coordinates into int64 keys.

    Args:
        cells: (N, 3) integer voxel coordinates, each in [-2**20, 2**20).

    Returns:
        (N,) int64 keys; ordering of keys is lexicographic in (x, y, z).
    """
    c = np.asarray(cells, dtype=np.int64)
    if c.ndim != 2 or c.shape[1] != 3:
        raise InputError(f"cells must be (N, 3), got {c.shape}")
    if c.size and (c.min() < -_OFFSET or c.max() >= _OFFSET):
        raise InputError(
            f"voxel coordinates must lie in [-{_OFFSET}, {_OFFSET}); the points are too far from the "
            "origin for this voxel size (use a larger voxel or a local map frame)")
    s = c + _OFFSET
    return (s[:, 0] << (2 * _BITS)) | (s[:, 1] << _BITS) | s[:, 2]


def unpack_voxel_keys(keys: np.ndarray) -> np.ndarray:
    """Inverse of :func:`pack_voxel_keys`: (N,) int64 keys -> (N, 3) int64 voxel coordinates."""
    k = np.asarray(keys, dtype=np.int64)
    return np.stack([(k >> (2 * _BITS)) & _MASK, (k >> _BITS) & _MASK, k & _MASK], axis=1) - _OFFSET


def check_cloud(xyz: np.ndarray, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Validate a coloured cloud: xyz (N, 3) -> float64, rgb (N, 3) uint8. Raises InputError."""
    pts = np.asarray(xyz, dtype=np.float64)
    cols = np.asarray(rgb)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise InputError(f"xyz must be (N, 3), got {pts.shape}")
    if cols.shape != pts.shape or cols.dtype != np.uint8:
        raise InputError(f"rgb must be (N, 3) uint8 like xyz {pts.shape}, got {cols.shape} {cols.dtype}")
    return pts, cols


class VoxelMap:
    """Running-mean voxel map with a bound on the number of voxels (see module docstring).

    Args:
        voxel_size: voxel edge length in scene units (> 0).
        max_voxels: most voxels kept (>= 1).
        max_weight: optional cap (> 0) on a voxel's accumulated weight; None = no cap.
    """

    def __init__(self, voxel_size: float, max_voxels: int, max_weight: float | None = None) -> None:
        if not (np.isfinite(voxel_size) and voxel_size > 0.0):
            raise ConfigError(f"voxel_size must be positive, got {voxel_size}")
        if isinstance(max_voxels, bool) or not isinstance(max_voxels, (int, np.integer)) or max_voxels < 1:
            raise ConfigError(f"max_voxels must be an integer >= 1, got {max_voxels!r}")
        if max_weight is not None and not (np.isfinite(max_weight) and max_weight > 0.0):
            raise ConfigError(f"max_weight must be positive or None, got {max_weight}")
        self.voxel_size = float(voxel_size)
        self.max_voxels = int(max_voxels)
        self.max_weight = None if max_weight is None else float(max_weight)
        self._tick = 0
        self.clear()

    def clear(self) -> None:
        """Drop every voxel."""
        self._keys = np.zeros(0, np.int64)
        self._weight = np.zeros(0, np.float64)
        self._xyz = np.zeros((0, 3), np.float64)
        self._rgb = np.zeros((0, 3), np.float64)
        self._last = np.zeros(0, np.int64)

    def __len__(self) -> int:
        return int(self._keys.shape[0])

    def insert(self, xyz: np.ndarray, rgb: np.ndarray, weight: float | np.ndarray = 1.0) -> int:
        """Add points to the map.

        Args:
            xyz: (N, 3) finite points in the map frame.
            rgb: (N, 3) uint8 colours.
            weight: scalar or (N,) positive finite weights (e.g. confidence).

        Returns:
            The number of voxels evicted to stay within ``max_voxels``.
        """
        pts, cols = check_cloud(xyz, rgb)
        wts = np.asarray(weight, dtype=np.float64)
        if wts.ndim == 0:
            wts = np.full(pts.shape[0], float(wts))
        if wts.shape != (pts.shape[0],):
            raise InputError(f"weight must be a scalar or ({pts.shape[0]},), got shape {wts.shape}")
        if not np.all(np.isfinite(pts)):
            raise InputError("xyz contains NaN or Inf; drop invalid points before inserting")
        if wts.size and not (np.all(np.isfinite(wts)) and wts.min() > 0.0):
            raise InputError("weights must be finite and > 0")
        self._tick += 1
        if pts.shape[0] == 0:
            return 0
        keys = pack_voxel_keys(np.floor(pts / self.voxel_size).astype(np.int64))
        ukeys, inverse = np.unique(keys, return_inverse=True)
        inverse = inverse.reshape(-1)
        n = ukeys.shape[0]
        w_new = np.bincount(inverse, weights=wts, minlength=n)
        xyz_new = np.stack([np.bincount(inverse, weights=wts * pts[:, k], minlength=n)
                            for k in range(3)], axis=1) / w_new[:, None]
        rgb_new = np.stack([np.bincount(inverse, weights=wts * cols[:, k], minlength=n)
                            for k in range(3)], axis=1) / w_new[:, None]

        pos = np.searchsorted(self._keys, ukeys)
        hit = pos < len(self)
        hit[hit] = self._keys[pos[hit]] == ukeys[hit]
        # Update voxels that exist: weighted running mean.
        idx = pos[hit]
        w_old = self._weight[idx]
        w_add = w_new[hit]
        w_tot = w_old + w_add
        self._xyz[idx] = (self._xyz[idx] * w_old[:, None] + xyz_new[hit] * w_add[:, None]) / w_tot[:, None]
        self._rgb[idx] = (self._rgb[idx] * w_old[:, None] + rgb_new[hit] * w_add[:, None]) / w_tot[:, None]
        self._weight[idx] = w_tot
        self._last[idx] = self._tick
        # Insert new voxels, keeping keys sorted (ukeys is sorted, so positions are monotone).
        miss = ~hit
        at = pos[miss]
        self._keys = np.insert(self._keys, at, ukeys[miss])
        self._weight = np.insert(self._weight, at, w_new[miss])
        self._xyz = np.insert(self._xyz, at, xyz_new[miss], axis=0)
        self._rgb = np.insert(self._rgb, at, rgb_new[miss], axis=0)
        self._last = np.insert(self._last, at, np.full(int(miss.sum()), self._tick, np.int64))
        if self.max_weight is not None:
            np.minimum(self._weight, self.max_weight, out=self._weight)
        return self._evict()

    def _evict(self) -> int:
        """Drop the least recently updated voxels beyond ``max_voxels``; return how many."""
        excess = len(self) - self.max_voxels
        if excess <= 0:
            return 0
        order = np.lexsort((self._weight, self._last))
        keep = np.ones(len(self), dtype=bool)
        keep[order[:excess]] = False
        self._keys = self._keys[keep]
        self._weight = self._weight[keep]
        self._xyz = self._xyz[keep]
        self._rgb = self._rgb[keep]
        self._last = self._last[keep]
        return int(excess)

    def cloud(self, min_weight: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """The map as a point cloud.

        Args:
            min_weight: return only voxels whose accumulated weight is >= this.

        Returns:
            xyz: (V, 3) float32 mean point per voxel (ordered by voxel key).
            rgb: (V, 3) uint8 mean colour, rounded to nearest.
        """
        sel = self._weight >= min_weight
        xyz = self._xyz[sel].astype(np.float32)
        rgb = np.clip(np.rint(self._rgb[sel]), 0, 255).astype(np.uint8)
        return xyz, rgb

    def weights(self) -> np.ndarray:
        """(V,) float64 accumulated weight per voxel, in the order of :meth:`cloud`."""
        return self._weight.copy()

    def voxel_coords(self) -> np.ndarray:
        """(V, 3) int64 integer coordinates of the occupied voxels, in the order of :meth:`cloud`."""
        return unpack_voxel_keys(self._keys)
