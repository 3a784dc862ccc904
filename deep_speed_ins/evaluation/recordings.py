"""The recordings an evaluation runs on (ROS-free): loading, the IMU on the grid, the ground truth.

A :class:`Recording` holds a sequence's IMU on the 100 Hz grid and every window the stream emitted
(through :class:`~deep_speed_ins.imu.stream.ImuStream` by
:func:`~deep_speed_ins.imu.feeding.stream_recording`, as training and the nodes see it), the labelled
windows, the ground truth and the motion modes.

Ground truth: ADVIO ``iphone/arkit.csv`` (``ground_truth="arkit"``, the label source of the shipped
model) or ``ground-truth/pose.csv`` (``"pose"``); both y up, turned into ENU z up (``x, y, z -> x, -z,
y``). Ground-truth instants inside a gap longer than ``max_truth_gap_s`` or within ``jump_margin_s`` of a
step faster than ``max_step_speed_mps`` (an ARKit tracking loss) are invalid: no fix is taken there and
no path error is counted there.

:func:`initial_state` is where the path and dead-reckoning runs start (see
:mod:`deep_speed_ins.evaluation.experiments`).
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from deep_speed_ins.bags.messages import TOPIC_GROUND_TRUTH
from deep_speed_ins.data.datasets import WindowingConfig, WindowSet, windows_from_arrays
from deep_speed_ins.data.loaders import device_orientation_of, discover_sequences, read_raw_sequence
from deep_speed_ins.data.velocity_labels import window_velocity_labels_covered
from deep_speed_ins.errors import DataError
from deep_speed_ins.evaluation.config import EvalConfig
from deep_speed_ins.geometry import quat_from_euler_rpy, roll_pitch_from_accel
from deep_speed_ins.imu.feeding import stream_recording
from deep_speed_ins.imu.stream import ImuStream
from deep_speed_ins.units import NS_PER_S

__all__ = [
    "InitialState",
    "Recording",
    "discover_inputs",
    "initial_state",
    "load_recording",
    "recording_from_arrays",
    "truth_at",
    "truth_valid_mask",
]

_CHUNK_NS = 10 * NS_PER_S
"""Stamps pushed to the stream at a time when a recording is put on the grid."""

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]
I64 = NDArray[np.int64]


@dataclass(frozen=True, eq=False)
class Recording:
    """One sequence ready for evaluation.

    ``imu_t_ns`` ``(n,)`` grid instants, ``gyro_rad_s`` / ``accel_mps2`` ``(n, 3)`` grid samples (from
    :class:`ImuStream`); ``window_data`` ``(m, N, 6)`` float32 and ``window_end_ns`` ``(m,)``: every
    window the stream emitted at hop ``hop_s`` (what the node would send to the model);
    ``labelled``: the screened, labelled subset as a :class:`WindowSet`; ``truth_t_ns`` ``(k,)``,
    ``truth_position_m`` ``(k, 3)`` ENU z up; ``labels``: motion modes ``(start_s, end_s, mode)``;
    ``pressure``: the barometer's ``(t_ns (j,), pressure_pa (j,))`` when the recording has one (then
    ``labelled`` carries ``barometer_vertical_mps``).
    """

    name: str
    source: str
    ground_truth: str
    imu_t_ns: I64
    gyro_rad_s: F64
    accel_mps2: F64
    window_data: F32
    window_end_ns: I64
    labelled: WindowSet
    truth_t_ns: I64
    truth_position_m: F64
    labels: tuple[tuple[float, float, str], ...] = ()
    pressure: tuple[I64, F64] | None = None

    @property
    def duration_s(self) -> float:
        """Span of the grid samples."""
        return float(self.imu_t_ns[-1] - self.imu_t_ns[0]) / NS_PER_S if self.imu_t_ns.size else 0.0


# ------------------------------------------------------------------------------------------ loading


def _grid(
    cfg: WindowingConfig,
    gyro_t_ns: I64,
    gyro: F64,
    accel_t_ns: I64,
    accel: F64,
    *,
    merged: bool,
) -> tuple[I64, F64, F64, F32, I64]:
    """Grid samples and all windows of one recording through :class:`ImuStream` (10 s chunks)."""
    stream = ImuStream(cfg.stream_config(), emit_samples=True, emit_windows=True)
    out = stream_recording(stream, gyro_t_ns, gyro, accel_t_ns, accel, merged=merged, chunk_ns=_CHUNK_NS)
    t = out.samples.t_ns
    if t.size == 0:
        raise DataError("the IMU produced no grid samples")
    if np.any(np.diff(t) <= 0):
        raise DataError("the IMU clock jumps backwards (a reset inside the recording)")
    return t, out.samples.gyro_rad_s, out.samples.accel_mps2, out.windows, out.window_end_ns


def recording_from_arrays(
    name: str,
    gyro_t_ns: I64,
    gyro_rad_s: F64,
    accel_t_ns: I64,
    accel_mps2: F64,
    *,
    truth_t_ns: I64,
    truth_position_m: F64,
    config: EvalConfig | None = None,
    labels: Sequence[tuple[float, float, str]] = (),
    merged: bool = False,
    source: str = "arrays",
    ground_truth: str = "arrays",
    pressure: tuple[I64, F64] | None = None,
) -> Recording:
    """A :class:`Recording` from raw arrays: gyro ``(n,)``/``(n, 3)``, accel ``(m,)``/``(m, 3)``
    (``merged``: the same instants), ground truth ``(k,)``/``(k, 3)`` in ENU z up, modes in seconds,
    ``pressure`` ``(t_ns (j,), Pa (j,))``."""
    cfg = config or EvalConfig()
    windowing = cfg.windowing()
    labelled = windows_from_arrays(
        name,
        gyro_t_ns,
        gyro_rad_s,
        accel_t_ns,
        accel_mps2,
        truth_t_ns=truth_t_ns,
        position_m=truth_position_m,
        config=windowing,
        up_axis=2,
        labels=labels,
        merged=merged,
        source=source,
        ground_truth=ground_truth,
        pressure=pressure,
    )
    t, g, a, windows, ends = _grid(windowing, gyro_t_ns, gyro_rad_s, accel_t_ns, accel_mps2, merged=merged)
    return Recording(
        name=name,
        source=source,
        ground_truth=ground_truth,
        imu_t_ns=t,
        gyro_rad_s=g,
        accel_mps2=a,
        window_data=windows,
        window_end_ns=ends,
        labelled=labelled,
        truth_t_ns=np.ascontiguousarray(truth_t_ns, dtype=np.int64),
        truth_position_m=np.ascontiguousarray(truth_position_m, dtype=np.float64),
        labels=tuple(labels),
        pressure=pressure,
    )


def _y_up_to_enu(p: F64) -> F64:
    """y-up dataset positions ``(k, 3)`` in ENU z up: ``x, y, z -> x, -z, y`` (right-handed)."""
    return np.column_stack((p[:, 0], -p[:, 2], p[:, 1]))


def _is_bag(path: Path) -> bool:
    return path.is_file() or (path.is_dir() and (path / "metadata.yaml").is_file())


def discover_inputs(paths: Sequence[str | os.PathLike[str]]) -> list[Path]:
    """Bags and ADVIO/Aalto sequence folders among ``paths`` (a parent folder is expanded), sorted
    by name within each argument, duplicates removed."""
    out: list[Path] = []
    for item in paths:
        p = Path(item)
        if not p.exists():
            raise DataError(f"{p} does not exist")
        found = [p] if _is_bag(p) else discover_sequences(p)
        if not found:
            raise DataError(f"{p}: no ADVIO or Aalto sequence folder or bag found")
        out.extend(f for f in found if f not in out)
    names = [f.name for f in out]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise DataError(f"sequence names must be unique, got several of {', '.join(dup)}")
    return out


def load_recording(
    path: str | os.PathLike[str],
    config: EvalConfig | None = None,
    *,
    imu_topic: str | None = None,
    pose_topic: str = TOPIC_GROUND_TRUTH,
) -> Recording:
    """Load an ADVIO folder, an Aalto folder or a bag (``imu_topic``: default its only IMU topic;
    ``pose_topic``: a ``nav_msgs/Odometry`` ground truth in ENU z up) as a :class:`Recording`."""
    cfg = config or EvalConfig()
    root = Path(path)
    if _is_bag(root):
        from deep_speed_ins.bags.reader import (  # noqa: PLC0415 (rosbags is heavy)
            read_imu,
            read_odometry,
            read_pressure,
        )

        imu = read_imu(root, imu_topic)
        odom = read_odometry(root, pose_topic)
        pressure = read_pressure(root)
        if imu.t_ns.size < 2 or odom.t_ns.size < 2:
            raise DataError(f"{root}: needs >= 2 IMU and ground-truth messages")
        oi = np.argsort(imu.t_ns, kind="stable")
        og = np.argsort(odom.t_ns, kind="stable")
        return recording_from_arrays(
            root.name if root.is_dir() else root.stem,
            imu.t_ns[oi],
            imu.gyro_rad_s[oi],
            imu.t_ns[oi],
            imu.accel_mps2[oi],
            truth_t_ns=odom.t_ns[og],
            truth_position_m=odom.position_m[og],
            config=cfg,
            merged=True,
            source="bag",
            ground_truth=f"bag:{pose_topic}",
            pressure=pressure,
        )
    if not (root / "iphone").is_dir():
        raise DataError(f"{root} is neither an ADVIO nor an Aalto sequence folder nor a bag")
    raw = read_raw_sequence(root, ground_truth=cfg.ground_truth)
    rec = recording_from_arrays(
        raw.name,
        raw.gyro_t_ns,
        raw.gyro_rad_s,
        raw.accel_t_ns,
        raw.accel_mps2,
        truth_t_ns=raw.truth_t_ns,
        truth_position_m=_y_up_to_enu(raw.truth_position_yup_m),
        config=cfg,
        labels=raw.labels,
        merged=raw.merged,
        source=raw.source,
        ground_truth=raw.ground_truth,
        pressure=(
            None
            if raw.pressure_t_ns is None or raw.pressure_pa is None
            else (raw.pressure_t_ns, raw.pressure_pa)
        ),
    )
    # Velocity labels (the training's: device orientation from the gyro-fitted ground-truth attitude),
    # so that fold models with the velocity head can be trained on these windows.
    orientation, offset_ns, _ = device_orientation_of(raw)
    if orientation is None or len(rec.labelled) == 0:
        return rec
    velocity = window_velocity_labels_covered(
        rec.labelled.t_end_ns,
        cfg.windowing().window_s,
        truth_t_ns=raw.truth_t_ns,
        position_m=raw.truth_position_yup_m,
        orientation_t_ns=orientation[0],
        q_nd=orientation[1],
        truth_offset_ns=offset_ns,
    )
    labelled = dataclasses.replace(rec.labelled, velocity_mps=velocity.astype(np.float32))
    return dataclasses.replace(rec, labelled=labelled)


# ------------------------------------------------------------------------------------------ truth


def truth_valid_mask(rec: Recording, t_ns: I64, config: EvalConfig) -> NDArray[np.bool_]:
    """Whether the ground truth is trustworthy at instants ``t_ns`` ``(n,)``: covered, the bracketing
    ground-truth samples at most ``max_truth_gap_s`` apart, and no ground-truth step faster than
    ``max_step_speed_mps`` (an ARKit tracking loss or its start-up jump) within ``jump_margin_s``."""
    tt = rec.truth_t_ns
    if tt.size < 2:
        return np.zeros(t_ns.shape, dtype=bool)
    ok = (t_ns >= tt[0]) & (t_ns <= tt[-1])
    i = np.clip(np.searchsorted(tt, t_ns, side="left"), 1, tt.size - 1)
    dt_ns = np.diff(tt).astype(np.float64)
    ok &= dt_ns[i - 1] <= config.max_truth_gap_s * NS_PER_S
    step = np.linalg.norm(np.diff(rec.truth_position_m, axis=0), axis=1)
    bad = np.flatnonzero(step > config.max_step_speed_mps * np.maximum(dt_ns, 1.0) / NS_PER_S)
    if bad.size:
        margin = round(config.jump_margin_s * NS_PER_S)
        lo = tt[bad] - margin
        hi = tt[bad + 1] + margin
        # instants inside any [lo, hi]: more interval starts than ends at or before them
        inside = np.searchsorted(np.sort(lo), t_ns, side="right") - np.searchsorted(
            np.sort(hi), t_ns, side="left"
        )
        ok &= inside <= 0
    return np.asarray(ok)


def truth_at(rec: Recording, t_ns: I64) -> F64:
    """Ground-truth positions ``(n, 3)`` linearly interpolated at ``t_ns`` ``(n,)``."""
    base = rec.truth_t_ns[0]
    tt = (rec.truth_t_ns - base).astype(np.float64)
    tq = (t_ns - base).astype(np.float64)
    return np.column_stack([np.interp(tq, tt, rec.truth_position_m[:, k]) for k in range(3)])


@dataclass(frozen=True)
class InitialState:
    """Where the path and dead-reckoning runs start: grid index ``start`` to ``stop`` (exclusive) of the
    recording, position (3,), velocity (3,) and roll/pitch (rad) from the still accelerometer, the yaw
    (rad, set by the alignment), whether the recording starts standing (``still``: by the ground
    truth) and whether the IMU was quiet over the first ``init_still_s``."""

    start: int
    stop: int
    position_m: tuple[float, float, float]
    velocity_mps: tuple[float, float, float]
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    still: bool
    imu_quiet: bool = False

    def orientation_wxyz(self) -> F64:
        """``q_nb`` (4,) of roll, pitch, yaw."""
        return quat_from_euler_rpy(self.roll_rad, self.pitch_rad, self.yaw_rad)


def initial_state(rec: Recording, config: EvalConfig) -> InitialState:
    """Start at the first grid sample with valid ground truth; yaw 0 (see :func:`dead_reckoning`).

    Raises:
        DataError: when the ground truth covers less than 10 s of the IMU.
    """
    valid = truth_valid_mask(rec, rec.imu_t_ns, config)
    idx = np.flatnonzero(valid)
    if idx.size == 0:
        raise DataError(f"{rec.name}: the ground truth covers no IMU sample")
    start = int(idx[0])
    covered = (rec.imu_t_ns >= rec.truth_t_ns[0]) & (rec.imu_t_ns <= rec.truth_t_ns[-1])
    stop = int(np.flatnonzero(covered)[-1]) + 1
    if config.max_path_s is not None:
        stop = min(
            stop, int(np.searchsorted(rec.imu_t_ns, rec.imu_t_ns[start] + round(config.max_path_s * 1e9)))
        )
    if (rec.imu_t_ns[stop - 1] - rec.imu_t_ns[start]) < 10 * NS_PER_S:
        raise DataError(f"{rec.name}: less than 10 s of IMU with ground truth")
    n_still = max(2, round(config.init_still_s * 100.0))
    acc = rec.accel_mps2[start : start + n_still]
    gyr = rec.gyro_rad_s[start : start + n_still]
    roll, pitch = roll_pitch_from_accel(acc.mean(axis=0))
    quiet = bool(
        float(np.sqrt(np.sum(acc.var(axis=0)))) < 0.5 and float(np.max(np.linalg.norm(gyr, axis=1))) < 0.4
    )
    t_first = np.array([int(rec.imu_t_ns[start]), int(rec.imu_t_ns[min(start + n_still, stop - 1)])])
    p_first = truth_at(rec, t_first)
    moved_m = float(np.linalg.norm(p_first[1] - p_first[0]))
    still = moved_m < config.still_speed_mps * config.init_still_s
    t0 = int(rec.imu_t_ns[start])
    half = 250_000_000
    p = truth_at(rec, np.array([t0 - half, t0, t0 + half], dtype=np.int64))
    lo = max(t0 - half, int(rec.truth_t_ns[0]))
    hi = min(t0 + half, int(rec.truth_t_ns[-1]))
    pl, ph = truth_at(rec, np.array([lo, hi], dtype=np.int64))
    v = (ph - pl) / max((hi - lo) / NS_PER_S, 1e-3)
    if still:
        v = np.zeros(3)  # standing: the difference of the ground truth is its jitter
    return InitialState(
        start=start,
        stop=stop,
        position_m=(float(p[1, 0]), float(p[1, 1]), float(p[1, 2])),
        velocity_mps=(float(v[0]), float(v[1]), float(v[2])),
        roll_rad=roll,
        pitch_rad=pitch,
        yaw_rad=0.0,
        still=still,
        imu_quiet=quiet,
    )
