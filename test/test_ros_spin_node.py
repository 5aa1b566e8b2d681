"""Stop paths of the node and the replay tool: a shutdown that lands inside an executor call is a clean stop."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

# spin_node checks "context ok?" and then the executor builds a wait set; a SIGINT between the two shuts
# the context down and rclpy raises RCLError from the wait set (seen in CI on the README test). The
# script below puts rclpy.shutdown() exactly there and lets rclpy raise what it really raises.
RACE = textwrap.dedent("""
    import sys
    import rclpy
    import rclpy.executors as executors
    from rclpy.node import Node
    from zipmvs_ros.ros.node import spin_node

    original = executors.SingleThreadedExecutor.spin_once

    def spin_once(self, timeout_sec=None):
        rclpy.shutdown()
        original(self, timeout_sec=timeout_sec)

    executors.SingleThreadedExecutor.spin_once = spin_once
    sys.exit(spin_node(lambda: Node("spin_race_probe"), "spin_race_probe", []))
""")


def test_shutdown_inside_the_spin_loop_exits_cleanly(ros_env: dict[str, str]) -> None:
    proc = subprocess.run([sys.executable, "-c", RACE], env=ros_env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr, proc.stderr


REPLAY_RACE = textwrap.dedent("""
    import sys
    import rclpy
    from zipmvs_ros.ros.replay import BagReplayer
    from zipmvs_ros.tools.replay import main

    def play(self, executor):
        rclpy.shutdown()
        executor.spin_once(timeout_sec=0.1)

    BagReplayer.play = play
    sys.exit(main([sys.argv[1]]))
""")


def test_replay_stopped_inside_the_spin_loop_exits_cleanly(ros_env: dict[str, str]) -> None:
    bag = Path(__file__).resolve().parents[1] / "bags" / "ground_robot"
    proc = subprocess.run([sys.executable, "-c", REPLAY_RACE, str(bag)], env=ros_env, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr and "stopped" in proc.stderr, proc.stderr
