"""Camera calibration model (the content of a CameraInfo, without ROS) and undistortion.

Semantics follow sensor_msgs/CameraInfo (REP 104):

* ``K``, ``D``, ``width``, ``height`` describe the full-resolution raw sensor.
* ``roi`` is a window of that full-resolution image (all zeros = the whole image).
* ``binning_x/y`` combine b x b sensor pixels into one (0 or 1 = no binning), applied after the ROI.
  The published image is therefore ``(roi.height // binning_y, roi.width // binning_x)``.

The intrinsics of that published image (:meth:`CameraModel.image_K`) shift the principal point by
the ROI offset, then scale by ``1/binning`` with the pixel-centre convention of
``core/camera.py``: ``cx' = (cx - x_offset + 0.5) / binning_x - 0.5``. (image_geometry uses
``cx' = (cx - x_offset) / binning_x``, which puts pixel centres at corners; ours matches
``scale_intrinsics``.)

:class:`Undistorter` removes lens distortion and keeps the image size; the output is a pinhole
image whose K is ``image_K()``. The rectification rotation ``R`` is not applied: for a monocular
camera it is the identity, and keeping the optical frame keeps the camera's pose valid.
"""
from __future__ import annotations

import logging
from collections import OrderedDict
from dataclasses import dataclass, field

import cv2
import numpy as np

from zipmvs_ros.core.camera import validate_intrinsics
from zipmvs_ros.errors import InputError

LOG = logging.getLogger(__name__)

PLUMB_BOB = "plumb_bob"
RATIONAL_POLYNOMIAL = "rational_polynomial"
EQUIDISTANT = "equidistant"

# Accepted numbers of coefficients per model (OpenCV orders: k1 k2 p1 p2 [k3 [k4 k5 k6]];
# fisheye: k1 k2 k3 k4).
_COEFF_COUNTS = {PLUMB_BOB: (4, 5), RATIONAL_POLYNOMIAL: (8,), EQUIDISTANT: (4,)}
#: Least share of the undistorted image whose source lies on the sensor (see
#: :meth:`CameraModel.distortion_coverage`); k1 = 1e6 leaves about 1 % there.
MIN_DISTORTION_COVERAGE = 0.5


class UnsupportedDistortionError(InputError):
    """The distortion model is unknown or its coefficient count does not fit it."""


@dataclass(frozen=True)
class Roi:
    """Region of interest in full-resolution sensor pixels (CameraInfo.roi; all zeros = full image)."""

    x_offset: int = 0
    y_offset: int = 0
    height: int = 0
    width: int = 0
    do_rectify: bool = False

    @property
    def is_full(self) -> bool:
        """True for the all-zeros 'whole image' ROI."""
        return self.x_offset == 0 and self.y_offset == 0 and self.height == 0 and self.width == 0


@dataclass
class CameraModel:
    """Calibration of one camera, as carried by sensor_msgs/CameraInfo.

    Attributes:
        K: (3, 3) float64 intrinsics of the full-resolution sensor.
        D: (n,) float64 distortion coefficients (empty = no distortion).
        distortion_model: "plumb_bob", "rational_polynomial" or "equidistant" ("" allowed when
            D is empty or all zeros).
        width, height: full-resolution calibration size in pixels.
        binning_x, binning_y: binning factors (0 is read as 1).
        roi: sensor window the image shows.
        R: (3, 3) rectification rotation (kept for round trips; not applied).
        P: (3, 4) projection matrix (kept for round trips); None -> [K | 0].
    """

    K: np.ndarray
    D: np.ndarray
    distortion_model: str
    width: int
    height: int
    binning_x: int = 0
    binning_y: int = 0
    roi: Roi = field(default_factory=Roi)
    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    P: np.ndarray | None = None

    def __post_init__(self) -> None:
        K = np.asarray(self.K, dtype=np.float64)
        if K.shape != (3, 3):
            raise InputError(f"CameraModel.K must be 3x3, got shape {K.shape}")
        if not np.any(K):
            raise InputError(
                "camera intrinsics K are all zeros (uncalibrated camera): calibrate it or publish a "
                "CameraInfo with fx, fy, cx, cy filled in"
            )
        self.K = validate_intrinsics(K)
        D = np.asarray(self.D, dtype=np.float64).reshape(-1)
        if not np.all(np.isfinite(D)):
            raise InputError(f"distortion coefficients contain NaN or Inf: {D.tolist()}")
        self.D = D
        self.distortion_model = str(self.distortion_model)
        if self.has_distortion:
            counts = _COEFF_COUNTS.get(self.distortion_model)
            if counts is None:
                raise UnsupportedDistortionError(
                    f"distortion model {self.distortion_model!r} is not supported; use one of "
                    f"{sorted(_COEFF_COUNTS)}"
                )
            if D.size not in counts:
                raise UnsupportedDistortionError(
                    f"{self.distortion_model} needs {' or '.join(map(str, counts))} coefficients, got {D.size}"
                )
        self.width, self.height = int(self.width), int(self.height)
        if self.width <= 0 or self.height <= 0:
            raise InputError(f"camera width/height must be > 0, got {self.width}x{self.height}")
        self.binning_x, self.binning_y = int(self.binning_x), int(self.binning_y)
        if self.binning_x < 0 or self.binning_y < 0:
            raise InputError(f"binning must be >= 0, got {self.binning_x}, {self.binning_y}")
        r = self.roi
        if not r.is_full:
            if r.width <= 0 or r.height <= 0:
                raise InputError(f"ROI with an offset needs a positive size, got {r}")
            outside_x = r.x_offset < 0 or r.x_offset + r.width > self.width
            outside_y = r.y_offset < 0 or r.y_offset + r.height > self.height
            if outside_x or outside_y:
                raise InputError(f"ROI {r} does not fit the {self.width}x{self.height} sensor")
        R = np.asarray(self.R, dtype=np.float64)
        if R.shape != (3, 3):
            raise InputError(f"CameraModel.R must be 3x3, got shape {R.shape}")
        self.R = R
        if self.P is not None:
            P = np.asarray(self.P, dtype=np.float64)
            if P.shape != (3, 4):
                raise InputError(f"CameraModel.P must be 3x4, got shape {P.shape}")
            self.P = P
        h, w = self.image_hw
        if h <= 0 or w <= 0:
            raise InputError(f"binning {self.binning_x}x{self.binning_y} leaves an empty image")
        if self.has_distortion:
            inside = self.distortion_coverage()
            if inside < MIN_DISTORTION_COVERAGE:
                raise InputError(
                    f"{self.distortion_model} distortion D={self.D.tolist()} sends {1 - inside:.0%} of the "
                    f"undistorted image outside the {self.width}x{self.height} sensor (a real lens keeps at least "
                    f"{MIN_DISTORTION_COVERAGE:.0%} inside): the calibration is implausible, check D")

    def distortion_coverage(self, grid: int = 16) -> float:
        """Share of a grid x grid lattice of undistorted sensor pixels whose distorted position
        (where the undistortion samples them) falls on the sensor, in [0, 1]."""
        u, v = np.meshgrid((np.arange(grid) + 0.5) * self.width / grid - 0.5,
                           (np.arange(grid) + 0.5) * self.height / grid - 0.5)
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
        rays = np.stack([(u.ravel() - cx) / fx, (v.ravel() - cy) / fy, np.ones(u.size)], axis=1)
        zero = np.zeros(3)
        with np.errstate(all="ignore"):
            if self.distortion_model == EQUIDISTANT:
                pix, _ = cv2.fisheye.projectPoints(rays[None], zero, zero, self.K, self.D.reshape(4, 1))
            else:
                pix, _ = cv2.projectPoints(rays, zero, zero, self.K, self.D)
        pix = pix.reshape(-1, 2)
        ok = np.isfinite(pix).all(axis=1) & (pix[:, 0] >= -0.5) & (pix[:, 0] < self.width - 0.5) \
            & (pix[:, 1] >= -0.5) & (pix[:, 1] < self.height - 0.5)
        return float(np.mean(ok))

    @property
    def has_distortion(self) -> bool:
        """True when any distortion coefficient is non-zero."""
        return bool(np.any(self.D != 0.0))

    @property
    def bin_xy(self) -> tuple[int, int]:
        """Effective binning factors (0 read as 1)."""
        return max(self.binning_x, 1), max(self.binning_y, 1)

    def check_image_hw(self, hw: tuple[int, ...]) -> None:
        """Raise InputError unless an image of (H, W) ``hw`` is the one this model describes."""
        if tuple(int(v) for v in hw[:2]) != self.image_hw:
            raise InputError(
                f"image is {hw[0]}x{hw[1]} (HxW) but CameraInfo describes "
                f"{self.image_hw[0]}x{self.image_hw[1]} (calibration {self.height}x{self.width}, binning "
                f"{self.binning_x}x{self.binning_y}, roi {self.roi}); check that the image and CameraInfo "
                "come from the same camera and resolution"
            )

    @property
    def image_hw(self) -> tuple[int, int]:
        """(H, W) of the image this model describes, after ROI and binning."""
        bx, by = self.bin_xy
        rw = self.width if self.roi.is_full else self.roi.width
        rh = self.height if self.roi.is_full else self.roi.height
        return rh // by, rw // bx

    def image_K(self) -> np.ndarray:
        """(3, 3) intrinsics of the published (ROI-cropped, binned) image."""
        bx, by = self.bin_xy
        K = self.K.copy()
        K[0, 0] /= bx
        K[0, 1] /= bx
        K[1, 1] /= by
        K[0, 2] = (self.K[0, 2] - self.roi.x_offset + 0.5) / bx - 0.5
        K[1, 2] = (self.K[1, 2] - self.roi.y_offset + 0.5) / by - 0.5
        return K

    def projection(self) -> np.ndarray:
        """(3, 4) P, defaulting to [K | 0]."""
        if self.P is not None:
            return self.P.copy()
        return np.hstack([self.K, np.zeros((3, 1))])

    def cache_key(self) -> tuple:
        """Hashable summary of everything the undistortion maps depend on."""
        return (
            tuple(self.K.ravel().tolist()),
            tuple(self.D.tolist()),
            self.distortion_model,
            self.width,
            self.height,
            self.bin_xy,
            (self.roi.x_offset, self.roi.y_offset, self.roi.height, self.roi.width),
        )


class Undistorter:
    """Removes lens distortion from images of one :class:`CameraModel`.

    The maps are built once at construction (``cv2.initUndistortRectifyMap`` for plumb_bob and
    rational_polynomial, ``cv2.fisheye.initUndistortRectifyMap`` for equidistant). The output
    keeps the image size and uses ``K_out = model.image_K()`` for both the distorted input and
    the pinhole output; distortion acts on normalised coordinates, so this is exact for ROI and
    binned images too. Pixels with no source are black. Without distortion the image is passed
    through unchanged.
    """

    def __init__(self, model: CameraModel, interpolation: int = cv2.INTER_LINEAR) -> None:
        self.model = model
        self.K_out = model.image_K()
        self._interpolation = interpolation
        self._maps: tuple[np.ndarray, np.ndarray] | None = None
        if model.has_distortion:
            h, w = model.image_hw
            if model.distortion_model == EQUIDISTANT:
                m1, m2 = cv2.fisheye.initUndistortRectifyMap(
                    self.K_out, model.D.reshape(4, 1), np.eye(3), self.K_out, (w, h), cv2.CV_32FC1
                )
            else:
                m1, m2 = cv2.initUndistortRectifyMap(self.K_out, model.D, np.eye(3), self.K_out, (w, h), cv2.CV_32FC1)
            self._maps = (m1, m2)

    @property
    def maps(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(map_x, map_y), each (H, W) float32: the distorted-image pixel every output pixel
        samples; None when the model has no distortion."""
        return self._maps

    def __call__(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Undistort one image.

        Args:
            image: (H, W) or (H, W, C) array, (H, W) = ``model.image_hw``.

        Returns:
            (undistorted image of the same shape and dtype, (3, 3) pinhole K of it).
        """
        image = np.asarray(image)
        if image.ndim not in (2, 3):
            raise InputError(f"image must be (H, W) or (H, W, C), got shape {image.shape}")
        self.model.check_image_hw(image.shape[:2])
        if self._maps is None:
            return image, self.K_out.copy()
        out = cv2.remap(image, self._maps[0], self._maps[1], self._interpolation, borderMode=cv2.BORDER_CONSTANT)
        return out, self.K_out.copy()


class UndistorterCache:
    """Keeps the :class:`Undistorter` of the last few camera models (a CameraInfo per frame
    normally repeats the same calibration, so maps are built once)."""

    def __init__(self, max_models: int = 4) -> None:
        if max_models < 1:
            raise InputError(f"max_models must be >= 1, got {max_models}")
        self._max = max_models
        self._items: OrderedDict[tuple, Undistorter] = OrderedDict()

    def __len__(self) -> int:
        return len(self._items)

    def get(self, model: CameraModel) -> Undistorter:
        """Undistorter for ``model``, built on first use."""
        key = model.cache_key()
        und = self._items.get(key)
        if und is not None:
            self._items.move_to_end(key)
            return und
        LOG.debug("building undistortion maps for a %s camera %dx%d", model.distortion_model, *model.image_hw)
        und = Undistorter(model)
        self._items[key] = und
        while len(self._items) > self._max:
            self._items.popitem(last=False)
        return und
