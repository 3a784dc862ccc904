"""``deep-speed-ins fit-simulator [--data DIR] [--out JSON]``: fit the simulator's gait to real walks.

Measures the gait statistics of :mod:`deep_speed_ins.sim.gait_stats` per motion mode on the real recordings
(ADVIO + Aalto under ``--data``, default ``../shared/data`` or ``$DEEP_SPEED_INS_DATA``; ARKit speeds,
2 s windows at hop 0.5 s, only windows whose start, middle and end carry the same ``labels.csv`` mode)
and on simulated ``walk_turns`` (walking) and ``stairs`` (stairs) recordings, then fits the simulator:

1. Measured directly: the walking speed (median horizontal speed of real walking windows), the
   walking cadence line (step frequency against horizontal speed, least squares through the medians
   of speed quintiles), the stair step frequency, and the stair tread and rise (median horizontal and
   vertical stair speeds over the stair step frequency).
2. Nelder-Mead, walking then stairs, over the gait amplitudes (bounce, its second harmonic, surge
   gait rotations and step-to-step amplitude variability per mode; for walking, shared with stairs,
   also the sway and the phase variability), from the simulator's hand-set gait before the fit, minimising
   ``sum ((sim median - real median) / real IQR)^2`` over :data:`TARGET_STATISTICS` (accelerometer
   norm RMS and 5th/95th percentiles, gyro RMS, vertical and horizontal acceleration RMS, harmonic
   ratio, step power fraction). Simulated statistics use fixed seeds (common random numbers), so
   the objective is deterministic.

The target is the real statistics only; the speed model is never consulted. Prints the real vs
simulated table (current defaults and fitted) and the fitted values; ``--out`` writes them as JSON.
The data are CC BY-NC 4.0 and are only read; the output holds summary statistics only.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from deep_speed_ins.data.datasets import WindowingConfig, WindowSet, concat_window_sets, resolve_data_dir
from deep_speed_ins.data.loaders import load_many, load_simulation
from deep_speed_ins.errors import ConfigError, DataError
from deep_speed_ins.sim.gait_stats import (
    STATISTIC_NAMES,
    ModeGaitStats,
    WindowStatistics,
    mode_statistics,
    pure_window_mask,
    window_statistics,
)
from deep_speed_ins.sim.simulator import SimConfig, simulate

if TYPE_CHECKING:
    from deep_speed_ins.commands import Subparsers

__all__ = [
    "DEFAULT_DATA_DIR",
    "FIT_MODES",
    "TARGET_STATISTICS",
    "FitResult",
    "fit_cadence",
    "fit_simulator",
    "measure_real",
    "measure_simulated",
    "nelder_mead",
    "register",
    "run",
]

DEFAULT_DATA_DIR = Path("../shared/data")
FIT_MODES: tuple[str, ...] = ("walking", "stairs")
"""Modes whose statistics are fitted; ``standing`` is reported alongside."""
REPORT_MODES: tuple[str, ...] = ("standing", "walking", "stairs")
TARGET_STATISTICS: tuple[str, ...] = (
    "accel_norm_rms_mps2",
    "accel_norm_p05_mps2",
    "accel_norm_p95_mps2",
    "gyro_rms_rad_s",
    "vertical_accel_rms_mps2",
    "horizontal_accel_rms_mps2",
    "harmonic_ratio",
    "step_power_fraction",
)
"""Statistics matched by the Nelder-Mead stage."""
WINDOWING = WindowingConfig(hop_s=0.5)
_SIM_RUNS: dict[str, tuple[str, tuple[int, ...], float]] = {
    "walking": ("walk_turns", (101, 102), 90.0),
    "stairs": ("stairs", (201, 202), 90.0),
    "standing": ("walk_stops", (301, 302), 90.0),
}
# Nelder-Mead parameters per fitted mode: (SimConfig field, lower bound, upper bound, start). The
# start is the simulator's hand-set gait before the fit, fixed so the result does not depend on the
# current defaults (re-running the command reproduces them).
_WALK_PARAMS: tuple[tuple[str, float, float, float], ...] = (
    ("bounce_amplitude_m", 0.0, 0.06, 0.025),
    ("bounce_harmonic_ratio", 0.0, 1.0, 0.0),
    ("surge_speed_amplitude_mps", 0.0, 0.4, 0.12),
    ("sway_amplitude_m", 0.0, 0.06, 0.02),
    ("gait_rotation_amplitude_rad", 0.0, math.radians(10.0), math.radians(2.0)),
    ("gait_amplitude_variability", 0.0, 0.5, 0.0),
    ("gait_phase_variability_rad", 0.0, 1.0, 0.0),
)
_STAIR_PARAMS: tuple[tuple[str, float, float, float], ...] = (
    ("stair_bounce_amplitude_m", 0.0, 0.06, 0.025),
    ("stair_bounce_harmonic_ratio", 0.0, 1.0, 0.0),
    ("stair_surge_speed_amplitude_mps", 0.0, 0.4, 0.12),
    ("stair_gait_rotation_amplitude_rad", 0.0, math.radians(10.0), math.radians(2.0)),
    ("stair_gait_amplitude_variability", 0.0, 0.5, 0.0),
)
_ROUND = {"_m": 4, "_hz": 3, "_mps": 3, "_rad": 4, "ratio": 3}


def register(subparsers: Subparsers) -> None:
    """Add the ``fit-simulator`` subcommand."""
    p: argparse.ArgumentParser = subparsers.add_parser(
        "fit-simulator",
        help="fit the simulator's gait statistics to the real recordings (table and fitted defaults)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--data", type=Path, default=None, help="data root (default ../shared/data)")
    p.add_argument("--out", type=Path, default=None, metavar="JSON", help="write the result as JSON")
    p.add_argument(
        "--max-evals", type=int, default=400, help="Nelder-Mead evaluations per mode (default 400)"
    )
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    p.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    data = args.data
    if data is None:
        try:
            data = resolve_data_dir(None)
        except DataError:
            data = DEFAULT_DATA_DIR
    if int(args.max_evals) < 1:
        raise ConfigError(f"--max-evals must be >= 1, got {args.max_evals}")
    return run(Path(data), out=args.out, max_evals=int(args.max_evals), quiet=bool(args.quiet))


# ------------------------------------------------------------------------------------------ measure


def _stats_of(ws: WindowSet) -> tuple[WindowStatistics, NDArray[np.str_]]:
    """Statistics of the pure windows of ``ws`` and their modes."""
    pure = pure_window_mask(ws.t_end_ns, ws.sequence, ws.mode, WINDOWING.window_ns)
    sel = ws.subset(np.flatnonzero(pure))
    stats = window_statistics(sel.windows, sel.rate_hz, sel.horizontal_mps, sel.vertical_mps)
    return stats, sel.mode


def measure_real(data_dir: Path) -> tuple[dict[str, ModeGaitStats], WindowStatistics, NDArray[np.str_]]:
    """Per-mode statistics of the real recordings under ``data_dir`` (ARKit speeds), plus the per-window
    statistics and modes they summarise."""
    if not data_dir.is_dir():
        raise DataError(f"data folder {data_dir} does not exist")
    ws = load_many([data_dir], ground_truth="arkit", config=WINDOWING)
    stats, modes = _stats_of(ws)
    return mode_statistics(stats, modes, only=REPORT_MODES), stats, modes


def measure_simulated(config: SimConfig, modes: Sequence[str] = FIT_MODES) -> dict[str, ModeGaitStats]:
    """Per-mode statistics of fixed-seed simulated runs: walking from ``walk_turns``, stairs from
    ``stairs``, standing (reported, not fitted) from ``walk_stops``; ``modes`` picks which."""
    out: dict[str, ModeGaitStats] = {}
    for mode in modes:
        scenario, seeds, duration_s = _SIM_RUNS[mode]
        sets = [
            load_simulation(simulate(scenario, duration_s, seed=s, config=config), config=WINDOWING)
            for s in seeds
        ]
        stats, labels = _stats_of(concat_window_sets(sets))
        per_mode = mode_statistics(stats, labels, only=REPORT_MODES)
        out[mode] = per_mode[mode]
    return {m: out[m] for m in REPORT_MODES if m in out}


# ---------------------------------------------------------------------------------------------- fit


def fit_cadence(speed_mps: NDArray[np.float64], step_hz: NDArray[np.float64]) -> tuple[float, float]:
    """Cadence line ``(intercept_hz, slope_hz_s_per_m)``: least squares through the medians of speed
    and step frequency in the five speed quintiles (robust to outliers and to label noise in speed)."""
    ok = np.isfinite(speed_mps) & np.isfinite(step_hz)
    v, f = speed_mps[ok], step_hz[ok]
    if v.size < 25:
        raise DataError(f"need at least 25 walking windows for the cadence line, got {v.size}")
    edges = np.percentile(v, [0.0, 20.0, 40.0, 60.0, 80.0, 100.0])
    bins = np.clip(np.searchsorted(edges, v, side="right") - 1, 0, 4)
    mv = np.array([np.median(v[bins == k]) for k in range(5)])
    mf = np.array([np.median(f[bins == k]) for k in range(5)])
    slope, intercept = np.polyfit(mv, mf, 1)
    return float(intercept), float(slope)


def nelder_mead(
    func: Callable[[NDArray[np.float64]], float],
    x0: NDArray[np.float64],
    step: float = 0.15,
    max_evals: int = 400,
    tol: float = 1e-4,
) -> tuple[NDArray[np.float64], float, int]:
    """Minimise ``func`` from ``x0`` ``(d,)`` (standard coefficients 1, 2, 0.5, 0.5); returns the best
    point, its value and the number of evaluations."""
    d = x0.shape[0]
    simplex = [x0.astype(np.float64)] + [x0 + step * np.eye(d)[i] for i in range(d)]
    values = [func(x) for x in simplex]
    evals = d + 1
    while evals < max_evals:
        order = np.argsort(values)
        simplex = [simplex[i] for i in order]
        values = [values[i] for i in order]
        if values[-1] - values[0] < tol:
            break
        centroid = np.mean(simplex[:-1], axis=0)
        xr = centroid + (centroid - simplex[-1])
        fr = func(xr)
        evals += 1
        if fr < values[0]:
            xe = centroid + 2.0 * (centroid - simplex[-1])
            fe = func(xe)
            evals += 1
            simplex[-1], values[-1] = (xe, fe) if fe < fr else (xr, fr)
        elif fr < values[-2]:
            simplex[-1], values[-1] = xr, fr
        else:
            xc = centroid + 0.5 * (simplex[-1] - centroid)
            fc = func(xc)
            evals += 1
            if fc < values[-1]:
                simplex[-1], values[-1] = xc, fc
            else:
                for i in range(1, d + 1):
                    simplex[i] = simplex[0] + 0.5 * (simplex[i] - simplex[0])
                    values[i] = func(simplex[i])
                evals += d
    best = int(np.argmin(values))
    return simplex[best], float(values[best]), evals


def _loss(real: ModeGaitStats, sim: ModeGaitStats) -> float:
    total = 0.0
    for name in TARGET_STATISTICS:
        r, s = real.get(name), sim.get(name)
        total += ((s.median - r.median) / max(r.iqr, 1e-6)) ** 2
    return total


def _rounded(name: str, value: float) -> float:
    for suffix, digits in _ROUND.items():
        if name.endswith(suffix):
            return round(value, digits)
    return round(value, 4)


@dataclass(frozen=True)
class FitResult:
    """What :func:`fit_simulator` found: the fitted SimConfig values, the cadence line and the tables."""

    fitted: dict[str, float]
    cadence_intercept_hz: float
    cadence_slope_hz_s_per_m: float
    real: dict[str, ModeGaitStats]
    sim_current: dict[str, ModeGaitStats]
    sim_fitted: dict[str, ModeGaitStats]
    loss_current: dict[str, float]
    loss_fitted: dict[str, float]
    evaluations: int

    def config(self, base: SimConfig | None = None) -> SimConfig:
        """``base`` (default ``SimConfig()``) with the fitted values; the walking step frequency set
        explicitly from the fitted cadence line."""
        fitted: dict[str, Any] = dict(self.fitted)
        cfg = replace(base if base is not None else SimConfig(), **fitted)
        hz = self.cadence_intercept_hz + self.cadence_slope_hz_s_per_m * cfg.walking_speed_mps
        return replace(cfg, step_frequency_hz=float(np.clip(hz, 1.6, 2.2)))

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready summary (statistics only, no data)."""

        def table(stats: dict[str, ModeGaitStats]) -> dict[str, Any]:
            return {m: s.as_dict() for m, s in stats.items()}

        return {
            "source": "ADVIO + Aalto recordings (CC BY-NC 4.0), ARKit speeds; summary statistics only",
            "fitted": self.fitted,
            "cadence_intercept_hz": self.cadence_intercept_hz,
            "cadence_slope_hz_s_per_m": self.cadence_slope_hz_s_per_m,
            "loss_current": self.loss_current,
            "loss_fitted": self.loss_fitted,
            "evaluations": self.evaluations,
            "real": table(self.real),
            "sim_current": table(self.sim_current),
            "sim_fitted": table(self.sim_fitted),
        }


def _fit_mode(
    cfg: SimConfig,
    real: ModeGaitStats,
    mode: str,
    params: Sequence[tuple[str, float, float, float]],
    max_evals: int,
) -> tuple[SimConfig, float, int]:
    """Nelder-Mead over ``params`` (field, lower, upper, start; searched in [0, 1] per field), the
    other fields from ``cfg``."""
    lo = np.array([p[1] for p in params])
    span = np.array([p[2] - p[1] for p in params])
    names = [p[0] for p in params]

    def config_at(x: NDArray[np.float64]) -> SimConfig:
        values = lo + span * np.clip(x, 0.0, 1.0)
        changes: dict[str, Any] = {n: float(v) for n, v in zip(names, values, strict=True)}
        return replace(cfg, **changes)

    def objective(x: NDArray[np.float64]) -> float:
        outside = float(np.sum(np.clip(x, None, 0.0) ** 2 + np.clip(x - 1.0, 0.0, None) ** 2))
        return _loss(real, measure_simulated(config_at(x), (mode,))[mode]) + 100.0 * outside

    x0 = np.clip((np.array([p[3] for p in params]) - lo) / span, 0.0, 1.0)
    x_best, value, n_eval = nelder_mead(objective, x0, max_evals=max_evals)
    return config_at(x_best), value, n_eval


def fit_simulator(
    data_dir: Path,
    *,
    base: SimConfig | None = None,
    max_evals: int = 400,
    log: Callable[[str], None] = lambda _msg: None,
) -> FitResult:
    """Measure the real and simulated statistics and fit the simulator (module docstring)."""
    start = base if base is not None else SimConfig()
    real, real_windows, real_modes = measure_real(data_dir)
    for mode in FIT_MODES:
        if real[mode].n_windows < 25:
            raise DataError(f"only {real[mode].n_windows} pure '{mode}' windows under {data_dir}; need >= 25")
    log(f"real: {', '.join(f'{m} {s.n_windows}' for m, s in real.items())} pure windows")
    walking = real_windows.subset(real_modes == "walking")
    intercept, slope = fit_cadence(walking.horizontal_speed_mps, walking.step_frequency_hz)
    walk_speed = real["walking"].horizontal_speed_mps.median
    stair_hz = real["stairs"].step_frequency_hz.median
    direct: dict[str, Any] = {
        "walking_speed_mps": walk_speed,
        "stair_step_frequency_hz": stair_hz,
        "stair_tread_m": real["stairs"].horizontal_speed_mps.median / stair_hz,
        "stair_rise_m": real["stairs"].vertical_speed_mps.median / stair_hz,
    }
    cadence_hz = float(np.clip(intercept + slope * walk_speed, 1.6, 2.2))
    cfg = replace(start, step_frequency_hz=cadence_hz, **direct)
    sim_current = measure_simulated(start, REPORT_MODES)
    evaluations = 0
    for mode, params in (("walking", _WALK_PARAMS), ("stairs", _STAIR_PARAMS)):
        cfg, value, n_eval = _fit_mode(cfg, real[mode], mode, params, max_evals)
        evaluations += n_eval
        log(f"{mode}: loss {value:.3f} after {n_eval} evaluations")
    fitted_names = [*direct, *(p[0] for p in _WALK_PARAMS), *(p[0] for p in _STAIR_PARAMS)]
    fitted = {n: _rounded(n, float(getattr(cfg, n))) for n in fitted_names}
    result = FitResult(
        fitted=fitted,
        cadence_intercept_hz=round(intercept, 3),
        cadence_slope_hz_s_per_m=round(slope, 3),
        real=real,
        sim_current=sim_current,
        sim_fitted={},
        loss_current={},
        loss_fitted={},
        evaluations=evaluations,
    )
    sim_fitted = measure_simulated(result.config(start), REPORT_MODES)
    return replace(
        result,
        sim_fitted=sim_fitted,
        loss_current={m: round(_loss(real[m], sim_current[m]), 3) for m in FIT_MODES},
        loss_fitted={m: round(_loss(real[m], sim_fitted[m]), 3) for m in FIT_MODES},
    )


# ------------------------------------------------------------------------------------------- report


def format_table(result: FitResult, modes: Sequence[str] = REPORT_MODES) -> str:
    """Markdown table: per mode and statistic, real median [IQR] and the simulated medians."""
    lines = [
        "| mode | statistic | real median [q25, q75] | sim, current defaults | sim, fitted |",
        "|---|---|---|---|---|",
    ]
    for mode in modes:
        r, c, f = result.real[mode], result.sim_current[mode], result.sim_fitted[mode]
        lines.append(f"| {mode} | windows | {r.n_windows} | {c.n_windows} | {f.n_windows} |")
        for name in STATISTIC_NAMES:
            q = r.get(name)
            lines.append(
                f"| {mode} | {name} | {q.median:.3f} [{q.q25:.3f}, {q.q75:.3f}] | "
                f"{c.get(name).median:.3f} | {f.get(name).median:.3f} |"
            )
    return "\n".join(lines)


def run(data_dir: Path, *, out: Path | None = None, max_evals: int = 400, quiet: bool = False) -> int:
    """Fit, print the table and the fitted values, write ``out`` (JSON) if given; exit status 0."""
    t0 = time.perf_counter()

    def log(message: str) -> None:
        if not quiet:
            print(f"[{time.perf_counter() - t0:6.1f} s] {message}", file=sys.stderr, flush=True)

    result = fit_simulator(data_dir, max_evals=max_evals, log=log)
    print(format_table(result))
    print()
    print(
        f"loss (sum of squared IQR-normalised median differences): current {result.loss_current}, "
        f"fitted {result.loss_fitted}"
    )
    print(f"cadence line: step_hz = {result.cadence_intercept_hz} + {result.cadence_slope_hz_s_per_m} * v")
    print("fitted SimConfig values:")
    for name in (f.name for f in fields(SimConfig)):
        if name in result.fitted:
            print(f"  {name} = {result.fitted[name]!r}")
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(result.as_dict(), indent=1) + "\n")
        log(f"wrote {out}")
    return 0
