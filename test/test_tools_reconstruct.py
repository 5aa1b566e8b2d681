"""Tests of zipmvs-reconstruct and zipmvs-demo with the shipped weights on a tiny synthetic scene.

The scene (4 frames, 64x80, ground family) is rendered once per module and written both as an
MVSNet folder and as a rosbag2 bag; the network runs at 64x80 with 3 views, which keeps every
reconstruction well under a second after the first.
"""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from plyfile import PlyData

from zipmvs_ros.core.frame import Frame
from zipmvs_ros.data.bags import write_sequence
from zipmvs_ros.data.mvsnet_format import write_mvsnet_scene
from zipmvs_ros.tools import demo, reconstruct

REPO = Path(__file__).resolve().parents[1]
HW = (64, 80)
# The CPU memory profiler costs seconds per view at this size; one thread avoids OpenMP spin-waits
# on a busy machine (OMP_WAIT_POLICY cannot be changed once pytest has loaded torch).
FAST = ["--height", "64", "--width", "80", "--num-views", "3", "--min-consistent", "1", "--conf-threshold", "0.0", "--no-progress",
        "--memory", "off", "--threads", "1"]


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> dict:
    from zipmvs_ros.data.synthetic import render_sequence

    frames, d_min, d_max = render_sequence(seed=2, family="ground", n_frames=4, hw=HW, motion="forward")
    root = tmp_path_factory.mktemp("scene")
    for i, f in enumerate(frames):
        f.stamp_ns = 1_700_000_000_000_000_000 + i * 200_000_000
    mvs = write_mvsnet_scene(root / "mvs", frames, (d_min, d_max))
    bag = write_sequence(root / "bag", frames, {"depth_min": d_min, "depth_max": d_max})
    plain = write_sequence(root / "plain", frames)  # like a real robot's bag: no /zipmvs/info
    return {"frames": frames, "mvs": mvs, "bag": bag, "plain": plain, "range": (d_min, d_max)}


def _check_common(out: Path, frames: list[Frame], d_range: tuple[float, float], memory: bool = False) -> dict:
    summary = json.loads((out / "summary.json").read_text())
    names = [f.name for f in frames]
    assert [v["id"] for v in summary["views"]] == names
    assert summary["num_views"] == 4 and summary["settings"]["num_views"] == 3
    rel_errors = []
    for f, v in zip(frames, summary["views"]):
        depth = np.load(out / "depth" / f"{f.name}.npy")
        conf = np.load(out / "confidence" / f"{f.name}.npy")
        assert depth.shape == HW and depth.dtype == np.float32 and conf.shape == HW
        assert np.isfinite(conf).all() and conf.min() >= 0.0 and conf.max() <= 1.0
        finite = np.isfinite(depth)
        assert finite.mean() > 0.99  # NaN only where the network has no estimate
        assert np.nanmin(depth) > 0.5 * d_range[0] and np.nanmax(depth) < 2.0 * d_range[1]
        gt = f.depth_gt
        ok = finite & np.isfinite(gt)
        rel_errors.append(np.median(np.abs(depth[ok] - gt[ok]) / gt[ok]))
        mask = cv2.imread(str(out / "mask" / f"{f.name}.png"), cv2.IMREAD_UNCHANGED)
        assert mask.shape == HW and set(np.unique(mask)) <= {0, 255}
        assert int((mask > 0).sum()) == v["kept_points"]
        assert cv2.imread(str(out / "preview" / f"{f.name}.png")) is not None
        assert v["inference_hw"] == list(HW) and v["runtime_s"] > 0 and len(v["sources"]) == 2
        if memory:
            assert v["peak_mb"] > 0 and v["peak_measured"] == (f is frames[0])  # CPU: first view measured
        else:
            assert v["peak_mb"] is None
    # A plumbing check, not an accuracy figure: at 64x80 (level 3 is 8x10) this scene is hard for
    # every checkpoint. Measured 0.44-0.45 with the session-5 weights (session 4: 0.48; session 3:
    # 0.42; interim: 0.34);
    # the best constant depth scores 0.55 here, and any working pipeline must beat it.
    assert float(np.median(rel_errors)) < 0.53
    ply = PlyData.read(str(out / "fused.ply"))
    assert ply["vertex"].count == summary["total_points"] == sum(v["kept_points"] for v in summary["views"])
    assert summary["total_points"] > 0
    assert {p.name for p in ply["vertex"].properties} >= {"x", "y", "z", "red", "green", "blue"}
    assert summary["weights"]["shipped"] is True and summary["mean_runtime_s"] > 0
    assert not list(out.glob(".zipmvs-partial-*")) and not list(out.glob(".result-bag-*"))
    return summary


def test_mvsnet_folder(scene: dict, tmp_path: Path) -> None:
    out = tmp_path / "out"
    assert reconstruct.main([str(scene["mvs"]), "--out", str(out), *FAST, "--memory", "auto"]) == 0
    summary = _check_common(out, scene["frames"], scene["range"], memory=True)
    assert summary["max_peak_mb"] > 0
    assert summary["input"]["kind"] == "mvsnet" and not (out / "result.mcap").exists()
    assert summary["views"][0]["depth_range"] == pytest.approx(list(scene["range"]), rel=1e-5)


def test_bag_input_and_result_mcap(scene: dict, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out"
    assert reconstruct.main([str(scene["bag"]), "--out", str(out), "--views", "0,1,2,3", *FAST]) == 0
    assert "4 views" in capsys.readouterr().out
    summary = _check_common(out, scene["frames"], scene["range"])
    assert summary["input"]["kind"] == "rosbag2" and "result.mcap" in summary["outputs"]
    types: dict[str, str] = {}
    counts: dict[str, int] = {}
    depth_msgs, map_points = {}, None
    with open(out / "result.mcap", "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        for schema, channel, _, msg in reader.iter_decoded_messages():
            types[channel.topic] = schema.name
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if channel.topic == "/zipmvs/depth":
                depth_msgs[msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec] = msg
            if channel.topic == "/zipmvs/map_points":
                map_points = msg
    assert types == {
        "/camera/image_raw": "sensor_msgs/msg/Image", "/camera/camera_info": "sensor_msgs/msg/CameraInfo",
        "/camera/pose": "geometry_msgs/msg/PoseStamped", "/tf": "tf2_msgs/msg/TFMessage",
        "/zipmvs/depth": "sensor_msgs/msg/Image", "/zipmvs/depth/camera_info": "sensor_msgs/msg/CameraInfo",
        "/zipmvs/confidence": "sensor_msgs/msg/Image", "/zipmvs/points": "sensor_msgs/msg/PointCloud2",
        "/zipmvs/map_points": "sensor_msgs/msg/PointCloud2",
    }
    assert counts["/camera/image_raw"] == 4 and counts["/zipmvs/depth"] == 4 and counts["/zipmvs/map_points"] == 1
    frame = scene["frames"][1]
    msg = depth_msgs[frame.stamp_ns]
    assert msg.encoding == "32FC1" and (msg.height, msg.width) == HW and msg.header.frame_id == frame.frame_id
    got = np.frombuffer(bytes(msg.data), dtype="<f4").reshape(HW)
    np.testing.assert_array_equal(got, np.load(out / "depth" / f"{frame.name}.npy"))
    assert map_points.width == summary["total_points"] and map_points.header.frame_id == "world"


def test_bag_without_depth_range(scene: dict, tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    out = tmp_path / "out"
    assert reconstruct.main([str(scene["plain"]), "--out", str(out), *FAST]) == 1
    # 64x80 images hold too few features to triangulate a range: refused with the options to pass.
    assert "cannot estimate the depth range" in caplog.text and "--depth-min and --depth-max" in caplog.text
    assert not out.exists()
    lo, hi = scene["range"]
    args = [str(scene["plain"]), "--out", str(out), "--depth-min", str(lo), "--depth-max", str(hi), *FAST]
    assert reconstruct.main(args) == 0
    assert json.loads((out / "summary.json").read_text())["input"]["depth_range_origin"] == "options"


@pytest.mark.parametrize("case, message", [
    ("missing", "does not exist"),
    ("corrupt", "truncated or corrupt"),
    ("height_only", "--height and --width together"),
    ("bad_views", "unknown view id"),
    ("one_view", "num_views must be"),
    ("bad_weights", "cannot be read"),
])
def test_bad_inputs_rejected(scene: dict, tmp_path: Path, caplog: pytest.LogCaptureFixture, case: str,
                             message: str) -> None:
    out = tmp_path / "out"
    src = str(scene["mvs"])
    extra: list[str] = []
    if case == "missing":
        src = str(tmp_path / "nope")
    elif case == "corrupt":
        mcap = next(Path(scene["bag"]).glob("*.mcap"))
        broken = tmp_path / "broken.mcap"
        broken.write_bytes(mcap.read_bytes()[:5000])
        src = str(broken)
    elif case == "height_only":
        extra = ["--height", "64"]
    elif case == "bad_views":
        extra = ["--views", "00000000,00000042"]
    elif case == "one_view":
        extra = ["--num-views", "1"]
    elif case == "bad_weights":
        bad = tmp_path / "bad.pt"
        bad.write_bytes(b"not a checkpoint")
        extra = ["--weights", str(bad)]
    args = [src, "--out", str(out), "--no-progress", *extra]
    assert reconstruct.main(args) == 1
    assert message in caplog.text
    assert not out.exists()


def test_threads_apply_to_the_call_only(scene: dict, tmp_path: Path) -> None:
    import torch

    before = torch.get_num_threads()
    assert reconstruct.main([str(scene["mvs"]), "--out", str(tmp_path / "o"), *FAST, "--views", "0"]) == 0
    assert json.loads((tmp_path / "o" / "summary.json").read_text())["torch_threads"] == 1
    assert torch.get_num_threads() == before


def test_empty_cloud_says_why(scene: dict, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Two views cannot give a pixel 3 consistent neighbours: the summary line says so."""
    out = tmp_path / "two"
    assert reconstruct.main([str(scene["mvs"]), "--out", str(out), *FAST, "--views", "0,1",
                             "--min-consistent", "3"]) == 0
    line = capsys.readouterr().out
    assert "0 points (every view has fewer reconstructed neighbours (1 at most" in line
    assert "--min-consistent=3" in line
    assert "min-consistent" in json.loads((out / "summary.json").read_text())["empty_reason"]


def test_existing_result_is_kept_without_overwrite(scene: dict, tmp_path: Path,
                                                   caplog: pytest.LogCaptureFixture) -> None:
    out = tmp_path / "out"
    out.mkdir()
    (out / "summary.json").write_text('{"old": true}')
    assert reconstruct.main([str(scene["mvs"]), "--out", str(out), *FAST]) == 1
    assert "--overwrite" in caplog.text
    assert json.loads((out / "summary.json").read_text()) == {"old": True}


def test_several_inputs_one_folder_each_and_a_bad_one_skipped(scene: dict, tmp_path: Path,
                                                              caplog: pytest.LogCaptureFixture) -> None:
    out = tmp_path / "out"
    missing = tmp_path / "missing"
    assert reconstruct.main([str(scene["mvs"]), str(missing), str(scene["bag"]), "--out", str(out), *FAST]) == 1
    assert f"input {missing} does not exist" in caplog.text and "1 of 3 inputs failed" in caplog.text
    for name in ("mvs", "bag"):
        _check_common(out / name, scene["frames"], scene["range"])
    assert not (out / "missing").exists()


def test_console_entry_usage_and_error(tmp_path: Path) -> None:
    cmd = [sys.executable, "-m", "zipmvs_ros.tools.reconstruct"]
    usage = subprocess.run([*cmd, "x", "--out", str(tmp_path / "o"), "--num-views", "two"], capture_output=True,
                           text=True, timeout=60, cwd=REPO)
    assert usage.returncode == 2 and "--num-views" in usage.stderr
    missing = subprocess.run([*cmd, str(tmp_path / "none"), "--out", str(tmp_path / "o")], capture_output=True,
                             text=True, timeout=60, cwd=REPO)
    assert missing.returncode == 1 and "does not exist" in missing.stderr
    assert not (tmp_path / "o").exists()


def test_demo_on_small_bag(scene: dict, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "demo"
    args = ["--bag", str(scene["bag"]), "--out", str(out), "--height", "64", "--width", "80", "--num-views", "3",
            "--min-intensity", "0", "--conf-threshold", "0.0", "--min-consistent", "1", "--no-progress", "--threads", "1"]
    (out / "depth").mkdir(parents=True)  # an earlier demo result is replaced
    (out / "depth" / "00000099.npy").write_bytes(b"stale")
    (out / "summary.json").write_text("{}")
    assert demo.main(args) == 0
    assert not (out / "depth" / "00000099.npy").exists()
    text = capsys.readouterr().out
    assert f"demo results in {out}" in text and "4 views" in text and "s per depth map at 64x80" in text
    assert (out / "summary.json").exists() and (out / "result.mcap").exists() and (out / "cloud.png").exists()
    assert "vs GT: accuracy" in text and json.loads((out / "evaluation.json").read_text())["n_pred"] > 0


def test_demo_default_bag_is_the_shipped_one() -> None:
    assert demo.default_bag() == REPO / "bags" / "space_flyaround"
    assert (demo.default_bag() / "metadata.yaml").exists()
