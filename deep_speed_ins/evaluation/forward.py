"""The evaluation's forward filter: a recording's grid samples through the
:class:`~deep_speed_ins.pipeline.odometry.OdometryPipeline` of replay and ``ekf_node``, with its speeds
and position fixes given on time.

Timing (the filter's ordering rule, :mod:`deep_speed_ins.ekf.filter`): an input for time ``t`` (a speed:
its window end ``t_end``) is pushed right after the first grid sample at or after ``t`` has been
processed; the inputs due at one sample are pushed in the order of :func:`input_order` (time, then
fixes before speeds, then the order given). The pipeline then applies each at once (it is not ahead of
the filter), as ``ekf_node`` applies a speed that arrives after its window end; inputs later than the
last sample are not pushed. :func:`run_on_time` is that loop; the dead reckoning reads the position
after every speed (:func:`deep_speed_ins.evaluation.experiments.dead_reckoning`), and
:func:`forward_pass` keeps the filter's record for the smoothers of the fix-point experiment
(:func:`deep_speed_ins.evaluation.fix_point.reconstruct_path`).

The pipeline's own rules apply: a second speed for a window end already given is refused
(``speeds_rejected_duplicate``: one window, one measurement; the evaluation gives one per window), and a
non-finite filter state resets the filter (:func:`forward_pass` then raises).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from typing import Final, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from deep_speed_ins.ekf.config import EkfConfig, SpeedMode
from deep_speed_ins.ekf.records import ForwardPass, MeasurementResult, SpeedMeasurement
from deep_speed_ins.errors import DataError
from deep_speed_ins.imu.config import ImuStreamConfig
from deep_speed_ins.imu.stream import ImuSamples
from deep_speed_ins.pipeline.odometry import OdometryPipeline

__all__ = [
    "FIX",
    "ROWS_RATE_HZ",
    "SPEED",
    "TimedInput",
    "forward_pass",
    "input_order",
    "run_on_time",
    "stream_config_for",
]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

FIX: Final = 0
""":attr:`TimedInput.kind` of a position fix (sorts before a speed of the same time)."""
SPEED: Final = 1
""":attr:`TimedInput.kind` of a speed."""

ROWS_RATE_HZ: Final = 1.0
"""Odometry rows the evaluation's pipelines make (unused: the state is read from the filter), kept few."""


class TimedInput(NamedTuple):
    """An input due at ``t_ns`` (a speed: its ``t_end_ns``): ``kind`` :data:`FIX` or :data:`SPEED`,
    ``item``: its index in the caller's fixes or speeds."""

    t_ns: int
    kind: int
    item: int


def input_order(speeds: Sequence[SpeedMeasurement], fix_t_ns: ArrayLike = ()) -> list[TimedInput]:
    """Speeds and fixes (times (m,)) in the order they are given to the filter: by time (a speed's is
    its ``t_end_ns``), fixes before speeds at the same time, then in the order given."""
    events = [TimedInput(m.t_end_ns, SPEED, i) for i, m in enumerate(speeds)]
    events += [
        TimedInput(int(t), FIX, i) for i, t in enumerate(np.asarray(fix_t_ns, dtype=np.int64).tolist())
    ]
    events.sort()
    return events


def run_on_time(  # noqa: PLR0917 - the pipeline, its samples, then the inputs
    pipe: OdometryPipeline,
    samples: ImuSamples,
    start: int,
    speeds: Sequence[SpeedMeasurement],
    fix_t_ns: ArrayLike = (),
    fix_position_m: ArrayLike | None = None,
    fix_covariance_m2: ArrayLike | None = None,
) -> Iterator[tuple[TimedInput, MeasurementResult]]:
    """Process ``samples[start:]`` (grid samples, strictly increasing) through ``pipe``, pushing every
    speed and fix right after the first sample at or after its time (module docstring); yields each
    input with its result right after pushing it (read the filter's state there), and processes the
    samples after the last input when exhausted. Fixes: times (m,), positions (m, 3), one covariance
    (3, 3) for all.

    ``start`` is 1 after :meth:`OdometryPipeline.initialize` at ``samples.t_ns[0]`` (inputs at or before
    it are pushed right away), else 0.
    """
    t = samples.t_ns
    n = t.shape[0]
    events = input_order(speeds, fix_t_ns)
    ev_t = np.array([e.t_ns for e in events], dtype=np.int64)
    # the sample after which each input is pushed (n: after the last sample, never)
    after = np.maximum(np.searchsorted(t, ev_t, side="left"), start - 1).tolist()
    fp = None if fix_position_m is None else np.asarray(fix_position_m, dtype=np.float64).reshape(-1, 3)
    i = start
    for event, k in zip(events, after, strict=True):
        if k >= n:
            break
        if k + 1 > i:
            pipe.process_grid(
                ImuSamples(t[i : k + 1], samples.gyro_rad_s[i : k + 1], samples.accel_mps2[i : k + 1])
            )
            i = k + 1
        if event.kind == SPEED:
            result = pipe.push_speed(speeds[event.item])
        else:
            if fp is None or fix_covariance_m2 is None:
                raise DataError("run_on_time: fixes need their positions and covariance")
            result = pipe.push_fix(event.t_ns, fp[event.item], fix_covariance_m2)
        yield event, result
    if i < n:
        pipe.process_grid(ImuSamples(t[i:], samples.gyro_rad_s[i:], samples.accel_mps2[i:]))


def stream_config_for(cfg: EkfConfig) -> ImuStreamConfig:
    """The grid of the filter ``cfg``: its ``rate_hz``, ``window_s`` and ``clone_interval_s`` as the
    stream's ``rate_hz``, ``window_s`` and ``hop_s`` (the inverse of
    :func:`~deep_speed_ins.pipeline.config.ekf_config_for_stream`)."""
    return ImuStreamConfig(rate_hz=cfg.rate_hz, window_s=cfg.window_s, hop_s=cfg.clone_interval_s)


def forward_pass(  # noqa: PLR0917 - the arguments of reconstruct_path
    t: IntArray,
    g: FloatArray,
    a: FloatArray,
    speeds: Sequence[SpeedMeasurement],
    ft: IntArray,
    fp: FloatArray,
    cfg: EkfConfig,
    fix_cov: FloatArray,
    initial: tuple[FloatArray, FloatArray, FloatArray, ArrayLike | None] | None,
) -> ForwardPass:
    """The filter ``cfg`` over grid samples ``t`` (n,), gyro ``g`` and accel ``a`` (n, 3) through an
    :class:`OdometryPipeline` that keeps its record, speeds and fixes (``ft`` (m,), ``fp`` (m, 3), each
    with covariance ``fix_cov`` (3, 3)) given on time (:func:`run_on_time`); started from ``initial``
    (position, velocity, ``q_nb``, covariance or None) at ``t[0]``, or from the first still interval.

    Raises:
        DataError: when the pipeline reset the filter on the way (a non-finite state; a stamp not later
            than the previous): the record would cover the last epoch only.
    """
    pipe = OdometryPipeline(
        stream_config_for(cfg), cfg, speed_timeout_s=None, publish_rate_hz=ROWS_RATE_HZ, record=True
    )
    start = 0
    if initial is not None:
        p0, v0, q0, cov0 = initial
        pipe.initialize(int(t[0]), p0, v0, q0, covariance=cov0)
        start = 1
    fixes: list[tuple[int, FloatArray, FloatArray]] = []
    for event, result in run_on_time(pipe, ImuSamples(t, g, a), start, speeds, ft, fp, fix_cov):
        if event.kind == FIX and result.accepted:
            fixes.append((len(pipe.ekf.record) - 1, fp[event.item].copy(), fix_cov))
    counters = pipe.counters
    if counters["non_finite_resets"] or counters["time_resets"]:
        raise DataError(
            "forward pass: the filter was reset on the way (a non-finite state or a stamp not increasing)"
        )
    record = pipe.ekf.record
    rows = np.searchsorted(t, record.t_ns)
    if not np.array_equal(t[np.minimum(rows, t.shape[0] - 1)], record.t_ns):
        raise AssertionError("forward pass: a record step at no input sample")
    imu = np.concatenate([g[rows], a[rows]], axis=1)
    used_speeds = list(speeds) if cfg.speed_mode in (SpeedMode.CNN, SpeedMode.VELOCITY) else []
    return ForwardPass(record, imu, record.still, fixes, used_speeds)
