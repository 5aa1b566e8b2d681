"""Start zipmvs_node on a robot: ``ros2 launch zipmvs_ros zipmvs.launch.py [arg:=value ...]``.

Arguments (``ros2 launch zipmvs_ros zipmvs.launch.py --show-args`` lists them):

* ``params_file``: parameters (default: the installed ``share/zipmvs_ros/config/zipmvs.yaml``);
* ``image``, ``camera_info``, ``pose``: the camera topics the node's inputs are remapped to;
* ``image_transport``: ``raw`` or ``compressed`` (then ``<image>/compressed`` is read);
* ``device``: torch device (``cpu``, ``cuda``, ``cuda:1``);
* ``use_sim_time``: follow ``/clock`` (bag replay);
* ``lifecycle``: start the managed node (``zipmvs_lifecycle_node``) instead of the plain one;
* ``autostart``: with ``lifecycle``, configure and activate it right away (otherwise a lifecycle
  manager, e.g. Nav2's, drives it through ``<node>/change_state``);
* ``namespace``, ``node_name``.

This file is installed to ``share/zipmvs_ros/launch`` by ``colcon build`` (setup.py data_files).
The ``launch`` packages are not on PyPI, so the test suite checks that it parses and declares its
arguments, but it has not been run in this repository's CI (see docs/node.md).
"""
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, EmitEvent, RegisterEventHandler
from launch.conditions import IfCondition, UnlessCondition
from launch.events import matches_action
from launch.substitutions import AndSubstitution, LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import LifecycleNode, Node
from launch_ros.event_handlers import OnStateTransition
from launch_ros.events.lifecycle import ChangeState
from launch_ros.substitutions import FindPackageShare
from lifecycle_msgs.msg import Transition

ARGUMENTS = (
    ("params_file", PathJoinSubstitution([FindPackageShare("zipmvs_ros"), "config", "zipmvs.yaml"]),
     "parameters file of the node"),
    ("image", "/camera/image_raw", "camera image topic (sensor_msgs/Image, or the base of <image>/compressed)"),
    ("camera_info", "/camera/camera_info", "sensor_msgs/CameraInfo topic"),
    ("pose", "/camera/pose", "pose topic (type: the pose_type parameter)"),
    ("image_transport", "raw", "raw or compressed"),
    ("device", "cpu", "torch device: cpu, cuda, cuda:N"),
    ("use_sim_time", "false", "follow /clock (bag replay)"),
    ("lifecycle", "false", "start the managed (lifecycle) node"),
    ("autostart", "true", "lifecycle only: configure and activate at start"),
    ("namespace", "", "node namespace"),
    ("node_name", "zipmvs_node", "node name"),
)


def generate_launch_description() -> LaunchDescription:
    """The launch description: the arguments, then the plain or the lifecycle node."""
    args = [DeclareLaunchArgument(name, default_value=default, description=text) for name, default, text in ARGUMENTS]
    cfg = {name: LaunchConfiguration(name) for name, _, _ in ARGUMENTS}
    common = dict(
        package="zipmvs_ros", name=cfg["node_name"], namespace=cfg["namespace"], output="screen",
        parameters=[cfg["params_file"], {"model.device": cfg["device"], "use_sim_time": cfg["use_sim_time"],
                                         "image.transport": cfg["image_transport"]}],
        remappings=[("image", cfg["image"]), ("camera_info", cfg["camera_info"]), ("pose", cfg["pose"])],
    )
    plain = Node(executable="zipmvs_node", condition=UnlessCondition(cfg["lifecycle"]), **common)
    managed = LifecycleNode(executable="zipmvs_lifecycle_node", condition=IfCondition(cfg["lifecycle"]), **common)
    autostart = IfCondition(AndSubstitution(cfg["lifecycle"], cfg["autostart"]))
    configure = EmitEvent(event=ChangeState(lifecycle_node_matcher=matches_action(managed),
                                            transition_id=Transition.TRANSITION_CONFIGURE), condition=autostart)
    activate = RegisterEventHandler(OnStateTransition(
        target_lifecycle_node=managed, start_state="configuring", goal_state="inactive",
        entities=[EmitEvent(event=ChangeState(lifecycle_node_matcher=matches_action(managed),
                                              transition_id=Transition.TRANSITION_ACTIVATE))]),
        condition=autostart)
    return LaunchDescription([*args, plain, managed, activate, configure])
