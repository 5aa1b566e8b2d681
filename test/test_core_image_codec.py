"""core/image_codec.py: jpeg/png round trips, corrupt or empty data raise DecodeError (an InputError)."""
from __future__ import annotations

import numpy as np
import pytest

from zipmvs_ros.core.image_codec import DecodeError, decode_rgb, encode_rgb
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
