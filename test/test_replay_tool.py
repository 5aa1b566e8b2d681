"""Tests of zipmvs_ros.ros.replay and the zipmvs-replay tool (run as a subprocess)."""
from __future__ import annotations

import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

from zipmvs_ros.core.frame import Frame
from zipmvs_ros.data import bags
from zipmvs_ros.ros.replay import ReplayError, ReplayOptions, import_message_type, publisher_qos

REPO = Path(__file__).resolve().parents[1]
T0 = 1_700_000_000_000_000_000
DT = 100_000_000  # 10 Hz
N_FRAMES = 4
INF = QosTime(9223372036, 854775807)


def small_frames(n: int = N_FRAMES) -> list[Frame]:
    K = np.array([[10.0, 0.0, 7.5], [0.0, 10.0, 5.5], [0.0, 0.0, 1.0]])
    frames = []
    for i in range(n):
        T = np.eye(4)
        T[0, 3] = 0.1 * i
        img = np.full((12, 16, 3), 10 * i, np.uint8)
        frames.append(Frame(img, K, T, stamp_ns=T0 + i * DT, depth_gt=np.full((12, 16), 2.0, np.float32)))
    return frames


def qos(reliability: QosReliability = QosReliability.RELIABLE, durability: QosDurability = QosDurability.VOLATILE,
        depth: int = 10, history: QosHistory = QosHistory.KEEP_LAST) -> Qos:
    return Qos(history, depth, reliability, durability, INF, INF, QosLiveliness.AUTOMATIC, INF, False)


def run_replay(args: list[str], env: dict[str, str]) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "zipmvs_ros.tools.replay", *args], cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def spin_until(executor: SingleThreadedExecutor, done: Callable[[], bool], timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if done():
            return True
        executor.spin_once(timeout_sec=0.05)
    return done()


def same_cdr(received: list[bytes], sent: list[bytes]) -> bool:
    """True when each received payload is the sent one plus DDS' zero padding to 4 bytes."""
    return len(received) == len(sent) and all(
        r[: len(s)] == s and len(r) - len(s) < 4 and not any(r[len(s):]) for r, s in zip(received, sent))


class Collector:
    """A subscriber node (raw bytes) on the given topics plus /clock."""

    def __init__(self, context: rclpy.Context, topics: dict[str, str], latched: tuple[str, ...] = ()) -> None:
        from rosgraph_msgs.msg import Clock

        self.node = rclpy.create_node("replay_test_sink", context=context)
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.node)
        self.raw: dict[str, list[bytes]] = {t: [] for t in topics}
        self.clock_ns: list[int] = []
        for topic, msgtype in topics.items():
            q = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE,
                           durability=DurabilityPolicy.TRANSIENT_LOCAL if topic in latched else DurabilityPolicy.VOLATILE)
            self.node.create_subscription(import_message_type(msgtype), topic,
                                          lambda data, t=topic: self.raw[t].append(data), q, raw=True)
        self.node.create_subscription(
            Clock, "/clock", lambda m: self.clock_ns.append(m.clock.sec * 10**9 + m.clock.nanosec),
            QoSProfile(depth=100))

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()


@pytest.fixture
def ros_context() -> Iterator[rclpy.Context]:
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    yield ctx
    rclpy.try_shutdown(context=ctx)


@pytest.fixture
def small_bag(tmp_path: Path) -> Path:
    return bags.write_sequence(tmp_path / "small", small_frames(), {"depth_min": 1.0, "depth_max": 3.0})


def humble_layout_bag(tmp_path: Path) -> Path:
    """A bag laid out as `ros2 bag record -s mcap` of Humble writes it (metadata version 5).

    Offered QoS as recorded from a real publisher: history unknown (3), depth 0, stored as a YAML
    string with integer enums; no type hashes, no custom_data, file named <bag>_0.mcap.
    """
    out = tmp_path / "rec"
    recorded = qos(history=QosHistory.UNKNOWN, depth=0)
    with bags.BagWriter(out) as bag:
        bag.add_topic("/camera/pose", "geometry_msgs/msg/PoseStamped", qos=recorded)
        bag.add_topic("/camera/image_raw", "sensor_msgs/msg/Image", qos=recorded)
        for f in small_frames(3):
            bag.write_pose("/camera/pose", f.world_T_cam, f.stamp_ns)
            bag.write_image("/camera/image_raw", f.image, f.stamp_ns, "camera_optical_frame")
    next(out.glob("*.mcap")).rename(out / "rec_0.mcap")
    qos_text = ("- history: 3\\n  depth: 0\\n  reliability: 1\\n  durability: 2\\n  deadline:\\n"
                "    sec: 9223372036\\n    nsec: 854775807\\n  lifespan:\\n    sec: 9223372036\\n"
                "    nsec: 854775807\\n  liveliness: 1\\n  liveliness_lease_duration:\\n"
                "    sec: 9223372036\\n    nsec: 854775807\\n  avoid_ros_namespace_conventions: false")
    topics = "".join(
        f"    - topic_metadata:\n        name: {name}\n        type: {typ}\n"
        f"        serialization_format: cdr\n        offered_qos_profiles: \"{qos_text}\"\n"
        f"      message_count: 3\n"
        for name, typ in (("/camera/pose", "geometry_msgs/msg/PoseStamped"),
                          ("/camera/image_raw", "sensor_msgs/msg/Image")))
    (out / "metadata.yaml").write_text(
        "rosbag2_bagfile_information:\n  version: 5\n  storage_identifier: mcap\n"
        f"  duration:\n    nanoseconds: {2 * DT}\n  starting_time:\n    nanoseconds_since_epoch: {T0}\n"
        f"  message_count: 6\n  topics_with_message_count:\n{topics}"
        "  compression_format: \"\"\n  compression_mode: \"\"\n  relative_file_paths:\n    - rec_0.mcap\n"
        f"  files:\n    - path: rec_0.mcap\n      starting_time:\n        nanoseconds_since_epoch: {T0}\n"
        f"      duration:\n        nanoseconds: {2 * DT}\n      message_count: 6\n")
    return out


# ---------------------------------------------------------------------------------------------
# Units
# ---------------------------------------------------------------------------------------------


def test_publisher_qos_adaptation() -> None:
    default = publisher_qos([])
    assert (default.reliability, default.durability, default.depth) == (
        ReliabilityPolicy.RELIABLE, DurabilityPolicy.VOLATILE, 10)
    latched = publisher_qos([qos(durability=QosDurability.TRANSIENT_LOCAL, depth=1)])
    assert (latched.durability, latched.depth, latched.history) == (
        DurabilityPolicy.TRANSIENT_LOCAL, 1, HistoryPolicy.KEEP_LAST)
    mixed = publisher_qos([qos(durability=QosDurability.TRANSIENT_LOCAL, depth=3),
                           qos(reliability=QosReliability.BEST_EFFORT, depth=5)])
    assert (mixed.reliability, mixed.durability, mixed.depth) == (
        ReliabilityPolicy.BEST_EFFORT, DurabilityPolicy.VOLATILE, 5)
    recorded = publisher_qos([qos(history=QosHistory.UNKNOWN, depth=0)])  # what ros2 bag record stores
    assert (recorded.depth, recorded.history, recorded.reliability) == (
        10, HistoryPolicy.KEEP_LAST, ReliabilityPolicy.RELIABLE)


def test_import_message_type() -> None:
    from sensor_msgs.msg import Image

    assert import_message_type("sensor_msgs/msg/Image") is Image
    assert import_message_type("sensor_msgs/Image") is Image
    with pytest.raises(ReplayError, match="not installed"):
        import_message_type("nonexistent_msgs/msg/Thing")
    with pytest.raises(ReplayError, match="malformed"):
        import_message_type("Image")


def test_options_validation() -> None:
    for bad in (ReplayOptions(rate=0.0), ReplayOptions(max_loops=0), ReplayOptions(duration_s=-1.0),
                ReplayOptions(clock_hz=0.0)):
        with pytest.raises(ReplayError):
            bad.validate()
    assert ReplayOptions().passes == 1 and ReplayOptions(loop=True).passes is None
    assert ReplayOptions(loop=True, max_loops=3).passes == 3


def test_humble_metadata_layout_reads(tmp_path: Path) -> None:
    bag = humble_layout_bag(tmp_path)
    info = bags.read_bag_info(bag)
    (recorded,) = info.topics["/camera/pose"].qos
    assert recorded.history == QosHistory.UNKNOWN and recorded.depth == 0
    assert [r.stamp_ns for r in bags.iter_bag(bag, ["/camera/pose"])] == [T0, T0 + DT, T0 + 2 * DT]


# ---------------------------------------------------------------------------------------------
# The tool as a subprocess
# ---------------------------------------------------------------------------------------------


def test_bad_bags_exit_nonzero(tmp_path: Path, ros_env: dict[str, str], small_bag: Path) -> None:
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"\x00garbage" * 100)
    mcap_file = next(small_bag.glob("*.mcap"))
    mcap_file.write_bytes(mcap_file.read_bytes()[:-100])
    for bag, needle in ((tmp_path / "missing", "bag not found"), (junk, "truncated or corrupt"),
                        (small_bag, "truncated or corrupt")):
        proc = run_replay([str(bag)], ros_env)
        out, err = proc.communicate(timeout=30)
        assert proc.returncode == 1, (out, err)
        assert needle in err and "Traceback" not in err
    proc = run_replay([str(junk), "--rate", "0"], ros_env)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 2 and "rate must be > 0" in err


def test_replay_delivers_all_messages_and_clock(ros_context: rclpy.Context, ros_env: dict[str, str],
                                                small_bag: Path) -> None:
    info = bags.read_bag_info(small_bag)
    sink = Collector(ros_context, {t: m.msgtype for t, m in info.topics.items()}, latched=(bags.INFO_TOPIC,))
    try:
        proc = run_replay([str(small_bag), "--rate", "2", "--wait-subscribers", "1", "--wait-timeout", "20"],
                          ros_env)
        expected = {t: m.message_count for t, m in info.topics.items()}
        got_all = spin_until(sink.executor, lambda: all(len(sink.raw[t]) >= n for t, n in expected.items()), 40.0)
        out, err = proc.communicate(timeout=30)
        assert proc.returncode == 0, err
        assert got_all, {t: len(v) for t, v in sink.raw.items()}
        assert f"published {info.message_count} messages in 1 pass" in out
        for topic in expected:  # the recorded CDR bytes in recorded order (hence identical stamps)
            assert same_cdr(sink.raw[topic], [r.data for r in bags.iter_bag(small_bag, [topic])]), topic
        from rclpy.serialization import deserialize_message
        from sensor_msgs.msg import Image

        stamps = [deserialize_message(b, Image).header.stamp for b in sink.raw["/camera/image_raw"]]
        assert [s.sec * 10**9 + s.nanosec for s in stamps] == [f.stamp_ns for f in small_frames()]
        # /clock goes out just before each message, on its own writer: let the last one land
        spin_until(sink.executor, lambda: bool(sink.clock_ns) and sink.clock_ns[-1] == info.end_ns, 5.0)
        clock = sink.clock_ns
        assert clock, "no /clock received"
        assert all(info.start_ns <= c <= info.end_ns for c in clock)
        assert clock == sorted(clock) and clock[-1] == info.end_ns
    finally:
        sink.close()


def test_humble_bag_topics_loops_no_clock(ros_context: rclpy.Context, ros_env: dict[str, str],
                                          tmp_path: Path) -> None:
    bag = humble_layout_bag(tmp_path)
    sink = Collector(ros_context, {"/camera/pose": "geometry_msgs/msg/PoseStamped",
                                   "/camera/image_raw": "sensor_msgs/msg/Image"})
    try:
        proc = run_replay([str(bag), "--topics", "/camera/pose", "--no-clock", "--max-loops", "2",
                           "--rate", "4", "--wait-subscribers", "1", "--wait-timeout", "20"], ros_env)
        got = spin_until(sink.executor, lambda: len(sink.raw["/camera/pose"]) >= 6, 40.0)
        out, err = proc.communicate(timeout=30)
        assert proc.returncode == 0, err
        assert got and "in 2 pass(es)" in out
        one_pass = [r.data for r in bags.iter_bag(bag, ["/camera/pose"])]
        assert same_cdr(sink.raw["/camera/pose"], one_pass * 2)
        assert sink.raw["/camera/image_raw"] == [] and sink.clock_ns == []
    finally:
        sink.close()


def test_sigterm_during_loop_exits_cleanly(ros_context: rclpy.Context, ros_env: dict[str, str],
                                           small_bag: Path) -> None:
    sink = Collector(ros_context, {"/camera/pose": "geometry_msgs/msg/PoseStamped"})
    try:
        proc = run_replay([str(small_bag), "--loop", "--rate", "0.5", "--wait-subscribers", "1",
                           "--wait-timeout", "20"], ros_env)
        assert spin_until(sink.executor, lambda: len(sink.raw["/camera/pose"]) >= 1, 40.0)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=20)
        assert proc.returncode == 0 and "Traceback" not in err and "stopped" in err
    finally:
        sink.close()


def test_wait_subscribers_times_out(ros_env: dict[str, str], small_bag: Path) -> None:
    proc = run_replay([str(small_bag), "--wait-subscribers", "1", "--wait-timeout", "1"], ros_env)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 1
    assert "0 of 1 subscriber node(s)" in err and "Traceback" not in err
