"""Tests of zipmvs_ros.data.ply: round trips through plyfile and the own reader."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from plyfile import PlyData, PlyElement

from zipmvs_ros.errors import InputError
from zipmvs_ros.data.ply import read_ply, write_ply


def _cloud(n: int = 50, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    xyz = rng.normal(size=(n, 3)).astype(np.float32)
    rgb = rng.integers(0, 256, size=(n, 3), dtype=np.uint8)
    normals = rng.normal(size=(n, 3)).astype(np.float32)
    return xyz, rgb, normals


def test_round_trip_plyfile_and_own_reader(tmp_path: Path) -> None:
    xyz, rgb, normals = _cloud()
    out = write_ply(tmp_path / "cloud.ply", xyz, rgb, normals)
    ply = PlyData.read(str(out))
    assert ply.text is False and ply.byte_order == "<"
    v = ply["vertex"].data
    assert [p.name for p in ply["vertex"].properties] == ["x", "y", "z", "nx", "ny", "nz",
                                                          "red", "green", "blue"]
    assert v["x"].dtype == np.float32 and v["red"].dtype == np.uint8
    np.testing.assert_array_equal(np.stack([v["x"], v["y"], v["z"]], 1), xyz)
    np.testing.assert_array_equal(np.stack([v["nx"], v["ny"], v["nz"]], 1), normals)
    np.testing.assert_array_equal(np.stack([v["red"], v["green"], v["blue"]], 1), rgb)
    back = read_ply(out)
    np.testing.assert_array_equal(back.xyz, xyz)
    np.testing.assert_array_equal(back.rgb, rgb)
    np.testing.assert_array_equal(back.normals, normals)


def test_xyz_only_and_empty(tmp_path: Path) -> None:
    xyz, _, _ = _cloud(5)
    back = read_ply(write_ply(tmp_path / "a.ply", xyz.astype(np.float64)))
    np.testing.assert_array_equal(back.xyz, xyz)
    assert back.rgb is None and back.normals is None
    empty = read_ply(write_ply(tmp_path / "e.ply", np.zeros((0, 3)), np.zeros((0, 3), np.uint8)))
    assert empty.xyz.shape == (0, 3) and empty.rgb.shape == (0, 3)
    assert PlyData.read(str(tmp_path / "e.ply"))["vertex"].count == 0


def test_atomic_overwrite_leaves_no_temp(tmp_path: Path) -> None:
    target = tmp_path / "c.ply"
    xyz, rgb, _ = _cloud(10)
    write_ply(target, xyz, rgb)
    write_ply(target, xyz[:3], rgb[:3])
    assert read_ply(target).xyz.shape == (3, 3)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.ply"]
    # A failed write (bad colours) leaves the old file in place.
    with pytest.raises(InputError):
        write_ply(target, xyz, rgb.astype(np.float32))
    assert read_ply(target).xyz.shape == (3, 3)


@pytest.mark.parametrize("text,byte_order", [(True, "="), (False, ">")])
def test_reads_plyfile_written_files(tmp_path: Path, text: bool, byte_order: str) -> None:
    xyz, rgb, _ = _cloud(7, seed=3)
    meta = np.array([(1.5, 2)], dtype=[("scale", "f8"), ("id", "i4")])
    vert = np.empty(7, dtype=[("x", "f8"), ("y", "f8"), ("z", "f8"), ("intensity", "f4"),
                              ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    vert["x"], vert["y"], vert["z"] = xyz.T.astype(np.float64)
    vert["intensity"] = 0.5
    vert["red"], vert["green"], vert["blue"] = rgb.T
    face = np.array([([0, 1, 2],)], dtype=[("vertex_indices", "i4", (3,))])
    path = tmp_path / "ext.ply"
    PlyData([PlyElement.describe(meta, "meta"), PlyElement.describe(vert, "vertex"),
             PlyElement.describe(face, "face")], text=text, byte_order=byte_order).write(str(path))
    back = read_ply(path)
    np.testing.assert_allclose(back.xyz, xyz, rtol=1e-6)
    np.testing.assert_array_equal(back.rgb, rgb)


def test_errors(tmp_path: Path) -> None:
    xyz, rgb, _ = _cloud(4)
    with pytest.raises(InputError):
        write_ply(tmp_path / "missing" / "c.ply", xyz)
    with pytest.raises(InputError):
        write_ply(tmp_path / "c.ply", xyz[:, :2])
    with pytest.raises(InputError):
        write_ply(tmp_path / "c.ply", xyz, rgb[:2])
    with pytest.raises(InputError):
        read_ply(tmp_path / "nope.ply")
    bad = tmp_path / "bad.ply"
    bad.write_bytes(b"not a ply\n")
    with pytest.raises(InputError):
        read_ply(bad)
    good = write_ply(tmp_path / "t.ply", xyz, rgb)
    truncated = tmp_path / "trunc.ply"
    truncated.write_bytes(good.read_bytes()[:-5])
    with pytest.raises(InputError, match="truncated"):
        read_ply(truncated)
