"""The calibrated image that flows between the ROS layer, the offline tools and the network."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from zipmvs_ros.core.camera import validate_intrinsics, validate_pose
from zipmvs_ros.errors import InputError


@dataclass
class Frame:
    """One undistorted, posed pinhole image.

    Attributes:
        image: (H, W, 3) uint8 RGB.
        K: (3, 3) float64 intrinsics at the image's resolution (pixel centres at integers).
        world_T_cam: (4, 4) float64, camera optical frame -> world.
        stamp_ns: acquisition time in nanoseconds (ROS stamp), 0 when unknown.
        frame_id: optical frame name (ROS header.frame_id) or a file id.
        name: identifier used for output file names (e.g. "00000000").
        depth_gt: optional (H, W) float32 ground-truth z-depth, NaN or 0 where invalid.
    """

    image: np.ndarray
    K: np.ndarray
    world_T_cam: np.ndarray
    stamp_ns: int = 0
    frame_id: str = "camera_optical_frame"
    name: str = ""
    depth_gt: np.ndarray | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        img = np.asarray(self.image)
        if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
            raise InputError(f"Frame.image must be (H, W, 3) uint8 RGB, got {img.shape} {img.dtype}")
        self.image = img
        self.K = validate_intrinsics(self.K)
        self.world_T_cam = validate_pose(self.world_T_cam)
        if self.depth_gt is not None and np.asarray(self.depth_gt).shape != img.shape[:2]:
            raise InputError(f"depth_gt shape {np.asarray(self.depth_gt).shape} != image {img.shape[:2]}")

    @property
    def hw(self) -> tuple[int, int]:
        """(H, W) of the image."""
        return int(self.image.shape[0]), int(self.image.shape[1])
