"""zipmvs_node parameters: defaults, the shipped YAML, validation reasons, descriptors, run-time changes."""
from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import rclpy
import yaml
from rclpy.node import Node
from rclpy.parameter import Parameter

from zipmvs_ros.errors import ConfigError
from zipmvs_ros.ros.params import (DYNAMIC, SPECS, check_overrides, config_from_values, declare_node_parameters, defaults,
                                   descriptor, validate_changes)

REPO = Path(__file__).resolve().parents[1]


def _flatten(tree: dict, prefix: str = "") -> dict:
    out = {}
    for key, value in tree.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(_flatten(value, name + "."))
        else:
            out[name] = value
    return out


@pytest.fixture
def ctx() -> Iterator[rclpy.Context]:
    context = rclpy.Context()
    rclpy.init(context=context)
    yield context
    rclpy.try_shutdown(context=context)


def test_defaults_are_valid() -> None:
    cfg = config_from_values({})
    np.testing.assert_array_equal(cfg.body_T_cam, np.eye(4))
    assert cfg.inference_hw is None and cfg.max_dim is None and cfg.weights is None
    assert cfg.pose_tolerance_ns == 500_000_000
    assert cfg.depth_range.mode == "auto" and cfg.depth_range.depth_min == 0.1 and cfg.image_transport == "raw"


def test_shipped_yaml_lists_every_parameter_with_its_default() -> None:
    tree = yaml.safe_load((REPO / "config" / "zipmvs.yaml").read_text())
    values = _flatten(tree["/**"]["ros__parameters"])
    assert set(values) == {s.name for s in SPECS}
    assert values == defaults()
    config_from_values(values)


def test_extrinsic_and_fixed_size() -> None:
    cfg = config_from_values({"body_T_camera.xyz": [0.1, 0.0, 0.2],
                              "body_T_camera.quat_xyzw": [-0.5, 0.5, -0.5, 0.5],
                              "model.inference_hw": [128, 160], "model.max_dim": 640})
    # Optical z (forward) is body +x, optical x (right) is body -y, optical y (down) is body -z.
    np.testing.assert_allclose(cfg.body_T_cam[:3, :3], [[0, 0, 1], [-1, 0, 0], [0, -1, 0]], atol=1e-12)
    np.testing.assert_allclose(cfg.body_T_cam[:3, 3], [0.1, 0.0, 0.2])
    assert cfg.inference_hw == (128, 160) and cfg.max_dim == 640


@pytest.mark.parametrize("values, needle", [
    ({"pose_type": "TransformStamped"}, "pose_type must be one of"),
    ({"depth.min": 30.0, "depth.max": 10.0}, "depth_min < depth_max"),
    ({"depth.min": -1.0}, "depth.min must be >="),
    ({"depth.max": float("nan")}, "must be finite"),
    ({"views.n_views": 1}, "views.n_views must be >= 2"),
    ({"views.n_views": 3, "views.min_sources": 3}, "min_sources (3) must be <= views.n_views - 1"),
    ({"views.n_views": 9}, "must be <= keyframes.max_size"),
    ({"model.inference_hw": [100, 160]}, "multiples of 8"),
    ({"model.inference_hw": [8, 8]}, "both >= 16"),
    ({"model.inference_hw": [128]}, "needs 2 values"),
    ({"model.device": "tpu"}, "cpu, cuda or cuda:N"),
    ({"model.dtype": "fp16"}, "needs a CUDA device"),
    ({"model.max_memory_mb": 0.0}, "max_memory_mb must be >="),
    ({"body_T_camera.quat_xyzw": [0.0, 0.0, 0.0, 2.0]}, "unit quaternion"),
    ({"body_T_camera.xyz": [0.0, 0.0]}, "needs 3 values"),
    ({"points.stride": 0}, "points.stride must be >= 1"),
    ({"points.stride": 1.5}, "must be an integer"),
    ({"depth.min": "near"}, "must be a number"),
    ({"points.enabled": 1}, "true or false"),
    ({"map.min_consistent": 9}, "map.min_consistent"),
    ({"keyframes.eviction": "random"}, "keyframes.eviction must be one of"),
    ({"nonsense.key": 3}, "unknown zipmvs_node parameters ['nonsense.key']"),
])
def test_bad_values_are_rejected_with_a_reason(values: dict, needle: str) -> None:
    with pytest.raises(ConfigError) as info:
        config_from_values(values)
    assert needle in str(info.value)


def test_descriptors_carry_ranges_choices_and_read_only() -> None:
    by_name = {s.name: s for s in SPECS}
    d = descriptor(by_name["depth.margin"])
    assert d.read_only and d.floating_point_range[0].from_value == 0.0 and d.floating_point_range[0].to_value == 0.99
    d = descriptor(by_name["points.stride"])
    assert not d.read_only and d.integer_range[0].from_value == 1
    assert "PoseStamped" in descriptor(by_name["pose_type"]).additional_constraints
    assert DYNAMIC == {"points.stride", "points.min_confidence"}
    assert all(s.description for s in SPECS)


def test_declare_on_a_node_with_overrides(ctx: rclpy.Context) -> None:
    node = Node("params_probe", context=ctx, parameter_overrides=[
        Parameter("depth.mode", value="fixed"), Parameter("model.inference_hw", value=[64, 80])])
    try:
        cfg = declare_node_parameters(node)
        assert cfg.depth_range.mode == "fixed" and cfg.inference_hw == (64, 80)
        desc = node.describe_parameter("depth.max")
        assert desc.read_only and "largest depth" in desc.description
    finally:
        node.destroy_node()


@pytest.mark.parametrize("override, needle", [
    (Parameter("depth.min", value=3), "write 1.0, not 1"),        # int given for a float
    (Parameter("depth.margin", value=1.5), "out of range"),       # outside the descriptor range
    (Parameter("depth.mode", value="sometimes"), "depth.mode must be one of"),
])
def test_bad_overrides_refuse_the_declaration(ctx: rclpy.Context, override: Parameter, needle: str) -> None:
    node = Node("params_probe_bad", context=ctx, parameter_overrides=[override])
    try:
        with pytest.raises(ConfigError) as info:
            declare_node_parameters(node)
        assert needle in str(info.value)
    finally:
        node.destroy_node()


def test_run_time_changes_are_validated(ctx: rclpy.Context) -> None:
    node = Node("params_probe_dyn", context=ctx)
    try:
        declare_node_parameters(node)
        node.add_on_set_parameters_callback(lambda ps: validate_changes(node, ps)[0])
        ok = node.set_parameters([Parameter("points.stride", value=4)])[0]
        assert ok.successful and node.get_parameter("points.stride").value == 4
        bad = node.set_parameters([Parameter("points.min_confidence", value=1.0)])[0]
        assert not bad.successful and "points.min_confidence" in bad.reason
        frozen = node.set_parameters([Parameter("depth.max", value=50.0)])[0]
        assert not frozen.successful and "read-only" in frozen.reason
        assert node.get_parameter("depth.max").value == 1000.0
    finally:
        node.destroy_node()


def test_node_refuses_bad_parameters_with_exit_status_2(ros_env: dict[str, str]) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "zipmvs_ros.ros.node", "--ros-args", "--params-file",
         str(REPO / "config" / "zipmvs.yaml"), "-p", "depth.min:=30.0", "-p", "depth.max:=10.0"],
        cwd=REPO, env=ros_env, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert "invalid parameters" in proc.stderr and "depth_min < depth_max" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_unknown_overrides_are_refused_with_the_closest_name() -> None:
    check_overrides(["depth.max", "use_sim_time", "qos_overrides./image.subscription.depth"])
    with pytest.raises(ConfigError, match=r"unknown zipmvs_node parameter\(s\) 'depth.mxa' \(did you mean "
                                          r"'depth.max'\?\), 'zzz'; every name is in config/zipmvs.yaml"):
        check_overrides(["depth.mxa", "zzz"])


@pytest.mark.parametrize("extra, needle", [
    (["-p", "depth.mxa:=50.0"], "unknown zipmvs_node parameter(s) 'depth.mxa' (did you mean 'depth.max'?)"),
    (["-p", "model.device:=cuda"], "sees no CUDA device"),
])
def test_node_start_refusals_are_one_line(ros_env: dict[str, str], extra: list[str], needle: str) -> None:
    if "model.device:=cuda" in extra:
        import torch

        if torch.cuda.is_available():
            pytest.skip("this machine has CUDA: model.device:=cuda is valid here")
    proc = subprocess.run(
        [sys.executable, "-m", "zipmvs_ros.ros.node", "--ros-args", "--params-file",
         str(REPO / "config" / "zipmvs.yaml"), *extra], cwd=REPO, env=ros_env, capture_output=True, text=True,
        timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert needle in proc.stderr and "Traceback" not in proc.stderr, proc.stderr
