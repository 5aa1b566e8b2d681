"""Middlebury 2014 stereo scenes (MiddEval3 layout) as two-view MVS problems.

Each scene folder holds ``im0.png`` (left, the reference), ``im1.png`` (right), ``calib.txt``,
``disp0GT.pfm`` (left disparity in px, ``inf`` unknown) and optionally ``mask0nocc.png``. The
pair is rectified: both cameras share R and the right camera sits ``baseline`` (mm) along +x of
the left, so with the left camera as the world frame the right camera's pose is a translation
by +baseline along x. Depth along the optical axis is Z = f * baseline / (d + doffs).

The depth bracket comes from the calibration's disparity range (``vmin``/``vmax``, what a
stereo method is given), widened by ``RANGE_MARGIN`` on each side in inverse depth.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from zipmvs_ros.core.frame import Frame
from zipmvs_ros.data.mvsnet_format import read_image, read_pfm
from zipmvs_ros.data.view_set import ViewSet
from zipmvs_ros.errors import InputError

#: Relative widening of the calibration's disparity range (both ends) for the depth bracket.
RANGE_MARGIN: float = 0.15
_REQUIRED = ("cam0", "cam1", "doffs", "baseline", "vmin", "vmax")


@dataclass(frozen=True)
class StereoCalib:
    """calib.txt of one scene (baseline in metres)."""

    K0: np.ndarray
    K1: np.ndarray
    doffs: float
    baseline_m: float
    vmin: float
    vmax: float

    def depth_from_disparity(self, disparity: np.ndarray) -> np.ndarray:
        """(H, W) disparity (px, non-finite unknown) -> (H, W) float32 depth (m, NaN unknown)."""
        d = np.asarray(disparity, dtype=np.float64)
        denom = d + self.doffs
        with np.errstate(divide="ignore", invalid="ignore"):
            z = self.K0[0, 0] * self.baseline_m / denom
        return np.where(np.isfinite(d) & (denom > 0), z, np.nan).astype(np.float32)

    def depth_bracket(self) -> tuple[float, float]:
        """(d_min, d_max) from [vmin, vmax] widened by RANGE_MARGIN."""
        f_b = self.K0[0, 0] * self.baseline_m
        near_disp = self.vmax * (1.0 + RANGE_MARGIN) + self.doffs
        far_disp = max(self.vmin * (1.0 - RANGE_MARGIN), 0.0) + self.doffs
        return float(f_b / near_disp), float(f_b / far_disp)


def _matrix(text: str, where: str) -> np.ndarray:
    rows = [r.split() for r in text.strip().strip("[]").split(";")]
    try:
        K = np.array([[float(v) for v in r] for r in rows], dtype=np.float64)
    except ValueError as exc:
        raise InputError(f"{where}: malformed matrix {text!r}") from exc
    if K.shape != (3, 3):
        raise InputError(f"{where}: expected a 3x3 matrix, got shape {K.shape}")
    return K


def read_calib(path: str | Path) -> StereoCalib:
    """Parse a Middlebury ``calib.txt`` (key=value lines)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: calib.txt not found")
    values: dict[str, str] = {}
    for line in path.read_text(encoding="utf-8", errors="replace").splitlines():
        m = re.match(r"\s*(\w+)\s*=\s*(.+?)\s*$", line)
        if m:
            values[m.group(1)] = m.group(2)
    missing = [k for k in _REQUIRED if k not in values]
    if missing:
        raise InputError(f"{path}: missing {', '.join(missing)}")
    try:
        nums = {k: float(values[k]) for k in ("doffs", "baseline", "vmin", "vmax")}
    except ValueError as exc:
        raise InputError(f"{path}: non-numeric calibration value ({exc})") from exc
    if nums["baseline"] <= 0 or nums["vmax"] <= nums["vmin"]:
        raise InputError(f"{path}: need baseline > 0 and vmax > vmin")
    return StereoCalib(_matrix(values["cam0"], f"{path} cam0"), _matrix(values["cam1"], f"{path} cam1"),
                       nums["doffs"], nums["baseline"] / 1000.0, nums["vmin"], nums["vmax"])


def scene_folders(root: str | Path) -> list[Path]:
    """Sorted scene folders (those with calib.txt) under ``root``, or ``root`` itself."""
    root = Path(root)
    if (root / "calib.txt").is_file():
        return [root]
    if not root.is_dir():
        raise InputError(f"{root}: not a folder")
    found = sorted(p for p in root.iterdir() if (p / "calib.txt").is_file())
    if not found:
        raise InputError(f"{root}: no Middlebury scene (folder with calib.txt, im0.png, im1.png, disp0GT.pfm)")
    return found


def load_scene(folder: str | Path) -> ViewSet:
    """Left (reference, with GT depth) and right view of one scene."""
    folder = Path(folder)
    calib = read_calib(folder / "calib.txt")
    left = read_image(folder / "im0.png")
    right = read_image(folder / "im1.png")
    gt_path = folder / "disp0GT.pfm"
    if not gt_path.is_file():
        raise InputError(f"{folder}: disp0GT.pfm not found")
    disparity = read_pfm(gt_path)
    if disparity.shape != left.shape[:2] or right.shape != left.shape:
        raise InputError(f"{folder}: im0 {left.shape}, im1 {right.shape} and disp0GT {disparity.shape} disagree")
    right_pose = np.eye(4)
    right_pose[0, 3] = calib.baseline_m  # world (= left camera) <- right camera
    ref = Frame(left, calib.K0, np.eye(4), name="im0", frame_id=folder.name, depth_gt=calib.depth_from_disparity(disparity))
    src = Frame(right, calib.K1, right_pose, name="im1", frame_id=folder.name)
    d_min, d_max = calib.depth_bracket()
    return ViewSet(f"middlebury/{folder.name}", "middlebury", folder.name, [ref, src], d_min, d_max)


def load_scenes(root: str | Path, names: list[str] | None = None) -> list[ViewSet]:
    """Every scene under ``root`` (or only ``names``, which must all exist)."""
    folders = {p.name: p for p in scene_folders(root)}
    if names is not None:
        unknown = sorted(set(names) - set(folders))
        if unknown:
            raise InputError(f"{root}: no scene named {', '.join(unknown)} (have {', '.join(sorted(folders))})")
        folders = {n: folders[n] for n in names}
    return [load_scene(p) for p in folders.values()]
