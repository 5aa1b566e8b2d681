"""The 7-Scenes node benchmark pieces: a bag of the held-back block (zipmvs-make-bag --sevenscenes)
and the per-map scoring against GT and the offline network (tools/node_gt.py), on 3 small frames."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from zipmvs_ros.data.bags import read_frames, read_sequence_info
from zipmvs_ros.data.mvsnet_format import resize_nearest
from zipmvs_ros.data.sevenscenes import heldback_positions, open_sequence
from zipmvs_ros.tools import make_bag
from zipmvs_ros.tools.node_gt import bag_positions, format_gt_report, score_maps

HW = (48, 64)


@pytest.fixture
def seven(shared_data: Path) -> Path:
    root = shared_data / "sevenscenes_seq"
    if not root.is_dir():
        pytest.skip("sevenscenes_seq is not in ../shared/data")
    return root


@pytest.fixture
def small_bag(seven: Path, tmp_path: Path) -> Path:
    out = tmp_path / "7s"
    assert make_bag.main([str(out), "--sevenscenes", str(seven), "--positions", "440:452", "--hz", "10",
                          "--size", f"{HW[0]}x{HW[1]}"]) == 0
    return out


def test_heldback_block_is_the_validation_split(seven: Path) -> None:
    seq = open_sequence(seven)
    held = heldback_positions(seq)
    assert held == list(range(len(seq.numbers) - len(held), len(seq.numbers)))
    assert len(held) == round(0.2 * len(seq.numbers))


def test_sevenscenes_bag_is_a_plain_camera_stream(small_bag: Path, seven: Path) -> None:
    info = read_sequence_info(small_bag)
    assert "depth_min" not in info and "depth_max" not in info  # no depth hints for the node
    assert info["positions"] == list(range(440, 452))
    frames = read_frames(small_bag, with_depth=True)
    assert len(frames) == 12 and all(f.depth_gt is None for f in frames)
    stamps = np.array([f.stamp_ns for f in frames])
    assert np.allclose(np.diff(stamps), 1e8)  # 10 Hz
    seq = open_sequence(seven)
    assert np.allclose(frames[3].world_T_cam, seq.poses[443], atol=1e-6)  # optical frame, camera -> world
    assert np.allclose(frames[3].K[0, 0], seq.K[0, 0] * HW[1] / 640)
    root, positions = bag_positions(small_bag)
    assert root == seven.resolve() and sorted(positions.values()) == list(range(440, 452))


def test_make_bag_rejects_bad_positions(seven: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert make_bag.main([str(tmp_path / "x"), "--sevenscenes", str(seven), "--positions", "40:9999"]) == 1
    assert "--positions 40:9999" in capsys.readouterr().err


def test_scores_against_gt_and_offline(small_bag: Path, seven: Path, tmp_path: Path) -> None:
    """GT-perfect maps meet the target; maps 30 % too far do not; the offline scores are cached."""
    seq = open_sequence(seven)
    _, positions = bag_positions(small_bag)
    stamps = sorted(positions)
    gt = {s: resize_nearest(seq.depth(positions[s]), HW) for s in stamps}
    perfect = {stamps[5]: gt[stamps[5]]}
    far = {stamps[8]: gt[stamps[8]] * 1.3, 123: gt[stamps[8]]}  # 123: a stamp not in the bag
    cache = tmp_path / "offline.json"
    good = score_maps(perfect, small_bag, offline=True, n_views=3, cache=cache, cpu_kernels=False)
    assert len(good.frames) == 1 and good.frames[0].position == positions[stamps[5]]
    frame = good.frames[0]
    assert frame.node["within_2pct"] == pytest.approx(1.0) and frame.node["abs_rel"] < 1e-6
    assert 0.0 <= frame.offline["within_2pct"] < 1.0 and frame.offline["abs_rel"] > 0
    assert len(frame.offline_sources) == 2 and frame.number not in frame.offline_sources
    assert all(n in seq.numbers[440:452] for n in frame.offline_sources)
    assert frame.meets_target
    bad = score_maps(far, small_bag, offline=True, n_views=3, cache=cache, cpu_kernels=False)
    assert bad.unmatched_maps == 1 and bad.frames[0].node["abs_rel"] == pytest.approx(0.3, abs=1e-3)
    assert bad.frames[0].node["within_5pct"] == 0.0 and not bad.frames[0].meets_target
    summary = bad.summary()
    assert summary["refs_covered"] == 1 and summary["frames_in_bag"] == 12 and summary["meets_target"] == 0.0
    assert "1 of 12 frames" in format_gt_report(bad)
    again = score_maps(perfect, small_bag, offline=True, n_views=3, cache=cache, cpu_kernels=False)  # from the cache
    assert again.frames[0].offline == frame.offline and len(cache.read_text()) > 0


def test_past_only_offline_sources_and_rescoring_cli(small_bag: Path, seven: Path, tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    """--offline-sources past: the offline network only sees earlier frames (what a live node has);
    the first frame has none and gets no offline score. The CLI rescores maps saved as NPZ."""
    import json

    from zipmvs_ros.tools import node_gt

    seq = open_sequence(seven)
    _, positions = bag_positions(small_bag)
    stamps = sorted(positions)
    maps = {s: resize_nearest(seq.depth(positions[s]), HW) for s in (stamps[0], stamps[9])}
    report = score_maps(maps, small_bag, n_views=3, sources="past", cpu_kernels=False)
    first, late = report.frames
    assert not first.offline and not first.meets_target  # nothing before the first frame
    assert late.offline and all(n < late.number for n in late.offline_sources)
    npz = tmp_path / "maps.npz"
    np.savez_compressed(npz, **{str(k): v for k, v in maps.items()})
    out = tmp_path / "rescored.json"
    assert node_gt.main(["--bag", str(small_bag), "--maps", str(npz), "--offline-sources", "past", "--views", "3",
                         "--eager", "--json", str(out)]) == 0
    saved = json.loads(out.read_text())
    assert saved["offline_sources"] == "past" and saved["summary"]["refs_covered"] == 2
    assert "2 of 12 frames" in capsys.readouterr().out
    assert node_gt.main(["--bag", str(small_bag), "--maps", str(tmp_path / "missing.npz")]) == 1
