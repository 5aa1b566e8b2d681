"""7-Scenes sequences: frame index, depth decoding, pose reading, source ranking by baseline and
overlap, the train/validation split and errors on bad input."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from zipmvs_ros.data.sevenscenes import load_view_set, open_sequence, rank_sources, split_positions
from zipmvs_ros.errors import InputError

K = np.array([[100.0, 0, 32.0], [0, 100.0, 24.0], [0, 0, 1]])


def _write_sequence(root: Path, xs: list[float], depth_m: float = 2.0) -> None:
    """A camera translating along x, looking at a fronto-parallel plane at ``depth_m``."""
    root.mkdir()
    np.savetxt(root / "camera-intrinsics.txt", K)
    rng = np.random.default_rng(0)
    for i, x in enumerate(xs):
        n = 2 * i
        cv2.imwrite(str(root / f"frame-{n:06d}.color.jpg"), rng.integers(0, 255, (48, 64, 3), dtype=np.uint8))
        depth = np.full((48, 64), int(depth_m * 1000), np.uint16)
        depth[0, :5] = 0
        depth[1, :5] = 65535
        cv2.imwrite(str(root / f"frame-{n:06d}.depth.png"), depth)
        pose = np.eye(4)
        pose[0, 3] = x
        # Printed rotations are orthonormal only to ~1e-3: the reader must cope.
        pose[:3, :3] += 1e-4 * rng.standard_normal((3, 3))
        np.savetxt(root / f"frame-{n:06d}.pose.txt", pose)


def test_index_depth_and_poses(tmp_path: Path) -> None:
    _write_sequence(tmp_path / "seq", [0.01 * i for i in range(30)])
    seq = open_sequence(tmp_path / "seq")
    assert seq.numbers[:3] == [0, 2, 4] and len(seq.numbers) == 30
    depth = seq.depth(3)
    assert np.isnan(depth[0, :5]).all() and np.isnan(depth[1, :5]).all()
    assert depth[10, 10] == pytest.approx(2.0)
    R = seq.poses[5][:3, :3]
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-9) and np.linalg.det(R) == pytest.approx(1.0)
    assert seq.poses[5][0, 3] == pytest.approx(0.05)


def test_sources_follow_baseline_and_overlap(tmp_path: Path) -> None:
    _write_sequence(tmp_path / "seq", [0.01 * i for i in range(40)])
    seq = open_sequence(tmp_path / "seq")
    depth = seq.depth(10)
    ranked = rank_sources(seq, 10, [c for c in range(40) if c != 10], depth)
    baselines = {c: abs(c - 10) * 0.01 / 2.0 for c, _ in ranked}
    # Baselines outside 2 %..30 % of the 2 m depth are dropped; the best is near 8 %.
    assert all(0.02 <= b <= 0.3 for b in baselines.values())
    assert 0.1 <= abs(ranked[0][0] - 10) * 0.01 <= 0.22
    vs = load_view_set(seq, 10, 4)
    assert [f.name for f in vs.frames][0] == "000020" and len(vs.frames) == 4
    assert vs.depth_min < 2.0 < vs.depth_max
    with pytest.raises(InputError, match="usable sources"):
        load_view_set(seq, 10, 30)


def test_split_keeps_a_gap(tmp_path: Path) -> None:
    train, val = split_positions(500)
    assert val == list(range(400, 500)) and train[-1] + 20 < val[0]
    assert not set(train) & set(val)


def test_bad_input(tmp_path: Path) -> None:
    _write_sequence(tmp_path / "seq", [0.0, 0.1, 0.2])
    (tmp_path / "seq" / "frame-000002.pose.txt").write_text("1 2 3\n")
    with pytest.raises(InputError, match="4x4"):
        open_sequence(tmp_path / "seq")
    with pytest.raises(InputError, match="not a folder"):
        open_sequence(tmp_path / "missing")


def test_shared_sequence(shared_data: Path) -> None:
    root = shared_data / "sevenscenes_seq"
    if not root.exists():
        pytest.skip("sevenscenes_seq is not in ../shared/data")
    seq = open_sequence(root)
    assert len(seq.numbers) == 500
    vs = load_view_set(seq, 420, 5)
    assert len(vs.frames) == 5 and vs.frames[0].hw == (480, 640)
    valid = np.isfinite(vs.frames[0].depth_gt)
    assert valid.mean() > 0.5 and 0.2 < vs.depth_min < vs.depth_max < 10.0
