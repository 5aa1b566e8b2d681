"""Tests of zipmvs_ros.data.bags (rosbag2 MCAP writing/reading) and the zipmvs-make-bag tool."""
from __future__ import annotations

import json
import sys
import types
from pathlib import Path

import numpy as np
import pytest
from rosbags.interfaces import QosDurability, QosReliability

from zipmvs_ros.errors import BagError, InputError
from zipmvs_ros.core.frame import Frame
from zipmvs_ros.data import bags

H, W = 12, 16
T0 = 1_700_000_000_000_000_000
DT = 200_000_000  # 5 Hz


def rot_z(deg: float) -> np.ndarray:
    a = np.deg2rad(deg)
    return np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])


def plane_frames(n: int = 3) -> list[Frame]:
    """Cameras sliding along x in front of the plane z = 2 (world), checkerboard texture.

    Depth is exactly 2 for a camera looking along +z; the top-left pixel is marked invalid (0).
    """
    K = np.array([[20.0, 0.0, (W - 1) / 2], [0.0, 20.0, (H - 1) / 2], [0.0, 0.0, 1.0]])
    frames = []
    for i in range(n):
        T = np.eye(4)
        T[:3, :3] = rot_z(10.0 * i)  # rotation about the optical axis keeps depth = 2
        T[:3, 3] = [0.1 * i, -0.05 * i, 0.0]
        v, u = np.mgrid[0:H, 0:W]
        img = np.stack([((u // 2 + v // 2) % 2) * 200, u * 10, np.full_like(u, 17 * i)], -1).astype(np.uint8)
        depth = np.full((H, W), 2.0, np.float32)
        depth[0, 0] = 0.0
        frames.append(Frame(img, K, T, stamp_ns=T0 + i * DT, name=f"{i:08d}", depth_gt=depth))
    return frames


@pytest.fixture
def bag_dir(tmp_path: Path) -> Path:
    out = tmp_path / "seq"
    frames = plane_frames()
    bags.write_sequence(out, frames, {"depth_min": 1.5, "depth_max": 2.5, "family": "plane"})
    return out


def test_round_trip_rosbags(bag_dir: Path) -> None:
    frames = plane_frames()
    info = bags.read_bag_info(bag_dir)
    assert {t: m.msgtype for t, m in info.topics.items()} == {
        "/camera/image_raw": "sensor_msgs/msg/Image",
        "/camera/camera_info": "sensor_msgs/msg/CameraInfo",
        "/camera/pose": "geometry_msgs/msg/PoseStamped",
        "/camera/depth_gt": "sensor_msgs/msg/Image",
        bags.INFO_TOPIC: "std_msgs/msg/String",
    }
    assert info.topics["/camera/image_raw"].message_count == 3
    assert info.start_ns == T0 and info.end_ns == T0 + 2 * DT and info.message_count == 13

    msgs = list(bags.iter_bag_messages(bag_dir))
    assert [m.stamp_ns for m in msgs] == sorted(m.stamp_ns for m in msgs)
    images = [m for m in msgs if m.topic == "/camera/image_raw"]
    for frame, m in zip(frames, images):
        assert m.msg.encoding == "rgb8" and m.msg.step == 3 * W and m.msg.header.frame_id == "camera_optical_frame"
        assert bags.stamp_to_ns(m.msg.header.stamp) == m.stamp_ns == frame.stamp_ns
        np.testing.assert_array_equal(bags.image_from_msg(m.msg), frame.image)
    depth = [m for m in msgs if m.topic == "/camera/depth_gt"][1].msg
    assert depth.encoding == "32FC1" and depth.step == 4 * W
    d = bags.image_from_msg(depth)
    assert np.isnan(d[0, 0]) and np.all(d.reshape(-1)[1:] == 2.0)  # 0 -> NaN (REP 118)
    cam = [m for m in msgs if m.topic == "/camera/camera_info"][2].msg
    np.testing.assert_array_equal(bags.intrinsics_from_msg(cam), frames[2].K)
    assert (cam.height, cam.width, cam.distortion_model) == (H, W, "plumb_bob")
    np.testing.assert_array_equal(np.asarray(cam.p).reshape(3, 4)[:, :3], frames[2].K)
    pose = [m for m in msgs if m.topic == "/camera/pose"][2].msg
    assert pose.header.frame_id == "world"
    np.testing.assert_allclose(bags.pose_from_msg(pose), frames[2].world_T_cam, atol=1e-12)
    # 20 deg about z: quaternion (0, 0, sin 10deg, cos 10deg)
    q = pose.pose.orientation
    np.testing.assert_allclose([q.x, q.y, q.z, q.w], [0, 0, np.sin(np.deg2rad(10)), np.cos(np.deg2rad(10))], atol=1e-12)


def test_raw_bytes_match_rclpy_deserialisation(bag_dir: Path) -> None:
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import CameraInfo, Image

    rec = next(bags.iter_bag(bag_dir, ["/camera/image_raw"]))
    assert isinstance(rec.data, bytes) and rec.msgtype == "sensor_msgs/msg/Image"
    img = deserialize_message(rec.data, Image)
    assert (img.height, img.width, img.encoding) == (H, W, "rgb8")
    np.testing.assert_array_equal(bags.image_from_msg(img), plane_frames()[0].image)
    cam = deserialize_message(next(bags.iter_bag(bag_dir, ["/camera/camera_info"])).data, CameraInfo)
    assert cam.k[0] == 20.0 and cam.header.stamp.sec == T0 // 10**9


def test_round_trip_mcap_ros2_reader(bag_dir: Path) -> None:
    from mcap_ros2.reader import read_ros2_messages

    mcap_file = next(bag_dir.glob("*.mcap"))
    got = list(read_ros2_messages(str(mcap_file)))
    assert len(got) == 13
    schema = {m.channel.topic: m.schema.name for m in got}
    assert schema["/camera/image_raw"] == "sensor_msgs/msg/Image"
    assert schema["/camera/pose"] == "geometry_msgs/msg/PoseStamped"
    img = next(m for m in got if m.channel.topic == "/camera/image_raw" and m.log_time_ns == T0 + DT)
    assert img.ros_msg.header.stamp.sec * 10**9 + img.ros_msg.header.stamp.nanosec == T0 + DT
    np.testing.assert_array_equal(
        np.frombuffer(bytes(img.ros_msg.data), np.uint8).reshape(H, W, 3), plane_frames()[1].image)
    pose = next(m for m in got if m.channel.topic == "/camera/pose").ros_msg
    assert pose.pose.orientation.w == pytest.approx(1.0)
    info = next(m for m in got if m.channel.topic == bags.INFO_TOPIC).ros_msg
    assert json.loads(info.data)["depth_max"] == 2.5


def test_offered_qos_in_metadata(bag_dir: Path) -> None:
    text = (bag_dir / "metadata.yaml").read_text()
    assert "storage_identifier: mcap" in text and "version: 9" in text
    topics = bags.read_bag_info(bag_dir).topics
    (latched,) = topics[bags.INFO_TOPIC].qos
    assert latched.durability == QosDurability.TRANSIENT_LOCAL and latched.depth == 1
    (data,) = topics["/camera/image_raw"].qos
    assert data.durability == QosDurability.VOLATILE and data.reliability == QosReliability.RELIABLE
    assert data.depth == 10


def test_sequence_info_dir_and_bare_mcap(bag_dir: Path) -> None:
    custom = bags.read_bag_info(bag_dir).custom_data
    assert float(custom["zipmvs.depth_min"]) == 1.5 and float(custom["zipmvs.depth_max"]) == 2.5
    assert bags.read_sequence_info(bag_dir)["family"] == "plane"
    mcap_file = next(bag_dir.glob("*.mcap"))
    assert bags.read_bag_info(mcap_file).custom_data == {}  # bare file: only the topic has it
    assert bags.read_sequence_info(mcap_file) == {"depth_min": 1.5, "depth_max": 2.5, "family": "plane"}


def test_open_bare_mcap_and_dir_without_metadata(bag_dir: Path, tmp_path: Path) -> None:
    mcap_file = next(bag_dir.glob("*.mcap"))
    assert len(list(bags.iter_bag(mcap_file))) == 13
    assert len(list(bags.iter_bag(bag_dir / "metadata.yaml"))) == 13
    lone = tmp_path / "lone"
    lone.mkdir()
    (lone / "x.mcap").write_bytes(mcap_file.read_bytes())
    assert [r.topic for r in bags.iter_bag(lone, ["/camera/pose"])] == ["/camera/pose"] * 3


def test_read_frames_round_trip(bag_dir: Path) -> None:
    frames = bags.read_frames(bag_dir)
    ref = plane_frames()
    assert [f.stamp_ns for f in frames] == [f.stamp_ns for f in ref]
    for a, b in zip(frames, ref):
        np.testing.assert_array_equal(a.image, b.image)
        np.testing.assert_array_equal(a.K, b.K)
        np.testing.assert_allclose(a.world_T_cam, b.world_T_cam, atol=1e-12)
        assert a.depth_gt is not None and np.isnan(a.depth_gt[0, 0]) and a.depth_gt[1, 1] == 2.0


def test_point_cloud_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    xyz = rng.normal(size=(7, 3)).astype(np.float32)
    rgb = rng.integers(0, 256, (7, 3), dtype=np.uint8)
    rgb[0] = [255, 0, 1]
    with bags.BagWriter(tmp_path / "pc") as bag:
        bag.write_point_cloud("/cloud", xyz, rgb, T0, "world")
    (m,) = list(bags.iter_bag_messages(tmp_path / "pc"))
    assert m.msgtype == "sensor_msgs/msg/PointCloud2"
    assert [(f.name, f.offset, f.datatype) for f in m.msg.fields] == [
        ("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("rgb", 12, 7)]
    assert (m.msg.point_step, m.msg.row_step, m.msg.height, m.msg.width) == (16, 112, 1, 7)
    assert m.msg.is_dense
    out_xyz, out_rgb = bags.point_cloud_from_msg(m.msg)
    np.testing.assert_array_equal(out_xyz, xyz)
    np.testing.assert_array_equal(out_rgb, rgb)
    # packed rgb bits are 0x00RRGGBB
    assert np.frombuffer(bytes(m.msg.data[12:16]), "<u4")[0] == 0xFF0001


def test_missing_bag_error(tmp_path: Path) -> None:
    with pytest.raises(BagError, match="bag not found"):
        bags.read_bag_info(tmp_path / "nope")
    (tmp_path / "empty_dir").mkdir()
    with pytest.raises(BagError, match="no metadata.yaml"):
        list(bags.iter_bag(tmp_path / "empty_dir"))
    (tmp_path / "notes.txt").write_text("hello")
    with pytest.raises(BagError, match="not a bag"):
        bags.read_bag_info(tmp_path / "notes.txt")


def test_garbage_mcap_error(tmp_path: Path) -> None:
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(np.random.default_rng(1).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    with pytest.raises(BagError, match="truncated or corrupt"):
        list(bags.iter_bag(junk))
    (tmp_path / "empty.mcap").write_bytes(b"")
    with pytest.raises(BagError, match="empty"):
        bags.read_bag_info(tmp_path / "empty.mcap")


@pytest.mark.parametrize("keep", [0.5, 0.98])
def test_truncated_mcap_error(bag_dir: Path, keep: float) -> None:
    mcap_file = next(bag_dir.glob("*.mcap"))
    data = mcap_file.read_bytes()
    mcap_file.write_bytes(data[: int(len(data) * keep)])
    with pytest.raises(BagError, match="truncated or corrupt"):
        list(bags.iter_bag(bag_dir))
    with pytest.raises(BagError, match="truncated or corrupt"):
        list(bags.iter_bag(mcap_file))


def test_corrupt_metadata_error(bag_dir: Path) -> None:
    (bag_dir / "metadata.yaml").write_text("rosbag2_bagfile_information: [1, 2\n")
    with pytest.raises(BagError, match="cannot read bag"):
        bags.read_bag_info(bag_dir)


def test_unknown_topic_error(bag_dir: Path) -> None:
    with pytest.raises(BagError, match=r"no topic\(s\) \['/nope'\]"):
        list(bags.iter_bag(bag_dir, ["/nope"]))


def test_writer_refuses_existing_and_cleans_up(bag_dir: Path, tmp_path: Path) -> None:
    with pytest.raises(BagError, match="exists already"):
        bags.BagWriter(bag_dir)
    other = tmp_path / "mine"
    other.mkdir()
    (other / "keep.txt").write_text("x")
    with pytest.raises(BagError, match="not a rosbag2 directory"):
        bags.BagWriter(other, overwrite=True)
    assert (other / "keep.txt").exists()
    bags.write_sequence(bag_dir, plane_frames(2), overwrite=True)
    assert bags.read_bag_info(bag_dir).topics["/camera/pose"].message_count == 2
    partial = tmp_path / "partial"
    with pytest.raises(RuntimeError):
        with bags.BagWriter(partial) as bag:
            bag.write_pose("/p", np.eye(4), T0)
            raise RuntimeError("interrupted")
    assert not partial.exists()


def test_input_errors(tmp_path: Path) -> None:
    ts = bags.jazzy_typestore()
    with pytest.raises(InputError, match="uint8"):
        bags.make_image_msg(ts, np.zeros((4, 4, 3), np.float32), 0, "f")
    with pytest.raises(InputError, match="non-negative"):
        bags.make_header(ts, -5, "f")
    with pytest.raises(InputError, match="rgb shape"):
        bags.make_point_cloud_msg(ts, np.zeros((3, 3)), np.zeros((2, 3), np.uint8), 0, "f")
    with pytest.raises(InputError, match="strictly increasing"):
        frames = plane_frames(2)
        frames[1].stamp_ns = frames[0].stamp_ns
        bags.write_sequence(tmp_path / "x", frames)
    with bags.BagWriter(tmp_path / "y") as bag:
        bag.write_pose("/p", np.eye(4), T0)
        with pytest.raises(InputError, match="already registered"):
            bag.add_topic("/p", "std_msgs/msg/String")
        with pytest.raises(InputError, match="unknown message type"):
            bag.add_topic("/q", "nope_msgs/msg/Nope")


def _fake_render_sequence(seed: int, family: str, n_frames: int, hw: tuple[int, int],
                          motion: str = "orbit") -> tuple[list[Frame], float, float]:
    frames = plane_frames(n_frames)
    for f in frames:
        f.stamp_ns = 0  # make_bag must stamp frames itself from --hz
    return frames, 1.5, 2.5


def test_make_bag_tool(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    from zipmvs_ros.tools import make_bag

    fake = types.ModuleType("zipmvs_ros.data.synthetic")
    fake.render_sequence = _fake_render_sequence  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "zipmvs_ros.data.synthetic", fake)
    out = tmp_path / "made"
    rc = make_bag.main([str(out), "--family", "ground", "--frames", "3", "--hz", "4", "--size", "12x16",
                        "--seed", "7", "--start-sec", "100"])
    assert rc == 0 and "wrote" in capsys.readouterr().out
    info = bags.read_bag_info(out)
    assert sorted(info.topics) == sorted(["/camera/image_raw", "/camera/camera_info", "/camera/pose",
                                          "/camera/depth_gt", bags.INFO_TOPIC])
    stamps = [r.stamp_ns for r in bags.iter_bag(out, ["/camera/image_raw"])]
    assert stamps == [100_000_000_000, 100_250_000_000, 100_500_000_000]
    seq = bags.read_sequence_info(out)
    assert seq["depth_min"] == 1.5 and seq["depth_max"] == 2.5
    assert seq["motion"] == "forward" and seq["seed"] == 7 and seq["size"] == [12, 16]
    assert make_bag.main([str(out), "--frames", "3", "--size", "12x16"]) == 1  # exists, no --overwrite
    assert "exists already" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        make_bag.main([str(out), "--size", "12by16"])


def test_compressed_bag_round_trip(tmp_path: Path) -> None:
    from mcap_ros2.reader import read_ros2_messages

    frames = plane_frames()
    out = bags.write_sequence(tmp_path / "z", frames, {"depth_min": 1.0, "depth_max": 3.0}, compress=True)
    mcap_file = next(out.glob("*.mcap"))
    assert b"zstd" in mcap_file.read_bytes()  # chunk records name their compression
    got = bags.read_frames(out)
    for a, b in zip(got, frames):
        np.testing.assert_array_equal(a.image, b.image)
    decoded = [m for m in read_ros2_messages(str(mcap_file)) if m.channel.topic == "/camera/image_raw"]
    assert [m.log_time_ns for m in decoded] == [f.stamp_ns for f in frames]


def test_metadata_version_8(tmp_path: Path) -> None:
    with bags.BagWriter(tmp_path / "v8", version=8) as bag:
        bag.write_pose("/p", np.eye(4), T0)
        bag.write(bags.INFO_TOPIC, bags.make_string_msg(bag.ts, "{}"), T0, latched=True)
    assert "version: 8" in (tmp_path / "v8" / "metadata.yaml").read_text()
    topics = bags.read_bag_info(tmp_path / "v8").topics
    assert topics[bags.INFO_TOPIC].qos[0].durability == QosDurability.TRANSIENT_LOCAL
    assert [r.topic for r in bags.iter_bag(tmp_path / "v8")] == ["/p", bags.INFO_TOPIC]
    with pytest.raises(BagError, match="version 8 or 9"):
        bags.BagWriter(tmp_path / "v7", version=7)


def test_compressed_image_pose_types_and_extrinsic(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """--compressed png: CompressedImage on image_raw/compressed (lossless round trip); Odometry and
    PoseWithCovarianceStamped poses carry world_T_body = world_T_cam @ inv(body_T_cam)."""
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import CompressedImage

    from zipmvs_ros.core.poses import extrinsic_from_params
    from zipmvs_ros.tools import make_bag

    fake = types.ModuleType("zipmvs_ros.data.synthetic")
    fake.render_sequence = _fake_render_sequence  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "zipmvs_ros.data.synthetic", fake)
    extr = [0.1, 0.0, 0.25, -0.5, 0.5, -0.5, 0.5]
    out = tmp_path / "odom"
    assert make_bag.main([str(out), "--frames", "3", "--size", "12x16", "--compressed", "png", "--pose-type",
                          "Odometry", "--body-T-camera", *map(str, extr)]) == 0
    topics = {t: m.msgtype for t, m in bags.read_bag_info(out).topics.items()}
    assert topics["/camera/image_raw/compressed"] == "sensor_msgs/msg/CompressedImage"
    assert topics["/camera/pose"] == "nav_msgs/msg/Odometry" and "/camera/image_raw" not in topics
    raw = next(bags.iter_bag(out, ["/camera/image_raw/compressed"]))
    msg = deserialize_message(raw.data, CompressedImage)  # rclpy reads what rosbags wrote
    assert "png" in msg.format and bytes(msg.data[:4]) == b"\x89PNG"
    frames, _, _ = _fake_render_sequence(seed=0, family="space", n_frames=3, hw=(12, 16), motion="orbit")
    got = bags.read_frames(out)
    body_T_cam = extrinsic_from_params(extr[:3], extr[3:])
    for a, b in zip(got, frames):
        np.testing.assert_array_equal(a.image, b.image)  # png is lossless
        np.testing.assert_allclose(a.world_T_cam @ body_T_cam, b.world_T_cam, atol=1e-9)
    assert bags.read_sequence_info(out)["pose_type"] == "Odometry"
    # PoseWithCovarianceStamped + jpeg (lossy: close, not equal).
    out2 = bags.write_sequence(tmp_path / "cov", plane_frames(), image_format="jpeg",
                               pose_type="PoseWithCovarianceStamped")
    assert bags.read_bag_info(out2).topics["/camera/pose"].msgtype == "geometry_msgs/msg/PoseWithCovarianceStamped"
    for a, b in zip(bags.read_frames(out2), plane_frames()):
        np.testing.assert_allclose(a.world_T_cam, b.world_T_cam, atol=1e-9)
        assert np.corrcoef(a.image.astype(float).ravel(), b.image.astype(float).ravel())[0, 1] > 0.8  # 2-px checkers: jpeg blurs
    with pytest.raises(InputError, match="image_format"):
        bags.write_sequence(tmp_path / "bad", plane_frames(), image_format="gif")
