"""Bag replay with rclpy: publish a rosbag2 bag's serialized messages at their recorded rate.

The bag is read with ``rosbags`` (:mod:`zipmvs_ros.data.bags`); each message's CDR bytes go out
unchanged through an rclpy publisher of the recorded type (``Publisher.publish`` accepts
``bytes``), so replay does not deserialise anything and works for any installed message type.

* Timing: message ``k`` of a pass is published ``(t_k - t_0) / rate`` seconds after the pass
  starts, ``t`` being the bag's log time.
* QoS: per topic from the bag's offered QoS profiles, the way ``ros2 bag play`` adapts them:
  reliable unless some recorded publisher was best effort, transient-local only if all recorded
  publishers were, keep-last with the largest recorded depth (10 when unknown, as recorded by
  ``ros2 bag record`` which stores depth 0); reliable/volatile/keep-last 10 when the bag has none.
* Clock: with ``clock`` on, rosgraph_msgs/Clock on ``/clock`` carries the bag time, published
  before every message and at ``clock_hz`` while waiting, so nodes with ``use_sim_time`` follow.
  Each loop restarts the bag time (sim time jumps back, as with ``ros2 bag play --loop``).
"""
from __future__ import annotations

import importlib
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rclpy.duration import Duration
from rclpy.executors import Executor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosReliability
from rosgraph_msgs.msg import Clock

from zipmvs_ros.errors import ZipMVSError
from zipmvs_ros.data.bags import BagInfo, iter_bag, read_bag_info

CLOCK_TOPIC = "/clock"
DEFAULT_DEPTH = 10
_NS = 1_000_000_000


class ReplayError(ZipMVSError):
    """Replay cannot start or go on: bad options, no playable topic, subscribers never came."""


@dataclass(frozen=True)
class ReplayOptions:
    """How to play a bag.

    Attributes:
        rate: playback speed factor (> 0); 2.0 plays twice as fast.
        loop: repeat the bag; ``max_loops`` bounds the number of passes (None: forever).
        max_loops: number of passes when looping (>= 1).
        topics: play only these topics (None: all).
        clock: publish /clock from the bag time.
        clock_hz: /clock rate while waiting between messages (> 0).
        duration_s: play only the first ``duration_s`` seconds of bag time of each pass.
        wait_subscribers: before playing, wait for this many subscriber nodes (0: don't wait).
        wait_timeout_s: give up waiting after this long (ReplayError).
        ack_timeout_s: at the end, wait this long at most for reliable subscribers' acks.
        exclude: log-time ranges [first, last] (ns) not played, e.g. damaged chunks
            (:func:`zipmvs_ros.data.bags.plan_damaged`).
    """

    rate: float = 1.0
    loop: bool = False
    max_loops: int | None = None
    topics: tuple[str, ...] | None = None
    clock: bool = True
    clock_hz: float = 50.0
    duration_s: float | None = None
    wait_subscribers: int = 0
    wait_timeout_s: float = 30.0
    ack_timeout_s: float = 5.0
    exclude: tuple[tuple[int, int], ...] = ()

    def validate(self) -> None:
        """Raise ReplayError naming the first out-of-range option."""
        if not self.rate > 0:
            raise ReplayError(f"rate must be > 0, got {self.rate}")
        if self.max_loops is not None and self.max_loops < 1:
            raise ReplayError(f"max_loops must be >= 1, got {self.max_loops}")
        if not self.clock_hz > 0:
            raise ReplayError(f"clock_hz must be > 0, got {self.clock_hz}")
        if self.duration_s is not None and not self.duration_s > 0:
            raise ReplayError(f"duration must be > 0 seconds, got {self.duration_s}")
        if self.wait_subscribers < 0 or self.wait_timeout_s < 0:
            raise ReplayError("wait_subscribers and wait_timeout_s must be >= 0")

    @property
    def passes(self) -> int | None:
        """Number of passes over the bag (None: until stopped)."""
        if self.max_loops is not None:
            return self.max_loops
        return None if self.loop else 1


def import_message_type(msgtype: str) -> type:
    """Python class of a ROS message type name ("pkg/msg/Type" or "pkg/Type").

    Raises:
        ReplayError: malformed name, or the package is not installed.
    """
    parts = msgtype.split("/")
    if len(parts) == 2:
        parts = [parts[0], "msg", parts[1]]
    if len(parts) != 3 or not all(parts):
        raise ReplayError(f"malformed message type {msgtype!r}; expected 'pkg/msg/Type'")
    pkg, kind, name = parts
    try:
        module = importlib.import_module(f"{pkg}.{kind}")
        return getattr(module, name)
    except (ImportError, AttributeError) as err:
        raise ReplayError(f"message type {msgtype} is not installed ({err}); install its "
                          f"package (e.g. ros-jazzy-{pkg.replace('_', '-')}) or leave the topic "
                          "out with --topics") from err


def publisher_qos(offered: Sequence[Qos], default_depth: int = DEFAULT_DEPTH) -> QoSProfile:
    """rclpy QoS for replaying a topic recorded with the ``offered`` profiles (see module doc)."""
    if not offered:
        return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=default_depth,
                          reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)
    best_effort = any(q.reliability == QosReliability.BEST_EFFORT for q in offered)
    latched = all(q.durability == QosDurability.TRANSIENT_LOCAL for q in offered)
    keep_all = all(q.history == QosHistory.KEEP_ALL for q in offered)
    depths = [int(q.depth) for q in offered if int(q.depth) > 0]
    return QoSProfile(
        history=HistoryPolicy.KEEP_ALL if keep_all else HistoryPolicy.KEEP_LAST,
        depth=max(depths) if depths else default_depth,
        reliability=ReliabilityPolicy.BEST_EFFORT if best_effort else ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
    )


@dataclass
class ReplayStats:
    """What a replay did."""

    published: int = 0
    passes: int = 0
    wall_s: float = 0.0


class BagReplayer(Node):
    """Node that owns one publisher per replayed topic (and /clock) and plays the bag.

    Call :meth:`wait_for_subscribers` (optional) and then :meth:`play` with an executor this
    node was added to; both return early when the context shuts down (the executor raises
    ``ExternalShutdownException``; Ctrl-C raises ``KeyboardInterrupt``).
    """

    def __init__(self, bag: str | Path, options: ReplayOptions, *, info: BagInfo | None = None,
                 node_name: str = "zipmvs_replay", **node_kwargs: Any) -> None:
        """Args:
            bag: rosbag2 directory or .mcap file.
            options: playback options (validated here).
            info: the bag's :func:`read_bag_info` when already read.
        """
        options.validate()
        super().__init__(node_name, **node_kwargs)
        self.bag = Path(bag)
        self.options = options
        self.info = info or read_bag_info(self.bag)
        self.publishers_by_topic: dict[str, Any] = {}
        wanted = list(options.topics) if options.topics is not None else sorted(self.info.topics)
        missing = [t for t in wanted if t not in self.info.topics]
        if missing:
            raise ReplayError(f"bag {self.bag} has no topic(s) {missing}; it has {sorted(self.info.topics)}")
        for topic in wanted:
            meta = self.info.topics[topic]
            if options.clock and topic == CLOCK_TOPIC:
                self.get_logger().info("bag has its own /clock; replaced by the bag-time clock")
                continue
            try:
                msg_cls = import_message_type(meta.msgtype)
            except ReplayError as err:
                self.get_logger().warning(f"skipping {topic}: {err}")
                continue
            self.publishers_by_topic[topic] = self.create_publisher(msg_cls, topic, publisher_qos(meta.qos))
        if not self.publishers_by_topic:
            raise ReplayError(f"nothing to play in {self.bag}: no topic with an installed message type")
        self.clock_publisher = (self.create_publisher(Clock, CLOCK_TOPIC, QoSProfile(depth=10))
                                if options.clock else None)

    # -- graph ---------------------------------------------------------------------------------

    def subscriber_nodes(self) -> set[str]:
        """Fully qualified names of other nodes subscribing to a replayed topic.

        An endpoint is discovered before its node's name (which comes with the node graph
        information a little later); such endpoints are not counted yet.
        """
        me = self.get_fully_qualified_name()
        nodes: set[str] = set()
        for topic in self.publishers_by_topic:
            for ep in self.get_subscriptions_info_by_topic(topic):
                if "_UNKNOWN_" in ep.node_name or "_UNKNOWN_" in ep.node_namespace:
                    continue
                name = f"{ep.node_namespace.rstrip('/')}/{ep.node_name}"
                if name != me:
                    nodes.add(name)
        return nodes

    def all_discovered_matched(self) -> bool:
        """True when every discovered subscription of a replayed topic is matched by our publisher."""
        return all(pub.get_subscription_count() >= len(self.get_subscriptions_info_by_topic(topic))
                   for topic, pub in self.publishers_by_topic.items())

    def wait_for_subscribers(self, executor: Executor) -> None:
        """Block until ``options.wait_subscribers`` nodes subscribe and are matched (bounded).

        Raises:
            ReplayError: not enough subscribers within ``options.wait_timeout_s``.
        """
        need = self.options.wait_subscribers
        if need <= 0:
            return
        deadline = time.monotonic() + self.options.wait_timeout_s
        self.get_logger().info(f"waiting up to {self.options.wait_timeout_s:g} s for {need} subscriber node(s)")
        while True:
            nodes = self.subscriber_nodes()
            if len(nodes) >= need and self.all_discovered_matched():
                self.get_logger().info(f"subscribers ready: {sorted(nodes)}")
                return
            if time.monotonic() >= deadline:
                raise ReplayError(f"only {len(nodes)} of {need} subscriber node(s) ({sorted(nodes)}) "
                                  f"matched within {self.options.wait_timeout_s:g} s; start the "
                                  "consumers first, check ROS_DOMAIN_ID and QoS compatibility")
            executor.spin_once(timeout_sec=0.05)

    # -- playback ------------------------------------------------------------------------------

    def publish_clock(self, bag_ns: int) -> None:
        """Publish /clock = ``bag_ns`` (no-op when the clock is off)."""
        if self.clock_publisher is None:
            return
        msg = Clock()
        msg.clock.sec, msg.clock.nanosec = divmod(int(bag_ns), _NS)
        self.clock_publisher.publish(msg)

    def _wait_until(self, executor: Executor, stamp_ns: int, wall0: float, bag0: int) -> None:
        """Spin until bag time ``stamp_ns`` is due (pass started at ``wall0`` for bag time ``bag0``).

        Publishes /clock at ``clock_hz`` meanwhile, never ahead of ``stamp_ns``.
        """
        wall_target = wall0 + (stamp_ns - bag0) / _NS / self.options.rate
        period = 1.0 / self.options.clock_hz
        while True:
            now = time.monotonic()
            if now >= wall_target:
                return
            executor.spin_once(timeout_sec=min(wall_target - now, period))
            if self.clock_publisher is not None:
                elapsed_ns = int((time.monotonic() - wall0) * self.options.rate * _NS)
                self.publish_clock(min(bag0 + elapsed_ns, stamp_ns))

    def play_pass(self, executor: Executor) -> int:
        """Play the bag once at ``options.rate``; return the number of messages published."""
        bag0 = self.info.start_ns
        stop = None if self.options.duration_s is None else bag0 + int(self.options.duration_s * _NS) + 1
        wall0 = time.monotonic()
        count = 0
        for rec in iter_bag(self.bag, list(self.publishers_by_topic), stop_ns=stop, exclude=self.options.exclude):
            self._wait_until(executor, rec.stamp_ns, wall0, bag0)
            self.publish_clock(rec.stamp_ns)
            self.publishers_by_topic[rec.topic].publish(rec.data)
            count += 1
        return count

    def play(self, executor: Executor) -> ReplayStats:
        """Play all passes; then wait (bounded) for reliable subscribers to acknowledge."""
        stats = ReplayStats()
        t0 = time.monotonic()
        passes = self.options.passes
        while passes is None or stats.passes < passes:
            stats.published += self.play_pass(executor)
            stats.passes += 1
            self.get_logger().info(f"pass {stats.passes} done, {stats.published} messages published")
        ack = Duration(nanoseconds=int(self.options.ack_timeout_s * _NS))
        for topic, pub in self.publishers_by_topic.items():
            if not pub.wait_for_all_acked(ack):
                self.get_logger().warning(f"not all subscribers of {topic} acknowledged the last messages")
        stats.wall_s = time.monotonic() - t0
        return stats
