"""Middlebury 2014 stereo scenes as two-view MVS problems: calib.txt, depth from disparity,
the depth bracket, the rectified geometry, and clear errors on bad input."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from zipmvs_ros.data.middlebury_stereo import load_scene, load_scenes, read_calib, scene_folders
from zipmvs_ros.data.mvsnet_format import write_pfm
from zipmvs_ros.errors import InputError

CALIB = """cam0=[500.0 0 100.5; 0 500.0 60.25; 0 0 1]
cam1=[500.0 0 110.5; 0 500.0 60.25; 0 0 1]
doffs=10.0
baseline=200.0
width=200
height=120
ndisp=64
isint=0
vmin=20
vmax=60
dyavg=0
dymax=0
"""


def _write_scene(folder: Path, disparity: np.ndarray, calib: str = CALIB) -> None:
    folder.mkdir(parents=True)
    (folder / "calib.txt").write_text(calib)
    h, w = disparity.shape
    rng = np.random.default_rng(0)
    for name in ("im0.png", "im1.png"):
        cv2.imwrite(str(folder / name), rng.integers(0, 255, (h, w, 3), dtype=np.uint8))
    write_pfm(folder / "disp0GT.pfm", disparity.astype(np.float32))


def test_calib_and_depth_formula(tmp_path: Path) -> None:
    disp = np.full((120, 200), 40.0, np.float32)
    disp[0, 0] = np.inf
    _write_scene(tmp_path / "S", disp)
    calib = read_calib(tmp_path / "S" / "calib.txt")
    assert calib.baseline_m == pytest.approx(0.2)
    assert calib.K1[0, 2] - calib.K0[0, 2] == pytest.approx(calib.doffs)
    vs = load_scene(tmp_path / "S")
    ref, src = vs.frames
    gt = ref.depth_gt
    assert np.isnan(gt[0, 0])
    assert gt[5, 5] == pytest.approx(500.0 * 0.2 / (40.0 + 10.0))  # Z = f B / (d + doffs)
    # The right camera sits +baseline along x of the left (the world frame).
    assert np.allclose(ref.world_T_cam, np.eye(4))
    assert src.world_T_cam[0, 3] == pytest.approx(0.2) and np.allclose(src.world_T_cam[:3, :3], np.eye(3))
    # The bracket (from vmin/vmax) contains every GT depth of disparities in [vmin, vmax].
    assert vs.depth_min < 500 * 0.2 / (60 + 10) and vs.depth_max > 500 * 0.2 / (20 + 10)


def test_geometry_reprojects_a_point_to_its_disparity(tmp_path: Path) -> None:
    """A left pixel at depth Z lands at x - d in the right image (d its disparity)."""
    disp = np.full((120, 200), 30.0, np.float32)
    _write_scene(tmp_path / "S", disp)
    ref, src = load_scene(tmp_path / "S").frames
    x, y = 150.0, 70.0
    z = float(ref.depth_gt[int(y), int(x)])
    p_world = ref.world_T_cam @ np.r_[np.linalg.inv(ref.K) @ np.array([x, y, 1.0]) * z, 1.0]
    p_src = np.linalg.inv(src.world_T_cam) @ p_world
    uv = src.K @ p_src[:3]
    assert uv[0] / uv[2] == pytest.approx(x - 30.0, abs=1e-6)
    assert uv[1] / uv[2] == pytest.approx(y, abs=1e-6)


def test_bad_input_is_reported(tmp_path: Path) -> None:
    _write_scene(tmp_path / "Missing", np.ones((10, 12), np.float32), CALIB.replace("baseline=200.0\n", ""))
    with pytest.raises(InputError, match="baseline"):
        read_calib(tmp_path / "Missing" / "calib.txt")
    _write_scene(tmp_path / "Shape", np.ones((10, 12), np.float32))
    cv2.imwrite(str(tmp_path / "Shape" / "im1.png"), np.zeros((11, 12, 3), np.uint8))
    with pytest.raises(InputError, match="disagree"):
        load_scene(tmp_path / "Shape")
    with pytest.raises(InputError, match="no scene named"):
        load_scenes(tmp_path, ["Nope"])
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no Middlebury scene"):
        scene_folders(tmp_path / "empty")
    with pytest.raises(InputError, match="not a folder"):
        scene_folders(tmp_path / "absent")


def test_shared_scenes_load_with_plausible_depth(shared_data: Path) -> None:
    root = shared_data / "middlebury_eval3_q"
    if not root.exists():
        pytest.skip("middlebury_eval3_q is not in ../shared/data")
    names = [p.name for p in scene_folders(root)]
    assert len(names) == 13
    for vs in load_scenes(root, ["Teddy", "Pipes"]):
        gt = vs.frames[0].depth_gt
        valid = np.isfinite(gt)
        assert valid.mean() > 0.8
        assert vs.depth_min < np.nanmin(gt) and np.nanmax(gt) < vs.depth_max
        assert 0.5 < np.nanmedian(gt) < 10.0  # metres: indoor scenes
