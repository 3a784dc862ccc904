"""Gait statistics of 2 s IMU windows that do not depend on how the device is held (numpy only).

The speed CNN regresses speed from exactly these signals, so a simulator whose walks show the same
statistics as real recordings is in the model's domain. Every statistic is invariant to a constant
rotation of the device frame (they use only norms and the gravity-aligned decomposition):

* ``step_frequency_hz``: the dominant frequency of ``|f| - mean|f|`` in :data:`STEP_BAND_HZ`, from a
  Hann-windowed, zero-padded spectrum refined by parabolic interpolation of the log amplitude. Like
  every spectral cadence estimate it can pick the second harmonic in a window where that dominates
  (slow steps, strong impacts); per-mode medians are robust to such windows.
* ``accel_norm_rms_mps2``: RMS of ``|f| - mean|f|`` (the mean, not 9.81, so a scale error of the
  accelerometer does not count as motion); ``accel_norm_p05_mps2`` / ``accel_norm_p95_mps2``: its 5th
  and 95th percentiles (impact shape: heel strikes give a long positive tail).
* ``gyro_rms_rad_s``: RMS of ``|w|``.
* ``vertical_accel_rms_mps2`` / ``horizontal_accel_rms_mps2``: RMS of the specific force along and
  across the gravity direction. Gravity is estimated by low-pass filtering: the window mean of ``f``
  (a 2 s boxcar), whose direction is the vertical; ``vertical_horizontal_ratio`` is their ratio.
* ``harmonic_ratio``: spectral amplitude of ``|f|`` at twice the step frequency over that at the step
  frequency (0 for a pure sinusoid); ``step_power_fraction``: the share of the 0.5-8 Hz power of
  ``|f|`` within +-0.5 Hz of the step frequency and its second harmonic (how periodic the gait is;
  a pure tone gives about 0.92, the Hann main lobe of a 2 s window being +-1 Hz wide).
* ``horizontal_speed_mps`` / ``vertical_speed_mps``: the reference window speeds (labels, not IMU).

:func:`window_statistics` computes them per window; :func:`mode_statistics` summarises them per motion
mode (median and quartiles, :class:`ModeGaitStats`). :func:`frame_windows` cuts a uniform stream with a
per-sample mode label into windows whose samples all share one mode; :func:`pure_window_mask` does the
same for windows that only carry the mode at their midpoint (``deep_speed_ins.data.datasets.WindowSet``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
from numpy.typing import NDArray

from deep_speed_ins.errors import ConfigError

__all__ = [
    "HARMONIC_HALF_WIDTH_HZ",
    "POWER_BAND_HZ",
    "STATISTIC_NAMES",
    "STEP_BAND_HZ",
    "ModeGaitStats",
    "Quartiles",
    "WindowStatistics",
    "frame_windows",
    "mode_statistics",
    "pure_window_mask",
    "window_statistics",
]

FloatArray = NDArray[np.float64]

STEP_BAND_HZ: tuple[float, float] = (1.0, 3.0)
"""Band searched for the step frequency (human walking and stair cadence)."""
POWER_BAND_HZ: tuple[float, float] = (0.5, 8.0)
"""Band over which ``step_power_fraction`` normalises."""
HARMONIC_HALF_WIDTH_HZ = 0.5
"""Half width of the bands around the step frequency and its harmonic in ``step_power_fraction``."""
_FFT_SAMPLES = 1024
_MIN_WINDOW_SAMPLES = 32


@dataclass(frozen=True, eq=False)
class WindowStatistics:
    """Per-window statistics, each ``(B,)`` float64 (module docstring for the definitions)."""

    step_frequency_hz: FloatArray
    accel_norm_rms_mps2: FloatArray
    accel_norm_p05_mps2: FloatArray
    accel_norm_p95_mps2: FloatArray
    gyro_rms_rad_s: FloatArray
    vertical_accel_rms_mps2: FloatArray
    horizontal_accel_rms_mps2: FloatArray
    vertical_horizontal_ratio: FloatArray
    harmonic_ratio: FloatArray
    step_power_fraction: FloatArray
    horizontal_speed_mps: FloatArray
    vertical_speed_mps: FloatArray

    def __post_init__(self) -> None:
        sizes = {getattr(self, f.name).shape for f in fields(self)}
        if len(sizes) != 1 or len(next(iter(sizes))) != 1:
            raise ConfigError(f"WindowStatistics arrays must all have one shape (B,), got {sorted(sizes)}")

    def __len__(self) -> int:
        return int(self.step_frequency_hz.shape[0])

    def subset(self, index: NDArray[Any]) -> WindowStatistics:
        """The windows selected by an integer or boolean ``index``."""
        return WindowStatistics(**{f.name: getattr(self, f.name)[index] for f in fields(self)})


STATISTIC_NAMES: tuple[str, ...] = tuple(f.name for f in fields(WindowStatistics))
"""Names of the statistics, in table order."""


@dataclass(frozen=True)
class Quartiles:
    """Median and inter-quartile range of one statistic over a mode's windows."""

    median: float
    q25: float
    q75: float

    def __post_init__(self) -> None:
        if not (self.q25 <= self.median <= self.q75) and not math.isnan(self.median):
            raise ConfigError(
                f"Quartiles need q25 <= median <= q75, got {self.q25}, {self.median}, {self.q75}"
            )

    @property
    def iqr(self) -> float:
        """``q75 - q25``."""
        return self.q75 - self.q25

    def contains(self, value: float) -> bool:
        """Whether ``value`` lies within ``[q25, q75]``."""
        return self.q25 <= value <= self.q75

    @classmethod
    def of(cls, values: FloatArray) -> Quartiles:
        """Quartiles of ``values`` ``(k,)`` (NaN when empty)."""
        if values.size == 0:
            return cls(math.nan, math.nan, math.nan)
        q25, med, q75 = np.percentile(values, [25.0, 50.0, 75.0])
        return cls(float(med), float(q25), float(q75))


@dataclass(frozen=True)
class ModeGaitStats:
    """Summary of every statistic of :data:`STATISTIC_NAMES` over the windows of one motion mode."""

    mode: str
    n_windows: int
    step_frequency_hz: Quartiles
    accel_norm_rms_mps2: Quartiles
    accel_norm_p05_mps2: Quartiles
    accel_norm_p95_mps2: Quartiles
    gyro_rms_rad_s: Quartiles
    vertical_accel_rms_mps2: Quartiles
    horizontal_accel_rms_mps2: Quartiles
    vertical_horizontal_ratio: Quartiles
    harmonic_ratio: Quartiles
    step_power_fraction: Quartiles
    horizontal_speed_mps: Quartiles
    vertical_speed_mps: Quartiles

    def __post_init__(self) -> None:
        if not isinstance(self.n_windows, int) or self.n_windows < 0:
            raise ConfigError(f"ModeGaitStats.n_windows must be an int >= 0, got {self.n_windows!r}")

    def get(self, name: str) -> Quartiles:
        """The quartiles of statistic ``name`` (one of :data:`STATISTIC_NAMES`)."""
        if name not in STATISTIC_NAMES:
            raise ConfigError(
                f"unknown gait statistic {name!r}; expected one of {', '.join(STATISTIC_NAMES)}"
            )
        value: Quartiles = getattr(self, name)
        return value

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready ``{"mode", "n_windows", name: {"median", "q25", "q75"}}``."""
        out: dict[str, Any] = {"mode": self.mode, "n_windows": self.n_windows}
        for name in STATISTIC_NAMES:
            q = self.get(name)
            out[name] = {"median": q.median, "q25": q.q25, "q75": q.q75}
        return out


def _check_windows(windows: NDArray[Any], rate_hz: float) -> tuple[FloatArray, FloatArray]:
    arr = np.asarray(windows, dtype=np.float64)
    if arr.ndim != 3 or arr.shape[2] != 6 or arr.shape[1] < _MIN_WINDOW_SAMPLES:
        raise ConfigError(
            f"windows must be (B, N >= {_MIN_WINDOW_SAMPLES}, 6) [gx gy gz ax ay az], got {arr.shape}"
        )
    if not (math.isfinite(rate_hz) and rate_hz > 2.0 * STEP_BAND_HZ[1] * 2.0):
        raise ConfigError(f"rate_hz must be finite and > {4.0 * STEP_BAND_HZ[1]:g} Hz, got {rate_hz!r}")
    if not np.all(np.isfinite(arr)):
        raise ConfigError("windows contain non-finite values")
    return arr[:, :, :3], arr[:, :, 3:]


def _parabolic_peak(log_amp: FloatArray, idx: NDArray[np.int64]) -> FloatArray:
    """Sub-bin offset of the peaks at ``idx`` ``(B,)`` from a parabola through three log amplitudes."""
    rows = np.arange(log_amp.shape[0])
    a, b, c = log_amp[rows, idx - 1], log_amp[rows, idx], log_amp[rows, idx + 1]
    den = a - 2.0 * b + c
    with np.errstate(divide="ignore", invalid="ignore"):
        off = np.where(den < 0.0, 0.5 * (a - c) / den, 0.0)
    return np.asarray(np.clip(off, -0.5, 0.5), dtype=np.float64)


def window_statistics(
    windows: NDArray[Any],
    rate_hz: float,
    horizontal_speed_mps: NDArray[Any] | None = None,
    vertical_speed_mps: NDArray[Any] | None = None,
) -> WindowStatistics:
    """Statistics of each window ``(B, N, 6)`` ``[gx gy gz ax ay az]`` (rad/s; m/s^2 with gravity).

    ``horizontal_speed_mps`` / ``vertical_speed_mps`` ``(B,)`` are the reference window speeds, carried
    along (NaN when not given). Raises ConfigError for bad shapes, a rate too low for the step band,
    or non-finite values.
    """
    gyro, accel = _check_windows(windows, rate_hz)
    b, n = accel.shape[0], accel.shape[1]

    def speeds(values: NDArray[Any] | None, name: str) -> FloatArray:
        if values is None:
            return np.full(b, math.nan)
        out = np.asarray(values, dtype=np.float64).reshape(-1)
        if out.shape != (b,):
            raise ConfigError(f"{name} must have shape ({b},), got {np.shape(values)}")
        return out

    h_speed = speeds(horizontal_speed_mps, "horizontal_speed_mps")
    v_speed = speeds(vertical_speed_mps, "vertical_speed_mps")

    norm = np.linalg.norm(accel, axis=2)
    dyn = norm - norm.mean(axis=1, keepdims=True)
    rms = np.sqrt(np.mean(dyn**2, axis=1))
    p05, p95 = np.percentile(dyn, [5.0, 95.0], axis=1)
    gyro_rms = np.sqrt(np.mean(np.sum(gyro**2, axis=2), axis=1))

    g_hat = accel.mean(axis=1)
    g_norm = np.linalg.norm(g_hat, axis=1)
    up = g_hat / np.maximum(g_norm, 1e-9)[:, None]
    vert = np.einsum("bnk,bk->bn", accel, up)
    v_dyn = vert - vert.mean(axis=1, keepdims=True)
    horiz = accel - vert[:, :, None] * up[:, None, :]
    v_rms = np.sqrt(np.mean(v_dyn**2, axis=1))
    h_rms = np.sqrt(np.mean(np.sum(horiz**2, axis=2), axis=1))
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(h_rms > 0.0, v_rms / h_rms, math.nan)

    n_fft = max(_FFT_SAMPLES, 1 << (n - 1).bit_length())
    spec = np.abs(np.fft.rfft(dyn * np.hanning(n)[None, :], n=n_fft, axis=1))
    freqs = np.fft.rfftfreq(n_fft, 1.0 / rate_hz)
    df = float(freqs[1])
    band = np.flatnonzero((freqs >= STEP_BAND_HZ[0]) & (freqs <= STEP_BAND_HZ[1]))
    idx = band[0] + np.argmax(spec[:, band], axis=1)
    log_amp = np.log(np.maximum(spec, 1e-300))
    step_hz = (idx + _parabolic_peak(log_amp, idx)) * df

    def amplitude_at(f_hz: FloatArray) -> FloatArray:
        k = np.clip(np.round(f_hz / df).astype(np.int64), 0, freqs.size - 1)
        return np.asarray(spec[np.arange(b), k], dtype=np.float64)

    with np.errstate(divide="ignore", invalid="ignore"):
        harmonic = np.where(rms > 0.0, amplitude_at(2.0 * step_hz) / amplitude_at(step_hz), math.nan)
    power = spec**2
    in_band = (freqs >= POWER_BAND_HZ[0]) & (freqs <= POWER_BAND_HZ[1])
    near = (np.abs(freqs[None, :] - step_hz[:, None]) <= HARMONIC_HALF_WIDTH_HZ) | (
        np.abs(freqs[None, :] - 2.0 * step_hz[:, None]) <= HARMONIC_HALF_WIDTH_HZ
    )
    total = np.sum(power * in_band[None, :], axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        fraction = np.where(total > 0.0, np.sum(power * (near & in_band[None, :]), axis=1) / total, math.nan)

    return WindowStatistics(
        step_frequency_hz=np.asarray(step_hz, dtype=np.float64),
        accel_norm_rms_mps2=rms,
        accel_norm_p05_mps2=np.asarray(p05, dtype=np.float64),
        accel_norm_p95_mps2=np.asarray(p95, dtype=np.float64),
        gyro_rms_rad_s=gyro_rms,
        vertical_accel_rms_mps2=v_rms,
        horizontal_accel_rms_mps2=h_rms,
        vertical_horizontal_ratio=np.asarray(ratio, dtype=np.float64),
        harmonic_ratio=np.asarray(harmonic, dtype=np.float64),
        step_power_fraction=np.asarray(fraction, dtype=np.float64),
        horizontal_speed_mps=h_speed,
        vertical_speed_mps=v_speed,
    )


def mode_statistics(
    stats: WindowStatistics, modes: NDArray[Any] | Sequence[str], *, only: Sequence[str] | None = None
) -> dict[str, ModeGaitStats]:
    """Per-mode summaries of ``stats`` given each window's mode ``(B,)`` (str).

    ``only`` restricts (and orders) the modes reported; a mode without windows gets ``n_windows = 0``
    and NaN quartiles. NaN values of a statistic are left out of its quartiles.
    """
    labels = np.asarray(modes).astype(str)
    if labels.shape != (len(stats),):
        raise ConfigError(f"modes must have shape ({len(stats)},), got {labels.shape}")
    names = list(only) if only is not None else sorted(set(labels.tolist()))
    out: dict[str, ModeGaitStats] = {}
    for mode in names:
        sel = stats.subset(labels == mode)
        quart: dict[str, Quartiles] = {}
        for name in STATISTIC_NAMES:
            values = getattr(sel, name)
            quart[name] = Quartiles.of(values[np.isfinite(values)])
        out[mode] = ModeGaitStats(mode=mode, n_windows=len(sel), **quart)
    return out


def frame_windows(
    gyro_rad_s: NDArray[Any],
    accel_mps2: NDArray[Any],
    mode: NDArray[Any],
    window_samples: int,
    hop_samples: int,
) -> tuple[FloatArray, NDArray[np.int64], NDArray[np.int64]]:
    """Cut a uniform stream ``(n, 3)`` + ``(n, 3)`` with per-sample ``mode`` ``(n,)`` into windows.

    Returns ``windows`` ``(B, window_samples, 6)``, the index of each window's last sample ``(B,)``
    and its mode ``(B,)``; only windows whose samples all carry one mode are kept.
    """
    g = np.asarray(gyro_rad_s, dtype=np.float64)
    a = np.asarray(accel_mps2, dtype=np.float64)
    m = np.asarray(mode)
    if g.ndim != 2 or g.shape[1] != 3 or a.shape != g.shape or m.shape != (g.shape[0],):
        raise ConfigError(f"need gyro and accel (n, 3) and mode (n,), got {g.shape}, {a.shape}, {m.shape}")
    if window_samples < _MIN_WINDOW_SAMPLES or hop_samples < 1:
        raise ConfigError(f"window_samples must be >= {_MIN_WINDOW_SAMPLES} and hop_samples >= 1")
    n = g.shape[0]
    ends = np.arange(window_samples - 1, n, hop_samples, dtype=np.int64)
    if ends.size == 0:
        return np.zeros((0, window_samples, 6)), ends, np.zeros(0, dtype=np.int64)
    change = np.concatenate([[0], np.cumsum(m[1:] != m[:-1])])
    pure = change[ends] == change[ends - window_samples + 1]
    ends = ends[pure]
    stream = np.concatenate([g, a], axis=1)
    offsets = np.arange(-window_samples + 1, 1)
    windows = stream[ends[:, None] + offsets[None, :]]
    return windows, ends, np.asarray(m[ends], dtype=np.int64)


def pure_window_mask(
    t_end_ns: NDArray[np.int64], sequence: NDArray[Any], mode: NDArray[Any], window_ns: int
) -> NDArray[np.bool_]:
    """Windows ``(B,)`` labelled by the mode at their midpoint whose start and end carry the same mode.

    The mode at a window's start (end) is that of the window of the same sequence whose midpoint is
    there, i.e. ending ``window_ns / 2`` earlier (later); a window without both neighbours is not pure.
    The windows' hop must divide ``window_ns / 2``.
    """
    if window_ns <= 0 or window_ns % 2:
        raise ConfigError(f"window_ns must be a positive even number, got {window_ns}")
    half = window_ns // 2
    seq = np.asarray(sequence).astype(str)
    labels = np.asarray(mode).astype(str)
    lookup: Mapping[tuple[str, int], str] = {
        (s, int(t)): lab for s, t, lab in zip(seq.tolist(), t_end_ns.tolist(), labels.tolist(), strict=True)
    }
    out = np.zeros(seq.shape[0], dtype=bool)
    for i, (s, t, lab) in enumerate(zip(seq.tolist(), t_end_ns.tolist(), labels.tolist(), strict=True)):
        out[i] = lookup.get((s, int(t) - half)) == lab and lookup.get((s, int(t) + half)) == lab
    return out
