"""The configuration the pipelines run with, derived in one place (no rclpy).

* :data:`NODE_STREAM_DEFAULTS`: the :class:`~deep_speed_ins.imu.stream.ImuStreamConfig` the nodes and
  replay use by default: the core defaults with :data:`NODE_STREAM_OVERRIDES`.
* :func:`ekf_config_for_stream`: the :class:`~deep_speed_ins.ekf.filter.EkfConfig` of a pipeline on a
  stream. The filter's ``rate_hz``, ``window_s`` and ``clone_interval_s`` (:data:`EKF_DERIVED_FIELDS`)
  are not set on their own anywhere: they are the stream's ``rate_hz``, ``window_s`` and ``hop_s``
  (``ekf_node`` reads them from the shared parameters; replay and evaluation from their stream).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import fields, replace
from typing import Any, Final

from deep_speed_ins.ekf.config import EkfConfig, SpeedMode
from deep_speed_ins.imu.config import ImuStreamConfig

__all__ = [
    "EKF_DERIVED_FIELDS",
    "NODE_STREAM_DEFAULTS",
    "NODE_STREAM_OVERRIDES",
    "ekf_config_for_stream",
    "ekf_fields_from_stream",
]

NODE_STREAM_DEFAULTS: Final = ImuStreamConfig(max_stream_lag_s=1.0)
"""The stream the nodes (and replay) run by default: the core's, but a dead split topic must not make the
other buffer forever."""

NODE_STREAM_OVERRIDES: Final[Mapping[str, Any]] = {
    f.name: getattr(NODE_STREAM_DEFAULTS, f.name)
    for f in fields(ImuStreamConfig)
    if getattr(NODE_STREAM_DEFAULTS, f.name) != getattr(ImuStreamConfig(), f.name)
}
"""Where :data:`NODE_STREAM_DEFAULTS` differs from the core's defaults (the nodes' parameter defaults)."""

EKF_DERIVED_FIELDS: Final[tuple[str, ...]] = ("rate_hz", "window_s", "clone_interval_s")
"""The :class:`EkfConfig` fields that are the stream's ``rate_hz``, ``window_s`` and ``hop_s``."""


def ekf_fields_from_stream(stream: ImuStreamConfig) -> dict[str, float]:
    """:data:`EKF_DERIVED_FIELDS` -> their values on ``stream``."""
    return dict(zip(EKF_DERIVED_FIELDS, (stream.rate_hz, stream.window_s, stream.hop_s), strict=True))


def ekf_config_for_stream(
    stream: ImuStreamConfig,
    base: EkfConfig | None = None,
    *,
    speed_mode: str | SpeedMode | None = None,
) -> EkfConfig:
    """``base`` (default :class:`EkfConfig` ()) with the stream's rate, window and clone interval
    (:func:`ekf_fields_from_stream`) and, when given, ``speed_mode``."""
    changes: dict[str, Any] = dict(ekf_fields_from_stream(stream))
    if speed_mode is not None:
        changes["speed_mode"] = SpeedMode(speed_mode)
    return replace(base if base is not None else EkfConfig(), **changes)
