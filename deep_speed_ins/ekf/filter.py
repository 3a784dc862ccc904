"""Strapdown error-state EKF with zero-velocity updates, clone-based window-speed updates and fixes.

State and frames (see :mod:`deep_speed_ins.geometry`): local ENU navigation frame (z up, gravity
``[0, 0, -g]``), accelerometer = specific force. The nominal state is position, velocity, ``q_nb``,
accelerometer bias and gyroscope bias (16 numbers); the error state has 15 dimensions
``[dp, dv, dtheta, dba, dbg]`` with ``boxplus``: ``p + dp``, ``v + dv``, ``exp(dtheta) ⊗ q`` (the attitude
error is a rotation about the *navigation* axes, so the pose covariance is directly REP-103's
"rotation about fixed X, Y, Z"), ``ba + dba``, ``bg + dbg``. Appended to it are the **stochastic
clones** of the position at every absolute-time multiple of ``clone_interval_s`` (3 each), kept while
they are at most ``window_s + max_speed_delay_s`` old.

Inputs, all fed the same way by the ROS node, the replay tool and the evaluation:

* :meth:`InsEkf.on_imu` / :meth:`InsEkf.on_imu_batch` / :meth:`InsEkf.on_imu_batch_states` (the batch
  that also returns every sample's state and covariance): samples on the absolute-time grid. Each step is
  the midpoint mechanization of :func:`support.strapdown.strapdown_step` on the means of two
  consecutive bias-corrected samples, with process noise from the IMU noise densities and bias random
  walks. ``dt <= 0`` is rejected and counted; ``dt > max_dt_s`` is a gap: nothing is integrated, the
  covariance is inflated, the gap is counted. The quaternion is normalised every step, ``P`` is
  symmetrised and its core variances are kept between floors and ceilings.
* A still detector over ``still_window_s`` (accelerometer spread and gyro norm) applies a ZUPT
  (``v = 0``) at every still sample.
* :meth:`InsEkf.on_speed`: the CNN label ``|p(t_end) - p(t_start)| / window_s`` is modelled exactly as
  ``h(x) = |c(t_end) - c(t_start)| / window_s`` of two clones; optional horizontal and vertical parts.
  A speed arrives late: the filter keeps a snapshot at every clone instant and a log of its inputs,
  rolls back to the snapshot at ``t_end``, applies the speed there and replays the logged inputs
  (IMU samples and other measurements, in order), which gives the same state as applying it on
  time. A speed below ``zupt_speed_threshold_mps`` also applies a ZUPT at ``t_end``.
* :meth:`InsEkf.on_position_fix`: a 3-D position fix (rolled back the same way when late).

Every measurement is Mahalanobis-gated against a chi-square quantile (``gating_probability``) and
applied in Joseph form; rejections are counted and the NIS is kept (:meth:`InsEkf.nis_summary`).

Ordering rule (it defines "the same as on time"): a measurement for time ``t`` is applied right after
the first IMU sample at or after ``t`` (speeds: the sample at ``t_end``), after the measurements already
applied at that sample. The heavy lifting is in :mod:`deep_speed_ins.ekf.kernels` (numba).
"""

from __future__ import annotations

import bisect
import enum
import math
from dataclasses import dataclass, fields

import numpy as np
from numpy.typing import ArrayLike, NDArray

from deep_speed_ins.ekf import kernels as kn
from deep_speed_ins.errors import ConfigError
from deep_speed_ins.geometry import (
    quat_exp,
    quat_from_euler_rpy,
    quat_log,
    quat_mul,
    quat_normalize,
    quat_to_rotmat,
    roll_pitch_from_accel,
    skew,
)
from deep_speed_ins.units import NS_PER_S

__all__ = [
    "EkfConfig",
    "ForwardRecord",
    "InsEkf",
    "MeasurementResult",
    "OdometryEstimate",
    "SpeedMeasurement",
    "SpeedMode",
    "boxminus",
    "boxplus",
    "chi2_quantile",
    "odometry_covariances",
    "position_measurement",
    "process_noise",
    "propagate_nominal",
    "propagation_jacobian",
    "right_jacobian",
    "speed_measurement",
    "zupt_measurement",
]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

_INT64_MIN = int(np.iinfo(np.int64).min)
_INT64_MAX = int(np.iinfo(np.int64).max)
_CORE = 15
_NOMINAL = 16


class SpeedMode(str, enum.Enum):
    """Where the speed constraint comes from.

    * ``cnn``: the :class:`SpeedMeasurement` values given to :meth:`InsEkf.on_speed`.
    * ``constant``: the filter itself applies, at every clone instant while the still detector does not
      fire, the **window speed** ``|c(t) - c(t - window_s)| / window_s = constant_speed_mps`` with
      standard deviation ``constant_speed_sigma_mps`` (the pedestrian prior of Solin et al. 2018,
      modelled as a window speed so it is the same measurement as ``cnn``); ``on_speed`` is ignored.
    * ``none``: no speed constraint (pure INS); ZUPTs stay unless ``zupt_enabled`` is False.
    """

    CNN = "cnn"
    CONSTANT = "constant"
    NONE = "none"


def _finite_positive(name: str, value: float, allow_zero: bool = False) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"EkfConfig.{name} must be a number, got {type(value).__name__}")
    ok = math.isfinite(value) and (value >= 0.0 if allow_zero else value > 0.0)
    if not ok:
        raise ConfigError(
            f"EkfConfig.{name} must be finite and {'>= 0' if allow_zero else '> 0'}, got {value!r}"
        )


def _to_ns(seconds: float) -> int:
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
    constant_speed_mps: float = 0.75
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
        return _to_ns(self.window_s)

    @property
    def clone_interval_ns(self) -> int:
        """Clone interval = hop (ns)."""
        return _to_ns(self.clone_interval_s)

    @property
    def max_speed_delay_ns(self) -> int:
        """Oldest acceptable ``t_now - t_end`` (ns)."""
        return _to_ns(self.max_speed_delay_s)

    @property
    def max_clones(self) -> int:
        """Clones kept at most: every clone instant within ``window_s + max_speed_delay_s``."""
        return (self.window_ns + self.max_speed_delay_ns) // self.clone_interval_ns + 1

    def initial_covariance(self) -> FloatArray:
        """Core covariance (15, 15) used by :meth:`InsEkf.initialize` and the still initialisation."""
        sig = np.concatenate(
            [
                np.full(3, self.initial_position_sigma_m),
                np.full(3, self.initial_velocity_sigma_mps),
                [
                    self.initial_roll_pitch_sigma_rad,
                    self.initial_roll_pitch_sigma_rad,
                    self.initial_yaw_sigma_rad,
                ],
                np.full(3, self.initial_accel_bias_sigma_mps2),
                np.full(3, self.initial_gyro_bias_sigma_rad_s),
            ]
        )
        return np.diag(sig**2)


@dataclass(frozen=True)
class SpeedMeasurement:
    """A window speed: ``|p(t_end) - p(t_start)| / (t_end - t_start)``, its variance, optional parts.

    ``t_end_ns - t_start_ns`` must equal the filter's window and both ends must be clone instants
    (multiples of the hop); the filter rejects and counts anything else rather than raising here.
    Horizontal is ``|dp_xy| / W``, vertical ``|dp_z| / W``.
    """

    t_start_ns: int
    t_end_ns: int
    speed_mps: float
    variance_mps2: float
    horizontal_mps: float | None = None
    horizontal_variance_mps2: float | None = None
    vertical_mps: float | None = None
    vertical_variance_mps2: float | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "t_start_ns", int(self.t_start_ns))
        object.__setattr__(self, "t_end_ns", int(self.t_end_ns))
        object.__setattr__(self, "speed_mps", float(self.speed_mps))
        object.__setattr__(self, "variance_mps2", float(self.variance_mps2))
        for name in ("horizontal_mps", "horizontal_variance_mps2", "vertical_mps", "vertical_variance_mps2"):
            value = getattr(self, name)
            if value is not None:
                object.__setattr__(self, name, float(value))

    def is_finite(self) -> bool:
        """Every value and variance given is finite (the filter rejects others as ``non_finite``)."""
        return all(v is None or math.isfinite(v) for v in self._values())

    def is_valid(self) -> bool:
        """Finite, no negative value or variance and a positive total variance: what
        :meth:`InsEkf.on_speed` judges on its merits (others: ``non_finite`` / ``invalid``)."""
        return (
            self.is_finite()
            and self.variance_mps2 > 0.0
            and all(v is None or v >= 0.0 for v in self._values())
        )

    def _values(self) -> tuple[float | None, ...]:
        return (
            self.speed_mps,
            self.variance_mps2,
            self.horizontal_mps,
            self.horizontal_variance_mps2,
            self.vertical_mps,
            self.vertical_variance_mps2,
        )


@dataclass(frozen=True, eq=False)
class OdometryEstimate:
    """The filter output at ``t_ns``, ready for ``nav_msgs/Odometry``.

    position_m (3,), orientation_wxyz (4,) ``q_nb``, velocity_nav_mps (3,), velocity_body_mps (3,),
    angular_rate_body_rad_s (3,) (bias-corrected last gyro sample), pose_covariance (6, 6) in REP-103
    order x y z roll pitch yaw (orientation error as rotation about the navigation axes),
    twist_covariance (6, 6) vx vy vz wx wy wz in the body frame (gyro white noise included).
    """

    t_ns: int
    position_m: FloatArray
    orientation_wxyz: FloatArray
    velocity_nav_mps: FloatArray
    velocity_body_mps: FloatArray
    angular_rate_body_rad_s: FloatArray
    pose_covariance: FloatArray
    twist_covariance: FloatArray


def odometry_covariances(
    states: FloatArray, covariances: FloatArray, config: EkfConfig
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Body velocity (n, 3), pose covariance (n, 6, 6) and twist covariance (n, 6, 6) of ``n`` filter
    states (n, 16) with core covariances (n, 15, 15): what :class:`OdometryEstimate` carries beside
    the state itself. The one implementation, used by :meth:`InsEkf.estimate` (n = 1) and the odometry
    pipeline (a whole batch)."""
    n = states.shape[0]
    v = states[:, 3:6]
    rot = quat_to_rotmat(states[:, 6:10])
    rot_t = np.ascontiguousarray(np.transpose(rot, (0, 2, 1)))
    velocity_body = np.einsum("nij,nj->ni", rot_t, v)
    pose_index = np.array([0, 1, 2, 6, 7, 8])
    pose_cov = np.ascontiguousarray(covariances[:, pose_index][:, :, pose_index])
    skew_v = np.zeros((n, 3, 3))
    skew_v[:, 0, 1], skew_v[:, 0, 2] = -v[:, 2], v[:, 1]
    skew_v[:, 1, 0], skew_v[:, 1, 2] = v[:, 2], -v[:, 0]
    skew_v[:, 2, 0], skew_v[:, 2, 1] = -v[:, 1], v[:, 0]
    jac = np.zeros((n, 6, _CORE))
    jac[:, 0:3, 3:6] = rot_t
    jac[:, 0:3, 6:9] = rot_t @ skew_v
    jac[:, 3:6, 12:15] = -np.eye(3)
    twist_cov = jac @ covariances @ np.transpose(jac, (0, 2, 1))
    white = config.gyro_noise_density_rad_s_rthz**2 * config.rate_hz
    twist_cov[:, 3:6, 3:6] += np.eye(3) * white
    twist_cov = 0.5 * (twist_cov + np.transpose(twist_cov, (0, 2, 1)))
    return velocity_body, pose_cov, twist_cov


@dataclass(frozen=True)
class MeasurementResult:
    """What happened to one measurement.

    ``accepted``: it changed the state; ``pending``: held until the IMU reaches its time (applied then);
    ``reason``: ``applied`` or why not; ``nis``: normalised innovation squared (nan if not computed);
    ``innovation``: ``z - h(x)``; ``dof``: its dimension; ``t_applied_ns``: the filter time it was applied
    at; ``replayed_samples``: IMU samples replayed after a rollback (0 when on time).
    """

    accepted: bool
    reason: str
    nis: float = math.nan
    innovation: tuple[float, ...] = ()
    dof: int = 0
    t_applied_ns: int = 0
    pending: bool = False
    replayed_samples: int = 0


# --------------------------------------------------------------------------------------------------
# Reference (numpy) model: boxplus, propagation, Jacobians. The kernels implement exactly these.


def boxplus(x: ArrayLike, dx: ArrayLike) -> FloatArray:
    """``x ⊞ dx`` for a nominal state ``(16 + 3k,)`` and an error ``(15 + 3k,)`` (k clones)."""
    x_arr = np.asarray(x, dtype=np.float64)
    d = np.asarray(dx, dtype=np.float64)
    out = np.empty_like(x_arr)
    out[:6] = x_arr[:6] + d[:6]
    out[6:10] = quat_normalize(quat_mul(quat_exp(d[6:9]), x_arr[6:10]))
    out[10:] = x_arr[10:] + d[9:]
    return out


def boxminus(x1: ArrayLike, x2: ArrayLike) -> FloatArray:
    """``x1 ⊟ x2`` ``(15 + 3k,)``: the error that takes ``x2`` to ``x1``."""
    a = np.asarray(x1, dtype=np.float64)
    b = np.asarray(x2, dtype=np.float64)
    out = np.empty(a.shape[0] - 1)
    out[:6] = a[:6] - b[:6]
    q_rel = quat_mul(a[6:10], np.array([b[6], -b[7], -b[8], -b[9]]))
    out[6:9] = quat_log(q_rel)
    out[9:] = a[10:] - b[10:]
    return out


def right_jacobian(phi: ArrayLike) -> FloatArray:
    """SO(3) right Jacobian ``(3, 3)``: ``exp(phi + d) ≈ exp(phi) exp(Jr(phi) d)``."""
    p = np.asarray(phi, dtype=np.float64)
    t2 = float(p @ p)
    t = math.sqrt(t2)
    if t < 1e-3:
        a = 0.5 - t2 / 24.0
        b = 1.0 / 6.0 - t2 / 120.0
    else:
        a = (1.0 - math.cos(t)) / t2
        b = (t - math.sin(t)) / (t2 * t)
    k = skew(p)
    return np.asarray(np.eye(3) - a * k + b * (k @ k), dtype=np.float64)


def propagate_nominal(  # noqa: PLR0917 - state, two (gyro, accel) samples, dt: as the kernel
    x: ArrayLike,
    gyro0_rad_s: ArrayLike,
    accel0_mps2: ArrayLike,
    gyro1_rad_s: ArrayLike,
    accel1_mps2: ArrayLike,
    dt_s: float,
    gravity_mps2: float = 9.81,
) -> FloatArray:
    """One nominal step of the core ``(16,)`` between two samples (3,); biases stay constant.

    The midpoint mechanization of :func:`~support.strapdown.strapdown_step` on the
    bias-corrected samples ``w0, w1, f0, f1``, plus the coning term of a linearly changing rate::

        phi_h = wm dt/2 + (w0 x wm) dt^2/48      phi_1 = wm dt + (w0 x w1) dt^2/12
        a = R(q ⊗ exp(phi_h)) fm + g_n,   v1 = v + a dt,   p1 = p + v dt + a dt^2/2,   q1 = q ⊗ exp(phi_1)

    The numba kernel implements exactly this (tested).
    """
    xa = np.asarray(x, dtype=np.float64)
    w0 = np.asarray(gyro0_rad_s, dtype=np.float64) - xa[13:16]
    w1 = np.asarray(gyro1_rad_s, dtype=np.float64) - xa[13:16]
    wm = 0.5 * (w0 + w1)
    fm = (
        0.5 * (np.asarray(accel0_mps2, dtype=np.float64) + np.asarray(accel1_mps2, dtype=np.float64))
        - xa[10:13]
    )
    q = xa[6:10]
    phi_h = 0.5 * dt_s * wm + np.cross(w0, wm) * dt_s * dt_s / 48.0
    phi_1 = dt_s * wm + np.cross(w0, w1) * dt_s * dt_s / 12.0
    a = quat_to_rotmat(quat_mul(q, quat_exp(phi_h))) @ fm + np.array([0.0, 0.0, -gravity_mps2])
    out = xa[:_NOMINAL].copy()
    out[0:3] = xa[0:3] + xa[3:6] * dt_s + 0.5 * dt_s * dt_s * a
    out[3:6] = xa[3:6] + a * dt_s
    out[6:10] = quat_normalize(quat_mul(q, quat_exp(phi_1)))
    return out


def propagation_jacobian(  # noqa: PLR0917 - same arguments as propagate_nominal
    x: ArrayLike,
    gyro0_rad_s: ArrayLike,
    accel0_mps2: ArrayLike,
    gyro1_rad_s: ArrayLike,
    accel1_mps2: ArrayLike,
    dt_s: float,
) -> FloatArray:
    """Exact error-state Jacobian ``F`` (15, 15) of :func:`propagate_nominal`.

    With ``w0``, ``w1`` the bias-corrected gyro samples, ``wm`` their mean, ``f`` the bias-corrected mean
    specific force, the rotation vectors ``phi_h = wm dt/2 + (w0 x wm) dt^2/48`` and
    ``phi_1 = wm dt + (w0 x w1) dt^2/12``, ``Rh = R(q ⊗ exp(phi_h))``, ``R1 = R(q ⊗ exp(phi_1))`` and
    ``fn = Rh f``:

    * a navigation-frame attitude error rotates ``fn``: ``dv/dtheta = -[fn]x dt``; it passes unchanged;
    * ``dv/dba = -Rh dt``;
    * a gyro-bias error changes ``phi`` by ``D dbg`` (``D_h = -dt/2 I + [wm - w0]x dt^2/48``,
      ``D_1 = -dt I - [w0 - w1]x dt^2/12``), i.e. the attitude by ``R Jr(phi) D dbg`` (right Jacobian of
      SO(3)), so ``dv/dbg = -[fn]x Rh Jr(phi_h) D_h dt`` and ``dtheta1/dbg = R1 Jr(phi_1) D_1``;
    * position rows are ``dt/2`` times the velocity rows, plus ``dt`` for the velocity.
    """
    xa = np.asarray(x, dtype=np.float64)
    w0 = np.asarray(gyro0_rad_s, dtype=np.float64) - xa[13:16]
    w1 = np.asarray(gyro1_rad_s, dtype=np.float64) - xa[13:16]
    wm = 0.5 * (w0 + w1)
    f = (
        0.5 * (np.asarray(accel0_mps2, dtype=np.float64) + np.asarray(accel1_mps2, dtype=np.float64))
        - xa[10:13]
    )
    q = xa[6:10]
    dt = dt_s
    phi_h = 0.5 * dt * wm + np.cross(w0, wm) * dt * dt / 48.0
    phi_1 = dt * wm + np.cross(w0, w1) * dt * dt / 12.0
    rh = quat_to_rotmat(quat_mul(q, quat_exp(phi_h)))
    r1 = quat_to_rotmat(quat_normalize(quat_mul(q, quat_exp(phi_1))))
    d_h = -0.5 * dt * np.eye(3) + skew(wm - w0) * dt * dt / 48.0
    d_1 = -dt * np.eye(3) - skew(w0 - w1) * dt * dt / 12.0
    fn = rh @ f
    sk = skew(fn)
    dvdbg = -dt * sk @ rh @ right_jacobian(phi_h) @ d_h
    F = np.eye(_CORE)
    F[0:3, 3:6] = dt * np.eye(3)
    F[0:3, 6:9] = -0.5 * dt * dt * sk
    F[0:3, 9:12] = -0.5 * dt * dt * rh
    F[0:3, 12:15] = 0.5 * dt * dvdbg
    F[3:6, 6:9] = -dt * sk
    F[3:6, 9:12] = -dt * rh
    F[3:6, 12:15] = dvdbg
    F[6:9, 12:15] = r1 @ right_jacobian(phi_1) @ d_1
    return F


def process_noise(dt_s: float, config: EkfConfig) -> FloatArray:
    """Discrete process noise ``Q`` (15, 15) of one step of ``dt_s`` (white accelerometer noise drives
    velocity and, integrated, position; gyro noise the attitude; the biases random-walk)."""
    va = config.accel_noise_density_mps2_rthz**2
    q = np.zeros((_CORE, _CORE))
    eye = np.eye(3)
    q[0:3, 0:3] = va * dt_s**3 / 3.0 * eye
    q[0:3, 3:6] = q[3:6, 0:3] = va * dt_s**2 / 2.0 * eye
    q[3:6, 3:6] = va * dt_s * eye
    q[6:9, 6:9] = config.gyro_noise_density_rad_s_rthz**2 * dt_s * eye
    q[9:12, 9:12] = config.accel_bias_rw_mps2_s_rthz**2 * dt_s * eye
    q[12:15, 12:15] = config.gyro_bias_rw_rad_s2_rthz**2 * dt_s * eye
    return q


def speed_measurement(
    x: ArrayLike, start_clone: int, end_clone: int, window_s: float, component: str = "total"
) -> tuple[float, FloatArray]:
    """Window speed of the clone displacement and its Jacobian ``(15 + 3k,)``.

    ``component``: ``total`` ``|d| / W``, ``horizontal`` ``|d_xy| / W`` or ``vertical`` ``|d_z| / W``
    with ``d = c[end_clone] - c[start_clone]`` (clone indices into the state, oldest first).
    """
    xa = np.asarray(x, dtype=np.float64)
    k = (xa.shape[0] - _NOMINAL) // 3
    d = (
        xa[_NOMINAL + 3 * end_clone : _NOMINAL + 3 * end_clone + 3]
        - xa[_NOMINAL + 3 * start_clone : _NOMINAL + 3 * start_clone + 3]
    )
    mask = {
        "total": np.array([1.0, 1.0, 1.0]),
        "horizontal": np.array([1.0, 1.0, 0.0]),
        "vertical": np.array([0.0, 0.0, 1.0]),
    }
    if component not in mask:
        raise ConfigError(f"component must be total, horizontal or vertical, got {component!r}")
    dm = d * mask[component]
    rho = float(np.linalg.norm(dm))
    H = np.zeros(_CORE + 3 * k)
    g = dm / (rho * window_s)
    H[_CORE + 3 * end_clone : _CORE + 3 * end_clone + 3] = g
    H[_CORE + 3 * start_clone : _CORE + 3 * start_clone + 3] = -g
    return rho / window_s, H


def zupt_measurement(x: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """``h(x) = v`` (3,) and its Jacobian (3, 15 + 3k)."""
    xa = np.asarray(x, dtype=np.float64)
    H = np.zeros((3, xa.shape[0] - 1))
    H[:, 3:6] = np.eye(3)
    return xa[3:6].copy(), H


def position_measurement(x: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """``h(x) = p`` (3,) and its Jacobian (3, 15 + 3k)."""
    xa = np.asarray(x, dtype=np.float64)
    H = np.zeros((3, xa.shape[0] - 1))
    H[:, 0:3] = np.eye(3)
    return xa[0:3].copy(), H


# --------------------------------------------------------------------------------------------------
# Chi-square quantile (no SciPy in the core)


def _gamma_p(a: float, x: float) -> float:
    """Regularised lower incomplete gamma ``P(a, x)`` (series / Lentz continued fraction)."""
    if x <= 0.0:
        return 0.0
    log_pref = -x + a * math.log(x) - math.lgamma(a)
    if x < a + 1.0:
        term = 1.0 / a
        total = term
        ap = a
        for _ in range(100_000):
            ap += 1.0
            term *= x / ap
            total += term
            if abs(term) < abs(total) * 1e-16:
                break
        return min(1.0, total * math.exp(log_pref))
    tiny = 1e-300
    b = x + 1.0 - a
    c = 1.0 / tiny
    d = 1.0 / b
    h = d
    for i in range(1, 100_000):
        an = -i * (i - a)
        b += 2.0
        d = an * d + b
        d = tiny if abs(d) < tiny else d
        c = b + an / c
        c = tiny if abs(c) < tiny else c
        d = 1.0 / d
        delta = d * c
        h *= delta
        if abs(delta - 1.0) < 1e-16:
            break
    return max(0.0, 1.0 - math.exp(log_pref) * h)


def chi2_quantile(probability: float, dof: int) -> float:
    """Inverse CDF of the chi-square distribution with ``dof`` degrees of freedom (``inf`` for 1)."""
    if not 0.0 <= probability <= 1.0 or dof < 1:
        raise ConfigError(
            f"chi2_quantile needs probability in [0, 1] and dof >= 1, got {probability!r}, {dof!r}"
        )
    if probability == 1.0:
        return math.inf
    if probability == 0.0:
        return 0.0
    a = 0.5 * dof
    lo, hi = 0.0, max(1.0, 2.0 * dof)
    while _gamma_p(a, 0.5 * hi) < probability:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if _gamma_p(a, 0.5 * mid) < probability:
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-13 * hi:
            break
    return 0.5 * (lo + hi)


# --------------------------------------------------------------------------------------------------
# Forward-pass record (for the RTS smoother)


_TRIU = np.triu_indices(_CORE)
_F_ROWS = 9  # rows 9..14 of F (the biases) are identity


def _pack_cov(P: FloatArray) -> FloatArray:
    return np.asarray(P[_TRIU], dtype=np.float64)


def _unpack_cov(packed: FloatArray) -> FloatArray:
    P = np.zeros((_CORE, _CORE))
    P[_TRIU] = packed
    return P + P.T - np.diag(np.diag(P))


class ForwardRecord:
    """Per-step record of a forward pass (``InsEkf(record=True)``), for the RTS smoother.

    Step ``k`` (0 = initialisation, then one per used IMU sample): time ``t_ns[k]``, nominal core
    prior/posterior (16,), core covariance prior (after propagation, before any update) and posterior
    (after every update at that sample) (15, 15), and the transition ``F[k]`` (15, 15) from step
    ``k - 1`` to ``k`` (identity for a gap). Covariances are stored packed (upper triangle) and ``F``
    without its constant bias rows: about 3.3 kB per step (20 MB per minute at 100 Hz).
    """

    def __init__(self) -> None:
        self._n = 0
        self._cap = 0
        self._t = np.zeros(0, dtype=np.int64)
        self._x_prior = np.zeros((0, _NOMINAL))
        self._x_post = np.zeros((0, _NOMINAL))
        self._p_prior = np.zeros((0, _TRIU[0].shape[0]))
        self._p_post = np.zeros((0, _TRIU[0].shape[0]))
        self._f = np.zeros((0, _F_ROWS, _CORE))

    def __len__(self) -> int:
        return self._n

    def _grow(self) -> None:
        cap = max(1024, 2 * self._cap)
        for name in ("_t", "_x_prior", "_x_post", "_p_prior", "_p_post", "_f"):
            old = getattr(self, name)
            new = np.zeros((cap, *old.shape[1:]), dtype=old.dtype)
            new[: self._n] = old[: self._n]
            setattr(self, name, new)
        self._cap = cap

    def _append(self, t_ns: int, x_prior: FloatArray, p_prior: FloatArray, f: FloatArray) -> None:
        if self._n == self._cap:
            self._grow()
        k = self._n
        self._t[k] = t_ns
        self._x_prior[k] = x_prior
        self._p_prior[k] = _pack_cov(p_prior)
        self._f[k] = f[:_F_ROWS]
        self._x_post[k] = x_prior
        self._p_post[k] = self._p_prior[k]
        self._n += 1

    def _set_post(self, k: int, x_post: FloatArray, p_post: FloatArray) -> None:
        self._x_post[k] = x_post
        self._p_post[k] = _pack_cov(p_post)

    def _truncate(self, n: int) -> None:
        self._n = min(self._n, n)

    @property
    def t_ns(self) -> IntArray:
        """Step times (n,)."""
        return self._t[: self._n].copy()

    @property
    def x_prior(self) -> FloatArray:
        """Nominal core priors (n, 16)."""
        return self._x_prior[: self._n].copy()

    @property
    def x_post(self) -> FloatArray:
        """Nominal core posteriors (n, 16)."""
        return self._x_post[: self._n].copy()

    def prior_covariance(self, k: int) -> FloatArray:
        """Core covariance (15, 15) after propagation to step ``k``."""
        return _unpack_cov(self._p_prior[k])

    def posterior_covariance(self, k: int) -> FloatArray:
        """Core covariance (15, 15) after the updates at step ``k``."""
        return _unpack_cov(self._p_post[k])

    def transition(self, k: int) -> FloatArray:
        """``F`` (15, 15) from step ``k - 1`` to ``k``."""
        F = np.eye(_CORE)
        F[:_F_ROWS] = self._f[k]
        return F


# --------------------------------------------------------------------------------------------------
# The filter


@dataclass
class _Snapshot:
    seq: int
    fs: FloatArray
    ist: IntArray


@dataclass(frozen=True, eq=False)
class _FixEvent:
    t_ns: int
    position_m: FloatArray
    covariance_m2: FloatArray


@dataclass
class _Pending:
    t_apply_ns: int
    event: SpeedMeasurement | _FixEvent


_PY_COUNTERS = (
    "imu_before_init",
    "initializations",
    "resets",
    "speed_in",
    "speed_rejected_non_finite",
    "speed_rejected_invalid",
    "speed_ignored_mode",
    "speed_not_initialized",
    "speed_misaligned",
    "speed_held",
    "speed_pending_overflow",
    "speed_too_late",
    "fix_in",
    "fix_rejected_non_finite",
    "fix_rejected_invalid",
    "fix_not_initialized",
    "fix_held",
    "fix_pending_overflow",
    "fix_too_late",
    "rollbacks",
    "replayed_samples",
)


def _as_vec(name: str, value: ArrayLike, shape: tuple[int, ...]) -> FloatArray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != shape:
        raise ConfigError(f"{name} must have shape {shape}, got {arr.shape}")
    return arr


class InsEkf:
    """The error-state EKF (module docstring); see :class:`EkfConfig` for every parameter.

    ``record=True`` stores the forward pass (:attr:`record`) for the RTS smoother; samples are then
    processed one by one (slower, same results).

    Speed measurements (``on_speed``, mode ``cnn``) are handled by time:

    * ``t_end`` later than the newest IMU sample: held (at most ``max_pending``) and applied when the
      IMU reaches ``t_end``;
    * ``t_end`` at the newest sample: applied now;
    * older: rolled back to the snapshot at ``t_end``, applied, inputs replayed; if ``t_end`` is more
      than ``max_speed_delay_s`` old or its snapshot is gone, rejected as too late (``speed_too_late``);
    * ends not on clone instants, or ``t_end - t_start`` not the window: rejected (``speed_misaligned``);
      no clone at an end (after a gap or just after initialisation): ``speed_no_clone``;
    * predicted displacement below ``speed_min_displacement_m`` in a component: that component is
      skipped and counted (``speed_near_zero``); the ZUPTs cover standing still.

    With both horizontal and vertical parts given, the update uses ``[|dp_xy|, |dp_z|] / W`` (the total
    is implied by them); with one part, ``[|dp|, part] / W``; with none, ``|dp| / W``.
    """

    def __init__(self, config: EkfConfig | None = None, *, record: bool = False) -> None:
        cfg = config if config is not None else EkfConfig()
        if not isinstance(cfg, EkfConfig):
            raise ConfigError(f"config must be an EkfConfig, got {type(cfg).__name__}")
        self._cfg = cfg
        self._record_enabled = bool(record)
        self._build_params()
        self._allocate()

    # ---- setup ----

    def _build_params(self) -> None:
        cfg = self._cfg
        kmax = cfg.max_clones
        nmax = _CORE + 3 * kmax
        nstill = round(cfg.still_window_s * cfg.rate_hz)
        pi = np.zeros(kn.PI_SIZE, dtype=np.int64)
        off = _NOMINAL
        pi[kn.PI_OFF_C] = off
        off += 3 * kmax
        pi[kn.PI_OFF_P] = off
        off += nmax * nmax
        pi[kn.PI_OFF_PREV] = off
        off += 6
        pi[kn.PI_OFF_STILL] = off
        off += 6 * nstill
        pi[kn.PI_OFF_STATS] = off
        off += kn.STATS_SIZE
        pi[kn.PI_OFF_SCR] = off
        off += kn.SCR_SIZE
        pi[kn.PI_OFF_N] = off
        off += nmax
        self._fs_size = off
        pi[kn.PI_KMAX] = kmax
        pi[kn.PI_NMAX] = nmax
        pi[kn.PI_NSTILL] = nstill
        pi[kn.PI_CLONE_NS] = cfg.clone_interval_ns
        pi[kn.PI_KEEP_NS] = cfg.window_ns + cfg.max_speed_delay_ns
        pi[kn.PI_WINDOW_NS] = cfg.window_ns
        pi[kn.PI_MAX_DT_NS] = _to_ns(cfg.max_dt_s)
        pi[kn.PI_MODE] = {
            SpeedMode.CNN: kn.MODE_CNN,
            SpeedMode.CONSTANT: kn.MODE_CONSTANT,
            SpeedMode.NONE: kn.MODE_NONE,
        }[cfg.speed_mode]
        pi[kn.PI_ZUPT] = int(cfg.zupt_enabled)
        pi[kn.PI_PERIOD_NS] = cfg.period_ns
        pi[kn.PI_RECORD] = int(self._record_enabled)
        samples_kept = (cfg.max_speed_delay_ns + 2 * cfg.clone_interval_ns) * cfg.rate_hz / NS_PER_S
        pi[kn.PI_LOG_CAP] = 2 * math.ceil(samples_kept) + 64
        pi[kn.PI_OFF_CT] = kn.IST_SIZE
        pi[kn.PI_OFF_TC] = kn.IST_SIZE + kmax
        pi[kn.PI_GATE_ZUPT] = int(cfg.gate_zupt)
        pi[kn.PI_GATE_FIX] = int(cfg.gate_fix)
        pi[kn.PI_GATE_RECOVERY] = cfg.gate_recovery_count
        pi[kn.PI_OC] = int(cfg.observability_constrained)
        self._ist_size = kn.IST_SIZE + kmax + kn.TC_COUNT
        pf = np.zeros(kn.PF_SIZE)
        pf[kn.PF_G] = cfg.gravity_mps2
        pf[kn.PF_VAR_G] = cfg.gyro_noise_density_rad_s_rthz**2
        pf[kn.PF_VAR_A] = cfg.accel_noise_density_mps2_rthz**2
        pf[kn.PF_VAR_BG] = cfg.gyro_bias_rw_rad_s2_rthz**2
        pf[kn.PF_VAR_BA] = cfg.accel_bias_rw_mps2_s_rthz**2
        pf[kn.PF_ZUPT_VAR] = cfg.zupt_sigma_mps**2
        pf[kn.PF_STILL_ACC_STD] = cfg.still_accel_std_max_mps2
        pf[kn.PF_STILL_GYRO] = cfg.still_gyro_norm_max_rad_s
        pf[kn.PF_CONST_SPEED] = cfg.constant_speed_mps
        pf[kn.PF_CONST_VAR] = cfg.constant_speed_sigma_mps**2
        pf[kn.PF_WINDOW_S] = cfg.window_ns / NS_PER_S
        pf[kn.PF_MIN_DISP] = cfg.speed_min_displacement_m
        pf[kn.PF_GAP_VEL_VAR] = cfg.gap_velocity_sigma_mps**2
        pf[kn.PF_GAP_ATT_RATE_VAR] = cfg.gap_attitude_rate_sigma_rad_s**2
        pf[kn.PF_ZUPT_VETO] = cfg.zupt_veto_speed_mps
        pf[kn.PF_DIV_SPEED] = cfg.divergence_speed_mps
        pf[kn.PF_DIV_BA] = cfg.divergence_accel_bias_mps2
        pf[kn.PF_DIV_BG] = cfg.divergence_gyro_bias_rad_s
        pf[kn.PF_INIT_VAR_BA] = cfg.initial_accel_bias_sigma_mps2**2
        pf[kn.PF_INIT_VAR_BG] = cfg.initial_gyro_bias_sigma_rad_s**2
        floors = (
            cfg.position_sigma_min_m,
            cfg.velocity_sigma_min_mps,
            cfg.attitude_sigma_min_rad,
            cfg.accel_bias_sigma_min_mps2,
            cfg.gyro_bias_sigma_min_rad_s,
        )
        ceilings = (
            cfg.position_sigma_max_m,
            cfg.velocity_sigma_max_mps,
            cfg.attitude_sigma_max_rad,
            cfg.accel_bias_sigma_max_mps2,
            cfg.gyro_bias_sigma_max_rad_s,
        )
        for i in range(5):
            pf[kn.PF_FLOOR + i] = floors[i] ** 2
            pf[kn.PF_CEIL + i] = ceilings[i] ** 2
        for m in range(1, 7):
            pf[kn.PF_GATE + m] = chi2_quantile(cfg.gating_probability, m)
        self._pf = pf
        self._pi = pi

    def _allocate(self) -> None:
        cap = int(self._pi[kn.PI_LOG_CAP])
        self._fs = np.zeros(self._fs_size)
        self._ist = np.zeros(self._ist_size, dtype=np.int64)
        self._arr = np.zeros(kn.AC_COUNT, dtype=np.int64)
        self._log_t = np.zeros(cap, dtype=np.int64)
        self._log_u = np.zeros((cap, 6))
        self._snapshots: list[_Snapshot] = []
        self._snap_times: list[int] = []
        self._events: list[tuple[int, SpeedMeasurement | _FixEvent]] = []
        self._pending: list[_Pending] = []
        self._py = dict.fromkeys(_PY_COUNTERS, 0)
        self._initialized = False
        n_init = round(self._cfg.init_still_window_s * self._cfg.rate_hz)
        self._init_t = np.zeros(n_init, dtype=np.int64)
        self._init_u = np.zeros((n_init, 6))
        self._init_count = 0
        self._init_last_t = _INT64_MIN
        self._record: ForwardRecord | None = ForwardRecord() if self._record_enabled else None
        self._record_seq0 = 0
        self._status1 = np.zeros(1, dtype=np.int64)
        self._out = np.zeros(8)

    # ---- properties ----

    @property
    def config(self) -> EkfConfig:
        """The configuration."""
        return self._cfg

    @property
    def initialized(self) -> bool:
        """Whether the filter has a state (from :meth:`initialize` or a still interval)."""
        return self._initialized

    @property
    def t_ns(self) -> int:
        """Time of the newest processed IMU sample (ns); 0 before initialisation."""
        return int(self._ist[kn.IST_T]) if self._initialized else 0

    @property
    def is_still(self) -> bool:
        """Whether the still detector fired at the newest sample."""
        return bool(self._ist[kn.IST_STILL])

    @property
    def counters(self) -> dict[str, int]:
        """Every counter: arrivals (never rolled back) and the filter timeline (replayed exactly)."""
        tc = int(self._pi[kn.PI_OFF_TC])
        out = {
            "imu_in": int(self._arr[kn.AC_IMU_IN]),
            "rejected_non_finite": int(self._arr[kn.AC_NON_FINITE]),
            "rejected_dt_nonpositive": int(self._arr[kn.AC_DT_NONPOSITIVE]),
        }
        for i, name in enumerate(kn.TC_NAMES):
            out[name] = int(self._ist[tc + i])
        out.update(self._py)
        return out

    @property
    def last_nis(self) -> float:
        """NIS of the last applied update of any kind (nan before the first)."""
        if not self._initialized:
            return math.nan
        cnt = self._stats()
        return float(cnt[-1]) if any(cnt[3 * k + 2] > 0 for k in range(len(kn.KIND_NAMES))) else math.nan

    def _stats(self) -> FloatArray:
        off = int(self._pi[kn.PI_OFF_STATS])
        return self._fs[off : off + kn.STATS_SIZE]

    def nis_summary(self) -> dict[str, dict[str, float]]:
        """Per update kind (``zupt``, ``speed``, ``fix``, ``constant_speed``, ``speed_zupt``): count of
        applied updates, their mean NIS and the last NIS."""
        st = self._stats()
        out: dict[str, dict[str, float]] = {}
        for k, name in enumerate(kn.KIND_NAMES):
            cnt = float(st[3 * k + 2])
            out[name] = {
                "count": cnt,
                "mean_nis": float(st[3 * k + 1] / cnt) if cnt > 0 else math.nan,
                "last_nis": float(st[3 * k]) if cnt > 0 else math.nan,
            }
        return out

    @property
    def record(self) -> ForwardRecord:
        """The forward-pass record (``record=True``), posterior of the newest step filled in."""
        if self._record is None:
            raise ConfigError("this InsEkf was created without record=True")
        if self._initialized and len(self._record) > 0:
            self._record._set_post(len(self._record) - 1, self._fs[:_NOMINAL].copy(), self._core_cov())
        return self._record

    def _cov(self) -> FloatArray:
        nmax = int(self._pi[kn.PI_NMAX])
        off = int(self._pi[kn.PI_OFF_P])
        return self._fs[off : off + nmax * nmax].reshape(nmax, nmax)

    def _core_cov(self) -> FloatArray:
        return np.array(self._cov()[:_CORE, :_CORE])

    def nominal_state(self) -> FloatArray:
        """Copy of the nominal core ``[p, v, q_wxyz, ba, bg]`` (16,)."""
        return self._fs[:_NOMINAL].copy()

    def augmented_state(self) -> FloatArray:
        """Copy of the nominal core followed by the clone positions (16 + 3k,)."""
        k = int(self._ist[kn.IST_NCLONE])
        off = int(self._pi[kn.PI_OFF_C])
        return np.concatenate([self._fs[:_NOMINAL], self._fs[off : off + 3 * k]])

    def covariance(self, full: bool = False) -> FloatArray:
        """Copy of the core covariance (15, 15), or with ``full`` the augmented one (15 + 3k, 15 + 3k)."""
        n = _CORE + 3 * int(self._ist[kn.IST_NCLONE]) if full else _CORE
        return np.array(self._cov()[:n, :n])

    def clone_times_ns(self) -> IntArray:
        """Times of the clones in the state (k,), oldest first."""
        off = int(self._pi[kn.PI_OFF_CT])
        return self._ist[off : off + int(self._ist[kn.IST_NCLONE])].copy()

    # ---- initialisation ----

    def reset(self) -> None:
        """Forget everything (state, history, pending measurements, counters except ``resets``)."""
        resets = self._py["resets"] + 1
        self._allocate()
        self._py["resets"] = resets

    def initialize(  # noqa: PLR0917 - the positional signature the ROS node codes against
        self,
        t_ns: int,
        position_m: ArrayLike,
        velocity_mps: ArrayLike,
        orientation_wxyz: ArrayLike,
        accel_bias_mps2: ArrayLike | None = None,
        gyro_bias_rad_s: ArrayLike | None = None,
        covariance: ArrayLike | None = None,
    ) -> None:
        """Start from a given state at ``t_ns``; biases default to zero, ``covariance`` (15, 15) to
        :meth:`EkfConfig.initial_covariance`. Clears the history (clones, snapshots, pending)."""
        p = _as_vec("position_m", position_m, (3,))
        v = _as_vec("velocity_mps", velocity_mps, (3,))
        q = _as_vec("orientation_wxyz", orientation_wxyz, (4,))
        ba = np.zeros(3) if accel_bias_mps2 is None else _as_vec("accel_bias_mps2", accel_bias_mps2, (3,))
        bg = np.zeros(3) if gyro_bias_rad_s is None else _as_vec("gyro_bias_rad_s", gyro_bias_rad_s, (3,))
        P0 = (
            self._cfg.initial_covariance()
            if covariance is None
            else _as_vec("covariance", covariance, (15, 15))
        )
        if not all(np.all(np.isfinite(a)) for a in (p, v, q, ba, bg, P0)):
            raise ConfigError("initialize: every value must be finite")
        if np.linalg.norm(q) < 0.5:
            raise ConfigError("initialize: orientation_wxyz must be (close to) a unit quaternion")
        if not np.allclose(P0, P0.T, atol=1e-12 * max(1.0, float(np.max(np.abs(P0))))):
            raise ConfigError("initialize: covariance must be symmetric")
        if np.min(np.linalg.eigvalsh(0.5 * (P0 + P0.T))) <= 0.0:
            raise ConfigError("initialize: covariance must be positive definite")
        self._start(int(t_ns), p, v, quat_normalize(q), ba, bg, 0.5 * (P0 + P0.T), None)

    def _start(  # noqa: PLR0917
        self,
        t_ns: int,
        p: FloatArray,
        v: FloatArray,
        q: FloatArray,
        ba: FloatArray,
        bg: FloatArray,
        P0: FloatArray,
        samples: FloatArray | None,
    ) -> None:
        fs, ist, pi = self._fs, self._ist, self._pi
        fs[:] = 0.0
        tc = int(pi[kn.PI_OFF_TC])
        counters = ist[tc : tc + kn.TC_COUNT].copy()
        ist[:] = 0
        ist[tc : tc + kn.TC_COUNT] = counters
        fs[0:3], fs[3:6], fs[6:10], fs[10:13], fs[13:16] = p, v, q, ba, bg
        self._cov()[:_CORE, :_CORE] = P0
        ist[kn.IST_T] = t_ns
        if samples is not None:
            off_prev = int(pi[kn.PI_OFF_PREV])
            fs[off_prev : off_prev + 6] = samples[-1]
            ist[kn.IST_HAVE_PREV] = 1
            nstill = int(pi[kn.PI_NSTILL])
            tail = samples[-nstill:]
            off_s = int(pi[kn.PI_OFF_STILL])
            fs[off_s : off_s + 6 * tail.shape[0]] = tail.ravel()
            ist[kn.IST_STILL_COUNT] = tail.shape[0]
            ist[kn.IST_STILL_IDX] = tail.shape[0] % nstill
        self._snapshots = []
        self._snap_times = []
        self._events = []
        self._pending = []
        self._initialized = True
        self._py["initializations"] += 1
        seq = int(self._arr[kn.AC_LOG_SEQ]) - 1
        kn.nullspace_init(fs, ist, pi)
        if t_ns % self._cfg.clone_interval_ns == 0:
            kn.add_clone(fs, ist, pi, t_ns)
        self._take_snapshot(t_ns, seq)
        if self._record is not None:
            self._record = ForwardRecord()
            self._record_seq0 = seq
            self._record._append(t_ns, fs[:_NOMINAL].copy(), self._core_cov(), np.eye(_CORE))

    def _pre_init(self, t_ns: int, gyro: ArrayLike, accel: ArrayLike) -> bool:
        """Collect the first still interval: accel mean -> roll/pitch, config yaw, gyro mean -> bias."""
        self._arr[kn.AC_IMU_IN] += 1
        g = np.asarray(gyro, dtype=np.float64).reshape(3)
        a = np.asarray(accel, dtype=np.float64).reshape(3)
        if not (np.all(np.isfinite(g)) and np.all(np.isfinite(a))):
            self._arr[kn.AC_NON_FINITE] += 1
            return False
        if t_ns <= self._init_last_t:
            self._arr[kn.AC_DT_NONPOSITIVE] += 1
            return False
        cfg = self._cfg
        n = self._init_t.shape[0]
        if self._init_count > 0 and t_ns - self._init_last_t > _to_ns(cfg.max_dt_s):
            self._init_count = 0
        self._py["imu_before_init"] += 1
        self._init_last_t = t_ns
        k = self._init_count % n
        self._init_t[k] = t_ns
        self._init_u[k, :3] = g
        self._init_u[k, 3:] = a
        self._init_count += 1
        if self._init_count < n:
            return True
        order = (np.arange(n) + self._init_count) % n
        u = self._init_u[order]
        acc = u[:, 3:]
        mean_a = acc.mean(axis=0)
        std_a = math.sqrt(float(np.sum(acc.var(axis=0))))
        gyro_max = float(np.max(np.linalg.norm(u[:, :3], axis=1)))
        norm_a = float(np.linalg.norm(mean_a))
        if (
            std_a <= cfg.still_accel_std_max_mps2
            and gyro_max <= cfg.still_gyro_norm_max_rad_s
            and abs(norm_a - cfg.gravity_mps2) <= 0.1 * cfg.gravity_mps2
        ):
            roll, pitch = roll_pitch_from_accel(mean_a)
            q = quat_from_euler_rpy(roll, pitch, cfg.initial_yaw_rad)
            bg, var_bg = self._still_gyro_bias(u[:, :3])
            P0 = cfg.initial_covariance()
            P0[12:15, 12:15] = np.diag(var_bg)
            self._start(t_ns, np.zeros(3), np.zeros(3), q, np.zeros(3), bg, P0, u)
        return True

    def _still_gyro_bias(self, gyro: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Gyro bias (3,) and its variance (3,) from a still interval ``gyro`` (n, 3).

        The interval mean is a measurement of the bias whose variance is ``s^2 / n_eff`` per axis, with
        ``s^2`` the sample variance and ``n_eff = n * min(1, white / s^2)`` (``white`` the per-sample
        white-noise variance): on a table the spread is the sensor noise and the mean is good to
        ``sigma / sqrt(n)``; in a hand, the spread is real rotation (tremor), the samples are
        correlated and the mean says little. It is fused with the prior ``N(0, initial sigma^2)``.
        """
        cfg = self._cfg
        n = gyro.shape[0]
        mean = gyro.mean(axis=0)
        s2 = np.maximum(gyro.var(axis=0), 1e-30)
        white = max(cfg.gyro_noise_density_rad_s_rthz**2 * cfg.rate_hz, 1e-30)
        n_eff = n * np.minimum(1.0, white / s2)
        var_m = s2 / n_eff
        var_p = cfg.initial_gyro_bias_sigma_rad_s**2
        gain = var_p / (var_p + var_m)
        return np.asarray(gain * mean, dtype=np.float64), np.asarray(gain * var_m, dtype=np.float64)

    # ---- IMU ----

    def on_imu(self, t_ns: int, gyro_rad_s: ArrayLike, accel_mps2: ArrayLike) -> bool:
        """One grid sample: gyro (3,) rad/s, specific force (3,) m/s^2. Returns whether it was used
        (before initialisation: collected for the still initialisation)."""
        t = int(t_ns)
        if not self._initialized:
            return self._pre_init(t, gyro_rad_s, accel_mps2)
        g = gyro_rad_s if isinstance(gyro_rad_s, np.ndarray) else np.asarray(gyro_rad_s, dtype=np.float64)
        a = accel_mps2 if isinstance(accel_mps2, np.ndarray) else np.asarray(accel_mps2, dtype=np.float64)
        if g.shape != (3,) or a.shape != (3,):
            raise ConfigError(f"gyro_rad_s and accel_mps2 must have shape (3,), got {g.shape} and {a.shape}")
        st = int(
            kn.imu_one(
                self._fs,
                self._ist,
                self._arr,
                self._pf,
                self._pi,
                t,
                float(g[0]),
                float(g[1]),
                float(g[2]),
                float(a[0]),
                float(a[1]),
                float(a[2]),
                self._log_t,
                self._log_u,
            )
        )
        if st > 0:
            self._after_sample(st, int(self._arr[kn.AC_LOG_SEQ]) - 1, live=True)
        return st > 0

    def on_imu_batch(
        self, t_ns: ArrayLike, gyro_rad_s: ArrayLike, accel_mps2: ArrayLike
    ) -> NDArray[np.bool_]:
        """Samples ``t_ns`` (n,), gyro (n, 3), accel (n, 3): the same as ``n`` calls of :meth:`on_imu`
        (bit-identical state), much faster. Returns the per-sample ``used`` flags (n,)."""
        t = np.asarray(t_ns)
        if t.ndim != 1 or not np.issubdtype(t.dtype, np.integer):
            raise ConfigError(f"t_ns must be a 1-D integer array, got {t.dtype} {t.shape}")
        n = t.shape[0]
        g = np.asarray(gyro_rad_s, dtype=np.float64)
        a = np.asarray(accel_mps2, dtype=np.float64)
        if g.shape != (n, 3) or a.shape != (n, 3):
            raise ConfigError(f"gyro and accel must have shape ({n}, 3), got {g.shape} and {a.shape}")
        t64 = np.ascontiguousarray(t, dtype=np.int64)
        u = np.ascontiguousarray(np.concatenate([g, a], axis=1))
        status = np.zeros(n, dtype=np.int64)
        i = 0
        while i < n and not self._initialized:
            status[i] = 1 if self._pre_init(int(t64[i]), u[i, :3], u[i, 3:]) else -1
            i += 1
        if i < n:
            self._run_kernel(t64, u, i, status=status, live=True, seq_base=-1)
        return np.asarray(status > 0)

    def on_imu_batch_states(
        self, t_ns: IntArray, gyro_rad_s: FloatArray, accel_mps2: FloatArray
    ) -> tuple[NDArray[np.bool_], FloatArray, FloatArray]:
        """:meth:`on_imu_batch` that also returns, for every sample, what :meth:`nominal_state` (16,)
        and :meth:`covariance` (15, 15) would return right after the per-sample :meth:`on_imu` call:
        ``used`` (n,), ``states`` (n, 16) and ``covariances`` (n, 15, 15), the rows of samples not used
        or before initialisation left NaN. Bit-identical to n calls of :meth:`on_imu` (the odometry
        pipeline's batch path, :mod:`deep_speed_ins.pipeline.odometry`)."""
        t = np.asarray(t_ns)
        if t.ndim != 1 or not np.issubdtype(t.dtype, np.integer):
            raise ConfigError(f"t_ns must be a 1-D integer array, got {t.dtype} {t.shape}")
        n = t.shape[0]
        g = np.asarray(gyro_rad_s, dtype=np.float64)
        a = np.asarray(accel_mps2, dtype=np.float64)
        if g.shape != (n, 3) or a.shape != (n, 3):
            raise ConfigError(f"gyro and accel must have shape ({n}, 3), got {g.shape} and {a.shape}")
        t64 = np.ascontiguousarray(t, dtype=np.int64)
        u = np.empty((n, 6))
        u[:, :3] = g
        u[:, 3:] = a
        status = np.zeros(n, dtype=np.int64)
        out_x = np.empty((n, _NOMINAL))  # the kernel fills the rows of used samples; NaN below
        out_p = np.empty((n, _CORE, _CORE))
        filled = np.zeros(n, dtype=np.bool_)
        i = 0
        while i < n and not self._initialized:
            status[i] = 1 if self._pre_init(int(t64[i]), u[i, :3], u[i, 3:]) else -1
            if self._initialized:
                out_x[i] = self._fs[:_NOMINAL]
                out_p[i] = self._cov()[:_CORE, :_CORE]
                filled[i] = True
            i += 1
        if i < n:
            self._run_kernel(t64, u, i, status=status, live=True, seq_base=-1, out_x=out_x, out_p=out_p)
            filled[i:] = status[i:] > 0
        out_x[~filled] = np.nan
        out_p[~filled] = np.nan
        return np.asarray(status > 0), out_x, out_p

    def _run_kernel(
        self,
        t: IntArray,
        u: FloatArray,
        start: int,
        *,
        status: IntArray,
        live: bool,
        seq_base: int,
        out_x: FloatArray | None = None,
        out_p: FloatArray | None = None,
    ) -> None:
        """Feed samples ``start..`` through the kernel, stopping where Python has work (snapshot,
        held measurements, recording). ``seq_base``: log sequence of sample 0 when replaying.
        ``out_x`` (n, 16) / ``out_p`` (n, 15, 15): per-sample states and core covariances, stored
        after Python's work on a stopping sample (see :meth:`on_imu_batch_states`)."""
        n = t.shape[0]
        save = out_x is not None and out_p is not None
        ox = out_x if out_x is not None else np.zeros((0, _NOMINAL))
        op = out_p if out_p is not None else np.zeros((0, _CORE, _CORE))
        i = start
        step_stop = self._record is not None
        while i < n:
            if step_stop:
                stop_t = _INT64_MIN
            elif live and self._pending:
                stop_t = min(p.t_apply_ns for p in self._pending)
            else:
                stop_t = _INT64_MAX
            i_next = int(
                kn.imu_run_states(
                    self._fs,
                    self._ist,
                    self._arr,
                    self._pf,
                    self._pi,
                    t,
                    u,
                    i,
                    stop_t,
                    status,
                    self._log_t,
                    self._log_u,
                    live,
                    ox,
                    op,
                )
            )
            st = int(status[i_next - 1])
            if st > 0:
                seq = int(self._arr[kn.AC_LOG_SEQ]) - 1 if live else seq_base + i_next - 1
                self._after_sample(st, seq, live)
                if save:
                    ox[i_next - 1] = self._fs[:_NOMINAL]
                    op[i_next - 1] = self._cov()[:_CORE, :_CORE]
            i = i_next

    def _after_sample(self, st: int, seq: int, live: bool) -> None:
        if self._record is not None:
            scr = int(self._pi[kn.PI_OFF_SCR])
            fs = self._fs
            k = seq - self._record_seq0
            self._record._truncate(k)
            self._record._set_post(
                k - 1,
                fs[scr + kn.SCR_X_POST : scr + kn.SCR_X_POST + 16].copy(),
                fs[scr + kn.SCR_P_POST : scr + kn.SCR_P_POST + 225].reshape(15, 15).copy(),
            )
            self._record._append(
                int(self._ist[kn.IST_T]),
                fs[scr + kn.SCR_X_PRIOR : scr + kn.SCR_X_PRIOR + 16].copy(),
                fs[scr + kn.SCR_P_PRIOR : scr + kn.SCR_P_PRIOR + 225].reshape(15, 15).copy(),
                fs[scr + kn.SCR_F : scr + kn.SCR_F + 225].reshape(15, 15).copy(),
            )
        if st & kn.FLAG_CLONE:
            self._take_snapshot(int(self._ist[kn.IST_T]), seq)
        if live and self._pending:
            self._apply_due()

    # ---- history ----

    def _take_snapshot(self, t_ns: int, seq: int) -> None:
        snap = _Snapshot(seq, self._fs.copy(), self._ist.copy())
        j = bisect.bisect_left(self._snap_times, t_ns)
        if j < len(self._snap_times) and self._snap_times[j] == t_ns:
            self._snapshots[j] = snap
            return
        self._snap_times.insert(j, t_ns)
        self._snapshots.insert(j, snap)
        oldest = t_ns - self._cfg.max_speed_delay_ns - self._cfg.clone_interval_ns
        newest_seq = int(self._arr[kn.AC_LOG_SEQ]) - 1
        cap = int(self._pi[kn.PI_LOG_CAP])
        drop = 0
        while drop < len(self._snap_times) - 1 and (
            self._snap_times[drop] < oldest or self._snapshots[drop].seq < newest_seq - cap + 1
        ):
            drop += 1
        if drop:
            del self._snap_times[:drop]
            del self._snapshots[:drop]
            first_seq = self._snapshots[0].seq
            keep = bisect.bisect_left([e[0] for e in self._events], first_seq)
            del self._events[:keep]

    def _log_times(self, seq_from: int, seq_to: int) -> IntArray:
        cap = int(self._pi[kn.PI_LOG_CAP])
        idx = np.arange(seq_from, seq_to + 1) % cap
        return self._log_t[idx]

    def _replay_samples(self, seq_from: int, seq_to: int) -> None:
        """Re-run logged samples ``seq_from..seq_to`` (inclusive)."""
        if seq_to < seq_from:
            return
        cap = int(self._pi[kn.PI_LOG_CAP])
        idx = np.arange(seq_from, seq_to + 1) % cap
        t = np.ascontiguousarray(self._log_t[idx])
        u = np.ascontiguousarray(self._log_u[idx])
        status = np.zeros(t.shape[0], dtype=np.int64)
        self._run_kernel(t, u, 0, status=status, live=False, seq_base=seq_from)

    def _apply_event(self, event: SpeedMeasurement | _FixEvent) -> MeasurementResult:
        if isinstance(event, SpeedMeasurement):
            return self._speed_now(event)
        return self._fix_now(event)

    def _insert_late(self, target_seq: int, event: SpeedMeasurement | _FixEvent) -> MeasurementResult:
        """Roll back to the newest snapshot at or before ``target_seq``, replay up to that sample and
        the measurements already applied there, apply ``event``, replay the rest."""
        seqs = [s.seq for s in self._snapshots]
        j = bisect.bisect_right(seqs, target_seq) - 1
        snap = self._snapshots[j]
        self._fs[:] = snap.fs
        self._ist[:] = snap.ist
        if self._record is not None:
            self._record._truncate(snap.seq - self._record_seq0 + 1)
        newest = int(self._arr[kn.AC_LOG_SEQ]) - 1
        ev_seqs = [e[0] for e in self._events]
        ev_i = bisect.bisect_left(ev_seqs, snap.seq)
        cur = snap.seq
        result: MeasurementResult | None = None
        while True:
            while ev_i < len(self._events) and self._events[ev_i][0] == cur:
                self._apply_event(self._events[ev_i][1])
                ev_i += 1
            if cur == target_seq and result is None:
                result = self._apply_event(event)
                self._events.insert(ev_i, (cur, event))
                ev_i += 1
            if cur >= newest:
                break
            nxt = self._events[ev_i][0] if ev_i < len(self._events) else newest
            if result is None:
                nxt = min(nxt, target_seq)
            nxt = min(nxt, newest)
            self._replay_samples(cur + 1, nxt)
            cur = nxt
        replayed = newest - snap.seq
        self._py["rollbacks"] += 1
        self._py["replayed_samples"] += replayed
        assert result is not None
        return MeasurementResult(
            accepted=result.accepted,
            reason=result.reason,
            nis=result.nis,
            innovation=result.innovation,
            dof=result.dof,
            t_applied_ns=result.t_applied_ns,
            replayed_samples=replayed,
        )

    def _apply_and_log(self, event: SpeedMeasurement | _FixEvent) -> MeasurementResult:
        """Apply ``event`` at the newest sample and log it (a rollback replays it in order)."""
        result = self._apply_event(event)
        self._events.append((int(self._arr[kn.AC_LOG_SEQ]) - 1, event))
        return result

    def _hold_until_due(
        self, t_apply_ns: int, event: SpeedMeasurement | _FixEvent, kind: str
    ) -> MeasurementResult:
        """Hold a measurement for the future until the IMU reaches ``t_apply_ns``; it is applied inside
        that sample's step (:meth:`_apply_due`), before the caller sees the sample's state. The odometry
        pipeline never relies on this: it holds speeds itself so that the odometry of the sample at
        ``t_end`` is taken before the speed (``deep_speed_ins.pipeline.odometry._HeldSpeed``)."""
        if len(self._pending) >= self._cfg.max_pending:
            self._py[f"{kind}_pending_overflow"] += 1
            return MeasurementResult(False, "pending_overflow")
        self._pending.append(_Pending(t_apply_ns, event))
        self._py[f"{kind}_held"] += 1
        return MeasurementResult(False, "held_until_imu_reaches_it", pending=True)

    def _apply_due(self) -> None:
        t = int(self._ist[kn.IST_T])
        due = [p for p in self._pending if p.t_apply_ns <= t]
        if not due:
            return
        self._pending = [p for p in self._pending if p.t_apply_ns > t]
        for p in due:
            self._apply_and_log(p.event)

    # ---- speed ----

    def _speed_now(self, m: SpeedMeasurement) -> MeasurementResult:
        cfg = self._cfg
        z = np.zeros(3)
        var = np.ones(3)
        use = np.zeros(3, dtype=np.int64)
        vmin = cfg.speed_variance_min_mps2
        z[0], var[0] = m.speed_mps, max(m.variance_mps2, vmin)
        has_h = m.horizontal_mps is not None and m.horizontal_variance_mps2 is not None
        has_v = m.vertical_mps is not None and m.vertical_variance_mps2 is not None
        if has_h:
            z[1], var[1] = m.horizontal_mps, max(float(m.horizontal_variance_mps2), vmin)  # type: ignore[arg-type]
        if has_v:
            z[2], var[2] = m.vertical_mps, max(float(m.vertical_variance_mps2), vmin)  # type: ignore[arg-type]
        use[0] = 0 if (has_h and has_v) else 1
        use[1] = int(has_h)
        use[2] = int(has_v)
        out = self._out
        res = int(
            kn.speed_update(
                self._fs,
                self._ist,
                self._pf,
                self._pi,
                m.t_start_ns,
                m.t_end_ns,
                z,
                var,
                use,
                kn.KIND_SPEED,
                out,
            )
        )
        dof = int(out[1])
        innovation = tuple(float(v) for v in out[2 : 2 + dof])
        reason = {
            kn.SPEED_APPLIED: "applied",
            kn.SPEED_GATED: "rejected_gate",
            kn.SPEED_NO_CLONE: "no_clone",
            kn.SPEED_NEAR_ZERO: "near_zero_displacement",
            kn.SPEED_ILL: "ill_conditioned",
        }[res]
        nis = float(out[0])
        if cfg.zupt_enabled and m.speed_mps < cfg.zupt_speed_threshold_mps:
            zres = int(
                kn.zupt_update(
                    self._fs,
                    self._ist,
                    self._pf,
                    self._pi,
                    cfg.speed_zupt_sigma_mps**2,
                    kn.KIND_SPEED_ZUPT,
                    True,
                )
            )
            tc = int(self._pi[kn.PI_OFF_TC])
            if zres == 1:
                self._ist[tc + kn.TC_SPEED_ZUPTS] += 1
            elif zres == 0:
                self._ist[tc + kn.TC_SPEED_ZUPT_GATED] += 1
        return MeasurementResult(
            accepted=res == kn.SPEED_APPLIED,
            reason=reason,
            nis=nis,
            innovation=innovation,
            dof=dof,
            t_applied_ns=int(self._ist[kn.IST_T]),
        )

    def on_speed(self, m: SpeedMeasurement) -> MeasurementResult:
        """A window speed (see the class docstring for timing, alignment and rejection rules)."""
        if not isinstance(m, SpeedMeasurement):
            raise ConfigError(f"on_speed needs a SpeedMeasurement, got {type(m).__name__}")
        cfg = self._cfg
        self._py["speed_in"] += 1
        if not m.is_finite():
            self._py["speed_rejected_non_finite"] += 1
            return MeasurementResult(False, "non_finite")
        if not m.is_valid():
            self._py["speed_rejected_invalid"] += 1
            return MeasurementResult(False, "invalid")
        if cfg.speed_mode != SpeedMode.CNN:
            self._py["speed_ignored_mode"] += 1
            return MeasurementResult(False, f"speed_mode_{cfg.speed_mode.value}")
        if not self._initialized:
            self._py["speed_not_initialized"] += 1
            return MeasurementResult(False, "not_initialized")
        hop = cfg.clone_interval_ns
        if m.t_end_ns - m.t_start_ns != cfg.window_ns or m.t_end_ns % hop != 0 or m.t_start_ns % hop != 0:
            self._py["speed_misaligned"] += 1
            return MeasurementResult(False, "misaligned")
        t_now = int(self._ist[kn.IST_T])
        if m.t_end_ns > t_now:
            return self._hold_until_due(m.t_end_ns, m, "speed")
        if m.t_end_ns == t_now:
            return self._apply_and_log(m)
        j = bisect.bisect_left(self._snap_times, m.t_end_ns)
        if (
            t_now - m.t_end_ns > cfg.max_speed_delay_ns
            or j == len(self._snap_times)
            or self._snap_times[j] != m.t_end_ns
        ):
            self._py["speed_too_late"] += 1
            return MeasurementResult(False, "too_late")
        return self._insert_late(self._snapshots[j].seq, m)

    # ---- position fix ----

    def _fix_now(self, e: _FixEvent) -> MeasurementResult:
        out = self._out
        res = int(kn.fix_update(self._fs, self._ist, self._pf, self._pi, e.position_m, e.covariance_m2, out))
        reason = {1: "applied", 0: "rejected_gate", -3: "ill_conditioned"}[res]
        return MeasurementResult(
            accepted=res == 1,
            reason=reason,
            nis=float(out[0]),
            innovation=tuple(float(v) for v in out[1:4]),
            dof=3,
            t_applied_ns=int(self._ist[kn.IST_T]),
        )

    def on_position_fix(
        self, t_ns: int, position_m: ArrayLike, covariance_m2: ArrayLike
    ) -> MeasurementResult:
        """A navigation-frame position (3,) with covariance (3, 3) at ``t_ns``; applied after the first
        IMU sample at or after ``t_ns`` (held when in the future, rolled back when in the past)."""
        self._py["fix_in"] += 1
        z = _as_vec("position_m", position_m, (3,)).copy()
        R = _as_vec("covariance_m2", covariance_m2, (3, 3)).copy()
        if not (np.all(np.isfinite(z)) and np.all(np.isfinite(R))):
            self._py["fix_rejected_non_finite"] += 1
            return MeasurementResult(False, "non_finite")
        R = 0.5 * (R + R.T)
        if np.min(np.linalg.eigvalsh(R)) <= 0.0:
            self._py["fix_rejected_invalid"] += 1
            return MeasurementResult(False, "covariance_not_positive_definite")
        if not self._initialized:
            self._py["fix_not_initialized"] += 1
            return MeasurementResult(False, "not_initialized")
        t = int(t_ns)
        event = _FixEvent(t, z, np.ascontiguousarray(R))
        t_now = int(self._ist[kn.IST_T])
        if t > t_now:
            return self._hold_until_due(t, event, "fix")
        newest = int(self._arr[kn.AC_LOG_SEQ]) - 1
        first = self._snapshots[0]
        if t_now - t > self._cfg.max_speed_delay_ns or t < self._snap_times[0]:
            self._py["fix_too_late"] += 1
            return MeasurementResult(False, "too_late")
        times = self._log_times(first.seq + 1, newest)
        k = int(np.searchsorted(times, t, side="left"))
        target = first.seq + 1 + k
        if t == self._snap_times[0]:
            target = first.seq
        if target >= newest:
            return self._apply_and_log(event)
        return self._insert_late(target, event)

    # ---- output ----

    def estimate(self) -> OdometryEstimate:
        """Pose, body twist and their REP-103 covariances at the newest sample
        (:func:`odometry_covariances`)."""
        if not self._initialized:
            raise ConfigError("estimate() before the filter is initialised")
        x = self._fs
        off_prev = int(self._pi[kn.PI_OFF_PREV])
        w_b = x[off_prev : off_prev + 3] - x[13:16] if self._ist[kn.IST_HAVE_PREV] else np.zeros(3)
        velocity_body, pose_cov, twist_cov = odometry_covariances(
            x[None, :_NOMINAL], self._core_cov()[None], self._cfg
        )
        return OdometryEstimate(
            t_ns=int(self._ist[kn.IST_T]),
            position_m=x[0:3].copy(),
            orientation_wxyz=x[6:10].copy(),
            velocity_nav_mps=x[3:6].copy(),
            velocity_body_mps=velocity_body[0],
            angular_rate_body_rad_s=np.asarray(w_b, dtype=np.float64),
            pose_covariance=pose_cov[0],
            twist_covariance=twist_cov[0],
        )
