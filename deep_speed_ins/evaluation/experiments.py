"""Evaluation harness (ROS-free): the seed paper's experiments on real recordings, as one JSON report.

For every sequence (ADVIO or Aalto folder, or a bag with a ground-truth pose topic):

* **speed**: the model's window speeds against the ground-truth labels (windows at hop ``hop_s``
  = 0.5 s, the node's hop, labelled and screened exactly like training by
  :func:`deep_speed_ins.data.datasets.windows_from_arrays`): RMSE, the baselines (constant 0.75 m/s and the
  training mean), RMSE per motion mode (``labels.csv``), and the share of errors within 1 and 2 sigma.
* **path** (the fix-point experiment of Cortés et al., MLSP 2018): the IMU through
  :class:`~deep_speed_ins.imu.stream.ImuStream` onto the 100 Hz grid, the filter started from the
  ground truth at the first sample the ground truth covers, position fixes sampled from the ground
  truth every ``fix_interval_s`` (17 s), speeds ``none`` / ``constant`` / ``cnn`` (CNN speeds from every
  window, delivered at their ``t_end``; ``oracle``: the ground-truth window speeds), the filter's
  forward pass through the :class:`~deep_speed_ins.pipeline.odometry.OdometryPipeline` of replay and
  ``ekf_node`` (:func:`deep_speed_ins.evaluation.forward.forward_pass`), then the batch smoother of the
  filter's measurement model (:func:`deep_speed_ins.evaluation.fix_point.reconstruct_path`).
  ``path_rmse_m``: RMSE of the 3-D position error of the smoothed track over every grid sample with
  valid ground truth. ZUPTs stay on in all three modes (they are part of the filter);
  ``ins_only`` is mode ``none`` with the ZUPTs off as well, the paper's pure-INS baseline, and
  ``cnn_no_gate`` mode ``cnn`` with the filter's chi-square gate off (an ablation); the dead reckoning
  is also run without the gate (``dead_reckoning_no_gate``). ``oracle`` is the filter's mode ``cnn``
  fed the ground-truth window speeds instead of the CNN's (:func:`oracle_speeds`: exactly the
  labels ``|dp|/W``, ``|dp_xy|/W``, ``|dp_z|/W`` at every window end the stream emitted, each with
  sigma ``oracle_sigma_mps``, none for windows with invalid ground truth at either end): the bound
  any speed model can give this filter. It needs no model.
* **dead reckoning**: the forward filter alone (mode ``cnn``, no fixes), run by the
  :class:`~deep_speed_ins.pipeline.odometry.OdometryPipeline` of replay and ``ekf_node`` (its fallback
  pseudo-speed off; each speed given once the filter has reached its window end, by the same loop as
  the path experiment's forward pass, :func:`deep_speed_ins.evaluation.forward.run_on_time`), from the
  same initial state: the final position error, the same as a percentage of the ground-truth distance
  travelled, and the ATE (RMSE of the 3-D position error; translation aligned at the start by
  construction, yaw aligned only at the start, see below; no best-fit rotation over the whole track,
  which would hide drift).
  ``dead_reckoning_oracle``: the same with the oracle speeds (its own start-yaw alignment).
  ``oracle_velocity`` (path and ``dead_reckoning_oracle_velocity``; recordings with velocity labels
  only): the filter's mode ``velocity`` fed the ground-truth window velocities in the device frame at
  the window end (:func:`oracle_velocities`, the velocity model's training labels, sigma
  ``oracle_sigma_mps`` per axis): the bound any velocity model can give this filter.

Initial state. The ground-truth orientations of ADVIO/Aalto are not in the IMU frame (see
:mod:`deep_speed_ins.data.datasets`), so they are never used: roll and pitch come from the mean
accelerometer over the first ``init_still_s``, the position from the ground truth, the velocity zero
when the recording starts standing, else the ground truth's central difference over 0.5 s. "Starts
standing" (``init_still``): the ground truth moves less than ``still_speed_mps`` * ``init_still_s``
over the first ``init_still_s`` (hand-held standing is too busy for an IMU test, and the motion labels
of several ADVIO sequences start with ``walking`` while the person still stands);
``imu_quiet_at_start`` reports the filter's IMU still test on the same second. The start is the first
grid instant with valid ground truth (so the ARKit start-up jump of the Aalto recordings is skipped).
The yaw is found by aligning the first ``align_distance_m`` metres of travel: a dead-reckoning pass with yaw 0
(and zero horizontal velocity) is rotated about the vertical onto the ground truth
(:func:`deep_speed_ins.metrics.start_yaw_alignment_rad`); every run then starts with that yaw (and
the
full ground-truth velocity). The dead-reckoning numbers therefore use the ground truth of the first
``align_distance_m`` metres for the heading, and nothing after it. The filter is the node's
(:class:`~deep_speed_ins.ekf.filter.EkfConfig` defaults, chi-square gating included) with the window and hop
of the model and the initial yaw sigma: ``dead_reckoning_yaw_sigma_rad`` (0.1 rad) in dead reckoning,
``initial_yaw_sigma_rad`` (1 rad) in the path experiments. The alignment is a poor body yaw: a scalar
speed does not say in which direction of the body the phone moves, so the dead-reckoning track's first
metres can run at a large angle to the body's heading, and the alignment rotates the body by that
angle too. Measured over the 22 shared recordings (oracle speeds), the yaw the fix-point smoother
settles on (under a 1 rad prior) differs from the alignment's by 49 deg by median and 63 deg RMS;
with a 0.1 rad prior the smoother was held near a wrong heading (swing-01: oracle path 4.41 m at 0.1
rad against 0.56 m at 1 rad, from either start yaw).

Loading and ground truth: :mod:`deep_speed_ins.evaluation.recordings`; the report and its pooled numbers:
:mod:`deep_speed_ins.evaluation.report`; the driver over many sequences and models:
:mod:`deep_speed_ins.evaluation.run`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from deep_speed_ins.data.datasets import barometer_window_speeds, window_speed_labels
from deep_speed_ins.ekf.config import EkfConfig, SpeedMode
from deep_speed_ins.ekf.records import SpeedMeasurement, VelocityMeasurement
from deep_speed_ins.errors import ConfigError, DataError
from deep_speed_ins.evaluation.config import (
    EXTRA_PATH_MODES,
    ORACLE_VELOCITY_PATH_MODE,
    PATH_MODES,
    VELOCITY_PATH_MODE,
    EvalConfig,
)
from deep_speed_ins.evaluation.forward import ROWS_RATE_HZ, run_on_time
from deep_speed_ins.evaluation.recordings import (
    InitialState,
    Recording,
    initial_state,
    truth_at,
    truth_valid_mask,
)
from deep_speed_ins.imu.config import ImuStreamConfig
from deep_speed_ins.imu.stream import ImuSamples, ImuWindow
from deep_speed_ins.metrics import (
    absolute_trajectory_error_m,
    coverage,
    path_length_m,
    rmse,
    start_yaw_alignment_rad,
)
from deep_speed_ins.pipeline.config import ekf_config_for_stream
from deep_speed_ins.pipeline.odometry import OdometryPipeline
from deep_speed_ins.pipeline.speed import SpeedPipeline
from deep_speed_ins.speed.barometer_correction import BarometerCorrection
from deep_speed_ins.units import CONSTANT_PSEUDO_SPEED_MPS, NS_PER_S

__all__ = [
    "DeadReckoningResult",
    "PathResult",
    "dead_reckoning",
    "evaluate_recording",
    "oracle_measurements",
    "oracle_speeds",
    "oracle_velocities",
    "path_experiment",
    "speed_metrics",
]

_FILTER_MODE = {
    "ins_only": "none",
    "cnn_no_gate": "cnn",
    "oracle": "cnn",
    ORACLE_VELOCITY_PATH_MODE: "velocity",
}
"""The filter's :class:`~deep_speed_ins.ekf.filter.SpeedMode` of each path mode not named like one."""

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]
I64 = NDArray[np.int64]
Log = Callable[[str], None]


# ------------------------------------------------------------------------------------------ speeds


def speed_metrics(
    predicted_mps: F64,
    variance_mps2: F64,
    target_mps: F64,
    modes: NDArray[np.str_],
    mean_baseline_mps: float,
) -> dict[str, Any]:
    """Speed block of the report for ``(B,)`` predictions, variances, labels and mode names."""
    b = int(target_mps.size)
    if b == 0:
        nan = math.nan
        return {
            "rmse_mps": nan,
            "rmse_const_mps": nan,
            "rmse_mean_mps": nan,
            "mean_baseline_mps": mean_baseline_mps,
            "coverage_1sigma": nan,
            "coverage_2sigma": nan,
            "n_windows": 0,
            "by_mode": {},
            "by_mode_n_windows": {},
            "by_mode_const_mps": {},
        }
    const = np.full(b, CONSTANT_PSEUDO_SPEED_MPS)
    out: dict[str, Any] = {
        "rmse_mps": rmse(predicted_mps, target_mps),
        "rmse_const_mps": rmse(const, target_mps),
        "rmse_mean_mps": rmse(np.full(b, mean_baseline_mps), target_mps),
        "mean_baseline_mps": float(mean_baseline_mps),
        "coverage_1sigma": coverage(predicted_mps, target_mps, variance_mps2, 1.0),
        "coverage_2sigma": coverage(predicted_mps, target_mps, variance_mps2, 2.0),
        "n_windows": b,
        "by_mode": {},
        "by_mode_n_windows": {},
        "by_mode_const_mps": {},
    }
    for mode in sorted(set(modes.tolist())):
        sel = modes == mode
        out["by_mode"][mode] = rmse(predicted_mps[sel], target_mps[sel])
        out["by_mode_n_windows"][mode] = int(sel.sum())
        out["by_mode_const_mps"][mode] = rmse(const[sel], target_mps[sel])
    return out


def _cnn_measurements(
    rec: Recording, model: Any, config: EvalConfig, barometer: BarometerCorrection | None = None
) -> tuple[list[SpeedMeasurement], dict[str, int]]:
    """Speed measurements of every window the stream emitted, from the speed chain ``speed_node`` and
    ``replay`` run (:meth:`~deep_speed_ins.pipeline.speed.SpeedPipeline.predict`: the same model call,
    the same refusal of windows whose gravity is far off, the same drop of non-finite outputs), all
    windows in one batch; with ``barometer`` and the recording's pressure, the windows it shows climbing
    corrected as ``speed_node`` corrects them (each window's vertical speed from the readings held when
    it ends). Returns the speeds and ``{"windows_with_barometer", "speeds_barometer_corrected"}``."""
    counts = {"windows_with_barometer": 0, "speeds_barometer_corrected": 0}
    n = rec.window_data.shape[0]
    if n == 0:
        return [], counts
    stream = ImuStreamConfig(rate_hz=float(model.rate_hz), window_s=float(model.window_s), hop_s=config.hop_s)
    pipeline = SpeedPipeline(stream, model, max_batch=n)
    window_ns = stream.window_ns
    windows = [
        ImuWindow(int(t) - window_ns, int(t), rec.window_data[i])
        for i, t in enumerate(rec.window_end_ns.tolist())
    ]
    speeds = pipeline.predict(windows)
    if barometer is None or rec.pressure is None:
        return speeds, counts
    return barometer_corrected(speeds, rec.pressure, barometer, window_ns)


def barometer_corrected(
    speeds: Sequence[SpeedMeasurement],
    pressure: tuple[NDArray[np.int64], NDArray[np.float64]],
    barometer: BarometerCorrection,
    window_ns: int,
) -> tuple[list[SpeedMeasurement], dict[str, int]]:
    """``speeds`` corrected with a whole recording's ``pressure`` ``(t_ns (j,), Pa (j,))`` as
    ``speed_node`` corrects them (each window's vertical speed from the readings held when it ends);
    returns them and ``{"windows_with_barometer", "speeds_barometer_corrected"}``."""
    counts = {"windows_with_barometer": 0, "speeds_barometer_corrected": 0}
    if not speeds:
        return [], counts
    ends = np.array([m.t_end_ns for m in speeds], dtype=np.int64)
    vz = barometer_window_speeds(pressure[0], pressure[1], ends, window_ns, lag_s=barometer.lag_s)
    out = []
    for m, v in zip(speeds, vz.tolist(), strict=True):
        covered = math.isfinite(v)
        counts["windows_with_barometer"] += int(covered)
        corrected = barometer.apply(m, v if covered else None)
        counts["speeds_barometer_corrected"] += int(corrected is not m)
        out.append(corrected)
    return out, counts


def scale_speed_variances(speeds: Sequence[SpeedMeasurement], scale: float) -> list[SpeedMeasurement]:
    """``speeds`` with their variances (total, horizontal, vertical) and the covariance of the window
    velocity they carry multiplied by ``scale`` (:attr:`EvalConfig.cnn_variance_scale`); the same
    objects when ``scale`` is 1."""
    if scale == 1.0:
        return list(speeds)

    def times(value: float | None) -> float | None:
        return None if value is None else value * scale

    def velocity(v: VelocityMeasurement | None) -> VelocityMeasurement | None:
        return None if v is None else replace(v, covariance_mps2=v.covariance_mps2 * scale)

    return [
        replace(
            m,
            variance_mps2=m.variance_mps2 * scale,
            horizontal_variance_mps2=times(m.horizontal_variance_mps2),
            vertical_variance_mps2=times(m.vertical_variance_mps2),
            velocity=velocity(m.velocity),
        )
        for m in speeds
    ]


def oracle_measurements(
    t_end_ns: I64,
    window_ns: int,
    speed_mps: F64,
    horizontal_mps: F64,
    vertical_mps: F64,
    *,
    sigma_mps: float,
) -> list[SpeedMeasurement]:
    """:class:`SpeedMeasurement` s of exact window speeds: window ends ``(B,)``, speed, horizontal and
    vertical ``(B,)``, each part with variance ``sigma_mps**2`` (what a CNN speed carries, so the
    filter treats them alike)."""
    var = float(sigma_mps) ** 2
    return [
        SpeedMeasurement(
            t_start_ns=int(t) - window_ns,
            t_end_ns=int(t),
            speed_mps=float(s),
            variance_mps2=var,
            horizontal_mps=float(h),
            horizontal_variance_mps2=var,
            vertical_mps=float(v),
            vertical_variance_mps2=var,
        )
        for t, s, h, v in zip(
            t_end_ns.tolist(), speed_mps.tolist(), horizontal_mps.tolist(), vertical_mps.tolist(), strict=True
        )
    ]


def oracle_speeds(rec: Recording, config: EvalConfig, window_s: float) -> list[SpeedMeasurement]:
    """The ground-truth speed of every window the stream emitted (``rec.window_end_ns``, ``t_start =
    t_end - window_s``): exactly the training label (:func:`deep_speed_ins.data.datasets.window_speed_labels`:
    total, horizontal and vertical), sigma ``config.oracle_sigma_mps``. Windows whose ground truth is
    invalid at either end (:func:`truth_valid_mask`: uncovered, a gap, or within ``jump_margin_s`` of
    a tracking-loss step) get none; a list in window order, possibly empty.

    Raises:
        DataError: when the recording has no ground truth (fewer than 2 samples).
    """
    if rec.truth_t_ns.size < 2:
        raise DataError(f"{rec.name}: no ground truth, so no oracle speeds (mode oracle needs one)")
    window_ns = round(window_s * NS_PER_S)
    ends = rec.window_end_ns
    ok = truth_valid_mask(rec, ends, config) & truth_valid_mask(rec, ends - window_ns, config)
    speed, horizontal, vertical = window_speed_labels(
        ends[ok], window_s, rec.truth_t_ns, rec.truth_position_m, up_axis=2
    )
    return oracle_measurements(
        ends[ok], window_ns, speed, horizontal, vertical, sigma_mps=config.oracle_sigma_mps
    )


def oracle_velocities(rec: Recording, config: EvalConfig, window_s: float) -> list[SpeedMeasurement]:
    """The ground-truth window velocities of the labelled windows (``rec.labelled``): exactly the
    velocity model's training labels (the mean velocity over the window in the device frame at its end,
    :mod:`deep_speed_ins.data.velocity_labels`), each with covariance ``config.oracle_sigma_mps**2 I``,
    carried by a :class:`SpeedMeasurement` with the window's speed labels (the same sigma). Windows
    without a velocity label or whose ground truth is invalid at either end (:func:`truth_valid_mask`)
    get none; empty when the recording has no velocity labels (bags, ``--ground-truth pose``)."""
    lab = rec.labelled
    if lab.velocity_mps is None or len(lab) == 0:
        return []
    window_ns = round(window_s * NS_PER_S)
    ends = lab.t_end_ns
    ok = (
        np.isfinite(lab.velocity_mps).all(axis=1)
        & truth_valid_mask(rec, ends, config)
        & truth_valid_mask(rec, ends - window_ns, config)
    )
    cov = np.eye(3) * float(config.oracle_sigma_mps) ** 2
    speeds = oracle_measurements(
        ends[ok],
        window_ns,
        lab.speed_mps[ok].astype(np.float64),
        lab.horizontal_mps[ok].astype(np.float64),
        lab.vertical_mps[ok].astype(np.float64),
        sigma_mps=config.oracle_sigma_mps,
    )
    return [
        replace(m, velocity=VelocityMeasurement(m.t_start_ns, m.t_end_ns, v, cov))
        for m, v in zip(speeds, lab.velocity_mps[ok].astype(np.float64), strict=True)
    ]


# ---------------------------------------------------------------------------------------- filters


@dataclass(frozen=True, eq=False)
class PathResult:
    """One fix-point run: smoothed positions ``(n, 3)`` at grid instants ``t_ns`` ``(n,)``, the 3-D
    errors ``(n,)`` (NaN where the ground truth is invalid), fixes ``(m,)``/``(m, 3)``, and the RMSE."""

    mode: str
    t_ns: I64
    position_m: F64
    error_m: F64
    fix_t_ns: I64
    fix_position_m: F64
    rmse_m: float
    failure: str | None = None
    """Why the run gave no path (the filter or the smoother diverged numerically), else None."""


@dataclass(frozen=True, eq=False)
class DeadReckoningResult:
    """Forward filter without fixes: positions ``(n, 3)`` at ``t_ns`` ``(n,)`` (every speed instant and
    the end), ground truth there, the yaw found at the start, the metrics, and how many CNN speeds
    the filter received, applied and rejected at its chi-square gate."""

    t_ns: I64
    position_m: F64
    truth_m: F64
    yaw_rad: float
    final_error_m: float
    final_error_pct: float
    ate_m: float
    distance_m: float
    speeds_in: int = 0
    speeds_applied: int = 0
    speeds_rejected_gate: int = 0
    non_finite_resets: int = 0
    """Times the pipeline restarted a filter whose state went non-finite (positions are NaN until it
    is running again: the metrics are then NaN)."""

    def summary(self) -> dict[str, Any]:
        """The report block: the final error (m, % of distance), the ATE and the speed counters."""
        return {
            "final_error_m": self.final_error_m,
            "final_error_pct": self.final_error_pct,
            "ate_m": self.ate_m,
            "speeds_in": self.speeds_in,
            "speeds_applied": self.speeds_applied,
            "speeds_rejected_gate": self.speeds_rejected_gate,
        }


def _stream_config(config: EvalConfig, window_s: float) -> ImuStreamConfig:
    """The grid the filter runs on: the recording's (``config.windowing()``) with the model's window."""
    return replace(config.windowing(), window_s=window_s).stream_config()


def _ekf_config(mode: str, config: EvalConfig, window_s: float, *, yaw_sigma_rad: float) -> EkfConfig:
    """The node's filter for path mode ``mode`` with initial yaw sigma ``yaw_sigma_rad``, with the rate,
    window and clone interval of the grid (:func:`~deep_speed_ins.pipeline.config.ekf_config_for_stream`,
    as the nodes and replay derive it)."""
    base = EkfConfig(
        zupt_enabled=mode != "ins_only",
        gating_probability=1.0 if mode == "cnn_no_gate" else EkfConfig.gating_probability,
        constant_speed_mps=config.constant_speed_mps,
        initial_yaw_sigma_rad=yaw_sigma_rad,
    )
    return ekf_config_for_stream(
        _stream_config(config, window_s), base, speed_mode=_FILTER_MODE.get(mode, mode)
    )


def _forward(
    rec: Recording,
    init: InitialState,
    speeds: Sequence[SpeedMeasurement],
    velocity_mps: F64,
    *,
    stream: ImuStreamConfig,
    cfg: EkfConfig,
) -> tuple[I64, F64, dict[str, int]]:
    """Forward filter from ``init`` through an :class:`~deep_speed_ins.pipeline.odometry.OdometryPipeline`
    (the replay's and ``ekf_node``'s, without the fallback pseudo-speed: these speeds are all there are):
    positions ``(k, 3)`` right after every speed (given right after the first sample at or after its
    window end, :func:`~deep_speed_ins.evaluation.forward.run_on_time`) and at the end, and the
    filter's counters."""
    t = rec.imu_t_ns[init.start : init.stop]
    samples = ImuSamples(t, rec.gyro_rad_s[init.start : init.stop], rec.accel_mps2[init.start : init.stop])
    pipe = OdometryPipeline(stream, cfg, speed_timeout_s=None, publish_rate_hz=ROWS_RATE_HZ)
    pipe.initialize(int(t[0]), np.array(init.position_m), velocity_mps, init.orientation_wxyz())
    use = [m for m in speeds if t[0] < m.t_end_ns <= t[-1]]
    out_t = np.empty(len(use) + 2, dtype=np.int64)
    out_p = np.empty((len(use) + 2, 3))
    out_t[0], out_p[0] = t[0], np.array(init.position_m)
    k = 1

    def position() -> F64:
        # A filter restarted after a non-finite state (the pipeline's reset) has no estimate.
        return pipe.ekf.estimate().position_m if pipe.ekf.initialized else np.full(3, np.nan)

    for _ in run_on_time(pipe, samples, 1, use):
        out_t[k], out_p[k] = pipe.ekf.t_ns, position()
        k += 1
    out_t[k], out_p[k] = pipe.ekf.t_ns, position()
    counters = {key.removeprefix("ekf_"): v for key, v in pipe.counters.items() if key.startswith("ekf_")}
    counters["non_finite_resets"] = int(pipe.counters["non_finite_resets"])
    return out_t[: k + 1], out_p[: k + 1], counters


def dead_reckoning(
    rec: Recording,
    init: InitialState,
    speeds: Sequence[SpeedMeasurement],
    config: EvalConfig,
    window_s: float,
    *,
    gate: bool = True,
    velocity: bool = False,
) -> tuple[DeadReckoningResult, InitialState]:
    """Dead reckoning (mode ``cnn``, no fixes) and the initial yaw found on the way.

    Pass 1 starts with yaw 0 and only the vertical ground-truth velocity; its track's first
    ``align_distance_m`` metres are rotated onto the ground truth to give the yaw. Pass 2 starts with
    that yaw and the full ground-truth velocity: its metrics are returned, with ``init`` updated.
    ``gate=False``: the filter's chi-square gate off (the ablation ``dead_reckoning_no_gate``);
    ``velocity=True``: speed mode ``velocity``, the window velocities the speeds carry
    (``dead_reckoning_velocity``).
    """
    mode = VELOCITY_PATH_MODE if velocity else ("cnn" if gate else "cnn_no_gate")
    cfg = _ekf_config(mode, config, window_s, yaw_sigma_rad=config.dead_reckoning_yaw_sigma_rad)
    stream = _stream_config(config, window_s)
    v = np.array(init.velocity_mps)
    t1, p1, _ = _forward(rec, init, speeds, np.array([0.0, 0.0, v[2]]), stream=stream, cfg=cfg)
    truth1 = truth_at(rec, t1)
    valid1 = truth_valid_mask(rec, t1, config) & np.isfinite(p1).all(axis=1)
    yaw = (
        start_yaw_alignment_rad(p1[valid1], truth1[valid1], config.align_distance_m) if valid1.any() else 0.0
    )
    init2 = replace(init, yaw_rad=yaw)
    t2, p2, counters = _forward(rec, init2, speeds, v, stream=stream, cfg=cfg)
    truth2 = truth_at(rec, t2)
    valid = truth_valid_mask(rec, t2, config)
    valid[0] = True
    last = int(np.flatnonzero(valid)[-1])
    dense_t = rec.imu_t_ns[init.start : init.stop]
    dense_ok = truth_valid_mask(rec, dense_t, config)
    distance = path_length_m(truth_at(rec, dense_t[dense_ok]))
    final = float(np.linalg.norm(p2[last] - truth2[last]))
    ate = absolute_trajectory_error_m(p2[valid], truth2[valid])
    result = DeadReckoningResult(
        t_ns=t2,
        position_m=p2,
        truth_m=truth2,
        yaw_rad=yaw,
        final_error_m=final,
        final_error_pct=100.0 * final / distance if distance > 0 else math.nan,
        ate_m=ate,
        distance_m=distance,
        speeds_in=int(counters.get("velocity_in" if velocity else "speed_in", 0)),
        speeds_applied=int(counters.get("velocity_applied" if velocity else "speed_applied", 0)),
        speeds_rejected_gate=int(
            counters.get("velocity_rejected_gate" if velocity else "speed_rejected_gate", 0)
        ),
        non_finite_resets=int(counters.get("non_finite_resets", 0)),
    )
    return result, init2


def path_experiment(
    rec: Recording,
    init: InitialState,
    mode: str,
    speeds: Sequence[SpeedMeasurement],
    *,
    config: EvalConfig,
    window_s: float,
) -> PathResult:
    """The fix-point experiment for one speed ``mode`` (:data:`PATH_MODES`, :data:`EXTRA_PATH_MODES`);
    ``speeds`` are used by the modes the filter runs as ``cnn`` (``cnn``, ``cnn_no_gate``, ``oracle``) or
    ``velocity`` (``velocity``, ``oracle_velocity``)."""
    from deep_speed_ins.evaluation.fix_point import reconstruct_path  # noqa: PLC0415

    known = (*PATH_MODES, *EXTRA_PATH_MODES, VELOCITY_PATH_MODE, ORACLE_VELOCITY_PATH_MODE)
    if mode not in known:
        raise ConfigError(f"mode must be one of {known}, got {mode!r}")
    t = rec.imu_t_ns[init.start : init.stop]
    step = max(1, round(config.fix_interval_s * 100.0))
    fix_idx = np.arange(0, t.shape[0], step)
    fix_ok = truth_valid_mask(rec, t[fix_idx], config)
    fix_t = t[fix_idx][fix_ok]
    fix_p = truth_at(rec, fix_t)
    cfg = _ekf_config(mode, config, window_s, yaw_sigma_rad=config.initial_yaw_sigma_rad)
    takes_speeds = _FILTER_MODE.get(mode, mode) in (SpeedMode.CNN.value, SpeedMode.VELOCITY.value)
    use = [m for m in speeds if t[0] < m.t_end_ns <= t[-1]] if takes_speeds else []
    try:
        traj = reconstruct_path(
            t,
            rec.gyro_rad_s[init.start : init.stop],
            rec.accel_mps2[init.start : init.stop],
            use,
            fix_t,
            fix_p,
            cfg,
            fix_sigma_m=config.fix_sigma_m,
            initial_position_m=np.array(init.position_m),
            initial_velocity_mps=np.array(init.velocity_mps),
            initial_orientation_wxyz=init.orientation_wxyz(),
        )
    except (DataError, ValueError, ArithmeticError, np.linalg.LinAlgError, RuntimeError) as failure:
        # A filter or smoother that diverged numerically (a non-finite state, a zero quaternion, a
        # singular system, gtsam's indeterminate system) gives no path for this mode; the run goes on
        # and the report says why. ConfigError (a ValueError) is the caller's mistake: raised.
        if isinstance(failure, ConfigError) and "never initialised" not in str(failure):
            raise
        reason = f"{type(failure).__name__}: {' '.join(str(failure).split())}"[:240]
        empty = np.zeros(0, dtype=np.int64)
        return PathResult(mode, empty, np.zeros((0, 3)), np.zeros(0), fix_t, fix_p, math.nan, reason)
    valid = truth_valid_mask(rec, traj.t_ns, config)
    err = np.full(traj.t_ns.shape[0], np.nan)
    err[valid] = np.linalg.norm(traj.position_m[valid] - truth_at(rec, traj.t_ns[valid]), axis=1)
    value = float(np.sqrt(np.mean(err[valid] ** 2))) if valid.any() else math.nan
    return PathResult(mode, traj.t_ns, traj.position_m, err, fix_t, fix_p, value)


# ---------------------------------------------------------------------------------------- sequence


def evaluate_recording(
    rec: Recording,
    model: Any,
    config: EvalConfig,
    *,
    mean_baseline_mps: float,
    path_speeds: dict[str, Sequence[SpeedMeasurement]] | None = None,
    plot: Callable[[Recording, dict[str, Any]], None] | None = None,
    log: Log | None = None,
    barometer: BarometerCorrection | None = None,
) -> tuple[dict[str, Any], dict[str, Any]]:
    """Every experiment on one recording with ``model`` (and ``barometer``, the correction its speeds
    get where the recording has pressure); returns its report entry and the arrays the
    pooled numbers and plots need (``speed_pred``, ``speed_true``, ``speed_var``, ``modes``,
    ``path_sq_err`` {mode: (sum of squared errors, count)}, ``path_err`` {mode: 2 Hz errors}).

    ``path_speeds`` overrides the speeds given to the filter per mode (e.g. true speeds, for tests;
    ``cnn`` also for the dead reckoning, ``oracle`` also for its dead reckoning); the oracle speeds
    (:func:`oracle_speeds`) need no model. ``plot`` is called with the recording and the per-sequence
    arrays before they are dropped.
    """
    window_s = float(model.window_s)
    t_start = time.perf_counter()
    speeds, barometer_counts = _cnn_measurements(rec, model, config, barometer)
    ws = rec.labelled
    k = np.searchsorted(rec.window_end_ns, ws.t_end_ns)
    if np.any(k >= rec.window_end_ns.size) or np.any(
        rec.window_end_ns[np.minimum(k, rec.window_end_ns.size - 1)] != ws.t_end_ns
    ):
        raise DataError(f"{rec.name}: labelled windows do not match the stream's windows")
    # Labelled windows the speed chain gave no speed (refused or non-finite) are left out of the metrics.
    by_end = {m.t_end_ns: m for m in speeds}
    have = np.array([t in by_end for t in ws.t_end_ns.tolist()], dtype=bool)
    p_lab = np.array([by_end[t].speed_mps for t in ws.t_end_ns[have].tolist()], dtype=np.float64)
    v_lab = np.array([by_end[t].variance_mps2 for t in ws.t_end_ns[have].tolist()], dtype=np.float64)
    y_lab = ws.speed_mps[have].astype(np.float64)
    modes_lab = ws.mode[have]
    speed = speed_metrics(p_lab, v_lab, y_lab, modes_lab, mean_baseline_mps)
    speed["windows_without_speed"] = int(np.count_nonzero(~have))
    init0 = initial_state(rec, config)
    speeds = scale_speed_variances(speeds, config.cnn_variance_scale)  # the filter's view of them
    given = {
        "oracle": oracle_speeds(rec, config, window_s),
        ORACLE_VELOCITY_PATH_MODE: oracle_velocities(rec, config, window_s),
        **(path_speeds or {}),
    }
    if log and not given["oracle"]:
        log(f"{rec.name}: no window has valid ground truth at both ends: mode oracle runs without speeds")
    dr_speeds = given.get("cnn", speeds)
    dr, init = dead_reckoning(rec, init0, dr_speeds, config, window_s)
    dr_ng, _ = dead_reckoning(rec, init0, dr_speeds, config, window_s, gate=False)
    dr_or, _ = dead_reckoning(rec, init0, given["oracle"], config, window_s)
    has_velocity = any(m.velocity is not None for m in dr_speeds)
    dr_vel = (
        dead_reckoning(rec, init0, dr_speeds, config, window_s, velocity=True)[0] if has_velocity else None
    )
    has_oracle_velocity = bool(given[ORACLE_VELOCITY_PATH_MODE])
    dr_orv = (
        dead_reckoning(rec, init0, given[ORACLE_VELOCITY_PATH_MODE], config, window_s, velocity=True)[0]
        if has_oracle_velocity
        else None
    )
    modes = (
        *PATH_MODES,
        *EXTRA_PATH_MODES,
        *((VELOCITY_PATH_MODE,) if has_velocity else ()),
        *((ORACLE_VELOCITY_PATH_MODE,) if has_oracle_velocity else ()),
    )
    paths: dict[str, PathResult] = {}
    for mode in modes:
        paths[mode] = path_experiment(
            rec, init, mode, given.get(mode, speeds), config=config, window_s=window_s
        )
        if log:
            failure = paths[mode].failure
            log(
                f"{rec.name}: path {mode} RMSE {paths[mode].rmse_m:.2f} m"
                if failure is None
                else f"{rec.name}: path {mode} failed (diverged): {failure}"
            )
    truth_all = truth_at(rec, rec.imu_t_ns[init.start : init.stop])
    ok_all = truth_valid_mask(rec, rec.imu_t_ns[init.start : init.stop], config)
    entry: dict[str, Any] = {
        "name": rec.name,
        "source": rec.source,
        "ground_truth": rec.ground_truth,
        "duration_s": rec.duration_s,
        "distance_m": dr.distance_m,
        "speed": speed,
        "barometer": {
            "correction": barometer is not None,
            "has_pressure": rec.pressure is not None,
            **barometer_counts,
        },
        "path_rmse_m": {m: paths[m].rmse_m for m in modes},
        "path_failures": {m: p.failure for m, p in paths.items() if p.failure is not None},
        "path": {
            "duration_s": float(rec.imu_t_ns[init.stop - 1] - rec.imu_t_ns[init.start]) / NS_PER_S,
            "n_samples": int(init.stop - init.start),
            "n_valid_truth": int(ok_all.sum()),
            "n_fixes": int(paths["cnn"].fix_t_ns.size),
            "fix_interval_s": config.fix_interval_s,
            "init_still": init.still,
            "imu_quiet_at_start": init.imu_quiet,
            "initial_yaw_rad": init.yaw_rad,
            "initial_roll_pitch_rad": [init.roll_rad, init.pitch_rad],
        },
        "dead_reckoning": {
            **dr.summary(),
            "distance_m": dr.distance_m,
            "non_finite_resets": dr.non_finite_resets,
        },
        "dead_reckoning_no_gate": {
            "final_error_m": dr_ng.final_error_m,
            "final_error_pct": dr_ng.final_error_pct,
            "ate_m": dr_ng.ate_m,
        },
        "dead_reckoning_oracle": dr_or.summary(),
        **({"dead_reckoning_velocity": dr_vel.summary()} if dr_vel is not None else {}),
        **({"dead_reckoning_oracle_velocity": dr_orv.summary()} if dr_orv is not None else {}),
        "n_speed_measurements": len(speeds),
        "n_oracle_speeds": len(given["oracle"]),
        "n_oracle_velocities": len(given[ORACLE_VELOCITY_PATH_MODE]),
        "wall_s": 0.0,
    }
    arrays: dict[str, Any] = {
        "speed_pred": p_lab,
        "speed_true": y_lab,
        "speed_var": v_lab,
        "modes": np.asarray(modes_lab),
        "path_sq_err": {},
        "path_err": {},
    }
    for mode, pr in paths.items():
        e = pr.error_m[np.isfinite(pr.error_m)]
        arrays["path_sq_err"][mode] = (float(np.sum(e**2)), int(e.size))
        arrays["path_err"][mode] = e[::50].copy()
    if plot is not None:
        plot(
            rec,
            {
                "paths": paths,
                "dead_reckoning": dr,
                "truth_m": truth_all[::10],
                "window_end_ns": ws.t_end_ns,
                "speed_pred": p_lab,
                "speed_true": y_lab,
                "speed_var": v_lab,
                "modes": modes_lab,
                "entry": entry,
            },
        )
    entry["wall_s"] = time.perf_counter() - t_start
    return entry, arrays
