"""``zipmvs-replay``: play a rosbag2 bag (MCAP) into ROS 2 without ``ros2 bag``.

Example::

    zipmvs-replay bags/space_flyaround --rate 0.5 --loop --wait-subscribers 1

Exit status: 0 after playing (or on Ctrl-C / SIGTERM), 1 when the bag is missing, corrupt or has
nothing playable, or subscribers did not come in time, 2 on bad options. See
:mod:`zipmvs_ros.ros.replay` for timing, QoS and /clock behaviour.
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

from zipmvs_ros.errors import ZipMVSError
from zipmvs_ros.tools.cli_common import setup_logging


def build_parser() -> argparse.ArgumentParser:
    """Command-line interface of zipmvs-replay."""
    p = argparse.ArgumentParser(prog="zipmvs-replay", description=__doc__.split("\n\n")[0])
    p.add_argument("bag", type=Path, help="rosbag2 directory, its metadata.yaml, or an .mcap file")
    p.add_argument("--rate", type=float, default=1.0, help="speed factor (default 1.0)")
    p.add_argument("--loop", action="store_true", help="repeat the bag until stopped")
    p.add_argument("--max-loops", type=int, default=None, help="number of passes (implies --loop)")
    p.add_argument("--topics", nargs="+", default=None, metavar="TOPIC", help="play only these topics")
    p.add_argument("--clock", action=argparse.BooleanOptionalAction, default=True,
                   help="publish /clock from the bag time (default on)")
    p.add_argument("--clock-hz", type=float, default=50.0, help="/clock rate between messages (default 50)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="play only the first S seconds of bag time of each pass")
    p.add_argument("--wait-subscribers", type=int, default=0, metavar="N",
                   help="before playing, wait for N subscriber nodes on the replayed topics")
    p.add_argument("--wait-timeout", type=float, default=30.0, metavar="S",
                   help="how long --wait-subscribers waits before failing (default 30)")
    p.add_argument("--node-name", default="zipmvs_replay", help="name of the replay node")
    p.add_argument("--skip-damaged", action="store_true",
                   help="leave out chunks whose CRC does not match (warned, counted in the summary) instead of "
                        "refusing the bag")
    return p


def main(argv: list[str] | None = None) -> int:
    """Parse options, play the bag, print a summary. Returns the exit status."""
    import rclpy
    from rclpy._rclpy_pybind11 import RCLError
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
    from rclpy.utilities import remove_ros_args

    from zipmvs_ros.data.bags import plan_damaged, read_bag_info
    from zipmvs_ros.ros.replay import BagReplayer, ReplayOptions

    full = ["zipmvs-replay", *(sys.argv[1:] if argv is None else argv)]
    args = build_parser().parse_args(remove_ros_args(full)[1:])
    options = ReplayOptions(
        rate=args.rate, loop=args.loop or args.max_loops is not None, max_loops=args.max_loops,
        topics=tuple(args.topics) if args.topics else None, clock=args.clock, clock_hz=args.clock_hz,
        duration_s=args.duration, wait_subscribers=args.wait_subscribers, wait_timeout_s=args.wait_timeout,
    )
    setup_logging()
    try:
        options.validate()
    except ZipMVSError as err:
        print(f"zipmvs-replay: error: {err}", file=sys.stderr)
        return 2
    try:
        info = read_bag_info(args.bag)  # fail on a bad bag before touching ROS
        damage = plan_damaged(args.bag, args.skip_damaged)
    except ZipMVSError as err:
        print(f"zipmvs-replay: error: {err}", file=sys.stderr)
        return 1

    rclpy.init(args=full)
    node = None
    status = 0
    try:
        node = BagReplayer(args.bag, dataclasses.replace(options, exclude=damage.exclude), info=info,
                           node_name=args.node_name)
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        node.wait_for_subscribers(executor)
        stats = node.play(executor)
        skipped = (f"; skipped {damage.chunks} damaged chunk(s), {damage.messages} message(s) per pass"
                   if damage.chunks else "")
        print(f"zipmvs-replay: published {stats.published} messages in {stats.passes} pass(es), "
              f"{stats.wall_s:.2f} s{skipped}")
    except (KeyboardInterrupt, ExternalShutdownException, RCLError) as err:
        if isinstance(err, RCLError) and rclpy.ok():  # a real failure, not Ctrl-C shutting the context mid-call
            raise
        print("zipmvs-replay: stopped", file=sys.stderr)
    except ZipMVSError as err:
        print(f"zipmvs-replay: error: {err}", file=sys.stderr)
        status = 1
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return status


if __name__ == "__main__":
    sys.exit(main())
