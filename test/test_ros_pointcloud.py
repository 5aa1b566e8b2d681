"""Tests of zipmvs_ros.ros.pointcloud: PointCloud2 layout, packing, reading, errors."""
from __future__ import annotations

import array
import struct

import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import PointCloud2, PointField

from zipmvs_ros.errors import InputError
from zipmvs_ros.ros.conversions import stamp_to_ns
from zipmvs_ros.ros.pointcloud import (
    MalformedCloudError,
    pack_rgb,
    pointcloud2_to_array,
    pointcloud2_to_xyz_rgb,
    points_to_pointcloud2,
    unpack_rgb,
)

RNG = np.random.default_rng(3)


class TestLayout:
    def test_matches_pcl_xyzrgb(self) -> None:
        pts = RNG.normal(size=(10, 3))
        msg = points_to_pointcloud2(pts, RNG.integers(0, 256, (10, 3), dtype=np.uint8), 77, "world")
        assert [(f.name, f.offset, f.datatype, f.count) for f in msg.fields] == [
            ("x", 0, PointField.FLOAT32, 1),
            ("y", 4, PointField.FLOAT32, 1),
            ("z", 8, PointField.FLOAT32, 1),
            ("rgb", 12, PointField.FLOAT32, 1),
        ]
        assert PointField.FLOAT32 == 7
        assert (msg.height, msg.width, msg.point_step, msg.row_step) == (1, 10, 16, 160)
        assert msg.is_bigendian is False and msg.is_dense is True
        assert len(msg.data) == 160 and isinstance(msg.data, array.array)
        assert stamp_to_ns(msg.header.stamp) == 77 and msg.header.frame_id == "world"

    def test_exact_bytes_of_one_point(self) -> None:
        msg = points_to_pointcloud2(np.array([[1.0, -2.0, 3.5]]), np.array([[255, 128, 1]], np.uint8))
        assert bytes(msg.data) == struct.pack("<fffI", 1.0, -2.0, 3.5, 0x00FF8001)
        rgb_as_float = struct.unpack("<f", bytes(msg.data)[12:16])[0]
        assert struct.unpack("<I", struct.pack("<f", rgb_as_float))[0] == 0x00FF8001

    def test_default_colour_white(self) -> None:
        msg = points_to_pointcloud2(np.zeros((2, 3), np.float32))
        _, rgb = pointcloud2_to_xyz_rgb(msg)
        np.testing.assert_array_equal(rgb, np.full((2, 3), 255))

    def test_survives_serialisation(self) -> None:
        pts = RNG.normal(size=(50, 3)).astype(np.float32)
        cols = RNG.integers(0, 256, (50, 3), dtype=np.uint8)
        msg = deserialize_message(serialize_message(points_to_pointcloud2(pts, cols, 5, "map")), PointCloud2)
        xyz, rgb = pointcloud2_to_xyz_rgb(msg)
        np.testing.assert_array_equal(xyz, pts)
        np.testing.assert_array_equal(rgb, cols)


class TestDensity:
    def test_unorganised_drops_invalid(self) -> None:
        pts = np.array([[0.0, 0.0, 1.0], [np.nan, 0.0, 1.0], [1.0, np.inf, 2.0], [2.0, 2.0, 2.0]])
        cols = np.array([[1, 2, 3], [4, 5, 6], [7, 8, 9], [10, 11, 12]], np.uint8)
        msg = points_to_pointcloud2(pts, cols)
        assert msg.width == 2 and msg.is_dense
        xyz, rgb = pointcloud2_to_xyz_rgb(msg)
        np.testing.assert_array_equal(xyz, pts[[0, 3]])
        np.testing.assert_array_equal(rgb, cols[[0, 3]])

    def test_unorganised_kept_when_asked(self) -> None:
        pts = np.array([[0.0, 0.0, 1.0], [np.nan, 0.0, 1.0]])
        msg = points_to_pointcloud2(pts, drop_invalid=False)
        assert msg.width == 2 and msg.is_dense is False

    def test_organised_keeps_grid_and_nans(self) -> None:
        pts = RNG.normal(size=(3, 4, 3))
        pts[1, 2] = np.nan
        cols = RNG.integers(0, 256, (3, 4, 3), dtype=np.uint8)
        msg = points_to_pointcloud2(pts, cols)
        assert (msg.height, msg.width, msg.row_step) == (3, 4, 64)
        assert msg.is_dense is False
        xyz, rgb = pointcloud2_to_xyz_rgb(msg)
        xyz = xyz.reshape(3, 4, 3)
        assert np.all(np.isnan(xyz[1, 2]))
        np.testing.assert_allclose(xyz[0, 0], pts[0, 0].astype(np.float32))
        np.testing.assert_array_equal(rgb.reshape(3, 4, 3), cols)

    def test_organised_all_finite_is_dense(self) -> None:
        assert points_to_pointcloud2(np.ones((2, 2, 3))).is_dense is True

    def test_empty_cloud(self) -> None:
        msg = points_to_pointcloud2(np.full((3, 3), np.nan))
        assert (msg.width, len(msg.data), msg.is_dense) == (0, 0, True)
        assert pointcloud2_to_array(msg).shape == (0,)


def _foreign_cloud(bigendian: bool) -> tuple[PointCloud2, np.ndarray]:
    """2x3 cloud with an extra FLOAT64 intensity, 32-byte points and 8 bytes of row padding."""
    o = ">" if bigendian else "<"
    dt = np.dtype({"names": ["x", "y", "z", "intensity", "ring"],
                   "formats": [o + "f4", o + "f4", o + "f4", o + "f8", o + "u2"],
                   "offsets": [0, 4, 8, 16, 24], "itemsize": 32})
    pts = np.zeros(6, dt)
    pts["x"], pts["y"], pts["z"] = np.arange(6), np.arange(6) * 2, np.arange(6) * 3
    pts["intensity"] = np.linspace(0, 1, 6)
    pts["ring"] = np.arange(6) + 1000
    rows = pts.view(np.uint8).reshape(2, 96)
    data = np.concatenate([rows, np.zeros((2, 8), np.uint8)], axis=1)
    fields = [PointField(name="x", offset=0, datatype=PointField.FLOAT32, count=1),
              PointField(name="y", offset=4, datatype=PointField.FLOAT32, count=1),
              PointField(name="z", offset=8, datatype=PointField.FLOAT32, count=1),
              PointField(name="intensity", offset=16, datatype=PointField.FLOAT64, count=1),
              PointField(name="ring", offset=24, datatype=PointField.UINT16, count=1)]
    msg = PointCloud2(height=2, width=3, fields=fields, is_bigendian=bigendian, point_step=32, row_step=104,
                      is_dense=True)
    msg.data = array.array("B", data.tobytes())
    return msg, pts


class TestReader:
    @pytest.mark.parametrize("bigendian", [False, True])
    def test_foreign_layout(self, bigendian: bool) -> None:
        msg, pts = _foreign_cloud(bigendian)
        arr = pointcloud2_to_array(msg)
        assert arr.shape == (6,)
        for name in ("x", "y", "z", "intensity", "ring"):
            np.testing.assert_array_equal(arr[name], pts[name])
        xyz, rgb = pointcloud2_to_xyz_rgb(msg)
        assert rgb is None
        np.testing.assert_array_equal(xyz[:, 2], np.arange(6) * 3)

    def test_short_data(self) -> None:
        msg, _ = _foreign_cloud(False)
        msg.data = msg.data[:-1]
        with pytest.raises(MalformedCloudError, match="needs"):
            pointcloud2_to_array(msg)

    def test_field_overrun(self) -> None:
        msg, _ = _foreign_cloud(False)
        msg.fields[3].offset = 28
        with pytest.raises(MalformedCloudError, match="overruns"):
            pointcloud2_to_array(msg)

    def test_unknown_datatype_and_duplicates(self) -> None:
        msg, _ = _foreign_cloud(False)
        msg.fields[4].datatype = 42
        with pytest.raises(MalformedCloudError, match="datatype"):
            pointcloud2_to_array(msg)
        msg, _ = _foreign_cloud(False)
        msg.fields[1].name = "x"
        with pytest.raises(MalformedCloudError, match="twice"):
            pointcloud2_to_array(msg)

    def test_row_step_too_small(self) -> None:
        msg, _ = _foreign_cloud(False)
        msg.row_step = 95
        with pytest.raises(MalformedCloudError, match="row_step"):
            pointcloud2_to_array(msg)


class TestPackingErrors:
    def test_bad_inputs(self) -> None:
        with pytest.raises(InputError):
            points_to_pointcloud2(np.zeros((4, 2)))
        with pytest.raises(InputError):
            points_to_pointcloud2(np.zeros((4, 3), np.int32))
        with pytest.raises(InputError, match="do not match"):
            points_to_pointcloud2(np.zeros((4, 3)), np.zeros((3, 3), np.uint8))
        with pytest.raises(InputError, match="uint8"):
            points_to_pointcloud2(np.zeros((4, 3)), np.zeros((4, 3)))

    def test_pack_unpack_round_trip(self) -> None:
        cols = RNG.integers(0, 256, (20, 3), dtype=np.uint8)
        packed = pack_rgb(cols)
        assert packed.dtype == np.uint32 and int(pack_rgb(np.array([1, 2, 3], np.uint8))) == 0x010203
        np.testing.assert_array_equal(unpack_rgb(packed), cols)
        np.testing.assert_array_equal(unpack_rgb(packed.view(np.float32)), cols)
        np.testing.assert_array_equal(unpack_rgb(packed.astype(">u4")), cols)
