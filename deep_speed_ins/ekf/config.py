"""Configuration of the error-state EKF: :class:`SpeedMode` and :class:`EkfConfig` (validated)."""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, fields

import numpy as np
from numpy.typing import ArrayLike, NDArray

from deep_speed_ins.ekf.layout import CORE_DIM, ErrorState
from deep_speed_ins.errors import ConfigError
from deep_speed_ins.units import CONSTANT_PSEUDO_SPEED_MPS, NS_PER_S

__all__ = ["EkfConfig", "SpeedMode", "as_float_array", "to_ns"]

FloatArray = NDArray[np.float64]


class SpeedMode(str, enum.Enum):
    """Where the speed constraint comes from.

    * ``cnn``: the :class:`SpeedMeasurement` values given to :meth:`InsEkf.on_speed`.
    * ``constant``: the filter itself applies, at every clone instant while the still detector does not
      fire, the **window speed** ``|c(t) - c(t - window_s)| / window_s = constant_speed_mps`` with
      standard deviation ``constant_speed_sigma_mps`` (the pedestrian prior of Solin et al. 2018,
      modelled as a window speed so it is the same measurement as ``cnn``); ``on_speed`` is ignored.
    * ``velocity``: the :class:`VelocityMeasurement` values given to :meth:`InsEkf.on_velocity` (the
      window's mean velocity in the body frame at its end: a learned direction of motion);
      ``on_speed`` is ignored.
    * ``none``: no speed constraint (pure INS); ZUPTs stay unless ``zupt_enabled`` is False.
    """

    CNN = "cnn"
    CONSTANT = "constant"
    NONE = "none"
    VELOCITY = "velocity"


def _finite_positive(name: str, value: float, allow_zero: bool = False) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"EkfConfig.{name} must be a number, got {type(value).__name__}")
    ok = math.isfinite(value) and (value >= 0.0 if allow_zero else value > 0.0)
    if not ok:
        raise ConfigError(
            f"EkfConfig.{name} must be finite and {'>= 0' if allow_zero else '> 0'}, got {value!r}"
        )


def as_float_array(name: str, value: ArrayLike, shape: tuple[int, ...]) -> FloatArray:
    """``value`` as a float64 array of ``shape``; ConfigError naming ``name`` otherwise."""
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != shape:
        raise ConfigError(f"{name} must have shape {shape}, got {arr.shape}")
    return arr


def to_ns(seconds: float) -> int:
    """Seconds -> integer nanoseconds (rounded)."""
    return round(seconds * NS_PER_S)


@dataclass(frozen=True)
class EkfConfig:
    """Configuration of :class:`InsEkf`; every value is SI with its unit in the name.

    Noise densities default to the simulator's phone-grade IMU (:class:`~deep_speed_ins.sim.simulator.
    ImuNoiseConfig`). Variance floors/ceilings are given as standard deviations per block of the
    15-dim core. ``window_s`` and ``clone_interval_s`` (the hop) must be whole multiples of the grid
    period ``1 / rate_hz``, and ``window_s`` a whole multiple of ``clone_interval_s``.

    A few choices worth knowing:

    * ``zupt_sigma_mps`` (0.2) is per still sample at 100 Hz. A hand-held phone that "stands still"
      moves at a few cm/s (tremor, correlated over ~0.3 s); treating that as white 0.05 m/s noise at
      100 Hz makes the filter explain the tremor with tilt and bias and ruins the next walk. 0.2 m/s
      per sample is about 0.04 m/s per correlation time; on a table the ZUPTs still pin the velocity.
    * A gap (``dt > max_dt_s``) adds ``gap_velocity_sigma_mps^2`` to the velocity variance,
      ``(gap_velocity_sigma_mps * dt)^2`` to the position's, ``(gap_attitude_rate_sigma_rad_s * dt)^2``
      to the attitude's and the bias random walks over ``dt``; the state itself is kept.
    * ``gating_probability`` sets the chi-square gate of every update (1.0 disables gating);
      ``gate_zupt`` / ``gate_fix`` switch it off for ZUPTs / position fixes.
    * ``gate_recovery_count`` (4 = 2 s at the 0.5 s hop; 0 disables) breaks gate-induced divergence:
      after that many consecutive gated CNN speeds the next one is applied ungated (counted in
      ``speed_gate_recoveries`` when it would have been gated). ``P`` is not inflated first: a speed
      observes only ``|dp|``, so scaling the kinematic covariance frees the unobserved velocity
      directions (tried: fading-memory scaling to the gate made swing-01 diverge, DR 2.5e5 %).
    * The still detector's accelerometer statistic (``still_accel_std_max_mps2``) is the spread plus
      the change of the mean between the window's older and newer half
      (:func:`deep_speed_ins.ekf.kernels._still_push`): with the spread alone, smooth starts of the
      fitted simulator's walks were called still for up to ~0.6 s at up to 0.85 m/s, and those ZUPTs
      pulled 3-4 sigma of gyro bias into the filter. On the real recordings (0.5 s windows) it calls
      0.8 % of walking and 1.6 % of stairs still (1.4, 1.9 % before), 58 % of standing (67 %),
      62 % of escalator rides (74 %). The still initialisation keeps the spread alone.
    * Speed updates are iterated (Gauss-Newton, :func:`deep_speed_ins.ekf.kernels._speed_iterate`):
      after a straight stretch the cross-track velocity is unobserved, and at the next turn the
      first-order step on the chord norm overshoots (0.77 m/s of velocity change for a 0.2 m/s
      innovation where the iterated step is 0.16 m/s); gate and NIS use the prior innovation.
    * ``zupt_veto_speed_mps``: a window whose vertical speed's 2-sigma lower bound exceeds it skips the
      still ZUPTs until the next window (a lift at constant velocity looks still to the accelerometer);
      ``divergence_*``: at a clone instant, a non-finite state, a faster speed or a larger bias restarts
      velocity and biases from their priors (counted in ``divergence_resets``; never in mode ``none``);
      ``observability_constrained`` (opt-in): the yaw nullspace is kept out of the speed updates
      (Hesch et al. 2014). ``math.inf`` turns the veto or a divergence check off. See docs/FILTER.md.
    * ``speed_min_displacement_m``: a speed component whose predicted window displacement is shorter is
      skipped (its Jacobian direction is undefined near zero); ``zupt_speed_threshold_mps``: a window
      speed below it also applies a ZUPT (sigma ``speed_zupt_sigma_mps``) at ``t_end``.
    """

    gravity_mps2: float = 9.81
    rate_hz: float = 100.0
    speed_mode: SpeedMode = SpeedMode.CNN  # a string ("cnn", ...) is accepted and converted
    constant_speed_mps: float = CONSTANT_PSEUDO_SPEED_MPS
    constant_speed_sigma_mps: float = 0.5
    window_s: float = 2.0
    clone_interval_s: float = 0.5
    max_speed_delay_s: float = 3.0
    max_dt_s: float = 0.1
    max_pending: int = 64
    # IMU error model (continuous-time densities)
    gyro_noise_density_rad_s_rthz: float = 1.5e-4
    accel_noise_density_mps2_rthz: float = 2.0e-3
    gyro_bias_rw_rad_s2_rthz: float = 3.0e-5
    accel_bias_rw_mps2_s_rthz: float = 3.0e-4
    # initial uncertainty
    initial_position_sigma_m: float = 0.01
    initial_velocity_sigma_mps: float = 0.05
    initial_roll_pitch_sigma_rad: float = 0.02
    initial_yaw_sigma_rad: float = 0.01
    initial_accel_bias_sigma_mps2: float = 0.05
    initial_gyro_bias_sigma_rad_s: float = 5.0e-3
    initial_yaw_rad: float = 0.0
    # variance floors and ceilings (as standard deviations)
    position_sigma_min_m: float = 0.0
    position_sigma_max_m: float = 1.0e4
    velocity_sigma_min_mps: float = 1.0e-5
    velocity_sigma_max_mps: float = 100.0
    attitude_sigma_min_rad: float = 1.0e-6
    attitude_sigma_max_rad: float = math.pi
    accel_bias_sigma_min_mps2: float = 1.0e-6
    accel_bias_sigma_max_mps2: float = 2.0
    gyro_bias_sigma_min_rad_s: float = 1.0e-7
    gyro_bias_sigma_max_rad_s: float = 0.5
    # still detector and ZUPT
    init_still_window_s: float = 1.0
    still_window_s: float = 0.5
    still_accel_std_max_mps2: float = 0.5
    still_gyro_norm_max_rad_s: float = 0.4
    zupt_enabled: bool = True
    zupt_sigma_mps: float = 0.2
    zupt_speed_threshold_mps: float = 0.1
    speed_zupt_sigma_mps: float = 0.1
    gate_zupt: bool = True
    gate_fix: bool = True
    # speed measurement
    speed_variance_min_mps2: float = 1.0e-4
    speed_min_displacement_m: float = 0.02
    # gating and gaps
    gating_probability: float = 0.9999
    gate_recovery_count: int = 4
    zupt_veto_speed_mps: float = 0.3
    divergence_speed_mps: float = 6.0
    divergence_accel_bias_mps2: float = 1.0
    divergence_gyro_bias_rad_s: float = 0.2
    observability_constrained: bool = False
    gap_velocity_sigma_mps: float = 1.0
    gap_attitude_rate_sigma_rad_s: float = 0.2

    def __post_init__(self) -> None:
        try:
            mode = SpeedMode(self.speed_mode)
        except ValueError as err:
            choices = ", ".join(m.value for m in SpeedMode)
            raise ConfigError(
                f"EkfConfig.speed_mode must be one of {choices}, got {self.speed_mode!r}"
            ) from err
        object.__setattr__(self, "speed_mode", mode)
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name in ("speed_mode", "zupt_enabled", "gate_zupt", "gate_fix", "observability_constrained"):
                continue
            if f.name == "max_pending":
                if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                    raise ConfigError(f"EkfConfig.max_pending must be an int >= 1, got {value!r}")
                continue
            if f.name == "gate_recovery_count":
                if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                    raise ConfigError(
                        f"EkfConfig.gate_recovery_count must be an int >= 0 (0 disables), got {value!r}"
                    )
                continue
            allow_zero = f.name.endswith("_min_m") or f.name == "initial_yaw_rad" or "rw" in f.name
            if f.name == "initial_yaw_rad":
                if not (isinstance(value, (int, float)) and math.isfinite(value)):
                    raise ConfigError(f"EkfConfig.initial_yaw_rad must be finite, got {value!r}")
                continue
            if (f.name.startswith("divergence_") or f.name == "zupt_veto_speed_mps") and value == math.inf:
                continue  # that check off
            _finite_positive(f.name, value, allow_zero=allow_zero or "noise_density" in f.name)
        for name in ("zupt_enabled", "gate_zupt", "gate_fix", "observability_constrained"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"EkfConfig.{name} must be a bool, got {getattr(self, name)!r}")
        if not 9.0 <= self.gravity_mps2 <= 10.5:
            raise ConfigError(f"EkfConfig.gravity_mps2 must be in [9, 10.5], got {self.gravity_mps2!r}")
        if not 0.0 < self.gating_probability <= 1.0:
            raise ConfigError(
                f"EkfConfig.gating_probability must be in (0, 1], got {self.gating_probability!r}"
            )
        period_ns = NS_PER_S / self.rate_hz
        if abs(period_ns - round(period_ns)) > 1e-6:
            raise ConfigError(
                f"EkfConfig.rate_hz must give an integer-nanosecond period, got {self.rate_hz!r}"
            )
        for name in ("window_s", "clone_interval_s"):
            value_ns = getattr(self, name) * NS_PER_S
            if abs(value_ns - round(value_ns)) > 1e-3 or round(value_ns) % round(period_ns) != 0:
                raise ConfigError(
                    f"EkfConfig.{name} must be a whole number of grid periods, got {getattr(self, name)!r}"
                )
        if self.window_ns % self.clone_interval_ns != 0:
            raise ConfigError(
                f"EkfConfig.window_s ({self.window_s}) must be a multiple of "
                f"clone_interval_s ({self.clone_interval_s})"
            )
        if self.max_dt_s * self.rate_hz < 1.0:
            raise ConfigError(f"EkfConfig.max_dt_s ({self.max_dt_s}) must be at least one grid period")
        for name in ("still_window_s", "init_still_window_s"):
            if round(getattr(self, name) * self.rate_hz) < 2:
                raise ConfigError(
                    f"EkfConfig.{name} must cover at least 2 samples, got {getattr(self, name)!r}"
                )
        pairs = (
            ("position_sigma_min_m", "position_sigma_max_m"),
            ("velocity_sigma_min_mps", "velocity_sigma_max_mps"),
            ("attitude_sigma_min_rad", "attitude_sigma_max_rad"),
            ("accel_bias_sigma_min_mps2", "accel_bias_sigma_max_mps2"),
            ("gyro_bias_sigma_min_rad_s", "gyro_bias_sigma_max_rad_s"),
        )
        for lo, hi in pairs:
            if getattr(self, lo) >= getattr(self, hi):
                raise ConfigError(f"EkfConfig.{lo} must be below {hi}")

    @property
    def period_ns(self) -> int:
        """Grid period (ns)."""
        return round(NS_PER_S / self.rate_hz)

    @property
    def window_ns(self) -> int:
        """Speed window length (ns)."""
        return to_ns(self.window_s)

    @property
    def clone_interval_ns(self) -> int:
        """Clone interval = hop (ns)."""
        return to_ns(self.clone_interval_s)

    @property
    def max_speed_delay_ns(self) -> int:
        """Oldest acceptable ``t_now - t_end`` (ns)."""
        return to_ns(self.max_speed_delay_s)

    @property
    def max_clones(self) -> int:
        """Clones kept at most: every clone instant within ``window_s + max_speed_delay_s``."""
        return (self.window_ns + self.max_speed_delay_ns) // self.clone_interval_ns + 1

    def initial_covariance(self) -> FloatArray:
        """Core covariance (15, 15) used by :meth:`InsEkf.initialize` and the still initialisation."""
        sig = np.empty(CORE_DIM)
        sig[ErrorState.POSITION] = self.initial_position_sigma_m
        sig[ErrorState.VELOCITY] = self.initial_velocity_sigma_mps
        sig[ErrorState.ATTITUDE] = (
            self.initial_roll_pitch_sigma_rad,
            self.initial_roll_pitch_sigma_rad,
            self.initial_yaw_sigma_rad,
        )
        sig[ErrorState.ACCEL_BIAS] = self.initial_accel_bias_sigma_mps2
        sig[ErrorState.GYRO_BIAS] = self.initial_gyro_bias_sigma_rad_s
        return np.diag(sig**2)
