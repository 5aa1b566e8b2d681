"""JPEG / PNG bytes <-> RGB arrays (what sensor_msgs/CompressedImage carries), with OpenCV.

``format`` strings follow image_transport's ``compressed`` plugin: "jpeg", "png", or the longer
"rgb8; jpeg compressed bgr8". Decoding does not trust the string: OpenCV reads the data's own
signature, and the string is only quoted in errors.
"""
from __future__ import annotations

import cv2
import numpy as np

from zipmvs_ros.errors import InputError

FORMATS = ("jpeg", "png")


class DecodeError(InputError):
    """Compressed image data that OpenCV cannot decode (corrupt, truncated, unknown format)."""


def decode_rgb(data: bytes | bytearray | memoryview | np.ndarray, fmt: str = "") -> np.ndarray:
    """Decode JPEG / PNG bytes to an (H, W, 3) uint8 RGB array (grey images are replicated).

    Raises:
        DecodeError: empty, corrupt or truncated data.
    """
    raw = np.frombuffer(bytes(data), dtype=np.uint8) if not isinstance(data, np.ndarray) else \
        np.ascontiguousarray(data, dtype=np.uint8).reshape(-1)
    if raw.size == 0:
        raise DecodeError(f"compressed image ({fmt or 'no format'}) has no data")
    bgr = cv2.imdecode(raw, cv2.IMREAD_COLOR)
    if bgr is None or bgr.ndim != 3 or bgr.shape[2] != 3:
        raise DecodeError(f"cannot decode {raw.size} bytes of compressed image data (format {fmt!r}): "
                          "corrupt, truncated or not jpeg/png")
    return np.ascontiguousarray(bgr[:, :, ::-1])


def encode_rgb(rgb_hw3: np.ndarray, fmt: str = "jpeg", quality: int = 95) -> bytes:
    """Encode an (H, W, 3) uint8 RGB array as JPEG (``quality`` 1..100) or PNG bytes."""
    img = np.asarray(rgb_hw3)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise InputError(f"image must be (H, W, 3) uint8 RGB, got {img.shape} {img.dtype}")
    if fmt not in FORMATS:
        raise InputError(f"compressed format must be one of {FORMATS}, got {fmt!r}")
    params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)] if fmt == "jpeg" else []
    ok, buf = cv2.imencode(".jpg" if fmt == "jpeg" else ".png", np.ascontiguousarray(img[:, :, ::-1]), params)
    if not ok:
        raise InputError(f"OpenCV could not encode a {img.shape[1]}x{img.shape[0]} image as {fmt}")
    return buf.tobytes()
