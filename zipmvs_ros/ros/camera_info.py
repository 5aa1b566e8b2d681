"""sensor_msgs/CameraInfo <-> :class:`zipmvs_ros.core.rectify.CameraModel`."""
from __future__ import annotations

import array

import numpy as np
from sensor_msgs.msg import CameraInfo, RegionOfInterest

from zipmvs_ros.core.camera import scale_intrinsics, validate_intrinsics
from zipmvs_ros.errors import InputError
from zipmvs_ros.core.rectify import PLUMB_BOB, CameraModel, Roi
from zipmvs_ros.ros.conversions import make_header


def camera_info_to_model(msg: CameraInfo) -> CameraModel:
    """Read a CameraInfo into a validated :class:`CameraModel`.

    An all-zero R (drivers that leave it unset) is read as the identity, an all-zero P as None
    (= [K | 0]).

    Raises:
        InputError: all-zero K (uncalibrated camera), bad distortion model or coefficient count,
            zero width/height, ROI outside the sensor (see ``CameraModel``).
    """
    roi = msg.roi
    P = np.asarray(msg.p, dtype=np.float64).reshape(3, 4)
    R = np.asarray(msg.r, dtype=np.float64).reshape(3, 3)
    return CameraModel(
        K=np.asarray(msg.k, dtype=np.float64).reshape(3, 3),
        D=np.asarray(msg.d, dtype=np.float64),
        distortion_model=msg.distortion_model,
        width=int(msg.width),
        height=int(msg.height),
        binning_x=int(msg.binning_x),
        binning_y=int(msg.binning_y),
        roi=Roi(int(roi.x_offset), int(roi.y_offset), int(roi.height), int(roi.width), bool(roi.do_rectify)),
        R=R if np.any(R) else np.eye(3),
        P=P if np.any(P) else None,
    )


def model_to_camera_info(model: CameraModel, stamp_ns: int = 0, frame_id: str = "") -> CameraInfo:
    """Write a :class:`CameraModel` as CameraInfo (P defaults to [K | 0])."""
    r = model.roi
    msg = CameraInfo(
        header=make_header(stamp_ns, frame_id),
        height=model.height,
        width=model.width,
        distortion_model=model.distortion_model,
        binning_x=model.binning_x,
        binning_y=model.binning_y,
        roi=RegionOfInterest(x_offset=r.x_offset, y_offset=r.y_offset, height=r.height, width=r.width,
                             do_rectify=r.do_rectify),
    )
    msg.d = array.array("d", model.D.tolist())
    msg.k = model.K.reshape(9)
    msg.r = model.R.reshape(9)
    msg.p = model.projection().reshape(12)
    return msg


def pinhole_camera_info(K: np.ndarray, hw: tuple[int, int], stamp_ns: int = 0, frame_id: str = "") -> CameraInfo:
    """CameraInfo of an undistorted pinhole image: plumb_bob with zero D, R = I, P = [K | 0].

    Args:
        K: (3, 3) intrinsics valid at ``hw``.
        hw: (H, W) of the image.
    """
    K = validate_intrinsics(K)
    h, w = int(hw[0]), int(hw[1])
    if h <= 0 or w <= 0:
        raise InputError(f"image size must be positive, got {hw}")
    model = CameraModel(K=K, D=np.zeros(5), distortion_model=PLUMB_BOB, width=w, height=h)
    return model_to_camera_info(model, stamp_ns, frame_id)


def depth_camera_info(K: np.ndarray, src_hw: tuple[int, int], dst_hw: tuple[int, int],
                      stamp_ns: int = 0, frame_id: str = "") -> CameraInfo:
    """CameraInfo to publish with a depth image computed at another resolution.

    Args:
        K: (3, 3) pinhole intrinsics of the undistorted colour image (``Undistorter`` output).
        src_hw: (H, W) of that image.
        dst_hw: (h, w) of the depth image.
        stamp_ns, frame_id: those of the input image (REP: outputs carry the input's stamp/frame).

    Returns:
        Pinhole CameraInfo with K scaled by ``core.camera.scale_intrinsics``.
    """
    return pinhole_camera_info(scale_intrinsics(K, src_hw, dst_hw), dst_hw, stamp_ns, frame_id)
