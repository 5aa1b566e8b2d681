"""Tests of zipmvs_ros.ros.camera_info: CameraInfo <-> CameraModel, depth CameraInfo."""
from __future__ import annotations

import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import CameraInfo, RegionOfInterest

from zipmvs_ros.errors import InputError
from zipmvs_ros.core.rectify import CameraModel, Roi, Undistorter, UnsupportedDistortionError
from zipmvs_ros.ros.camera_info import (
    camera_info_to_model,
    depth_camera_info,
    model_to_camera_info,
    pinhole_camera_info,
)
from zipmvs_ros.ros.conversions import stamp_to_ns

K = [500.0, 0.0, 319.5, 0.0, 502.0, 241.0, 0.0, 0.0, 1.0]


def _info(**kw: object) -> CameraInfo:
    msg = CameraInfo(width=640, height=480, distortion_model="plumb_bob")
    msg.k = np.array(K)
    msg.d = [-0.2, 0.05, 0.001, 0.0, 0.0]
    msg.p = np.array([500.0, 0, 319.5, 0, 0, 502.0, 241.0, 0, 0, 0, 1, 0])
    for key, value in kw.items():
        setattr(msg, key, value)
    return msg


class TestCameraInfoToModel:
    def test_fields(self) -> None:
        msg = _info(binning_x=2, binning_y=2,
                    roi=RegionOfInterest(x_offset=10, y_offset=20, height=400, width=600, do_rectify=True))
        m = camera_info_to_model(msg)
        np.testing.assert_array_equal(m.K, np.array(K).reshape(3, 3))
        np.testing.assert_array_equal(m.D, [-0.2, 0.05, 0.001, 0.0, 0.0])
        assert (m.width, m.height, m.distortion_model) == (640, 480, "plumb_bob")
        assert (m.binning_x, m.binning_y) == (2, 2)
        assert m.roi == Roi(10, 20, 400, 600, True)
        assert m.image_hw == (200, 300)
        np.testing.assert_array_equal(m.R, np.eye(3))

    def test_round_trip_through_serialised_message(self) -> None:
        model = CameraModel(
            K=np.array(K).reshape(3, 3),
            D=np.array([0.1, -0.02, 0.001, 0.002, 0.01, 0.3, -0.01, 0.02]),
            distortion_model="rational_polynomial",
            width=640, height=480, binning_x=1, binning_y=2, roi=Roi(0, 40, 400, 640, False),
        )
        msg = model_to_camera_info(model, stamp_ns=3_000_000_007, frame_id="cam_optical")
        back_msg = deserialize_message(serialize_message(msg), CameraInfo)
        assert stamp_to_ns(back_msg.header.stamp) == 3_000_000_007
        assert back_msg.header.frame_id == "cam_optical"
        back = camera_info_to_model(back_msg)
        np.testing.assert_array_equal(back.K, model.K)
        np.testing.assert_array_equal(back.D, model.D)
        assert back.cache_key() == model.cache_key()
        np.testing.assert_array_equal(back.projection(), np.hstack([model.K, np.zeros((3, 1))]))

    def test_uncalibrated_camera_rejected(self) -> None:
        msg = _info()
        msg.k = np.zeros(9)
        with pytest.raises(InputError, match="uncalibrated"):
            camera_info_to_model(msg)

    def test_unknown_distortion_rejected(self) -> None:
        with pytest.raises(UnsupportedDistortionError):
            camera_info_to_model(_info(distortion_model="fov"))

    def test_zero_p_defaults_to_k(self) -> None:
        msg = _info()
        msg.p = np.zeros(12)
        assert camera_info_to_model(msg).P is None

    def test_feeds_undistorter(self) -> None:
        und = Undistorter(camera_info_to_model(_info(binning_x=2, binning_y=2)))
        out, K_out = und(np.zeros((240, 320, 3), np.uint8))
        assert out.shape == (240, 320, 3)
        np.testing.assert_allclose(K_out[0], [250.0, 0.0, (319.5 + 0.5) / 2 - 0.5])


class TestDepthCameraInfo:
    def test_half_resolution(self) -> None:
        Kp = np.array(K).reshape(3, 3)
        msg = depth_camera_info(Kp, (480, 640), (240, 320), stamp_ns=99, frame_id="cam_optical")
        assert (msg.height, msg.width) == (240, 320)
        k = np.asarray(msg.k).reshape(3, 3)
        np.testing.assert_allclose(k, [[250.0, 0, 159.5], [0, 251.0, 120.25], [0, 0, 1]])
        np.testing.assert_allclose(np.asarray(msg.p).reshape(3, 4)[:, :3], k)
        assert msg.distortion_model == "plumb_bob" and list(msg.d) == [0.0] * 5
        assert stamp_to_ns(msg.header.stamp) == 99 and msg.header.frame_id == "cam_optical"
        assert (msg.binning_x, msg.roi.width) == (0, 0)

    def test_pinhole_checks(self) -> None:
        with pytest.raises(InputError):
            pinhole_camera_info(np.zeros((3, 3)), (10, 10))
        with pytest.raises(InputError):
            pinhole_camera_info(np.array(K).reshape(3, 3), (0, 10))
