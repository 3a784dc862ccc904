"""Node parameters, generated in one place from the frozen dataclass configs.

Every ROS parameter of ``speed_node`` and ``ekf_node`` is a field of a frozen, validated dataclass:

* :class:`~deep_speed_ins.imu.stream.ImuStreamConfig` (both nodes; ``rate_hz``, ``window_s``, ``hop_s``,
  ``max_gap_s`` are the SHARED parameters of ``config/deep_speed_ins.yaml``),
* :class:`InputConfig` (both nodes: input topics, message types, device-to-body rotation, diagnostics),
* :class:`SpeedNodeConfig` (``speed_node``: model file, threads, backlog),
* :class:`~deep_speed_ins.ekf.filter.EkfConfig` (``ekf_node``; ``rate_hz`` and ``window_s`` come from the
  shared parameters and ``clone_interval_s`` is ``hop_s``, so they are not separate parameters:
  :data:`~deep_speed_ins.pipeline.config.EKF_DERIVED_FIELDS`, the derivation replay and evaluation use),
* :class:`EkfNodeConfig` (``ekf_node``: frames, publishing, TF, speed timeout).

:func:`specs_for` turns a dataclass into :class:`ParamSpec` s (name, ROS type, default, description,
range, choices); :meth:`ParamSpec.descriptor` gives the ``rcl_interfaces/ParameterDescriptor``.
Descriptions and ranges come from the field's ``metadata`` (this module's dataclasses) or from
:data:`CORE_FIELD_DOCS` (the core's dataclasses, which stay free of ROS concerns). All parameters are
read-only: the nodes build their pipeline once at start-up.

:func:`declare_and_read` declares a spec list on a node and returns the values, and the
``*_parameters`` functions build the validated configs from them. Any bad value (wrong type, out of
range, rejected by a dataclass ``__post_init__``) raises :class:`~deep_speed_ins.errors.ConfigError`
with a one-line message; the nodes print it and exit non-zero.

This module imports neither torch nor the inference code (``ekf_node`` must not load torch).
"""

from __future__ import annotations

import dataclasses
import enum
import math
import re
import types
import typing
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Union

import numpy as np
from numpy.typing import NDArray
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType

from deep_speed_ins.ekf.config import EkfConfig
from deep_speed_ins.errors import ConfigError
from deep_speed_ins.geometry import quat_from_euler_rpy, quat_to_rotmat
from deep_speed_ins.imu.config import ImuStreamConfig
from deep_speed_ins.pipeline.config import EKF_DERIVED_FIELDS, NODE_STREAM_OVERRIDES, ekf_fields_from_stream

if TYPE_CHECKING:
    from rclpy.node import Node

__all__ = [
    "CORE_FIELD_DOCS",
    "EKF_NODE_SPECS",
    "SHARED_PARAMETERS",
    "SPEED_NODE_SPECS",
    "EkfNodeConfig",
    "EkfNodeParameters",
    "FieldDoc",
    "InputConfig",
    "ParamSpec",
    "ParamValue",
    "SpeedNodeConfig",
    "SpeedNodeParameters",
    "build_config",
    "declare_and_read",
    "ekf_node_parameters",
    "specs_for",
    "speed_node_parameters",
]

ParamValue = bool | int | float | str | list[float]
FloatArray = NDArray[np.float64]

SHARED_PARAMETERS: tuple[str, ...] = ("rate_hz", "window_s", "hop_s", "max_gap_s")
"""Parameters both nodes read from ``config/deep_speed_ins.yaml`` (they define every window boundary)."""


@dataclass(frozen=True)
class FieldDoc:
    """Description and optional inclusive range of one config field, for its ParameterDescriptor."""

    description: str
    min_value: float | None = None
    max_value: float | None = None
    none_when: float | None = None
    """For an ``X | None`` field: the parameter value that stands for None."""
    choices: tuple[str, ...] = ()
    """For a string field: the accepted values (listed in the descriptor)."""


def _doc(
    description: str, lo: float | None = None, hi: float | None = None, choices: tuple[str, ...] = ()
) -> dict[str, Any]:
    return {"doc": FieldDoc(description, lo, hi, choices=choices)}


_INPUT_MODES = ("imu", "split")
_ACCEL_TYPES = ("accel_stamped", "vector3_stamped")
_GYRO_TYPES = ("twist_stamped", "vector3_stamped")


def _choice(name: str, value: str, choices: Sequence[str]) -> None:
    if value not in choices:
        raise ConfigError(f"{name} must be one of {', '.join(choices)}, got {value!r}")


def _number(name: str, value: float, lo: float, hi: float) -> None:
    if (
        isinstance(value, bool)
        or not isinstance(value, (int, float))
        or not (math.isfinite(value) and lo <= value <= hi)
    ):
        raise ConfigError(f"{name} must be a number in [{lo:g}, {hi:g}], got {value!r}")


@dataclass(frozen=True)
class InputConfig:
    """How a node receives the IMU (both nodes read the same values)."""

    input_mode: str = field(
        default="imu",
        metadata=_doc(
            "imu: one sensor_msgs/Imu topic 'imu'; split: separate accelerometer 'accel' and gyroscope "
            "'gyro' topics (phone bridges), merged by the IMU stream core",
            choices=_INPUT_MODES,
        ),
    )
    accel_msg_type: str = field(
        default="accel_stamped",
        metadata=_doc(
            "message type of the split 'accel' topic: accel_stamped (accel.linear) or vector3_stamped",
            choices=_ACCEL_TYPES,
        ),
    )
    gyro_msg_type: str = field(
        default="twist_stamped",
        metadata=_doc(
            "message type of the split 'gyro' topic: twist_stamped (twist.angular) or vector3_stamped",
            choices=_GYRO_TYPES,
        ),
    )
    device_to_body_rpy_rad: tuple[float, float, float] = field(
        default=(0.0, 0.0, 0.0),
        metadata=_doc(
            "fixed rotation R_bd (roll, pitch, yaw in rad, R = Rz(yaw) Ry(pitch) Rx(roll)) applied to "
            "every gyro and accelerometer vector: v_body = R_bd v_device",
            -2.0 * math.pi,
            2.0 * math.pi,
        ),
    )
    # 20 s at 100 Hz: an INS must not lose samples, so a node starved by a busy machine catches up
    # instead (200, 2 s, overflowed at 100 Hz under load: 27 of 6000 lost in test_faults_load.py).
    imu_queue_depth: int = field(
        default=2000,
        metadata=_doc(
            "subscription queue depth of the IMU topics (SensorDataQoS, best effort); messages it "
            "overflows are counted in the diagnostics as imu_missing",
            1,
            10000,
        ),
    )
    no_input_timeout_s: float = field(
        default=1.0,
        metadata=_doc("wall time without any IMU message before diagnostics report 'no input'", 0.05, 60.0),
    )
    diagnostics_period_s: float = field(
        default=1.0,
        metadata=_doc("period of /diagnostics (steady clock; stamped with the node clock)", 0.05, 60.0),
    )

    def __post_init__(self) -> None:
        _choice("input_mode", self.input_mode, _INPUT_MODES)
        _choice("accel_msg_type", self.accel_msg_type, _ACCEL_TYPES)
        _choice("gyro_msg_type", self.gyro_msg_type, _GYRO_TYPES)
        rpy = tuple(self.device_to_body_rpy_rad)
        if len(rpy) != 3:
            raise ConfigError(f"device_to_body_rpy_rad must hold 3 angles (roll, pitch, yaw), got {len(rpy)}")
        for angle in rpy:
            _number("device_to_body_rpy_rad", angle, -2.0 * math.pi, 2.0 * math.pi)
        object.__setattr__(self, "device_to_body_rpy_rad", tuple(float(a) for a in rpy))
        if isinstance(self.imu_queue_depth, bool) or not isinstance(self.imu_queue_depth, int):
            raise ConfigError(f"imu_queue_depth must be an int, got {self.imu_queue_depth!r}")
        _number("imu_queue_depth", self.imu_queue_depth, 1, 10000)
        _number("no_input_timeout_s", self.no_input_timeout_s, 0.05, 60.0)
        _number("diagnostics_period_s", self.diagnostics_period_s, 0.05, 60.0)

    def device_to_body_matrix(self) -> FloatArray | None:
        """``R_bd`` (3, 3) of ``device_to_body_rpy_rad``, or None for the identity (nothing to rotate)."""
        roll, pitch, yaw = self.device_to_body_rpy_rad
        if roll == 0.0 and pitch == 0.0 and yaw == 0.0:
            return None
        return quat_to_rotmat(quat_from_euler_rpy(roll, pitch, yaw))


@dataclass(frozen=True)
class SpeedNodeConfig:
    """``speed_node`` settings beyond the stream and input."""

    model_path: str = field(
        default="", metadata=_doc("speed model file (.safetensors); empty: the shipped default model")
    )
    num_threads: int = field(
        default=1, metadata=_doc("BLAS threads for the network's matrix products", 1, 64)
    )
    max_pending_windows: int = field(
        default=8,
        metadata=_doc(
            "windows waiting for inference at most; when inference falls behind the oldest are dropped "
            "and counted",
            1,
            1000,
        ),
    )
    use_barometer: bool = field(
        default=True,
        metadata=_doc(
            "when the model file carries a barometer correction: subscribe 'pressure' "
            "(sensor_msgs/FluidPressure, Pa) and correct the speeds of the windows it shows climbing"
        ),
    )

    def __post_init__(self) -> None:
        if not isinstance(self.use_barometer, bool):
            raise ConfigError(f"use_barometer must be a bool, got {self.use_barometer!r}")
        if not isinstance(self.model_path, str):
            raise ConfigError(f"model_path must be a string, got {self.model_path!r}")
        for name in ("num_threads", "max_pending_windows"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int):
                raise ConfigError(f"{name} must be an int, got {value!r}")
        _number("num_threads", self.num_threads, 1, 64)
        _number("max_pending_windows", self.max_pending_windows, 1, 1000)


@dataclass(frozen=True)
class EkfNodeConfig:
    """``ekf_node`` settings beyond the stream, input and filter."""

    odom_frame_id: str = field(default="odom", metadata=_doc("header.frame_id of odom (and the TF parent)"))
    base_frame_id: str = field(
        default="base_link", metadata=_doc("child_frame_id of odom (and the TF child): the body frame")
    )
    publish_rate_hz: float = field(
        default=0.0,
        metadata=_doc(
            "odom rate; 0: one message per IMU grid sample, else the grid decimated to this", 0.0, 2000.0
        ),
    )
    publish_tf: bool = field(
        default=False,
        metadata=_doc("broadcast odom -> base_link on /tf (needs tf2_ros, absent on the pip path)"),
    )
    speed_timeout_s: float = field(
        default=2.0,
        metadata=_doc(
            "speed_mode cnn: IMU time without a new speed after which the constant pseudo-speed is used "
            "(degraded, reported in diagnostics) until speeds resume",
            0.1,
            60.0,
        ),
    )

    def __post_init__(self) -> None:
        for name in ("odom_frame_id", "base_frame_id"):
            value = getattr(self, name)
            if not isinstance(value, str) or not value or value.startswith("/") or " " in value:
                raise ConfigError(
                    f"{name} must be a non-empty frame name without '/' prefix or spaces, got {value!r}"
                )
        if self.odom_frame_id == self.base_frame_id:
            raise ConfigError(f"odom_frame_id and base_frame_id must differ, both are {self.odom_frame_id!r}")
        _number("publish_rate_hz", self.publish_rate_hz, 0.0, 2000.0)
        if not isinstance(self.publish_tf, bool):
            raise ConfigError(f"publish_tf must be a bool, got {self.publish_tf!r}")
        _number("speed_timeout_s", self.speed_timeout_s, 0.1, 60.0)


CORE_FIELD_DOCS: Mapping[str, FieldDoc] = {
    # ImuStreamConfig
    "rate_hz": FieldDoc("SHARED: IMU grid rate; 1e9/rate_hz must be whole nanoseconds", 20.0, 2000.0),
    "window_s": FieldDoc("SHARED: CNN window length; the model's window must match", 0.1, 30.0),
    "hop_s": FieldDoc("SHARED: time between window ends (= speed rate and EKF clone interval)", 0.01, 30.0),
    "max_gap_s": FieldDoc("SHARED: longest input spacing interpolated across; longer is a gap", 0.0005, 10.0),
    "accel_units": FieldDoc("unit of the incoming accelerometer (m/s^2 or g)", choices=("mps2", "g")),
    "gyro_units": FieldDoc(
        "unit of the incoming gyroscope (rad/s, as REP 103 says, or deg/s)", choices=("rad_s", "deg_s")
    ),
    "standard_gravity_mps2": FieldDoc("g used to convert accel_units g to m/s^2", 9.0, 10.5),
    "backward_jump_reset_s": FieldDoc(
        "a stamp this far behind the last one is a clock reset (looped bag): buffers and filter are reset",
        0.001,
        3600.0,
    ),
    "accel_saturation_mps2": FieldDoc(
        "accelerometer clip level in m/s^2 (any accel_units): a sample with a component at or beyond it "
        "is rejected as saturated; default just below 16 g",
        1.0,
        1.0e4,
    ),
    "gyro_saturation_rad_s": FieldDoc(
        "gyroscope clip level: a sample with a component at or beyond it is rejected as saturated; "
        "default just below 2000 deg/s",
        0.1,
        1.0e3,
    ),
    "max_stream_lag_s": FieldDoc(
        "split topics: how far one stream may lag the other before grid samples are given up; 0: unbounded",
        0.0,
        3600.0,
        none_when=0.0,
    ),
    # EkfConfig
    "gravity_mps2": FieldDoc("gravity magnitude of the navigation model", 9.0, 10.5),
    "speed_mode": FieldDoc(
        "speed constraint: cnn (speed topic), velocity (velocity topic), constant (pseudo-speed) "
        "or none (pure INS)"
    ),
    "constant_speed_mps": FieldDoc("pseudo-speed of speed_mode constant and of the cnn fallback", 0.0, 10.0),
    "constant_speed_sigma_mps": FieldDoc("standard deviation of the pseudo-speed", 1e-4, 10.0),
    "max_speed_delay_s": FieldDoc("oldest speed (after its window end) still applied by rollback", 0.0, 60.0),
    "max_dt_s": FieldDoc("longer IMU steps are gaps: not integrated, covariance inflated", 0.0005, 10.0),
    "max_pending": FieldDoc("measurements held for the future at most", 1, 100000),
    "gyro_noise_density_rad_s_rthz": FieldDoc("gyro white noise density", 0.0, 10.0),
    "accel_noise_density_mps2_rthz": FieldDoc("accelerometer white noise density", 0.0, 10.0),
    "gyro_bias_rw_rad_s2_rthz": FieldDoc("gyro bias random walk", 0.0, 10.0),
    "accel_bias_rw_mps2_s_rthz": FieldDoc("accelerometer bias random walk", 0.0, 10.0),
    "initial_position_sigma_m": FieldDoc("initial position standard deviation", 0.0, 1e6),
    "initial_velocity_sigma_mps": FieldDoc("initial velocity standard deviation", 0.0, 100.0),
    "initial_roll_pitch_sigma_rad": FieldDoc("initial roll/pitch standard deviation", 0.0, math.pi),
    "initial_yaw_sigma_rad": FieldDoc("initial yaw standard deviation", 0.0, 2.0 * math.pi),
    "initial_accel_bias_sigma_mps2": FieldDoc("initial accelerometer bias standard deviation", 0.0, 10.0),
    "initial_gyro_bias_sigma_rad_s": FieldDoc("initial gyro bias standard deviation", 0.0, 10.0),
    "initial_yaw_rad": FieldDoc(
        "yaw of the still initialisation (heading is unobservable)", -2.0 * math.pi, 2.0 * math.pi
    ),
    "position_sigma_min_m": FieldDoc("position standard deviation floor", 0.0, 1e6),
    "position_sigma_max_m": FieldDoc("position standard deviation ceiling", 0.0, 1e9),
    "velocity_sigma_min_mps": FieldDoc("velocity standard deviation floor", 0.0, 1e3),
    "velocity_sigma_max_mps": FieldDoc("velocity standard deviation ceiling", 0.0, 1e6),
    "attitude_sigma_min_rad": FieldDoc("attitude standard deviation floor", 0.0, math.pi),
    "attitude_sigma_max_rad": FieldDoc("attitude standard deviation ceiling", 0.0, 2.0 * math.pi),
    "accel_bias_sigma_min_mps2": FieldDoc("accelerometer bias standard deviation floor", 0.0, 10.0),
    "accel_bias_sigma_max_mps2": FieldDoc("accelerometer bias standard deviation ceiling", 0.0, 100.0),
    "gyro_bias_sigma_min_rad_s": FieldDoc("gyro bias standard deviation floor", 0.0, 10.0),
    "gyro_bias_sigma_max_rad_s": FieldDoc("gyro bias standard deviation ceiling", 0.0, 100.0),
    "init_still_window_s": FieldDoc("still time needed to initialise roll, pitch and gyro bias", 0.02, 60.0),
    "still_window_s": FieldDoc("window of the still detector (ZUPT)", 0.02, 60.0),
    "still_accel_std_max_mps2": FieldDoc(
        "still detector: largest accelerometer spread plus change of the half-window means", 0.0, 100.0
    ),
    "still_gyro_norm_max_rad_s": FieldDoc("still detector: largest gyro norm", 0.0, 100.0),
    "zupt_enabled": FieldDoc("apply zero-velocity updates when still"),
    "zupt_sigma_mps": FieldDoc("ZUPT standard deviation", 1e-6, 10.0),
    "zupt_speed_threshold_mps": FieldDoc(
        "a speed below this also applies a ZUPT at its window end", 0.0, 10.0
    ),
    "speed_zupt_sigma_mps": FieldDoc("standard deviation of that speed ZUPT", 1e-6, 10.0),
    "gate_zupt": FieldDoc("Mahalanobis-gate ZUPTs too"),
    "gate_fix": FieldDoc("Mahalanobis-gate position fixes too"),
    "speed_variance_min_mps2": FieldDoc("floor of a speed variance", 1e-12, 100.0),
    "speed_min_displacement_m": FieldDoc(
        "predicted displacement below which a speed component is skipped", 1e-9, 100.0
    ),
    "gating_probability": FieldDoc("chi-square gate probability of every update", 1e-9, 1.0),
    "gate_recovery_count": FieldDoc(
        "consecutive gate-rejected CNN speeds before the next is applied ungated (0: never)", 0, 1000
    ),
    "observability_constrained": FieldDoc(
        "observability-constrained transition (Hesch et al. 2014): speed updates gain no yaw information"
    ),
    "zupt_veto_speed_mps": FieldDoc(
        "a vertical window speed whose 2-sigma lower bound exceeds this skips still ZUPTs until the next "
        "window (an accelerometer cannot tell a lift ride at constant velocity from standing)",
        0.0,
        1.0e6,
    ),
    "divergence_speed_mps": FieldDoc(
        "speed estimate beyond which the filter has diverged: velocity and biases start over (counted)",
        0.1,
        1.0e6,
    ),
    "divergence_accel_bias_mps2": FieldDoc(
        "accelerometer-bias estimate beyond which the filter has diverged (per axis)", 1e-3, 1.0e6
    ),
    "divergence_gyro_bias_rad_s": FieldDoc(
        "gyro-bias estimate beyond which the filter has diverged (per axis)", 1e-4, 1.0e6
    ),
    "gap_velocity_sigma_mps": FieldDoc("velocity standard deviation added across a gap", 1e-9, 100.0),
    "gap_attitude_rate_sigma_rad_s": FieldDoc(
        "attitude standard deviation rate added across a gap", 1e-9, 100.0
    ),
}
"""Descriptions and ranges of the core dataclasses' fields (the core carries no ROS metadata)."""


@dataclass(frozen=True)
class ParamSpec:
    """One ROS parameter generated from one dataclass field."""

    name: str
    ros_type: int
    """``rcl_interfaces/ParameterType`` value."""
    default: ParamValue
    description: str
    min_value: float | None = None
    max_value: float | None = None
    choices: tuple[str, ...] = ()
    none_when: float | None = None
    read_only: bool = True

    def descriptor(self) -> ParameterDescriptor:
        """The ``ParameterDescriptor`` (description, type, range, read-only, choices)."""
        desc = ParameterDescriptor(
            name=self.name, type=self.ros_type, description=self.description, read_only=self.read_only
        )
        if self.choices:
            desc.additional_constraints = "one of: " + ", ".join(self.choices)
        if self.ros_type == ParameterType.PARAMETER_DOUBLE and self.min_value is not None:
            assert self.max_value is not None
            desc.floating_point_range = [
                FloatingPointRange(from_value=float(self.min_value), to_value=float(self.max_value), step=0.0)
            ]
        if self.ros_type == ParameterType.PARAMETER_INTEGER and self.min_value is not None:
            assert self.max_value is not None
            desc.integer_range = [
                IntegerRange(from_value=int(self.min_value), to_value=int(self.max_value), step=1)
            ]
        if self.ros_type == ParameterType.PARAMETER_DOUBLE_ARRAY and self.min_value is not None:
            desc.additional_constraints = f"each element in [{self.min_value:g}, {self.max_value:g}]"
        return desc


def _strip_optional(hint: Any) -> tuple[Any, bool]:
    origin = typing.get_origin(hint)
    if origin in (Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        if len(args) == 1 and len(typing.get_args(hint)) == 2:
            return args[0], True
    return hint, False


def _ros_type(hint: Any, where: str) -> tuple[int, tuple[str, ...]]:
    if typing.get_origin(hint) in (Union, types.UnionType):
        # e.g. ``SpeedMode | str``: a string parameter whose choices are the enum's values.
        parts = [_ros_type(arg, where) for arg in typing.get_args(hint)]
        if all(ros_type == ParameterType.PARAMETER_STRING for ros_type, _ in parts):
            return ParameterType.PARAMETER_STRING, tuple(c for _, choices in parts for c in choices)
        raise TypeError(f"{where}: no ROS parameter type for the union {hint!r}")
    if hint is bool:
        return ParameterType.PARAMETER_BOOL, ()
    if hint is int:
        return ParameterType.PARAMETER_INTEGER, ()
    if hint is float:
        return ParameterType.PARAMETER_DOUBLE, ()
    if hint is str:
        return ParameterType.PARAMETER_STRING, ()
    if isinstance(hint, type) and issubclass(hint, enum.Enum):
        return ParameterType.PARAMETER_STRING, tuple(str(m.value) for m in hint)
    if typing.get_origin(hint) is tuple and all(a in (float, Ellipsis) for a in typing.get_args(hint)):
        return ParameterType.PARAMETER_DOUBLE_ARRAY, ()
    raise TypeError(f"{where}: no ROS parameter type for {hint!r}")


def _ros_default(value: object, ros_type: int) -> ParamValue:
    if isinstance(value, enum.Enum):
        return str(value.value)
    if ros_type == ParameterType.PARAMETER_DOUBLE_ARRAY:
        return [float(v) for v in typing.cast(Sequence[float], value)]
    if ros_type == ParameterType.PARAMETER_DOUBLE:
        return float(typing.cast(float, value))
    return typing.cast(ParamValue, value)


def specs_for(
    cls: type[Any],
    *,
    exclude: Collection[str] = (),
    defaults: Mapping[str, ParamValue] | None = None,
    docs: Mapping[str, FieldDoc] | None = None,
) -> tuple[ParamSpec, ...]:
    """ParamSpecs of the fields of dataclass ``cls`` (minus ``exclude``), in field order.

    The default is the field default (or ``defaults[name]``), the type follows the annotation
    (``bool``/``int``/``float``/``str``/``Enum``/``tuple[float, ...]``; ``X | None`` needs a
    ``none_when`` value), description and range come from ``field.metadata["doc"]`` or ``docs``
    (default :data:`CORE_FIELD_DOCS`).
    """
    overrides = {**NODE_STREAM_OVERRIDES, **(defaults or {})}
    table = CORE_FIELD_DOCS if docs is None else docs
    hints = typing.get_type_hints(cls)
    out: list[ParamSpec] = []
    for f in dataclasses.fields(cls):
        if f.name in exclude:
            continue
        where = f"{cls.__name__}.{f.name}"
        doc = f.metadata.get("doc") or table.get(f.name)
        if not isinstance(doc, FieldDoc):
            doc = FieldDoc(f"{where} (see its docstring)")
        hint, optional = _strip_optional(hints[f.name])
        ros_type, choices = _ros_type(hint, where)
        if f.name in overrides:
            value: object = overrides[f.name]
        elif f.default is not dataclasses.MISSING:
            value = f.default
        elif f.default_factory is not dataclasses.MISSING:
            value = f.default_factory()
        else:
            raise TypeError(f"{where} has no default")
        if optional:
            if doc.none_when is None:
                raise TypeError(f"{where} is optional but its FieldDoc has no none_when value")
            if value is None:
                value = doc.none_when
        out.append(
            ParamSpec(
                name=f.name,
                ros_type=ros_type,
                default=_ros_default(value, ros_type),
                description=doc.description,
                min_value=doc.min_value,
                max_value=doc.max_value,
                choices=choices or doc.choices,
                none_when=doc.none_when if optional else None,
            )
        )
    return tuple(out)


SPEED_NODE_SPECS: tuple[ParamSpec, ...] = (
    specs_for(ImuStreamConfig) + specs_for(InputConfig) + specs_for(SpeedNodeConfig)
)
"""Every parameter of ``speed_node``."""

EKF_NODE_SPECS: tuple[ParamSpec, ...] = (
    specs_for(ImuStreamConfig)
    + specs_for(InputConfig)
    + specs_for(EkfConfig, exclude=EKF_DERIVED_FIELDS)
    + specs_for(EkfNodeConfig)
)
"""Every parameter of ``ekf_node``."""

_TYPE_NAMES = {
    ParameterType.PARAMETER_BOOL: "a bool (true/false)",
    ParameterType.PARAMETER_INTEGER: "an integer",
    ParameterType.PARAMETER_DOUBLE: "a double (write 100.0, not 100)",
    ParameterType.PARAMETER_STRING: "a string",
    ParameterType.PARAMETER_DOUBLE_ARRAY: "a list of doubles",
}


def _one_line(text: str) -> str:
    return " ".join(text.split())


def declare_and_read(node: Node, specs: Sequence[ParamSpec]) -> dict[str, ParamValue]:
    """Declare ``specs`` on ``node`` (overrides from ``--ros-args``/params files apply); return the values.

    Raises ConfigError (one line) for a value of the wrong type or outside its range.
    """
    from rclpy.exceptions import (  # noqa: PLC0415  (rclpy stays out of the module's import time)
        InvalidParameterTypeException,
        InvalidParameterValueException,
    )

    values: dict[str, ParamValue] = {}
    for spec in specs:
        try:
            param = node.declare_parameter(spec.name, spec.default, spec.descriptor())
        except InvalidParameterTypeException as err:
            got = re.search(r"to '(.*)' of type '(\w+)'", str(err))
            shown = f", got {got.group(1)!r} ({got.group(2).lower()})" if got else ""
            wanted = _TYPE_NAMES.get(spec.ros_type, "of its declared type")
            raise ConfigError(f"parameter {spec.name} must be {wanted}{shown}") from err
        except InvalidParameterValueException as err:
            got = re.search(r"value: (.*?)(?:, step|: |$)", str(err))
            shown = f", got {got.group(1)}" if got else ""
            raise ConfigError(
                f"parameter {spec.name} must be within [{spec.min_value:g}, {spec.max_value:g}]{shown}"
                if spec.min_value is not None and spec.max_value is not None
                else f"parameter {spec.name}: {_one_line(str(err))}"
            ) from err
        value = param.value
        if spec.ros_type == ParameterType.PARAMETER_DOUBLE_ARRAY:
            value = [float(v) for v in value]
        values[spec.name] = value
    return values


def build_config(
    cls: type[Any],
    values: Mapping[str, ParamValue],
    derived: Mapping[str, object] | None = None,
    specs: Sequence[ParamSpec] = (),
) -> Any:
    """``cls(**fields)`` from parameter ``values`` (+ ``derived`` fields), validated by ``__post_init__``.

    Lists become tuples, a ``none_when`` value of an optional field becomes None. A ConfigError from the
    dataclass is re-raised as ``invalid parameters: ...`` (one line).
    """
    none_when = {s.name: s.none_when for s in specs if s.none_when is not None}
    kwargs: dict[str, object] = dict(derived or {})
    for f in dataclasses.fields(cls):
        if f.name not in values:
            continue
        value: object = values[f.name]
        if isinstance(value, list):
            value = tuple(value)
        if f.name in none_when and value == none_when[f.name]:
            value = None
        kwargs[f.name] = value
    try:
        return cls(**kwargs)
    except ConfigError as err:
        raise ConfigError(f"invalid parameters: {_one_line(str(err))}") from err
    except (TypeError, ValueError) as err:
        raise ConfigError(f"invalid parameters for {cls.__name__}: {_one_line(str(err))}") from err


@dataclass(frozen=True)
class SpeedNodeParameters:
    """Validated configuration of ``speed_node``."""

    stream: ImuStreamConfig
    inputs: InputConfig
    node: SpeedNodeConfig


@dataclass(frozen=True)
class EkfNodeParameters:
    """Validated configuration of ``ekf_node``."""

    stream: ImuStreamConfig
    inputs: InputConfig
    ekf: EkfConfig
    node: EkfNodeConfig


def speed_node_parameters(values: Mapping[str, ParamValue]) -> SpeedNodeParameters:
    """The ``speed_node`` configs from its parameter values (see :data:`SPEED_NODE_SPECS`)."""
    return SpeedNodeParameters(
        stream=build_config(ImuStreamConfig, values, specs=SPEED_NODE_SPECS),
        inputs=build_config(InputConfig, values),
        node=build_config(SpeedNodeConfig, values),
    )


def ekf_node_parameters(values: Mapping[str, ParamValue]) -> EkfNodeParameters:
    """The ``ekf_node`` configs from its parameter values (see :data:`EKF_NODE_SPECS`)."""
    stream: ImuStreamConfig = build_config(ImuStreamConfig, values, specs=EKF_NODE_SPECS)
    return EkfNodeParameters(
        stream=stream,
        inputs=build_config(InputConfig, values),
        ekf=build_config(EkfConfig, values, derived=ekf_fields_from_stream(stream)),
        node=build_config(EkfNodeConfig, values),
    )
