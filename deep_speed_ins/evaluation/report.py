"""The evaluation report: pooling the per-sequence results, and JSON-ready values.

Report (``REPORT_VERSION`` 1; the oracle keys were added without a version change, as nothing was
removed or renamed), the stable keys::

    {"report_version", "ground_truth", "config": {...EvalConfig},
     "model": {"source": "file"|"cross_validated", "path", "weights_sha256", "training_sequences",
               "folds": [{"index", "test_sequences", "train_sequences", "val_sequences", "path", "key",
                          "cached", "wall_s", "training_mean_speed_mps"}], "train_config"},
     "sequences": [{"name", "source", "duration_s", "distance_m", "in_sample", "model_path",
                    "model_training_sequences",
                    "speed": {"rmse_mps", "rmse_const_mps", "rmse_mean_mps", "mean_baseline_mps",
                              "coverage_1sigma", "coverage_2sigma", "n_windows",
                              "windows_without_speed" (labelled windows the speed chain refused),
                              "by_mode": {mode: rmse_mps}, "by_mode_n_windows": {mode: n},
                              "by_mode_const_mps": {mode: rmse_mps}},
                    "path_rmse_m": {"none", "constant", "cnn", "ins_only", "cnn_no_gate", "oracle",
                                    "velocity" (only with a model that has the velocity head),
                                    "oracle_velocity" (only with velocity labels)},
                    "path_failures": {mode: reason} (modes whose run diverged numerically: no path),
                    "path": {"duration_s", "n_fixes", "n_samples", "init_still", "imu_quiet_at_start",
                             "initial_yaw_rad", "fix_interval_s"},
                    "dead_reckoning": {"final_error_m", "final_error_pct", "ate_m", "distance_m",
                                       "speeds_in", "speeds_applied", "speeds_rejected_gate",
                                       "non_finite_resets"},
                    "dead_reckoning_no_gate": {"final_error_m", "final_error_pct", "ate_m"},
                    "dead_reckoning_oracle": {"final_error_m", "final_error_pct", "ate_m", "speeds_in",
                                              "speeds_applied", "speeds_rejected_gate"},
                    "dead_reckoning_velocity": {the same keys} (only with the velocity head),
                    "dead_reckoning_oracle_velocity": {the same keys} (only with velocity labels),
                    "n_speed_measurements", "n_oracle_speeds", "n_oracle_velocities"}],
     "pooled": {"speed_rmse_mps", "speed_rmse_const_mps", "speed_rmse_mean_mps", "coverage_1sigma",
                "coverage_2sigma", "n_windows", "by_mode": {mode: {"rmse_mps", "rmse_const_mps", "n"}},
                "path_rmse_m": {"none", "constant", "cnn", "ins_only", "cnn_no_gate", "oracle"},
                "path_rmse_m_all", "path_rmse_m_median", "path_pool_excluded",
                "path_failures": {mode: [sequence names]}, "dead_reckoning_non_finite_resets",
                "path_rmse_ratio_cnn_constant", "path_rmse_ratio_oracle_constant",
                "path_rmse_ratio_velocity_constant" (with the velocity head),
                "dead_reckoning_final_error_pct_median", "dead_reckoning_ate_m_median",
                "dead_reckoning_no_gate_final_error_pct_median",
                "dead_reckoning_oracle_final_error_pct_median", "dead_reckoning_speeds_rejected_share",
                "dead_reckoning_velocity_final_error_pct_median", "dead_reckoning_velocity_ate_m_median"
                (with the velocity head), "path_rmse_ratio_oracle_velocity_constant" (over the
                sequences that have the mode), "dead_reckoning_oracle_velocity_final_error_pct_median",
                "dead_reckoning_oracle_velocity_ate_m_median" (with velocity labels)},
     "wall_s"}

Speeds in m/s, distances in m, times in s. Pooled speed numbers are over all windows of all sequences;
pooled path RMSEs over all valid grid samples of the sequences that start standing
(``path_pool_excluded`` lists the others: without a still start roll and pitch cannot be initialised
from the accelerometer and the filter may diverge; ``path_rmse_m_all`` pools every sequence), so long
sequences weigh more; medians are over all sequences. A run whose filter or smoother diverged
numerically has no path (``path_failures`` says why; its RMSE is null) and is left out of the pools;
the command still writes the report, warns, and exits with status 0.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from deep_speed_ins.evaluation.config import (
    EXTRA_PATH_MODES,
    ORACLE_VELOCITY_PATH_MODE,
    PATH_MODES,
    VELOCITY_PATH_MODE,
)
from deep_speed_ins.metrics import coverage, rmse
from deep_speed_ins.speed.calibration_plot import calibration_block
from deep_speed_ins.units import CONSTANT_PSEUDO_SPEED_MPS

__all__ = ["REPORT_VERSION", "jsonable", "pool_results"]

REPORT_VERSION = 1


def _median(values: Sequence[float]) -> float:
    finite = [v for v in values if math.isfinite(v)]
    return float(np.median(finite)) if finite else math.nan


def pool_results(entries: Sequence[dict[str, Any]], arrays: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """The report's ``pooled`` block from the per-sequence entries and arrays."""
    pred = np.concatenate([a["speed_pred"] for a in arrays]) if arrays else np.zeros(0)
    true = np.concatenate([a["speed_true"] for a in arrays]) if arrays else np.zeros(0)
    var = np.concatenate([a["speed_var"] for a in arrays]) if arrays else np.zeros(0)
    modes = np.concatenate([a["modes"] for a in arrays]) if arrays else np.zeros(0, dtype=str)
    means = (
        np.concatenate(
            [
                np.full(a["speed_true"].size, e["speed"]["mean_baseline_mps"])
                for e, a in zip(entries, arrays, strict=True)
            ]
        )
        if arrays
        else np.zeros(0)
    )
    out: dict[str, Any] = {"n_sequences": len(entries), "n_windows": int(true.size)}
    if true.size:
        out["speed_rmse_mps"] = rmse(pred, true)
        out["speed_rmse_const_mps"] = rmse(np.full(true.size, CONSTANT_PSEUDO_SPEED_MPS), true)
        out["speed_rmse_mean_mps"] = rmse(means, true)
        out["coverage_1sigma"] = coverage(pred, true, var, 1.0)
        out["coverage_2sigma"] = coverage(pred, true, var, 2.0)
        out["calibration"] = calibration_block(pred, true, var, modes)
        out["by_mode"] = {
            str(m): {
                "rmse_mps": rmse(pred[modes == m], true[modes == m]),
                "rmse_const_mps": rmse(
                    np.full(int((modes == m).sum()), CONSTANT_PSEUDO_SPEED_MPS), true[modes == m]
                ),
                "coverage_1sigma": coverage(pred[modes == m], true[modes == m], var[modes == m], 1.0),
                "n": int((modes == m).sum()),
            }
            for m in sorted(set(modes.tolist()))
        }
    else:
        out.update(
            speed_rmse_mps=math.nan,
            speed_rmse_const_mps=math.nan,
            speed_rmse_mean_mps=math.nan,
            coverage_1sigma=math.nan,
            coverage_2sigma=math.nan,
            by_mode={},
        )
    # Path numbers pool the sequences that start standing (roll and pitch can be initialised);
    # ``path_rmse_m_all`` pools every sequence.
    still = [e["path"]["init_still"] for e in entries]
    # Modes velocity (a model with the velocity head) and oracle_velocity (recordings with velocity
    # labels) run only where they can: pooled over the entries that have them.
    all_modes = (*PATH_MODES, *EXTRA_PATH_MODES)
    for optional in (VELOCITY_PATH_MODE, ORACLE_VELOCITY_PATH_MODE):
        if any(optional in e["path_rmse_m"] for e in entries):
            all_modes = (*all_modes, optional)
    pools = {"path_rmse_m": [a for a, ok in zip(arrays, still, strict=True) if ok], "path_rmse_m_all": arrays}
    for key, pool in pools.items():
        path_k: dict[str, float] = {}
        for mode in all_modes:
            s = sum(a["path_sq_err"].get(mode, (0.0, 0))[0] for a in pool)
            n = sum(a["path_sq_err"].get(mode, (0.0, 0))[1] for a in pool)
            path_k[mode] = math.sqrt(s / n) if n else math.nan
        out[key] = path_k
    path = out["path_rmse_m"]
    out["path_pool_excluded"] = [e["name"] for e, ok in zip(entries, still, strict=True) if not ok]
    # Runs that diverged numerically give no path; they are named here and left out of the pools.
    out["path_failures"] = {
        mode: names
        for mode in all_modes
        if (names := [e["name"] for e in entries if mode in e.get("path_failures", {})])
    }
    out["dead_reckoning_non_finite_resets"] = sum(
        int(e["dead_reckoning"].get("non_finite_resets", 0)) for e in entries
    )
    out["path_rmse_m_median"] = {
        m: _median([e["path_rmse_m"].get(m, math.nan) for e in entries]) for m in all_modes
    }
    for mode in ("cnn", "oracle", VELOCITY_PATH_MODE)[: 3 if VELOCITY_PATH_MODE in all_modes else 2]:
        out[f"path_rmse_ratio_{mode}_constant"] = (
            path[mode] / path["constant"]
            if path["constant"] and math.isfinite(path["constant"])
            else math.nan
        )
    out["dead_reckoning_final_error_pct_median"] = _median(
        [e["dead_reckoning"]["final_error_pct"] for e in entries]
    )
    out["dead_reckoning_oracle_final_error_pct_median"] = _median(
        [e["dead_reckoning_oracle"]["final_error_pct"] for e in entries]
    )
    out["dead_reckoning_ate_m_median"] = _median([e["dead_reckoning"]["ate_m"] for e in entries])
    velocity_dr = [e["dead_reckoning_velocity"] for e in entries if "dead_reckoning_velocity" in e]
    if velocity_dr:
        out["dead_reckoning_velocity_final_error_pct_median"] = _median(
            [d["final_error_pct"] for d in velocity_dr]
        )
        out["dead_reckoning_velocity_ate_m_median"] = _median([d["ate_m"] for d in velocity_dr])
    if ORACLE_VELOCITY_PATH_MODE in all_modes:
        # Over the pooled sequences that have velocity labels, the constant's errors of the same ones.
        have = [
            a
            for a, e, ok in zip(arrays, entries, still, strict=True)
            if ok and ORACLE_VELOCITY_PATH_MODE in e["path_rmse_m"]
        ]
        sums = {
            m: sum(a["path_sq_err"].get(m, (0.0, 0))[0] for a in have)
            for m in (ORACLE_VELOCITY_PATH_MODE, "constant")
        }
        counts = {m: sum(a["path_sq_err"].get(m, (0.0, 0))[1] for a in have) for m in sums}
        out["path_rmse_ratio_oracle_velocity_constant"] = (
            math.sqrt(sums[ORACLE_VELOCITY_PATH_MODE] / counts[ORACLE_VELOCITY_PATH_MODE])
            / math.sqrt(sums["constant"] / counts["constant"])
            if all(counts.values()) and sums["constant"] > 0
            else math.nan
        )
        oracle_dr = [
            e["dead_reckoning_oracle_velocity"] for e in entries if "dead_reckoning_oracle_velocity" in e
        ]
        out["dead_reckoning_oracle_velocity_final_error_pct_median"] = _median(
            [d["final_error_pct"] for d in oracle_dr]
        )
        out["dead_reckoning_oracle_velocity_ate_m_median"] = _median([d["ate_m"] for d in oracle_dr])
    out["dead_reckoning_no_gate_final_error_pct_median"] = _median(
        [e["dead_reckoning_no_gate"]["final_error_pct"] for e in entries]
    )
    out["dead_reckoning_speeds_rejected_share"] = sum(
        e["dead_reckoning"]["speeds_rejected_gate"] for e in entries
    ) / max(sum(e["dead_reckoning"]["speeds_in"] for e in entries), 1)
    out["distance_m"] = float(sum(e["distance_m"] for e in entries))
    out["duration_s"] = float(sum(e["duration_s"] for e in entries))
    return out


def jsonable(value: Any) -> Any:
    """``value`` with numpy scalars, paths and tuples made JSON types; non-finite floats become None."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, (np.floating, float)):
        f = float(value)
        return f if math.isfinite(f) else None
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (np.bool_,)):
        return bool(value)
    if isinstance(value, Path):
        return str(value)
    return value
