"""The two processing chains shared by the live nodes, offline replay and evaluation (no rclpy, no torch).

``speed_node``, ``ekf_node`` and ``deep-speed-ins replay`` all run these classes, so a bag replayed
offline and the same bag played into the nodes are processed by the same code:

* :class:`SpeedPipeline`: IMU in (per sample or batch, one combined stream or split gyro/accel) ->
  :class:`~deep_speed_ins.imu.stream.ImuStream` windows -> batched ``predictor.predict`` ->
  :class:`~deep_speed_ins.ekf.filter.SpeedMeasurement` s for ``(t_start_ns, t_end_ns]``.
* :class:`OdometryPipeline`: IMU in -> ImuStream grid samples -> :class:`~deep_speed_ins.ekf.filter.InsEkf`;
  speed measurements in; :class:`OdometryBatch` es out.

Inputs (both chains)
    Vectors are rotated by the fixed device-to-body rotation ``R_bd`` (``device_to_body_rpy_rad``,
    ``R = Rz(yaw) Ry(pitch) Rx(roll)``, ``v_body = R_bd v_device``) before the stream; the identity
    leaves them untouched. ``push_*`` only buffer; :meth:`SpeedPipeline.process` and
    :meth:`OdometryPipeline.process` do the work, so a caller may push a whole batch first.

Speed timing (the latency model)
    A speed for the window ending at ``t_end`` is applied right after the IMU grid sample at ``t_end``
    has been processed and its odometry taken (the EKF's ordering rule). A speed that arrives before the
    filter has reached ``t_end`` (offline replay pushes a chunk's speeds before processing the chunk) is
    held by the pipeline until then; one that arrives later (live: after inference) is applied by the
    filter's rollback, which gives the state of applying it on time. Odometry already produced is not
    changed. So offline replay equals a live run with zero inference latency, and a live run differs
    from it only in the odometry published between ``t_end`` and the speed's arrival.

Fallback pseudo-speed (``speed_mode`` cnn)
    Speed arrivals are judged on the data clock, the IMU stamps: the reference is the newest window end
    ``t_end`` of the finite speeds received (the first initialised sample before any), so the judgement
    does not depend on inference latency and is the same live and offline. When an initialised grid
    sample is more than ``speed_timeout_s`` after the reference, the fallback starts: at every clone
    instant at which the still detector does not fire, the constant window speed ``constant_speed_mps``
    +- ``constant_speed_sigma_mps`` of the :class:`~deep_speed_ins.ekf.filter.EkfConfig` (the measurement of
    ``speed_mode`` constant) is applied, before that instant's odometry. A finite speed that brings the
    reference back within the timeout ends the fallback (late speeds of a backlog are applied but do not
    end it one by one). Both transitions are events.

Clock resets
    A grid sample earlier than the previous one (the stream resets on a backward jump of more than
    ``backward_jump_reset_s``: a looped bag, a restarted publisher) resets the filter and the fallback
    timer; it is counted and reported as an event. Held speeds are dropped when the jump is *pushed*
    (they belong to the old epoch; speeds pushed afterwards are kept). Until the new epoch's IMU passes
    the old epoch's newest stamp, a speed ending more than ``backward_jump_reset_s`` after the newest
    pushed IMU stamp but no later than that old stamp (plus a window) is an old epoch's speed still in
    flight and is refused as stale. Otherwise a speed ahead of the IMU (the IMU topic lags) is held, at
    most ``max_held`` of them. A non-finite filter state also resets the filter.

Odometry
    One :class:`OdometryBatch` row per processed grid sample once the filter is initialised, or, with
    ``publish_rate_hz > 0``, for the first processed sample in each ``round(1e9 / publish_rate_hz)`` ns
    bucket of absolute time. Rows are computed from the filter's state and covariance by
    :func:`odometry_from_states`, which gives what :meth:`~deep_speed_ins.ekf.filter.InsEkf.estimate` gives at
    that sample (tested to 1e-12), for a whole batch at once.

Neither class is thread-safe; call each from one thread (or one single-threaded executor).
"""

from __future__ import annotations

import bisect
import collections
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Final, NamedTuple, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from deep_speed_ins.ekf.filter import (
    EkfConfig,
    InsEkf,
    MeasurementResult,
    OdometryEstimate,
    SpeedMeasurement,
    SpeedMode,
)
from deep_speed_ins.ekf.layout import ErrorState, Nominal
from deep_speed_ins.errors import ConfigError
from deep_speed_ins.geometry import quat_from_euler_rpy, quat_to_rotmat
from deep_speed_ins.imu.stream import ImuSamples, ImuStream, ImuStreamConfig, ImuWindow
from deep_speed_ins.units import NS_PER_S

if TYPE_CHECKING:
    from collections.abc import Iterator

__all__ = [
    "EVENT_KINDS",
    "OdometryBatch",
    "OdometryPipeline",
    "PipelineEvent",
    "SpeedPipeline",
    "SpeedPredictionLike",
    "SpeedPredictor",
    "device_rotation",
    "odometry_from_states",
    "speed_measurements_from_prediction",
    "warm_up",
]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
F32 = NDArray[np.float32]

_POSE_INDEX: Final = np.array(ErrorState.POSE)
_DEFAULT_MAX_BATCH: Final = 256
_DEFAULT_MAX_HELD: Final = 256

EVENT_KINDS: Final[tuple[str, ...]] = (
    "initialized",
    "time_reset",
    "fallback_on",
    "fallback_off",
    "non_finite_reset",
)
"""Kinds of :class:`PipelineEvent`."""


class PipelineEvent(NamedTuple):
    """Something a user should hear about, at data time ``t_ns``: a kind of :data:`EVENT_KINDS`."""

    t_ns: int
    kind: str
    detail: str


def device_rotation(rpy_rad: Sequence[float]) -> FloatArray | None:
    """``R_bd`` (3, 3) of ``(roll, pitch, yaw)`` (``Rz Ry Rx``); None for the identity (all zero)."""
    if len(rpy_rad) != 3 or not all(math.isfinite(float(a)) for a in rpy_rad):
        raise ConfigError(f"device_to_body_rpy_rad must be three finite angles, got {tuple(rpy_rad)!r}")
    if all(float(a) == 0.0 for a in rpy_rad):
        return None
    roll, pitch, yaw = (float(a) for a in rpy_rad)
    return quat_to_rotmat(quat_from_euler_rpy(roll, pitch, yaw))


class _Input:
    """IMU input shared by both pipelines: the device-to-body rotation and the stream's push paths."""

    def __init__(self, stream: ImuStream, rpy_rad: Sequence[float]) -> None:
        self._stream = stream
        self._rotation = device_rotation(rpy_rad)
        self._rotation_t = None if self._rotation is None else np.ascontiguousarray(self._rotation.T)

    def _one(self, v: ArrayLike) -> ArrayLike:
        if self._rotation is None:
            return v
        arr = np.asarray(v, dtype=np.float64)
        return self._rotation @ arr if arr.shape == (3,) else arr  # malformed: the stream counts it

    def _many(self, v: ArrayLike) -> ArrayLike:
        if self._rotation_t is None:
            return v
        arr = np.asarray(v, dtype=np.float64)
        return arr @ self._rotation_t if arr.ndim == 2 and arr.shape[1] == 3 else arr

    def _note(self, t_ns: ArrayLike) -> None:
        """Hook: every pushed stamp (the odometry pipeline tracks the newest)."""

    def push_imu(self, t_ns: int, gyro_rad_s: ArrayLike, accel: ArrayLike) -> None:
        """One combined sample: gyro (3,) rad/s, accel (3,) in the stream's ``accel_units``."""
        self._note(np.array([t_ns]) if isinstance(t_ns, (int, np.integer)) else np.zeros(0, np.int64))
        self._stream.push_imu(t_ns, self._one(gyro_rad_s), self._one(accel))

    def push_gyro(self, t_ns: int, gyro_rad_s: ArrayLike) -> None:
        """One gyro sample (3,) rad/s of a split stream."""
        self._note(np.array([t_ns]) if isinstance(t_ns, (int, np.integer)) else np.zeros(0, np.int64))
        self._stream.push_gyro(t_ns, self._one(gyro_rad_s))

    def push_accel(self, t_ns: int, accel: ArrayLike) -> None:
        """One accelerometer sample (3,) of a split stream."""
        self._note(np.array([t_ns]) if isinstance(t_ns, (int, np.integer)) else np.zeros(0, np.int64))
        self._stream.push_accel(t_ns, self._one(accel))

    def push_imu_batch(self, t_ns: ArrayLike, gyro_rad_s: ArrayLike, accel: ArrayLike) -> None:
        """``(n,)`` stamps with ``(n, 3)`` gyro and accel (same result as ``n`` :meth:`push_imu` calls)."""
        self._note(t_ns)
        self._stream.push_imu_batch(t_ns, self._many(gyro_rad_s), self._many(accel))

    def push_gyro_batch(self, t_ns: ArrayLike, gyro_rad_s: ArrayLike) -> None:
        """``(n,)`` stamps with ``(n, 3)`` gyro of a split stream."""
        self._note(t_ns)
        self._stream.push_gyro_batch(t_ns, self._many(gyro_rad_s))

    def push_accel_batch(self, t_ns: ArrayLike, accel: ArrayLike) -> None:
        """``(n,)`` stamps with ``(n, 3)`` accel of a split stream."""
        self._note(t_ns)
        self._stream.push_accel_batch(t_ns, self._many(accel))

    @property
    def stream(self) -> ImuStream:
        """The IMU stream (for its counters and configuration)."""
        return self._stream


# ------------------------------------------------------------------------------------------ speed chain


class SpeedPredictionLike(Protocol):
    """What :meth:`SpeedPredictor.predict` returns (:class:`deep_speed_ins.speed.inference.SpeedPrediction`):
    ``(B,)`` arrays, components None when the model has none."""

    @property
    def speed_mps(self) -> F32: ...
    @property
    def variance_mps2(self) -> F32: ...
    @property
    def horizontal_mps(self) -> F32 | None: ...
    @property
    def horizontal_variance_mps2(self) -> F32 | None: ...
    @property
    def vertical_mps(self) -> F32 | None: ...
    @property
    def vertical_variance_mps2(self) -> F32 | None: ...


class SpeedPredictor(Protocol):
    """A speed model (:class:`deep_speed_ins.speed.inference.SpeedEstimator`): windows ``(B, N, 6)`` in."""

    @property
    def window_s(self) -> float: ...
    @property
    def rate_hz(self) -> float: ...
    @property
    def window_samples(self) -> int: ...
    def predict(self, windows: NDArray[np.float32]) -> SpeedPredictionLike: ...


def speed_measurements_from_prediction(
    t_end_ns: Sequence[int], window_ns: int, prediction: SpeedPredictionLike
) -> list[SpeedMeasurement]:
    """One :class:`SpeedMeasurement` per window end ``(B,)`` from a ``(B,)`` prediction.

    Values are the model's float32 numbers as Python floats (what the speed message carries); a
    component is included only when both its value and its variance are given.
    """
    speed = prediction.speed_mps.astype(np.float64).tolist()
    var = prediction.variance_mps2.astype(np.float64).tolist()

    def part(values: F32 | None, variances: F32 | None) -> tuple[list[float | None], list[float | None]]:
        if values is None or variances is None:
            return [None] * len(speed), [None] * len(speed)
        return list(values.astype(np.float64).tolist()), list(variances.astype(np.float64).tolist())

    h, hv = part(prediction.horizontal_mps, prediction.horizontal_variance_mps2)
    v, vv = part(prediction.vertical_mps, prediction.vertical_variance_mps2)
    return [
        SpeedMeasurement(
            t_start_ns=int(t) - window_ns,
            t_end_ns=int(t),
            speed_mps=speed[i],
            variance_mps2=var[i],
            horizontal_mps=h[i],
            horizontal_variance_mps2=hv[i],
            vertical_mps=v[i],
            vertical_variance_mps2=vv[i],
        )
        for i, t in enumerate(t_end_ns)
    ]


class SpeedPipeline(_Input):
    """IMU -> windows -> batched CNN -> speed measurements (module docstring).

    Args:
        stream_config: grid and windows; its ``window_s`` and ``rate_hz`` must be the predictor's.
        predictor: the speed model.
        device_to_body_rpy_rad: fixed device-to-body rotation applied to every input vector.
        max_batch: windows per ``predict`` call at most.
        max_pending_windows: when :meth:`process` finds more windows waiting than this, the oldest are
            dropped and counted (a live node that cannot keep up); None keeps all (offline).

    Counters (:attr:`counters`): ``windows`` (complete windows taken from the stream), ``windows_dropped``
    (backlog), ``predict_calls``, ``speeds_out``, ``speeds_non_finite`` (model outputs that were not
    finite: dropped), and the stream's counters prefixed ``stream_``.
    """

    def __init__(
        self,
        stream_config: ImuStreamConfig,
        predictor: SpeedPredictor,
        *,
        device_to_body_rpy_rad: Sequence[float] = (0.0, 0.0, 0.0),
        max_batch: int = _DEFAULT_MAX_BATCH,
        max_pending_windows: int | None = None,
    ) -> None:
        if not isinstance(stream_config, ImuStreamConfig):
            raise ConfigError(f"stream_config must be an ImuStreamConfig, got {type(stream_config).__name__}")
        if (
            abs(float(predictor.window_s) - float(stream_config.window_s)) > 1e-9
            or abs(float(predictor.rate_hz) - float(stream_config.rate_hz)) > 1e-9
        ):
            raise ConfigError(
                f"the speed model takes {predictor.window_s:g} s windows at {predictor.rate_hz:g} Hz but the "
                f"stream makes {stream_config.window_s:g} s at {stream_config.rate_hz:g} Hz"
            )
        if isinstance(max_batch, bool) or not isinstance(max_batch, int) or max_batch < 1:
            raise ConfigError(f"max_batch must be an int >= 1, got {max_batch!r}")
        if max_pending_windows is not None and (
            isinstance(max_pending_windows, bool)
            or not isinstance(max_pending_windows, int)
            or max_pending_windows < 1
        ):
            raise ConfigError(f"max_pending_windows must be None or an int >= 1, got {max_pending_windows!r}")
        super().__init__(
            ImuStream(stream_config, emit_samples=False, emit_windows=True), device_to_body_rpy_rad
        )
        self._predictor = predictor
        self._window_ns = stream_config.window_ns
        self._max_batch = max_batch
        self._max_pending = max_pending_windows
        self._counts = dict.fromkeys(
            ("windows", "windows_dropped", "predict_calls", "speeds_out", "speeds_non_finite"), 0
        )

    @property
    def config(self) -> ImuStreamConfig:
        """The stream configuration."""
        return self._stream.config

    @property
    def counters(self) -> dict[str, int]:
        """A copy of the counters (class docstring)."""
        out = dict(self._counts)
        out.update({f"stream_{k}": v for k, v in self._stream.counters.items()})
        return out

    def pending_windows(self) -> int:
        """Windows produced by the stream and not yet processed (popped by :meth:`process`)."""
        return self._stream.counters["windows_out"] - self._counts["windows"]

    def take_windows(self) -> list[ImuWindow]:
        """The complete windows pushed so far (oldest first), not yet predicted; counted in ``windows``.

        With :meth:`predict` it splits :meth:`process` for a node whose IMU intake must not wait for
        inference: take windows in the intake callback, predict them in another thread.
        """
        windows = self._stream.pop_windows()
        self._counts["windows"] += len(windows)
        return windows

    def predict(self, windows: Sequence[ImuWindow]) -> list[SpeedMeasurement]:
        """Speeds of ``windows`` (batches of at most ``max_batch``), in their order; a model output that
        is not finite is dropped and counted (``speeds_non_finite``). Model errors propagate."""
        out: list[SpeedMeasurement] = []
        for start in range(0, len(windows), self._max_batch):
            part = windows[start : start + self._max_batch]
            batch = np.stack([w.data for w in part])
            prediction = self._predictor.predict(batch)
            self._counts["predict_calls"] += 1
            for m in speed_measurements_from_prediction(
                [w.t_end_ns for w in part], self._window_ns, prediction
            ):
                if _finite_measurement(m):
                    out.append(m)
                else:
                    self._counts["speeds_non_finite"] += 1
        self._counts["speeds_out"] += len(out)
        return out

    def process(self) -> list[SpeedMeasurement]:
        """Predict every complete window pushed so far (beyond ``max_pending_windows`` the oldest are
        dropped and counted); speeds in window order."""
        windows = self.take_windows()
        if self._max_pending is not None and len(windows) > self._max_pending:
            drop = len(windows) - self._max_pending
            self._counts["windows_dropped"] += drop
            windows = windows[drop:]
        return self.predict(windows) if windows else []


def _valid_measurement(m: SpeedMeasurement) -> bool:
    """Finite, no negative value or variance, positive total variance (what the filter accepts)."""
    if not _finite_measurement(m) or m.variance_mps2 <= 0.0:
        return False
    values = (
        m.speed_mps,
        m.horizontal_mps,
        m.horizontal_variance_mps2,
        m.vertical_mps,
        m.vertical_variance_mps2,
    )
    return all(v is None or v >= 0.0 for v in values)


def _finite_measurement(m: SpeedMeasurement) -> bool:
    values = (
        m.speed_mps,
        m.variance_mps2,
        m.horizontal_mps,
        m.horizontal_variance_mps2,
        m.vertical_mps,
        m.vertical_variance_mps2,
    )
    return all(v is None or math.isfinite(v) for v in values)


# --------------------------------------------------------------------------------------- odometry chain


@dataclass(frozen=True, eq=False)
class OdometryBatch:
    """Odometry rows (what ``nav_msgs/Odometry`` carries), ``n`` of them in time order.

    t_ns (n,), position_m (n, 3), orientation_wxyz (n, 4) ``q_nb``, velocity_nav_mps (n, 3),
    velocity_body_mps (n, 3), angular_rate_body_rad_s (n, 3), pose_covariance (n, 6, 6) (x y z and
    rotations about the navigation axes, REP-103), twist_covariance (n, 6, 6) (body vx vy vz wx wy wz).
    """

    t_ns: IntArray
    position_m: FloatArray
    orientation_wxyz: FloatArray
    velocity_nav_mps: FloatArray
    velocity_body_mps: FloatArray
    angular_rate_body_rad_s: FloatArray
    pose_covariance: FloatArray
    twist_covariance: FloatArray

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])

    @classmethod
    def empty(cls) -> OdometryBatch:
        """A batch of no rows."""
        z3 = np.zeros((0, 3))
        z66 = np.zeros((0, 6, 6))
        return cls(np.zeros(0, np.int64), z3, np.zeros((0, 4)), z3, z3, z3, z66, z66)

    def estimate(self, i: int) -> OdometryEstimate:
        """Row ``i`` as the EKF's :class:`~deep_speed_ins.ekf.filter.OdometryEstimate`."""
        return OdometryEstimate(
            t_ns=int(self.t_ns[i]),
            position_m=self.position_m[i].copy(),
            orientation_wxyz=self.orientation_wxyz[i].copy(),
            velocity_nav_mps=self.velocity_nav_mps[i].copy(),
            velocity_body_mps=self.velocity_body_mps[i].copy(),
            angular_rate_body_rad_s=self.angular_rate_body_rad_s[i].copy(),
            pose_covariance=self.pose_covariance[i].copy(),
            twist_covariance=self.twist_covariance[i].copy(),
        )

    def rows(self) -> Iterator[OdometryEstimate]:
        """Every row as an :class:`~deep_speed_ins.ekf.filter.OdometryEstimate`."""
        for i in range(len(self)):
            yield self.estimate(i)


def odometry_from_states(
    t_ns: IntArray,
    states: FloatArray,
    covariances: FloatArray,
    gyro_rad_s: FloatArray,
    config: EkfConfig,
) -> OdometryBatch:
    """Odometry rows from filter states, as :meth:`InsEkf.estimate` computes them, vectorised.

    ``states`` (n, 16) nominal ``[p, v, q_wxyz, ba, bg]`` after each sample, ``covariances`` (n, 15, 15)
    core covariances, ``gyro_rad_s`` (n, 3) the raw gyro sample of each (the body rate is ``gyro - bg``).
    """
    n = t_ns.shape[0]
    if (
        states.shape != (n, Nominal.SIZE)
        or covariances.shape != (n, ErrorState.SIZE, ErrorState.SIZE)
        or gyro_rad_s.shape != (n, 3)
    ):
        raise ConfigError(
            f"odometry_from_states: need (n, 16), (n, 15, 15), (n, 3) for n = {n}, got "
            f"{states.shape}, {covariances.shape}, {gyro_rad_s.shape}"
        )
    if n == 0:
        return OdometryBatch.empty()
    p = states[:, Nominal.POSITION]
    v = states[:, Nominal.VELOCITY]
    q = states[:, Nominal.ORIENTATION]
    rot = quat_to_rotmat(q)
    rot_t = np.ascontiguousarray(np.transpose(rot, (0, 2, 1)))
    velocity_body = np.einsum("nij,nj->ni", rot_t, v)
    pose_cov = np.ascontiguousarray(covariances[:, _POSE_INDEX][:, :, _POSE_INDEX])
    skew_v = np.zeros((n, 3, 3))
    skew_v[:, 0, 1], skew_v[:, 0, 2] = -v[:, 2], v[:, 1]
    skew_v[:, 1, 0], skew_v[:, 1, 2] = v[:, 2], -v[:, 0]
    skew_v[:, 2, 0], skew_v[:, 2, 1] = -v[:, 1], v[:, 0]
    jac = np.zeros((n, 6, ErrorState.SIZE))
    jac[:, 0:3, ErrorState.VELOCITY] = rot_t
    jac[:, 0:3, ErrorState.ATTITUDE] = rot_t @ skew_v
    jac[:, 3:6, ErrorState.GYRO_BIAS] = -np.eye(3)
    twist_cov = jac @ covariances @ np.transpose(jac, (0, 2, 1))
    white = config.gyro_noise_density_rad_s_rthz**2 * config.rate_hz
    twist_cov[:, 3:6, 3:6] += np.eye(3) * white
    twist_cov = 0.5 * (twist_cov + np.transpose(twist_cov, (0, 2, 1)))
    return OdometryBatch(
        t_ns=np.asarray(t_ns, dtype=np.int64).copy(),
        position_m=p.copy(),
        orientation_wxyz=q.copy(),
        velocity_nav_mps=v.copy(),
        velocity_body_mps=velocity_body,
        angular_rate_body_rad_s=gyro_rad_s - states[:, Nominal.GYRO_BIAS],
        pose_covariance=pose_cov,
        twist_covariance=twist_cov,
    )


@dataclass(frozen=True)
class _Held:
    t_end_ns: int
    measurement: SpeedMeasurement


class OdometryPipeline(_Input):
    """IMU and speeds -> InsEkf -> odometry, with the cnn fallback and clock resets (module docstring).

    Args:
        stream_config: the grid; ``rate_hz``, ``window_s`` and ``hop_s`` must equal the filter's
            ``rate_hz``, ``window_s`` and ``clone_interval_s``.
        ekf_config: the filter.
        speed_timeout_s: data time without a speed after which the fallback pseudo-speed is used
            (``speed_mode`` cnn only).
        publish_rate_hz: 0 for a row per grid sample, else rows at the decimated grid (module docstring).
        device_to_body_rpy_rad: fixed device-to-body rotation applied to every input vector.
        max_held: speeds held for the future at most (the oldest is dropped and counted beyond).
        max_events: events kept for :meth:`pop_events` at most (older ones are dropped; counters stay).

    Counters (:attr:`counters`): ``samples`` (grid samples processed), ``odometry_out``, ``time_resets``,
    ``speeds_in``, ``speeds_held``, ``speeds_dropped_stale`` (an old epoch's, after a clock reset),
    ``speeds_dropped_overflow``, ``speeds_rejected_duplicate`` (a valid speed for a window end already
    received in this epoch: one window, one measurement), ``speed_<reason>`` per
    :class:`~deep_speed_ins.ekf.filter.MeasurementResult` reason (``speed_applied``, ``speed_rejected_gate``,
    ``speed_too_late``, ...), ``fallback_activations``, ``fallback_recoveries``,
    ``fallback_speeds_applied``, ``fallback_speeds_rejected``; the stream's counters prefixed
    ``stream_`` and the filter's prefixed ``ekf_`` (summed over resets).
    """

    def __init__(
        self,
        stream_config: ImuStreamConfig,
        ekf_config: EkfConfig,
        *,
        speed_timeout_s: float = 2.0,
        publish_rate_hz: float = 0.0,
        device_to_body_rpy_rad: Sequence[float] = (0.0, 0.0, 0.0),
        max_held: int = _DEFAULT_MAX_HELD,
        max_events: int = 256,
    ) -> None:
        if not isinstance(stream_config, ImuStreamConfig):
            raise ConfigError(f"stream_config must be an ImuStreamConfig, got {type(stream_config).__name__}")
        if not isinstance(ekf_config, EkfConfig):
            raise ConfigError(f"ekf_config must be an EkfConfig, got {type(ekf_config).__name__}")
        if (
            stream_config.period_ns != ekf_config.period_ns
            or stream_config.window_ns != ekf_config.window_ns
            or stream_config.hop_ns != ekf_config.clone_interval_ns
        ):
            raise ConfigError(
                "stream and filter disagree: rate_hz, window_s and hop_s of the stream must equal rate_hz, "
                f"window_s and clone_interval_s of the filter (stream {stream_config.rate_hz:g} Hz, "
                f"{stream_config.window_s:g} s, {stream_config.hop_s:g} s; filter {ekf_config.rate_hz:g} Hz, "
                f"{ekf_config.window_s:g} s, {ekf_config.clone_interval_s:g} s)"
            )
        if isinstance(speed_timeout_s, bool) or not (
            isinstance(speed_timeout_s, (int, float))
            and math.isfinite(speed_timeout_s)
            and speed_timeout_s > 0
        ):
            raise ConfigError(f"speed_timeout_s must be a finite number > 0, got {speed_timeout_s!r}")
        if isinstance(publish_rate_hz, bool) or not (
            isinstance(publish_rate_hz, (int, float))
            and math.isfinite(publish_rate_hz)
            and publish_rate_hz >= 0
        ):
            raise ConfigError(f"publish_rate_hz must be a finite number >= 0, got {publish_rate_hz!r}")
        if publish_rate_hz > stream_config.rate_hz:
            raise ConfigError(
                f"publish_rate_hz ({publish_rate_hz:g}) must not exceed rate_hz ({stream_config.rate_hz:g})"
            )
        for name, value in (("max_held", max_held), ("max_events", max_events)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ConfigError(f"{name} must be an int >= 1, got {value!r}")
        super().__init__(
            ImuStream(stream_config, emit_samples=True, emit_windows=False), device_to_body_rpy_rad
        )
        self._ekf_config = ekf_config
        self._ekf = InsEkf(ekf_config)
        self._cnn = ekf_config.speed_mode == SpeedMode.CNN
        self._timeout_ns = round(float(speed_timeout_s) * NS_PER_S)
        self._publish_period_ns = round(NS_PER_S / publish_rate_hz) if publish_rate_hz > 0 else 0
        self._last_bucket = -1
        self._hop_ns = stream_config.hop_ns
        self._window_ns = stream_config.window_ns
        self._reset_ns = stream_config.backward_jump_reset_ns
        self._max_held = max_held
        self._held: list[_Held] = []
        self._events: collections.deque[PipelineEvent] = collections.deque(maxlen=max_events)
        self._t_last = -1  # newest processed grid instant (-1: none in this epoch)
        self._jump_from_ns: int | None = None  # a backward jump was pushed: reset at the next sample
        self._newest_input_ns = -1  # newest pushed input stamp (-1: none in this epoch)
        self._old_epoch_newest_ns: int | None = None  # after a backward jump: the old epoch's newest
        self._speed_ref_ns: int | None = None  # data time of the last speed arrival (or initialisation)
        self._fallback = False
        self._ekf_totals: dict[str, int] = {}
        self._speed_reasons: dict[str, int] = {}
        self._speed_ends: set[int] = set()  # window ends of the valid speeds received in this epoch
        self._counts = dict.fromkeys(
            (
                "samples",
                "odometry_out",
                "time_resets",
                "speeds_in",
                "speeds_held",
                "speeds_dropped_stale",
                "speeds_dropped_overflow",
                "speeds_rejected_duplicate",
                "fallback_activations",
                "fallback_recoveries",
                "fallback_speeds_applied",
                "fallback_speeds_rejected",
                "non_finite_resets",
            ),
            0,
        )

    # ---- state ----

    @property
    def ekf(self) -> InsEkf:
        """The filter (read its state; feed it only through this pipeline)."""
        return self._ekf

    @property
    def ekf_config(self) -> EkfConfig:
        """The filter configuration."""
        return self._ekf_config

    @property
    def fallback_active(self) -> bool:
        """Whether the constant pseudo-speed is in use because speeds stopped arriving."""
        return self._fallback

    @property
    def last_speed_age_s(self) -> float:
        """Data time since the last speed arrived (or since initialisation); NaN before initialisation."""
        if self._speed_ref_ns is None or self._t_last < 0:
            return math.nan
        return (self._t_last - self._speed_ref_ns) / NS_PER_S

    @property
    def held_speeds(self) -> int:
        """Speeds waiting for the filter to reach their window end."""
        return len(self._held)

    @property
    def counters(self) -> dict[str, int]:
        """A copy of the counters (class docstring)."""
        out = dict(self._counts)
        out.update({f"speed_{k}": v for k, v in sorted(self._speed_reasons.items())})
        out.update({f"stream_{k}": v for k, v in self._stream.counters.items()})
        totals = dict(self._ekf_totals)
        for k, v in self._ekf.counters.items():
            totals[k] = v if k == "resets" else totals.get(k, 0) + v
        out.update({f"ekf_{k}": v for k, v in totals.items()})
        return out

    def pop_events(self) -> list[PipelineEvent]:
        """Events since the last call, oldest first."""
        events = list(self._events)
        self._events.clear()
        return events

    # ---- input ----

    def _note(self, t_ns: ArrayLike) -> None:
        """Track the newest pushed stamp; a backward jump drops the held speeds (old epoch)."""
        t = np.asarray(t_ns)
        if t.ndim != 1 or t.size == 0 or not np.issubdtype(t.dtype, np.integer):
            return
        newest = self._newest_input_ns
        first_min = int(t.min())
        if newest < 0 or first_min >= newest - self._reset_ns:
            self._newest_input_ns = max(newest, int(t.max()))
            if self._old_epoch_newest_ns is not None and self._newest_input_ns > self._old_epoch_newest_ns:
                self._old_epoch_newest_ns = None  # the new epoch has passed the old one: no confusion left
            return
        jumped = False
        for stamp in t.tolist():  # rare: a candidate jump; follow the epochs in order
            if newest >= 0 and stamp < newest - self._reset_ns:
                jumped = True
                self._old_epoch_newest_ns = newest
                newest = stamp
            elif stamp > newest:
                newest = stamp
        self._newest_input_ns = newest
        if not jumped:
            return
        if self._held:
            self._counts["speeds_dropped_stale"] += len(self._held)
            self._held.clear()
        self._speed_ends.clear()
        # The filter restarts at the next processed sample; speeds pushed before that are the new
        # epoch's and wait for it (they are not "late" against the old epoch's time).
        if self._t_last >= 0:
            self._jump_from_ns = self._t_last
        self._t_last = -1

    def push_speed(self, measurement: SpeedMeasurement) -> MeasurementResult:
        """A speed for ``(t_start, t_end]``: applied now (late: by rollback) or held until ``t_end``.

        Judged in this order, each offer counted once: a non-finite or negative value or variance is
        given to the filter at once, which rejects and counts it (``speed_non_finite``,
        ``speed_invalid``), never held; an old epoch's speed in flight is ``speeds_dropped_stale``; a
        second speed for a window end already received in this epoch is ``speeds_rejected_duplicate``
        (remembered while it could still be applied, ``max_speed_delay_s`` behind the newest sample);
        the rest is held or applied.
        """
        if not isinstance(measurement, SpeedMeasurement):
            raise ConfigError(f"push_speed needs a SpeedMeasurement, got {type(measurement).__name__}")
        self._counts["speeds_in"] += 1
        if not _valid_measurement(measurement):
            return self._apply_speed(measurement, self._t_last)
        t_end = measurement.t_end_ns
        old = self._old_epoch_newest_ns
        if old is not None and self._newest_input_ns + self._reset_ns < t_end <= old + self._window_ns:
            self._counts["speeds_dropped_stale"] += 1
            return MeasurementResult(False, "stale")
        if t_end in self._speed_ends:
            self._counts["speeds_rejected_duplicate"] += 1
            return MeasurementResult(False, "duplicate")
        if len(self._speed_ends) > 2 * self._max_held:
            horizon = self._t_last - self._ekf_config.max_speed_delay_ns
            self._speed_ends = {t for t in self._speed_ends if t >= horizon}
        self._speed_ends.add(t_end)
        if t_end > self._t_last:
            if len(self._held) >= self._max_held:
                self._held.pop(0)
                self._counts["speeds_dropped_overflow"] += 1
            bisect.insort(self._held, _Held(t_end, measurement), key=lambda h: h.t_end_ns)
            self._counts["speeds_held"] += 1
            return MeasurementResult(False, "held_until_imu_reaches_it", pending=True)
        return self._apply_speed(measurement, self._t_last)

    def _apply_speed(self, m: SpeedMeasurement, now_ns: int) -> MeasurementResult:
        result = self._ekf.on_speed(m)
        self._speed_reasons[result.reason] = self._speed_reasons.get(result.reason, 0) + 1
        if self._cnn and _finite_measurement(m) and self._ekf.initialized:
            if self._speed_ref_ns is None or m.t_end_ns > self._speed_ref_ns:
                self._speed_ref_ns = m.t_end_ns
            # Only a timely speed ends the fallback: a backlog of late ones (a lagging speed node) is
            # applied by rollback but must not switch the fallback off and on at every arrival.
            if self._fallback and now_ns - self._speed_ref_ns <= self._timeout_ns:
                self._fallback = False
                self._counts["fallback_recoveries"] += 1
                detail = "speeds resumed: constant pseudo-speed fallback ended"
                self._events.append(PipelineEvent(now_ns, "fallback_off", detail))
        return result

    # ---- processing ----

    def _reset_filter(self) -> None:
        for k, v in self._ekf.counters.items():
            if k != "resets":
                self._ekf_totals[k] = self._ekf_totals.get(k, 0) + v
        self._ekf.reset()
        self._ekf_totals["resets"] = self._ekf.counters["resets"]
        self._speed_ref_ns = None
        self._fallback = False
        self._last_bucket = -1

    def _time_reset(self, t_ns: int) -> None:
        previous = self._jump_from_ns if self._jump_from_ns is not None else self._t_last
        self._jump_from_ns = None
        self._reset_filter()
        self._counts["time_resets"] += 1
        self._events.append(
            PipelineEvent(
                t_ns,
                "time_reset",
                f"IMU stamps jumped backward from {previous} to {t_ns} ns (clock reset, e.g. a looped bag): "
                "filter reset",
            )
        )

    def _watchdog(self, t_ns: int) -> None:
        """cnn mode, every initialised sample: enter the fallback after the timeout; while it is active,
        apply the constant pseudo-speed at clone instants at which the device is not still."""
        if self._speed_ref_ns is None or t_ns < self._speed_ref_ns:
            self._speed_ref_ns = t_ns
        cfg = self._ekf_config
        if not self._fallback:
            if t_ns - self._speed_ref_ns <= self._timeout_ns:
                return
            self._fallback = True
            self._counts["fallback_activations"] += 1
            age_s = (t_ns - self._speed_ref_ns) / NS_PER_S
            detail = (
                f"no speed for {age_s:.1f} s: constant pseudo-speed {cfg.constant_speed_mps:g} m/s "
                "until speeds resume"
            )
            self._events.append(PipelineEvent(t_ns, "fallback_on", detail))
        if t_ns % self._hop_ns != 0 or self._ekf.is_still:
            return
        m = SpeedMeasurement(
            t_ns - self._window_ns, t_ns, cfg.constant_speed_mps, cfg.constant_speed_sigma_mps**2
        )
        result = self._ekf.on_speed(m)
        self._counts["fallback_speeds_applied" if result.accepted else "fallback_speeds_rejected"] += 1

    def _batch_stop(self, i: int, t_ns: IntArray, breaks: IntArray) -> int:
        """See :func:`_batch_stop_impl`; ``breaks``: indices whose stamp is not above the previous.
        A few samples at a time (a live node: one per message) take the per-sample loop, which is
        cheaper there; the two give identical results."""
        if t_ns.shape[0] < _MIN_BATCH_SAMPLES:
            return i
        return _batch_stop_impl(self, i, t_ns, breaks)

    def _run_batch(  # noqa: PLR0917  (process()'s output buffers)
        self,
        samples: ImuSamples,
        i: int,
        stop: int,
        states: FloatArray,
        covs: FloatArray,
        rows: IntArray,
        k: int,
    ) -> int:
        """Samples ``i..stop-1`` through :meth:`InsEkf.on_imu_batch_states` (no Python per sample),
        with the per-sample loop's odometry rows (publish decimation) and, after the last sample, its
        held speeds; the run comes from :meth:`_batch_stop`, so nothing else of the loop acts inside
        it. Returns the new row count ``k``."""
        t = samples.t_ns[i:stop]
        used, x, p = self._ekf.on_imu_batch_states(t, samples.gyro_rad_s[i:stop], samples.accel_mps2[i:stop])
        t_last = int(t[-1])
        self._t_last = t_last
        idx = np.flatnonzero(used)
        if idx.shape[0]:
            period = self._publish_period_ns
            if period:
                bucket = t[idx] // period
                keep = np.empty(idx.shape[0], dtype=np.bool_)
                keep[0] = int(bucket[0]) != self._last_bucket
                keep[1:] = bucket[1:] != bucket[:-1]
                self._last_bucket = int(bucket[-1])
                idx = idx[keep]
            else:
                self._last_bucket = int(t[idx[-1]])
            m = idx.shape[0]
            states[k : k + m] = x[idx]
            covs[k : k + m] = p[idx]
            rows[k : k + m] = i + idx
            k += m
        while self._held and self._held[0].t_end_ns <= t_last:
            self._apply_speed(self._held.pop(0).measurement, t_last)
        return k

    def process(self) -> OdometryBatch:
        """Run the filter over every grid sample pushed so far; returns the new odometry rows.

        Per grid sample, in this order: the filter step (ZUPT, constant pseudo-speed of mode constant),
        the cnn watchdog (fallback pseudo-speed), the odometry row, then the held speeds ending at or
        before this instant. A non-finite state resets the filter (counted, an event); its rows are
        dropped.
        """
        samples = self._stream.pop_samples()
        n = samples.t_ns.shape[0]
        if n == 0:
            return OdometryBatch.empty()
        ekf = self._ekf
        t_list = samples.t_ns.tolist()
        gyro, accel = samples.gyro_rad_s, samples.accel_mps2
        states = np.empty((n, Nominal.SIZE))
        covs = np.empty((n, ErrorState.SIZE, ErrorState.SIZE))
        rows = np.empty(n, dtype=np.int64)
        k = 0
        period = self._publish_period_ns
        cnn = self._cnn
        batch_end = 0  # samples before it were run by the batch path (_run_batch)
        increasing = np.flatnonzero(np.diff(samples.t_ns) <= 0) + 1  # where a run must stop
        for i in range(n):
            if i < batch_end:
                continue
            stop = self._batch_stop(i, samples.t_ns, increasing)
            if stop > i:
                k = self._run_batch(samples, i, stop, states, covs, rows, k)
                batch_end = stop
                continue
            t = t_list[i]
            if t <= self._t_last or self._jump_from_ns is not None:
                self._time_reset(t)
            self._t_last = t
            was_initialized = ekf.initialized
            used = ekf.on_imu(t, gyro[i], accel[i])
            if not ekf.initialized:
                continue
            if not was_initialized:
                self._events.append(PipelineEvent(t, "initialized", "still interval found"))
            if cnn:
                self._watchdog(t)
            if used:
                bucket = t // period if period else t
                if bucket != self._last_bucket:
                    self._last_bucket = bucket
                    states[k] = ekf.nominal_state()
                    covs[k] = ekf.covariance()
                    rows[k] = i
                    k += 1
            while self._held and self._held[0].t_end_ns <= t:
                self._apply_speed(self._held.pop(0).measurement, t)
        self._counts["samples"] += n
        states, covs, idx = states[:k], covs[:k], rows[:k]
        finite = np.isfinite(states).all(axis=1) & np.isfinite(covs).all(axis=(1, 2))
        if not bool(finite.all()):
            bad = int(np.argmin(finite))
            self._counts["non_finite_resets"] += 1
            self._events.append(
                PipelineEvent(
                    int(samples.t_ns[idx[bad]]),
                    "non_finite_reset",
                    "filter state became non-finite: filter reset",
                )
            )
            self._reset_filter()
            states, covs, idx = states[:bad], covs[:bad], idx[:bad]
        self._counts["odometry_out"] += idx.shape[0]
        return odometry_from_states(samples.t_ns[idx], states, covs, gyro[idx], self._ekf_config)


_MIN_BATCH_SAMPLES: Final = 16
"""Fewer grid samples in one :meth:`OdometryPipeline.process` call take the per-sample loop."""


def _batch_stop_impl(pipe: OdometryPipeline, i: int, t_ns: IntArray, breaks: IntArray) -> int:
    """End (exclusive) of the run of samples from ``i`` that :meth:`OdometryPipeline._run_batch` can
    process exactly as the per-sample loop would; ``i`` when sample ``i`` needs the per-sample path."""
    ekf = pipe._ekf
    t0 = int(t_ns[i])
    if not ekf.initialized or pipe._jump_from_ns is not None or t0 <= pipe._t_last:
        return i
    n = t_ns.shape[0]
    j = int(np.searchsorted(breaks, i, side="right"))
    end = int(breaks[j]) if j < breaks.shape[0] else n  # strictly increasing stamps only
    if pipe._cnn:
        ref = pipe._speed_ref_ns
        if pipe._fallback or ref is None or t0 < ref:
            return i  # the watchdog acts (sets its reference, or applies the fallback)
        # The watchdog does nothing while t - ref <= timeout (ref changes only at held speeds).
        end = min(end, i + int(np.searchsorted(t_ns[i:end], ref + pipe._timeout_ns, side="right")))
    if pipe._held:
        # Held speeds are applied after the first sample at or after their window end: stop there.
        end = min(end, i + int(np.searchsorted(t_ns[i:end], pipe._held[0].t_end_ns, side="left")) + 1)
    return end


def warm_up(stream_config: ImuStreamConfig, ekf_config: EkfConfig) -> None:
    """Run an :class:`OdometryPipeline` of these configs over 3 s of a synthetic still device with one
    window speed, so that the filter's numba kernels are loaded (or compiled) now and not at the first
    real sample; a live node calls it before it subscribes (a first sample that takes seconds would
    overflow its IMU queue)."""
    pipe = OdometryPipeline(stream_config, ekf_config)
    period = stream_config.period_ns
    t = np.arange(1, round(3 * NS_PER_S / period) + 1, dtype=np.int64) * period + 1_000_000 * NS_PER_S
    accel = np.zeros((t.shape[0], 3))
    accel[:, 2] = ekf_config.gravity_mps2
    half = t.shape[0] // 2
    pipe.push_imu_batch(t[:half], np.zeros((half, 3)), accel[:half])
    pipe.process()
    t_end = (int(t[half - 1]) // stream_config.hop_ns) * stream_config.hop_ns
    pipe.push_speed(SpeedMeasurement(t_end - stream_config.window_ns, t_end, 0.0, 0.01))  # late: rollback
    for i in range(half, t.shape[0]):  # the per-sample path too
        pipe.push_imu(int(t[i]), np.zeros(3), accel[i])
        pipe.process()
