"""zipmvs_lifecycle_node driven through the lifecycle_msgs services, on a PoseWithCovarianceStamped bag;
and launch/zipmvs.launch.py checked statically (the `launch` packages are not on PyPI).

unconfigured (no publishers, no subscriptions) -> configure (weights + memory plan; publishers, no
inputs) -> activate (inputs subscribed, a replayed bag gives depth) -> deactivate (inputs and timers
gone) -> activate again (depth again) -> deactivate -> cleanup (publishers gone) -> shutdown; exit 0.
A memory budget nothing fits makes configure fail and leaves the node unconfigured.
"""
from __future__ import annotations

import ast
import re
from collections.abc import Iterator
from pathlib import Path

import pytest
import rclpy
from lifecycle_msgs.msg import State, Transition
from lifecycle_msgs.srv import ChangeState, GetState

from zipmvs_ros.data.bags import read_frames, write_sequence
from ros_helpers import OutputProbe, replay, start_node, stop_node

REPO = Path(__file__).resolve().parents[1]
NAME = "/managed/zipmvs_node"
START_TIMEOUT_S = 60.0
CONFIGURE_TIMEOUT_S = 120.0  # torch import + weights on a loaded 2-core machine


@pytest.fixture(scope="module")
def cov_bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    frames = read_frames(REPO / "bags" / "ground_robot")[:10]
    return write_sequence(tmp_path_factory.mktemp("cov") / "bag", frames, pose_type="PoseWithCovarianceStamped")


@pytest.fixture(scope="module")
def ctx() -> Iterator[rclpy.Context]:
    context = rclpy.Context()
    rclpy.init(context=context)
    yield context
    rclpy.try_shutdown(context=context)


def _call(probe: OutputProbe, client: rclpy.client.Client, request: object, timeout_s: float) -> object:
    assert probe.spin_until(lambda: client.service_is_ready(), START_TIMEOUT_S), f"{client.srv_name} never came"
    future = client.call_async(request)
    assert probe.spin_until(future.done, timeout_s), f"{client.srv_name} did not answer"
    return future.result()


def test_lifecycle_transitions_through_the_services(cov_bag: Path, ctx: rclpy.Context, tmp_path: Path) -> None:
    log_path = tmp_path / "node.log"
    proc = start_node(["--ros-args", "-r", "__ns:=/managed", "--params-file", str(REPO / "config" / "zipmvs.yaml"),
                       "-r", "image:=/camera/image_raw", "-r", "camera_info:=/camera/camera_info",
                       "-r", "pose:=/camera/pose", "-p", "pose_type:=PoseWithCovarianceStamped",
                       "-p", "model.inference_hw:=[64,80]", "-p", "diagnostics.period_s:=0.2",
                       # reliable inputs: a best-effort reader drops what comes before it has matched the
                       # replay's writers (1 of 10 frames now and then), and the counts below are exact
                       "-p", "input_qos.reliability:=reliable",
                       "-p", "use_sim_time:=true"], log_path, module="zipmvs_ros.ros.node_lifecycle")
    probe = OutputProbe(ctx, "/managed", name="lifecycle_probe")
    node = probe.node
    change = node.create_client(ChangeState, f"{NAME}/change_state")
    get = node.create_client(GetState, f"{NAME}/get_state")

    def state() -> int:
        return _call(probe, get, GetState.Request(), 10.0).current_state.id  # type: ignore[attr-defined]

    def transition(tid: int, timeout_s: float = 30.0) -> bool:
        req = ChangeState.Request()
        req.transition = Transition(id=tid)
        return bool(_call(probe, change, req, timeout_s).success)  # type: ignore[attr-defined]

    def publishers(topic: str) -> int:
        return len(node.get_publishers_info_by_topic(topic))

    def subscribers(topic: str) -> int:
        return len(node.get_subscriptions_info_by_topic(topic))

    try:
        assert state() == State.PRIMARY_STATE_UNCONFIGURED
        assert publishers("/managed/depth") == 0 and subscribers("/camera/pose") == 0
        assert transition(Transition.TRANSITION_CONFIGURE, CONFIGURE_TIMEOUT_S), log_path.read_text()[-3000:]
        assert state() == State.PRIMARY_STATE_INACTIVE
        assert probe.spin_until(lambda: publishers("/managed/depth") == 1, 10.0)
        assert subscribers("/camera/image_raw") == 0  # inactive: no inputs
        assert transition(Transition.TRANSITION_ACTIVATE)
        assert state() == State.PRIMARY_STATE_ACTIVE
        assert probe.spin_until(lambda: subscribers("/camera/pose") == 1 and bool(probe.values()), 10.0)
        replay(probe, cov_bag)
        assert probe.spin_until(lambda: len(probe.depth) >= 1 and probe.values().get("worker_busy") == "False", 60.0), \
            log_path.read_text()[-3000:]
        got = len(probe.depth)
        # The diagnostics that said the worker is idle may predate the last pose's callback.
        assert probe.spin_until(lambda: probe.counter("poses") == 10, 10.0), probe.values()
        assert probe.counter("rejected_pose") == 0

        assert transition(Transition.TRANSITION_DEACTIVATE)
        assert state() == State.PRIMARY_STATE_INACTIVE
        assert probe.spin_until(lambda: subscribers("/camera/pose") == 0 and subscribers("/camera/image_raw") == 0,
                                10.0)
        n_diag = len(probe.diagnostics)
        probe.spin_until(lambda: False, 1.0)
        assert len(probe.diagnostics) == n_diag  # no timers while inactive
        assert transition(Transition.TRANSITION_ACTIVATE)  # again: a fresh worker, buffers empty
        assert probe.spin_until(lambda: subscribers("/camera/pose") == 1, 10.0)
        replay(probe, cov_bag)
        assert probe.spin_until(lambda: len(probe.depth) > got, 60.0), log_path.read_text()[-3000:]
        assert transition(Transition.TRANSITION_DEACTIVATE)
        assert transition(Transition.TRANSITION_CLEANUP)
        assert state() == State.PRIMARY_STATE_UNCONFIGURED
        assert probe.spin_until(lambda: publishers("/managed/depth") == 0, 10.0)
        assert transition(Transition.TRANSITION_UNCONFIGURED_SHUTDOWN)
        assert state() == State.PRIMARY_STATE_FINALIZED
    finally:
        probe.close()
        status = stop_node(proc)
    log = log_path.read_text(errors="replace")
    assert status == 0 and "Traceback" not in log, log[-3000:]
    assert "deactivated: inputs unsubscribed, inference thread stopped" in log and "cleaned up" in log


def test_lifecycle_configure_fails_cleanly_when_nothing_fits_the_memory_budget(ctx: rclpy.Context,
                                                                                tmp_path: Path) -> None:
    log_path = tmp_path / "node.log"
    proc = start_node(["--ros-args", "-r", "__ns:=/badcfg", "-p", "model.max_memory_mb:=1.0"], log_path,
                      module="zipmvs_ros.ros.node_lifecycle")
    probe = OutputProbe(ctx, "/badcfg", name="badcfg_probe")
    change = probe.node.create_client(ChangeState, "/badcfg/zipmvs_node/change_state")
    get = probe.node.create_client(GetState, "/badcfg/zipmvs_node/get_state")
    try:
        req = ChangeState.Request()
        req.transition = Transition(id=Transition.TRANSITION_CONFIGURE)
        assert not _call(probe, change, req, CONFIGURE_TIMEOUT_S).success  # type: ignore[attr-defined]
        state = _call(probe, get, GetState.Request(), 10.0).current_state.id  # type: ignore[attr-defined]
        assert state == State.PRIMARY_STATE_UNCONFIGURED
        assert len(probe.node.get_publishers_info_by_topic("/badcfg/depth")) == 0
    finally:
        probe.close()
        status = stop_node(proc)
    log = log_path.read_text(errors="replace")
    assert status == 0 and "configure failed: max_memory_mb=1 is too small" in log and "Traceback" not in log, \
        log[-3000:]


# ------------------------------------------------------------------------------------------ launch file


LAUNCH = REPO / "launch" / "zipmvs.launch.py"


def test_launch_file_parses_declares_its_arguments_and_is_installed() -> None:
    source = LAUNCH.read_text()
    tree = ast.parse(source, filename=str(LAUNCH))
    compile(tree, str(LAUNCH), "exec")
    assert any(isinstance(n, ast.FunctionDef) and n.name == "generate_launch_description" for n in tree.body)
    table = next(n for n in tree.body if isinstance(n, ast.Assign) and getattr(n.targets[0], "id", "") == "ARGUMENTS")
    names = [elt.elts[0].value for elt in table.value.elts]  # type: ignore[attr-defined]
    assert {"params_file", "image", "camera_info", "pose", "image_transport", "device", "use_sim_time",
            "lifecycle", "autostart"} <= set(names)
    assert "DeclareLaunchArgument(name" in source and "ARGUMENTS" in source
    # The parameters it sets exist; the executables it starts are console scripts of the package.
    from zipmvs_ros.ros.params import SPEC_BY_NAME

    for param in re.findall(r'"([a-z_]+\.[a-z_]+)": cfg\[', source):
        assert param in SPEC_BY_NAME, param
    setup = (REPO / "setup.py").read_text()
    for exe in re.findall(r'executable="([a-z_]+)"', source):
        assert f'"{exe} = zipmvs_ros.' in setup, exe
    assert '(f"share/{PACKAGE}/launch", glob("launch/*.launch.py"))' in setup
    package = (REPO / "package.xml").read_text()
    assert all(f"<exec_depend>{d}</exec_depend>" in package for d in ("launch", "launch_ros", "lifecycle_msgs"))
