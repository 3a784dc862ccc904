"""The phone barometer's vertical speed, and the correction of a CNN speed it allows (core: no ROS).

A 2 s IMU window does not show a climb: the mean vertical velocity over the window is the integration
constant the accelerometer cannot see, so on stairs the speed network calls the stepping walking
(horizontal speed about 1.1 m/s against 0.6) and its vertical speed stays near zero. A phone's barometer
measures the climb directly: on the ADVIO recordings its window vertical speed is within 0.06 m/s RMS
of the ARKit label on stairs (``models/README.md``, "The barometer sees the climb").

* :func:`altitude_m`: pressure -> altitude above a reference pressure, the standard atmosphere's
  troposphere (only differences are used, so the reference and the weather cancel within a window).
* :class:`BarometerTrack`: pressure samples in stamp order -> the vertical speed over a window
  ``(h(t_end - lag) - h(t_start - lag)) / W``. Phones filter their pressure (ADVIO's iPhone: the best
  match to ARKit is 1 s late), hence the lag.
* :class:`BarometerCorrection`: a least-squares correction of the CNN's horizontal speed given the
  barometer's ``|vz|``, fitted on out-of-fold predictions, applied to windows whose ``|vz|`` reaches
  ``gate_mps``; the vertical speed is then the barometer's and the total their norm.

Bad input never raises here: :meth:`BarometerTrack.push` refuses and counts non-finite values,
pressures outside 30-110 kPa (a wrong unit: hPa or kPa given as Pa) and stamps that do not increase.
"""

from __future__ import annotations

import bisect
import math
from collections import deque
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from deep_speed_ins.ekf.records import SpeedMeasurement
from deep_speed_ins.errors import ConfigError, DataError

__all__ = [
    "PRESSURE_RANGE_PA",
    "BarometerCorrection",
    "BarometerTrack",
    "altitude_m",
]

F64 = NDArray[np.float64]

PRESSURE_RANGE_PA = (30_000.0, 110_000.0)
"""Pressures accepted (Pa): from above Everest to below the Dead Sea; anything else is a unit error."""

_ISA_EXPONENT = 1.0 / 5.255  # the troposphere's barometric formula, h = 44330 m (1 - (p / p0)^(1/5.255))
_ISA_SCALE_M = 44_330.0


def altitude_m(pressure_pa: ArrayLike, reference_pa: float) -> F64:
    """Altitude (m) above the level of ``reference_pa``: ``44330 (1 - (p / p_ref)^(1 / 5.255))``."""
    p = np.asarray(pressure_pa, dtype=np.float64)
    return np.asarray(_ISA_SCALE_M * (1.0 - (p / float(reference_pa)) ** _ISA_EXPONENT), dtype=np.float64)


class BarometerTrack:
    """Pressure samples of one barometer, oldest first, kept for ``keep_s``; see the module docstring.

    Args:
        lag_s: how late the pressure is against the IMU (the window is read ``lag_s`` earlier).
        max_gap_s: the longest interval between two samples that is interpolated across.
        keep_s: how much history is kept (windows further back get no vertical speed).
    """

    def __init__(self, *, lag_s: float = 1.0, max_gap_s: float = 3.0, keep_s: float = 30.0) -> None:
        for name, value in (("lag_s", lag_s), ("max_gap_s", max_gap_s), ("keep_s", keep_s)):
            if not (math.isfinite(value) and value >= 0.0):
                raise ConfigError(f"BarometerTrack: {name} must be finite and >= 0, got {value}")
        if max_gap_s <= 0.0 or keep_s <= max_gap_s:
            raise ConfigError(f"BarometerTrack: need 0 < max_gap_s < keep_s, got {max_gap_s}, {keep_s}")
        self.lag_ns = round(lag_s * 1e9)
        self._max_gap_ns = round(max_gap_s * 1e9)
        self._keep_ns = round(keep_s * 1e9)
        self._t: deque[int] = deque()
        self._h: deque[float] = deque()
        self.reference_pa: float | None = None
        self.counters = {
            "accepted": 0,
            "rejected_non_finite": 0,
            "rejected_out_of_range": 0,
            "rejected_out_of_order": 0,
        }

    def push(self, t_ns: int, pressure_pa: float) -> bool:
        """Offer one sample; False (and counted) when refused."""
        p = float(pressure_pa)
        if not math.isfinite(p):
            self.counters["rejected_non_finite"] += 1
            return False
        if not PRESSURE_RANGE_PA[0] <= p <= PRESSURE_RANGE_PA[1]:
            self.counters["rejected_out_of_range"] += 1
            return False
        t = int(t_ns)
        if self._t and t <= self._t[-1]:
            self.counters["rejected_out_of_order"] += 1
            return False
        if self.reference_pa is None:
            self.reference_pa = p
        self._t.append(t)
        self._h.append(float(altitude_m(p, self.reference_pa)))
        while self._t and self._t[0] < t - self._keep_ns:
            self._t.popleft()
            self._h.popleft()
        self.counters["accepted"] += 1
        return True

    def _altitude_at(self, t: int) -> float | None:
        ts = self._t
        k = bisect.bisect_left(ts, t)
        if k < len(ts) and ts[k] == t:
            return self._h[k]
        if k == 0 or k == len(ts) or ts[k] - ts[k - 1] > self._max_gap_ns:
            return None
        w = (t - ts[k - 1]) / (ts[k] - ts[k - 1])
        return (1.0 - w) * self._h[k - 1] + w * self._h[k]

    def vertical_speed_mps(self, t_start_ns: int, t_end_ns: int) -> float | None:
        """Signed vertical speed (m/s, up positive) over ``(t_start, t_end]`` read ``lag_s`` earlier, or
        None where the samples do not cover both ends (before the first, after the last, across a gap
        longer than ``max_gap_s``)."""
        if t_end_ns <= t_start_ns:
            raise DataError(
                f"vertical_speed_mps: the window must end after it starts, got {t_start_ns}, {t_end_ns}"
            )
        h0 = self._altitude_at(int(t_start_ns) - self.lag_ns)
        h1 = self._altitude_at(int(t_end_ns) - self.lag_ns)
        if h0 is None or h1 is None:
            return None
        return (h1 - h0) / ((int(t_end_ns) - int(t_start_ns)) / 1e9)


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
    corrected window's variance is at least these); ``n_fitted``: those windows.
    """

    coefficients: tuple[float, ...]
    gate_mps: float
    horizontal_variance_mps2: float
    speed_variance_mps2: float
    vertical_variance_mps2: float
    n_fitted: int

    def __post_init__(self) -> None:
        c = tuple(float(x) for x in self.coefficients)
        if len(c) != N_COEFFICIENTS or not all(math.isfinite(x) for x in c):
            raise ConfigError(f"barometer correction: {N_COEFFICIENTS} finite coefficients needed, got {c}")
        object.__setattr__(self, "coefficients", c)
        for name in ("gate_mps", "horizontal_variance_mps2", "speed_variance_mps2", "vertical_variance_mps2"):
            value = float(getattr(self, name))
            if not (math.isfinite(value) and value > 0.0):
                raise ConfigError(f"barometer correction: {name} must be finite and > 0, got {value}")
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
        )

    def apply(self, m: SpeedMeasurement, vertical_speed_mps: float | None) -> SpeedMeasurement:
        """``m`` corrected, or ``m`` itself when there is no barometer speed, it is below the gate, or
        ``m`` has no horizontal and vertical parts. The window velocity ``m`` may carry is kept."""
        if vertical_speed_mps is None or not math.isfinite(vertical_speed_mps):
            return m
        climb = abs(float(vertical_speed_mps))
        if climb < self.gate_mps or m.horizontal_mps is None or m.vertical_mps is None:
            return m
        x = _features(np.array([m.horizontal_mps]), np.array([m.vertical_mps]), np.array([climb]))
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
            )
        except (TypeError, ValueError) as err:
            if isinstance(err, ConfigError):
                raise
            raise ConfigError(f"barometer correction: malformed value ({err})") from None
