"""7-Scenes sequences: frame index, depth decoding, pose reading, source ranking by baseline and
overlap, the train/validation split and errors on bad input."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from zipmvs_ros.data.sevenscenes import (
    COLOUR_K,
    load_view_set,
    open_sequence,
    rank_sources,
    register_depth,
    split_positions,
    view_set_gt_agreement,
)
from zipmvs_ros.errors import InputError

K = np.array([[100.0, 0, 32.0], [0, 100.0, 24.0], [0, 0, 1]])


def _write_sequence(root: Path, xs: list[float], depth_m: float = 2.0) -> None:
    """A camera translating along x, looking at a fronto-parallel plane at ``depth_m``; colour and
    depth share K (registered)."""
    root.mkdir()
    np.savetxt(root / "camera-intrinsics.txt", K)
    np.savetxt(root / "colour-intrinsics.txt", K)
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


def test_depth_is_resampled_onto_the_colour_grid(tmp_path: Path) -> None:
    _write_sequence(tmp_path / "seq", [0.0, 0.1])
    K_colour = np.array([[80.0, 0, 30.0], [0, 80.0, 20.0], [0, 0, 1]])
    np.savetxt(tmp_path / "seq" / "colour-intrinsics.txt", K_colour)
    seq = open_sequence(tmp_path / "seq")
    assert np.allclose(seq.K, K_colour) and np.allclose(seq.K_depth, K)
    assert np.allclose(seq.frame(0).K, K_colour)
    raw = np.full((48, 64), 2.0, np.float32)
    raw[:, 40:] = 3.0  # a depth edge between depth columns 39 and 40
    reg = register_depth(raw, K, K_colour)
    # Colour column u sees depth column 32 + (100 / 80) * (u - 30): the edge lands at u = 36.4.
    assert np.all(reg[20, 31:36] == 2.0) and np.all(reg[20, 37:50] == 3.0)
    # The colour camera sees wider than the depth camera: its border has no depth.
    assert np.isnan(reg[20, 0]) and np.isnan(reg[20, 63]) and np.isnan(reg[0, 30])
    assert set(np.unique(reg[np.isfinite(reg)])) == {2.0, 3.0}  # nearest sample, no blending
    without = tmp_path / "plain"
    _write_sequence(without, [0.0, 0.1])
    (without / "colour-intrinsics.txt").unlink()
    assert np.allclose(open_sequence(without).K, COLOUR_K)  # the 7-Scenes default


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


def test_sources_are_spread_not_adjacent(tmp_path: Path) -> None:
    _write_sequence(tmp_path / "seq", [0.01 * i for i in range(60)])
    seq = open_sequence(tmp_path / "seq")

    def gaps(vs) -> list[float]:
        xs = sorted(f.world_T_cam[0, 3] for f in vs.frames)
        return list(np.diff(xs))

    best = load_view_set(seq, 30, 5, spread=False)
    spread = load_view_set(seq, 30, 5)
    # The plain ranking takes the four sources closest to the 8 % baseline: 2 cm apart in pairs.
    assert min(gaps(best)) < 0.025
    # Spread: still the best-ranked source first, and no two views closer than 4 cm (2 % of 2 m).
    assert spread.frames[1].name == best.frames[1].name
    assert min(gaps(spread)) >= 0.04, gaps(spread)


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


def _photometric_ncc(seq, ref: int, src: int) -> float:
    """NCC between the reference image and the source warped into it through the GT depth."""
    fr, fs = seq.frame(ref, with_depth=True), seq.frame(src)
    ys, xs = np.nonzero(np.isfinite(fr.depth_gt))
    z = fr.depth_gt[ys, xs]
    pts = np.linalg.inv(fr.K) @ np.stack([xs, ys, np.ones_like(xs)]) * z
    cam = (np.linalg.inv(fs.world_T_cam) @ fr.world_T_cam @ np.vstack([pts, np.ones_like(z)]))[:3]
    uv = (fs.K @ cam) / cam[2]
    inside = (uv[0] > 1) & (uv[0] < 638) & (uv[1] > 1) & (uv[1] < 478) & (cam[2] > 0)
    maps = [np.full(fr.depth_gt.shape, -1, np.float32) for _ in range(2)]
    for m, row in zip(maps, uv[:2]):
        m[ys[inside], xs[inside]] = row[inside]
    grey = [cv2.cvtColor(f.image, cv2.COLOR_RGB2GRAY).astype(np.float32) for f in (fr, fs)]
    warped = cv2.remap(grey[1], maps[0], maps[1], cv2.INTER_LINEAR)[ys[inside], xs[inside]]
    a, b = grey[0][ys[inside], xs[inside]], warped
    a, b = a - a.mean(), b - b.mean()
    return float((a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum()))


def test_shared_sequence_colour_intrinsics_fit_the_photographs(shared_data: Path, tmp_path: Path) -> None:
    root = shared_data / "sevenscenes_seq"
    if not root.exists():
        pytest.skip("sevenscenes_seq is not in ../shared/data")
    seq = open_sequence(root)
    # The same sequence read as the release describes it: one K for colour and depth.
    as_released = type(seq)(seq.root, seq.numbers, seq.K_depth, seq.K_depth, seq.poses)
    pairs = [(70, 90), (190, 210), (310, 330), (430, 450)]
    ours = [_photometric_ncc(seq, r, s) for r, s in pairs]
    theirs = [_photometric_ncc(as_released, r, s) for r, s in pairs]
    assert all(a > b + 0.02 for a, b in zip(ours, theirs)), (ours, theirs)


def test_gt_agreement_of_a_view_set(tmp_path: Path) -> None:
    """The reference's GT against its sources' GT, looked up in the sequence by frame number: on
    the synthetic plane every pixel seen by a source agrees; a source not in the sequence is a
    clear error."""
    import dataclasses

    _write_sequence(tmp_path / "seq", [0.02 * i for i in range(30)])
    seq = open_sequence(tmp_path / "seq")
    vs = load_view_set(seq, 15, 3)
    rel = view_set_gt_agreement(seq, vs)
    assert rel.size > 0 and np.abs(rel).max() < 1e-3
    stray = dataclasses.replace(vs, frames=[vs.frames[0], dataclasses.replace(vs.frames[1], name="999999")])
    with pytest.raises(InputError, match="999999"):
        view_set_gt_agreement(seq, stray)


def test_precision_report_gt_agreement_ceiling(tmp_path: Path) -> None:
    """zipmvs-precision-report's data ceiling for 7-Scenes: on the consistent synthetic plane every
    share is 1 (the held-back references and their sources, as zipmvs-eval picks them)."""
    from zipmvs_ros.tools.evaluate import sevenscenes_cases
    from zipmvs_ros.tools.precision_report import sevenscenes_gt_agreement

    _write_sequence(tmp_path / "seq", [0.01 * i for i in range(200)])
    shares = sevenscenes_gt_agreement(tmp_path / "seq", sevenscenes_cases(tmp_path / "seq", 2, 5))
    assert set(shares) == {"within_1pct", "within_2pct", "within_5pct", "within_10pct"}
    assert shares["within_1pct"] == pytest.approx(1.0)


def test_precision_report_photometric_ceiling(tmp_path: Path) -> None:
    """zipmvs-precision-report's photometric ceiling runs on the view sets zipmvs-eval picks: one
    summary per reference (its four sources) and one pooled over every pair."""
    import argparse

    from zipmvs_ros.tools.analysis_samples import grouped_view_sets
    from zipmvs_ros.tools.precision_report import photometric_ceilings

    _write_sequence(tmp_path / "seq", [0.01 * i for i in range(200)])
    args = argparse.Namespace(middlebury=None, scenes="", sevenscenes=tmp_path / "seq", sevenscenes_frames=2)
    report = photometric_ceilings(list(grouped_view_sets(args)))
    assert set(report) == {"sevenscenes"}
    entry = report["sevenscenes"]
    assert entry["pairs"] == 8 and [len(r["peak_offsets"]) for r in entry["per_reference"]] == [4, 4]
    assert all(r["key"].startswith("sevenscenes/seq/") for r in entry["per_reference"])
    assert 0.0 <= entry["pairs_peak_within_1pct"] <= entry["pairs_peak_within_2pct"] <= 1.0
    assert abs(entry["median_abs_peak_offset"]) <= 0.15 + 1e-9  # the sweep's reach
