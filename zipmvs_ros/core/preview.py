"""Preview pictures of depth and confidence maps, drawn with OpenCV (no matplotlib).

Every function returns uint8 RGB images. A colour-mapped panel carries a colour bar on its
right: a gradient strip (top = high end of the range, bottom = low end) with tick values written
beside it and a label above. Invalid values (NaN / Inf) are drawn black; the bar's background is
dark grey so black is never mistaken for a colour of the scale.

A depth preview can be given the pixels whose depth is trustworthy (``keep``, e.g. from
:func:`trusted_depth`: confident and textured): the others are drawn in a neutral grey
(:data:`UNTRUSTED`, no colour of the turbo scale) and the colour range comes from the kept
pixels only, as the fused cloud's picture shows only the points that survived; a black sky the
network gave some far depth to is then grey, not painted as depth.
"""
from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from zipmvs_ros.core.atomic_io import atomic_write_bytes
from zipmvs_ros.errors import ConfigError, InputError

_FONT = cv2.FONT_HERSHEY_SIMPLEX
_BAR_BG = (40, 40, 40)
_TEXT = (255, 255, 255)
_GAP = 4
#: RGB of pixels whose value is not trusted (see ``keep`` in :func:`colorize`).
UNTRUSTED = (128, 128, 128)


def colormap_lut(colormap: int) -> np.ndarray:
    """(256, 3) uint8 RGB colours of an OpenCV colormap (e.g. ``cv2.COLORMAP_TURBO``)."""
    ramp = np.arange(256, dtype=np.uint8).reshape(256, 1)
    return cv2.cvtColor(cv2.applyColorMap(ramp, colormap), cv2.COLOR_BGR2RGB).reshape(256, 3)


def robust_range(values: np.ndarray, percentiles: tuple[float, float] = (2.0, 98.0)) -> tuple[float, float]:
    """Display range of a map from percentiles of its finite values.

    Args:
        values: array of any shape; NaN / Inf are ignored.
        percentiles: (low, high) percentiles, 0 <= low < high <= 100.

    Returns:
        (lo, hi) with hi > lo; (0, 1) when no value is finite.
    """
    p_lo, p_hi = percentiles
    if not (0.0 <= p_lo < p_hi <= 100.0):
        raise ConfigError(f"percentiles must satisfy 0 <= low < high <= 100, got {percentiles}")
    vals = np.asarray(values, dtype=np.float64)
    finite = vals[np.isfinite(vals)]
    if finite.size == 0:
        return 0.0, 1.0
    lo, hi = (float(x) for x in np.percentile(finite, [p_lo, p_hi]))
    if hi <= lo:
        hi = lo + max(abs(lo) * 1e-3, 1e-6)
    return lo, hi


def textured(image: np.ndarray, radius: int = 1, min_std: float = 1.0) -> np.ndarray:
    """(H, W) bool: the grey level varies around the pixel (its standard deviation over the
    (2 radius + 1)^2 window is at least ``min_std``), so stereo has something to match. A black
    sky or a saturated patch is not textured; an object's rim is, up to ``radius`` outside it
    (the 1-pixel rim of the default is the one fusion's ``min_intensity`` test keeps too).

    Args:
        image: (H, W, 3) uint8 RGB or (H, W) uint8 grey.
        radius: half-size of the square window (>= 1).
        min_std: threshold in grey levels (0-255 scale).
    """
    img = np.asarray(image)
    if img.ndim == 3:
        img = img.mean(axis=2)
    if img.ndim != 2:
        raise InputError(f"image must be (H, W, 3) or (H, W), got shape {np.asarray(image).shape}")
    if radius < 1:
        raise ConfigError(f"radius must be >= 1, got {radius}")
    grey = img.astype(np.float64)
    size = (2 * radius + 1, 2 * radius + 1)
    mean = cv2.blur(grey, size, borderType=cv2.BORDER_REFLECT)
    mean_sq = cv2.blur(grey * grey, size, borderType=cv2.BORDER_REFLECT)
    return np.maximum(mean_sq - mean * mean, 0.0) >= float(min_std) ** 2


def trusted_depth(depth_hw: np.ndarray, confidence_hw: np.ndarray | None = None, conf_threshold: float = 0.0,
                  image: np.ndarray | None = None) -> np.ndarray:
    """(H, W) bool: pixels with a depth worth showing: finite and > 0, confidence strictly above
    ``conf_threshold`` (the fusion's rule) when a confidence is given, and :func:`textured`
    when the image is given (resized to the map's size first).

    Args:
        depth_hw: (H, W) depth.
        confidence_hw: optional (H, W) confidence in [0, 1].
        conf_threshold: confidence threshold.
        image: optional (h, w, 3) or (h, w) uint8 image of the view, any size.
    """
    depth = np.asarray(depth_hw, dtype=np.float64)
    if depth.ndim != 2:
        raise InputError(f"depth must be (H, W), got shape {depth.shape}")
    with np.errstate(invalid="ignore"):
        keep = np.isfinite(depth) & (depth > 0.0)
    if confidence_hw is not None:
        conf = np.asarray(confidence_hw)  # compared in its own dtype, as fusion does
        if conf.shape != depth.shape:
            raise InputError(f"confidence {conf.shape} and depth {depth.shape} differ in size")
        keep &= conf > conf_threshold
    if image is not None:
        img = np.asarray(image)
        if img.shape[:2] != depth.shape:
            img = cv2.resize(img, (depth.shape[1], depth.shape[0]), interpolation=cv2.INTER_AREA)
        keep &= textured(img)
    return keep


def _check_keep(keep: np.ndarray | None, shape: tuple[int, ...]) -> np.ndarray | None:
    if keep is None:
        return None
    mask = np.asarray(keep)
    if mask.dtype != bool or mask.shape != shape:
        raise InputError(f"keep must be a bool map of shape {shape}, got {mask.shape} {mask.dtype}")
    return mask


def colorize(values_hw: np.ndarray, value_range: tuple[float, float],
             colormap: int = cv2.COLORMAP_TURBO, keep: np.ndarray | None = None) -> np.ndarray:
    """Map values linearly onto a colormap; values outside the range are clipped.

    Args:
        values_hw: (H, W) map; NaN / Inf are drawn black.
        value_range: (lo, hi), lo < hi, mapped to the colormap's first and last colours.
        colormap: OpenCV colormap id.
        keep: optional (H, W) bool, the trusted pixels; finite values elsewhere are drawn
            :data:`UNTRUSTED` grey.

    Returns:
        (H, W, 3) uint8 RGB.
    """
    vals = np.asarray(values_hw, dtype=np.float64)
    if vals.ndim != 2:
        raise InputError(f"values must be an (H, W) map, got shape {vals.shape}")
    lo, hi = (float(x) for x in value_range)
    if not (np.isfinite(lo) and np.isfinite(hi) and hi > lo):
        raise ConfigError(f"value_range must be finite with lo < hi, got {value_range}")
    finite = np.isfinite(vals)
    t = np.clip((np.where(finite, vals, lo) - lo) / (hi - lo), 0.0, 1.0)
    rgb = colormap_lut(colormap)[np.rint(t * 255.0).astype(np.uint8)]
    mask = _check_keep(keep, vals.shape)
    if mask is not None:
        rgb[~mask] = UNTRUSTED
    rgb[~finite] = 0
    return rgb


def _font_scale(height: int) -> float:
    return float(np.clip(height / 500.0, 0.3, 0.8))


def colour_bar(height: int, value_range: tuple[float, float], colormap: int = cv2.COLORMAP_TURBO,
               label: str = "") -> np.ndarray:
    """A labelled vertical colour bar.

    Layout, left to right: a gap, the gradient strip (rows from ``value_range[1]`` at the top to
    ``value_range[0]`` at the bottom, below the label line), tick marks and tick values.

    Args:
        height: bar height in pixels (>= 16).
        value_range: (lo, hi) of the scale.
        colormap: OpenCV colormap id.
        label: text above the strip (e.g. "depth [m]").

    Returns:
        (height, width, 3) uint8 RGB; width depends on the text.
    """
    if height < 16:
        raise ConfigError(f"colour bar height must be >= 16 px, got {height}")
    lo, hi = (float(x) for x in value_range)
    if not (np.isfinite(lo) and np.isfinite(hi) and hi > lo):
        raise ConfigError(f"value_range must be finite with lo < hi, got {value_range}")
    scale = _font_scale(height)
    thick = 1
    (_, text_h), base = cv2.getTextSize("0", _FONT, scale, thick)
    top = (text_h + base + 4 if label else 0) + text_h // 2 + 2
    bottom = height - (text_h // 2 + 2)
    if bottom - top < 4:
        raise ConfigError(f"colour bar height {height} is too small for the text; use >= 32 px")
    n_ticks = int(np.clip((bottom - top) // (2 * text_h + 4) + 1, 2, 6))
    ticks = np.linspace(hi, lo, n_ticks)
    tick_text = [f"{v:.3g}" for v in ticks]
    text_w = max(cv2.getTextSize(s, _FONT, scale, thick)[0][0] for s in tick_text)
    label_w = cv2.getTextSize(label, _FONT, scale, thick)[0][0] if label else 0
    strip_w = max(8, height // 24)
    tick_len = 3
    width = max(_GAP + strip_w + tick_len + 3 + text_w + _GAP, _GAP + label_w + _GAP)
    bar = np.empty((height, width, 3), np.uint8)
    bar[:] = _BAR_BG
    rows = np.arange(top, bottom + 1)
    t = (bottom - rows) / float(bottom - top)
    lut = colormap_lut(colormap)
    bar[top:bottom + 1, _GAP:_GAP + strip_w] = lut[np.rint(t * 255.0).astype(np.int64)][:, None, :]
    x_text = _GAP + strip_w + tick_len + 3
    for value, text in zip(ticks, tick_text):
        y = int(round(top + (hi - value) / (hi - lo) * (bottom - top)))
        cv2.line(bar, (_GAP + strip_w, y), (_GAP + strip_w + tick_len, y), _TEXT, 1)
        cv2.putText(bar, text, (x_text, y + text_h // 2), _FONT, scale, _TEXT, thick, cv2.LINE_AA)
    if label:
        cv2.putText(bar, label, (_GAP, text_h + 2), _FONT, scale, _TEXT, thick, cv2.LINE_AA)
    return bar


def _resize_to_height(img: np.ndarray, height: int, nearest: bool) -> np.ndarray:
    h, w = img.shape[:2]
    if h == height:
        return img
    new_w = max(1, int(round(w * height / h)))
    interp = cv2.INTER_NEAREST if nearest else (cv2.INTER_AREA if height < h else cv2.INTER_LINEAR)
    return cv2.resize(img, (new_w, height), interpolation=interp)


def map_panel(values_hw: np.ndarray, value_range: tuple[float, float] | None = None,
              percentiles: tuple[float, float] = (2.0, 98.0), colormap: int = cv2.COLORMAP_TURBO,
              label: str = "", height: int | None = None, keep: np.ndarray | None = None) -> np.ndarray:
    """Colour-map a map and attach its colour bar.

    Args:
        values_hw: (H, W) map, NaN / Inf drawn black.
        value_range: (lo, hi) display range; None takes it from ``percentiles`` of the finite
            values (of the kept ones when ``keep`` is given).
        percentiles: used when value_range is None.
        colormap: OpenCV colormap id.
        label: colour-bar label.
        height: output height (the map is resized with nearest neighbour); None keeps H.
        keep: optional (H, W) bool, the trusted pixels (others drawn :data:`UNTRUSTED` grey).

    Returns:
        (height, W' + bar width, 3) uint8 RGB, the map occupying the first W' columns.
    """
    values = np.asarray(values_hw)
    mask = _check_keep(keep, values.shape)
    if value_range is not None:
        rng = value_range
    else:
        rng = robust_range(values if mask is None else values[mask], percentiles)
    rgb = colorize(values, rng, colormap, mask)
    if height is not None:
        rgb = _resize_to_height(rgb, int(height), nearest=True)
    return np.concatenate([rgb, colour_bar(rgb.shape[0], rng, colormap, label)], axis=1)


def depth_panel(depth_hw: np.ndarray, value_range: tuple[float, float] | None = None,
                percentiles: tuple[float, float] = (2.0, 98.0), height: int | None = None,
                unit: str = "m", keep: np.ndarray | None = None) -> np.ndarray:
    """Depth picture (turbo colormap, near = blue) with a colour bar labelled ``depth [unit]``;
    ``keep``: optional (H, W) bool of trusted pixels (see :func:`map_panel`)."""
    return map_panel(depth_hw, value_range, percentiles, cv2.COLORMAP_TURBO, f"depth [{unit}]", height, keep)


def confidence_panel(confidence_hw: np.ndarray, height: int | None = None) -> np.ndarray:
    """Confidence picture on the fixed range [0, 1] (viridis) with a colour bar."""
    return map_panel(confidence_hw, (0.0, 1.0), colormap=cv2.COLORMAP_VIRIDIS, label="confidence",
                     height=height)


def compose_preview(image: np.ndarray, depth_hw: np.ndarray, confidence_hw: np.ndarray | None = None,
                    depth_range: tuple[float, float] | None = None, min_height: int = 240,
                    keep: np.ndarray | None = None) -> np.ndarray:
    """Side-by-side [image | depth + bar | confidence + bar] picture.

    Args:
        image: (h, w, 3) uint8 RGB or (h, w) uint8 grey, any resolution.
        depth_hw: (H, W) depth, NaN invalid.
        confidence_hw: optional (H', W') confidence in [0, 1]; omitted panel when None.
        depth_range: fixed (lo, hi) depth display range; None = 2nd-98th percentile (of the
            kept pixels when ``keep`` is given).
        min_height: panels are enlarged to at least this height so the bar text stays legible.
        keep: optional (H, W) bool, the pixels whose depth is trusted (:func:`trusted_depth`);
            the depth panel draws the others :data:`UNTRUSTED` grey. The confidence panel
            shows every pixel.

    Returns:
        (max(H, min_height), total width, 3) uint8 RGB; panels separated by 4 black columns.
    """
    img = np.asarray(image)
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise InputError(f"image must be (h, w, 3) or (h, w) uint8, got {img.shape} {img.dtype}")
    depth = np.asarray(depth_hw)
    if depth.ndim != 2:
        raise InputError(f"depth must be (H, W), got shape {depth.shape}")
    if min_height < 32:
        raise ConfigError(f"min_height must be >= 32 px, got {min_height}")
    height = max(int(depth.shape[0]), int(min_height))
    panels = [_resize_to_height(img, height, nearest=False), depth_panel(depth, depth_range, height=height, keep=keep)]
    if confidence_hw is not None:
        conf = np.asarray(confidence_hw)
        if conf.ndim != 2:
            raise InputError(f"confidence must be (H, W), got shape {conf.shape}")
        panels.append(confidence_panel(conf, height=height))
    sep = np.zeros((height, _GAP, 3), np.uint8)
    parts: list[np.ndarray] = []
    for i, panel in enumerate(panels):
        if i:
            parts.append(sep)
        parts.append(panel)
    return np.ascontiguousarray(np.concatenate(parts, axis=1))


def save_png(path: str | os.PathLike[str], rgb: np.ndarray) -> Path:
    """Write an RGB (or grey) uint8 picture as PNG, atomically (temp file + rename).

    Args:
        path: target file; its directory must exist.
        rgb: (H, W, 3) uint8 RGB or (H, W) uint8 grey.

    Returns:
        The path written.
    """
    arr = np.asarray(rgb)
    if arr.dtype != np.uint8 or not (arr.ndim == 2 or (arr.ndim == 3 and arr.shape[2] == 3)):
        raise InputError(f"save_png needs (H, W, 3) or (H, W) uint8, got {arr.shape} {arr.dtype}")
    target = Path(path)
    if not target.parent.is_dir():
        raise InputError(f"cannot write {target}: directory {target.parent} does not exist")
    bgr = arr if arr.ndim == 2 else cv2.cvtColor(arr, cv2.COLOR_RGB2BGR)
    ok, encoded = cv2.imencode(".png", bgr)
    if not ok:
        raise InputError(f"OpenCV could not encode a {arr.shape} picture as PNG")
    atomic_write_bytes(target, encoded.tobytes(), fsync=False)
    return target
