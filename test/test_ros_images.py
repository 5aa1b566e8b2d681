"""Tests of zipmvs_ros.ros.images: every encoding both ways, step padding, byte order, errors."""
from __future__ import annotations

import array

import numpy as np
import pytest
from sensor_msgs.msg import Image

from zipmvs_ros.errors import InputError
from zipmvs_ros.ros.conversions import ns_to_stamp, stamp_to_ns
from zipmvs_ros.ros.images import (
    MalformedImageError,
    UnsupportedEncodingError,
    array_to_image,
    depth_to_image,
    image_to_array,
    image_to_depth,
    image_to_rgb,
    rgb_to_image,
)

RNG = np.random.default_rng(7)
H, W = 5, 7
RGB = RNG.integers(0, 256, (H, W, 3), dtype=np.uint8)


def _raw_message(encoding: str, pixels: np.ndarray, pad: int, bigendian: bool) -> Image:
    """Hand-built Image: rows of ``pixels`` bytes (given byte order) followed by ``pad`` junk bytes."""
    h, w = pixels.shape[:2]
    dt = pixels.dtype.newbyteorder(">" if bigendian else "<")
    rows = np.ascontiguousarray(pixels.astype(dt)).view(np.uint8).reshape(h, -1)
    junk = np.full((h, pad), 0xAB, np.uint8)
    data = np.concatenate([rows, junk], axis=1)
    msg = Image(height=h, width=w, encoding=encoding, is_bigendian=bigendian, step=data.shape[1])
    msg.data = array.array("B", data.tobytes())
    return msg


NATIVE = {
    "rgb8": RGB,
    "bgr8": RGB[..., ::-1].copy(),
    "rgba8": np.concatenate([RGB, RNG.integers(0, 256, (H, W, 1), dtype=np.uint8)], axis=2),
    "bgra8": np.concatenate([RGB[..., ::-1], RNG.integers(0, 256, (H, W, 1), dtype=np.uint8)], axis=2),
    "mono8": RGB[..., 0].copy(),
    "mono16": RNG.integers(0, 65536, (H, W), dtype=np.uint16),
    "16UC1": RNG.integers(0, 65536, (H, W), dtype=np.uint16),
    "32FC1": RNG.normal(size=(H, W)).astype(np.float32),
}


class TestDecode:
    @pytest.mark.parametrize("bigendian", [False, True])
    @pytest.mark.parametrize("pad", [0, 3, 16])
    @pytest.mark.parametrize("encoding", sorted(NATIVE))
    def test_hand_built_messages_decode_exactly(self, encoding: str, pad: int, bigendian: bool) -> None:
        msg = _raw_message(encoding, NATIVE[encoding], pad, bigendian)
        out = image_to_array(msg)
        np.testing.assert_array_equal(out, NATIVE[encoding])
        assert out.dtype.isnative

    @pytest.mark.parametrize("encoding", ["rgb8", "bgr8", "rgba8", "bgra8"])
    def test_colour_to_rgb(self, encoding: str) -> None:
        msg = _raw_message(encoding, NATIVE[encoding], pad=2, bigendian=False)
        np.testing.assert_array_equal(image_to_rgb(msg), RGB)

    def test_mono8_replicated(self) -> None:
        out = image_to_rgb(_raw_message("mono8", NATIVE["mono8"], 1, False))
        for c in range(3):
            np.testing.assert_array_equal(out[..., c], NATIVE["mono8"])

    def test_mono16_scaling(self) -> None:
        px = np.array([[0, 257, 32768, 65535]], np.uint16)
        msg = _raw_message("mono16", px, pad=0, bigendian=True)
        np.testing.assert_array_equal(image_to_rgb(msg)[..., 1], [[0, 1, 128, 255]])
        # A 12-bit sensor: 4095 is white, values above clip.
        px12 = np.array([[0, 2048, 4095, 5000]], np.uint16)
        msg12 = _raw_message("mono16", px12, pad=0, bigendian=False)
        np.testing.assert_array_equal(image_to_rgb(msg12, mono16_max=4095)[..., 0], [[0, 128, 255, 255]])
        np.testing.assert_array_equal(image_to_rgb(msg12, mono16_max=None)[..., 0], [[0, 104, 209, 255]])
        with pytest.raises(InputError):
            image_to_rgb(msg12, mono16_max=0)

    def test_mono16_auto_scale_of_black_image(self) -> None:
        msg = _raw_message("mono16", np.zeros((2, 2), np.uint16), 0, False)
        np.testing.assert_array_equal(image_to_rgb(msg, mono16_max=None), np.zeros((2, 2, 3), np.uint8))

    def test_encoding_case_insensitive(self) -> None:
        msg = _raw_message("RGB8", RGB, 0, False)
        np.testing.assert_array_equal(image_to_rgb(msg), RGB)


class TestDecodeErrors:
    @pytest.mark.parametrize("encoding", ["yuv422", "bayer_rggb8", "jpeg", "8UC3", ""])
    def test_unsupported_encoding(self, encoding: str) -> None:
        msg = Image(height=1, width=1, encoding=encoding, step=3)
        msg.data = array.array("B", [0, 0, 0])
        with pytest.raises(UnsupportedEncodingError, match="not supported"):
            image_to_array(msg)
        assert issubclass(UnsupportedEncodingError, InputError)

    def test_short_data(self) -> None:
        msg = _raw_message("rgb8", RGB, 0, False)
        msg.data = msg.data[:-1]
        with pytest.raises(MalformedImageError, match="needs"):
            image_to_rgb(msg)

    def test_step_too_small(self) -> None:
        msg = _raw_message("mono16", NATIVE["mono16"], 0, False)
        msg.step = 2 * W - 1
        with pytest.raises(MalformedImageError, match="step"):
            image_to_array(msg)

    def test_zero_size(self) -> None:
        with pytest.raises(MalformedImageError, match="zero size"):
            image_to_array(Image(height=0, width=4, encoding="mono8", step=4))

    def test_depth_is_not_colour(self) -> None:
        with pytest.raises(UnsupportedEncodingError, match="image_to_depth"):
            image_to_rgb(_raw_message("32FC1", NATIVE["32FC1"], 0, False))
        with pytest.raises(UnsupportedEncodingError, match="not a depth"):
            image_to_depth(_raw_message("rgb8", RGB, 0, False))


class TestEncode:
    @pytest.mark.parametrize("bigendian", [False, True])
    @pytest.mark.parametrize("encoding", sorted(NATIVE))
    def test_round_trip_every_encoding(self, encoding: str, bigendian: bool) -> None:
        msg = array_to_image(NATIVE[encoding], encoding, stamp_ns=1_500_000_123, frame_id="cam", is_bigendian=bigendian)
        bpp = NATIVE[encoding].dtype.itemsize * (NATIVE[encoding].shape[2] if NATIVE[encoding].ndim == 3 else 1)
        assert (msg.height, msg.width, msg.step, msg.encoding) == (H, W, W * bpp, encoding)
        assert len(msg.data) == H * W * bpp and isinstance(msg.data, array.array)
        assert stamp_to_ns(msg.header.stamp) == 1_500_000_123 and msg.header.frame_id == "cam"
        np.testing.assert_array_equal(image_to_array(msg), NATIVE[encoding])

    def test_bytes_on_the_wire(self) -> None:
        px = np.array([[0x0102]], np.uint16)
        assert bytes(array_to_image(px, "mono16").data) == b"\x02\x01"
        assert bytes(array_to_image(px, "mono16", is_bigendian=True).data) == b"\x01\x02"
        assert bytes(rgb_to_image(np.array([[[1, 2, 3]]], np.uint8), "bgra8").data) == b"\x03\x02\x01\xff"

    @pytest.mark.parametrize("encoding", ["rgb8", "bgr8", "rgba8", "bgra8"])
    def test_rgb_round_trip_colour(self, encoding: str) -> None:
        np.testing.assert_array_equal(image_to_rgb(rgb_to_image(RGB, encoding)), RGB)

    @pytest.mark.parametrize("encoding", ["mono8", "mono16"])
    def test_rgb_to_mono_uses_luma(self, encoding: str) -> None:
        rgb = np.array([[[255, 0, 0], [0, 255, 0], [0, 0, 255], [200, 200, 200]]], np.uint8)
        out = image_to_rgb(rgb_to_image(rgb, encoding))[..., 0]
        np.testing.assert_allclose(out, [[76, 150, 29, 200]], atol=1)

    def test_wrong_dtype_or_shape_rejected(self) -> None:
        with pytest.raises(InputError, match="uint16"):
            array_to_image(NATIVE["mono8"], "mono16")
        with pytest.raises(InputError, match=r"\(H, W, 3\)"):
            array_to_image(NATIVE["rgba8"], "rgb8")
        with pytest.raises(InputError, match="float"):
            array_to_image(NATIVE["mono16"], "32FC1")
        with pytest.raises(UnsupportedEncodingError):
            array_to_image(RGB, "yuv422")
        with pytest.raises(InputError):
            rgb_to_image(NATIVE["rgba8"], "rgb8")

    def test_float64_confidence_cast_to_float32(self) -> None:
        conf = np.linspace(0.0, 1.0, 12).reshape(3, 4)
        msg = array_to_image(conf, "32FC1")
        np.testing.assert_allclose(image_to_array(msg), conf.astype(np.float32))


class TestDepth:
    DEPTH = np.array([[1.25, np.nan, -1.0, 0.0], [np.inf, 70.0, 0.0004, 3.0]])

    def test_32fc1_rep118(self) -> None:
        msg = depth_to_image(self.DEPTH, 42, "cam_optical")
        assert msg.encoding == "32FC1" and msg.step == 16
        out = image_to_array(msg)
        expected = np.array([[1.25, np.nan, np.nan, np.nan], [np.nan, 70.0, 0.0004, 3.0]], np.float32)
        np.testing.assert_array_equal(out, expected)  # NaN compare equal positionally
        np.testing.assert_array_equal(image_to_depth(msg), expected)

    def test_16uc1_millimetres(self) -> None:
        msg = depth_to_image(self.DEPTH, encoding="16UC1")
        np.testing.assert_array_equal(image_to_array(msg), [[1250, 0, 0, 0], [0, 0, 0, 3000]])
        np.testing.assert_allclose(image_to_depth(msg), [[1.25, np.nan, np.nan, np.nan], [np.nan, np.nan, np.nan, 3.0]])

    def test_32fc1_infinities_read_as_invalid(self) -> None:
        msg = array_to_image(np.array([[np.inf, -np.inf, 2.0]], np.float32), "32FC1", is_bigendian=True)
        np.testing.assert_array_equal(image_to_depth(msg), [[np.nan, np.nan, 2.0]])

    def test_bad_depth(self) -> None:
        with pytest.raises(InputError):
            depth_to_image(np.zeros((2, 2, 1)))
        with pytest.raises(UnsupportedEncodingError):
            depth_to_image(np.ones((2, 2)), encoding="mono8")


class TestStamps:
    def test_round_trip(self) -> None:
        t = ns_to_stamp(1_700_000_000_999_999_999)
        assert (t.sec, t.nanosec) == (1_700_000_000, 999_999_999)
        assert stamp_to_ns(t) == 1_700_000_000_999_999_999

    def test_negative_rejected(self) -> None:
        with pytest.raises(InputError):
            ns_to_stamp(-1)
