"""Cross-validation of the speed networks and its summaries (pooled, per mode, per sequence).

Protocols (both reported by :func:`deep_speed_ins.speed.training_report.run_training`):

* ``lso`` (leave-sequences-out, the honest one and the default for every number quoted): the
  sequences are sorted by name and dealt round-robin into ``k`` folds, so each fold mixes venues
  (ADVIO's names are grouped by venue); every fold's test sequences are never seen in training.
  Early stopping and the variance calibration use held-out *sequences* of the training fold.
* ``venue`` (leave-one-venue-out, generalisation to places never seen): one fold per venue
  (:func:`~deep_speed_ins.data.datasets.venue_of`: ADVIO's mall, metro, office buildings and outdoors,
  and the Aalto recordings), so a fold's test sequences share no place with its training; early
  stopping and calibration as for ``lso``. The number of folds is the number of venues.
* ``random`` (random-window k-fold, the MLSP 2018 protocol): windows are shuffled into folds; it is
  optimistic because overlapping neighbouring windows land in train and test alike.

Baselines in every summary: the constant pseudo-speed (0.75 m/s) and the training-fold mean speed.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from deep_speed_ins.data.datasets import WindowSet, venue_of
from deep_speed_ins.errors import ConfigError
from deep_speed_ins.metrics import regression_summary
from deep_speed_ins.speed.predictions import Predictions, labels_in_g, predict
from deep_speed_ins.speed.training import TrainConfig, train_model
from deep_speed_ins.units import CONSTANT_PSEUDO_SPEED_MPS

__all__ = [
    "CvResult",
    "cross_validate",
    "random_window_folds",
    "sequence_folds",
    "summarize",
    "velocity_summary",
    "venue_folds",
]

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]


def sequence_folds(names: Sequence[str], k: int) -> list[list[str]]:
    """Sequence names dealt round-robin (sorted by name) into ``k`` folds; venues mix for ADVIO."""
    uniq = sorted(set(names))
    if not 2 <= k <= len(uniq):
        raise ConfigError(f"need 2 <= folds <= number of sequences ({len(uniq)}), got {k}")
    return [uniq[i::k] for i in range(k)]


def venue_folds(names: Sequence[str]) -> list[list[str]]:
    """One fold per venue (:func:`~deep_speed_ins.data.datasets.venue_of`), venues and names sorted."""
    uniq = sorted(set(names))
    by_venue: dict[str, list[str]] = {}
    for name in uniq:
        by_venue.setdefault(venue_of(name), []).append(name)
    if len(by_venue) < 2:
        raise ConfigError(f"leave-one-venue-out needs recordings of >= 2 venues, got {sorted(by_venue)}")
    return [by_venue[v] for v in sorted(by_venue)]


def random_window_folds(n: int, k: int, seed: int) -> NDArray[np.int64]:
    """Fold id ``(n,)`` in ``[0, k)`` for every window, balanced and shuffled by ``seed``."""
    if not 2 <= k <= n:
        raise ConfigError(f"need 2 <= folds <= number of windows ({n}), got {k}")
    rng = np.random.default_rng(seed)
    ids = np.arange(n, dtype=np.int64) % k
    rng.shuffle(ids)
    return ids


@dataclass
class CvResult:
    """Out-of-fold predictions of one protocol: every window predicted by the fold that held it out.

    ``predictions`` have calibrated variances (each fold's scale fitted on its own validation data);
    ``fold`` ``(B,)`` int; ``mean_baseline_mps`` ``(B,)``: the training-fold mean speed per window.
    """

    protocol: str
    architecture: str
    predictions: Predictions
    fold: NDArray[np.int64]
    mean_baseline_mps: F64
    best_epochs: list[int]
    variance_scales: list[float]
    wall_s: float
    fold_sequences: list[list[str]] = field(default_factory=list)
    val_curves: list[list[float]] = field(default_factory=list)
    velocity_variance_scales: list[list[float]] = field(default_factory=list)


def _inner_split(train: WindowSet, protocol: str, seed: int) -> tuple[WindowSet, WindowSet]:
    """Validation carved out of a training fold: held-out sequences (lso) or 10 % of windows."""
    names = train.sequence_names()
    if protocol in ("lso", "venue") and len(names) >= 3:
        val_names = sequence_folds(names, min(5, len(names)))[seed % min(5, len(names))]
        is_val = np.isin(train.sequence, val_names)
    else:
        is_val = random_window_folds(len(train), 10, seed + 7919) == 0
    return train.subset(~is_val), train.subset(is_val)


def cross_validate(
    data: WindowSet,
    protocol: str,
    folds: int,
    config: TrainConfig,
    *,
    log: Callable[[str], None] | None = None,
) -> CvResult:
    """Out-of-fold predictions for every window of ``data`` under ``protocol`` (``lso``/``venue``/
    ``random``; ``folds`` is ignored for ``venue``: one fold per venue)."""
    start = time.perf_counter()
    n = len(data)
    if protocol in ("lso", "venue"):
        groups = (
            sequence_folds(data.sequence_names(), folds)
            if protocol == "lso"
            else venue_folds(data.sequence_names())
        )
        folds = len(groups)
        fold = np.full(n, -1, dtype=np.int64)
        for k, names in enumerate(groups):
            fold[np.isin(data.sequence, names)] = k
    elif protocol == "random":
        groups = []
        fold = random_window_folds(n, folds, config.seed)
    else:
        raise ConfigError(f"protocol must be 'lso', 'venue' or 'random', got {protocol!r}")
    cols = {k: np.full(n, np.nan) for k in ("s", "sv", "h", "hv", "v", "vv")}
    mean_base = np.full(n, np.nan)
    best_epochs: list[int] = []
    scales: list[float] = []
    curves: list[list[float]] = []
    has_var = config.architecture != "paper"
    has_vel = config.architecture == "velocity"
    vel = np.full((n, 3), np.nan)
    vel_var = np.full((n, 3), np.nan)
    rot = np.full((n, 3, 3), np.nan)
    vel_scales: list[list[float]] = []
    for k in range(folds):
        test_mask = fold == k
        train_all = data.subset(~test_mask)
        tr, va = _inner_split(train_all, protocol, config.seed + k)
        cfg_k = replace(config, seed=config.seed + 1000 * k)
        res = train_model(
            tr, va, cfg_k, desc=f"{config.architecture} {protocol} fold {k + 1}/{folds}", log=log
        )
        best_epochs.append(res.best_epoch)
        scales.append(res.variance_scale)
        curves.append(res.val_rmse_mps)
        p = predict(res.model, data.windows[test_mask]).scaled(
            res.variance_scale, res.velocity_variance_scales
        )
        cols["s"][test_mask] = p.speed_mps
        if has_vel:
            assert p.velocity_g_mps is not None
            assert p.velocity_g_variance_mps2 is not None
            assert p.rot_dev_g is not None
            assert res.velocity_variance_scales is not None
            vel[test_mask], vel_var[test_mask], rot[test_mask] = (
                p.velocity_g_mps,
                p.velocity_g_variance_mps2,
                p.rot_dev_g,
            )
            vel_scales.append(list(res.velocity_variance_scales))
        if has_var:
            for key, arr in (
                ("sv", p.variance_mps2),
                ("h", p.horizontal_mps),
                ("hv", p.horizontal_variance_mps2),
                ("v", p.vertical_mps),
                ("vv", p.vertical_variance_mps2),
            ):
                assert arr is not None
                cols[key][test_mask] = arr
        mean_base[test_mask] = float(np.mean(train_all.speed_mps))
        if log:
            r = float(np.sqrt(np.mean((p.speed_mps - data.speed_mps[test_mask]) ** 2)))
            log(
                f"{config.architecture} {protocol} fold {k + 1}/{folds}: test rmse {r:.4f} m/s, best epoch "
                f"{res.best_epoch}, variance scale {res.variance_scale:.3f}, {res.wall_s:.0f} s"
            )
    preds = Predictions(
        cols["s"],
        cols["sv"] if has_var else None,
        cols["h"] if has_var else None,
        cols["hv"] if has_var else None,
        cols["v"] if has_var else None,
        cols["vv"] if has_var else None,
        vel if has_vel else None,
        vel_var if has_vel else None,
        rot if has_vel else None,
    )
    return CvResult(
        protocol=protocol,
        architecture=config.architecture,
        predictions=preds,
        fold=fold,
        mean_baseline_mps=mean_base,
        best_epochs=best_epochs,
        variance_scales=scales,
        wall_s=time.perf_counter() - start,
        fold_sequences=groups,
        val_curves=curves,
        velocity_variance_scales=vel_scales,
    )


def _summary_block(data: WindowSet, p: Predictions, mask: NDArray[np.bool_]) -> dict[str, Any]:
    out: dict[str, Any] = {
        "speed": regression_summary(
            p.speed_mps[mask],
            data.speed_mps[mask],
            None if p.variance_mps2 is None else p.variance_mps2[mask],
        )
    }
    if p.horizontal_mps is not None and p.horizontal_variance_mps2 is not None:
        out["horizontal"] = regression_summary(
            p.horizontal_mps[mask], data.horizontal_mps[mask], p.horizontal_variance_mps2[mask]
        )
    if p.vertical_mps is not None and p.vertical_variance_mps2 is not None:
        out["vertical"] = regression_summary(
            p.vertical_mps[mask], data.vertical_mps[mask], p.vertical_variance_mps2[mask]
        )
    return out


CHI2_3DOF_1SIGMA = 3.5267
"""Squared Mahalanobis distance below which 68.27 % of a 3-D Gaussian lies (chi-square, 3 dof)."""
CHI2_3DOF_2SIGMA = 8.0249
"""... and 95.45 %."""
MIN_DIRECTION_SPEED_MPS = 0.3
"""Horizontal direction errors are reported on windows whose labelled horizontal speed exceeds this."""


def _rmse_of_norms(a: F64, b: F64) -> float:
    """RMSE between the row norms of ``a`` and ``b`` ``(n, 3)``."""
    return float(np.sqrt(np.mean((np.linalg.norm(a, axis=1) - np.linalg.norm(b, axis=1)) ** 2)))


def velocity_summary(p: Predictions, velocity_dev: F32 | None, mask: NDArray[np.bool_]) -> dict[str, Any]:
    """Velocity metrics of ``p`` against device-frame labels on the labelled windows of ``mask``.

    Errors are taken in ``G`` (labels rotated by the predicted ``R_dev_G``): per-axis RMSE
    (``x``, ``y``, horizontal = both pooled, vertical), the RMSE of the 3-D error norm, the angle between
    predicted and labelled horizontal velocity (median, 90th percentile) on windows with labelled
    horizontal speed > 0.3 m/s, Mahalanobis coverage (3 dof) at the 1/2-sigma probabilities, and the
    speed RMSE of ``|v|`` (the velocity head's own speed).
    """
    if p.velocity_g_mps is None or p.velocity_g_variance_mps2 is None or p.rot_dev_g is None:
        return {}
    v_g = labels_in_g(velocity_dev, np.nan_to_num(p.rot_dev_g))
    ok = mask & ~np.isnan(v_g[:, 0]) & ~np.isnan(p.velocity_g_mps[:, 0])
    if not ok.any():
        return {"n": 0}
    e = p.velocity_g_mps[ok] - v_g[ok]
    var = p.velocity_g_variance_mps2[ok]
    d2 = np.sum(e**2 / var, axis=1)
    t_h = v_g[ok, 0:2]
    moving = np.linalg.norm(t_h, axis=1) > MIN_DIRECTION_SPEED_MPS
    pr = p.velocity_g_mps[ok, 0:2]
    ang = np.degrees(
        np.abs(np.arctan2(pr[:, 0] * t_h[:, 1] - pr[:, 1] * t_h[:, 0], np.sum(pr * t_h, axis=1)))
    )[moving]
    out: dict[str, Any] = {
        "n": int(ok.sum()),
        "rmse_x": float(np.sqrt(np.mean(e[:, 0] ** 2))),
        "rmse_y": float(np.sqrt(np.mean(e[:, 1] ** 2))),
        "rmse_horizontal_per_axis": float(np.sqrt(np.mean(e[:, 0:2] ** 2))),
        "rmse_vertical": float(np.sqrt(np.mean(e[:, 2] ** 2))),
        "rmse_3d": float(np.sqrt(np.mean(np.sum(e**2, axis=1)))),
        "coverage_1sigma_3dof": float(np.mean(d2 <= CHI2_3DOF_1SIGMA)),
        "coverage_2sigma_3dof": float(np.mean(d2 <= CHI2_3DOF_2SIGMA)),
        "direction_n": int(moving.sum()),
        "direction_error_median_deg": float(np.median(ang)) if ang.size else math.nan,
        "direction_error_p90_deg": float(np.percentile(ang, 90)) if ang.size else math.nan,
        "speed_from_velocity_rmse": _rmse_of_norms(p.velocity_g_mps[ok], v_g[ok]),
    }
    return out


def summarize(data: WindowSet, cv: CvResult) -> dict[str, Any]:
    """Pooled, per-mode and per-sequence metrics of ``cv``, with the constant and mean baselines."""
    everything = np.ones(len(data), dtype=bool)
    p = cv.predictions
    const = np.full(len(data), CONSTANT_PSEUDO_SPEED_MPS)

    def block(mask: NDArray[np.bool_]) -> dict[str, Any]:
        b = _summary_block(data, p, mask)
        if p.velocity_g_mps is not None:
            b["velocity"] = velocity_summary(p, data.velocity_mps, mask)
        b["baseline_constant_rmse"] = regression_summary(const[mask], data.speed_mps[mask])["rmse"]
        b["baseline_mean_rmse"] = regression_summary(cv.mean_baseline_mps[mask], data.speed_mps[mask])["rmse"]
        return b

    pooled = block(everything)
    rmse = pooled["speed"]["rmse"]
    pooled["improvement_vs_constant"] = 1.0 - rmse / pooled["baseline_constant_rmse"]
    pooled["improvement_vs_mean"] = 1.0 - rmse / pooled["baseline_mean_rmse"]
    return {
        "protocol": cv.protocol,
        "architecture": cv.architecture,
        "folds": int(cv.fold.max()) + 1,
        "fold_sequences": cv.fold_sequences,
        "best_epochs": cv.best_epochs,
        "variance_scales": cv.variance_scales,
        "velocity_variance_scales": cv.velocity_variance_scales,
        "wall_s": round(cv.wall_s, 1),
        "pooled": pooled,
        "by_mode": {str(m): block(data.mode == m) for m in sorted(set(data.mode.tolist()))},
        "by_sequence": {s: block(data.sequence == s) for s in data.sequence_names()},
    }
