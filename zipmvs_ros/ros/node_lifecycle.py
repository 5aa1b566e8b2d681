"""``zipmvs_lifecycle_node``: the managed (lifecycle) variant of ``zipmvs_node``, as Nav2 and Space ROS run nodes.

Same parameters, topics and behaviour as :class:`zipmvs_ros.ros.node.ZipMVSNode`, driven by the
standard lifecycle services (``<node>/change_state``, ``<node>/get_state``; ``lifecycle_msgs``):

* construction (unconfigured): parameters are declared and validated (a bad value stops the start,
  exit status 2);
* ``configure``: loads the weights and checks the memory plan (FAILURE, logged, when the budget or
  the device cannot work: the node stays unconfigured), creates the publishers;
* ``activate``: subscribes to the inputs, starts the timers (housekeeping, /diagnostics) and the
  inference thread;
* ``deactivate``: unsubscribes, stops the timers and the inference thread (waiting for the inference
  in progress), forgets buffered frames and keyframes;
* ``cleanup``: destroys the publishers and releases the network;
* ``shutdown``: whatever of the above is still up.
"""
from __future__ import annotations

import sys

from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn

from zipmvs_ros.errors import ZipMVSError
from zipmvs_ros.ros.node import NODE_NAME, ZipMVSBase, spin_node


class ZipMVSLifecycleNode(ZipMVSBase, LifecycleNode):
    """The managed node (see the module docstring). Raises ConfigError from ``__init__`` on bad parameters.

    Args:
        node_name: ROS node name.
        **kwargs: passed to rclpy's LifecycleNode (e.g. ``parameter_overrides``, ``context``).
    """

    def __init__(self, node_name: str = NODE_NAME, **kwargs: object) -> None:
        LifecycleNode.__init__(self, node_name, **kwargs)  # type: ignore[arg-type]
        try:
            self._setup()
        except BaseException:
            self.destroy_node()
            raise
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self._active = False

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            self._configure()
        except (ZipMVSError, RuntimeError) as err:  # RuntimeError: torch device / CUDA failures
            self.get_logger().error(f"configure failed: {err}")
            self._cleanup()
            return TransitionCallbackReturn.FAILURE
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._activate()
        self._active = True
        return super().on_activate(state)

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._deactivate()
        self._active = False
        self.get_logger().info("deactivated: inputs unsubscribed, inference thread stopped")
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._cleanup()
        self.get_logger().info("cleaned up: publishers destroyed, network released")
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        if self._active:
            self._deactivate()
            self._active = False
        self._cleanup()
        return TransitionCallbackReturn.SUCCESS


def main(argv: list[str] | None = None) -> int:
    """Console script ``zipmvs-lifecycle-node`` / ``zipmvs_lifecycle_node`` (see :func:`spin_node`)."""
    return spin_node(ZipMVSLifecycleNode, "zipmvs_lifecycle_node", argv)


if __name__ == "__main__":
    sys.exit(main())
