"""spin_node's stop path: a shutdown that lands inside the executor's loop is a clean stop."""

from __future__ import annotations

import subprocess
import sys
import textwrap

# The executor's spin checks "context ok?" and then builds a wait set; a SIGINT between the two shuts
# the context down and rclpy raises RCLError from the wait set (seen in CI on the README test). The
# script below puts rclpy.shutdown() exactly there and lets rclpy raise what it really raises.
RACE = textwrap.dedent("""
    import sys
    import rclpy
    import rclpy.executors as executors
    from rclpy.node import Node
    from zipmvs_ros.ros.node import spin_node

    def spin(self):
        rclpy.shutdown()
        self.spin_once(timeout_sec=0.1)

    executors.SingleThreadedExecutor.spin = spin
    sys.exit(spin_node(lambda: Node("spin_race_probe"), "spin_race_probe", []))
""")


def test_shutdown_inside_the_spin_loop_exits_cleanly(ros_env: dict[str, str]) -> None:
    proc = subprocess.run([sys.executable, "-c", RACE], env=ros_env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr, proc.stderr
