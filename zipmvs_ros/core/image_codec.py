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


class ImageTooLargeError(DecodeError):
    """Compressed image data whose header declares more pixels than allowed (nothing was decoded)."""


PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
#: JPEG start-of-frame markers (SOF0..SOF15 without DHT C4, JPG C8, DAC CC): they carry the size.
JPEG_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}


def declared_hw(data: bytes) -> tuple[int, int] | None:
    """(H, W) a PNG or JPEG header declares, read without decoding; None when it has none.

    PNG: the IHDR chunk that follows the signature. JPEG: the first start-of-frame segment, found by
    walking the marker segments from SOI.
    """
    if data.startswith(PNG_SIGNATURE):
        if len(data) < 24 or data[12:16] != b"IHDR":
            return None
        return int.from_bytes(data[20:24], "big"), int.from_bytes(data[16:20], "big")
    if not data.startswith(b"\xff\xd8"):
        return None
    i = 2
    while i + 4 <= len(data):
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0x01, *range(0xD0, 0xD8)):  # stand-alone markers: no length
            i += 2
            continue
        length = int.from_bytes(data[i + 2:i + 4], "big")
        if marker in JPEG_SOF:
            if i + 9 > len(data):
                return None
            return int.from_bytes(data[i + 5:i + 7], "big"), int.from_bytes(data[i + 7:i + 9], "big")
        if marker == 0xDA or length < 2:  # scan data before any frame header: malformed
            return None
        i += 2 + length
    return None


def decode_rgb(data: bytes | bytearray | memoryview | np.ndarray, fmt: str = "",
               max_pixels: int | None = None) -> np.ndarray:
    """Decode JPEG / PNG bytes to an (H, W, 3) uint8 RGB array (grey images are replicated).

    Args:
        data: the compressed bytes.
        fmt: the message's format string (quoted in errors only).
        max_pixels: refuse, before decoding anything, data whose header declares more pixels
            than this, or that has no PNG / JPEG header to read the size from (None: no limit).

    Raises:
        DecodeError: empty, corrupt or truncated data; ImageTooLargeError over ``max_pixels``.
    """
    raw = np.frombuffer(bytes(data), dtype=np.uint8) if not isinstance(data, np.ndarray) else \
        np.ascontiguousarray(data, dtype=np.uint8).reshape(-1)
    if raw.size == 0:
        raise DecodeError(f"compressed image ({fmt or 'no format'}) has no data")
    if max_pixels is not None:
        hw = declared_hw(raw[: 1 << 20].tobytes())  # headers sit at the start; APP segments < 64 KB each
        if hw is None:
            raise DecodeError(f"cannot decode {raw.size} bytes of compressed image data (format {fmt!r}): no PNG "
                              "or JPEG header to read the image size from; corrupt, truncated or not jpeg/png")
        if hw[0] * hw[1] > max_pixels:
            raise ImageTooLargeError(
                f"compressed image ({fmt or 'no format'}, {raw.size} bytes) declares {hw[1]}x{hw[0]} "
                f"= {hw[0] * hw[1] / 1e6:.4g} MP > input.max_pixels={max_pixels} ({max_pixels / 1e6:.4g} MP); "
                "not decoded")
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
