"""Depth range from ORB features triangulated with known poses (core/range_from_features.py) and its
use by zipmvs-reconstruct on a bag that records no range (compressed images, one corrupt)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from zipmvs_ros.core.frame import Frame
from zipmvs_ros.core.range_from_features import (FeatureCache, FeatureRangeConfig, estimate_frame_ranges,
                                                 range_from_depths, triangulate_pair, detect_features)
from zipmvs_ros.data.bags import BagWriter, make_header, read_frames
from zipmvs_ros.errors import ConfigError, InputError
from zipmvs_ros.offline import estimate_depth_ranges

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def bag_frames() -> dict[str, list[Frame]]:
    return {name: read_frames(REPO / "bags" / name) for name in ("space_flyaround", "ground_robot")}


def _gt_percentiles(frame: Frame, q: list[float]) -> np.ndarray:
    gt = frame.depth_gt
    return np.percentile(gt[np.isfinite(gt) & (gt > 0)], q)


@pytest.mark.parametrize("name", ["space_flyaround", "ground_robot"])
def test_triangulated_range_brackets_the_scene(bag_frames: dict, name: str) -> None:
    frames = bag_frames[name][:8:2]
    ranges = estimate_frame_ranges(frames, neighbours=1)
    for frame, r in zip(frames, ranges):
        assert r is not None and r.points > 100
        # The forward-driving robot loses its far matches to the parallax test; the fly-around does not.
        if name == "ground_robot":
            assert r.low_parallax > FeatureRangeConfig().low_parallax_share
        else:
            assert r.low_parallax < FeatureRangeConfig().low_parallax_share
        p10, p50, p90 = _gt_percentiles(frame, [10, 50, 90])
        assert r.depth_min < p10 and r.depth_max > p90
        assert r.depth_max / r.depth_min < 20.0  # far narrower than a blind 0.1..1000 m
        assert abs(r.median - p50) < 0.25 * p50
    # The largest baseline of a source that gave points comes with the range (the trust check uses it).
    cache = FeatureCache(FeatureRangeConfig())
    r = cache.depth_range(frames[1], [frames[0], frames[2]])
    dist = [float(np.linalg.norm(f.world_T_cam[:3, 3] - frames[1].world_T_cam[:3, 3])) for f in (frames[0], frames[2])]
    assert r is not None and r.baseline == pytest.approx(max(dist))
    # A source whose baseline is under min_baseline_ratio of its points' median depth gives none.
    near_only = FeatureCache(FeatureRangeConfig(min_baseline_ratio=min(dist) / r.median * 1.5))
    kept = near_only.depth_range(frames[1], [frames[0], frames[2]])
    assert kept is None or kept.points < r.points
    assert FeatureCache(FeatureRangeConfig(min_baseline_ratio=100.0)).depth_range(frames[1], frames[::2]) is None


def test_triangulated_points_lie_on_the_gt_surface(bag_frames: dict) -> None:
    ref, src = bag_frames["ground_robot"][4], bag_frames["ground_robot"][6]
    cfg = FeatureRangeConfig()
    f_ref = detect_features(ref, cfg)
    depths = triangulate_pair(ref, src, f_ref, detect_features(src, cfg), cfg)
    assert depths.size > 100 and np.all(depths > 0)
    # Feature positions are in full-image pixels: reading the GT there agrees with the triangulation.
    cache = FeatureCache(cfg)
    assert cache.depths(ref, [src]).size == depths.size
    assert cache.features(ref) is cache.features(ref)  # cached per stamp
    p5, p95 = _gt_percentiles(ref, [1, 99])
    inside = np.mean((depths > 0.9 * p5) & (depths < 1.1 * p95))
    assert inside > 0.9


def test_no_baseline_or_no_texture_gives_no_range(bag_frames: dict) -> None:
    f = bag_frames["ground_robot"][0]
    twin = Frame(f.image.copy(), f.K, f.world_T_cam, f.stamp_ns + 1, name="twin")
    assert FeatureCache(FeatureRangeConfig()).depth_range(f, [twin]) is None  # zero parallax
    black = [Frame(np.zeros_like(x.image), x.K, x.world_T_cam, x.stamp_ns) for x in bag_frames["ground_robot"][:3]]
    assert all(r is None for r in estimate_frame_ranges(black))
    with pytest.raises(InputError, match="cannot estimate the depth range"):
        estimate_depth_ranges(black)


def test_range_from_depths_percentiles_and_margin() -> None:
    cfg = FeatureRangeConfig(low_percentile=10.0, high_percentile=90.0, margin=0.5, far_margin=0.25,
                             low_parallax_share=0.1, far_margin_low_parallax=1.0, min_points=5)
    depths = np.array([np.nan, -1.0, *np.linspace(10.0, 20.0, 101)])
    r = range_from_depths(depths, cfg)
    assert r is not None and r.points == 101
    assert r.depth_min == pytest.approx(11.0 / 1.5) and r.depth_max == pytest.approx(19.0 * 1.25)
    assert r.median == pytest.approx(15.0)
    # Many matches lost to the parallax test: the far structure they saw is not in the percentiles.
    assert range_from_depths(depths, cfg, low_parallax=0.1).depth_max == pytest.approx(19.0 * 1.25)
    wide = range_from_depths(depths, cfg, low_parallax=0.4)
    assert wide.depth_max == pytest.approx(19.0 * 2.0) and wide.depth_min == pytest.approx(r.depth_min)
    assert wide.low_parallax == pytest.approx(0.4)
    assert range_from_depths(np.ones(4), cfg) is None


@pytest.mark.parametrize("kwargs", [{"max_features": 5}, {"max_dim": 10}, {"ratio": 0.0}, {"min_points": 2},
                                    {"min_parallax_deg": 0.0}, {"low_percentile": 60.0}, {"margin": -0.1},
                                    {"far_margin": -0.1}, {"far_margin_low_parallax": float("nan")},
                                    {"low_parallax_share": 1.5}])
def test_bad_config_is_rejected(kwargs: dict) -> None:
    with pytest.raises(ConfigError):
        FeatureRangeConfig(**kwargs)


def test_reconstruct_robot_bag_without_range_compressed_and_one_corrupt_frame(
        bag_frames: dict, tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    """Like `ros2 bag record` of a real camera: jpeg CompressedImage on image_raw/compressed, no
    /zipmvs/info; one JPEG is garbage (skipped with a warning)."""
    from zipmvs_ros.tools import reconstruct

    frames = bag_frames["ground_robot"][:10:2]
    bag = tmp_path / "robot"
    with BagWriter(bag) as writer:
        for i, f in enumerate(frames):
            writer.write_frame(f, image_format="jpeg", with_depth=True)
        bad_stamp = frames[-1].stamp_ns + 200_000_000
        bad = writer.ts.types["sensor_msgs/msg/CompressedImage"](
            header=make_header(writer.ts, bad_stamp, "camera_optical_frame"), format="jpeg",
            data=np.frombuffer(b"\xff\xd8\xff\xe0 not a jpeg", dtype=np.uint8))
        writer.write("/camera/image_raw/compressed", bad, bad_stamp)
        writer.write_camera_info("/camera/camera_info", frames[0].K, frames[0].hw, bad_stamp, "camera_optical_frame")
        writer.write_pose("/camera/pose", frames[-1].world_T_cam, bad_stamp)
    out = tmp_path / "out"
    args = [str(bag), "--out", str(out), "--height", "64", "--width", "80", "--num-views", "3", "--min-consistent",
            "1", "--no-progress", "--memory", "off", "--threads", "1", "--no-result-bag"]
    assert reconstruct.main(args) == 0, caplog.text
    assert "skipped" in caplog.text and "cannot decode" in caplog.text
    summary = json.loads((out / "summary.json").read_text())
    assert summary["input"]["depth_range_origin"].startswith("estimated from the images")
    assert summary["num_views"] == len(frames)  # the corrupt frame is not among them
    for f, v in zip(frames, summary["views"]):
        lo, hi = v["depth_range"]
        p10, p90 = _gt_percentiles(f, [10, 90])
        assert lo < p10 and hi > p90 and hi / lo < 20.0
        depth = np.load(out / "depth" / f"{v['id']}.npy")
        assert np.isfinite(depth).mean() > 0.99 and np.nanmin(depth) >= 0.5 * lo and np.nanmax(depth) <= 2.0 * hi
