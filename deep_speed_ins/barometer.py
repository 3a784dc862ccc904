"""The phone barometer: pressure samples -> the vertical speed over a window (core: no ROS, numpy only).

A 2 s IMU window does not show a climb: the mean vertical velocity over the window is the integration
constant the accelerometer cannot see, so on stairs the speed network calls the stepping walking
(horizontal speed about 1.1 m/s against 0.6) and its vertical speed stays near zero. A phone's barometer
measures the climb directly: on the ADVIO recordings its window vertical speed is within 0.06 m/s RMS
of the ARKit label on stairs (``models/README.md``, "The barometer sees the climb").

* :func:`altitude_m`: pressure -> altitude above a reference pressure, the standard atmosphere's
  troposphere (only differences are used, so the reference and the weather cancel within a window).
* :class:`BarometerTrack`: pressure samples in stamp order -> the vertical speed over a window. Phones
  filter their pressure: a reading stamped ``t`` describes the altitude at about ``t - lag`` (ADVIO's
  iPhone: ``lag`` about 1 s, the best match to ARKit), so the window ``(t_start, t_end]`` is read at
  ``(t_start + lag, t_end + lag]``: the slope between the newest readings at or before its two ends.
  A live consumer therefore has a window's vertical speed only ``lag`` after the window ends;
  ``lag_s = 0`` (the default) reads it at once, from readings that are late.

What the speed model makes of it: :mod:`deep_speed_ins.speed.barometer_correction`.

Bad input never raises here: :meth:`BarometerTrack.push` refuses and counts non-finite values,
pressures outside 30-110 kPa (a wrong unit: hPa or kPa given as Pa) and stamps that do not increase.
"""

from __future__ import annotations

import bisect
import math
from collections import deque

import numpy as np
from numpy.typing import ArrayLike, NDArray

from deep_speed_ins.errors import ConfigError, DataError

__all__ = ["DEFAULT_LAG_S", "PRESSURE_RANGE_PA", "BarometerTrack", "altitude_m"]

F64 = NDArray[np.float64]

DEFAULT_LAG_S = 0.0
"""The lag the package reads barometers with: none, so that a window's vertical speed exists as soon as
the window ends, live and offline alike (measured with interpolated readings on ADVIO's stairs,
advio-13: 0.033 against 0.029 m/s RMS with the best lag, 1 s)."""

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
        lag_s: how late the pressure is against the IMU (the window is read ``lag_s`` later).
        max_gap_s: the longest interval between two samples that is interpolated across.
        keep_s: how much history is kept (windows further back get no vertical speed).
    """

    def __init__(self, *, lag_s: float = DEFAULT_LAG_S, max_gap_s: float = 3.0, keep_s: float = 30.0) -> None:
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

    @property
    def newest_ns(self) -> int | None:
        """Stamp of the newest reading kept, None before the first."""
        return self._t[-1] if self._t else None

    def _held(self, t: int) -> int | None:
        """Index of the newest reading at or before ``t`` (what a live consumer has at ``t``, whatever
        arrives later), None when there is none or it is older than ``max_gap_s``."""
        ts = self._t
        k = bisect.bisect_right(ts, t) - 1
        if k < 0 or t - ts[k] > self._max_gap_ns:
            return None
        return k

    def vertical_speed_mps(self, t_start_ns: int, t_end_ns: int) -> float | None:
        """Signed vertical speed (m/s, up positive) over ``(t_start, t_end]``: the slope between the
        readings held at ``t_start + lag`` and at ``t_end + lag`` (the newest at or before each), or
        None where either has no reading (none yet, or the newest older than ``max_gap_s``) or both are
        the same one. Holding the newest reading, rather than interpolating to a later one, makes the
        answer the same live and offline."""
        if t_end_ns <= t_start_ns:
            raise DataError(
                f"vertical_speed_mps: the window must end after it starts, got {t_start_ns}, {t_end_ns}"
            )
        k0 = self._held(int(t_start_ns) + self.lag_ns)
        k1 = self._held(int(t_end_ns) + self.lag_ns)
        if k0 is None or k1 is None or k1 == k0:
            return None
        return (self._h[k1] - self._h[k0]) / ((self._t[k1] - self._t[k0]) / 1e9)
