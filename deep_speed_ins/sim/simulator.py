"""Handheld-device trajectories with exact ground truth, and the IMU that would measure them.

A trajectory is built from smooth analytic functions of time, so the angular rate and the specific
force are exact derivatives of the ground truth (no finite differences anywhere):

* A **schedule** of segments (``stand``, ``walk``, ``turn``, ``stairs_up``/``stairs_down``,
  ``elevator_up``/``elevator_down``) sets piecewise-constant levels of a few control channels: gait
  intensity (0 standing, 1 walking), forward speed, stair climb rate, elevator vertical speed, and the
  heading. Levels change through a C3 smooth step (degree-7 polynomial). A transition sits inside the
  segment with the larger magnitude of that channel (a walk ramps up after a stand ends and down before
  the next stand begins; an elevator accelerates and decelerates inside its ride), and a turn spreads
  its heading change over the whole turn segment. Modes are labelled per truth sample from the segment.
* The **walker** (a point at the pelvis, no gait) moves at the forward speed along the heading and at
  the vertical rate; its position is integrated with 3-point Gauss-Legendre quadrature per truth
  interval (error far below 1e-9 m; its velocity and acceleration are analytic).
* The **gait** adds, scaled by the gait intensity, a vertical bounce at the step frequency (plus a
  second harmonic in phase with the heel strike, which gives the impact peaks of real steps), a
  forward surge (speed oscillation) at the step frequency and a lateral sway at half of it. Walking
  and stairs have their own step frequency (walking: tied to the walking speed,
  :func:`step_frequency_for_speed`), bounce, harmonic and surge amplitudes; they change through the
  same smooth steps, and the gait phase is the exact integral of the step frequency (so every
  derivative stays analytic). The default gait, speeds and stair geometry are fitted to real
  handheld recordings (ADVIO, Aalto; ``deep-speed-ins fit-simulator``, docs/SIMULATOR.md).
* The **holding style** places the device relative to the walker, in the heading frame: ``front``
  (held steady in front, pitched so the screen faces the user, with hand jitter and small gait-coupled
  rotations), ``swing`` (in a hand swinging like a pendulum at half the step frequency on an arm
  radius, screen facing sideways), or ``table`` (lying flat and still; only for the ``still`` scenario).
  Orientation is ``q_nb = Rz(yaw) Ry(pitch) Rx(roll)`` with analytic angles, so the body angular rate
  follows from the Euler-angle rates exactly.

The IMU (:class:`ImuNoiseConfig`) adds white noise, a constant-plus-random-walk bias, stamp jitter and
dropouts. **Stamp jitter** means the device really sampled at the jittered instant: sample ``k`` is
taken at ``t_k = k / rate + e_k`` (``e_k ~ N(0, stamp_jitter_s^2)``, clipped to +-45 % of the period so
the order is kept), the IMU is evaluated exactly at ``t_k``, and the stamp is ``t_k``. Stamps are thus
irregular but correct. **Dropouts** then delete samples independently with ``dropout_probability``.
The bias of measured sample ``k`` is the true bias at nominal instant ``k`` (``imu_truth_index``).

Conventions are those of :mod:`deep_speed_ins.geometry`: ENU navigation frame, ``q_nb`` scalar first
(canonical, scalar part >= 0), specific force ``f_b = R^T (a_n - g_n)`` reads ``[0, 0, +g]`` flat and
still (REP-145). Time is integer nanoseconds; truth instants are ``start_time_ns + round(k * 1e9 /
rate)``. Everything is deterministic given the seed; the trajectory and the noise use separate random
streams, so the noiseless and noisy recordings of one seed share the same trajectory.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from deep_speed_ins.errors import ConfigError
from deep_speed_ins.geometry import quat_conj, quat_mul, quat_normalize, quat_rotate
from deep_speed_ins.sim.schedule import (
    SCENARIOS,
    PlannedSegment,
    plan_segments,
    scenario_pattern,
    smooth_channel,
)
from deep_speed_ins.sim.signals import Signal, Steps, add, constant, cos_of, mul, scale, sin_of, sines
from deep_speed_ins.units import NS_PER_S

__all__ = [
    "HOLDING_STYLES",
    "MODE_ELEVATOR",
    "MODE_NAMES",
    "MODE_STAIRS",
    "MODE_STANDING",
    "MODE_WALKING",
    "SEGMENT_KINDS",
    "ImuNoiseConfig",
    "SimConfig",
    "SimRecording",
    "SimSegment",
    "simulate",
    "step_frequency_for_speed",
]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


MODE_NAMES: tuple[str, ...] = ("standing", "walking", "stairs", "elevator")
"""Names of the per-sample ``mode`` labels (index = label value)."""
MODE_STANDING = 0
MODE_WALKING = 1
MODE_STAIRS = 2
MODE_ELEVATOR = 3

HOLDING_STYLES: tuple[str, ...] = ("auto", "front", "swing", "table")
"""``auto`` picks ``table`` for ``still``, ``swing`` for ``swing`` and ``front`` otherwise."""

# Segment kind -> (mode, gait level, uses walking speed, uses stair speed, climb sign, elevator sign).
_KIND_TABLE: dict[str, tuple[int, float, bool, bool, float, float]] = {
    "stand": (MODE_STANDING, 0.0, False, False, 0.0, 0.0),
    "walk": (MODE_WALKING, 1.0, True, False, 0.0, 0.0),
    "turn": (MODE_WALKING, 1.0, True, False, 0.0, 0.0),
    "stairs_up": (MODE_STAIRS, 1.0, False, True, 1.0, 0.0),
    "stairs_down": (MODE_STAIRS, 1.0, False, True, -1.0, 0.0),
    "elevator_up": (MODE_ELEVATOR, 0.0, False, False, 0.0, 1.0),
    "elevator_down": (MODE_ELEVATOR, 0.0, False, False, 0.0, -1.0),
}
SEGMENT_KINDS: tuple[str, ...] = tuple(_KIND_TABLE)
"""Kinds of :class:`SimSegment`."""

_GL_NODES = np.array([-math.sqrt(0.6), 0.0, math.sqrt(0.6)])
_GL_WEIGHTS = np.array([5.0 / 9.0, 8.0 / 9.0, 5.0 / 9.0])
_JITTER_COMPONENTS = 3
_JITTER_FREQ_RANGE_HZ = (0.1, 1.0)
_GAIT_VARIABILITY_FREQ_RANGE_HZ = (0.3, 1.5)
_MAX_JITTER_FRACTION = 0.45


CADENCE_INTERCEPT_HZ = 1.091
"""Step frequency at zero speed of the walking cadence line (fitted, ``deep-speed-ins fit-simulator``)."""
CADENCE_SLOPE_HZ_S_PER_M = 0.621
"""Slope of the walking cadence line, Hz per m/s (fitted, ``deep-speed-ins fit-simulator``)."""


def step_frequency_for_speed(speed_mps: float) -> float:
    """Step frequency (Hz) of a walk at ``speed_mps``: the cadence line
    ``CADENCE_INTERCEPT_HZ + CADENCE_SLOPE_HZ_S_PER_M * v`` fitted to real walks, clipped to [1.6, 2.2] Hz."""
    return float(np.clip(CADENCE_INTERCEPT_HZ + CADENCE_SLOPE_HZ_S_PER_M * speed_mps, 1.6, 2.2))


def _check(name: str, value: float, lo: float, hi: float) -> None:
    if not (math.isfinite(value) and lo <= value <= hi):
        raise ConfigError(f"{name} must be in [{lo:g}, {hi:g}], got {value!r}")


@dataclass(frozen=True)
class ImuNoiseConfig:
    """IMU error model; the defaults are phone grade, all zero is noiseless.

    White noise densities convert to a per-sample standard deviation ``density * sqrt(rate_hz)``;
    biases start at ``N(0, sigma^2)`` per axis and random-walk with ``rw * sqrt(dt)`` per step.
    """

    accel_noise_density_mps2_rthz: float = 2.0e-3
    gyro_noise_density_rad_s_rthz: float = 1.5e-4
    accel_bias_sigma_mps2: float = 0.05
    gyro_bias_sigma_rad_s: float = 5.0e-3
    accel_bias_rw_mps2_s_rthz: float = 3.0e-4
    gyro_bias_rw_rad_s2_rthz: float = 3.0e-5
    stamp_jitter_s: float = 5.0e-4
    dropout_probability: float = 1.0e-3

    def __post_init__(self) -> None:
        for name in (
            "accel_noise_density_mps2_rthz",
            "gyro_noise_density_rad_s_rthz",
            "accel_bias_sigma_mps2",
            "gyro_bias_sigma_rad_s",
            "accel_bias_rw_mps2_s_rthz",
            "gyro_bias_rw_rad_s2_rthz",
        ):
            _check(f"ImuNoiseConfig.{name}", float(getattr(self, name)), 0.0, 10.0)
        _check("ImuNoiseConfig.stamp_jitter_s", self.stamp_jitter_s, 0.0, 0.1)
        _check("ImuNoiseConfig.dropout_probability", self.dropout_probability, 0.0, 0.5)

    @classmethod
    def noiseless(cls) -> ImuNoiseConfig:
        """An ideal IMU: no noise, no bias, exact stamps, no dropouts."""
        return cls(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)

    def gyro_noise_std_rad_s(self, rate_hz: float) -> float:
        """Per-sample white-noise standard deviation of the gyro at ``rate_hz``."""
        return self.gyro_noise_density_rad_s_rthz * math.sqrt(rate_hz)

    def accel_noise_std_mps2(self, rate_hz: float) -> float:
        """Per-sample white-noise standard deviation of the accelerometer at ``rate_hz``."""
        return self.accel_noise_density_mps2_rthz * math.sqrt(rate_hz)


@dataclass(frozen=True)
class SimConfig:
    """Trajectory and sensor parameters of :func:`simulate`.

    ``start_time_ns`` defaults to a realistic epoch (a stamp of 0 means "unset" to much ROS code);
    it is a multiple of 10 ms so the truth grid is aligned to absolute time.

    The gait (walking speed, bounce and its ``bounce_harmonic_ratio``, surge, sway, gait rotations)
    and the ``stair_*`` gait and geometry defaults are fitted to the real recordings
    (docs/SIMULATOR.md). ``*_harmonic_ratio`` is the vertical *acceleration* amplitude of the second
    harmonic over that of the fundamental; the surge amplitudes are forward speed amplitudes.
    ``gait_amplitude_variability`` / ``stair_gait_amplitude_variability`` (relative RMS, walking /
    stairs) and ``gait_phase_variability_rad`` (RMS) are slow
    (0.3-1.5 Hz) random wanders of the gait amplitudes and phase: real steps are not all alike.
    """

    imu_rate_hz: float = 100.0
    gravity_mps2: float = 9.81
    noise: ImuNoiseConfig = field(default_factory=ImuNoiseConfig)
    walking_speed_mps: float = 1.141
    step_frequency_hz: float | None = None
    holding: str = "auto"
    start_time_ns: int = 1_700_000_000 * NS_PER_S
    bounce_amplitude_m: float = 0.0114
    bounce_harmonic_ratio: float = 0.048
    sway_amplitude_m: float = 0.0152
    surge_speed_amplitude_mps: float = 0.066
    start_stop_ramp_s: float = 1.5
    turn_duration_s: float = 2.0
    stair_rise_m: float = 0.1439
    stair_tread_m: float = 0.3305
    stair_step_frequency_hz: float = 1.777
    stair_bounce_amplitude_m: float = 0.0128
    stair_bounce_harmonic_ratio: float = 0.048
    stair_surge_speed_amplitude_mps: float = 0.07
    stair_gait_rotation_amplitude_rad: float = 0.0492
    stair_ramp_s: float = 0.8
    elevator_speed_mps: float = 1.0
    elevator_ramp_s: float = 2.0
    front_tilt_rad: float = math.radians(45.0)
    swing_amplitude_rad: float = math.radians(35.0)
    arm_radius_m: float = 0.6
    hand_jitter_rad: float = math.radians(1.0)
    hand_jitter_m: float = 0.005
    gait_rotation_amplitude_rad: float = 0.0401
    gait_amplitude_variability: float = 0.1182
    stair_gait_amplitude_variability: float = 0.2167
    gait_phase_variability_rad: float = 0.2566

    def __post_init__(self) -> None:
        _check("SimConfig.imu_rate_hz", self.imu_rate_hz, 20.0, 2000.0)
        _check("SimConfig.gravity_mps2", self.gravity_mps2, 9.0, 10.5)
        if not isinstance(self.noise, ImuNoiseConfig):
            raise ConfigError(f"SimConfig.noise must be an ImuNoiseConfig, got {type(self.noise).__name__}")
        _check("SimConfig.walking_speed_mps", self.walking_speed_mps, 0.2, 2.5)
        if self.step_frequency_hz is not None:
            _check("SimConfig.step_frequency_hz", self.step_frequency_hz, 0.8, 3.0)
        if self.holding not in HOLDING_STYLES:
            raise ConfigError(f"SimConfig.holding must be one of {HOLDING_STYLES}, got {self.holding!r}")
        if not isinstance(self.start_time_ns, int) or not 0 <= self.start_time_ns < 2**62:
            raise ConfigError(
                f"SimConfig.start_time_ns must be an int in [0, 2**62), got {self.start_time_ns!r}"
            )
        _check("SimConfig.bounce_amplitude_m", self.bounce_amplitude_m, 0.0, 0.1)
        _check("SimConfig.bounce_harmonic_ratio", self.bounce_harmonic_ratio, 0.0, 1.0)
        _check("SimConfig.sway_amplitude_m", self.sway_amplitude_m, 0.0, 0.1)
        _check("SimConfig.surge_speed_amplitude_mps", self.surge_speed_amplitude_mps, 0.0, 0.5)
        _check("SimConfig.start_stop_ramp_s", self.start_stop_ramp_s, 0.2, 5.0)
        _check("SimConfig.turn_duration_s", self.turn_duration_s, 0.5, 10.0)
        _check("SimConfig.stair_rise_m", self.stair_rise_m, 0.05, 0.25)
        _check("SimConfig.stair_tread_m", self.stair_tread_m, 0.15, 0.5)
        _check("SimConfig.stair_ramp_s", self.stair_ramp_s, 0.2, 3.0)
        _check("SimConfig.stair_step_frequency_hz", self.stair_step_frequency_hz, 0.8, 3.0)
        _check("SimConfig.stair_bounce_amplitude_m", self.stair_bounce_amplitude_m, 0.0, 0.1)
        _check("SimConfig.stair_bounce_harmonic_ratio", self.stair_bounce_harmonic_ratio, 0.0, 1.0)
        _check("SimConfig.stair_surge_speed_amplitude_mps", self.stair_surge_speed_amplitude_mps, 0.0, 0.5)
        _check("SimConfig.elevator_speed_mps", self.elevator_speed_mps, 0.1, 5.0)
        _check("SimConfig.elevator_ramp_s", self.elevator_ramp_s, 0.5, 5.0)
        _check("SimConfig.front_tilt_rad", self.front_tilt_rad, 0.0, math.radians(80.0))
        _check("SimConfig.swing_amplitude_rad", self.swing_amplitude_rad, 0.0, math.radians(60.0))
        _check("SimConfig.arm_radius_m", self.arm_radius_m, 0.2, 1.0)
        _check("SimConfig.hand_jitter_rad", self.hand_jitter_rad, 0.0, math.radians(10.0))
        _check("SimConfig.hand_jitter_m", self.hand_jitter_m, 0.0, 0.05)
        _check(
            "SimConfig.gait_rotation_amplitude_rad", self.gait_rotation_amplitude_rad, 0.0, math.radians(15.0)
        )
        _check("SimConfig.gait_amplitude_variability", self.gait_amplitude_variability, 0.0, 0.5)
        _check("SimConfig.stair_gait_amplitude_variability", self.stair_gait_amplitude_variability, 0.0, 0.5)
        _check("SimConfig.gait_phase_variability_rad", self.gait_phase_variability_rad, 0.0, 1.0)
        _check(
            "SimConfig.stair_gait_rotation_amplitude_rad",
            self.stair_gait_rotation_amplitude_rad,
            0.0,
            math.radians(15.0),
        )

    @property
    def step_hz(self) -> float:
        """The step frequency in use (``step_frequency_hz`` or the one tied to the walking speed)."""
        if self.step_frequency_hz is not None:
            return self.step_frequency_hz
        return step_frequency_for_speed(self.walking_speed_mps)

    def holding_for(self, scenario: str) -> str:
        """The holding style used for ``scenario`` (resolves ``auto``)."""
        if self.holding != "auto":
            return self.holding
        if scenario == "still":
            return "table"
        if scenario == "swing":
            return "swing"
        return "front"


@dataclass(frozen=True)
class SimSegment:
    """One schedule segment, ``[start_ns, end_ns)``, clipped to the recording."""

    kind: str
    mode: int
    start_ns: int
    end_ns: int

    @property
    def duration_s(self) -> float:
        """Length of the segment in seconds."""
        return (self.end_ns - self.start_ns) / NS_PER_S


@dataclass(frozen=True, eq=False)
class SimRecording:
    """A simulated recording: the measured IMU and the exact ground truth.

    Measured (``n`` samples, after jitter and dropouts):
        imu_t_ns (n,) int64, gyro_rad_s (n, 3), accel_mps2 (n, 3) (body frame, specific force with
        gravity), imu_truth_index (n,) int64 (nominal truth instant of each measured sample).
    Truth (``m`` uniform instants at the IMU rate):
        truth_t_ns (m,), position_m (m, 3), velocity_mps (m, 3), acceleration_nav_mps2 (m, 3),
        orientation_wxyz (m, 4) (``q_nb``), angular_rate_body_rad_s (m, 3),
        specific_force_body_mps2 (m, 3) (noiseless), walker_position_m (m, 3) (the walker's pelvis
        point, without gait and hand motion), mode (m,) int64 (indices into :data:`MODE_NAMES`),
        accel_bias_mps2 (m, 3), gyro_bias_rad_s (m, 3).
    Arrays are read-only.
    """

    imu_t_ns: IntArray
    gyro_rad_s: FloatArray
    accel_mps2: FloatArray
    imu_truth_index: IntArray
    truth_t_ns: IntArray
    position_m: FloatArray
    velocity_mps: FloatArray
    acceleration_nav_mps2: FloatArray
    orientation_wxyz: FloatArray
    angular_rate_body_rad_s: FloatArray
    specific_force_body_mps2: FloatArray
    walker_position_m: FloatArray
    mode: IntArray
    accel_bias_mps2: FloatArray
    gyro_bias_rad_s: FloatArray
    gravity_mps2: float
    imu_rate_hz: float
    scenario: str
    seed: int
    config: SimConfig
    segments: tuple[SimSegment, ...]

    def __post_init__(self) -> None:
        n = self.imu_t_ns.shape[0]
        m = self.truth_t_ns.shape[0]
        if m < 2:
            raise ConfigError(f"SimRecording needs at least 2 truth samples, got {m}")
        expected = {
            "imu_t_ns": (n,),
            "gyro_rad_s": (n, 3),
            "accel_mps2": (n, 3),
            "imu_truth_index": (n,),
            "position_m": (m, 3),
            "velocity_mps": (m, 3),
            "acceleration_nav_mps2": (m, 3),
            "orientation_wxyz": (m, 4),
            "angular_rate_body_rad_s": (m, 3),
            "specific_force_body_mps2": (m, 3),
            "walker_position_m": (m, 3),
            "mode": (m,),
            "accel_bias_mps2": (m, 3),
            "gyro_bias_rad_s": (m, 3),
        }
        for name, shape in expected.items():
            arr = getattr(self, name)
            if not isinstance(arr, np.ndarray) or arr.shape != shape:
                got = getattr(arr, "shape", type(arr).__name__)
                raise ConfigError(f"SimRecording.{name} must have shape {shape}, got {got}")
            arr.setflags(write=False)

    @property
    def duration_s(self) -> float:
        """Time from the first to the last truth instant."""
        return float(self.truth_t_ns[-1] - self.truth_t_ns[0]) / NS_PER_S

    def position_at(self, t_ns: NDArray[np.int64] | int) -> FloatArray:
        """Truth position (m) at ``t_ns`` ``(k,)`` -> ``(k, 3)``; exact on truth instants, linear between.

        Raises ConfigError for an instant outside the truth span.
        """
        t = np.atleast_1d(np.asarray(t_ns, dtype=np.int64))
        if t.size and (t.min() < self.truth_t_ns[0] or t.max() > self.truth_t_ns[-1]):
            raise ConfigError("position_at: instant outside the recording's truth span")
        rel = (t - self.truth_t_ns[0]).astype(np.float64)
        grid = (self.truth_t_ns - self.truth_t_ns[0]).astype(np.float64)
        out = np.empty((t.shape[0], 3))
        for axis in range(3):
            out[:, axis] = np.interp(rel, grid, self.position_m[:, axis])
        return out

    def window_displacement_m(self, t_end_ns: NDArray[np.int64] | int, window_s: float) -> FloatArray:
        """``p(t_end) - p(t_end - window_s)`` for window ends ``(k,)`` -> ``(k, 3)``."""
        _check("window_s", window_s, 1e-3, 3600.0)
        t_end = np.atleast_1d(np.asarray(t_end_ns, dtype=np.int64))
        window_ns = round(window_s * NS_PER_S)
        return self.position_at(t_end) - self.position_at(t_end - window_ns)

    def window_speed_mps(self, t_end_ns: NDArray[np.int64] | int, window_s: float) -> FloatArray:
        """The CNN label ``|p(t_end) - p(t_end - window)| / window`` for window ends ``(k,)`` -> ``(k,)``."""
        d = self.window_displacement_m(t_end_ns, window_s)
        return np.asarray(np.linalg.norm(d, axis=1) / window_s, dtype=np.float64)

    def window_speed_parts_mps(
        self, t_end_ns: NDArray[np.int64] | int, window_s: float
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Speed, horizontal speed ``|dp_xy|/T`` and vertical speed ``|dp_z|/T``, each ``(k,)``."""
        d = self.window_displacement_m(t_end_ns, window_s)
        total = np.linalg.norm(d, axis=1) / window_s
        horizontal = np.linalg.norm(d[:, :2], axis=1) / window_s
        vertical = np.abs(d[:, 2]) / window_s
        return (
            np.asarray(total, dtype=np.float64),
            np.asarray(horizontal, dtype=np.float64),
            np.asarray(vertical, dtype=np.float64),
        )

    def window_velocity_body_mps(self, t_end_ns: NDArray[np.int64] | int, window_s: float) -> FloatArray:
        """The window's mean velocity in the body frame at its end, ``R_nb(t_end)^T (p(t_end) -
        p(t_end - window)) / window`` for window ends ``(k,)`` on truth instants -> ``(k, 3)``: the label of
        a direction-of-motion model."""
        t_end = np.atleast_1d(np.asarray(t_end_ns, dtype=np.int64))
        d = self.window_displacement_m(t_end, window_s) / window_s
        idx = np.searchsorted(self.truth_t_ns, t_end)
        if np.any(idx >= self.truth_t_ns.shape[0]) or np.any(self.truth_t_ns[idx] != t_end):
            raise ConfigError("window_velocity_body_mps: window ends must be truth instants")
        return quat_rotate(quat_conj(self.orientation_wxyz[idx]), d)

    def barometer(
        self, *, rate_hz: float = 1.0, noise_pa: float = 0.5, reference_pa: float = 101_325.0
    ) -> tuple[IntArray, FloatArray]:
        """A phone barometer's readings of this walk: ``(t_ns (j,), pressure_pa (j,))`` every
        ``1 / rate_hz`` from 3 ms after the first truth instant (off the IMU's grid, as a separate
        sensor's clock is), the standard atmosphere's pressure at the true altitude (``reference_pa`` at
        the start) plus white noise ``noise_pa`` (0.5 Pa: 4 cm) rounded to 0.1 Pa, as ADVIO's iPhone
        stores it; the noise is drawn from the recording's seed."""
        if not (math.isfinite(rate_hz) and rate_hz > 0.0 and math.isfinite(noise_pa) and noise_pa >= 0.0):
            raise ConfigError(f"barometer: rate_hz > 0 and noise_pa >= 0 needed, got {rate_hz}, {noise_pa}")
        step = round(NS_PER_S / rate_hz)
        t = np.arange(int(self.truth_t_ns[0]) + 3_000_000, int(self.truth_t_ns[-1]) + 1, step, dtype=np.int64)
        z = np.interp(t.astype(np.float64), self.truth_t_ns.astype(np.float64), self.position_m[:, 2])
        rng = np.random.default_rng([self.seed, 0xBA0])
        pressure = reference_pa * (1.0 - (z - z[0]) / 44_330.0) ** 5.255 + noise_pa * rng.standard_normal(
            t.size
        )
        return t, np.round(pressure, 1)

    def walked_distance_m(self) -> float:
        """Horizontal path length of the walker (without gait and hand oscillation)."""
        steps = np.diff(self.walker_position_m[:, :2], axis=0)
        return float(np.sum(np.linalg.norm(steps, axis=1)))

    def mode_durations_s(self) -> dict[str, float]:
        """Time spent in each mode, for every name in :data:`MODE_NAMES`; the values sum to ``duration_s``.

        Each truth interval ``[t_k, t_k+1)`` counts for the mode of its first sample.
        """
        dt_s = np.diff(self.truth_t_ns).astype(np.float64) / NS_PER_S
        totals = np.bincount(self.mode[:-1], weights=dt_s, minlength=len(MODE_NAMES))
        return {name: float(totals[i]) for i, name in enumerate(MODE_NAMES)}


# --------------------------------------------------------------------------------------------------
# The motion model.


@dataclass(frozen=True)
class _Kinematics:
    velocity_mps: FloatArray  # (n, 3)
    acceleration_mps2: FloatArray  # (n, 3)
    offset_m: FloatArray  # (n, 3) device relative to the walker, navigation frame
    orientation_wxyz: FloatArray  # (n, 4)
    angular_rate_body_rad_s: FloatArray  # (n, 3)


def _jitter_params(
    rng: np.random.Generator, rms: float, band_hz: tuple[float, float] = _JITTER_FREQ_RANGE_HZ
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """A sum of three sines with random frequencies in ``band_hz`` and phases, of total RMS ``rms``."""
    lo, hi = band_hz
    omega = 2.0 * math.pi * rng.uniform(lo, hi, _JITTER_COMPONENTS)
    phase = rng.uniform(0.0, 2.0 * math.pi, _JITTER_COMPONENTS)
    amp = np.full(_JITTER_COMPONENTS, rms * math.sqrt(2.0 / _JITTER_COMPONENTS))
    return amp, omega, phase


class _Motion:
    """The analytic trajectory of one scenario (private; :func:`simulate` is the interface)."""

    def __init__(
        self, segs: list[PlannedSegment], cfg: SimConfig, holding: str, rng: np.random.Generator
    ) -> None:
        self.cfg = cfg
        self.holding = holding
        bounds = [0.0]
        for s in segs:
            bounds.append(bounds[-1] + s.duration_s)
        self.bounds_s = np.array(bounds)
        self.kinds = [s.kind for s in segs]
        walk_hz = cfg.step_hz
        stair_hz = cfg.stair_step_frequency_hz
        rows = [_KIND_TABLE[s.kind] for s in segs]
        if holding == "table" and any(r[1] > 0.0 or r[4] != 0.0 or r[5] != 0.0 for r in rows):
            raise ConfigError("holding 'table' only fits a scenario without motion ('still')")
        stair_speed = cfg.stair_tread_m * stair_hz
        climb_rate = cfg.stair_rise_m * stair_hz
        ramp = cfg.start_stop_ramp_s
        on_stairs = [r[0] == MODE_STAIRS for r in rows]
        self.gait = smooth_channel(bounds, [r[1] for r in rows], ramp)
        # Per-mode gait: step frequency (Hz; standing keeps the walking one, the gait is off there),
        # bounce (m), its second harmonic (m) and surge (m, the speed amplitude over the angular rate).
        self.step_hz = smooth_channel(
            bounds, [stair_hz if st else walk_hz for st in on_stairs], cfg.stair_ramp_s
        )
        walk_gait = (
            cfg.bounce_amplitude_m,
            cfg.bounce_harmonic_ratio,
            cfg.surge_speed_amplitude_mps,
            walk_hz,
        )
        stair_gait = (
            cfg.stair_bounce_amplitude_m,
            cfg.stair_bounce_harmonic_ratio,
            cfg.stair_surge_speed_amplitude_mps,
            stair_hz,
        )
        gaits = [(stair_gait if st else walk_gait, r[1]) for st, r in zip(on_stairs, rows, strict=True)]
        self.bounce = smooth_channel(bounds, [lv * gt[0] for gt, lv in gaits], ramp)
        self.bounce2 = smooth_channel(bounds, [lv * gt[0] * gt[1] / 4.0 for gt, lv in gaits], ramp)
        self.surge = smooth_channel(bounds, [lv * gt[2] / (2.0 * math.pi * gt[3]) for gt, lv in gaits], ramp)
        rotations = [
            cfg.stair_gait_rotation_amplitude_rad if st else cfg.gait_rotation_amplitude_rad
            for st in on_stairs
        ]
        self.rotation = smooth_channel(bounds, [r[1] * a for r, a in zip(rows, rotations, strict=True)], ramp)
        speeds = [cfg.walking_speed_mps if r[2] else stair_speed if r[3] else 0.0 for r in rows]
        self.speed = smooth_channel(bounds, speeds, cfg.start_stop_ramp_s)
        self.climb = smooth_channel(bounds, [r[4] * climb_rate for r in rows], cfg.stair_ramp_s)
        self.lift = smooth_channel(bounds, [r[5] * cfg.elevator_speed_mps for r in rows], cfg.elevator_ramp_s)
        turns = [(bounds[k], s.duration_s, s.turn_rad) for k, s in enumerate(segs) if s.turn_rad != 0.0]
        self.heading = Steps(
            float(rng.uniform(-math.pi, math.pi)),
            tuple(t[0] for t in turns),
            tuple(t[1] for t in turns),
            tuple(t[2] for t in turns),
        )
        self.gait_phase = float(rng.uniform(0.0, 2.0 * math.pi))
        self.wave_phases = rng.uniform(0.0, 2.0 * math.pi, 8)
        self.jitter_pos = [_jitter_params(rng, cfg.hand_jitter_m) for _ in range(3)]
        self.jitter_ang = [_jitter_params(rng, cfg.hand_jitter_rad) for _ in range(3)]
        band = _GAIT_VARIABILITY_FREQ_RANGE_HZ
        self.amplitude_wander = _jitter_params(rng, 1.0, band)  # unit RMS, scaled per mode
        variability = [
            cfg.stair_gait_amplitude_variability if st else cfg.gait_amplitude_variability for st in on_stairs
        ]
        self.variability = smooth_channel(bounds, variability, ramp)
        self.phase_wander = _jitter_params(rng, cfg.gait_phase_variability_rad, band)

    def modes(self, t_s: FloatArray) -> IntArray:
        idx = np.clip(np.searchsorted(self.bounds_s, t_s, side="right") - 1, 0, len(self.kinds) - 1)
        table = np.array([_KIND_TABLE[k][0] for k in self.kinds], dtype=np.int64)
        return np.asarray(table[idx], dtype=np.int64)

    def walker_velocity(self, t_s: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Walker velocity and acceleration in the navigation frame, ``(n, 3)`` each."""
        s = self.speed(t_s)
        psi = self.heading(t_s)
        vz = add(self.climb(t_s), self.lift(t_s))
        c, sn = np.cos(psi[0]), np.sin(psi[0])
        vel = np.stack([s[0] * c, s[0] * sn, vz[0]], axis=1)
        acc = np.stack(
            [s[1] * c - s[0] * psi[1] * sn, s[1] * sn + s[0] * psi[1] * c, vz[1]],
            axis=1,
        )
        return vel, acc

    def walker_position(self, t_s: FloatArray) -> FloatArray:
        """Walker position at the sorted instants ``t_s`` ``(m,)`` (starting at the origin at t=0)."""
        h = np.diff(t_s)
        nodes = (t_s[:-1, None] + 0.5 * h[:, None] * (1.0 + _GL_NODES[None, :])).ravel()
        vel, _ = self.walker_velocity(nodes)
        per_interval = (vel.reshape(-1, 3, 3) * _GL_WEIGHTS[None, :, None]).sum(axis=1) * (0.5 * h[:, None])
        out = np.zeros((t_s.shape[0], 3))
        out[1:] = np.cumsum(per_interval, axis=0)
        if t_s[0] != 0.0:
            out += self.walker_position(np.array([0.0, t_s[0]]))[1]
        return out

    def _wave(
        self,
        g: Signal,
        theta: Signal,
        amp: float,
        harmonic: float,
        which: int,
        *,
        cosine: bool = False,
        phase_harmonic: float = 1.0,
    ) -> Signal:
        """``g(t) * amp * sin(harmonic * theta(t) + phase_harmonic * phase)`` (cosine if asked), with
        the gait phase ``theta`` (:meth:`gait_theta`)."""
        arg = (
            harmonic * theta[0] + phase_harmonic * self.wave_phases[which],
            harmonic * theta[1],
            harmonic * theta[2],
        )
        w = cos_of(arg) if cosine else sin_of(arg)
        return mul(g, scale(w, amp))

    def gait_theta(self, t_s: FloatArray) -> Signal:
        """Gait phase ``2 pi int_0^t f_step + phi0`` plus its slow wander (rad), and two derivatives."""
        phase, f, df = self.step_hz.integral(t_s)
        two_pi = 2.0 * math.pi
        return add(
            (phase * two_pi + self.gait_phase, f * two_pi, df * two_pi),
            sines(t_s, *self.phase_wander),
        )

    def kinematics(self, t_s: FloatArray) -> _Kinematics:
        cfg = self.cfg
        n = t_s.shape[0]
        g = self.gait(t_s)
        if self.holding == "table":
            g = constant(n, 0.0)
        theta = self.gait_theta(t_s)
        # Step-to-step variability: a slow relative wander of the bounce and surge amplitudes.
        wander = add(constant(n, 1.0), mul(self.variability(t_s), sines(t_s, *self.amplitude_wander)))
        surge = self._wave(mul(self.surge(t_s), wander), theta, -1.0, 1.0, 0)
        sway = self._wave(g, theta, cfg.sway_amplitude_m, 0.5, 1)
        # Second harmonic in phase with the heel strike: the upward acceleration peaks sharpen.
        bounce = add(
            self._wave(mul(self.bounce(t_s), wander), theta, 1.0, 1.0, 0, cosine=True),
            self._wave(mul(self.bounce2(t_s), wander), theta, -1.0, 2.0, 0, cosine=True, phase_harmonic=2.0),
        )
        if self.holding == "table":
            surge = bounce = constant(n, 0.0)
        rot_amp = self.rotation(t_s)  # gait-coupled rotation amplitude (rad)
        jp = [sines(t_s, *p) for p in self.jitter_pos]
        ja = [sines(t_s, *p) for p in self.jitter_ang]
        if self.holding == "front":
            hx = add(constant(n, 0.35), surge, jp[0])
            hy = add(sway, jp[1])
            hz = add(constant(n, 0.35), bounce, jp[2])
            yaw_h = add(ja[2], self._wave(rot_amp, theta, 1.0, 0.5, 2))
            pitch = add(constant(n, -cfg.front_tilt_rad), ja[1], self._wave(rot_amp, theta, 0.75, 1.0, 3))
            roll = add(ja[0], self._wave(rot_amp, theta, 1.0, 0.5, 4))
        elif self.holding == "swing":
            alpha = self._wave(g, theta, cfg.swing_amplitude_rad, 0.5, 5)
            arm_x = scale(sin_of(alpha), cfg.arm_radius_m)
            arm_z = scale(cos_of(alpha), -cfg.arm_radius_m)
            hx = add(arm_x, surge, scale(jp[0], 0.5))
            hy = add(constant(n, -0.2), sway, scale(jp[1], 0.5))
            hz = add(constant(n, 0.45), arm_z, bounce, scale(jp[2], 0.5))
            yaw_h = add(ja[2], self._wave(rot_amp, theta, 2.0, 0.5, 6))
            pitch = add(constant(n, math.radians(-10.0)), scale(alpha, -1.0), ja[1])
            roll = add(constant(n, 0.5 * math.pi), ja[0])
        else:  # table
            hx, hy, hz = constant(n, 0.0), constant(n, 0.0), constant(n, 0.75)
            yaw_h, pitch, roll = constant(n, 0.0), constant(n, 0.0), constant(n, 0.0)

        psi = self.heading(t_s)
        walker_v, walker_a = self.walker_velocity(t_s)
        h0 = np.stack([hx[0], hy[0], hz[0]], axis=1)
        h1 = np.stack([hx[1], hy[1], hz[1]], axis=1)
        h2 = np.stack([hx[2], hy[2], hz[2]], axis=1)
        c, s = np.cos(psi[0]), np.sin(psi[0])

        def rot(u: FloatArray) -> FloatArray:
            return np.stack([c * u[:, 0] - s * u[:, 1], s * u[:, 0] + c * u[:, 1], u[:, 2]], axis=1)

        def jz(u: FloatArray) -> FloatArray:
            return np.stack([-u[:, 1], u[:, 0], np.zeros(u.shape[0])], axis=1)

        w1 = psi[1][:, None]
        w2 = psi[2][:, None]
        vel = walker_v + rot(w1 * jz(h0) + h1)
        acc = walker_a + rot(w1**2 * jz(jz(h0)) + w2 * jz(h0) + 2.0 * w1 * jz(h1) + h2)

        yaw = add(psi, yaw_h)
        half_y, half_p, half_r = 0.5 * yaw[0], 0.5 * pitch[0], 0.5 * roll[0]
        zeros = np.zeros(n)
        qz = np.stack([np.cos(half_y), zeros, zeros, np.sin(half_y)], axis=1)
        qy = np.stack([np.cos(half_p), zeros, np.sin(half_p), zeros], axis=1)
        qx = np.stack([np.cos(half_r), np.sin(half_r), zeros, zeros], axis=1)
        q = quat_normalize(quat_mul(quat_mul(qz, qy), qx))
        sp, cp = np.sin(pitch[0]), np.cos(pitch[0])
        sr, cr = np.sin(roll[0]), np.cos(roll[0])
        omega = np.stack(
            [
                roll[1] - yaw[1] * sp,
                pitch[1] * cr + yaw[1] * cp * sr,
                -pitch[1] * sr + yaw[1] * cp * cr,
            ],
            axis=1,
        )
        return _Kinematics(vel, acc, rot(h0), q, omega)


def _specific_force(q: FloatArray, acc: FloatArray, gravity_mps2: float) -> FloatArray:
    """``f_b = R(q)^T (a_n - g_n)`` for ``(n, 4)``, ``(n, 3)``."""
    return quat_rotate(quat_conj(q), acc + np.array([0.0, 0.0, gravity_mps2]))


def _random_walk(rng: np.random.Generator, m: int, sigma0: float, rw: float, dt_s: float) -> FloatArray:
    start = rng.standard_normal(3) * sigma0
    steps = rng.standard_normal((m, 3)) * (rw * math.sqrt(dt_s))
    steps[0] = 0.0
    return np.asarray(start + np.cumsum(steps, axis=0), dtype=np.float64)


def simulate(
    scenario: str, duration_s: float, seed: int = 0, config: SimConfig | None = None
) -> SimRecording:
    """Simulate ``duration_s`` seconds of ``scenario`` (one of :data:`SCENARIOS`), deterministic by ``seed``.

    Returns the measured IMU and the exact truth (see :class:`SimRecording`); truth instants cover
    ``[0, duration_s]`` at the IMU rate (``round(duration_s * rate) + 1`` samples).
    """
    cfg = config if config is not None else SimConfig()
    if not isinstance(cfg, SimConfig):
        raise ConfigError(f"config must be a SimConfig, got {type(cfg).__name__}")
    if scenario not in SCENARIOS:
        raise ConfigError(f"unknown scenario {scenario!r}; expected one of {', '.join(SCENARIOS)}")
    _check("duration_s", duration_s, 0.05, 86_400.0)
    if not isinstance(seed, int) or seed < 0:
        raise ConfigError(f"seed must be a non-negative int, got {seed!r}")
    rate = cfg.imu_rate_hz
    rng_traj = np.random.default_rng([seed, 0])
    rng_noise = np.random.default_rng([seed, 1])
    holding = cfg.holding_for(scenario)
    segs = plan_segments(scenario_pattern(scenario, rng_traj, cfg.turn_duration_s), duration_s)
    motion = _Motion(segs, cfg, holding, rng_traj)

    m = round(duration_s * rate) + 1
    k = np.arange(m, dtype=np.int64)
    rel_ns = np.round(k * (NS_PER_S / rate)).astype(np.int64)
    truth_t_ns = cfg.start_time_ns + rel_ns
    t_s = rel_ns.astype(np.float64) / NS_PER_S
    kin = motion.kinematics(t_s)
    walker = motion.walker_position(t_s)
    f_truth = _specific_force(kin.orientation_wxyz, kin.acceleration_mps2, cfg.gravity_mps2)

    noise = cfg.noise
    period_s = 1.0 / rate
    jitter_s = np.clip(
        rng_noise.standard_normal(m) * noise.stamp_jitter_s,
        -_MAX_JITTER_FRACTION * period_s,
        _MAX_JITTER_FRACTION * period_s,
    )
    keep = rng_noise.random(m) >= noise.dropout_probability
    accel_bias = _random_walk(
        rng_noise, m, noise.accel_bias_sigma_mps2, noise.accel_bias_rw_mps2_s_rthz, period_s
    )
    gyro_bias = _random_walk(
        rng_noise, m, noise.gyro_bias_sigma_rad_s, noise.gyro_bias_rw_rad_s2_rthz, period_s
    )
    accel_white = rng_noise.standard_normal((m, 3)) * noise.accel_noise_std_mps2(rate)
    gyro_white = rng_noise.standard_normal((m, 3)) * noise.gyro_noise_std_rad_s(rate)

    meas_rel_ns = rel_ns + np.round(jitter_s * NS_PER_S).astype(np.int64)
    if np.array_equal(meas_rel_ns, rel_ns):
        gyro_true, f_meas_true = kin.angular_rate_body_rad_s, f_truth
    else:
        kin_meas = motion.kinematics(meas_rel_ns.astype(np.float64) / NS_PER_S)
        gyro_true = kin_meas.angular_rate_body_rad_s
        f_meas_true = _specific_force(kin_meas.orientation_wxyz, kin_meas.acceleration_mps2, cfg.gravity_mps2)
    index = np.flatnonzero(keep).astype(np.int64)
    gyro = (gyro_true + gyro_bias + gyro_white)[index]
    accel = (f_meas_true + accel_bias + accel_white)[index]

    end_ns = int(rel_ns[-1])
    segments: list[SimSegment] = []
    for i, s in enumerate(segs):
        start = round(float(motion.bounds_s[i]) * NS_PER_S)
        if start > end_ns:
            break
        stop = min(round(float(motion.bounds_s[i + 1]) * NS_PER_S), end_ns)
        mode = _KIND_TABLE[s.kind][0]
        segments.append(SimSegment(s.kind, mode, cfg.start_time_ns + start, cfg.start_time_ns + stop))

    return SimRecording(
        imu_t_ns=np.asarray(cfg.start_time_ns + meas_rel_ns[index], dtype=np.int64),
        gyro_rad_s=gyro,
        accel_mps2=accel,
        imu_truth_index=index,
        truth_t_ns=np.asarray(truth_t_ns, dtype=np.int64),
        position_m=walker + kin.offset_m,
        velocity_mps=kin.velocity_mps,
        acceleration_nav_mps2=kin.acceleration_mps2,
        orientation_wxyz=kin.orientation_wxyz,
        angular_rate_body_rad_s=kin.angular_rate_body_rad_s,
        specific_force_body_mps2=f_truth,
        walker_position_m=walker,
        mode=motion.modes(t_s),
        accel_bias_mps2=accel_bias,
        gyro_bias_rad_s=gyro_bias,
        gravity_mps2=cfg.gravity_mps2,
        imu_rate_hz=rate,
        scenario=scenario,
        seed=seed,
        config=cfg,
        segments=tuple(segments),
    )
