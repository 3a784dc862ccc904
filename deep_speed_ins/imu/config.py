"""The IMU stream's configuration (:class:`ImuStreamConfig`): grid rate, window and hop, gap, lag and
clock-reset limits, saturation levels; validated on construction, every duration a whole number of grid
samples."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final

import numpy as np

from deep_speed_ins.errors import ConfigError
from deep_speed_ins.units import NS_PER_S

__all__ = ["ImuStreamConfig"]

_MIN_RATE_HZ: Final = 20.0
_MAX_RATE_HZ: Final = 2000.0
_INTEGRAL_REL_TOL: Final = 1e-9


def _positive_real(name: str, value: object) -> float:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ConfigError(f"ImuStreamConfig.{name} must be a real number, got {value!r}")
    out = float(value)
    if not math.isfinite(out) or out <= 0.0:
        raise ConfigError(f"ImuStreamConfig.{name} must be positive and finite, got {value!r}")
    return out


def _as_integral(x: float) -> int | None:
    """``round(x)`` if ``x`` is an integer within a relative 1e-9, else None."""
    r = round(x)
    return int(r) if abs(x - r) <= _INTEGRAL_REL_TOL * max(1.0, abs(x)) else None


def _period_ns(rate_hz: float) -> int:
    period = _as_integral(NS_PER_S / rate_hz)
    if period is None:
        raise ConfigError(f"ImuStreamConfig.rate_hz={rate_hz} gives a non-integer grid period of 1e9/rate ns")
    return period


def _samples(name: str, seconds: float, rate_hz: float) -> int:
    count = _as_integral(seconds * rate_hz)
    if count is None:
        raise ConfigError(
            f"ImuStreamConfig.{name}={seconds} s at rate_hz={rate_hz} is not a whole number of grid samples"
        )
    return count


@dataclass(frozen=True)
class ImuStreamConfig:
    """Grid, window and robustness settings of :class:`ImuStream` (validated on construction).

    Derived integer properties: ``period_ns``, ``window_samples``, ``window_ns``, ``hop_samples``,
    ``hop_ns``, ``max_gap_ns``, ``backward_jump_reset_ns``, ``max_stream_lag_ns``. The saturation limits
    (``accel_saturation_mps2`` in m/s^2 whatever ``accel_units`` is, ``gyro_saturation_rad_s``) are the
    clip levels of the sensor: a sample with a component at or beyond one is ``rejected_saturated``.
    """

    rate_hz: float = 100.0
    window_s: float = 2.0
    hop_s: float = 0.5
    max_gap_s: float = 0.1
    accel_units: str = "mps2"
    gyro_units: str = "rad_s"
    standard_gravity_mps2: float = 9.80665
    backward_jump_reset_s: float = 1.0
    max_stream_lag_s: float | None = None
    accel_saturation_mps2: float = 156.0
    gyro_saturation_rad_s: float = 34.8

    def __post_init__(self) -> None:
        rate = _positive_real("rate_hz", self.rate_hz)
        if not _MIN_RATE_HZ <= rate <= _MAX_RATE_HZ:
            raise ConfigError(
                f"ImuStreamConfig.rate_hz must be within [{_MIN_RATE_HZ:g}, {_MAX_RATE_HZ:g}] Hz, got {rate}"
            )
        period_ns = _period_ns(rate)
        window_s = _positive_real("window_s", self.window_s)
        hop_s = _positive_real("hop_s", self.hop_s)
        window_samples = _samples("window_s", window_s, rate)
        hop_samples = _samples("hop_s", hop_s, rate)
        if window_samples < 1 or hop_samples < 1:
            raise ConfigError("ImuStreamConfig.window_s and hop_s must each span at least one grid period")
        if hop_samples > window_samples:
            raise ConfigError(f"ImuStreamConfig.hop_s={hop_s} must not exceed window_s={window_s}")
        max_gap_s = _positive_real("max_gap_s", self.max_gap_s)
        if round(max_gap_s * NS_PER_S) < period_ns:
            raise ConfigError(
                f"ImuStreamConfig.max_gap_s={max_gap_s} must be at least one grid period ({1.0 / rate} s)"
            )
        if self.accel_units not in ("mps2", "g"):
            raise ConfigError(f"ImuStreamConfig.accel_units must be 'mps2' or 'g', got {self.accel_units!r}")
        if self.gyro_units not in ("rad_s", "deg_s"):
            raise ConfigError(
                f"ImuStreamConfig.gyro_units must be 'rad_s' or 'deg_s', got {self.gyro_units!r}"
            )
        _positive_real("standard_gravity_mps2", self.standard_gravity_mps2)
        _positive_real("backward_jump_reset_s", self.backward_jump_reset_s)
        _positive_real("accel_saturation_mps2", self.accel_saturation_mps2)
        _positive_real("gyro_saturation_rad_s", self.gyro_saturation_rad_s)
        if self.max_stream_lag_s is not None:
            lag_s = _positive_real("max_stream_lag_s", self.max_stream_lag_s)
            if lag_s < max_gap_s:
                raise ConfigError(
                    f"ImuStreamConfig.max_stream_lag_s={lag_s} must be None or at least max_gap_s={max_gap_s}"
                )

    @property
    def period_ns(self) -> int:
        """Grid period in ns (an integer by construction)."""
        return _period_ns(float(self.rate_hz))

    @property
    def window_samples(self) -> int:
        """Samples per window, ``window_s * rate_hz``."""
        return _samples("window_s", float(self.window_s), float(self.rate_hz))

    @property
    def window_ns(self) -> int:
        """``t_end_ns - t_start_ns`` of every window."""
        return self.window_samples * self.period_ns

    @property
    def hop_samples(self) -> int:
        """Grid samples between consecutive window ends, ``hop_s * rate_hz``."""
        return _samples("hop_s", float(self.hop_s), float(self.rate_hz))

    @property
    def hop_ns(self) -> int:
        """Window ends are the absolute-time multiples of this."""
        return self.hop_samples * self.period_ns

    @property
    def max_gap_ns(self) -> int:
        """Longest input spacing that is interpolated across."""
        return round(float(self.max_gap_s) * NS_PER_S)

    @property
    def backward_jump_reset_ns(self) -> int:
        """A stamp more than this behind its stream's last accepted stamp is a clock reset."""
        return round(float(self.backward_jump_reset_s) * NS_PER_S)

    @property
    def max_stream_lag_ns(self) -> int | None:
        """How far one stream may lag the other before grid instants are given up (None: no bound)."""
        if self.max_stream_lag_s is None:
            return None
        return round(float(self.max_stream_lag_s) * NS_PER_S)
