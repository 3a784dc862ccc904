"""What a replay runs (:class:`ReplayOptions`), and options from the nodes' ROS 2 parameter files.

The defaults are the nodes' defaults: the stream
:data:`~deep_speed_ins.pipeline.config.NODE_STREAM_DEFAULTS` and the filter that
:func:`~deep_speed_ins.pipeline.config.ekf_config_for_stream` derives from it, as ``ekf_node`` does.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any

from deep_speed_ins.bags.messages import TOPIC_GROUND_TRUTH, TOPIC_ODOM, TOPIC_SPEED, TOPIC_VELOCITY
from deep_speed_ins.bags.storage import STORAGES
from deep_speed_ins.ekf.config import EkfConfig, SpeedMode
from deep_speed_ins.errors import ConfigError
from deep_speed_ins.imu.config import ImuStreamConfig
from deep_speed_ins.pipeline.config import EKF_DERIVED_FIELDS, NODE_STREAM_DEFAULTS, ekf_config_for_stream
from deep_speed_ins.pipeline.odometry import OdometryPipeline

__all__ = ["ReplayOptions", "load_parameter_files", "options_from_parameters"]


@dataclass(frozen=True)
class ReplayOptions:
    """What :func:`replay_bag` runs; the defaults are the nodes' defaults.

    ``ekf`` None: :class:`~deep_speed_ins.ekf.filter.EkfConfig` defaults with ``speed_mode`` and the rate,
    window and clone interval of ``stream`` (as ``ekf_node`` derives them). ``model_path`` None: the
    shipped default model (``speed_mode`` cnn only). ``chunk_messages``: messages read and processed at
    a time (memory is proportional to it, not to the bag). ``ground_truth_topic``: the input's
    ``nav_msgs/Odometry`` ground truth (the topic ``evaluate`` reads, ``--pose-topic``), whose path length
    the summary reports when the bag has it; None: not looked for. ``use_barometer``: with a model that
    carries a barometer correction, the speed chain takes the bag's ``sensor_msgs/FluidPressure`` on
    ``pressure_topic`` (None: the bag's only FluidPressure topic, if it has one), as ``speed_node`` does.
    """

    speed_mode: str = "cnn"
    model_path: Path | None = None
    imu_topic: str | None = None
    accel_topic: str | None = None
    gyro_topic: str | None = None
    storage: str = "mcap"
    include_inputs: bool = False
    stream: ImuStreamConfig = NODE_STREAM_DEFAULTS
    ekf: EkfConfig | None = None
    speed_timeout_s: float = 2.0
    publish_rate_hz: float = 0.0
    odom_frame_id: str = "odom"
    base_frame_id: str = "base_link"
    device_to_body_rpy_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)
    speed_topic: str = TOPIC_SPEED
    velocity_topic: str = TOPIC_VELOCITY
    odom_topic: str = TOPIC_ODOM
    ground_truth_topic: str | None = TOPIC_GROUND_TRUTH
    chunk_messages: int = 4096
    num_threads: int = 1
    use_barometer: bool = True
    pressure_topic: str | None = None

    def __post_init__(self) -> None:
        try:
            mode = SpeedMode(self.speed_mode)
        except ValueError as err:
            choices = ", ".join(m.value for m in SpeedMode)
            raise ConfigError(f"speed_mode must be one of {choices}, got {self.speed_mode!r}") from err
        object.__setattr__(self, "speed_mode", mode.value)
        if self.storage not in STORAGES:
            raise ConfigError(f"storage must be one of {', '.join(STORAGES)}, got {self.storage!r}")
        if not isinstance(self.stream, ImuStreamConfig):
            raise ConfigError(f"stream must be an ImuStreamConfig, got {type(self.stream).__name__}")
        ekf = ekf_config_for_stream(self.stream, self.ekf, speed_mode=mode)
        if self.ekf is not None and ekf != self.ekf:
            raise ConfigError(
                "ekf must have the stream's rate_hz, window_s, clone_interval_s = hop_s and speed_mode "
                f"{mode.value} (or be None)"
            )
        object.__setattr__(self, "ekf", ekf)
        if self.imu_topic is not None and (self.accel_topic is not None or self.gyro_topic is not None):
            raise ConfigError("give either imu_topic or accel_topic and gyro_topic, not both")
        if (self.accel_topic is None) != (self.gyro_topic is None):
            raise ConfigError("split input needs both accel_topic and gyro_topic")
        for name in (
            "odom_frame_id",
            "base_frame_id",
            "speed_topic",
            "odom_topic",
            "ground_truth_topic",
            "pressure_topic",
        ):
            value = getattr(self, name)
            if name in ("ground_truth_topic", "pressure_topic") and value is None:
                continue
            if not isinstance(value, str) or not value or " " in value:
                raise ConfigError(f"{name} must be a non-empty name without spaces, got {value!r}")
        if self.odom_frame_id == self.base_frame_id:
            raise ConfigError(f"odom_frame_id and base_frame_id must differ, both are {self.odom_frame_id!r}")
        if self.speed_topic == self.odom_topic:
            raise ConfigError(f"speed_topic and odom_topic must differ, both are {self.speed_topic!r}")
        for name in ("chunk_messages", "num_threads"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ConfigError(f"{name} must be an int >= 1, got {value!r}")
        if not isinstance(self.use_barometer, bool):
            raise ConfigError(f"use_barometer must be true or false, got {self.use_barometer!r}")
        rpy = tuple(float(a) for a in self.device_to_body_rpy_rad)
        if len(rpy) != 3 or not all(math.isfinite(a) for a in rpy):
            raise ConfigError(f"device_to_body_rpy_rad must be three finite angles, got {rpy!r}")
        object.__setattr__(self, "device_to_body_rpy_rad", rpy)
        # The pipelines validate the rest (timeout, publish rate) with the same messages as the nodes.
        OdometryPipeline(
            self.stream,
            ekf,
            speed_timeout_s=self.speed_timeout_s,
            publish_rate_hz=self.publish_rate_hz,
            device_to_body_rpy_rad=rpy,
        )

    @property
    def ekf_config(self) -> EkfConfig:
        """The filter configuration (never None after construction)."""
        assert self.ekf is not None
        return self.ekf


def load_parameter_files(
    paths: Sequence[Path], node_names: Sequence[str] = ("speed_node", "ekf_node")
) -> dict[str, Any]:
    """Parameter values from ROS 2 params files (``/**`` and ``node_names`` sections, later files win).

    The files the nodes are started with, so that replay runs with the same settings.
    """
    import yaml  # noqa: PLC0415  (only needed with --params-file)

    values: dict[str, Any] = {}
    for path in paths:
        try:
            doc = yaml.safe_load(Path(path).read_text())
        except (OSError, yaml.YAMLError) as err:
            raise ConfigError(f"cannot read parameters file {path}: {' '.join(str(err).split())}") from err
        if not isinstance(doc, dict):
            raise ConfigError(f"parameters file {path} is not a mapping of node names")
        for key, section in doc.items():
            name = str(key).lstrip("/")
            if name != "**" and name not in node_names:
                continue
            params = section.get("ros__parameters") if isinstance(section, dict) else None
            if not isinstance(params, dict):
                raise ConfigError(f"parameters file {path}: section {key!r} has no ros__parameters mapping")
            values.update(params)
    return values


def options_from_parameters(values: Mapping[str, Any], **overrides: Any) -> ReplayOptions:
    """:class:`ReplayOptions` from node parameter values (names as in ``nodes/parameters.py``).

    Stream fields (``max_stream_lag_s`` 0 = None), filter fields, ``speed_timeout_s``,
    ``publish_rate_hz``, ``odom_frame_id``, ``base_frame_id``, ``device_to_body_rpy_rad``,
    ``use_barometer`` and ``model_path`` are used; other node parameters (topics, queue depths,
    diagnostics) do not apply offline and are ignored. ``overrides`` are :class:`ReplayOptions` fields
    and win.
    """
    stream_names = {f.name for f in fields(ImuStreamConfig)}
    ekf_names = {f.name for f in fields(EkfConfig)} - {*EKF_DERIVED_FIELDS, "speed_mode"}
    stream_kw = {k: v for k, v in values.items() if k in stream_names}
    if stream_kw.get("max_stream_lag_s") == 0:
        stream_kw["max_stream_lag_s"] = None
    ekf_kw = {k: v for k, v in values.items() if k in ekf_names}
    try:
        stream = replace(NODE_STREAM_DEFAULTS, **stream_kw)
        speed_mode = str(overrides.pop("speed_mode", values.get("speed_mode", "cnn")))
        ekf = ekf_config_for_stream(stream, EkfConfig(**ekf_kw), speed_mode=speed_mode)
    except (TypeError, ValueError) as err:
        raise ConfigError(f"invalid parameters: {' '.join(str(err).split())}") from err
    kw: dict[str, Any] = {"stream": stream, "ekf": ekf, "speed_mode": speed_mode}
    for name in ("speed_timeout_s", "publish_rate_hz", "odom_frame_id", "base_frame_id", "use_barometer"):
        if name in values:
            kw[name] = values[name]
    if "device_to_body_rpy_rad" in values:
        kw["device_to_body_rpy_rad"] = tuple(values["device_to_body_rpy_rad"])
    if values.get("model_path"):
        kw["model_path"] = Path(str(values["model_path"]))
    kw.update(overrides)
    return ReplayOptions(**kw)
