"""Procedural and photo textures, defined as functions of 2D surface coordinates.

A texture maps surface coordinates ``uv`` (metres along the surface, as produced by the
primitives in :mod:`zipmvs_ros.data.render`) to an RGB albedo in [0, 1]. Because the albedo depends
only on where a point lies on its surface, every view of a scene sees the same texture, which is
what multi-view stereo needs.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from zipmvs_ros.errors import ConfigError

#: skimage.data images that ship inside scikit-image (no download) and make useful textures.
PHOTO_NAMES: tuple[str, ...] = (
    "astronaut", "coffee", "chelsea", "rocket", "camera", "brick", "grass", "gravel",
    "immunohistochemistry", "moon", "coins",
)


class Texture(Protocol):
    """Anything that maps surface coordinates to albedo."""

    def __call__(self, uv: np.ndarray) -> np.ndarray:
        """Albedo of (N, 2) surface coordinates as (N, 3) float64 in [0, 1]."""
        ...


def _as_color(color: np.ndarray | tuple[float, float, float]) -> np.ndarray:
    c = np.asarray(color, dtype=np.float64).reshape(3)
    return np.clip(c, 0.0, 1.0)


def _mix(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Blend colours a, b (3,) with weights w (N,) -> (N, 3)."""
    return a[None, :] + (b - a)[None, :] * w[:, None]


@dataclass(frozen=True)
class Uniform:
    """Constant albedo (a low-texture surface)."""

    color: tuple[float, float, float]

    def __call__(self, uv: np.ndarray) -> np.ndarray:
        return np.broadcast_to(_as_color(self.color), (uv.shape[0], 3)).copy()


@dataclass(frozen=True)
class ValueNoise:
    """Multi-octave value noise blended between two colours.

    Attributes:
        lattice: (P, P) random values in [0, 1] on a periodic lattice.
        frequency: lattice cells per metre of the first octave.
        octaves: number of octaves; each doubles the frequency and halves the amplitude.
        color_a, color_b: colours at noise 0 and 1.
        contrast: multiplies the noise around 0.5 (small values give low texture).
    """

    lattice: np.ndarray = field(repr=False)
    frequency: float
    octaves: int
    color_a: tuple[float, float, float]
    color_b: tuple[float, float, float]
    contrast: float = 1.0

    def noise(self, uv: np.ndarray) -> np.ndarray:
        """Scalar noise of (N, 2) coordinates, (N,) in [0, 1]."""
        p = self.lattice.shape[0]
        total = np.zeros(uv.shape[0])
        norm = 0.0
        amp = 1.0
        freq = self.frequency
        for octave in range(self.octaves):
            # Offset each octave so the lattices do not line up.
            x = uv[:, 0] * freq + 17.31 * octave
            y = uv[:, 1] * freq + 5.77 * octave
            x0 = np.floor(x)
            y0 = np.floor(y)
            fx = x - x0
            fy = y - y0
            sx = fx * fx * (3.0 - 2.0 * fx)
            sy = fy * fy * (3.0 - 2.0 * fy)
            i0 = x0.astype(np.int64) % p
            j0 = y0.astype(np.int64) % p
            i1 = (i0 + 1) % p
            j1 = (j0 + 1) % p
            lat = self.lattice
            top = lat[j0, i0] + (lat[j0, i1] - lat[j0, i0]) * sx
            bot = lat[j1, i0] + (lat[j1, i1] - lat[j1, i0]) * sx
            total += amp * (top + (bot - top) * sy)
            norm += amp
            amp *= 0.5
            freq *= 2.0
        n = total / norm
        return np.clip(0.5 + (n - 0.5) * self.contrast * 1.8, 0.0, 1.0)

    def __call__(self, uv: np.ndarray) -> np.ndarray:
        return _mix(_as_color(self.color_a), _as_color(self.color_b), self.noise(uv))


@dataclass(frozen=True)
class Stripes:
    """Soft-edged parallel stripes (angle in radians, period in metres) over a noise texture."""

    period: float
    angle: float
    color_a: tuple[float, float, float]
    color_b: tuple[float, float, float]
    detail: ValueNoise | None = None

    def __call__(self, uv: np.ndarray) -> np.ndarray:
        s = uv[:, 0] * np.cos(self.angle) + uv[:, 1] * np.sin(self.angle)
        w = 0.5 + 0.5 * np.tanh(3.0 * np.sin(2.0 * np.pi * s / self.period))
        out = _mix(_as_color(self.color_a), _as_color(self.color_b), w)
        if self.detail is not None:
            out *= 0.75 + 0.5 * self.detail.noise(uv)[:, None]
        return np.clip(out, 0.0, 1.0)


@dataclass(frozen=True)
class Checker:
    """Checkerboard of square cells (size in metres), modulated by optional noise."""

    size: float
    color_a: tuple[float, float, float]
    color_b: tuple[float, float, float]
    detail: ValueNoise | None = None

    def __call__(self, uv: np.ndarray) -> np.ndarray:
        cell = np.floor(uv[:, 0] / self.size) + np.floor(uv[:, 1] / self.size)
        w = (cell.astype(np.int64) % 2).astype(np.float64)
        out = _mix(_as_color(self.color_a), _as_color(self.color_b), w)
        if self.detail is not None:
            out *= 0.75 + 0.5 * self.detail.noise(uv)[:, None]
        return np.clip(out, 0.0, 1.0)


@dataclass(frozen=True)
class Cells:
    """Rectangular cells separated by thin lines (solar-panel cells, radiator panels).

    Attributes:
        cell: (du, dv) cell pitch in metres.
        line: line width in metres.
        cell_color, line_color: colours of cells and lines.
        detail: optional noise multiplying the cells (per-cell variation looks real).
    """

    cell: tuple[float, float]
    line: float
    cell_color: tuple[float, float, float]
    line_color: tuple[float, float, float]
    detail: ValueNoise | None = None

    def __call__(self, uv: np.ndarray) -> np.ndarray:
        fu = np.mod(uv[:, 0], self.cell[0])
        fv = np.mod(uv[:, 1], self.cell[1])
        on_line = (np.minimum(fu, self.cell[0] - fu) < 0.5 * self.line) | (
            np.minimum(fv, self.cell[1] - fv) < 0.5 * self.line)
        cells = np.broadcast_to(_as_color(self.cell_color), (uv.shape[0], 3)).copy()
        if self.detail is not None:
            cells *= 0.7 + 0.6 * self.detail.noise(uv)[:, None]
        cells[on_line] = _as_color(self.line_color)
        return np.clip(cells, 0.0, 1.0)


@dataclass(frozen=True)
class Photo:
    """A photograph tiled (mirrored, so without seams) over the surface.

    Attributes:
        image: (h, w, 3) float32 RGB in [0, 1], C-contiguous.
        metres: surface length covered by the image width.
        offset: (2,) uv offset in metres.
    """

    image: np.ndarray = field(repr=False)
    metres: float
    offset: tuple[float, float] = (0.0, 0.0)

    def __call__(self, uv: np.ndarray) -> np.ndarray:
        h, w = self.image.shape[:2]
        px = w / self.metres
        x = (uv[:, 0] + self.offset[0]) * px
        y = (uv[:, 1] + self.offset[1]) * px
        # Mirror-tile: period 2w, reflected in the second half.
        x = np.abs(np.mod(x, 2.0 * (w - 1)) - (w - 1))
        y = np.abs(np.mod(y, 2.0 * (h - 1)) - (h - 1))
        x0 = np.minimum(x.astype(np.int64), w - 2)
        y0 = np.minimum(y.astype(np.int64), h - 2)
        fx = (x - x0).astype(np.float32)[:, None]
        fy = (y - y0).astype(np.float32)[:, None]
        flat = self.image.reshape(-1, 3)
        i00 = y0 * w + x0
        top = flat[i00] * (1 - fx) + flat[i00 + 1] * fx
        bot = flat[i00 + w] * (1 - fx) + flat[i00 + w + 1] * fx
        return (top * (1 - fy) + bot * fy).astype(np.float64)


class PhotoLibrary:
    """Loads skimage.data photos on first use and keeps them for the life of this object."""

    def __init__(self) -> None:
        self._images: dict[str, np.ndarray] = {}

    def get(self, name: str) -> np.ndarray:
        """Return photo ``name`` as (h, w, 3) float32 RGB in [0, 1], slightly blurred (anti-alias)."""
        if name not in PHOTO_NAMES:
            raise ConfigError(f"unknown photo texture {name!r}; choose one of {PHOTO_NAMES}")
        if name not in self._images:
            import cv2
            import skimage.data

            img = np.asarray(getattr(skimage.data, name)())
            if img.ndim == 2:
                img = np.repeat(img[:, :, None], 3, axis=2)
            img = img[:, :, :3].astype(np.float32) / 255.0
            img = cv2.GaussianBlur(img, (0, 0), 0.8)
            self._images[name] = np.ascontiguousarray(img, dtype=np.float32)
        return self._images[name]


def random_noise(rng: np.random.Generator, frequency: float, color_a: np.ndarray,
                 color_b: np.ndarray, contrast: float = 1.0, octaves: int = 4) -> ValueNoise:
    """A ValueNoise with a fresh 64x64 lattice drawn from ``rng``."""
    return ValueNoise(lattice=rng.random((64, 64)), frequency=float(frequency), octaves=int(octaves),
                      color_a=tuple(np.clip(color_a, 0, 1)), color_b=tuple(np.clip(color_b, 0, 1)),
                      contrast=float(contrast))


def random_color(rng: np.random.Generator, lo: float = 0.15, hi: float = 0.9) -> np.ndarray:
    """A random RGB colour (3,) with each channel in [lo, hi]."""
    return rng.uniform(lo, hi, size=3)


def random_texture(rng: np.random.Generator, photos: PhotoLibrary, scale: float,
                   low_texture_prob: float = 0.1) -> Texture:
    """Draw one of the texture kinds for a surface whose typical size is ``scale`` metres.

    Feature sizes are tied to ``scale`` so that a texture stays visible (and is not aliased)
    whatever the scene's units.
    """
    kind = rng.choice(["noise", "noise", "stripes", "checker", "photo", "photo"])
    if rng.random() < low_texture_prob:
        return Uniform(tuple(random_color(rng, 0.3, 0.8)))
    a = random_color(rng)
    b = np.clip(a + rng.normal(0.0, 0.35, size=3), 0.0, 1.0)
    detail = random_noise(rng, 6.0 / scale, a * 0.8, a, contrast=0.6)
    if kind == "noise":
        return random_noise(rng, rng.uniform(2.0, 6.0) / scale, a, b, contrast=rng.uniform(0.7, 1.3))
    if kind == "stripes":
        return Stripes(period=scale * rng.uniform(0.08, 0.3), angle=float(rng.uniform(0, np.pi)),
                       color_a=tuple(a), color_b=tuple(b), detail=detail)
    if kind == "checker":
        return Checker(size=scale * rng.uniform(0.06, 0.25), color_a=tuple(a), color_b=tuple(b),
                       detail=detail)
    name = str(rng.choice(PHOTO_NAMES))
    return Photo(image=photos.get(name), metres=scale * rng.uniform(0.5, 1.5),
                 offset=(float(rng.uniform(0, 5 * scale)), float(rng.uniform(0, 5 * scale))))
