"""Reader for the Middlebury multi-view "sparse ring" sets (Seitz et al., CVPR 2006).

A set folder (``templeSparseRing/`` or ``dinoSparseRing/``) holds 640x480 PNG views, a
``<prefix>_par.txt`` camera file and a README with the object's tight bounding box.

``*_par.txt``: the first line is the number of views, then one line per view
``name k11 k12 k13 k21 k22 k23 k31 k32 k33 r11 r12 r13 r21 r22 r23 r31 r32 r33 t1 t2 t3`` with
P = K [R | t] and x_cam = R X + t (world to camera), metres, image origin top-left with pixel
centres at integers (the convention of :mod:`zipmvs_ros.core.camera`). Frames carry the inverse,
``world_T_cam``.

The gantry took some views from the opposite latitude, which shows the object rotated by 180
degrees in the image plane. A CNN's features are not rotation invariant, so :func:`load_set` can
turn those views upright (image rotated by 180 degrees, K and pose changed to match: the same
rays, the same 3D geometry).

There is no public ground truth (Middlebury scores submissions online). The depth brackets in
:data:`DEPTH_RANGES` enclose the depths of the README bounding-box corners in every view with a
margin (temple: 0.486-0.650 m, dino: 0.587-0.719 m).
"""
from __future__ import annotations

import itertools
import logging
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from zipmvs_ros.core.camera import invert_pose, validate_intrinsics, validate_pose
from zipmvs_ros.errors import InputError
from zipmvs_ros.core.frame import Frame
from zipmvs_ros.data.mvsnet_format import read_numbered_lines

LOG = logging.getLogger(__name__)

#: (d_min, d_max) in metres per set kind, from the bounding boxes with a margin.
DEPTH_RANGES: dict[str, tuple[float, float]] = {"temple": (0.40, 0.80), "dino": (0.50, 0.85)}
_PAR_VALUES = 21  # 9 (K) + 9 (R) + 3 (t)
_BOX_LINE = re.compile(r"^\s*\(\s*([-+0-9.eE]+)\s+([-+0-9.eE]+)\s+([-+0-9.eE]+)\s*\)\s*$")
#: camera frame -> camera frame rotated 180 degrees about the optical axis (x, y negated).
_ROT_Z_180 = np.diag([-1.0, -1.0, 1.0, 1.0])


@dataclass(frozen=True)
class ParCamera:
    """One line of a ``*_par.txt`` file.

    Attributes:
        image_name: file name of the view, e.g. "templeSR0001.png".
        K: (3, 3) float64 intrinsics.
        cam_T_world: (4, 4) float64, world -> camera ([R | t]).
    """

    image_name: str
    K: np.ndarray
    cam_T_world: np.ndarray


@dataclass
class MiddleburySet:
    """One loaded sparse-ring set.

    Attributes:
        kind: "temple" or "dino" (from the par-file prefix).
        root: the set folder.
        frames: views in par-file order (``name`` = image stem, e.g. "templeSR0001").
        depth_min, depth_max: bracket for the network (:data:`DEPTH_RANGES`).
        bbox_min, bbox_max: (3,) world corners of the README's tight bounding box.
        flipped: per frame, True where :func:`load_set` turned the view upright.
    """

    kind: str
    root: Path
    frames: list[Frame]
    depth_min: float
    depth_max: float
    bbox_min: np.ndarray
    bbox_max: np.ndarray
    flipped: list[bool] = field(default_factory=list)

    @property
    def bbox_center(self) -> np.ndarray:
        """(3,) world centre of the bounding box."""
        return 0.5 * (self.bbox_min + self.bbox_max)

    def bbox_corners(self) -> np.ndarray:
        """(8, 3) world corners of the bounding box."""
        return np.array(list(itertools.product(*zip(self.bbox_min, self.bbox_max))), dtype=np.float64)

    def index(self, name: str) -> int:
        """Position of the frame called ``name`` (image stem, with or without ".png")."""
        stem = Path(name).stem
        for i, f in enumerate(self.frames):
            if f.name == stem:
                return i
        raise InputError(f"{self.root}: no view {name!r}; views are {self.frames[0].name}..{self.frames[-1].name}")


def read_par_file(path: str | Path) -> list[ParCamera]:
    """Parse a Middlebury ``*_par.txt`` camera file.

    Returns:
        One ParCamera per view line, in file order. Raises InputError on a malformed file
        (wrong count, wrong number of values, non-numbers, invalid K or rotation).
    """
    path = Path(path)
    lines = read_numbered_lines(path, "camera file")
    try:
        count = int(lines[0][1].strip())
    except ValueError as exc:
        raise InputError(f"{path}:{lines[0][0]}: first line must be the number of views, got {lines[0][1]!r}") from exc
    body = lines[1:]
    if len(body) != count:
        raise InputError(f"{path}: header says {count} views but the file has {len(body)} camera lines")
    cams: list[ParCamera] = []
    for lineno, line in body:
        tokens = line.split()
        if len(tokens) != 1 + _PAR_VALUES:
            raise InputError(
                f"{path}:{lineno}: expected 'name' and {_PAR_VALUES} numbers (K, R, t), got {len(tokens) - 1} values"
            )
        try:
            vals = np.array([float(t) for t in tokens[1:]], dtype=np.float64)
        except ValueError as exc:
            raise InputError(f"{path}:{lineno}: non-numeric camera value ({exc})") from exc
        cam_T_world = np.eye(4)
        cam_T_world[:3, :3] = vals[9:18].reshape(3, 3)
        cam_T_world[:3, 3] = vals[18:21]
        try:
            K = validate_intrinsics(vals[:9].reshape(3, 3))
            validate_pose(cam_T_world, name=f"{tokens[0]} [R|t]")
        except InputError as exc:
            raise InputError(f"{path}:{lineno}: {exc}") from exc
        cams.append(ParCamera(tokens[0], K, cam_T_world))
    return cams


def read_bounding_box(readme: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """The tight bounding box from a set README: the first two lines of the form ``(x y z)``.

    Returns:
        (bbox_min, bbox_max), each (3,) float64. Raises InputError when absent or inverted.
    """
    readme = Path(readme)
    try:
        text = readme.read_text(errors="replace")
    except OSError as exc:
        raise InputError(f"cannot read {readme}: {exc}") from exc
    corners = [np.array([float(g) for g in m.groups()]) for m in map(_BOX_LINE.match, text.splitlines()) if m]
    if len(corners) < 2:
        raise InputError(f"{readme}: no bounding box (two lines '(x y z)') found")
    lo, hi = corners[0], corners[1]
    if not np.all(hi > lo):
        raise InputError(f"{readme}: bounding box corners are not min then max: {lo.tolist()} {hi.tolist()}")
    return lo, hi


def rotate_frame_180(frame: Frame) -> Frame:
    """The same view rotated by 180 degrees in the image plane.

    Pixel (u, v) moves to (W - 1 - u, H - 1 - v); K gets cx' = W - 1 - cx, cy' = H - 1 - cy
    (skew unchanged); the camera frame turns 180 degrees about its optical axis, so every world
    point projects to the moved pixel with the same depth.
    """
    h, w = frame.hw
    K = frame.K.copy()
    K[0, 2] = (w - 1) - K[0, 2]
    K[1, 2] = (h - 1) - K[1, 2]
    depth = None if frame.depth_gt is None else np.ascontiguousarray(frame.depth_gt[::-1, ::-1])
    return Frame(
        image=np.ascontiguousarray(frame.image[::-1, ::-1]),
        K=K,
        world_T_cam=frame.world_T_cam @ _ROT_Z_180,
        stamp_ns=frame.stamp_ns,
        frame_id=frame.frame_id,
        name=frame.name,
        depth_gt=depth,
    )


def _read_rgb(path: Path) -> np.ndarray:
    import cv2

    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise InputError(f"cannot read image {path} (missing or not an image)")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def find_par_file(root: str | Path) -> Path:
    """The single ``*_par.txt`` of a set folder."""
    root = Path(root)
    if not root.is_dir():
        raise InputError(f"{root} is not a folder; give a Middlebury set folder such as templeSparseRing/")
    found = sorted(root.glob("*_par.txt"))
    if len(found) != 1:
        raise InputError(f"{root}: expected exactly one *_par.txt camera file, found {[p.name for p in found]}")
    return found[0]


def set_kind(par_file: Path) -> str:
    """"temple" or "dino" from a par-file name such as templeSR_par.txt."""
    name = par_file.name.lower()
    for kind in DEPTH_RANGES:
        if name.startswith(kind):
            return kind
    raise InputError(f"{par_file}: unknown set (file name should start with one of {sorted(DEPTH_RANGES)})")


def ring_axis(frames: list[Frame]) -> np.ndarray:
    """(3,) unit normal of the plane through the camera centres (the ring's axis), sign arbitrary."""
    centres = np.stack([f.world_T_cam[:3, 3] for f in frames])
    if len(centres) < 3:
        raise InputError(f"need at least 3 views to find the ring axis, got {len(centres)}")
    _, _, vt = np.linalg.svd(centres - centres.mean(axis=0))
    return vt[2]


def axis_directions(frames: list[Frame], axis: np.ndarray) -> np.ndarray:
    """(N, 2) unit image-plane directions (x right, y down) of a world ``axis`` in each view.

    Views whose directions point opposite ways show the scene rotated by 180 degrees relative to
    each other.
    """
    out = []
    for f in frames:
        a_cam = f.world_T_cam[:3, :3].T @ np.asarray(axis, dtype=np.float64)
        d = a_cam[:2]
        norm = float(np.linalg.norm(d))
        if norm < 1e-6:
            raise InputError(f"{f.name}: looks along the ring axis; its in-plane orientation is undefined")
        out.append(d / norm)
    return np.stack(out)


def load_set(root: str | Path, upright: bool = True) -> MiddleburySet:
    """Load a sparse-ring set folder as Frames.

    Args:
        root: the set folder (holding ``*_par.txt``, the PNGs and README.txt).
        upright: rotate by 180 degrees every view in which the ring axis (the normal of the
            plane through the camera centres) points against its direction in the first view, so
            all views share one in-plane orientation.

    Returns:
        MiddleburySet; frames are (480, 640, 3) uint8 RGB with ``frame_id`` "middlebury_<kind>".
    """
    root = Path(root)
    par = find_par_file(root)
    kind = set_kind(par)
    readme = root / "README.txt"
    if not readme.is_file():
        raise InputError(f"{root}: README.txt with the bounding box is missing")
    bbox_min, bbox_max = read_bounding_box(readme)
    frames: list[Frame] = []
    for cam in read_par_file(par):
        image_path = root / cam.image_name
        frame = Frame(
            image=_read_rgb(image_path),
            K=cam.K,
            world_T_cam=invert_pose(cam.cam_T_world),
            frame_id=f"middlebury_{kind}",
            name=Path(cam.image_name).stem,
        )
        frames.append(frame)
    if upright:
        directions = axis_directions(frames, ring_axis(frames))
        flipped = [bool(np.dot(d, directions[0]) < 0.0) for d in directions]
        frames = [rotate_frame_180(f) if flip else f for f, flip in zip(frames, flipped)]
    else:
        flipped = [False] * len(frames)
    if sum(flipped):
        LOG.info("%s: turned %d of %d views upright", root.name, sum(flipped), len(frames))
    d_min, d_max = DEPTH_RANGES[kind]
    return MiddleburySet(kind, root, frames, d_min, d_max, bbox_min, bbox_max, flipped)


def project(frame: Frame, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project world points into a frame.

    Args:
        frame: the view.
        points_world: (N, 3) world points.

    Returns:
        (uv (N, 2) pixel coordinates, z (N,) depths in the camera).
    """
    pts = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
    cam_T_world = invert_pose(frame.world_T_cam)
    x_cam = pts @ cam_T_world[:3, :3].T + cam_T_world[:3, 3]
    z = x_cam[:, 2]
    uvw = x_cam @ frame.K.T
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = uvw[:, :2] / uvw[:, 2:3]
    return uv, z


__all__ = [
    "DEPTH_RANGES", "ParCamera", "MiddleburySet", "read_par_file", "read_bounding_box", "rotate_frame_180",
    "ring_axis", "axis_directions", "find_par_file", "set_kind", "load_set", "project",
]
