"""Error metrics (numpy only): RMSE, MAE, bias, sigma coverage, variance-scale calibration.

All functions take 1-D arrays of equal length ``(n,)`` and ignore nothing silently: non-finite inputs
or mismatched shapes raise ``ValueError``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "GAUSSIAN_COVERAGE_1SIGMA",
    "GAUSSIAN_COVERAGE_2SIGMA",
    "bias",
    "coverage",
    "fit_variance_scale",
    "gaussian_nll",
    "mae",
    "regression_summary",
    "rmse",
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
