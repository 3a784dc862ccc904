"""Error metrics (numpy only): RMSE, MAE, bias, sigma coverage, variance-scale calibration, and
trajectory metrics (path length, position errors, yaw alignment at the start, ATE).

The scalar metrics take 1-D arrays of equal length ``(n,)``, the trajectory metrics positions ``(n, 3)``
(ENU, z up; the yaw is about z). Nothing is ignored silently: non-finite inputs or mismatched shapes
raise ``ValueError``.
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "CALIBRATION_LEVELS",
    "GAUSSIAN_COVERAGE_1SIGMA",
    "GAUSSIAN_COVERAGE_2SIGMA",
    "PathLength",
    "absolute_trajectory_error_m",
    "bias",
    "coverage",
    "coverage_curve",
    "fit_variance_scale",
    "gaussian_nll",
    "mae",
    "path_length_m",
    "position_errors_m",
    "regression_summary",
    "rmse",
    "rotate_yaw",
    "start_yaw_alignment_rad",
]

GAUSSIAN_COVERAGE_1SIGMA = math.erf(1.0 / math.sqrt(2.0))  # 0.6827
GAUSSIAN_COVERAGE_2SIGMA = math.erf(2.0 / math.sqrt(2.0))  # 0.9545


def _pair(predicted: ArrayLike, target: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    p = np.asarray(predicted, dtype=np.float64)
    t = np.asarray(target, dtype=np.float64)
    if p.ndim != 1 or p.shape != t.shape:
        raise ValueError(f"expected two 1-D arrays of equal length, got {p.shape} and {t.shape}")
    if p.size == 0:
        raise ValueError("metrics of an empty set are undefined")
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(t))):
        raise ValueError("metrics inputs must be finite")
    return p, t


def rmse(predicted: ArrayLike, target: ArrayLike) -> float:
    """Root-mean-square error of ``predicted - target``, both ``(n,)``."""
    p, t = _pair(predicted, target)
    return float(np.sqrt(np.mean((p - t) ** 2)))


def mae(predicted: ArrayLike, target: ArrayLike) -> float:
    """Mean absolute error, both ``(n,)``."""
    p, t = _pair(predicted, target)
    return float(np.mean(np.abs(p - t)))


def bias(predicted: ArrayLike, target: ArrayLike) -> float:
    """Mean of ``predicted - target``, both ``(n,)``."""
    p, t = _pair(predicted, target)
    return float(np.mean(p - t))


def _variance(variance: ArrayLike, n: int) -> NDArray[np.float64]:
    v = np.asarray(variance, dtype=np.float64)
    if v.shape != (n,):
        raise ValueError(f"variance must have shape ({n},), got {v.shape}")
    if not np.all(np.isfinite(v)) or np.any(v <= 0.0):
        raise ValueError("variances must be finite and > 0")
    return v


def coverage(predicted: ArrayLike, target: ArrayLike, variance: ArrayLike, k_sigma: float = 1.0) -> float:
    """Share of ``|predicted - target| <= k_sigma * sqrt(variance)``, all ``(n,)``; in ``[0, 1]``."""
    p, t = _pair(predicted, target)
    v = _variance(variance, p.size)
    if not k_sigma > 0.0:
        raise ValueError(f"k_sigma must be > 0, got {k_sigma}")
    return float(np.mean(np.abs(p - t) <= k_sigma * np.sqrt(v)))


CALIBRATION_LEVELS: tuple[float, ...] = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.683, 0.7, 0.8, 0.9, 0.954, 0.99)
"""Nominal levels of :func:`coverage_curve` (0.683 and 0.954: the 1- and 2-sigma intervals)."""


def coverage_curve(
    predicted: ArrayLike, target: ArrayLike, variance: ArrayLike, levels: Sequence[float] = CALIBRATION_LEVELS
) -> list[float]:
    """Calibration curve: for each nominal level ``q`` in ``levels`` (0 < q < 1), the share of errors
    inside the central Gaussian interval of probability ``q``, ``|predicted - target| <= z_q sigma`` with
    ``z_q`` the ``(1 + q) / 2`` quantile of the standard normal. A calibrated model gives ``q`` back."""
    p, t = _pair(predicted, target)
    v = _variance(variance, p.size)
    if not all(0.0 < q < 1.0 for q in levels):
        raise ValueError(f"levels must lie in (0, 1), got {tuple(levels)}")
    ratio = np.abs(p - t) / np.sqrt(v)
    normal = statistics.NormalDist()
    return [float(np.mean(ratio <= normal.inv_cdf(0.5 * (1.0 + q)))) for q in levels]


def gaussian_nll(predicted: ArrayLike, target: ArrayLike, variance: ArrayLike) -> float:
    """Mean Gaussian negative log-likelihood (with the ``log 2 pi`` constant), all ``(n,)``."""
    p, t = _pair(predicted, target)
    v = _variance(variance, p.size)
    return float(np.mean(0.5 * (np.log(2.0 * np.pi * v) + (p - t) ** 2 / v)))


def fit_variance_scale(
    predicted: ArrayLike,
    target: ArrayLike,
    variance: ArrayLike,
    *,
    log10_range: tuple[float, float] = (-2.0, 2.0),
    steps: int = 801,
) -> float:
    """Scale ``s`` so that ``s * variance`` covers the errors like a Gaussian at 1 and 2 sigma.

    Minimises ``(cov1(s) - 0.683)^2 + (cov2(s) - 0.954)^2`` over a log-spaced grid of ``steps``
    values in ``10**log10_range`` (ties: the value closest to 1). Inputs ``(n,)``.
    """
    p, t = _pair(predicted, target)
    v = _variance(variance, p.size)
    z = np.abs(p - t) / np.sqrt(v)  # (n,)
    z_sorted = np.sort(z)
    scales = np.logspace(log10_range[0], log10_range[1], steps)
    sigma = np.sqrt(scales)
    cov1 = np.searchsorted(z_sorted, sigma, side="right") / z.size
    cov2 = np.searchsorted(z_sorted, 2.0 * sigma, side="right") / z.size
    cost = (cov1 - GAUSSIAN_COVERAGE_1SIGMA) ** 2 + (cov2 - GAUSSIAN_COVERAGE_2SIGMA) ** 2
    best = np.flatnonzero(cost <= cost.min() + 1e-12)
    return float(scales[best[np.argmin(np.abs(np.log(scales[best])))]])


def regression_summary(
    predicted: ArrayLike,
    target: ArrayLike,
    variance: ArrayLike | None = None,
    *,
    k_sigmas: Sequence[float] = (1.0, 2.0),
) -> dict[str, float]:
    """``{"n", "rmse", "mae", "bias"}`` plus ``coverage_<k>sigma`` and ``nll`` when ``variance`` is given."""
    p, t = _pair(predicted, target)
    out = {"n": float(p.size), "rmse": rmse(p, t), "mae": mae(p, t), "bias": bias(p, t)}
    if variance is not None:
        for k in k_sigmas:
            out[f"coverage_{k:g}sigma"] = coverage(p, t, variance, k)
        out["nll"] = gaussian_nll(p, t, variance)
    return out


# ------------------------------------------------------------------------------- trajectory metrics


def _positions(name: str, value: ArrayLike) -> NDArray[np.float64]:
    p = np.asarray(value, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] == 0:
        raise ValueError(f"{name} must have shape (n, 3) with n >= 1, got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{name} must be finite")
    return p


def _trajectory_pair(
    estimated: ArrayLike, truth: ArrayLike
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    e = _positions("estimated", estimated)
    t = _positions("truth", truth)
    if e.shape != t.shape:
        raise ValueError(f"estimated and truth positions differ in shape: {e.shape} and {t.shape}")
    return e, t


def path_length_m(position_m: ArrayLike) -> float:
    """Distance travelled along positions ``(n, 3)``: the sum of the step lengths (m)."""
    p = _positions("position_m", position_m)
    return float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1)))


class PathLength:
    """The path length of positions that arrive in batches (a bag read a chunk at a time).

    :func:`path_length_m` of each run of increasing stamps, summed: a step to a stamp that is not after
    the one before (the clock reset of a looped bag, a duplicate) is not travel. Rows with a non-finite
    position are left out of the path and counted in ``non_finite``. ``length_m`` is the total so far.
    """

    def __init__(self) -> None:
        self.length_m = 0.0
        self.non_finite = 0
        self._last_t_ns = 0
        self._last_p: NDArray[np.float64] | None = None

    def add(self, t_ns: ArrayLike, position_m: ArrayLike) -> None:
        """Append positions ``(n, 3)`` at stamps ``t_ns`` ``(n,)`` (integer nanoseconds)."""
        t = np.asarray(t_ns, dtype=np.int64).reshape(-1)
        p = np.asarray(position_m, dtype=np.float64)
        if p.shape != (t.shape[0], 3):
            raise ValueError(
                f"position_m must have shape ({t.shape[0]}, 3) for {t.shape[0]} stamps, got {p.shape}"
            )
        finite = np.all(np.isfinite(p), axis=1)
        self.non_finite += int(np.count_nonzero(~finite))
        t, p = t[finite], p[finite]
        if t.shape[0] == 0:
            return
        if self._last_p is not None:
            t = np.concatenate(([self._last_t_ns], t))
            p = np.vstack((self._last_p, p))
        for run in np.split(p, np.flatnonzero(np.diff(t) <= 0) + 1):
            self.length_m += path_length_m(run)
        self._last_t_ns = int(t[-1])
        self._last_p = p[-1].copy()


def position_errors_m(estimated: ArrayLike, truth: ArrayLike) -> NDArray[np.float64]:
    """Euclidean 3-D position errors ``(n,)`` between ``estimated`` and ``truth`` ``(n, 3)``."""
    e, t = _trajectory_pair(estimated, truth)
    out: NDArray[np.float64] = np.linalg.norm(e - t, axis=1)
    return out


def rotate_yaw(
    position_m: ArrayLike, yaw_rad: float, origin_m: ArrayLike | None = None
) -> NDArray[np.float64]:
    """Positions ``(n, 3)`` rotated by ``yaw_rad`` about the vertical through ``origin_m`` ``(3,)``
    (default: the first position)."""
    p = _positions("position_m", position_m)
    o = p[0] if origin_m is None else np.asarray(origin_m, dtype=np.float64).reshape(3)
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    d = p - o
    out = np.empty_like(p)
    out[:, 0] = o[0] + c * d[:, 0] - s * d[:, 1]
    out[:, 1] = o[1] + s * d[:, 0] + c * d[:, 1]
    out[:, 2] = p[:, 2]
    return out


def start_yaw_alignment_rad(estimated: ArrayLike, truth: ArrayLike, distance_m: float) -> float:
    """Yaw (rad) that best rotates the start of ``estimated`` onto ``truth`` (both ``(n, 3)``).

    Uses the samples up to where the truth has first moved ``distance_m`` horizontally from its start
    (all samples when it never does): the least-squares rotation about the vertical through the first
    points of the horizontal displacements from the start, ``atan2(sum(e x t), sum(e . t))``. Returns
    0.0 when the estimate did not move horizontally there.
    """
    e, t = _trajectory_pair(estimated, truth)
    if not (math.isfinite(distance_m) and distance_m > 0.0):
        raise ValueError(f"distance_m must be finite and > 0, got {distance_m}")
    de = e[:, :2] - e[0, :2]
    dt = t[:, :2] - t[0, :2]
    far = np.flatnonzero(np.linalg.norm(dt, axis=1) >= distance_m)
    end = int(far[0]) + 1 if far.size else e.shape[0]
    cross = float(np.sum(de[:end, 0] * dt[:end, 1] - de[:end, 1] * dt[:end, 0]))
    dot = float(np.sum(de[:end, 0] * dt[:end, 0] + de[:end, 1] * dt[:end, 1]))
    if cross == 0.0 and dot == 0.0:
        return 0.0
    return math.atan2(cross, dot)


def absolute_trajectory_error_m(
    estimated: ArrayLike, truth: ArrayLike, *, align_yaw_distance_m: float | None = None
) -> float:
    """ATE: RMSE (m) of the 3-D position error after aligning the start, positions ``(n, 3)``.

    The translation is aligned at the first sample (the estimate is shifted so that it starts at the
    truth's start). With ``align_yaw_distance_m`` the estimate is also rotated about the vertical by
    :func:`start_yaw_alignment_rad` over the first that many metres of travel; without it, no rotation.
    There is deliberately no best fit over the whole trajectory: it would hide the heading drift.
    """
    e, t = _trajectory_pair(estimated, truth)
    shifted = e - e[0] + t[0]
    if align_yaw_distance_m is not None:
        shifted = rotate_yaw(shifted, start_yaw_alignment_rad(shifted, t, align_yaw_distance_m))
    return float(np.sqrt(np.mean(np.sum((shifted - t) ** 2, axis=1))))
