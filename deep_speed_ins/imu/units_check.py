"""Are the IMU's units what the configuration says? Judged from the first seconds of input.

The commonest phone-bridge mistakes are an accelerometer in g read as m/s^2 (the filter then never
finds a still start: ``|a|`` is 1.0, not 9.81) and a gyro in deg/s read as rad/s. Both are visible in
the data itself:

* **accelerometer**: over the first :data:`ACCEL_CHECK_S` seconds of input (still or not: over any
  two seconds of hand-held motion the mean specific-force magnitude stays within a few percent of
  gravity), the median of ``|a|`` (after the configured ``accel_units`` conversion) is compared with
  ``g``. Within :data:`ACCEL_TOLERANCE_FRACTION`: OK. About 1.0: the input is in g (set
  ``accel_units:=g``); about ``g^2`` with ``accel_units`` g: the input is already m/s^2 (set
  ``accel_units:=mps2``); anything else: the scale is wrong, with the number read.
* **gyro**: over the first :data:`GYRO_CHECK_S` seconds, a hand-held device turns faster than
  :data:`GYRO_DEG_S_SUSPECT_RAD_S` (about 570 deg/s) only for an instant; when more than
  :data:`GYRO_DEG_S_FRACTION` of the samples read above it, the input is in deg/s. A device at rest
  cannot tell the two apart, so the gyro verdict waits for motion, up to the end of the span.

:class:`UnitsCheck` sees every finite sample the stream is offered (saturated ones too, before they are
rejected: a deg/s gyro reads beyond the clip level) until it has judged both, then costs nothing.
It never changes the data: the pipelines and nodes report its findings (diagnostics, log, replay
warnings), and the speed pipeline refuses windows whose gravity is far off on its own
(:data:`deep_speed_ins.pipeline.speed.WINDOW_GRAVITY_FRACTION`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "ACCEL_CHECK_S",
    "ACCEL_TOLERANCE_FRACTION",
    "GYRO_CHECK_S",
    "GYRO_DEG_S_FRACTION",
    "GYRO_DEG_S_SUSPECT_RAD_S",
    "UnitsCheck",
    "UnitsFinding",
    "judge_accel_magnitude",
]

FloatArray = NDArray[np.float64]

ACCEL_CHECK_S: Final = 2.0
"""Seconds of accelerometer input the accelerometer verdict is made from."""
ACCEL_TOLERANCE_FRACTION: Final = 0.15
"""``|median |a| - g|`` up to this fraction of ``g`` is OK (walking reads a few percent above g)."""
_G_READING_BAND: Final = (0.7, 1.3)
"""A median ``|a|`` in this band (in the configured unit's m/s^2) is an accelerometer in g."""
GYRO_CHECK_S: Final = 30.0
"""Seconds of gyro input the gyro verdict may wait for motion."""
GYRO_DEG_S_SUSPECT_RAD_S: Final = 10.0
"""A reading above this (rad/s, about 570 deg/s) is implausible for a hand-held device for long."""
GYRO_DEG_S_FRACTION: Final = 0.05
"""More than this fraction of the checked gyro samples above the suspect level: deg/s."""
_GYRO_MIN_SUSPECT: Final = 20
"""At least this many suspect gyro samples before a deg/s verdict."""


@dataclass(frozen=True)
class UnitsFinding:
    """One verdict: ``ok``, ``code`` (``accel_ok``, ``accel_in_g``, ``accel_already_mps2``,
    ``accel_scale``, ``gyro_ok``, ``gyro_in_deg_s``), a one-line ``message`` and the value read
    (``accel``: median ``|a|`` in m/s^2 after the configured conversion; ``gyro``: the largest
    ``|w|`` in rad/s)."""

    ok: bool
    code: str
    message: str
    value: float


def judge_accel_magnitude(median_mps2: float, gravity_mps2: float, accel_units: str) -> UnitsFinding:
    """The accelerometer verdict for a median ``|a|`` of ``median_mps2`` (after the ``accel_units``
    conversion) against ``gravity_mps2`` (module docstring)."""
    g = float(gravity_mps2)
    r = float(median_mps2)
    if abs(r - g) <= ACCEL_TOLERANCE_FRACTION * g:
        return UnitsFinding(True, "accel_ok", f"accelerometer reads {r:.2f} m/s^2 (gravity {g:.2f}): OK", r)
    lo, hi = _G_READING_BAND
    if accel_units != "g" and lo <= r <= hi:
        return UnitsFinding(
            False,
            "accel_in_g",
            f"accelerometer reads ~{r:.2f} over the first {ACCEL_CHECK_S:g} s where gravity alone is "
            f"{g:.2f} m/s^2: the input is in g; set accel_units:=g",
            r,
        )
    if accel_units == "g" and lo * g * g <= r <= hi * g * g:
        return UnitsFinding(
            False,
            "accel_already_mps2",
            f"accelerometer reads ~{r / g:.2f} g ({r:.1f} m/s^2) over the first {ACCEL_CHECK_S:g} s: the "
            "input is already in m/s^2; set accel_units:=mps2",
            r,
        )
    return UnitsFinding(
        False,
        "accel_scale",
        f"accelerometer reads {r:.3g} m/s^2 over the first {ACCEL_CHECK_S:g} s, far from gravity "
        f"{g:.2f}: check its units and scale (accel_units is {accel_units})",
        r,
    )


class UnitsCheck:
    """Judges the units from the first seconds of offered samples (module docstring).

    Args:
        rate_hz: the nominal input rate (the spans are counted in samples of it).
        gravity_mps2: ``g`` in m/s^2.
        accel_units: the configured accelerometer unit (``mps2`` or ``g``), named in the messages.
    """

    def __init__(self, rate_hz: float, gravity_mps2: float, accel_units: str) -> None:
        self._gravity_mps2 = float(gravity_mps2)
        self._accel_units = accel_units
        self._accel_need = max(1, round(ACCEL_CHECK_S * rate_hz))
        self._gyro_need = max(1, round(GYRO_CHECK_S * rate_hz))
        self._accel_norms: list[FloatArray] = []
        self._accel_seen = 0
        self._gyro_seen = 0
        self._gyro_suspect = 0
        self._gyro_max = 0.0
        self.accel: UnitsFinding | None = None
        """The accelerometer verdict, None until :data:`ACCEL_CHECK_S` of samples were seen."""
        self.gyro: UnitsFinding | None = None
        """The gyro verdict, None until it is decided (motion in deg/s, or the whole span seen)."""

    @property
    def done(self) -> bool:
        """Both verdicts are in: :meth:`offer` does nothing any more."""
        return self.accel is not None and self.gyro is not None

    def problems(self) -> list[UnitsFinding]:
        """The verdicts that are not OK (accelerometer first)."""
        return [f for f in (self.accel, self.gyro) if f is not None and not f.ok]

    def offer(self, gyro_rad_s: FloatArray | None, accel_mps2: FloatArray | None) -> None:
        """Rows ``(n, 3)`` offered to the stream (gyro in rad/s, accel after the unit conversion);
        rows with a non-finite value are skipped."""
        if accel_mps2 is not None and self.accel is None:
            norms = np.linalg.norm(accel_mps2, axis=1)
            norms = norms[np.isfinite(norms)][: self._accel_need - self._accel_seen]
            if norms.shape[0]:
                self._accel_norms.append(norms)
                self._accel_seen += norms.shape[0]
            if self._accel_seen >= self._accel_need:
                median = float(np.median(np.concatenate(self._accel_norms)))
                self._accel_norms = []
                self.accel = judge_accel_magnitude(median, self._gravity_mps2, self._accel_units)
        if gyro_rad_s is not None and self.gyro is None:
            norms = np.linalg.norm(gyro_rad_s, axis=1)
            norms = norms[np.isfinite(norms)][: self._gyro_need - self._gyro_seen]
            if norms.shape[0]:
                self._gyro_seen += norms.shape[0]
                self._gyro_suspect += int(np.count_nonzero(norms > GYRO_DEG_S_SUSPECT_RAD_S))
                self._gyro_max = max(self._gyro_max, float(norms.max()))
            self._judge_gyro()

    def _judge_gyro(self) -> None:
        suspect, seen = self._gyro_suspect, self._gyro_seen
        if suspect >= _GYRO_MIN_SUSPECT and suspect > GYRO_DEG_S_FRACTION * seen:
            peak = self._gyro_max
            self.gyro = UnitsFinding(
                False,
                "gyro_in_deg_s",
                f"gyro reads up to {peak:.0f} 'rad/s' ({suspect} of {seen} samples above "
                f"{GYRO_DEG_S_SUSPECT_RAD_S:g}): the input looks like deg/s; set gyro_units:=deg_s "
                "(ROS REP 103 says rad/s)",
                peak,
            )
        elif seen >= self._gyro_need:
            self.gyro = UnitsFinding(
                True, "gyro_ok", f"gyro reads up to {self._gyro_max:.2f} rad/s: plausible", self._gyro_max
            )
