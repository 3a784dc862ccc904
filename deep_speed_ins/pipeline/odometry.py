"""The odometry chain (no rclpy, no torch): IMU -> :class:`~deep_speed_ins.imu.stream.ImuStream` grid
samples -> :class:`~deep_speed_ins.ekf.filter.InsEkf`; speed measurements in; :class:`OdometryBatch` es out.

``ekf_node``, ``deep-speed-ins replay`` and the evaluation (its dead reckoning and the forward pass of
its fix-point experiment, :mod:`deep_speed_ins.evaluation.forward`) run :class:`OdometryPipeline`, so a
bag replayed offline, the same bag played into the node and a recording evaluated are processed by the
same code. IMU input (per sample or batch, one combined stream or split
gyro/accel, the device-to-body rotation): :mod:`deep_speed_ins.pipeline.input`; the speeds usually come
from :class:`~deep_speed_ins.pipeline.speed.SpeedPipeline`.

Speed timing (the latency model)
    A speed for the window ending at ``t_end`` is applied right after the IMU grid sample at ``t_end``
    has been processed and its odometry taken (the EKF's ordering rule). A speed that arrives before the
    filter has reached ``t_end`` (offline replay pushes a chunk's speeds before processing the chunk) is
    held by the pipeline until then (not by the filter: see ``_held_speeds``); one that arrives later
    (live: after inference) is applied by the filter's rollback, which gives the state of applying it
    on time. Odometry already produced is not changed. So offline replay equals a live run with zero
    inference latency, and a live run differs from it only in the odometry published between ``t_end``
    and the speed's arrival.

Fallback pseudo-speed (``speed_mode`` cnn, ``speed_timeout_s`` not None)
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

Position fixes (:meth:`OdometryPipeline.push_fix`; the evaluation's fix-point experiment)
    Given to the filter at once, under its rule (:meth:`~deep_speed_ins.ekf.filter.InsEkf.on_position_fix`:
    applied after the first sample at or after the fix time; late: by rollback). The evaluation pushes
    each fix once the filter has reached it.

Odometry
    One :class:`OdometryBatch` row per processed grid sample once the filter is initialised, or, with
    ``publish_rate_hz > 0``, for the first processed sample in each ``round(1e9 / publish_rate_hz)`` ns
    bucket of absolute time. Rows are computed from the filter's state and covariance by
    :func:`odometry_from_states`, which gives what :meth:`~deep_speed_ins.ekf.filter.InsEkf.estimate` gives at
    that sample for a whole batch at once (both through
    :func:`~deep_speed_ins.ekf.odometry_covariance.odometry_covariances`).

Not thread-safe; call it from one thread (or one single-threaded executor).
"""

from __future__ import annotations

import collections
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Final, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from deep_speed_ins.ekf.config import EkfConfig, SpeedMode
from deep_speed_ins.ekf.filter import InsEkf
from deep_speed_ins.ekf.layout import ErrorState, Nominal
from deep_speed_ins.ekf.odometry_covariance import odometry_covariances
from deep_speed_ins.ekf.records import (
    MeasurementResult,
    OdometryEstimate,
    SpeedMeasurement,
    VelocityMeasurement,
)
from deep_speed_ins.ekf.rollback import TimeQueue
from deep_speed_ins.errors import ConfigError
from deep_speed_ins.imu.config import ImuStreamConfig
from deep_speed_ins.imu.epochs import epoch_breaks
from deep_speed_ins.imu.stream import ImuSamples, ImuStream
from deep_speed_ins.pipeline.input import BodyFrameInput
from deep_speed_ins.units import NS_PER_S

if TYPE_CHECKING:
    from collections.abc import Iterator

__all__ = [
    "EVENT_KINDS",
    "OdometryBatch",
    "OdometryPipeline",
    "PipelineEvent",
    "odometry_from_states",
    "warm_up",
]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

_DEFAULT_MAX_HELD: Final = 256
_MIN_BATCH_SAMPLES: Final = 16
"""Fewer grid samples in one :meth:`OdometryPipeline.process` call take the per-sample loop."""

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
    """Odometry rows from filter states, as :meth:`InsEkf.estimate` computes them, for a whole batch.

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
    white = config.gyro_noise_density_rad_s_rthz**2 * config.rate_hz
    velocity_body, pose_cov, twist_cov = odometry_covariances(states, covariances, white)
    return OdometryBatch(
        t_ns=np.asarray(t_ns, dtype=np.int64).copy(),
        position_m=states[:, Nominal.POSITION].copy(),
        orientation_wxyz=states[:, Nominal.ORIENTATION].copy(),
        velocity_nav_mps=states[:, Nominal.VELOCITY].copy(),
        velocity_body_mps=velocity_body,
        angular_rate_body_rad_s=gyro_rad_s - states[:, Nominal.GYRO_BIAS],
        pose_covariance=pose_cov,
        twist_covariance=twist_cov,
    )


class OdometryPipeline(BodyFrameInput):
    """IMU and speeds -> InsEkf -> odometry, with the cnn fallback and clock resets (module docstring).

    Args:
        stream_config: the grid; ``rate_hz``, ``window_s`` and ``hop_s`` must equal the filter's
            ``rate_hz``, ``window_s`` and ``clone_interval_s``.
        ekf_config: the filter.
        speed_timeout_s: data time without a speed after which the fallback pseudo-speed is used
            (``speed_mode`` cnn only); None: never (the evaluation's dead reckoning, whose speeds are
            all the speeds there are).
        publish_rate_hz: 0 for a row per grid sample, else rows at the decimated grid (module docstring).
        device_to_body_rpy_rad: fixed device-to-body rotation applied to every input vector.
        max_held: speeds held for the future at most (the oldest is dropped and counted beyond).
        max_events: events kept for :meth:`pop_events` at most (older ones are dropped; counters stay).
        record: keep the filter's forward-pass record (``InsEkf(record=True)``, :attr:`InsEkf.record`)
            for the smoothers (the evaluation's fix-point experiment); same results, more memory.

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
        speed_timeout_s: float | None = 2.0,
        publish_rate_hz: float = 0.0,
        device_to_body_rpy_rad: Sequence[float] = (0.0, 0.0, 0.0),
        max_held: int = _DEFAULT_MAX_HELD,
        max_events: int = 256,
        record: bool = False,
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
        if speed_timeout_s is not None and (
            isinstance(speed_timeout_s, bool)
            or not (
                isinstance(speed_timeout_s, (int, float))
                and math.isfinite(speed_timeout_s)
                and speed_timeout_s > 0
            )
        ):
            raise ConfigError(f"speed_timeout_s must be None or a finite number > 0, got {speed_timeout_s!r}")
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
        self._ekf = InsEkf(ekf_config, record=record)
        self._velocity_mode = ekf_config.speed_mode == SpeedMode.VELOCITY
        self._cnn = ekf_config.speed_mode == SpeedMode.CNN or self._velocity_mode  # measurements from outside
        self._watchdog_on = self._cnn and speed_timeout_s is not None  # the fallback may start
        self._timeout_ns = 0 if speed_timeout_s is None else round(float(speed_timeout_s) * NS_PER_S)
        self._publish_period_ns = round(NS_PER_S / publish_rate_hz) if publish_rate_hz > 0 else 0
        self._last_bucket = -1
        self._hop_ns = stream_config.hop_ns
        self._window_ns = stream_config.window_ns
        self._reset_ns = stream_config.backward_jump_reset_ns
        self._max_held = max_held
        # Speeds ahead of the filter, held here and not by InsEkf (which would hold them too): the
        # filter applies a held measurement inside the IMU step that reaches it, before the caller can
        # read that sample's state, whereas this pipeline takes the odometry row of the sample at
        # t_end first and applies the speed after it (module docstring). This hold also knows the
        # clock epochs (a backward jump drops it) and bounds the batch runs (_batch_run_end).
        self._held_speeds: TimeQueue[SpeedMeasurement | VelocityMeasurement] = TimeQueue()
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
    def max_held(self) -> int:
        """How many speeds ahead of the IMU are held at most (the oldest is dropped beyond)."""
        return self._max_held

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
        return len(self._held_speeds)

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

    def initialize(
        self,
        t_ns: int,
        position_m: ArrayLike,
        velocity_mps: ArrayLike,
        orientation_wxyz: ArrayLike,
        *,
        covariance: ArrayLike | None = None,
    ) -> None:
        """Start the filter at grid instant ``t_ns`` from a given state (position (3,), navigation
        velocity (3,), ``q_nb`` (4,), optionally its covariance (15, 15);
        :meth:`~deep_speed_ins.ekf.filter.InsEkf.initialize`) instead of the still interval; the
        evaluation starts from the ground truth. Samples processed afterwards must be later than
        ``t_ns``."""
        t = int(t_ns)
        self._on_stamps_pushed(np.array([t], dtype=np.int64))
        self._ekf.initialize(t, position_m, velocity_mps, orientation_wxyz, covariance=covariance)
        self._t_last = t
        self._events.append(PipelineEvent(t, "initialized", "initialised from a given state"))

    def _on_stamps_pushed(self, t_ns: ArrayLike) -> None:
        """Follow the clock epochs of the pushed stamps: track the newest; a backward jump of more than
        ``backward_jump_reset_s`` (the stream's clock-reset rule,
        :func:`~deep_speed_ins.imu.epochs.epoch_breaks`) drops the held speeds (old epoch) and makes the
        next processed sample reset the filter."""
        t = np.asarray(t_ns)
        if t.ndim != 1 or t.size == 0 or not np.issubdtype(t.dtype, np.integer):
            return
        breaks, self._newest_input_ns = epoch_breaks(t, self._newest_input_ns, self._reset_ns)
        if not breaks:
            if self._old_epoch_newest_ns is not None and self._newest_input_ns > self._old_epoch_newest_ns:
                self._old_epoch_newest_ns = None  # the new epoch has passed the old one: no confusion left
            return
        self._old_epoch_newest_ns = breaks[-1].previous_newest_ns
        if self._held_speeds:
            self._counts["speeds_dropped_stale"] += len(self._held_speeds)
            self._held_speeds.clear()
        self._speed_ends.clear()
        # The filter restarts at the next processed sample; speeds pushed before that are the new
        # epoch's and wait for it (they are not "late" against the old epoch's time).
        if self._t_last >= 0:
            self._jump_from_ns = self._t_last
        self._t_last = -1

    def push_speed(self, measurement: SpeedMeasurement | VelocityMeasurement) -> MeasurementResult:
        """A speed for ``(t_start, t_end]``: applied now (late: by rollback) or held until ``t_end``.

        Speed mode ``velocity`` takes window velocities: a :class:`VelocityMeasurement`, or the
        ``velocity`` a speed carries; a speed without one is applied as a speed (the filter's
        :meth:`~deep_speed_ins.ekf.filter.InsEkf.on_speed` takes speeds in both modes). Either keeps the
        fallback pseudo-speed away.

        Judged in this order, each offer counted once: a non-finite or negative value or variance is
        given to the filter at once, which rejects and counts it (``speed_non_finite``,
        ``speed_invalid``), never held; an old epoch's speed in flight is ``speeds_dropped_stale``; a
        second speed for a window end already received in this epoch is ``speeds_rejected_duplicate``
        (remembered while it could still be applied, ``max_speed_delay_s`` behind the newest sample);
        the rest is held or applied.
        """
        if not isinstance(measurement, (SpeedMeasurement, VelocityMeasurement)):
            raise ConfigError(
                "push_speed needs a SpeedMeasurement or VelocityMeasurement, "
                f"got {type(measurement).__name__}"
            )
        if (
            self._velocity_mode
            and isinstance(measurement, SpeedMeasurement)
            and measurement.velocity is not None
        ):
            measurement = measurement.velocity
        self._counts["speeds_in"] += 1
        if measurement.invalid_reason() is not None:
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
            if len(self._held_speeds) >= self._max_held:
                self._held_speeds.drop_first()
                self._counts["speeds_dropped_overflow"] += 1
            self._held_speeds.push(t_end, measurement)
            self._counts["speeds_held"] += 1
            return MeasurementResult(False, "held_until_imu_reaches_it", pending=True)
        return self._apply_speed(measurement, self._t_last)

    def push_fix(self, t_ns: int, position_m: ArrayLike, covariance_m2: ArrayLike) -> MeasurementResult:
        """A navigation-frame position fix (3,) with covariance (3, 3) at ``t_ns``, given to the filter
        at once (module docstring; counted by the filter: ``ekf_fix_in``, ``ekf_fix_rejected_*``, ...)."""
        return self._ekf.on_position_fix(t_ns, position_m, covariance_m2)

    def _apply_speed(self, m: SpeedMeasurement | VelocityMeasurement, now_ns: int) -> MeasurementResult:
        result = self._ekf.on_velocity(m) if isinstance(m, VelocityMeasurement) else self._ekf.on_speed(m)
        self._speed_reasons[result.reason] = self._speed_reasons.get(result.reason, 0) + 1
        if self._cnn and m.invalid_reason() != "non_finite" and self._ekf.initialized:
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
        """cnn mode with a timeout, every initialised sample: enter the fallback after the timeout;
        while it is active, apply the constant pseudo-speed at clone instants at which the device is
        not still."""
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

    def _batch_run_end(self, i: int, t_ns: IntArray, breaks: IntArray) -> int:
        """End (exclusive) of the run of samples from ``i`` that :meth:`_process_batch_run` can process
        exactly as the per-sample loop would; ``i`` when sample ``i`` needs the per-sample path.
        ``breaks``: indices whose stamp is not above the previous. A few samples at a time (a live node:
        one per message) take the per-sample loop, which is cheaper there; the two give identical
        results."""
        if t_ns.shape[0] < _MIN_BATCH_SAMPLES:
            return i
        t0 = int(t_ns[i])
        if not self._ekf.initialized or self._jump_from_ns is not None or t0 <= self._t_last:
            return i
        n = t_ns.shape[0]
        j = int(np.searchsorted(breaks, i, side="right"))
        end = int(breaks[j]) if j < breaks.shape[0] else n  # strictly increasing stamps only
        if self._watchdog_on:
            ref = self._speed_ref_ns
            if self._fallback or ref is None or t0 < ref:
                return i  # the watchdog acts (sets its reference, or applies the fallback)
            # The watchdog does nothing while t - ref <= timeout (ref changes only at held speeds).
            end = min(end, i + int(np.searchsorted(t_ns[i:end], ref + self._timeout_ns, side="right")))
        if self._held_speeds:
            # Held speeds are applied after the first sample at or after their window end: stop there.
            first_end = self._held_speeds.first_t_ns()
            end = min(end, i + int(np.searchsorted(t_ns[i:end], first_end, side="left")) + 1)
        return end

    def _process_batch_run(  # noqa: PLR0917  (process()'s output buffers)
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
        held speeds; the run comes from :meth:`_batch_run_end`, so nothing else of the loop acts inside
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
        for held in self._held_speeds.pop_due(t_last):
            self._apply_speed(held, t_last)
        return k

    def process(self) -> OdometryBatch:
        """Run the filter over every grid sample pushed so far; returns the new odometry rows.

        Per grid sample, in this order: the filter step (ZUPT, constant pseudo-speed of mode constant),
        the cnn watchdog (fallback pseudo-speed), the odometry row, then the held speeds ending at or
        before this instant. A non-finite state resets the filter (counted, an event); its rows are
        dropped.
        """
        return self._process_samples(self._stream.pop_samples())

    def process_grid(self, samples: ImuSamples) -> OdometryBatch:
        """:meth:`process` for grid samples made elsewhere (one per grid instant of this pipeline's
        stream, body frame), e.g. a recording that has already been through an
        :class:`~deep_speed_ins.imu.stream.ImuStream` of the same grid (the evaluation). The samples
        bypass this pipeline's stream and rotation; use either this or the ``push_*`` methods."""
        if not isinstance(samples, ImuSamples):
            raise ConfigError(f"process_grid needs ImuSamples, got {type(samples).__name__}")
        if samples.t_ns.shape[0] and np.any(samples.t_ns % self._stream.config.period_ns != 0):
            raise ConfigError("process_grid: every stamp must be a grid instant (a multiple of the period)")
        self._on_stamps_pushed(samples.t_ns)
        return self._process_samples(samples)

    def _process_samples(self, samples: ImuSamples) -> OdometryBatch:
        """The work of :meth:`process` on grid samples (its docstring)."""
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
        watchdog_on = self._watchdog_on
        batch_end = 0  # samples before it were run by the batch path (_process_batch_run)
        increasing = np.flatnonzero(np.diff(samples.t_ns) <= 0) + 1  # where a run must stop
        for i in range(n):
            if i < batch_end:
                continue
            stop = self._batch_run_end(i, samples.t_ns, increasing)
            if stop > i:
                k = self._process_batch_run(samples, i, stop, states, covs, rows, k)
                batch_end = stop
                continue
            t = t_list[i]
            if t <= self._t_last or self._jump_from_ns is not None:
                self._time_reset(t)
            self._t_last = t
            was_initialized = ekf.initialized
            used = ekf.on_imu(t, gyro[i], accel[i])
            if not ekf.initialized:
                # A window ending before the filter starts: offered now, refused as not initialised
                # (held on, it would reach the filter at its start and be refused as too late).
                for held in self._held_speeds.pop_due(t):
                    self._apply_speed(held, t)
                continue
            if not was_initialized:
                self._events.append(PipelineEvent(t, "initialized", "still interval found"))
            if watchdog_on:
                self._watchdog(t)
            if used:
                bucket = t // period if period else t
                if bucket != self._last_bucket:
                    self._last_bucket = bucket
                    states[k] = ekf.nominal_state()
                    covs[k] = ekf.covariance()
                    rows[k] = i
                    k += 1
            for held in self._held_speeds.pop_due(t):
                self._apply_speed(held, t)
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
