"""A CNN speed corrected with the barometer's vertical speed (core: no ROS).

On stairs the speed network calls the stepping walking (horizontal speed about 1.1 m/s against 0.6) and
its vertical speed stays near zero: a 2 s window does not show the climb, the barometer does
(:mod:`deep_speed_ins.barometer`). :class:`BarometerCorrection` is a least-squares correction of the
network's horizontal speed given the barometer's ``|vz|``, fitted on out-of-fold predictions (models that
never saw the windows' sequences) and applied to windows whose ``|vz|`` reaches ``gate_mps``; their
vertical speed is then the barometer's and the total the norm of the two (``models/README.md``, "The
barometer sees the climb").
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from deep_speed_ins.barometer import DEFAULT_LAG_S
from deep_speed_ins.ekf.records import SpeedMeasurement
from deep_speed_ins.errors import ConfigError, DataError

__all__ = ["N_COEFFICIENTS", "BarometerCorrection"]

F64 = NDArray[np.float64]


def _features(horizontal_mps: F64, vertical_mps: F64, climb_mps: F64) -> F64:
    """Regressors of the corrected horizontal speed ``(n, 8)``: the CNN's horizontal and vertical speed,
    the barometer's ``|vz|`` (``climb``), its square, and the CNN's horizontal scaled by the climb."""
    h, v, c = horizontal_mps, vertical_mps, climb_mps
    return np.stack(
        [np.ones_like(c), h, v, c, c**2, h * c, np.minimum(c, 0.1), np.maximum(c - 0.1, 0.0) * h], axis=1
    )


N_COEFFICIENTS = 8


@dataclass(frozen=True)
class BarometerCorrection:
    """A CNN speed corrected with the barometer's vertical speed (module docstring).

    ``coefficients`` (8,) of the horizontal speed's regression (:func:`_features`); ``gate_mps``: the
    smallest ``|vz|`` corrected (below it the window is left as the network gave it); the three
    variances: the correction's out-of-fold mean squared errors on the windows it was fitted on (a
    corrected window's variance is at least these); ``n_fitted``: those windows; ``max_climb_mps``: the
    largest ``|vz|`` among them. A faster climb (a lift after stairs only) enters the regression as
    this one: the fit says nothing beyond it, and its square terms would run away. ``lag_s``: the
    barometer lag of the vertical speeds it was fitted on; apply it to speeds read with the same.
    """

    coefficients: tuple[float, ...]
    gate_mps: float
    horizontal_variance_mps2: float
    speed_variance_mps2: float
    vertical_variance_mps2: float
    n_fitted: int
    max_climb_mps: float
    lag_s: float = DEFAULT_LAG_S

    def __post_init__(self) -> None:
        c = tuple(float(x) for x in self.coefficients)
        if len(c) != N_COEFFICIENTS or not all(math.isfinite(x) for x in c):
            raise ConfigError(f"barometer correction: {N_COEFFICIENTS} finite coefficients needed, got {c}")
        object.__setattr__(self, "coefficients", c)
        names = (
            "gate_mps",
            "horizontal_variance_mps2",
            "speed_variance_mps2",
            "vertical_variance_mps2",
            "max_climb_mps",
        )
        for name in names:
            value = float(getattr(self, name))
            if not (math.isfinite(value) and value > 0.0):
                raise ConfigError(f"barometer correction: {name} must be finite and > 0, got {value}")
        if not (math.isfinite(float(self.lag_s)) and float(self.lag_s) >= 0.0):
            raise ConfigError(f"barometer correction: lag_s must be finite and >= 0, got {self.lag_s}")
        if int(self.n_fitted) < N_COEFFICIENTS:
            raise ConfigError(
                f"barometer correction: fitted on {self.n_fitted} windows, need >= {N_COEFFICIENTS}"
            )

    @classmethod
    def fit(
        cls,
        predicted: F64,
        vertical_speed_mps: F64,
        truth: F64,
        *,
        gate_mps: float = 0.1,
        lag_s: float = DEFAULT_LAG_S,
    ) -> BarometerCorrection:
        """Least squares on the windows whose ``|vz|`` reaches ``gate_mps``.

        ``predicted`` and ``truth`` ``(n, 3)``: total, horizontal and vertical speed, the network's
        out-of-fold predictions (from models that never saw the window's sequence) and the labels;
        ``vertical_speed_mps`` ``(n,)`` the barometer's, NaN where there is none.
        """
        pred = np.asarray(predicted, dtype=np.float64)
        y = np.asarray(truth, dtype=np.float64)
        vz = np.asarray(vertical_speed_mps, dtype=np.float64)
        use = (
            np.isfinite(vz)
            & (np.abs(vz) >= gate_mps)
            & np.isfinite(pred).all(axis=1)
            & np.isfinite(y).all(axis=1)
        )
        n = int(np.count_nonzero(use))
        if n < 10 * N_COEFFICIENTS:
            raise DataError(
                f"barometer correction: {n} windows climb at least {gate_mps} m/s, need {10 * N_COEFFICIENTS}"
            )
        climb = np.abs(vz[use])
        x = _features(pred[use, 1], pred[use, 2], climb)
        w, *_ = np.linalg.lstsq(x, y[use, 1], rcond=None)
        h = np.maximum(x @ w, 0.0)
        s = np.hypot(h, climb)
        return cls(
            coefficients=tuple(float(v) for v in w),
            gate_mps=float(gate_mps),
            horizontal_variance_mps2=float(np.mean((h - y[use, 1]) ** 2)),
            speed_variance_mps2=float(np.mean((s - y[use, 0]) ** 2)),
            vertical_variance_mps2=float(np.mean((climb - y[use, 2]) ** 2)),
            n_fitted=n,
            max_climb_mps=float(np.max(climb)),
            lag_s=float(lag_s),
        )

    def corrected_speeds(self, predicted: F64, vertical_speed_mps: F64) -> F64:
        """Arrays: ``predicted`` ``(n, 3)`` (total, horizontal, vertical) corrected where
        ``|vertical_speed_mps|`` ``(n,)`` reaches the gate (NaN: no barometer, left as given); the same
        rule as :meth:`apply`."""
        out = np.array(predicted, dtype=np.float64, copy=True)
        vz = np.asarray(vertical_speed_mps, dtype=np.float64)
        use = np.isfinite(vz) & (np.abs(vz) >= self.gate_mps)
        climb = np.abs(vz[use])
        x = _features(out[use, 1], out[use, 2], np.minimum(climb, self.max_climb_mps))
        h = np.maximum(x @ np.asarray(self.coefficients), 0.0)
        out[use, 0] = np.hypot(h, climb)
        out[use, 1] = h
        out[use, 2] = climb
        return out

    def apply(self, m: SpeedMeasurement, vertical_speed_mps: float | None) -> SpeedMeasurement:
        """``m`` corrected, or ``m`` itself when there is no barometer speed, it is below the gate, or
        ``m`` has no horizontal and vertical parts. The window velocity ``m`` may carry is kept."""
        if vertical_speed_mps is None or not math.isfinite(vertical_speed_mps):
            return m
        climb = abs(float(vertical_speed_mps))
        if climb < self.gate_mps or m.horizontal_mps is None or m.vertical_mps is None:
            return m
        x = _features(
            np.array([m.horizontal_mps]),
            np.array([m.vertical_mps]),
            np.array([min(climb, self.max_climb_mps)]),
        )
        h = max(float((x @ np.asarray(self.coefficients))[0]), 0.0)
        h_var = max(self.horizontal_variance_mps2, m.horizontal_variance_mps2 or 0.0)
        return replace(
            m,
            speed_mps=math.hypot(h, climb),
            variance_mps2=max(self.speed_variance_mps2, m.variance_mps2),
            horizontal_mps=h,
            horizontal_variance_mps2=h_var,
            vertical_mps=climb,
            vertical_variance_mps2=self.vertical_variance_mps2,
        )

    def as_dict(self) -> dict[str, Any]:
        """JSON-able form (model-file metadata)."""
        return {
            "coefficients": list(self.coefficients),
            "gate_mps": self.gate_mps,
            "horizontal_variance_mps2": self.horizontal_variance_mps2,
            "speed_variance_mps2": self.speed_variance_mps2,
            "vertical_variance_mps2": self.vertical_variance_mps2,
            "n_fitted": self.n_fitted,
            "max_climb_mps": self.max_climb_mps,
            "lag_s": self.lag_s,
        }

    @classmethod
    def from_dict(cls, d: Any) -> BarometerCorrection:
        """The inverse of :meth:`as_dict`; ConfigError (one line) on anything missing or malformed."""
        keys = (
            "coefficients",
            "gate_mps",
            "horizontal_variance_mps2",
            "speed_variance_mps2",
            "vertical_variance_mps2",
            "n_fitted",
            "max_climb_mps",
            "lag_s",
        )
        if not isinstance(d, dict) or any(k not in d for k in keys):
            raise ConfigError(f"barometer correction: needs the keys {', '.join(keys)}")
        try:
            return cls(
                coefficients=tuple(float(v) for v in d["coefficients"]),
                gate_mps=float(d["gate_mps"]),
                horizontal_variance_mps2=float(d["horizontal_variance_mps2"]),
                speed_variance_mps2=float(d["speed_variance_mps2"]),
                vertical_variance_mps2=float(d["vertical_variance_mps2"]),
                n_fitted=int(d["n_fitted"]),
                max_climb_mps=float(d["max_climb_mps"]),
                lag_s=float(d["lag_s"]),
            )
        except (TypeError, ValueError) as err:
            if isinstance(err, ConfigError):
                raise
            raise ConfigError(f"barometer correction: malformed value ({err})") from None
