"""Tests of zipmvs_ros.data.inputs: INPUT kind detection and loading bags / MVSNet folders as Frames."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from zipmvs_ros.errors import BagError, InputError
from zipmvs_ros.core.frame import Frame
from zipmvs_ros.core.poses import rotmat_to_quat
from zipmvs_ros.data import bags
from zipmvs_ros.data.inputs import (
    BagTopics,
    InputKind,
    decode_image,
    detect_input_kind,
    load_input,
    subset,
)
from zipmvs_ros.data.mvsnet_format import write_mvsnet_scene

T0 = 1_700_000_000_000_000_000
DT = 200_000_000
H, W = 12, 16
K = np.array([[20.0, 0.0, 7.5], [0.0, 20.0, 5.5], [0.0, 0.0, 1.0]])


def _rot_z(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])


def _frames(n: int = 4) -> list[Frame]:
    rng = np.random.default_rng(3)
    out = []
    for i in range(n):
        T = np.eye(4)
        T[:3, :3] = _rot_z(5.0 * i)
        T[:3, 3] = [0.1 * i, -0.05 * i, 0.0]
        img = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
        depth = np.full((H, W), 2.0 + 0.1 * i, np.float32)
        depth[0, 0] = np.nan
        out.append(Frame(img, K, T, stamp_ns=T0 + i * DT, name=f"{i:08d}", depth_gt=depth))
    return out


@pytest.fixture
def frames() -> list[Frame]:
    return _frames()


@pytest.fixture
def bag_with_info(tmp_path: Path, frames: list[Frame]) -> Path:
    return bags.write_sequence(tmp_path / "seq", frames, {"depth_min": 1.5, "depth_max": 4.0})


@pytest.fixture
def bag_without_info(tmp_path: Path, frames: list[Frame]) -> Path:
    return bags.write_sequence(tmp_path / "robot", frames)


class TestDetect:
    def test_bag_dir_metadata_and_bare_mcap(self, bag_with_info: Path) -> None:
        assert detect_input_kind(bag_with_info) is InputKind.BAG
        assert detect_input_kind(bag_with_info / "metadata.yaml") is InputKind.BAG
        mcap = next(bag_with_info.glob("*.mcap"))
        assert detect_input_kind(mcap) is InputKind.MCAP

    def test_dir_with_only_one_mcap(self, tmp_path: Path, bag_with_info: Path) -> None:
        folder = tmp_path / "copied"
        folder.mkdir()
        (folder / "x.mcap").write_bytes(next(bag_with_info.glob("*.mcap")).read_bytes())
        assert detect_input_kind(folder) is InputKind.MCAP

    def test_mvsnet_folder(self, tmp_path: Path, frames: list[Frame]) -> None:
        root = write_mvsnet_scene(tmp_path / "scan", frames, (1.5, 4.0))
        assert detect_input_kind(root) is InputKind.MVSNET

    def test_mvsnet_folder_missing_pair(self, tmp_path: Path) -> None:
        (tmp_path / "images").mkdir()
        (tmp_path / "cams").mkdir()
        with pytest.raises(InputError, match="pair.txt"):
            detect_input_kind(tmp_path)

    @pytest.mark.parametrize("make", ["missing", "text_file", "empty_dir"])
    def test_unrecognised(self, tmp_path: Path, make: str) -> None:
        path = tmp_path / "thing"
        if make == "text_file":
            path.write_text("hello")
        elif make == "empty_dir":
            path.mkdir()
        with pytest.raises(InputError, match="rosbag2|mcap|MVSNet"):
            detect_input_kind(path)


class TestBag:
    def test_round_trip_with_sequence_info(self, bag_with_info: Path, frames: list[Frame]) -> None:
        scene = load_input(bag_with_info)
        assert scene.kind is InputKind.BAG
        assert scene.names == ["00000000", "00000001", "00000002", "00000003"]
        assert scene.depth_ranges == [(1.5, 4.0)] * 4
        assert "sequence info" in scene.depth_range_origin
        assert scene.pairs is None
        assert scene.world_frame == "world"
        for got, want in zip(scene.frames, frames):
            np.testing.assert_array_equal(got.image, want.image)
            np.testing.assert_allclose(got.K, want.K)
            np.testing.assert_allclose(got.world_T_cam, want.world_T_cam, atol=1e-9)
            assert got.stamp_ns == want.stamp_ns
            assert got.frame_id == "camera_optical_frame"
            np.testing.assert_array_equal(np.isnan(got.depth_gt), np.isnan(want.depth_gt))
        assert scene.has_depth_gt

    def test_bare_mcap_same_frames(self, bag_with_info: Path) -> None:
        a = load_input(bag_with_info)
        b = load_input(next(bag_with_info.glob("*.mcap")))
        assert b.kind is InputKind.MCAP
        assert b.depth_ranges == a.depth_ranges
        for fa, fb in zip(a.frames, b.frames):
            np.testing.assert_array_equal(fa.image, fb.image)

    def test_no_depth_range_is_a_clear_error(self, bag_without_info: Path) -> None:
        with pytest.raises(InputError, match="--depth-min and --depth-max"):
            load_input(bag_without_info)

    def test_depth_range_from_options_overrides(self, bag_without_info: Path, bag_with_info: Path) -> None:
        scene = load_input(bag_without_info, depth_min=0.5, depth_max=9.0)
        assert scene.depth_ranges == [(0.5, 9.0)] * 4 and scene.depth_range_origin == "options"
        assert load_input(bag_with_info, depth_min=0.5, depth_max=9.0).depth_ranges[0] == (0.5, 9.0)

    @pytest.mark.parametrize("lo, hi", [(1.0, None), (None, 2.0), (3.0, 2.0), (0.0, 2.0)])
    def test_bad_depth_range(self, bag_without_info: Path, lo: float | None, hi: float | None) -> None:
        with pytest.raises(InputError, match="depth"):
            load_input(bag_without_info, depth_min=lo, depth_max=hi)

    def test_custom_topics_and_missing_topic(self, tmp_path: Path, frames: list[Frame]) -> None:
        path = bags.write_sequence(tmp_path / "cam0", frames, {"depth_min": 1.0, "depth_max": 3.0}, prefix="/cam0")
        with pytest.raises(BagError, match="/camera/image_raw.*--image-topic.*/cam0/image_raw"):
            load_input(path)
        topics = BagTopics(image="/cam0/image_raw", camera_info="/cam0/camera_info", pose="/cam0/pose",
                           depth_gt="/cam0/depth_gt")
        scene = load_input(path, topics)
        assert len(scene.frames) == 4 and scene.has_depth_gt

    def test_wrong_topic_type(self, bag_with_info: Path) -> None:
        with pytest.raises(BagError, match="--pose-topic needs"):
            load_input(bag_with_info, BagTopics(pose="/camera/camera_info"))

    def test_stride_and_max_frames(self, bag_with_info: Path) -> None:
        scene = load_input(bag_with_info, stride=2)
        assert [f.stamp_ns for f in scene.frames] == [T0, T0 + 2 * DT]
        assert scene.names == ["00000000", "00000001"]
        assert len(load_input(bag_with_info, max_frames=3).frames) == 3

    def test_too_few_frames(self, bag_with_info: Path) -> None:
        with pytest.raises(InputError, match="need at least 2"):
            load_input(bag_with_info, stride=4)

    def test_corrupt_bag(self, tmp_path: Path, bag_with_info: Path) -> None:
        mcap = next(bag_with_info.glob("*.mcap"))
        broken = tmp_path / "broken.mcap"
        broken.write_bytes(mcap.read_bytes()[: mcap.stat().st_size // 2])
        with pytest.raises(BagError, match="truncated or corrupt"):
            load_input(broken)


def _write_robot_bag(path: Path, frames: list[Frame]) -> None:
    """Images bgr8 at odd 100 ms ticks, Odometry at even ticks, one CameraInfo at the start."""
    with bags.BagWriter(path) as bag:
        ts = bag.ts
        bag.write_camera_info("/cam/info", K, (H, W), T0, "cam_optical")
        for i, f in enumerate(frames):
            T = f.world_T_cam
            q = rotmat_to_quat(T[:3, :3])
            pose = ts.types["geometry_msgs/msg/Pose"](
                position=ts.types["geometry_msgs/msg/Point"](x=T[0, 3], y=T[1, 3], z=T[2, 3]),
                orientation=ts.types["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]))
            cov = ts.types["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36))
            zero = ts.types["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
            twist = ts.types["geometry_msgs/msg/TwistWithCovariance"](
                twist=ts.types["geometry_msgs/msg/Twist"](linear=zero, angular=zero), covariance=np.zeros(36))
            stamp = T0 + 2 * i * 100_000_000
            odom = ts.types["nav_msgs/msg/Odometry"](header=bags.make_header(ts, stamp, "map"),
                                                     child_frame_id="cam_optical", pose=cov, twist=twist)
            bag.write("/odom", odom, stamp)
            if i + 1 < len(frames):
                img = bags.make_image_msg(ts, f.image[:, :, ::-1].copy(), stamp + 100_000_000, "cam_optical")
                img.encoding = "bgr8"
                bag.write("/cam/image", img, stamp + 100_000_000)


class TestRobotBag:
    def test_interpolated_odometry_bgr_and_latched_info(self, tmp_path: Path, frames: list[Frame]) -> None:
        path = tmp_path / "robot"
        _write_robot_bag(path, frames)
        scene = load_input(path, BagTopics(image="/cam/image", camera_info="/cam/info", pose="/odom"),
                           depth_min=1.0, depth_max=5.0)
        assert len(scene.frames) == 3
        assert scene.world_frame == "map"
        assert not scene.has_depth_gt
        for i, f in enumerate(scene.frames):
            np.testing.assert_array_equal(f.image, frames[i].image)  # bgr8 -> RGB
            mid = 0.5 * (frames[i].world_T_cam[:3, 3] + frames[i + 1].world_T_cam[:3, 3])
            np.testing.assert_allclose(f.world_T_cam[:3, 3], mid, atol=1e-9)
            assert f.frame_id == "cam_optical"

    def test_pose_gap_too_large_skips_images(self, tmp_path: Path, frames: list[Frame]) -> None:
        path = tmp_path / "robot"
        _write_robot_bag(path, frames)
        with pytest.raises(InputError, match="0 usable frame"):
            load_input(path, BagTopics(image="/cam/image", camera_info="/cam/info", pose="/odom"),
                       depth_min=1.0, depth_max=5.0, pose_tolerance_ns=100_000_000)


class TestDecodeImage:
    def _msg(self, data: np.ndarray, encoding: str) -> object:
        ts = bags.jazzy_typestore()
        h, w = data.shape[:2]
        ch = 1 if data.ndim == 2 else data.shape[2]
        return ts.types["sensor_msgs/msg/Image"](
            header=bags.make_header(ts, 0, "c"), height=h, width=w, encoding=encoding, is_bigendian=0,
            step=w * ch, data=np.ascontiguousarray(data).reshape(-1))

    def test_encodings(self) -> None:
        rgb = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)
        rgba = np.concatenate([rgb, np.full((2, 3, 1), 7, np.uint8)], axis=2)
        bgra = np.concatenate([rgb[:, :, ::-1], np.full((2, 3, 1), 7, np.uint8)], axis=2)
        msgtype = "sensor_msgs/msg/Image"
        np.testing.assert_array_equal(decode_image(self._msg(rgba, "rgba8"), msgtype), rgb)
        np.testing.assert_array_equal(decode_image(self._msg(bgra, "bgra8"), msgtype), rgb)
        mono = decode_image(self._msg(rgb[:, :, 0], "mono8"), msgtype)
        np.testing.assert_array_equal(mono, np.repeat(rgb[:, :, :1], 3, axis=2))
        with pytest.raises(InputError, match="unsupported image encoding"):
            decode_image(self._msg(rgb[:, :, 0], "yuv422"), msgtype)

    def test_compressed(self) -> None:
        import cv2

        rgb = np.random.default_rng(0).integers(0, 256, (8, 10, 3), dtype=np.uint8)
        ok, png = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        assert ok
        ts = bags.jazzy_typestore()
        msg = ts.types["sensor_msgs/msg/CompressedImage"](header=bags.make_header(ts, 0, "c"), format="png",
                                                          data=png.reshape(-1))
        np.testing.assert_array_equal(decode_image(msg, "sensor_msgs/msg/CompressedImage"), rgb)


class TestMVSNet:
    def test_load_reindexes_pairs(self, tmp_path: Path, frames: list[Frame]) -> None:
        pairs = {0: [(2, 9.0), (1, 5.0)], 1: [(0, 3.0)], 2: [(3, 1.0), (0, 0.5)], 3: [(2, 2.0)]}
        root = write_mvsnet_scene(tmp_path / "scan", frames, [(1.0 + i, 5.0 + i) for i in range(4)], pairs=pairs)
        scene = load_input(root)
        assert scene.kind is InputKind.MVSNET
        assert scene.names == [f"{i:08d}" for i in range(4)]
        assert scene.pairs == [[(2, 9.0), (1, 5.0)], [(0, 3.0)], [(3, 1.0), (0, 0.5)], [(2, 2.0)]]
        np.testing.assert_allclose(scene.depth_ranges, [(1.0 + i, 5.0 + i) for i in range(4)], rtol=1e-6)
        np.testing.assert_allclose(scene.frames[2].world_T_cam, frames[2].world_T_cam, atol=1e-6)
        assert scene.has_depth_gt
        sub = subset(scene, [0, 2])
        assert sub.pairs == [[(1, 9.0)], [(0, 0.5)]]
        assert load_input(root, depth_min=0.5, depth_max=2.0).depth_ranges == [(0.5, 2.0)] * 4

    def test_missing_image_is_reported(self, tmp_path: Path, frames: list[Frame]) -> None:
        root = write_mvsnet_scene(tmp_path / "scan", frames, (1.0, 5.0))
        next((root / "images").glob("00000001.*")).unlink()
        with pytest.raises(InputError, match="no image for view 1"):
            load_input(root)
