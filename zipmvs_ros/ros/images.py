"""sensor_msgs/Image <-> numpy, without cv_bridge.

Supported encodings and their numpy layout ("native" arrays, native byte order):

=========  ===================  ==========
encoding   array                bytes/px
=========  ===================  ==========
rgb8       (H, W, 3) uint8      3
bgr8       (H, W, 3) uint8      3
rgba8      (H, W, 4) uint8      4
bgra8      (H, W, 4) uint8      4
mono8      (H, W) uint8         1
mono16     (H, W) uint16        2
16UC1      (H, W) uint16        2   (REP 118 depth: millimetres, 0 = invalid)
32FC1      (H, W) float32       4   (REP 118 depth: metres, NaN = invalid; also confidences)
=========  ===================  ==========

Decoding honours ``step`` (row padding) and ``is_bigendian``; extra bytes after the last row are
ignored. Encoding writes ``step = width * bytes/px`` and fills ``data`` with ``array.array('B')``
(assigning ``bytes`` to ``Image.data`` is slow under rclpy's field checks).
"""
from __future__ import annotations

import array

import cv2
import numpy as np
from sensor_msgs.msg import Image

from zipmvs_ros.errors import InputError
from zipmvs_ros.ros.conversions import make_header

# canonical name -> (numpy base type, channels)
_LAYOUTS: dict[str, tuple[str, int]] = {
    "rgb8": ("u1", 3),
    "bgr8": ("u1", 3),
    "rgba8": ("u1", 4),
    "bgra8": ("u1", 4),
    "mono8": ("u1", 1),
    "mono16": ("u2", 1),
    "16UC1": ("u2", 1),
    "32FC1": ("f4", 1),
}
_CANONICAL = {name.lower(): name for name in _LAYOUTS}
COLOUR_ENCODINGS = ("rgb8", "bgr8", "rgba8", "bgra8", "mono8", "mono16")
DEPTH_ENCODINGS = ("32FC1", "16UC1")


class UnsupportedEncodingError(InputError):
    """The image encoding is not one this package converts."""


class MalformedImageError(InputError):
    """An Image message's height, width, step and data length do not agree."""


def canonical_encoding(encoding: str) -> str:
    """Canonical spelling of a supported encoding (case-insensitive), e.g. "32fc1" -> "32FC1"."""
    name = _CANONICAL.get(str(encoding).lower())
    if name is None:
        raise UnsupportedEncodingError(
            f"image encoding {encoding!r} is not supported; use one of {sorted(_LAYOUTS)} "
            "(compressed or Bayer images must be decoded upstream, e.g. with image_proc)"
        )
    return name


def image_to_array(msg: Image) -> np.ndarray:
    """Decode an Image into its native array (see the module table); always a fresh copy.

    Raises:
        UnsupportedEncodingError: encoding not in the table.
        MalformedImageError: zero size, ``step < width * bytes/px``, or data shorter than
            ``step * height``.
    """
    enc = canonical_encoding(msg.encoding)
    base, ch = _LAYOUTS[enc]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    dt = np.dtype(base).newbyteorder(">" if msg.is_bigendian else "<")
    row_bytes = w * ch * dt.itemsize
    if h == 0 or w == 0:
        raise MalformedImageError(f"{enc} image has zero size ({h}x{w})")
    if step < row_bytes:
        raise MalformedImageError(
            f"{enc} image step {step} is smaller than width {w} x {ch * dt.itemsize} bytes/px = {row_bytes}"
        )
    buf = np.frombuffer(msg.data, dtype=np.uint8)
    if buf.size < step * h:
        raise MalformedImageError(
            f"{enc} image data has {buf.size} bytes, step {step} x height {h} needs {step * h}"
        )
    rows = np.ascontiguousarray(buf[: step * h].reshape(h, step)[:, :row_bytes])
    arr = rows.view(dt).astype(dt.newbyteorder("="))
    return arr.reshape(h, w, ch) if ch > 1 else arr.reshape(h, w)


def image_to_rgb(msg: Image, mono16_max: int | None = 65535) -> np.ndarray:
    """Decode a colour or mono Image to (H, W, 3) uint8 RGB.

    Args:
        msg: Image in one of ``COLOUR_ENCODINGS``.
        mono16_max: mono16 value mapped to 255 (linear, rounded, clipped): 65535 for full-range
            16-bit data, 4095 for a 12-bit sensor, 1023 for 10-bit. None scales each image by its
            own maximum (brightness then differs between views: avoid for multi-view stereo).

    Returns:
        (H, W, 3) uint8 RGB; alpha is dropped, mono is replicated to three channels.
    """
    enc = canonical_encoding(msg.encoding)
    if enc not in COLOUR_ENCODINGS:
        raise UnsupportedEncodingError(f"{enc} is not a colour or mono image; use image_to_depth for depth")
    arr = image_to_array(msg)
    if enc == "rgb8":
        return arr
    if enc == "bgr8":
        return np.ascontiguousarray(arr[..., ::-1])
    if enc == "rgba8":
        return np.ascontiguousarray(arr[..., :3])
    if enc == "bgra8":
        return np.ascontiguousarray(arr[..., 2::-1])
    if enc == "mono16":
        arr = _mono16_to_8(arr, mono16_max)
    return np.repeat(arr[..., None], 3, axis=2)


def _mono16_to_8(arr_hw: np.ndarray, mono16_max: int | None) -> np.ndarray:
    if mono16_max is None:
        top = int(arr_hw.max())
    else:
        top = int(mono16_max)
        if not 1 <= top <= 65535:
            raise InputError(f"mono16_max must be in [1, 65535], got {mono16_max}")
    if top == 0:
        return np.zeros(arr_hw.shape, np.uint8)
    scaled = np.floor(arr_hw.astype(np.float32) * np.float32(255.0 / top) + np.float32(0.5))
    return np.clip(scaled, 0, 255).astype(np.uint8)


def array_to_image(arr: np.ndarray, encoding: str, stamp_ns: int = 0, frame_id: str = "",
                   is_bigendian: bool = False) -> Image:
    """Encode a native array (see the module table) as an Image.

    Args:
        arr: array in the layout of ``encoding``; uint8/uint16 encodings need exactly that dtype
            (no silent clipping), 32FC1 accepts any float array (cast to float32).
        encoding: target encoding.
        stamp_ns: header stamp (ns).
        frame_id: header frame id.
        is_bigendian: byte order of multi-byte pixels in ``data``.

    Returns:
        Image with ``step = width * bytes/px``.
    """
    enc = canonical_encoding(encoding)
    base, ch = _LAYOUTS[enc]
    arr = np.asarray(arr)
    want = (ch,) if ch > 1 else ()
    if arr.ndim != 2 + (ch > 1) or tuple(arr.shape[2:]) != want or arr.shape[0] == 0 or arr.shape[1] == 0:
        shape = "(H, W, %d)" % ch if ch > 1 else "(H, W)"
        raise InputError(f"{enc} needs a non-empty {shape} array, got shape {arr.shape}")
    dt = np.dtype(base)
    if dt.kind == "f":
        if arr.dtype.kind != "f":
            raise InputError(f"{enc} needs a float array, got {arr.dtype}")
    elif arr.dtype != dt:
        raise InputError(f"{enc} needs a {dt} array, got {arr.dtype}; convert it explicitly")
    out_dt = dt.newbyteorder(">" if is_bigendian else "<")
    data = np.ascontiguousarray(arr, dtype=out_dt)
    h, w = arr.shape[:2]
    msg = Image(header=make_header(stamp_ns, frame_id), height=h, width=w, encoding=enc,
                is_bigendian=bool(is_bigendian), step=w * ch * dt.itemsize)
    msg.data = array.array("B", data.tobytes())
    return msg


def rgb_to_image(rgb: np.ndarray, encoding: str = "rgb8", stamp_ns: int = 0, frame_id: str = "") -> Image:
    """Encode (H, W, 3) uint8 RGB in any of ``COLOUR_ENCODINGS``.

    Alpha is written as 255; mono8 uses OpenCV's BT.601 luma; mono16 is that luma x 257 (so
    ``image_to_rgb`` with the default ``mono16_max`` gives the luma back).
    """
    enc = canonical_encoding(encoding)
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise InputError(f"rgb must be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
    if enc == "rgb8":
        arr = rgb
    elif enc == "bgr8":
        arr = rgb[..., ::-1]
    elif enc in ("rgba8", "bgra8"):
        colour = rgb if enc == "rgba8" else rgb[..., ::-1]
        arr = np.concatenate([colour, np.full(rgb.shape[:2] + (1,), 255, np.uint8)], axis=2)
    elif enc in ("mono8", "mono16"):
        grey = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)
        arr = grey if enc == "mono8" else grey.astype(np.uint16) * np.uint16(257)
    else:
        raise UnsupportedEncodingError(f"rgb_to_image writes {COLOUR_ENCODINGS}, not {enc}")
    return array_to_image(arr, enc, stamp_ns, frame_id)


def depth_to_image(depth_hw: np.ndarray, stamp_ns: int = 0, frame_id: str = "", encoding: str = "32FC1") -> Image:
    """Encode a z-depth map (metres) per REP 118.

    Args:
        depth_hw: (H, W) float depth in metres; NaN, Inf and values <= 0 are invalid.
        encoding: "32FC1" (metres, invalid -> NaN) or "16UC1" (millimetres rounded, invalid or
            beyond 65.535 m -> 0).
    """
    enc = canonical_encoding(encoding)
    d = np.asarray(depth_hw, dtype=np.float64)
    if d.ndim != 2:
        raise InputError(f"depth must be (H, W), got shape {d.shape}")
    invalid = ~np.isfinite(d) | (d <= 0.0)
    if enc == "32FC1":
        out = d.astype(np.float32)
        out[invalid] = np.nan
        return array_to_image(out, enc, stamp_ns, frame_id)
    if enc == "16UC1":
        mm = np.where(invalid, 0.0, np.rint(np.where(invalid, 0.0, d) * 1000.0))
        mm[mm > 65535] = 0
        return array_to_image(mm.astype(np.uint16), enc, stamp_ns, frame_id)
    raise UnsupportedEncodingError(f"depth images are {DEPTH_ENCODINGS}, not {enc}")


def image_to_depth(msg: Image) -> np.ndarray:
    """Decode a REP 118 depth image to (H, W) float32 metres with NaN where invalid.

    32FC1: NaN, +-Inf and values <= 0 become NaN. 16UC1 / mono16: millimetres, 0 becomes NaN.
    """
    enc = canonical_encoding(msg.encoding)
    arr = image_to_array(msg)
    if enc == "32FC1":
        out = arr.astype(np.float32)
        out[~np.isfinite(out) | (out <= 0.0)] = np.nan
        return out
    if enc in ("16UC1", "mono16"):
        out = arr.astype(np.float32) / np.float32(1000.0)
        out[arr == 0] = np.nan
        return out
    raise UnsupportedEncodingError(f"{enc} is not a depth encoding; use one of {DEPTH_ENCODINGS}")
