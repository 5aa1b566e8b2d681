"""zipmvs_node with ``views.future_keyframes``: a keyframe waits for a later one, takes it as a source,
and the last keyframe of a stream that stops is still processed after ``views.future_wait_s``.

One node process (shipped parameters, tiny inference size, its log at debug level so the chosen
sources are in it) and a probe that plays bags/ground_robot's frames with fresh stamps 0.2 s apart.
"""
from __future__ import annotations

import re
import time
from pathlib import Path

import rclpy
from geometry_msgs.msg import PoseStamped
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import CameraInfo, Image

from zipmvs_ros.data.bags import read_frames
from zipmvs_ros.ros.camera_info import pinhole_camera_info
from zipmvs_ros.ros.conversions import stamp_to_ns
from zipmvs_ros.ros.images import rgb_to_image
from zipmvs_ros.ros.poses import matrix_to_pose_stamped
from ros_helpers import node_args, spin_until, start_node, stop_node

REPO = Path(__file__).resolve().parents[1]
NS = "/ahead"
WAIT_S = 2.0
STEP_NS = 200_000_000
NODE_ARGS = [
    *node_args(NS, "/acam/image", "/acam/info", "/acam/pose", "model.inference_hw:=[64,80]",
               "model.plan_image_hw:=[256,320]", "input_qos.reliability:=reliable", "views.future_keyframes:=1",
               f"views.future_wait_s:={WAIT_S}"),
    "--log-level", "ahead.zipmvs_node:=debug",
]


def test_keyframes_wait_for_a_later_source_and_the_last_one_is_not_lost(tmp_path: Path) -> None:
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    log_path = tmp_path / "node.log"
    proc = start_node(NODE_ARGS, log_path)
    node = rclpy.create_node("lookahead_probe", context=ctx)
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(node)
    qos = QoSProfile(depth=20, reliability=ReliabilityPolicy.RELIABLE)
    pub_image = node.create_publisher(Image, "/acam/image", qos)
    pub_info = node.create_publisher(CameraInfo, "/acam/info", qos)
    pub_pose = node.create_publisher(PoseStamped, "/acam/pose", qos)
    depth_stamps: list[int] = []
    depth_times: list[float] = []

    def on_depth(msg: Image) -> None:
        depth_stamps.append(stamp_to_ns(msg.header.stamp))
        depth_times.append(time.monotonic())

    node.create_subscription(Image, f"{NS}/depth", on_depth, qos)
    try:
        assert spin_until(executor, lambda: proc.poll() is not None or (
            pub_image.get_subscription_count() > 0 and pub_pose.get_subscription_count() > 0), 120.0)
        assert proc.poll() is None, log_path.read_text()[-3000:]
        frames = read_frames(REPO / "bags" / "ground_robot")
        stamp = 1_900_000_000 * 10**9
        for f in frames:
            stamp += STEP_NS
            pub_info.publish(pinhole_camera_info(f.K, f.hw, stamp, f.frame_id))
            pub_pose.publish(matrix_to_pose_stamped(f.world_T_cam, stamp, "world"))
            pub_image.publish(rgb_to_image(f.image, "rgb8", stamp, f.frame_id))
            spin_until(executor, lambda: False, 0.15)
        last_sent = time.monotonic()
        def log() -> str:
            return log_path.read_text(errors="replace")

        def held() -> list[int]:
            return [int(k) for k in re.findall(r"keyframe (\d+) held for 1 later", log())]

        def released() -> list[int]:
            return [int(k) for k in re.findall(r"keyframe (\d+): buffer sources", log())]

        # Every held keyframe is released, the last one too although no later keyframe comes, and
        # those with sources get their map.
        assert spin_until(executor, lambda: len(held()) >= 2 and sorted(released()) == sorted(held()) and
                          max(depth_stamps, default=0) == max(held()), 60.0 + WAIT_S), log()[-3000:]
        # The bag's last keyframe is under WAIT_S (of stamps) before its end, so only the stream's
        # stop released it: its map came at least WAIT_S after the last frame was sent.
        assert stamp - max(held()) <= WAIT_S * 1e9
        assert depth_times[-1] - last_sent >= WAIT_S * 0.9
        assert re.search(r"buffer sources [^\n]*s ahead \(score", log()), log()[-3000:]
        assert sorted(depth_stamps) == depth_stamps  # released oldest first
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
        status = stop_node(proc)
    text = log_path.read_text(errors="replace")
    assert status == 0 and "Traceback" not in text, text[-3000:]
