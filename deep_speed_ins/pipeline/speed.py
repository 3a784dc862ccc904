"""The speed chain (no rclpy, no torch): IMU -> :class:`~deep_speed_ins.imu.stream.ImuStream` windows ->
batched ``predictor.predict`` -> :class:`~deep_speed_ins.ekf.filter.SpeedMeasurement` s for
``(t_start_ns, t_end_ns]``.

``speed_node``, ``deep-speed-ins replay`` and the evaluation run :class:`SpeedPipeline`, so a window's
speed is computed by the same code wherever it is used. IMU input (per sample or batch, one combined
stream or split gyro/accel, the device-to-body rotation): :mod:`deep_speed_ins.pipeline.input`.
With a :class:`~deep_speed_ins.speed.barometer_correction.BarometerCorrection`, pressure pushed with
:meth:`SpeedPipeline.push_pressure` corrects the speeds of the windows it shows climbing (the
barometer's vertical speed read with the correction's lag; windows it does not cover stay as the
network gave them).

Not thread-safe; call it from one thread (or one single-threaded executor).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Final, Protocol

import numpy as np
from numpy.typing import NDArray

from deep_speed_ins.barometer import BarometerTrack
from deep_speed_ins.ekf.records import SpeedMeasurement, VelocityMeasurement
from deep_speed_ins.errors import ConfigError
from deep_speed_ins.imu.config import ImuStreamConfig
from deep_speed_ins.imu.stream import ImuStream, ImuWindow
from deep_speed_ins.imu.units_check import UnitsCheck
from deep_speed_ins.pipeline.input import BodyFrameInput
from deep_speed_ins.speed.barometer_correction import BarometerCorrection

__all__ = [
    "WINDOW_GRAVITY_FRACTION",
    "SpeedPipeline",
    "SpeedPredictionLike",
    "SpeedPredictor",
    "speed_measurements_from_prediction",
]

F32 = NDArray[np.float32]

_DEFAULT_MAX_BATCH: Final = 256
_MAX_HELD_VERTICAL_SPEEDS: Final = 4096
WINDOW_GRAVITY_FRACTION: Final = 0.25
"""A window whose mean ``|a|`` is further than this fraction of ``g`` from ``g`` is refused. Over two
seconds of hand-held motion the mean stays within a few percent of gravity (the shared recordings:
9.44-10.52 m/s^2 over every 2 s); an accelerometer in g reads 1.0."""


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
    component is included only when both its value and its variance are given. A prediction with
    ``velocity_mps`` (B, 3) and ``velocity_covariance_mps2`` (B, 3, 3) (a model with the velocity head)
    attaches a :class:`VelocityMeasurement` to each speed.
    """
    speed = prediction.speed_mps.astype(np.float64).tolist()
    var = prediction.variance_mps2.astype(np.float64).tolist()

    vel = getattr(prediction, "velocity_mps", None)
    vel_cov = getattr(prediction, "velocity_covariance_mps2", None)
    velocities: list[VelocityMeasurement | None] = [None] * len(speed)
    if vel is not None and vel_cov is not None:
        v64, c64 = vel.astype(np.float64), vel_cov.astype(np.float64)
        velocities = [
            VelocityMeasurement(int(t) - window_ns, int(t), v64[i], c64[i]) for i, t in enumerate(t_end_ns)
        ]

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
            velocity=velocities[i],
        )
        for i, t in enumerate(t_end_ns)
    ]


class SpeedPipeline(BodyFrameInput):
    """IMU -> windows -> batched CNN -> speed measurements (module docstring).

    Args:
        stream_config: grid and windows; its ``window_s`` and ``rate_hz`` must be the predictor's.
        predictor: the speed model.
        device_to_body_rpy_rad: fixed device-to-body rotation applied to every input vector.
        max_batch: windows per ``predict`` call at most.
        max_pending_windows: when :meth:`process` finds more windows waiting than this, the oldest are
            dropped and counted (a live node that cannot keep up); None keeps all (offline).
        barometer_correction: corrects climbing windows with the pressure pushed (None: pressure is
            counted and ignored).

    Counters (:attr:`counters`): ``windows`` (complete windows taken from the stream), ``windows_dropped``
    (backlog), ``predict_calls``, ``speeds_out``, ``speeds_non_finite`` (model outputs that were not
    finite: dropped), ``velocities_out`` (speeds carrying a velocity), ``velocities_invalid`` (a
    velocity not finite or its covariance not positive definite: dropped, its speed kept),
    ``pressure_in`` / ``pressure_rejected`` (samples the barometer track took / refused: non-finite, outside
    30-110 kPa, stamps not increasing), ``pressure_time_resets`` (the track started afresh after a clock
    jump back), ``speeds_barometer_corrected``, and the stream's counters prefixed ``stream_``.
    """

    def __init__(
        self,
        stream_config: ImuStreamConfig,
        predictor: SpeedPredictor,
        *,
        device_to_body_rpy_rad: Sequence[float] = (0.0, 0.0, 0.0),
        max_batch: int = _DEFAULT_MAX_BATCH,
        max_pending_windows: int | None = None,
        barometer_correction: BarometerCorrection | None = None,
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
            (
                "windows",
                "windows_dropped",
                "windows_refused_gravity",
                "predict_calls",
                "speeds_out",
                "speeds_non_finite",
                "velocities_out",
                "velocities_invalid",
                "pressure_in",
                "pressure_rejected",
                "pressure_time_resets",
                "speeds_barometer_corrected",
            ),
            0,
        )
        self._barometer = barometer_correction
        lag_s = barometer_correction.lag_s if barometer_correction is not None else 0.0
        self._track = BarometerTrack(lag_s=lag_s)
        # The barometer's vertical speed of each window taken by take_windows, until predict uses it.
        self._window_vz: dict[int, float | None] = {}
        self._gravity_mps2 = float(stream_config.standard_gravity_mps2)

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

    def push_pressure(self, t_ns: int, pressure_pa: float) -> bool:
        """Offer one barometer sample (Pa); False, and counted, when the track refuses it. Call it from
        the thread that pushes the IMU and takes the windows. A stamp further back than the stream's
        clock-reset jump (a looped bag) starts the track afresh (``pressure_time_resets``)."""
        newest = self._track.newest_ns
        if newest is not None and int(t_ns) < newest - self._stream.config.backward_jump_reset_ns:
            self._track = BarometerTrack(lag_s=self._track.lag_ns / 1e9)
            self._counts["pressure_time_resets"] += 1
        taken = self._track.push(t_ns, pressure_pa)
        self._counts["pressure_in" if taken else "pressure_rejected"] += 1
        return taken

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
        if self._barometer is not None:
            # Read now, in the intake's thread, with the pressure pushed so far: predict may run in another.
            for w in windows:
                self._window_vz[w.t_end_ns] = self._track.vertical_speed_mps(w.t_start_ns, w.t_end_ns)
            while len(self._window_vz) > _MAX_HELD_VERTICAL_SPEEDS:  # windows dropped, never predicted
                del self._window_vz[next(iter(self._window_vz))]
        return windows

    @property
    def units(self) -> UnitsCheck:
        """The stream's units verdicts (:mod:`deep_speed_ins.imu.units_check`)."""
        return self._stream.units

    def predict(self, windows: Sequence[ImuWindow]) -> list[SpeedMeasurement]:
        """Speeds of ``windows`` (batches of at most ``max_batch``), in their order; a window whose
        gravity is far off is refused (``windows_refused_gravity``), a model output that is not finite
        dropped (``speeds_non_finite``). Model errors propagate."""
        out: list[SpeedMeasurement] = []
        g = self._gravity_mps2
        for start in range(0, len(windows), self._max_batch):
            part = list(windows[start : start + self._max_batch])
            batch = np.stack([w.data for w in part])
            mean_norm = np.linalg.norm(batch[:, :, 3:6].astype(np.float64), axis=2).mean(axis=1)
            sane = np.abs(mean_norm - g) <= WINDOW_GRAVITY_FRACTION * g
            if not bool(sane.all()):
                self._counts["windows_refused_gravity"] += int(np.count_nonzero(~sane))
                part = [w for w, keep in zip(part, sane.tolist(), strict=True) if keep]
                if not part:
                    continue
                batch = batch[sane]
            prediction = self._predictor.predict(batch)
            self._counts["predict_calls"] += 1
            for made in speed_measurements_from_prediction(
                [w.t_end_ns for w in part], self._window_ns, prediction
            ):
                m = made
                if m.invalid_reason() == "non_finite":
                    self._counts["speeds_non_finite"] += 1
                    continue
                if m.velocity is not None:
                    if m.velocity.invalid_reason() is None:
                        self._counts["velocities_out"] += 1
                    else:  # the speed stays usable; a velocity that is not finite or not PD does not
                        self._counts["velocities_invalid"] += 1
                        m = dataclasses.replace(m, velocity=None)
                if self._barometer is not None:
                    if m.t_end_ns in self._window_vz:
                        vz = self._window_vz.pop(m.t_end_ns)
                    else:  # windows given to predict directly (the evaluation): read the track now
                        vz = self._track.vertical_speed_mps(m.t_start_ns, m.t_end_ns)
                    corrected = self._barometer.apply(m, vz)
                    if corrected is not m:
                        self._counts["speeds_barometer_corrected"] += 1
                        m = corrected
                out.append(m)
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
