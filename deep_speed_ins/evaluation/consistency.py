"""Filter consistency study on the simulator: NEES, divergence and final error against exact truth.

Every run simulates one scenario (:data:`deep_speed_ins.sim.simulator.SCENARIOS`) for ``duration_s``
with the simulator's phone-grade IMU (:class:`~deep_speed_ins.sim.simulator.ImuNoiseConfig` defaults:
stamp jitter and dropouts included), puts the IMU on the 100 Hz grid through the same
:class:`~deep_speed_ins.imu.stream.ImuStream` path as replay and evaluation
(:func:`deep_speed_ins.evaluation.recordings.recording_from_arrays`), and runs
:class:`~deep_speed_ins.ekf.filter.InsEkf`
as the product does: it initialises itself from the first still second (roll and pitch from the
accelerometer, gyro bias from the still mean, the yaw set to the truth's so that errors are
comparable), then every window speed is applied at its window end. Two speed sources:

* ``exact``: the simulator's window speeds (total, horizontal, vertical), each with standard deviation
  ``exact_sigma_mps`` (no noise is added: the oracle of ``evaluate``);
* ``cnn``: the shipped model (or ``model_path``) on the windows the stream emitted;
* ``exact_velocity``: the simulator's window velocity in the body frame at the window end, covariance
  ``exact_sigma_mps^2 I``, filter in speed mode ``velocity`` (the oracle of a learned direction of motion);
* ``cnn_velocity``: the shipped velocity model's window velocities (speed mode ``velocity``);
* ``constant`` / ``none``: no speeds given, the filter in speed mode ``constant`` (the pseudo-speed of
  Solin et al. 2018) or ``none`` (ZUPTs only): the baselines.

Per run, over every 10th grid sample after initialisation: the mean NEES of position, velocity and
attitude (3 degrees of freedom each; attitude error ``log(q_true q_est^-1)`` in the navigation frame,
as the filter defines it) and of the yaw alone, the final 3-D position error (also as % of the walker's
horizontal path), the RMS position error, the largest velocity error, whether the run diverged
(non-finite state, or a velocity error above ``diverged_velocity_error_mps`` at any sample: the track is
then lost), and how many speeds the gate rejected. Positions are compared relative to the start (the
filter starts at the origin). Pooled per speed source and scenario: medians and maxima of the final
error, the run-averaged mean NEES with the two-sided 95 % band of a consistent filter for that many runs
(``chi2(3R) / R``; samples within a run are correlated, so the band is a lower bound on the spread a
consistent filter shows), and the count of diverged runs.

``docs/FILTER.md`` is the write-up; ``deep_speed_ins.benchmarks.consistency_bench`` runs the default
study (``make bench``) and ``scripts/filter_study.py`` writes its tables.
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from deep_speed_ins.ekf.config import EkfConfig, SpeedMode
from deep_speed_ins.ekf.filter import InsEkf
from deep_speed_ins.ekf.gating import chi2_quantile
from deep_speed_ins.ekf.layout import ErrorState, Nominal
from deep_speed_ins.ekf.records import SpeedMeasurement, VelocityMeasurement
from deep_speed_ins.errors import ConfigError
from deep_speed_ins.geometry import quat_conj, quat_mul, quat_to_euler_rpy
from deep_speed_ins.sim.schedule import SCENARIOS
from deep_speed_ins.sim.simulator import SimConfig, SimRecording, simulate
from deep_speed_ins.units import NS_PER_S

__all__ = [
    "DEFAULT_SPEED_SOURCES",
    "SPEED_SOURCES",
    "RunResult",
    "StudyConfig",
    "exact_speeds",
    "exact_velocities",
    "render_markdown",
    "run_one",
    "run_study",
    "summarize",
]

SPEED_SOURCES: tuple[str, ...] = ("exact", "cnn", "constant", "none", "exact_velocity", "cnn_velocity")
DEFAULT_SPEED_SOURCES: tuple[str, ...] = ("exact", "cnn", "constant")
_NEES_EVERY = 10

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]


@dataclass(frozen=True)
class StudyConfig:
    """What the study runs: scenarios x seeds x speed sources, each for ``duration_s``.

    ``ekf``: the filter configuration (defaults: the node's); ``exact_sigma_mps``: the standard deviation
    given with the exact speeds; ``model_path``: the model of the ``cnn`` and ``cnn_velocity`` sources
    (None: the shipped ones); ``barometer``: the ``cnn`` speeds get the simulated phone barometer
    (:meth:`SimRecording.barometer`) through the model's barometer correction, as ``speed_node`` on a
    phone with one; ``workers``: processes (None: ``min(2, cpu_count)``).
    """

    scenarios: tuple[str, ...] = SCENARIOS
    seeds: tuple[int, ...] = tuple(range(10))
    speeds: tuple[str, ...] = DEFAULT_SPEED_SOURCES
    duration_s: float = 120.0
    exact_sigma_mps: float = 0.1
    diverged_velocity_error_mps: float = 1.5
    ekf: EkfConfig = field(default_factory=EkfConfig)
    model_path: str | None = None
    barometer: bool = True
    workers: int | None = None

    def __post_init__(self) -> None:
        for s in self.scenarios:
            if s not in SCENARIOS:
                raise ConfigError(f"StudyConfig: unknown scenario {s!r}")
        for s in self.speeds:
            if s not in SPEED_SOURCES:
                raise ConfigError(f"StudyConfig: speeds must be among {SPEED_SOURCES}, got {s!r}")
        if not self.seeds:
            raise ConfigError("StudyConfig: no seeds")
        if not (math.isfinite(self.duration_s) and self.duration_s >= 10.0):
            raise ConfigError(f"StudyConfig.duration_s must be >= 10, got {self.duration_s!r}")
        if not self.exact_sigma_mps > 0.0:
            raise ConfigError(f"StudyConfig.exact_sigma_mps must be > 0, got {self.exact_sigma_mps!r}")


@dataclass(frozen=True)
class RunResult:
    """One run (see the module docstring); NEES are time means, errors in m, percentages of distance."""

    scenario: str
    seed: int
    speeds: str
    nees_position: float
    nees_velocity: float
    nees_attitude: float
    nees_yaw: float
    final_error_m: float
    final_error_pct: float
    rms_error_m: float
    distance_m: float
    max_velocity_error_mps: float
    final_yaw_error_deg: float
    final_yaw_sigma_deg: float
    diverged: bool
    speeds_applied: int
    speeds_rejected_gate: int

    def as_dict(self) -> dict[str, Any]:
        """Plain JSON-able values."""
        return dataclasses.asdict(self)


def exact_speeds(
    rec: SimRecording, t_end_ns: Sequence[int] | I64, window_s: float, sigma_mps: float
) -> list[SpeedMeasurement]:
    """The simulator's window speeds (total, horizontal, vertical) at ``t_end_ns`` (k,), each with
    variance ``sigma_mps^2``: what a perfect speed model would publish."""
    ends = np.asarray(t_end_ns, dtype=np.int64)
    window_ns = round(window_s * NS_PER_S)
    total, horizontal, vertical = rec.window_speed_parts_mps(ends, window_s)
    var = sigma_mps * sigma_mps
    return [
        SpeedMeasurement(
            int(te) - window_ns,
            int(te),
            float(total[i]),
            var,
            horizontal_mps=float(horizontal[i]),
            horizontal_variance_mps2=var,
            vertical_mps=float(vertical[i]),
            vertical_variance_mps2=var,
        )
        for i, te in enumerate(ends.tolist())
    ]


def exact_velocities(
    rec: SimRecording, t_end_ns: Sequence[int] | I64, window_s: float, sigma_mps: float
) -> list[VelocityMeasurement]:
    """The simulator's window velocities in the body frame at ``t_end_ns`` (k,),
    ``R_nb(t_end)^T (p(t_end) - p(t_start)) / W``, each with covariance ``sigma_mps^2 I``: what a perfect
    direction-of-motion model would publish."""
    ends = np.asarray(t_end_ns, dtype=np.int64)
    window_ns = round(window_s * NS_PER_S)
    v = rec.window_velocity_body_mps(ends, window_s)
    cov = np.eye(3) * sigma_mps * sigma_mps
    return [
        VelocityMeasurement(int(te) - window_ns, int(te), v[i], cov) for i, te in enumerate(ends.tolist())
    ]


_MODELS: dict[str, Any] = {}


def _cnn_speeds(
    window_data: NDArray[np.float32],
    ends: I64,
    model_path: str | None,
    velocity: bool = False,
    pressure: tuple[I64, F64] | None = None,
) -> list[SpeedMeasurement]:
    """The model's speeds (``velocity``: the shipped velocity model's, each carrying its window velocity)
    on the windows the stream emitted; with ``pressure`` and a model that carries a barometer
    correction, corrected as ``speed_node`` corrects them."""
    from deep_speed_ins.evaluation.experiments import barometer_corrected  # noqa: PLC0415
    from deep_speed_ins.pipeline.speed import speed_measurements_from_prediction  # noqa: PLC0415
    from deep_speed_ins.speed.inference import SpeedEstimator  # noqa: PLC0415 (the model only for this source)
    from deep_speed_ins.speed.model_file import (  # noqa: PLC0415
        default_model_path,
        default_velocity_model_path,
    )

    key = f"{'velocity' if velocity else 'speed'}:{model_path or ''}"
    if key not in _MODELS:  # one model per worker process and file, loaded on first use
        default = default_velocity_model_path() if velocity else default_model_path()
        _MODELS[key] = SpeedEstimator.load(model_path or default)
    model = _MODELS[key]
    if window_data.shape[0] == 0:
        return []
    pred = model.predict(window_data)
    window_ns = round(model.window_s * NS_PER_S)
    speeds = speed_measurements_from_prediction(ends.tolist(), window_ns, pred)
    correction = model.barometer_correction
    if pressure is None or correction is None:
        return speeds
    return barometer_corrected(speeds, pressure, correction, window_ns)[0]


def _nees(e: F64, P: F64) -> F64:
    """``e_k^T P_k^-1 e_k`` for errors (n, d) and covariances (n, d, d)."""
    return np.asarray(np.einsum("ni,ni->n", e, np.linalg.solve(P, e[..., None])[..., 0]), dtype=np.float64)


def run_one(scenario: str, seed: int, speeds: str, config: StudyConfig) -> RunResult:
    """One run of the study (see the module docstring)."""
    from deep_speed_ins.evaluation.recordings import recording_from_arrays  # noqa: PLC0415 (avoid an import cycle)

    cfg = config.ekf
    if speeds in ("constant", "none"):
        cfg = dataclasses.replace(cfg, speed_mode=SpeedMode(speeds))
    elif speeds in ("exact_velocity", "cnn_velocity"):
        cfg = dataclasses.replace(cfg, speed_mode=SpeedMode.VELOCITY)
    rec = simulate(scenario, config.duration_s, seed=seed, config=SimConfig(imu_rate_hz=cfg.rate_hz))
    grid = recording_from_arrays(
        f"{scenario}-{seed}",
        rec.imu_t_ns,
        rec.gyro_rad_s,
        rec.imu_t_ns,
        rec.accel_mps2,
        truth_t_ns=rec.truth_t_ns,
        truth_position_m=rec.position_m,
        merged=True,
    )
    t, g, a = grid.imu_t_ns, grid.gyro_rad_s, grid.accel_mps2
    kt = np.clip((t - rec.truth_t_ns[0]) // cfg.period_ns, 0, rec.truth_t_ns.shape[0] - 1)
    n_init = round(cfg.init_still_window_s * cfg.rate_hz)
    yaw0 = quat_to_euler_rpy(rec.orientation_wxyz[kt[n_init - 1]])[2]
    f = InsEkf(dataclasses.replace(cfg, initial_yaw_rad=float(yaw0)))
    n = t.shape[0]
    X = np.full((n, 16), np.nan)
    P = np.full((n, 15, 15), np.nan)
    i = 0
    while i < n and not f.initialized:
        j = min(n, i + n_init)
        _, xs, ps = f.on_imu_batch_states(t[i:j], g[i:j], a[i:j])
        X[i:j], P[i:j] = xs, ps
        i = j
    if not f.initialized:
        raise ConfigError(f"{scenario} seed {seed}: the filter never initialised (no still start)")
    t_init = int(f.t_ns)
    ends = grid.window_end_ns[grid.window_end_ns > t_init]
    meas: Sequence[SpeedMeasurement | VelocityMeasurement]
    if speeds == "exact":
        meas = exact_speeds(rec, ends, cfg.window_s, config.exact_sigma_mps)
    elif speeds == "exact_velocity":
        meas = exact_velocities(rec, ends, cfg.window_s, config.exact_sigma_mps)
    elif speeds in ("constant", "none"):
        meas = []
    else:
        keep = grid.window_end_ns > t_init
        velocity = speeds == "cnn_velocity"
        pressure = rec.barometer() if config.barometer else None
        made = _cnn_speeds(grid.window_data[keep], ends, config.model_path, velocity, pressure)
        meas = [m.velocity if velocity and m.velocity is not None else m for m in made]
    for m in meas:
        j = int(np.searchsorted(t, m.t_end_ns, side="right"))
        if j > i:
            _, xs, ps = f.on_imu_batch_states(t[i:j], g[i:j], a[i:j])
            X[i:j], P[i:j] = xs, ps
            i = j
        if isinstance(m, VelocityMeasurement):
            f.on_velocity(m)
        else:
            f.on_speed(m)
        X[i - 1], P[i - 1] = f.nominal_state(), f.covariance()
    if i < n:
        _, xs, ps = f.on_imu_batch_states(t[i:], g[i:], a[i:])
        X[i:], P[i:] = xs, ps
    return _score(rec, kt, X, P, f, scenario, seed, speeds, config)


def _score(  # noqa: PLR0917 - the run's arrays, then what it was
    rec: SimRecording,
    kt: I64,
    X: F64,
    P: F64,
    f: InsEkf,
    scenario: str,
    seed: int,
    speeds: str,
    config: StudyConfig,
) -> RunResult:
    ok = np.flatnonzero(np.all(np.isfinite(X), axis=1))
    first = int(ok[0])
    X, P, kt = X[first:], P[first:], kt[first:]
    finite = bool(np.all(np.isfinite(X)) and np.all(np.isfinite(P)))
    p_true = rec.position_m[kt] - rec.position_m[kt[0]] + X[0, 0:3]
    ep = X[:, Nominal.POSITION] - p_true
    ev = X[:, Nominal.VELOCITY] - rec.velocity_mps[kt]
    q_rel = np.array(
        [
            quat_mul(qt, quat_conj(qe))
            for qt, qe in zip(rec.orientation_wxyz[kt], X[:, Nominal.ORIENTATION], strict=True)
        ]
    )
    w = np.clip(q_rel[:, 0], -1.0, 1.0)
    sign = np.where(w < 0.0, -1.0, 1.0)
    half = np.arccos(np.abs(w))
    vec = q_rel[:, 1:] * sign[:, None]
    norm = np.linalg.norm(vec, axis=1)
    scale = np.where(norm > 1e-12, 2.0 * half / np.maximum(norm, 1e-300), 2.0)
    eth = vec * scale[:, None]
    s = slice(None, None, _NEES_EVERY)
    dist = rec.walked_distance_m()
    final = float(np.linalg.norm(ep[-1]))
    max_ev = float(np.max(np.linalg.norm(ev, axis=1))) if finite else math.inf
    counters = f.counters
    return RunResult(
        scenario=scenario,
        seed=seed,
        speeds=speeds,
        nees_position=float(np.mean(_nees(ep[s], P[s, 0:3, 0:3]))) if finite else math.inf,
        nees_velocity=float(np.mean(_nees(ev[s], P[s, 3:6, 3:6]))) if finite else math.inf,
        nees_attitude=float(np.mean(_nees(eth[s], P[s, ErrorState.ATTITUDE, ErrorState.ATTITUDE])))
        if finite
        else math.inf,
        nees_yaw=float(np.mean(eth[s, 2] ** 2 / P[s, 8, 8])) if finite else math.inf,
        final_error_m=final,
        final_error_pct=100.0 * final / dist if dist > 1.0 else math.nan,
        rms_error_m=float(np.sqrt(np.mean(np.sum(ep**2, axis=1)))),
        distance_m=dist,
        max_velocity_error_mps=max_ev,
        final_yaw_error_deg=math.degrees(float(eth[-1, 2])),
        final_yaw_sigma_deg=math.degrees(math.sqrt(float(P[-1, 8, 8]))),
        diverged=(not finite) or max_ev > config.diverged_velocity_error_mps,
        speeds_applied=int(counters.get("speed_applied", 0)) + int(counters.get("velocity_applied", 0)),
        speeds_rejected_gate=int(counters.get("speed_rejected_gate", 0))
        + int(counters.get("velocity_rejected_gate", 0)),
    )


def _run_star(args: tuple[str, int, str, StudyConfig]) -> RunResult:
    return run_one(*args)


def run_study(config: StudyConfig | None = None) -> list[RunResult]:
    """Every run of ``config`` (in a process pool of ``config.workers``), in a fixed order."""
    cfg = config or StudyConfig()
    jobs = [(sc, seed, sp, cfg) for sp in cfg.speeds for sc in cfg.scenarios for seed in cfg.seeds]
    workers = cfg.workers if cfg.workers is not None else min(2, os.cpu_count() or 1)
    if workers <= 1:
        return [_run_star(j) for j in jobs]
    with ProcessPoolExecutor(max_workers=workers) as pool:
        return list(pool.map(_run_star, jobs))


def _band(runs: int, dof: int = 3) -> tuple[float, float]:
    return chi2_quantile(0.025, dof * runs) / runs, chi2_quantile(0.975, dof * runs) / runs


def summarize(results: Sequence[RunResult]) -> dict[str, Any]:
    """Pooled numbers per speed source, overall and per scenario (see the module docstring)."""
    out: dict[str, Any] = {}
    for sp in sorted({r.speeds for r in results}):
        rows = [r for r in results if r.speeds == sp]
        groups: dict[str, list[RunResult]] = {"all": rows}
        for sc in dict.fromkeys(r.scenario for r in rows):
            groups[sc] = [r for r in rows if r.scenario == sc]
        block: dict[str, Any] = {}
        for name, grp in groups.items():
            pct = [r.final_error_pct for r in grp if math.isfinite(r.final_error_pct)]
            lo, hi = _band(len(grp))
            block[name] = {
                "runs": len(grp),
                "diverged": sum(r.diverged for r in grp),
                "final_error_pct_median": float(np.median(pct)) if pct else math.nan,
                "final_error_pct_max": float(np.max(pct)) if pct else math.nan,
                "final_error_m_median": float(np.median([r.final_error_m for r in grp])),
                "rms_error_m_median": float(np.median([r.rms_error_m for r in grp])),
                "nees_position_mean": float(np.mean([r.nees_position for r in grp])),
                "nees_velocity_mean": float(np.mean([r.nees_velocity for r in grp])),
                "nees_attitude_mean": float(np.mean([r.nees_attitude for r in grp])),
                "nees_yaw_mean": float(np.mean([r.nees_yaw for r in grp])),
                "nees_band_3dof": [lo, hi],
                "speeds_rejected_gate": sum(r.speeds_rejected_gate for r in grp),
                "speeds_applied": sum(r.speeds_applied for r in grp),
            }
        out[sp] = block
    return out


def render_markdown(summary: dict[str, Any]) -> str:
    """The study's tables (one per speed source) as Markdown."""
    lines: list[str] = []
    for sp, block in summary.items():
        lines += [
            f"### Speeds: {sp}",
            "",
            (
                "| scenario | runs | diverged | final error median / max (% of distance) | median final (m) "
                "| NEES pos | NEES vel | NEES att | NEES yaw | 95 % band (3 dof) | speeds gated |"
            ),
            "|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for name, b in block.items():
            lo, hi = b["nees_band_3dof"]
            lines.append(
                f"| {name} | {b['runs']} | {b['diverged']} | {b['final_error_pct_median']:.1f} / "
                f"{b['final_error_pct_max']:.1f} | {b['final_error_m_median']:.2f} "
                f"| {b['nees_position_mean']:.1f} "
                f"| {b['nees_velocity_mean']:.1f} | {b['nees_attitude_mean']:.1f} | {b['nees_yaw_mean']:.1f} "
                f"| {lo:.2f}-{hi:.2f} | {b['speeds_rejected_gate']} / "
                f"{b['speeds_applied'] + b['speeds_rejected_gate']} |"
            )
        lines.append("")
    return "\n".join(lines)
