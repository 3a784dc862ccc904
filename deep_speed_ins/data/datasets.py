"""Real-data loaders: ADVIO, the Aalto merged recordings, and rosbag2/ROS 1 bags -> windows + labels.

Every loader resamples and windows the IMU through :class:`deep_speed_ins.imu.stream.ImuStream`
(the same code the speed node runs), so training sees exactly what the node sees, and returns a
:class:`WindowSet`: windows ``(B, N, 6)`` float32 ``[gx gy gz ax ay az]`` (rad/s, m/s^2, REP-145),
speed labels, window end times, sequence name and motion mode per window.

Labels: for a window ``(t_start, t_end]`` the ground-truth position is linearly interpolated at exactly
``t_start`` and ``t_end``; ``speed = |dp| / window_s``, ``horizontal = |dp_h| / window_s`` (the two
non-vertical axes), ``vertical = |dp_up| / window_s``. A window is dropped (and counted) when the
ground truth does not cover it, has a gap longer than ``max_truth_gap_s`` at either end, jumps
(any ground-truth step faster than ``max_step_speed_mps``, i.e. a tracking loss or reset) inside it,
or gives a label above ``max_speed_mps``.

Accelerometer sign convention (REP-145: a still device reads +g on its up axis). Each loader checks
the mean specific force on a still interval (labelled ``standing``, else the lowest-gyro-energy 2 s)
and records ``|f|`` and the component on the device axes. Findings on ../shared/data (documented in
models/README.md): ADVIO ``iphone/accelerometer.csv`` and the Aalto ``imu-gyro.csv`` rows are already
in m/s^2 with REP-145 sign (held upright, still: ``f ~ [0, +9.6, +1.5]``: +g on the device's up
pointing +y axis, |f| = 9.8), i.e. the raw iOS sign (-g on the up axis) was already flipped by the
dataset authors; no conversion is applied. The ground-truth orientations of pose.csv/arkit.csv are
not in the IMU frame (a constant-mounting fit leaves metres-per-second^2 residuals), so they are not
used for the check. ``accel_sign`` in :class:`WindowingConfig` forces a sign when a source needs it.
"""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from deep_speed_ins.barometer import DEFAULT_LAG_S, BarometerTrack
from deep_speed_ins.data.velocity_labels import window_velocity_labels_covered
from deep_speed_ins.errors import ConfigError, DataError
from deep_speed_ins.imu.config import ImuStreamConfig
from deep_speed_ins.imu.feeding import stream_recording
from deep_speed_ins.imu.stream import ImuStream
from deep_speed_ins.units import NS_PER_S

__all__ = [
    "DATA_ENV_VAR",
    "UNKNOWN_MODE",
    "AccelCheck",
    "SequenceReport",
    "WindowSet",
    "WindowingConfig",
    "check_accel_convention",
    "concat_window_sets",
    "load_csv",
    "read_labels",
    "resolve_data_dir",
    "seconds_to_ns",
    "venue_of",
    "window_speed_labels",
    "windows_from_arrays",
]

DATA_ENV_VAR = "DEEP_SPEED_INS_DATA"
UNKNOWN_MODE = "unknown"
GRAVITY_MPS2 = 9.81
_CHUNK_NS = NS_PER_S
"""Stamps pushed to the stream at a time when windowing a recording."""

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]
I64 = NDArray[np.int64]


@dataclass(frozen=True)
class WindowingConfig:
    """How recordings become windows and labels.

    ``hop_s`` may be shorter than the node's (0.1 or 0.2 s gives more training windows).
    ``accel_sign``: ``0`` = keep the source's sign after checking it (refuse nothing; the check is
    reported), ``+1``/``-1`` = multiply the accelerometer by this sign.
    """

    rate_hz: float = 100.0
    window_s: float = 2.0
    hop_s: float = 0.2
    max_gap_s: float = 0.1
    max_speed_mps: float = 3.0
    max_step_speed_mps: float = 4.0
    max_truth_gap_s: float = 0.2
    accel_sign: int = 0

    def __post_init__(self) -> None:
        for name in ("rate_hz", "window_s", "hop_s", "max_gap_s", "max_speed_mps", "max_step_speed_mps"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
                raise ConfigError(f"WindowingConfig.{name} must be a finite number > 0, got {value!r}")
        if not self.max_truth_gap_s > 0:
            raise ConfigError(f"WindowingConfig.max_truth_gap_s must be > 0, got {self.max_truth_gap_s}")
        samples = self.window_s * self.rate_hz
        if abs(samples - round(samples)) > 1e-9:
            raise ConfigError(f"window_s * rate_hz must be an integer, got {self.window_s} * {self.rate_hz}")
        if self.accel_sign not in (-1, 0, 1):
            raise ConfigError(f"accel_sign must be -1, 0 or +1, got {self.accel_sign}")

    @property
    def window_samples(self) -> int:
        return round(self.window_s * self.rate_hz)

    @property
    def window_ns(self) -> int:
        return round(self.window_s * NS_PER_S)

    def stream_config(self) -> ImuStreamConfig:
        return ImuStreamConfig(
            rate_hz=self.rate_hz,
            window_s=self.window_s,
            hop_s=self.hop_s,
            max_gap_s=self.max_gap_s,
            accel_units="mps2",
        )


@dataclass(frozen=True)
class AccelCheck:
    """Accelerometer sign/unit check on a still interval (REP-145 expects ``+g`` on the up axis).

    ``mean_mps2``: mean specific force ``(3,)`` on the interval; ``norm_mps2``: its norm;
    ``dominant_axis``: 0/1/2 (x/y/z) of the largest component and ``dominant_sign`` its sign;
    ``rep145``: True when the sign fits a device held screen-up or top-up (the dominant axis is +y
    or +z) and ``|f|`` is within 15 % of g; ``applied_sign``: the sign multiplied in.
    """

    mean_mps2: tuple[float, float, float]
    norm_mps2: float
    dominant_axis: int
    dominant_sign: int
    rep145: bool
    still_interval_s: tuple[float, float]
    applied_sign: int


@dataclass(frozen=True)
class SequenceReport:
    """What one loader call did: counts, label source and the accelerometer check."""

    name: str
    source: str
    ground_truth: str
    n_windows: int
    n_screened: int
    n_uncovered: int
    accel_check: AccelCheck | None
    duration_s: float
    velocity_label: dict[str, Any] | None = None

    def as_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "name": self.name,
            "source": self.source,
            "ground_truth": self.ground_truth,
            "n_windows": self.n_windows,
            "n_screened": self.n_screened,
            "n_uncovered": self.n_uncovered,
            "duration_s": round(self.duration_s, 3),
        }
        if self.accel_check is not None:
            c = self.accel_check
            out["accel_check"] = {
                "mean_mps2": [round(v, 3) for v in c.mean_mps2],
                "norm_mps2": round(c.norm_mps2, 3),
                "dominant_axis": "xyz"[c.dominant_axis],
                "dominant_sign": c.dominant_sign,
                "rep145": c.rep145,
                "still_interval_s": [round(v, 2) for v in c.still_interval_s],
                "applied_sign": c.applied_sign,
            }
        if self.velocity_label is not None:
            out["velocity_label"] = self.velocity_label
        return out


@dataclass(frozen=True)
class WindowSet:
    """Windows and labels of one or more sequences.

    ``windows`` ``(B, N, 6)`` float32; ``speed_mps``, ``horizontal_mps``, ``vertical_mps`` ``(B,)``
    float32; ``t_end_ns`` ``(B,)`` int64; ``sequence`` and ``mode`` ``(B,)`` str arrays;
    ``velocity_mps`` ``(B, 3)`` float32 or None: the window's mean velocity in the device frame at the
    window end (:mod:`deep_speed_ins.data.velocity_labels`), NaN rows where a sequence has no usable
    ground-truth orientation. ``barometer_vertical_mps`` ``(B,)`` float32 or None: the barometer's signed
    vertical speed over the window (:class:`deep_speed_ins.barometer.BarometerTrack`), NaN where
    the recording's pressure does not cover it.
    """

    windows: F32
    speed_mps: F32
    horizontal_mps: F32
    vertical_mps: F32
    t_end_ns: I64
    sequence: NDArray[np.str_]
    mode: NDArray[np.str_]
    window_s: float
    rate_hz: float
    reports: tuple[SequenceReport, ...] = field(default=())
    velocity_mps: F32 | None = None
    barometer_vertical_mps: F32 | None = None

    def __post_init__(self) -> None:
        n = round(self.window_s * self.rate_hz)
        if self.windows.ndim != 3 or self.windows.shape[1:] != (n, 6) or self.windows.dtype != np.float32:
            raise ConfigError(
                f"windows must be float32 (B, {n}, 6), got {self.windows.dtype} {self.windows.shape}"
            )
        b = self.windows.shape[0]
        for name in ("speed_mps", "horizontal_mps", "vertical_mps", "t_end_ns", "sequence", "mode"):
            arr = getattr(self, name)
            if arr.shape != (b,):
                raise ConfigError(f"WindowSet.{name} must have shape ({b},), got {arr.shape}")
        if self.velocity_mps is not None and self.velocity_mps.shape != (b, 3):
            shape = self.velocity_mps.shape
            raise ConfigError(f"WindowSet.velocity_mps must have shape ({b}, 3), got {shape}")
        if self.barometer_vertical_mps is not None and self.barometer_vertical_mps.shape != (b,):
            shape = self.barometer_vertical_mps.shape
            raise ConfigError(f"WindowSet.barometer_vertical_mps must have shape ({b},), got {shape}")

    def __len__(self) -> int:
        return int(self.windows.shape[0])

    def subset(self, index: NDArray[Any]) -> WindowSet:
        """The windows selected by an integer or boolean ``index`` (reports kept)."""
        return WindowSet(
            windows=self.windows[index],
            speed_mps=self.speed_mps[index],
            horizontal_mps=self.horizontal_mps[index],
            vertical_mps=self.vertical_mps[index],
            t_end_ns=self.t_end_ns[index],
            sequence=self.sequence[index],
            mode=self.mode[index],
            window_s=self.window_s,
            rate_hz=self.rate_hz,
            reports=self.reports,
            velocity_mps=None if self.velocity_mps is None else self.velocity_mps[index],
            barometer_vertical_mps=(
                None if self.barometer_vertical_mps is None else self.barometer_vertical_mps[index]
            ),
        )

    def sequence_names(self) -> list[str]:
        """Distinct sequence names in order of first appearance."""
        _, first = np.unique(self.sequence, return_index=True)
        return [str(self.sequence[i]) for i in sorted(first)]


def concat_window_sets(sets: Sequence[WindowSet]) -> WindowSet:
    """One WindowSet holding all of ``sets`` (same window length and rate)."""
    if not sets:
        raise DataError("no window sets to concatenate")
    first = sets[0]
    for s in sets[1:]:
        if s.window_s != first.window_s or s.rate_hz != first.rate_hz:
            raise DataError("cannot concatenate window sets with different window_s or rate_hz")
    velocity = None
    if any(s.velocity_mps is not None for s in sets):
        velocity = np.concatenate(
            [
                s.velocity_mps if s.velocity_mps is not None else np.full((len(s), 3), np.nan, np.float32)
                for s in sets
            ]
        )
    barometer = None
    if any(s.barometer_vertical_mps is not None for s in sets):
        barometer = np.concatenate(
            [
                s.barometer_vertical_mps
                if s.barometer_vertical_mps is not None
                else np.full(len(s), np.nan, np.float32)
                for s in sets
            ]
        )
    return WindowSet(
        windows=np.concatenate([s.windows for s in sets]),
        speed_mps=np.concatenate([s.speed_mps for s in sets]),
        horizontal_mps=np.concatenate([s.horizontal_mps for s in sets]),
        vertical_mps=np.concatenate([s.vertical_mps for s in sets]),
        t_end_ns=np.concatenate([s.t_end_ns for s in sets]),
        sequence=np.concatenate([s.sequence for s in sets]),
        mode=np.concatenate([s.mode for s in sets]),
        window_s=first.window_s,
        rate_hz=first.rate_hz,
        reports=tuple(r for s in sets for r in s.reports),
        velocity_mps=velocity,
        barometer_vertical_mps=barometer,
    )


def resolve_data_dir(path: str | os.PathLike[str] | None = None) -> Path:
    """The shared-data folder: ``path`` if given, else ``$DEEP_SPEED_INS_DATA``; must exist."""
    chosen = path if path is not None else os.environ.get(DATA_ENV_VAR)
    if chosen is None:
        raise DataError(f"no data folder given and ${DATA_ENV_VAR} is not set")
    p = Path(chosen)
    if not p.is_dir():
        raise DataError(f"data folder {p} does not exist")
    return p


# ----------------------------------------------------------------------------------------------- I/O


_ADVIO_VENUES = (
    (range(1, 11), "mall"),
    (range(11, 13), "metro"),
    (range(13, 20), "office"),
    (range(20, 24), "outdoor"),
)
"""ADVIO's venues by sequence number (Cortes et al., ECCV 2018; ``../shared/data/README.md``): 01-10 a
shopping mall, 11-12 a metro station, 13-19 office buildings, 20-23 outdoors."""
_AALTO_NAMES = ("static-", "swing-")


def venue_of(sequence: str) -> str:
    """The place a recording was made, for the leave-one-venue-out protocol: ``mall``, ``metro``,
    ``office`` or ``outdoor`` for ``advio-NN``, ``aalto`` for the Aalto recordings (``static-*``,
    ``swing-*``), and the name itself for anything else (a recording of unknown place is its own venue)."""
    if sequence.startswith("advio-") and sequence[6:].isdigit():
        number = int(sequence[6:])
        for numbers, venue in _ADVIO_VENUES:
            if number in numbers:
                return venue
    if sequence.startswith(_AALTO_NAMES):
        return "aalto"
    return sequence


def seconds_to_ns(t_s: F64) -> I64:
    """Seconds ``(n,)`` to integer nanoseconds, rounded to the nearest ns."""
    return np.round(t_s * NS_PER_S).astype(np.int64)


def load_csv(path: Path, min_columns: int) -> F64:
    """A numeric CSV ``(rows, columns)``, rows sorted by the first column (time); one-line
    :class:`DataError` when missing, not numeric, too narrow, or non-finite in its first
    ``min_columns`` columns."""
    if not path.is_file():
        raise DataError(f"missing file {path}")
    try:
        data = np.loadtxt(path, delimiter=",", dtype=np.float64, ndmin=2)
    except ValueError as err:
        raise DataError(f"{path}: not a numeric CSV ({str(err).splitlines()[0]})") from err
    if data.shape[0] == 0 or data.shape[1] < min_columns:
        raise DataError(f"{path}: expected >= {min_columns} columns and >= 1 row, got {data.shape}")
    if not np.all(np.isfinite(data[:, :min_columns])):
        raise DataError(f"{path}: non-finite values")
    order = np.argsort(data[:, 0], kind="stable")
    return data[order]


def read_labels(path: Path, t0_s: float, t_last_s: float) -> list[tuple[float, float, str]]:
    """Motion-mode intervals ``(start_s, end_s, mode)`` in the recording's clock (``end`` = ``t_last_s``).

    ``labels.csv`` times are seconds from the start ``t0_s`` of the sequence.
    """
    out: list[tuple[float, float, str]] = []
    try:
        with path.open(newline="") as fh:
            for row in csv.DictReader(fh):
                start = t0_s + float(row["start_s"])
                end_text = row["end_s"].strip()
                end = t_last_s if end_text == "end" else t0_s + float(end_text)
                out.append((start, end, row["mode"].strip()))
    except (KeyError, ValueError, OSError) as err:
        raise DataError(f"{path}: malformed labels file ({err})") from err
    return out


def _modes_at(t_s: F64, labels: Sequence[tuple[float, float, str]]) -> NDArray[np.str_]:
    out = np.full(t_s.shape, UNKNOWN_MODE, dtype=object)
    for start, end, mode in labels:
        out[(t_s >= start) & (t_s < end)] = mode
    return out.astype(np.str_)


# ------------------------------------------------------------------------------------ windowing core


def window_speed_labels(
    t_end_ns: I64,
    window_s: float,
    truth_t_ns: I64,
    position_m: F64,
    up_axis: int = 2,
) -> tuple[F64, F64, F64]:
    """The speed labels of windows ending at ``t_end_ns`` ``(B,)``: speed ``|dp| / window_s``,
    horizontal ``|dp_h| / window_s`` and vertical ``|dp_up| / window_s``, each ``(B,)`` float64, where
    ``dp = p(t_end) - p(t_end - window_s)`` is linearly interpolated in the ground truth ``truth_t_ns``
    ``(k,)``, ``position_m`` ``(k, 3)`` (axis ``up_axis`` vertical). No screening: see
    :func:`windows_from_arrays` for which windows training keeps."""
    t_start_ns = t_end_ns - round(window_s * NS_PER_S)
    tt = (truth_t_ns - truth_t_ns[0]).astype(np.float64)
    ts = (t_start_ns - truth_t_ns[0]).astype(np.float64)
    te = (t_end_ns - truth_t_ns[0]).astype(np.float64)
    dp = np.empty((t_end_ns.size, 3))
    for k in range(3):
        dp[:, k] = np.interp(te, tt, position_m[:, k]) - np.interp(ts, tt, position_m[:, k])
    horiz_axes = [k for k in range(3) if k != up_axis]
    speed = np.linalg.norm(dp, axis=1) / window_s
    horizontal = np.linalg.norm(dp[:, horiz_axes], axis=1) / window_s
    vertical = np.abs(dp[:, up_axis]) / window_s
    return speed, horizontal, vertical


def _labels(
    cfg: WindowingConfig,
    t_end_ns: I64,
    truth_t_ns: I64,
    position_m: F64,
    up_axis: int,
) -> tuple[F64, F64, F64, NDArray[np.bool_], NDArray[np.bool_]]:
    """Speed, horizontal, vertical ``(B,)`` and masks ``covered``, ``clean`` ``(B,)``."""
    t_start_ns = t_end_ns - cfg.window_ns
    covered = (t_start_ns >= truth_t_ns[0]) & (t_end_ns <= truth_t_ns[-1])
    gap_ns = cfg.max_truth_gap_s * NS_PER_S
    if truth_t_ns.size >= 2:
        steps = np.diff(truth_t_ns)
        for t in (t_start_ns, t_end_ns):
            i = np.clip(np.searchsorted(truth_t_ns, t, side="left"), 1, truth_t_ns.size - 1)
            covered &= steps[i - 1] <= gap_ns
    else:
        covered &= False
    speed, horizontal, vertical = window_speed_labels(t_end_ns, cfg.window_s, truth_t_ns, position_m, up_axis)
    clean = speed <= cfg.max_speed_mps
    if truth_t_ns.size >= 2:
        step_speed = np.linalg.norm(np.diff(position_m, axis=0), axis=1) / np.maximum(
            np.diff(truth_t_ns).astype(np.float64) / NS_PER_S, 1e-9
        )
        bad = step_speed > cfg.max_step_speed_mps
        seg_a = truth_t_ns[:-1][bad]
        seg_b = truth_t_ns[1:][bad]
        n_bad = np.searchsorted(seg_a, t_end_ns, side="right") - np.searchsorted(
            seg_b, t_start_ns, side="left"
        )
        clean &= n_bad <= 0
    return speed, horizontal, vertical, covered, clean


def check_accel_convention(
    accel_t_ns: I64,
    accel_mps2: F64,
    gyro_t_ns: I64,
    gyro_rad_s: F64,
    *,
    still_intervals_ns: Sequence[tuple[int, int]] = (),
    applied_sign: int = 1,
) -> AccelCheck:
    """Check the accelerometer sign and units on a still interval (see :class:`AccelCheck`).

    Uses the longest of ``still_intervals_ns`` (e.g. the ``standing`` labels); without any, the 2 s
    stretch with the lowest gyro energy. Inputs ``(n, 3)`` with their ``(n,)`` times.
    """
    start: int
    end: int
    if still_intervals_ns:
        start, end = max(still_intervals_ns, key=lambda iv: iv[1] - iv[0])
    else:
        energy = np.sum(gyro_rad_s**2, axis=1)
        csum = np.concatenate([[0.0], np.cumsum(energy)])
        j = np.searchsorted(gyro_t_ns, gyro_t_ns + 2 * NS_PER_S, side="right")
        valid = j < gyro_t_ns.size
        if not np.any(valid):
            start, end = int(gyro_t_ns[0]), int(gyro_t_ns[-1])
        else:
            i_idx = np.flatnonzero(valid)
            mean_e = (csum[j[i_idx]] - csum[i_idx]) / np.maximum(j[i_idx] - i_idx, 1)
            best = int(i_idx[np.argmin(mean_e)])
            start, end = int(gyro_t_ns[best]), int(gyro_t_ns[best]) + 2 * NS_PER_S
    sel = (accel_t_ns >= start) & (accel_t_ns <= end)
    if not np.any(sel):
        sel = np.ones(accel_t_ns.shape, dtype=bool)
    mean = accel_mps2[sel].mean(axis=0)
    norm = float(np.linalg.norm(mean))
    axis = int(np.argmax(np.abs(mean)))
    sign = 1 if mean[axis] >= 0 else -1
    rep145 = axis in (1, 2) and sign > 0 and abs(norm - GRAVITY_MPS2) < 0.15 * GRAVITY_MPS2
    return AccelCheck(
        mean_mps2=(float(mean[0]), float(mean[1]), float(mean[2])),
        norm_mps2=norm,
        dominant_axis=axis,
        dominant_sign=sign,
        rep145=bool(rep145),
        still_interval_s=(start / NS_PER_S, end / NS_PER_S),
        applied_sign=applied_sign,
    )


def barometer_window_speeds(
    pressure_t_ns: I64, pressure_pa: F64, t_end_ns: I64, window_ns: int, *, lag_s: float = DEFAULT_LAG_S
) -> F64:
    """The barometric vertical speed of the windows ending at ``t_end_ns`` ``(B,)`` (NaN where the
    samples do not cover one), from the whole recording's pressure (a track that keeps it all; its
    readings are held causally, so each window gets what a live track has when the window ends)."""

    if pressure_t_ns.ndim != 1 or pressure_pa.shape != pressure_t_ns.shape:
        raise DataError(
            f"pressure needs times (j,) and values (j,), got {pressure_t_ns.shape}, {pressure_pa.shape}"
        )
    span_s = float(pressure_t_ns[-1] - pressure_t_ns[0]) / NS_PER_S if pressure_t_ns.size else 0.0
    track = BarometerTrack(lag_s=lag_s, keep_s=span_s + 10.0)
    for t, p in zip(pressure_t_ns.tolist(), pressure_pa.tolist(), strict=True):
        track.push(t, p)
    out = np.full(t_end_ns.shape, np.nan, dtype=np.float64)
    for i, t in enumerate(t_end_ns.tolist()):
        vz = track.vertical_speed_mps(t - window_ns, t)
        if vz is not None:
            out[i] = vz
    return out


def windows_from_arrays(
    name: str,
    gyro_t_ns: I64,
    gyro_rad_s: F64,
    accel_t_ns: I64,
    accel_mps2: F64,
    *,
    truth_t_ns: I64,
    position_m: F64,
    config: WindowingConfig | None = None,
    up_axis: int = 2,
    labels: Sequence[tuple[float, float, str]] = (),
    merged: bool = False,
    source: str = "arrays",
    ground_truth: str = "arrays",
    device_orientation: tuple[I64, F64] | None = None,
    truth_offset_ns: int = 0,
    velocity_label: dict[str, Any] | None = None,
    pressure: tuple[I64, F64] | None = None,
) -> WindowSet:
    """Window one recording given as arrays and label every window from ``position_m``.

    ``gyro_t_ns`` ``(n,)``, ``gyro_rad_s`` ``(n, 3)``; ``accel_t_ns`` ``(m,)``, ``accel_mps2`` ``(m, 3)``
    (``merged=True``: the same instants as the gyro, pushed together); ``truth_t_ns`` ``(k,)``,
    ``position_m`` ``(k, 3)`` with axis ``up_axis`` vertical. ``labels``: motion-mode intervals in
    seconds on the recording clock. The accelerometer sign is checked (and, with
    ``config.accel_sign``, changed) before windowing.

    ``device_orientation``: ``(t_ns (j,), q_nd (j, 4))``, the device (IMU) frame's orientation in the
    ground truth's navigation frame; with it the windows also get velocity labels
    (:func:`deep_speed_ins.data.velocity_labels.window_velocity_labels`) taken at ``t + truth_offset_ns``
    on the ground truth's clock (speed labels keep ``t``), NaN where that shifted window is not covered.
    ``velocity_label`` (how the orientation was obtained) goes into the report. ``pressure``: the
    barometer's ``(t_ns (j,), pressure_pa (j,))``; with it every window gets its barometric vertical
    speed (``barometer_vertical_mps``; samples the track refuses are left out).
    """
    cfg = config or WindowingConfig()
    if not 0 <= up_axis <= 2:
        raise ConfigError(f"up_axis must be 0, 1 or 2, got {up_axis}")
    arrays = {
        "gyro": (gyro_t_ns, gyro_rad_s),
        "accel": (accel_t_ns, accel_mps2),
        "position": (truth_t_ns, position_m),
    }
    for what, (t, v) in arrays.items():
        if t.ndim != 1 or v.shape != (t.size, 3) or t.size == 0:
            raise DataError(f"{name}: {what} needs times (n,) and values (n, 3), got {t.shape} and {v.shape}")
    if merged and accel_t_ns.shape != gyro_t_ns.shape:
        raise DataError(f"{name}: merged IMU needs one time column for gyro and accel")
    still = [
        (round(a * NS_PER_S), round(b * NS_PER_S))
        for a, b, mode in labels
        if mode == "standing" and b - a >= 1.0
    ]
    sign = cfg.accel_sign if cfg.accel_sign != 0 else 1
    accel = accel_mps2 * float(sign)
    check = check_accel_convention(
        accel_t_ns, accel, gyro_t_ns, gyro_rad_s, still_intervals_ns=still, applied_sign=sign
    )
    stream = ImuStream(cfg.stream_config(), emit_samples=False, emit_windows=True)
    streamed = stream_recording(
        stream, gyro_t_ns, gyro_rad_s, accel_t_ns, accel, merged=merged, chunk_ns=_CHUNK_NS
    )
    windows, t_end_ns = streamed.windows, streamed.window_end_ns
    speed, horizontal, vertical, covered, clean = _labels(cfg, t_end_ns, truth_t_ns, position_m, up_axis)
    keep = covered & clean
    velocity: F32 | None = None
    if device_orientation is not None:
        o_t, q_nd = device_orientation
        v = window_velocity_labels_covered(
            t_end_ns,
            cfg.window_s,
            truth_t_ns=truth_t_ns,
            position_m=position_m,
            orientation_t_ns=o_t,
            q_nd=q_nd,
            truth_offset_ns=truth_offset_ns,
        )
        velocity = np.ascontiguousarray(v[keep].astype(np.float32))
    barometer: F32 | None = None
    if pressure is not None:
        barometer = barometer_window_speeds(pressure[0], pressure[1], t_end_ns[keep], cfg.window_ns).astype(
            np.float32
        )
    mid_s = (t_end_ns - cfg.window_ns // 2).astype(np.float64) / NS_PER_S
    modes = _modes_at(mid_s, labels)
    b = int(keep.sum())
    report = SequenceReport(
        name=name,
        source=source,
        ground_truth=ground_truth,
        n_windows=b,
        n_screened=int((covered & ~clean).sum()),
        n_uncovered=int((~covered).sum()),
        accel_check=check,
        duration_s=float(max(gyro_t_ns[-1], accel_t_ns[-1]) - min(gyro_t_ns[0], accel_t_ns[0])) / NS_PER_S,
        velocity_label=velocity_label,
    )
    return WindowSet(
        windows=np.ascontiguousarray(windows[keep]),
        speed_mps=speed[keep].astype(np.float32),
        horizontal_mps=horizontal[keep].astype(np.float32),
        vertical_mps=vertical[keep].astype(np.float32),
        t_end_ns=t_end_ns[keep],
        sequence=np.full(b, name, dtype=f"<U{max(len(name), 1)}"),
        mode=modes[keep],
        window_s=cfg.window_s,
        rate_hz=cfg.rate_hz,
        reports=(report,),
        velocity_mps=velocity,
        barometer_vertical_mps=barometer,
    )
