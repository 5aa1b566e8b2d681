"""Tests of zipmvs_ros.core.rectify: CameraModel validation, binning/ROI intrinsics, undistortion."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from zipmvs_ros.core.camera import scale_intrinsics
from zipmvs_ros.errors import InputError
from zipmvs_ros.core.rectify import (
    CameraModel,
    Roi,
    Undistorter,
    UndistorterCache,
    UnsupportedDistortionError,
)

K_FULL = np.array([[400.0, 0.0, 321.3], [0.0, 405.0, 238.7], [0.0, 0.0, 1.0]])
D_PLUMB = np.array([-0.28, 0.09, 0.001, -0.0015, -0.012])
D_RATIONAL = np.array([0.4, -0.1, 0.0008, 0.0005, 0.02, 0.7, -0.05, 0.06])
D_FISHEYE = np.array([0.05, -0.01, 0.003, -0.0007])


def _model(D: np.ndarray, dist: str, **kw: object) -> CameraModel:
    return CameraModel(K=K_FULL, D=D, distortion_model=dist, width=640, height=480, **kw)


def _project(model_name: str, pts: np.ndarray, K: np.ndarray, D: np.ndarray) -> np.ndarray:
    """Distorted pixel of camera-frame points (N, 3) with OpenCV's reference projection."""
    if model_name == "equidistant":
        out, _ = cv2.fisheye.projectPoints(pts.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, D)
    else:
        out, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), K, D)
    return out.reshape(-1, 2)


class TestCameraModel:
    def test_all_zero_K_rejected(self) -> None:
        with pytest.raises(InputError, match="uncalibrated"):
            CameraModel(K=np.zeros((3, 3)), D=[], distortion_model="plumb_bob", width=640, height=480)

    def test_unknown_model_rejected(self) -> None:
        with pytest.raises(UnsupportedDistortionError, match="not supported"):
            _model(np.array([0.1, 0, 0, 0, 0]), "kannala_brandt_13")

    def test_wrong_coefficient_count_rejected(self) -> None:
        with pytest.raises(UnsupportedDistortionError, match="needs 8"):
            _model(D_PLUMB, "rational_polynomial")
        with pytest.raises(UnsupportedDistortionError, match="needs 4"):
            _model(D_PLUMB, "equidistant")

    def test_zero_distortion_with_any_model_name_is_pinhole(self) -> None:
        m = _model(np.zeros(5), "")
        assert not m.has_distortion

    @pytest.mark.parametrize(
        "roi", [Roi(600, 0, 100, 100), Roi(-1, 0, 10, 10), Roi(10, 10, 0, 0)]
    )
    def test_roi_outside_sensor_rejected(self, roi: Roi) -> None:
        with pytest.raises(InputError, match="ROI"):
            _model(D_PLUMB, "plumb_bob", roi=roi)

    @pytest.mark.parametrize("k1", [1e6, -1e6, 5.0])
    def test_implausible_distortion_rejected(self, k1: float) -> None:
        # k1 = 1e6 was accepted and gave depth errors of 12-226x (issue 21): almost no undistorted
        # pixel samples the sensor.
        with pytest.raises(InputError, match="outside the 640x480 sensor .* the calibration is implausible"):
            _model(np.array([k1, 0.0, 0.0, 0.0, 0.0]), "plumb_bob")

    @pytest.mark.parametrize("D, dist", [(D_PLUMB, "plumb_bob"), (D_RATIONAL, "rational_polynomial"),
                                         (D_FISHEYE, "equidistant")])
    def test_real_lenses_keep_the_image_on_the_sensor(self, D: np.ndarray, dist: str) -> None:
        assert _model(D, dist).distortion_coverage() > 0.9

    def test_nan_distortion_rejected(self) -> None:
        with pytest.raises(InputError, match="NaN"):
            _model(np.array([np.nan, 0, 0, 0, 0]), "plumb_bob")

    def test_binning_matches_scale_intrinsics(self) -> None:
        m = _model(D_PLUMB, "plumb_bob", binning_x=2, binning_y=2)
        assert m.image_hw == (240, 320)
        np.testing.assert_allclose(m.image_K(), scale_intrinsics(K_FULL, (480, 640), (240, 320)))

    def test_roi_shifts_principal_point(self) -> None:
        m = _model(D_PLUMB, "plumb_bob", roi=Roi(x_offset=100, y_offset=40, height=200, width=300))
        assert m.image_hw == (200, 300)
        K = m.image_K()
        np.testing.assert_allclose(K[:2, 2], [221.3, 198.7])
        np.testing.assert_allclose([K[0, 0], K[1, 1]], [400.0, 405.0])

    def test_roi_then_binning(self) -> None:
        m = _model(D_PLUMB, "plumb_bob", roi=Roi(100, 40, 200, 300), binning_x=2, binning_y=4)
        assert m.image_hw == (50, 150)
        K = m.image_K()
        # Sensor pixel centre x maps to (x - 100 + 0.5) / 2 - 0.5 in the binned crop.
        np.testing.assert_allclose(K[0], [200.0, 0.0, (321.3 - 100 + 0.5) / 2 - 0.5])
        np.testing.assert_allclose(K[1], [0.0, 405.0 / 4, (238.7 - 40 + 0.5) / 4 - 0.5])

    def test_projection_defaults_to_K_zero(self) -> None:
        np.testing.assert_allclose(_model(D_PLUMB, "plumb_bob").projection(), np.hstack([K_FULL, np.zeros((3, 1))]))


def _grid_points(K: np.ndarray, hw: tuple[int, int], depth: float, step: int) -> tuple[np.ndarray, np.ndarray]:
    """Integer output pixels (N, 2) well inside the image and their 3D points at ``depth``."""
    h, w = hw
    u, v = np.meshgrid(np.arange(step, w - step, step), np.arange(step, h - step, step))
    uv = np.stack([u.ravel(), v.ravel()], axis=1).astype(np.float64)
    rays = np.linalg.solve(K, np.concatenate([uv, np.ones((len(uv), 1))], axis=1).T).T
    return uv.astype(int), rays * depth


class TestUndistorter:
    @pytest.mark.parametrize(
        "dist,D", [("plumb_bob", D_PLUMB), ("rational_polynomial", D_RATIONAL), ("equidistant", D_FISHEYE)]
    )
    @pytest.mark.parametrize("binning,roi", [(0, Roi()), (2, Roi()), (1, Roi(120, 60, 300, 400))])
    def test_map_sends_pinhole_pixel_to_distorted_projection(
        self, dist: str, D: np.ndarray, binning: int, roi: Roi
    ) -> None:
        model = _model(D, dist, binning_x=binning, binning_y=binning, roi=roi)
        und = Undistorter(model)
        K_out = und.K_out
        uv, pts = _grid_points(K_out, model.image_hw, depth=3.0, step=20)
        # Reference: OpenCV's forward projection at full sensor resolution, then moved into the
        # ROI/binned image by the pixel-centre convention.
        q_full = _project(dist, pts, K_FULL, D)
        bx, by = model.bin_xy
        q = np.stack(
            [(q_full[:, 0] - roi.x_offset + 0.5) / bx - 0.5, (q_full[:, 1] - roi.y_offset + 0.5) / by - 0.5],
            axis=1,
        )
        map_x, map_y = und.maps
        got = np.stack([map_x[uv[:, 1], uv[:, 0]], map_y[uv[:, 1], uv[:, 0]]], axis=1)
        np.testing.assert_allclose(got, q, atol=2e-3)
        # The pinhole projection of the same points is the output pixel itself.
        proj = (K_out @ pts.T).T
        np.testing.assert_allclose(proj[:, :2] / proj[:, 2:], uv, atol=1e-9)

    def test_undistorted_image_matches_pinhole_rendering(self) -> None:
        """Render a smooth pattern as seen through the lens, undistort it, compare to the pinhole view."""
        model = _model(D_PLUMB, "plumb_bob")
        h, w = model.image_hw

        def pattern(xn: np.ndarray, yn: np.ndarray) -> np.ndarray:
            return 127.5 + 100.0 * np.sin(6.0 * xn) * np.cos(5.0 * yn)

        # Distorted image: each raw pixel shows the pattern at its undistorted normalised position.
        u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        raw_uv = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
        norm = cv2.undistortPoints(raw_uv, K_FULL, D_PLUMB,
                                   criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-10))
        norm = norm.reshape(h, w, 2)
        raw = pattern(norm[..., 0], norm[..., 1]).astype(np.float32)
        out, K_out = Undistorter(model)(raw)
        expected = pattern((u - K_out[0, 2]) / K_out[0, 0], (v - K_out[1, 2]) / K_out[1, 1])
        inner = (slice(60, h - 60), slice(80, w - 80))  # stay inside the mapped field of view
        err = np.abs(out[inner] - expected[inner])
        assert err.max() < 1.5, err.max()
        assert out.dtype == np.float32 and out.shape == raw.shape

    def test_colour_uint8_shape_and_type_kept(self) -> None:
        model = _model(D_PLUMB, "plumb_bob")
        img = np.full((480, 640, 3), 200, np.uint8)
        out, _ = Undistorter(model)(img)
        assert out.shape == img.shape and out.dtype == np.uint8
        assert out[240, 320].tolist() == [200, 200, 200]

    def test_no_distortion_passes_through(self) -> None:
        model = _model(np.zeros(5), "plumb_bob", binning_x=2, binning_y=2)
        img = np.random.default_rng(0).integers(0, 255, (240, 320, 3), dtype=np.uint8)
        und = Undistorter(model)
        assert und.maps is None
        out, K = und(img)
        np.testing.assert_array_equal(out, img)
        np.testing.assert_allclose(K, model.image_K())

    def test_wrong_image_size_rejected(self) -> None:
        model = _model(D_PLUMB, "plumb_bob", binning_x=2, binning_y=2)
        with pytest.raises(InputError, match="240x320"):
            Undistorter(model)(np.zeros((480, 640, 3), np.uint8))

    def test_bad_image_rank_rejected(self) -> None:
        with pytest.raises(InputError):
            Undistorter(_model(D_PLUMB, "plumb_bob"))(np.zeros(480))


class TestUndistorterCache:
    def test_same_calibration_reuses_maps(self) -> None:
        cache = UndistorterCache(max_models=2)
        a = cache.get(_model(D_PLUMB, "plumb_bob"))
        b = cache.get(_model(D_PLUMB.copy(), "plumb_bob"))
        assert a is b
        c = cache.get(_model(D_PLUMB, "plumb_bob", binning_x=2, binning_y=2))
        assert c is not a and len(cache) == 2

    def test_bounded(self) -> None:
        cache = UndistorterCache(max_models=1)
        a = cache.get(_model(D_PLUMB, "plumb_bob"))
        cache.get(_model(D_FISHEYE, "equidistant"))
        assert len(cache) == 1
        assert cache.get(_model(D_PLUMB, "plumb_bob")) is not a

    def test_bad_size_rejected(self) -> None:
        with pytest.raises(InputError):
            UndistorterCache(max_models=0)
