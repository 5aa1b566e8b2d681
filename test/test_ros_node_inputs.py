"""zipmvs_node as a process on a robot-like bag: CompressedImage (jpeg, one corrupt), nav_msgs/Odometry
poses of the body and a non-identity body_T_camera; the node sets OMP_WAIT_POLICY for itself.

The bag is written from bags/space_flyaround's frames: images as jpeg on image_raw/compressed,
poses as Odometry of ``world_T_body = world_T_cam @ inv(body_T_cam)`` for a camera looking along
body +x and mounted 0.1 m ahead, 0.25 m up. With the same extrinsic as node parameters the points
must come out where the bag's GT camera sees them: each point's z in the GT optical frame equals
the depth of its pixel. One JPEG in the middle is garbage and one PNG (valid, black, 1.3 MB) declares
10000 x 10000 pixels: both are dropped with a warning and counted, the PNG before it is decoded.
"""
from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest
import rclpy

from zipmvs_ros.core.camera import invert_pose
from zipmvs_ros.core.poses import extrinsic_from_params
from zipmvs_ros.data.bags import BagWriter, make_header, read_frames
from zipmvs_ros.ros.conversions import stamp_to_ns
from zipmvs_ros.ros.images import image_to_depth
from zipmvs_ros.ros.pointcloud import pointcloud2_to_xyz_rgb
from ros_helpers import OutputProbe, replay, start_node, stop_node
from test_core_image_codec import black_png

REPO = Path(__file__).resolve().parents[1]
EXTRINSIC = ([0.1, 0.0, 0.25], [-0.5, 0.5, -0.5, 0.5])
INFER_HW = (128, 160)
N_FRAMES = 16
START_TIMEOUT_S = 120.0


@pytest.fixture(scope="module")
def robot_bag(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list]:
    frames = read_frames(REPO / "bags" / "space_flyaround")[:N_FRAMES]
    body_T_cam = extrinsic_from_params(*EXTRINSIC)
    bag = tmp_path_factory.mktemp("robot") / "bag"
    with BagWriter(bag) as writer:
        for i, f in enumerate(frames):
            writer.write_frame(f, image_format="jpeg", pose_type="Odometry", body_T_cam=body_T_cam)
            if i == N_FRAMES // 2:  # a corrupt JPEG between two good frames, with its pose and CameraInfo
                stamp = f.stamp_ns + 100_000_000
                bad = writer.ts.types["sensor_msgs/msg/CompressedImage"](
                    header=make_header(writer.ts, stamp, f.frame_id), format="jpeg",
                    data=np.frombuffer(b"\xff\xd8\xff\xe0 truncated", dtype=np.uint8))
                writer.write("/camera/image_raw/compressed", bad, stamp)
                writer.write_camera_info("/camera/camera_info", f.K, f.hw, stamp, f.frame_id)
                huge = writer.ts.types["sensor_msgs/msg/CompressedImage"](
                    header=make_header(writer.ts, stamp + 10_000_000, f.frame_id), format="png",
                    data=np.frombuffer(black_png(10000, 10000), dtype=np.uint8))
                writer.write("/camera/image_raw/compressed", huge, stamp + 10_000_000)
                writer.write_camera_info("/camera/camera_info", f.K, f.hw, stamp + 10_000_000, f.frame_id)
    return bag, frames


@pytest.fixture(scope="module")
def ctx() -> Iterator[rclpy.Context]:
    context = rclpy.Context()
    rclpy.init(context=context)
    yield context
    rclpy.try_shutdown(context=context)


def test_compressed_odometry_and_extrinsic(robot_bag: tuple[Path, list], ctx: rclpy.Context, tmp_path: Path,
                                           monkeypatch: pytest.MonkeyPatch) -> None:
    bag, frames = robot_bag
    by_stamp = {f.stamp_ns: f for f in frames}
    monkeypatch.delenv("OMP_WAIT_POLICY", raising=False)  # the node must set it for itself
    xyz, quat = EXTRINSIC
    log_path = tmp_path / "node.log"
    proc = start_node(["--ros-args", "-r", "__ns:=/robot", "--params-file", str(REPO / "config" / "zipmvs.yaml"),
                       "-r", "image:=/camera/image_raw", "-r", "camera_info:=/camera/camera_info",
                       "-r", "pose:=/camera/pose", "-p", "image.transport:=compressed", "-p", "pose_type:=Odometry",
                       "-p", f"body_T_camera.xyz:={xyz}", "-p", f"body_T_camera.quat_xyzw:={quat}",
                       "-p", f"model.inference_hw:=[{INFER_HW[0]},{INFER_HW[1]}]", "-p", "diagnostics.period_s:=0.2",
                       "-p", "use_sim_time:=true", "-p", "output_qos.depth:=10"], log_path)
    probe = OutputProbe(ctx, "/robot")
    try:
        assert probe.spin_until(lambda: proc.poll() is not None or bool(probe.values()), START_TIMEOUT_S), \
            log_path.read_text()[-3000:]
        assert proc.poll() is None, log_path.read_text()[-3000:]
        out = replay(probe, bag)
        assert f"published {4 * N_FRAMES + 4} messages" in out
        assert probe.spin_until(lambda: probe.values().get("jobs_pending") == "0"
                                and probe.values().get("worker_busy") == "False"
                                and len(probe.points) == probe.counter("depth_published"), 60.0)
        values = probe.values()
    finally:
        probe.close()
        status = stop_node(proc)
    log = log_path.read_text(errors="replace")
    assert status == 0 and "Traceback" not in log, log[-3000:]
    assert "listening on /camera/image_raw/compressed (compressed)" in log
    assert "image dropped: cannot decode" in log and int(values["dropped_decode_error"]) == 1
    assert "declares 10000x10000 = 100 MP > input.max_pixels=25000000" in log
    assert int(values["dropped_too_large"]) == 1
    assert values["omp_wait_policy"] == "PASSIVE" and "OMP_WAIT_POLICY=PASSIVE" in log
    assert int(values["rejected_pose"]) == 0 and int(values["feature_ranges"]) >= 1
    depth = [m for m in probe.depth if stamp_to_ns(m.header.stamp) in by_stamp]
    clouds = {stamp_to_ns(m.header.stamp): m for m in probe.points}
    assert len(depth) >= 2, log[-3000:]
    shares = []
    checked_clouds = 0
    for msg in depth:
        frame = by_stamp[stamp_to_ns(msg.header.stamp)]
        d = image_to_depth(msg)
        gt = cv2.resize(frame.depth_gt, (INFER_HW[1], INFER_HW[0]), interpolation=cv2.INTER_NEAREST)
        valid = np.isfinite(gt) & (gt > 0) & np.isfinite(d)
        shares.append(float(np.mean(np.abs(d[valid] - gt[valid]) <= 0.1 * gt[valid])))
        xyz_w, _ = pointcloud2_to_xyz_rgb(clouds[stamp_to_ns(msg.header.stamp)])
        if xyz_w.shape[0] == 0:
            continue  # no pixel above points.min_confidence on this frame: an empty cloud is published
        checked_clouds += 1
        # The node turned world_T_body into the optical frame's pose: in the GT optical frame each point's
        # z is a depth of the map (a wrong extrinsic would put them metres off).
        cam_T_world = invert_pose(frame.world_T_cam)
        pts = xyz_w.astype(np.float64) @ cam_T_world[:3, :3].T + cam_T_world[:3, 3]
        assert np.all(pts[:, 2] > 0)
        uvw = pts @ frame.K.T
        scale = np.array([INFER_HW[1] / frame.hw[1], INFER_HW[0] / frame.hw[0]])
        u = np.clip(np.floor((uvw[:, 0] / uvw[:, 2] + 0.5) * scale[0]).astype(int), 0, INFER_HW[1] - 1)
        v = np.clip(np.floor((uvw[:, 1] / uvw[:, 2] + 0.5) * scale[1]).astype(int), 0, INFER_HW[0] - 1)
        np.testing.assert_allclose(pts[:, 2], d[v, u], rtol=2e-3)
    assert checked_clouds >= 1, f"every one of {len(depth)} clouds was empty"
    print(f"compressed/Odometry/extrinsic: {len(depth)} depth maps ({checked_clouds} non-empty clouds), "
          f"share within 10 % of GT {np.round(shares, 3)}")
    assert float(np.median(shares)) > 0.1
