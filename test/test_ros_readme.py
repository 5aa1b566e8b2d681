"""README.md "The node in one minute", run word for word on both shipped bags: depth and points arrive.

The commands are read out of the README's code block (so the test follows the README, not a copy
of it) and run by bash in the repository root, in their own process group, with this test run's
ROS domain (``ROS_DOMAIN_ID_OVERRIDE`` for ``../shared/ros-localhost.sh``; where that script is
absent, its documented alternative, the ``export`` in its comment). A probe node checks that depth
maps and point clouds arrive and are plausible: finite depth inside the range the node reports,
loose agreement with the bag's ground-truth depth, points in front of the camera. The second bag is
the README's ``# or: bags/ground_robot`` alternative of the replay line.
"""
from __future__ import annotations

import os
import re
import signal
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Image, PointCloud2

from zipmvs_ros.core.camera import invert_pose
from zipmvs_ros.data.bags import read_frames
from zipmvs_ros.ros.conversions import stamp_to_ns
from zipmvs_ros.ros.images import image_to_depth
from zipmvs_ros.ros.pointcloud import pointcloud2_to_xyz_rgb
from ros_helpers import node_status

REPO = Path(__file__).resolve().parents[1]
TIMEOUT_S = 150.0  # node start-up (torch, weights) + a few 256x320 inferences on a loaded 2-core CPU
#: Loose floor of the share of GT pixels within 10 % of the GT depth (it must beat a wrong range, which
#: gives ~0; the exact share depends on the weights).
MIN_SHARE_WITHIN_10PCT = 0.10


def readme_commands() -> list[str]:
    """The shell lines of README.md's "The node in one minute" block (continuations joined)."""
    text = (REPO / "README.md").read_text()
    section = text.split("## The node in one minute", 1)[1]
    block = re.search(r"```bash\n(.*?)```", section, re.S)
    assert block, "README.md lost its 'The node in one minute' code block"
    return block.group(1).replace("\\\n", " ").strip().splitlines()


def readme_script(bag: str) -> str:
    lines = readme_commands()
    assert lines[0].startswith("source ../shared/ros-localhost.sh"), lines[0]
    if not (REPO.parent / "shared" / "ros-localhost.sh").exists():
        lines[0] = f"export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST ROS_DOMAIN_ID={os.environ['ROS_DOMAIN_ID']}"
    replay = lines[-1]
    assert "zipmvs-replay bags/space_flyaround" in replay and "# or: bags/ground_robot" in replay, replay
    if bag != "space_flyaround":
        replay = replay.replace("bags/space_flyaround", f"bags/{bag}")
    return "\n".join([*lines[:-1], replay]) + "\n"


@pytest.fixture(scope="module")
def probe() -> Iterator[tuple[rclpy.node.Node, SingleThreadedExecutor, dict[str, list]]]:
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node("readme_probe", context=ctx)
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(node)
    got: dict[str, list] = {"depth": [], "points": [], "diag": []}
    qos = QoSProfile(depth=20, reliability=ReliabilityPolicy.RELIABLE)
    node.create_subscription(Image, "/depth", got["depth"].append, qos)
    node.create_subscription(PointCloud2, "/points", got["points"].append, qos)
    node.create_subscription(DiagnosticArray, "/diagnostics", got["diag"].append, QoSProfile(depth=50))
    yield node, executor, got
    executor.shutdown()
    node.destroy_node()
    rclpy.try_shutdown(context=ctx)


def _diag(got: dict[str, list]) -> dict[str, str]:
    return node_status(got["diag"])[2]


@pytest.mark.parametrize("bag", ["space_flyaround", "ground_robot"])
def test_readme_commands_give_depth_and_points(bag: str, probe: tuple, tmp_path: Path) -> None:
    _, executor, got = probe
    drain = time.monotonic() + 1.0  # messages of the previous bag's node still queued in the probe
    while time.monotonic() < drain:
        executor.spin_once(timeout_sec=0.05)
    for v in got.values():
        v.clear()
    frames = {f.stamp_ns: f for f in read_frames(REPO / "bags" / bag)}
    env = dict(os.environ, ROS_DOMAIN_ID_OVERRIDE=os.environ["ROS_DOMAIN_ID"])
    env.pop("OMP_WAIT_POLICY", None)  # the node must set it for itself
    log_path = tmp_path / "readme.log"
    with open(log_path, "wb") as log:
        proc = subprocess.Popen(["bash", "-c", readme_script(bag)], cwd=REPO, env=env, stdout=log,
                                stderr=subprocess.STDOUT, start_new_session=True)

    def ours(msgs: list) -> list:
        return [m for m in msgs if stamp_to_ns(m.header.stamp) in frames]

    try:
        deadline = time.monotonic() + TIMEOUT_S
        while time.monotonic() < deadline and proc.poll() is None:
            executor.spin_once(timeout_sec=0.1)
            stamps = {stamp_to_ns(m.header.stamp) for m in ours(got["points"]) if m.width > 0}
            enough = len({stamp_to_ns(m.header.stamp) for m in ours(got["depth"])} & stamps) >= 2
            if enough and int(_diag(got).get("depth_published", "0")) >= 2:
                break
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGINT)  # Ctrl-C to the shell's job: node and replay
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(timeout=10)
    log = log_path.read_text(errors="replace")
    depth = ours(got["depth"])
    clouds = {stamp_to_ns(m.header.stamp): m for m in ours(got["points"]) if m.width > 0}
    assert len(depth) >= 2 and len(clouds) >= 2, f"{len(depth)} depth maps, {len(clouds)} clouds:\n{log[-4000:]}"
    d = _diag(got)
    assert d.get("omp_wait_policy") == "PASSIVE", d
    lo, hi = (float(x) for x in d["depth_range_m"].split(".."))
    shares = []
    for msg in depth:
        stamp = stamp_to_ns(msg.header.stamp)
        frame = frames[stamp]
        z = image_to_depth(msg)
        finite = np.isfinite(z)
        assert finite.mean() > 0.5
        gt = cv2.resize(frame.depth_gt, (z.shape[1], z.shape[0]), interpolation=cv2.INTER_NEAREST)
        valid = np.isfinite(gt) & (gt > 0) & finite
        shares.append(float(np.mean(np.abs(z[valid] - gt[valid]) <= 0.1 * gt[valid])))
        if stamp in clouds:
            xyz, _ = pointcloud2_to_xyz_rgb(clouds[stamp])
            cam_T_world = invert_pose(frame.world_T_cam)
            z_cam = xyz.astype(np.float64) @ cam_T_world[2, :3] + cam_T_world[2, 3]
            assert np.all(np.isfinite(z_cam)) and np.all(z_cam > 0)
    # The last range searched brackets the bulk of the scene (and is not the 0.1..1000 m envelope).
    gt_all = np.concatenate([f.depth_gt[np.isfinite(f.depth_gt)] for f in frames.values()])
    p25, p75 = np.percentile(gt_all, [25, 75])
    assert 0.1 < lo < p25 and p75 < hi < 1000.0 and hi / lo < 20 * p75 / p25, d
    print(f"{bag}: {len(depth)} depth maps, range {lo:.3g}..{hi:.3g} m, share within 10 % of GT {np.round(shares, 3)}")
    assert float(np.median(shares)) > MIN_SHARE_WITHIN_10PCT, shares
    assert "Traceback" not in log, log[-4000:]
