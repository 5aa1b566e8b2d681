"""core/image_codec.py: jpeg/png round trips, corrupt or empty data raise DecodeError (an InputError)."""
from __future__ import annotations

import resource
import zlib

import numpy as np
import pytest

from zipmvs_ros.core.image_codec import DecodeError, ImageTooLargeError, declared_hw, decode_rgb, encode_rgb
from zipmvs_ros.errors import InputError


def _image() -> np.ndarray:
    v, u = np.mgrid[0:24, 0:32]
    return np.stack([u * 8, v * 10, (u + v) * 4], axis=-1).astype(np.uint8)


def test_png_is_lossless_and_jpeg_close() -> None:
    img = _image()
    png = encode_rgb(img, "png")
    assert png[:4] == b"\x89PNG"
    np.testing.assert_array_equal(decode_rgb(png, "png"), img)
    jpg = encode_rgb(img, "jpeg", quality=95)
    assert jpg[:2] == b"\xff\xd8"
    back = decode_rgb(np.frombuffer(jpg, np.uint8), "rgb8; jpeg compressed bgr8")
    assert back.shape == img.shape and np.abs(back.astype(int) - img).mean() < 4.0  # RGB order kept


@pytest.mark.parametrize("data", [b"", b"\xff\xd8\xff\xe0 truncated", b"GIF89a not supported here"])
def test_corrupt_data_raises_decode_error(data: bytes) -> None:
    with pytest.raises(DecodeError, match="compressed image"):
        decode_rgb(data, "jpeg")
    assert issubclass(DecodeError, InputError)


def test_truncated_jpeg_is_refused_or_decodes_to_the_right_size() -> None:
    jpg = encode_rgb(_image(), "jpeg")
    try:
        out = decode_rgb(jpg[: len(jpg) // 3], "jpeg")
    except DecodeError:
        return
    assert out.shape == (24, 32, 3)  # libjpeg may fill the missing rows; never another size


def test_bad_encode_arguments() -> None:
    with pytest.raises(InputError, match="format"):
        encode_rgb(_image(), "gif")
    with pytest.raises(InputError, match="uint8 RGB"):
        encode_rgb(np.zeros((4, 4), np.uint8), "png")


def _chunk(kind: bytes, body: bytes) -> bytes:
    return len(body).to_bytes(4, "big") + kind + body + zlib.crc32(kind + body).to_bytes(4, "big")


def black_png(h: int, w: int) -> bytes:
    """A valid black h x w RGB PNG, compressed 64 rows at a time (10000 x 10000: about 1.3 MB)."""
    z = zlib.compressobj(1)
    row = b"\x00" * (1 + 3 * w)  # filter byte "none" + black pixels
    idat = [z.compress(row * min(64, h - r)) for r in range(0, h, 64)] + [z.flush()]
    ihdr = w.to_bytes(4, "big") + h.to_bytes(4, "big") + bytes([8, 2, 0, 0, 0])
    return b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr) + _chunk(b"IDAT", b"".join(idat)) + _chunk(b"IEND", b"")


def lying_jpeg(h: int, w: int) -> bytes:
    """A small JPEG whose start-of-frame segment declares an h x w image."""
    jpg = bytearray(encode_rgb(_image(), "jpeg"))
    i = jpg.index(b"\xff\xc0")
    jpg[i + 5:i + 9] = h.to_bytes(2, "big") + w.to_bytes(2, "big")
    return bytes(jpg)


def test_declared_size_is_read_from_the_header() -> None:
    assert declared_hw(encode_rgb(_image(), "png")) == (24, 32)
    assert declared_hw(encode_rgb(_image(), "jpeg")) == (24, 32)
    assert declared_hw(black_png(20, 30)) == (20, 30)
    np.testing.assert_array_equal(decode_rgb(black_png(130, 30), "png"), np.zeros((130, 30, 3), np.uint8))
    assert declared_hw(lying_jpeg(60000, 50000)) == (60000, 50000)
    assert declared_hw(b"GIF89a") is None and declared_hw(b"\xff\xd8\xff\xda") is None


@pytest.mark.parametrize("make", [black_png, lying_jpeg])
def test_a_header_declaring_too_many_pixels_is_refused_before_decoding(make: object) -> None:
    data = make(10000, 10000)  # type: ignore[operator]
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    with pytest.raises(ImageTooLargeError, match=r"declares 10000x10000 = 100 MP > input.max_pixels=25000000"):
        decode_rgb(data, "png", max_pixels=25_000_000)
    # Decoding would have allocated 300 MB for the pixels: the process's peak did not move.
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0 - peak_mb < 50.0
    np.testing.assert_array_equal(decode_rgb(encode_rgb(_image(), "png"), "png", max_pixels=24 * 32), _image())
    with pytest.raises(DecodeError, match="no PNG or JPEG header"):
        decode_rgb(b"GIF89a not supported here", "gif", max_pixels=10**6)
