"""Chi-square quantiles for the filter's Mahalanobis gates (no SciPy in the core)."""

from __future__ import annotations

import math

from deep_speed_ins.errors import ConfigError

__all__ = ["chi2_quantile"]


def _gamma_p(a: float, x: float) -> float:
    """Regularised lower incomplete gamma ``P(a, x)`` (series / Lentz continued fraction)."""
    if x <= 0.0:
        return 0.0
    log_pref = -x + a * math.log(x) - math.lgamma(a)
    if x < a + 1.0:
        term = 1.0 / a
        total = term
        ap = a
        for _ in range(100_000):
            ap += 1.0
            term *= x / ap
            total += term
            if abs(term) < abs(total) * 1e-16:
                break
        return min(1.0, total * math.exp(log_pref))
    tiny = 1e-300
    b = x + 1.0 - a
    c = 1.0 / tiny
    d = 1.0 / b
    h = d
    for i in range(1, 100_000):
        an = -i * (i - a)
        b += 2.0
        d = an * d + b
        d = tiny if abs(d) < tiny else d
        c = b + an / c
        c = tiny if abs(c) < tiny else c
        d = 1.0 / d
        delta = d * c
        h *= delta
        if abs(delta - 1.0) < 1e-16:
            break
    return max(0.0, 1.0 - math.exp(log_pref) * h)


def chi2_quantile(probability: float, dof: int) -> float:
    """Inverse CDF of the chi-square distribution with ``dof`` degrees of freedom (``inf`` for 1)."""
    if not 0.0 <= probability <= 1.0 or dof < 1:
        raise ConfigError(
            f"chi2_quantile needs probability in [0, 1] and dof >= 1, got {probability!r}, {dof!r}"
        )
    if probability == 1.0:
        return math.inf
    if probability == 0.0:
        return 0.0
    a = 0.5 * dof
    lo, hi = 0.0, max(1.0, 2.0 * dof)
    while _gamma_p(a, 0.5 * hi) < probability:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if _gamma_p(a, 0.5 * mid) < probability:
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-13 * hi:
            break
    return 0.5 * (lo + hi)
