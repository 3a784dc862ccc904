"""Node parameters generated from the frozen dataclass configs: coverage, descriptors, YAML, errors."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
import yaml
from rcl_interfaces.msg import ParameterType

from deep_speed_ins.ekf.config import EkfConfig, SpeedMode
from deep_speed_ins.errors import ConfigError
from deep_speed_ins.imu.config import ImuStreamConfig
from deep_speed_ins.nodes.parameters import (
    EKF_NODE_SPECS,
    SHARED_PARAMETERS,
    SPEED_NODE_SPECS,
    EkfNodeConfig,
    InputConfig,
    ParamSpec,
    ParamValue,
    SpeedNodeConfig,
    build_config,
    declare_and_read,
    ekf_node_parameters,
    speed_node_parameters,
)
from deep_speed_ins.pipeline.config import EKF_DERIVED_FIELDS

CONFIG = Path(__file__).resolve().parent.parent / "config"


def _names(specs: tuple[ParamSpec, ...]) -> list[str]:
    return [s.name for s in specs]


def _fields(cls: type) -> list[str]:
    return [f.name for f in dataclasses.fields(cls)]


def _defaults(specs: tuple[ParamSpec, ...]) -> dict[str, ParamValue]:
    return {s.name: s.default for s in specs}


def test_every_config_field_is_exactly_one_parameter() -> None:
    speed = _names(SPEED_NODE_SPECS)
    ekf = _names(EKF_NODE_SPECS)
    assert len(speed) == len(set(speed))
    assert len(ekf) == len(set(ekf))
    assert set(speed) == {*_fields(ImuStreamConfig), *_fields(InputConfig), *_fields(SpeedNodeConfig)}
    ekf_fields = [f for f in _fields(EkfConfig) if f not in EKF_DERIVED_FIELDS]
    assert set(ekf) == {
        *_fields(ImuStreamConfig),
        *_fields(InputConfig),
        *ekf_fields,
        *_fields(EkfNodeConfig),
    }
    assert set(SHARED_PARAMETERS) <= set(speed) & set(ekf)


@pytest.mark.parametrize("spec", [*SPEED_NODE_SPECS, *EKF_NODE_SPECS], ids=lambda s: s.name)
def test_descriptor_is_described_typed_ranged_and_read_only(spec: ParamSpec) -> None:
    desc = spec.descriptor()
    assert desc.name == spec.name
    assert desc.read_only
    assert len(desc.description) > 15
    assert "see its docstring" not in desc.description
    assert desc.type == spec.ros_type != ParameterType.PARAMETER_NOT_SET
    default = spec.default
    if desc.type == ParameterType.PARAMETER_DOUBLE:
        assert isinstance(default, float)
        if desc.floating_point_range:
            r = desc.floating_point_range[0]
            assert r.from_value <= default <= r.to_value
    if desc.type == ParameterType.PARAMETER_INTEGER:
        assert isinstance(default, int)
        assert not isinstance(default, bool)
        assert desc.integer_range
        assert desc.integer_range[0].from_value <= default <= desc.integer_range[0].to_value
    if spec.choices:
        assert default in spec.choices
        assert desc.additional_constraints == "one of: " + ", ".join(spec.choices)


def test_choices_come_from_the_core_enum() -> None:
    speed_mode = next(s for s in EKF_NODE_SPECS if s.name == "speed_mode")
    assert speed_mode.choices == tuple(m.value for m in SpeedMode)
    assert speed_mode.ros_type == ParameterType.PARAMETER_STRING


def test_defaults_build_the_dataclass_defaults() -> None:
    speed = speed_node_parameters(_defaults(SPEED_NODE_SPECS))
    assert speed.stream == ImuStreamConfig(max_stream_lag_s=1.0)  # the live-node override
    assert speed.inputs == InputConfig()
    assert speed.node == SpeedNodeConfig()
    ekf = ekf_node_parameters(_defaults(EKF_NODE_SPECS))
    assert ekf.ekf == EkfConfig()
    assert ekf.node == EkfNodeConfig()


def test_ekf_window_rate_and_clone_interval_follow_the_shared_parameters() -> None:
    values = {**_defaults(EKF_NODE_SPECS), "rate_hz": 200.0, "window_s": 3.0, "hop_s": 0.25}
    params = ekf_node_parameters(values)
    assert (params.ekf.rate_hz, params.ekf.window_s, params.ekf.clone_interval_s) == (200.0, 3.0, 0.25)
    assert params.stream.window_ns == params.ekf.window_ns


def test_optional_field_maps_its_none_value() -> None:
    values = {**_defaults(SPEED_NODE_SPECS), "max_stream_lag_s": 0.0}
    assert speed_node_parameters(values).stream.max_stream_lag_s is None


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"hop_s": 3.0}, "invalid parameters: ImuStreamConfig.hop_s=3.0 must not exceed window_s=2.0"),
        ({"window_s": 2.005}, "is not a whole number of grid samples"),
        ({"accel_units": "furlongs"}, "accel_units must be 'mps2' or 'g'"),
        ({"input_mode": "usb"}, "input_mode must be one of imu, split, got 'usb'"),
        ({"device_to_body_rpy_rad": [0.0, 1.0]}, "device_to_body_rpy_rad must hold 3 angles"),
    ],
)
def test_invalid_values_are_one_line_config_errors(change: dict[str, ParamValue], message: str) -> None:
    values = {**_defaults(SPEED_NODE_SPECS), **change}
    with pytest.raises(ConfigError) as err:
        speed_node_parameters(values)
    text = str(err.value)
    assert message in text
    assert "\n" not in text


def test_ekf_node_config_errors() -> None:
    for change, message in (
        ({"speed_mode": "fast"}, "speed_mode must be one of cnn, constant, none"),
        ({"odom_frame_id": "/odom"}, "odom_frame_id must be a non-empty frame name"),
        ({"speed_timeout_s": 0.0}, "speed_timeout_s must be a number in [0.1, 60]"),
    ):
        with pytest.raises(ConfigError, match="invalid parameters"):
            ekf_node_parameters({**_defaults(EKF_NODE_SPECS), **change})
        with pytest.raises(ConfigError) as err:
            ekf_node_parameters({**_defaults(EKF_NODE_SPECS), **change})
        assert message in str(err.value)


def test_device_to_body_rotation() -> None:
    assert InputConfig().device_to_body_matrix() is None
    rot = InputConfig(device_to_body_rpy_rad=(0.0, 0.0, math.pi / 2)).device_to_body_matrix()
    assert rot is not None
    np.testing.assert_allclose(rot @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-15)


def _yaml_params(path: Path) -> dict[str, dict[str, object]]:
    doc = yaml.safe_load(path.read_text())
    return {node: body["ros__parameters"] for node, body in doc.items()}


@pytest.mark.parametrize(
    ("filename", "specs"),
    [
        ("deep_speed_ins.yaml", SPEED_NODE_SPECS),
        ("deep_speed_ins.yaml", EKF_NODE_SPECS),
        ("speed_node.yaml", SPEED_NODE_SPECS),
        ("ekf_node.yaml", EKF_NODE_SPECS),
    ],
)
def test_shipped_yaml_keys_are_parameters_with_their_defaults_and_types(
    filename: str, specs: tuple[ParamSpec, ...]
) -> None:
    sections = _yaml_params(CONFIG / filename)
    by_name = {s.name: s for s in specs}
    for values in sections.values():
        for key, value in values.items():
            assert key in by_name, f"{filename}: {key} is not a parameter"
            default = by_name[key].default
            assert type(value) is type(default), f"{filename}: {key} is {type(value).__name__}"
            assert value == default, f"{filename}: {key} = {value!r}, code default {default!r}"


def test_shared_file_holds_the_shared_parameters_for_every_node() -> None:
    sections = _yaml_params(CONFIG / "deep_speed_ins.yaml")
    assert list(sections) == ["/**"]
    assert set(SHARED_PARAMETERS) <= set(sections["/**"])
    assert set(_yaml_params(CONFIG / "speed_node.yaml")) == {"speed_node"}
    assert set(_yaml_params(CONFIG / "ekf_node.yaml")) == {"ekf_node"}


@pytest.mark.dds
def test_declared_on_a_node_with_overrides_and_rejected_when_out_of_range() -> None:
    import rclpy
    from rclpy.context import Context
    from rclpy.parameter import Parameter
    from rclpy.signals import SignalHandlerOptions
    from rclpy.utilities import try_shutdown

    context = Context()
    rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO)
    try:
        node = rclpy.create_node(
            "param_probe",
            context=context,
            parameter_overrides=[Parameter("hop_s", value=0.25), Parameter("speed_mode", value="none")],  # type: ignore[no-untyped-call]
        )
        values = declare_and_read(node, EKF_NODE_SPECS)
        assert values["hop_s"] == 0.25
        assert values["speed_mode"] == "none"
        assert values["rate_hz"] == 100.0
        desc = node.describe_parameter("max_gap_s")
        assert desc.read_only
        assert desc.floating_point_range[0].to_value == 10.0
        assert ekf_node_parameters(values).ekf.speed_mode is SpeedMode.NONE
        node.destroy_node()  # type: ignore[no-untyped-call]
        for bad, message in (
            (Parameter("max_gap_s", value=20.0), "parameter max_gap_s must be within [0.0005, 10], got 20.0"),  # type: ignore[no-untyped-call]
            (
                Parameter("imu_queue_depth", value=0),  # type: ignore[no-untyped-call]
                "parameter imu_queue_depth must be within [1, 10000], got 0",
            ),
            (Parameter("rate_hz", value=100), "parameter rate_hz must be a double"),  # type: ignore[no-untyped-call]
            (Parameter("publish_tf", value="yes"), "parameter publish_tf must be a bool"),  # type: ignore[no-untyped-call]
        ):
            probe = rclpy.create_node("param_probe_bad", context=context, parameter_overrides=[bad])
            with pytest.raises(ConfigError) as err:
                declare_and_read(probe, EKF_NODE_SPECS)
            assert message in str(err.value)
            probe.destroy_node()  # type: ignore[no-untyped-call]
    finally:
        try_shutdown(context=context)


def test_build_config_ignores_unrelated_values() -> None:
    cfg = build_config(SpeedNodeConfig, {"num_threads": 2, "rate_hz": 100.0})
    assert cfg == SpeedNodeConfig(num_threads=2)
