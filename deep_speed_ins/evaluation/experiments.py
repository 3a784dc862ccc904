"""Evaluation harness (ROS-free): the seed paper's experiments on real recordings, as one JSON report.

For every sequence (ADVIO or Aalto folder, or a bag with a ground-truth pose topic):

* **speed**: the model's window speeds against the ground-truth labels (windows at hop ``hop_s``
  = 0.5 s, the node's hop, labelled and screened exactly like training by
  :func:`deep_speed_ins.data.datasets.windows_from_arrays`): RMSE, the baselines (constant 0.75 m/s and the
  training mean), RMSE per motion mode (``labels.csv``), and the share of errors within 1 and 2 sigma.
* **path** (the fix-point experiment of Cortés et al., MLSP 2018): the IMU through
  :class:`~deep_speed_ins.imu.stream.ImuStream` onto the 100 Hz grid, the filter started from the
  ground truth at the first sample the ground truth covers, position fixes sampled from the ground
  truth every ``fix_interval_s`` (17 s), speeds ``none`` / ``constant`` / ``cnn`` (CNN speeds from every
  window, delivered at their ``t_end``; ``oracle``: the ground-truth window speeds), then the batch
  smoother of the filter's measurement model (:func:`deep_speed_ins.ekf.smoother.reconstruct_path`).
  ``path_rmse_m``: RMSE of the 3-D position error of the smoothed track over every grid sample with
  valid ground truth. ZUPTs stay on in all three modes (they are part of the filter);
  ``ins_only`` is mode ``none`` with the ZUPTs off as well, the paper's pure-INS baseline, and
  ``cnn_no_gate`` mode ``cnn`` with the filter's chi-square gate off (an ablation); the dead reckoning
  is also run without the gate (``dead_reckoning_no_gate``). ``oracle`` is the filter's mode ``cnn``
  fed the ground-truth window speeds instead of the CNN's (:func:`oracle_speeds`: exactly the
  labels ``|dp|/W``, ``|dp_xy|/W``, ``|dp_z|/W`` at every window end the stream emitted, each with
  sigma ``oracle_sigma_mps``, none for windows with invalid ground truth at either end): the bound
  any speed model can give this filter. It needs no model.
* **dead reckoning**: the forward filter alone (mode ``cnn``, no fixes), from the same initial state:
  the final position error, the same as a percentage of the ground-truth distance travelled, and the
  ATE (RMSE of the 3-D position error; translation aligned at the start by construction, yaw aligned
  only at the start, see below; no best-fit rotation over the whole track, which would hide drift).
  ``dead_reckoning_oracle``: the same with the oracle speeds (its own start-yaw alignment).

Initial state. The ground-truth orientations of ADVIO/Aalto are not in the IMU frame (see
:mod:`deep_speed_ins.data.datasets`), so they are never used: roll and pitch come from the mean
accelerometer over the first ``init_still_s``, the position from the ground truth, the velocity zero
when the recording starts standing, else the ground truth's central difference over 0.5 s. "Starts
standing" (``init_still``): the ground truth moves less than ``still_speed_mps`` * ``init_still_s``
over the first ``init_still_s`` (hand-held standing is too busy for an IMU test, and the motion labels
of several ADVIO sequences start with ``walking`` while the person still stands);
``imu_quiet_at_start`` reports the filter's IMU still test on the same second. The start is the first
grid instant with valid ground truth (so the ARKit start-up jump of the Aalto recordings is skipped).
The yaw is found by aligning the first ``align_distance_m`` metres of travel: a dead-reckoning pass with yaw 0
(and zero horizontal velocity) is rotated about the vertical onto the ground truth
(:func:`deep_speed_ins.evaluation.metrics.start_yaw_alignment_rad`); every run then starts with that yaw (and
the
full ground-truth velocity). The dead-reckoning numbers therefore use the ground truth of the first
``align_distance_m`` metres for the heading, and nothing after it. The filter is the node's
(:class:`~deep_speed_ins.ekf.filter.EkfConfig` defaults, chi-square gating included) with the window and hop
of the model and ``initial_yaw_sigma_rad``.

Ground truth: ADVIO ``iphone/arkit.csv`` (``ground_truth="arkit"``, the label source of the shipped
model) or ``ground-truth/pose.csv`` (``"pose"``); both y up, turned into ENU z up (``x, y, z -> x, -z,
y``). Ground-truth instants inside a gap longer than ``max_truth_gap_s`` or within ``jump_margin_s`` of a
step faster than ``max_step_speed_mps`` (an ARKit tracking loss) are invalid: no fix is taken there and
no path error is counted there.

Models. Without cross-validation one model file is used for every sequence, and each sequence is flagged
``in_sample`` when the model's metadata lists it among its training sequences. With
:func:`prepare_fold_models` (``--cross-validate``), one model per leave-sequences-out fold
(:func:`deep_speed_ins.speed.training.sequence_folds`) is trained like the shipped model's cross-validation
(the same :class:`~deep_speed_ins.speed.training.TrainConfig`, windows at hop 0.2 s, early stopping on
held-out training sequences, per-fold variance scale) and cached under ``fold_cache_dir`` keyed by the
fold's sequences and the training configuration; each sequence is evaluated only with the model of the
fold that held it out.

Report (``REPORT_VERSION`` 1; the oracle keys were added without a version change, as nothing was
removed or renamed), the stable keys::

    {"report_version", "ground_truth", "config": {...EvalConfig},
     "model": {"source": "file"|"cross_validated", "path", "weights_sha256", "training_sequences",
               "folds": [{"index", "test_sequences", "train_sequences", "val_sequences", "path", "key",
                          "cached", "wall_s", "training_mean_speed_mps"}], "train_config"},
     "sequences": [{"name", "source", "duration_s", "distance_m", "in_sample", "model_path",
                    "model_training_sequences",
                    "speed": {"rmse_mps", "rmse_const_mps", "rmse_mean_mps", "mean_baseline_mps",
                              "coverage_1sigma", "coverage_2sigma", "n_windows",
                              "by_mode": {mode: rmse_mps}, "by_mode_n_windows": {mode: n},
                              "by_mode_const_mps": {mode: rmse_mps}},
                    "path_rmse_m": {"none", "constant", "cnn", "ins_only", "cnn_no_gate", "oracle"},
                    "path": {"duration_s", "n_fixes", "n_samples", "init_still", "imu_quiet_at_start",
                             "initial_yaw_rad", "fix_interval_s"},
                    "dead_reckoning": {"final_error_m", "final_error_pct", "ate_m", "distance_m",
                                       "speeds_in", "speeds_applied", "speeds_rejected_gate"},
                    "dead_reckoning_no_gate": {"final_error_m", "final_error_pct", "ate_m"},
                    "dead_reckoning_oracle": {"final_error_m", "final_error_pct", "ate_m", "speeds_in",
                                              "speeds_applied", "speeds_rejected_gate"},
                    "n_speed_measurements", "n_oracle_speeds"}],
     "pooled": {"speed_rmse_mps", "speed_rmse_const_mps", "speed_rmse_mean_mps", "coverage_1sigma",
                "coverage_2sigma", "n_windows", "by_mode": {mode: {"rmse_mps", "rmse_const_mps", "n"}},
                "path_rmse_m": {"none", "constant", "cnn", "ins_only", "cnn_no_gate", "oracle"},
                "path_rmse_m_all", "path_rmse_m_median", "path_pool_excluded",
                "path_rmse_ratio_cnn_constant", "path_rmse_ratio_oracle_constant",
                "dead_reckoning_final_error_pct_median", "dead_reckoning_ate_m_median",
                "dead_reckoning_no_gate_final_error_pct_median",
                "dead_reckoning_oracle_final_error_pct_median", "dead_reckoning_speeds_rejected_share"},
     "wall_s"}

Speeds in m/s, distances in m, times in s. Pooled speed numbers are over all windows of all sequences;
pooled path RMSEs over all valid grid samples of the sequences that start standing
(``path_pool_excluded`` lists the others: without a still start roll and pitch cannot be initialised
from the accelerometer and the filter may diverge; ``path_rmse_m_all`` pools every sequence), so long
sequences weigh more; medians are over all sequences.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from deep_speed_ins import __version__
from deep_speed_ins.data.datasets import (
    WindowingConfig,
    WindowSet,
    concat_window_sets,
    discover_sequences,
    read_raw_sequence,
    window_speed_labels,
    windows_from_arrays,
)
from deep_speed_ins.ekf.filter import EkfConfig, InsEkf, SpeedMeasurement, SpeedMode
from deep_speed_ins.errors import ConfigError, DataError
from deep_speed_ins.evaluation.metrics import (
    absolute_trajectory_error_m,
    coverage,
    path_length_m,
    rmse,
    start_yaw_alignment_rad,
)
from deep_speed_ins.geometry import quat_from_euler_rpy, roll_pitch_from_accel
from deep_speed_ins.imu.stream import ImuStream
from deep_speed_ins.units import NS_PER_S

__all__ = [
    "CONSTANT_BASELINE_MPS",
    "EXTRA_PATH_MODES",
    "ORACLE_SIGMA_MPS",
    "PATH_MODES",
    "REPORT_VERSION",
    "DeadReckoningResult",
    "EvalConfig",
    "FoldModel",
    "InitialState",
    "PathResult",
    "Recording",
    "dead_reckoning",
    "discover_inputs",
    "evaluate_recording",
    "fold_key",
    "initial_state",
    "load_recording",
    "oracle_measurements",
    "oracle_speeds",
    "path_experiment",
    "pool_results",
    "prepare_fold_models",
    "recording_from_arrays",
    "run_evaluation",
    "speed_metrics",
    "truth_valid_mask",
]

REPORT_VERSION = 1
CONSTANT_BASELINE_MPS = 0.75
ORACLE_SIGMA_MPS = 0.1
PATH_MODES: tuple[str, ...] = ("none", "constant", "cnn")
EXTRA_PATH_MODES: tuple[str, ...] = ("ins_only", "cnn_no_gate", "oracle")
"""``ins_only``: mode ``none`` with the ZUPTs off too (the paper's pure-INS baseline);
``cnn_no_gate``: mode ``cnn`` with the filter's chi-square gate off (an ablation); ``oracle``: the
filter's mode ``cnn`` fed the ground-truth window speeds (:func:`oracle_speeds`), the bound any speed
model can give this filter."""
_FILTER_MODE = {"ins_only": "none", "cnn_no_gate": "cnn", "oracle": "cnn"}
"""The filter's :class:`~deep_speed_ins.ekf.filter.SpeedMode` of each path mode not named like one."""
_CHUNK_NS = 10 * NS_PER_S

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]
I64 = NDArray[np.int64]
Log = Callable[[str], None]


def _positive(name: str, value: object) -> None:
    if (
        isinstance(value, bool)
        or not isinstance(value, (int, float))
        or not math.isfinite(value)
        or value <= 0
    ):
        raise ConfigError(f"EvalConfig.{name} must be a finite number > 0, got {value!r}")


@dataclass(frozen=True)
class EvalConfig:
    """Settings of one evaluation (see the module docstring for what each experiment does).

    ``hop_s``: window hop of the evaluation windows and the CNN speeds given to the filter (the node's);
    ``fix_interval_s``: ground-truth fixes every this many seconds, ``fix_sigma_m`` their standard
    deviation; ``init_still_s``: accelerometer averaging for the initial roll and pitch, and the start
    counts as standing when the ground truth moves less than ``still_speed_mps`` over it;
    ``align_distance_m``: metres of travel used for the initial yaw; ``max_path_s``: cut the path and
    dead-reckoning experiments after this many seconds (None: whole sequence);
    ``initial_yaw_sigma_rad``: initial yaw standard deviation of the path experiments;
    ``oracle_sigma_mps``: standard deviation given to the filter with each oracle speed (total,
    horizontal and vertical alike; mode ``oracle``);
    ``ground_truth``: ``arkit`` or ``pose`` (ADVIO); ground truth within ``jump_margin_s`` of a step
    faster than ``max_step_speed_mps`` (or across a gap > ``max_truth_gap_s``) is not used.
    """

    hop_s: float = 0.5
    fix_interval_s: float = 17.0
    fix_sigma_m: float = 0.1
    init_still_s: float = 1.0
    align_distance_m: float = 10.0
    max_path_s: float | None = None
    initial_yaw_sigma_rad: float = 0.1
    constant_speed_mps: float = CONSTANT_BASELINE_MPS
    oracle_sigma_mps: float = ORACLE_SIGMA_MPS
    ground_truth: str = "arkit"
    max_truth_gap_s: float = 0.2
    max_step_speed_mps: float = 4.0
    jump_margin_s: float = 1.0
    still_speed_mps: float = 0.1

    def __post_init__(self) -> None:
        for f in fields(self):
            if f.name in ("ground_truth", "max_path_s"):
                continue
            _positive(f.name, getattr(self, f.name))
        if self.max_path_s is not None:
            _positive("max_path_s", self.max_path_s)
        if self.ground_truth not in ("arkit", "pose"):
            raise ConfigError(f"EvalConfig.ground_truth must be 'arkit' or 'pose', got {self.ground_truth!r}")
        if abs(self.hop_s * 100.0 - round(self.hop_s * 100.0)) > 1e-9:
            raise ConfigError(f"EvalConfig.hop_s must be a multiple of 0.01 s, got {self.hop_s}")

    def windowing(self) -> WindowingConfig:
        """The windowing of the evaluation windows (labels screened like training)."""
        return WindowingConfig(
            hop_s=self.hop_s, max_truth_gap_s=self.max_truth_gap_s, max_step_speed_mps=self.max_step_speed_mps
        )


@dataclass(frozen=True, eq=False)
class Recording:
    """One sequence ready for evaluation.

    ``imu_t_ns`` ``(n,)`` grid instants, ``gyro_rad_s`` / ``accel_mps2`` ``(n, 3)`` grid samples (from
    :class:`ImuStream`); ``window_data`` ``(m, N, 6)`` float32 and ``window_end_ns`` ``(m,)``: every
    window the stream emitted at hop ``hop_s`` (what the node would send to the model);
    ``labelled``: the screened, labelled subset as a :class:`WindowSet`; ``truth_t_ns`` ``(k,)``,
    ``truth_position_m`` ``(k, 3)`` ENU z up; ``labels``: motion modes ``(start_s, end_s, mode)``.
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
    """Grid samples and all windows of one recording through :class:`ImuStream` (10 s batches)."""
    stream = ImuStream(cfg.stream_config(), emit_samples=True, emit_windows=True)
    t_first = int(min(gyro_t_ns[0], accel_t_ns[0]))
    t_last = int(max(gyro_t_ns[-1], accel_t_ns[-1]))
    t_chunks: list[I64] = []
    g_chunks: list[F64] = []
    a_chunks: list[F64] = []
    w_chunks: list[F32] = []
    e_chunks: list[I64] = []
    g0 = a0 = 0
    for bound in range(t_first + _CHUNK_NS, t_last + _CHUNK_NS + 1, _CHUNK_NS):
        g1 = int(np.searchsorted(gyro_t_ns, bound, side="left"))
        if merged:
            if g1 > g0:
                stream.push_imu_batch(gyro_t_ns[g0:g1], gyro[g0:g1], accel[g0:g1])
        else:
            a1 = int(np.searchsorted(accel_t_ns, bound, side="left"))
            if g1 > g0:
                stream.push_gyro_batch(gyro_t_ns[g0:g1], gyro[g0:g1])
            if a1 > a0:
                stream.push_accel_batch(accel_t_ns[a0:a1], accel[a0:a1])
            a0 = a1
        g0 = g1
        s = stream.pop_samples()
        if s.t_ns.size:
            t_chunks.append(s.t_ns)
            g_chunks.append(s.gyro_rad_s)
            a_chunks.append(s.accel_mps2)
        popped = stream.pop_windows()
        if popped:
            w_chunks.append(np.stack([w.data for w in popped]).astype(np.float32, copy=False))
            e_chunks.append(np.array([w.t_end_ns for w in popped], dtype=np.int64))
    if not t_chunks:
        raise DataError("the IMU produced no grid samples")
    t = np.concatenate(t_chunks)
    if np.any(np.diff(t) <= 0):
        raise DataError("the IMU clock jumps backwards (a reset inside the recording)")
    n = cfg.window_samples
    windows = np.concatenate(w_chunks) if w_chunks else np.zeros((0, n, 6), np.float32)
    ends = np.concatenate(e_chunks) if e_chunks else np.zeros(0, np.int64)
    return t, np.concatenate(g_chunks), np.concatenate(a_chunks), windows, ends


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
) -> Recording:
    """A :class:`Recording` from raw arrays: gyro ``(n,)``/``(n, 3)``, accel ``(m,)``/``(m, 3)``
    (``merged``: the same instants), ground truth ``(k,)``/``(k, 3)`` in ENU z up, modes in seconds."""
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
    pose_topic: str = "/ground_truth/odom",
) -> Recording:
    """Load an ADVIO folder, an Aalto folder or a bag (``imu_topic``: default its only IMU topic;
    ``pose_topic``: a ``nav_msgs/Odometry`` ground truth in ENU z up) as a :class:`Recording`."""
    cfg = config or EvalConfig()
    root = Path(path)
    if _is_bag(root):
        from deep_speed_ins.bags.reader import read_imu, read_odometry  # noqa: PLC0415 (rosbags is heavy)

        imu = read_imu(root, imu_topic)
        odom = read_odometry(root, pose_topic)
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
        )
    if not (root / "iphone").is_dir():
        raise DataError(f"{root} is neither an ADVIO nor an Aalto sequence folder nor a bag")
    raw = read_raw_sequence(root, ground_truth=cfg.ground_truth)
    return recording_from_arrays(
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
    )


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


def _truth_at(rec: Recording, t_ns: I64) -> F64:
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
    p_first = _truth_at(rec, t_first)
    moved_m = float(np.linalg.norm(p_first[1] - p_first[0]))
    still = moved_m < config.still_speed_mps * config.init_still_s
    t0 = int(rec.imu_t_ns[start])
    half = 250_000_000
    p = _truth_at(rec, np.array([t0 - half, t0, t0 + half], dtype=np.int64))
    lo = max(t0 - half, int(rec.truth_t_ns[0]))
    hi = min(t0 + half, int(rec.truth_t_ns[-1]))
    pl, ph = _truth_at(rec, np.array([lo, hi], dtype=np.int64))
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


# ------------------------------------------------------------------------------------------ speeds


def speed_metrics(
    predicted_mps: F64,
    variance_mps2: F64,
    target_mps: F64,
    modes: NDArray[np.str_],
    mean_baseline_mps: float,
) -> dict[str, Any]:
    """Speed block of the report for ``(B,)`` predictions, variances, labels and mode names."""
    b = int(target_mps.size)
    if b == 0:
        nan = math.nan
        return {
            "rmse_mps": nan,
            "rmse_const_mps": nan,
            "rmse_mean_mps": nan,
            "mean_baseline_mps": mean_baseline_mps,
            "coverage_1sigma": nan,
            "coverage_2sigma": nan,
            "n_windows": 0,
            "by_mode": {},
            "by_mode_n_windows": {},
            "by_mode_const_mps": {},
        }
    const = np.full(b, CONSTANT_BASELINE_MPS)
    out: dict[str, Any] = {
        "rmse_mps": rmse(predicted_mps, target_mps),
        "rmse_const_mps": rmse(const, target_mps),
        "rmse_mean_mps": rmse(np.full(b, mean_baseline_mps), target_mps),
        "mean_baseline_mps": float(mean_baseline_mps),
        "coverage_1sigma": coverage(predicted_mps, target_mps, variance_mps2, 1.0),
        "coverage_2sigma": coverage(predicted_mps, target_mps, variance_mps2, 2.0),
        "n_windows": b,
        "by_mode": {},
        "by_mode_n_windows": {},
        "by_mode_const_mps": {},
    }
    for mode in sorted(set(modes.tolist())):
        sel = modes == mode
        out["by_mode"][mode] = rmse(predicted_mps[sel], target_mps[sel])
        out["by_mode_n_windows"][mode] = int(sel.sum())
        out["by_mode_const_mps"][mode] = rmse(const[sel], target_mps[sel])
    return out


def _cnn_measurements(rec: Recording, model: Any, window_ns: int) -> tuple[list[SpeedMeasurement], Any]:
    """Speed measurements of every window (the node's), and the raw prediction (for the metrics)."""
    from deep_speed_ins.pipeline.core import speed_measurements_from_prediction  # noqa: PLC0415

    if rec.window_data.shape[0] == 0:
        return [], None
    pred = model.predict(rec.window_data)
    return speed_measurements_from_prediction(rec.window_end_ns.tolist(), window_ns, pred), pred


def oracle_measurements(
    t_end_ns: I64,
    window_ns: int,
    speed_mps: F64,
    horizontal_mps: F64,
    vertical_mps: F64,
    *,
    sigma_mps: float,
) -> list[SpeedMeasurement]:
    """:class:`SpeedMeasurement` s of exact window speeds: window ends ``(B,)``, speed, horizontal and
    vertical ``(B,)``, each part with variance ``sigma_mps**2`` (what a CNN speed carries, so the
    filter treats them alike)."""
    var = float(sigma_mps) ** 2
    return [
        SpeedMeasurement(
            t_start_ns=int(t) - window_ns,
            t_end_ns=int(t),
            speed_mps=float(s),
            variance_mps2=var,
            horizontal_mps=float(h),
            horizontal_variance_mps2=var,
            vertical_mps=float(v),
            vertical_variance_mps2=var,
        )
        for t, s, h, v in zip(
            t_end_ns.tolist(), speed_mps.tolist(), horizontal_mps.tolist(), vertical_mps.tolist(), strict=True
        )
    ]


def oracle_speeds(rec: Recording, config: EvalConfig, window_s: float) -> list[SpeedMeasurement]:
    """The ground-truth speed of every window the stream emitted (``rec.window_end_ns``, ``t_start =
    t_end - window_s``): exactly the training label (:func:`deep_speed_ins.data.datasets.window_speed_labels`:
    total, horizontal and vertical), sigma ``config.oracle_sigma_mps``. Windows whose ground truth is
    invalid at either end (:func:`truth_valid_mask`: uncovered, a gap, or within ``jump_margin_s`` of
    a tracking-loss step) get none; a list in window order, possibly empty.

    Raises:
        DataError: when the recording has no ground truth (fewer than 2 samples).
    """
    if rec.truth_t_ns.size < 2:
        raise DataError(f"{rec.name}: no ground truth, so no oracle speeds (mode oracle needs one)")
    window_ns = round(window_s * NS_PER_S)
    ends = rec.window_end_ns
    ok = truth_valid_mask(rec, ends, config) & truth_valid_mask(rec, ends - window_ns, config)
    speed, horizontal, vertical = window_speed_labels(
        ends[ok], window_s, rec.truth_t_ns, rec.truth_position_m, up_axis=2
    )
    return oracle_measurements(
        ends[ok], window_ns, speed, horizontal, vertical, sigma_mps=config.oracle_sigma_mps
    )


# ---------------------------------------------------------------------------------------- filters


@dataclass(frozen=True, eq=False)
class PathResult:
    """One fix-point run: smoothed positions ``(n, 3)`` at grid instants ``t_ns`` ``(n,)``, the 3-D
    errors ``(n,)`` (NaN where the ground truth is invalid), fixes ``(m,)``/``(m, 3)``, and the RMSE."""

    mode: str
    t_ns: I64
    position_m: F64
    error_m: F64
    fix_t_ns: I64
    fix_position_m: F64
    rmse_m: float


@dataclass(frozen=True, eq=False)
class DeadReckoningResult:
    """Forward filter without fixes: positions ``(n, 3)`` at ``t_ns`` ``(n,)`` (every speed instant and
    the end), ground truth there, the yaw found at the start, the metrics, and how many CNN speeds
    the filter received, applied and rejected at its chi-square gate."""

    t_ns: I64
    position_m: F64
    truth_m: F64
    yaw_rad: float
    final_error_m: float
    final_error_pct: float
    ate_m: float
    distance_m: float
    speeds_in: int = 0
    speeds_applied: int = 0
    speeds_rejected_gate: int = 0


def _ekf_config(mode: str, config: EvalConfig, window_s: float) -> EkfConfig:
    base = _FILTER_MODE.get(mode, mode)
    return EkfConfig(
        speed_mode=SpeedMode(base),
        zupt_enabled=mode != "ins_only",
        gating_probability=1.0 if mode == "cnn_no_gate" else EkfConfig.gating_probability,
        constant_speed_mps=config.constant_speed_mps,
        window_s=window_s,
        clone_interval_s=config.hop_s,
        initial_yaw_sigma_rad=config.initial_yaw_sigma_rad,
    )


def _forward(
    rec: Recording,
    init: InitialState,
    speeds: Sequence[SpeedMeasurement],
    cfg: EkfConfig,
    velocity_mps: F64,
) -> tuple[I64, F64, dict[str, int]]:
    """Forward filter from ``init``: positions ``(k, 3)`` after every speed instant and at the end,
    and the filter's counters."""
    t = rec.imu_t_ns[init.start : init.stop]
    g = rec.gyro_rad_s[init.start : init.stop]
    a = rec.accel_mps2[init.start : init.stop]
    ekf = InsEkf(cfg)
    ekf.initialize(int(t[0]), np.array(init.position_m), velocity_mps, init.orientation_wxyz())
    use = [m for m in speeds if t[0] < m.t_end_ns <= t[-1]]
    out_t = np.empty(len(use) + 2, dtype=np.int64)
    out_p = np.empty((len(use) + 2, 3))
    out_t[0], out_p[0] = t[0], np.array(init.position_m)
    i, k = 1, 1
    for m in use:
        j = int(np.searchsorted(t, m.t_end_ns, side="right"))
        if j > i:
            ekf.on_imu_batch(t[i:j], g[i:j], a[i:j])
            i = j
        ekf.on_speed(m)
        out_t[k], out_p[k] = ekf.t_ns, ekf.estimate().position_m
        k += 1
    if i < t.shape[0]:
        ekf.on_imu_batch(t[i:], g[i:], a[i:])
    out_t[k], out_p[k] = ekf.t_ns, ekf.estimate().position_m
    return out_t[: k + 1], out_p[: k + 1], dict(ekf.counters)


def dead_reckoning(
    rec: Recording,
    init: InitialState,
    speeds: Sequence[SpeedMeasurement],
    config: EvalConfig,
    window_s: float,
    *,
    gate: bool = True,
) -> tuple[DeadReckoningResult, InitialState]:
    """Dead reckoning (mode ``cnn``, no fixes) and the initial yaw found on the way.

    Pass 1 starts with yaw 0 and only the vertical ground-truth velocity; its track's first
    ``align_distance_m`` metres are rotated onto the ground truth to give the yaw. Pass 2 starts with
    that yaw and the full ground-truth velocity: its metrics are returned, with ``init`` updated.
    ``gate=False``: the filter's chi-square gate off (the ablation ``dead_reckoning_no_gate``).
    """
    cfg = _ekf_config("cnn" if gate else "cnn_no_gate", config, window_s)
    v = np.array(init.velocity_mps)
    t1, p1, _ = _forward(rec, init, speeds, cfg, np.array([0.0, 0.0, v[2]]))
    truth1 = _truth_at(rec, t1)
    valid1 = truth_valid_mask(rec, t1, config)
    yaw = (
        start_yaw_alignment_rad(p1[valid1], truth1[valid1], config.align_distance_m) if valid1.any() else 0.0
    )
    init2 = replace(init, yaw_rad=yaw)
    t2, p2, counters = _forward(rec, init2, speeds, cfg, v)
    truth2 = _truth_at(rec, t2)
    valid = truth_valid_mask(rec, t2, config)
    valid[0] = True
    last = int(np.flatnonzero(valid)[-1])
    dense_t = rec.imu_t_ns[init.start : init.stop]
    dense_ok = truth_valid_mask(rec, dense_t, config)
    distance = path_length_m(_truth_at(rec, dense_t[dense_ok]))
    final = float(np.linalg.norm(p2[last] - truth2[last]))
    ate = absolute_trajectory_error_m(p2[valid], truth2[valid])
    result = DeadReckoningResult(
        t_ns=t2,
        position_m=p2,
        truth_m=truth2,
        yaw_rad=yaw,
        final_error_m=final,
        final_error_pct=100.0 * final / distance if distance > 0 else math.nan,
        ate_m=ate,
        distance_m=distance,
        speeds_in=int(counters.get("speed_in", 0)),
        speeds_applied=int(counters.get("speed_applied", 0)),
        speeds_rejected_gate=int(counters.get("speed_rejected_gate", 0)),
    )
    return result, init2


def path_experiment(
    rec: Recording,
    init: InitialState,
    mode: str,
    speeds: Sequence[SpeedMeasurement],
    *,
    config: EvalConfig,
    window_s: float,
) -> PathResult:
    """The fix-point experiment for one speed ``mode`` (:data:`PATH_MODES`, :data:`EXTRA_PATH_MODES`);
    ``speeds`` are used by the modes the filter runs as ``cnn`` (``cnn``, ``cnn_no_gate``, ``oracle``)."""
    from deep_speed_ins.ekf.smoother import reconstruct_path  # noqa: PLC0415

    if mode not in PATH_MODES + EXTRA_PATH_MODES:
        raise ConfigError(f"mode must be one of {PATH_MODES + EXTRA_PATH_MODES}, got {mode!r}")
    t = rec.imu_t_ns[init.start : init.stop]
    step = max(1, round(config.fix_interval_s * 100.0))
    fix_idx = np.arange(0, t.shape[0], step)
    fix_ok = truth_valid_mask(rec, t[fix_idx], config)
    fix_t = t[fix_idx][fix_ok]
    fix_p = _truth_at(rec, fix_t)
    cfg = _ekf_config(mode, config, window_s)
    takes_speeds = _FILTER_MODE.get(mode, mode) == SpeedMode.CNN.value
    use = [m for m in speeds if t[0] < m.t_end_ns <= t[-1]] if takes_speeds else []
    traj = reconstruct_path(
        t,
        rec.gyro_rad_s[init.start : init.stop],
        rec.accel_mps2[init.start : init.stop],
        use,
        fix_t,
        fix_p,
        cfg,
        fix_sigma_m=config.fix_sigma_m,
        initial_position_m=np.array(init.position_m),
        initial_velocity_mps=np.array(init.velocity_mps),
        initial_orientation_wxyz=init.orientation_wxyz(),
    )
    valid = truth_valid_mask(rec, traj.t_ns, config)
    err = np.full(traj.t_ns.shape[0], np.nan)
    err[valid] = np.linalg.norm(traj.position_m[valid] - _truth_at(rec, traj.t_ns[valid]), axis=1)
    value = float(np.sqrt(np.mean(err[valid] ** 2))) if valid.any() else math.nan
    return PathResult(mode, traj.t_ns, traj.position_m, err, fix_t, fix_p, value)


# ---------------------------------------------------------------------------------------- sequence


def evaluate_recording(
    rec: Recording,
    model: Any,
    config: EvalConfig,
    *,
    mean_baseline_mps: float,
    path_speeds: dict[str, Sequence[SpeedMeasurement]] | None = None,
    plot: Callable[[Recording, dict[str, Any]], None] | None = None,
    log: Log | None = None,
) -> tuple[dict[str, Any], dict[str, Any]]:
    """Every experiment on one recording with ``model``; returns its report entry and the arrays the
    pooled numbers and plots need (``speed_pred``, ``speed_true``, ``speed_var``, ``modes``,
    ``path_sq_err`` {mode: (sum of squared errors, count)}, ``path_err`` {mode: 2 Hz errors}).

    ``path_speeds`` overrides the speeds given to the filter per mode (e.g. true speeds, for tests;
    ``cnn`` also for the dead reckoning, ``oracle`` also for its dead reckoning); the oracle speeds
    (:func:`oracle_speeds`) need no model. ``plot`` is called with the recording and the per-sequence
    arrays before they are dropped.
    """
    window_s = float(model.window_s)
    window_ns = round(window_s * NS_PER_S)
    t_start = time.perf_counter()
    speeds, pred = _cnn_measurements(rec, model, window_ns)
    ws = rec.labelled
    if len(ws) and pred is not None:
        k = np.searchsorted(rec.window_end_ns, ws.t_end_ns)
        if np.any(k >= rec.window_end_ns.size) or np.any(
            rec.window_end_ns[np.minimum(k, rec.window_end_ns.size - 1)] != ws.t_end_ns
        ):
            raise DataError(f"{rec.name}: labelled windows do not match the stream's windows")
        p_lab = pred.speed_mps[k].astype(np.float64)
        v_lab = pred.variance_mps2[k].astype(np.float64)
    else:
        p_lab = np.zeros(0)
        v_lab = np.zeros(0)
    y_lab = ws.speed_mps.astype(np.float64)
    speed = speed_metrics(p_lab, v_lab, y_lab, ws.mode, mean_baseline_mps)
    init0 = initial_state(rec, config)
    given = {"oracle": oracle_speeds(rec, config, window_s), **(path_speeds or {})}
    if log and not given["oracle"]:
        log(f"{rec.name}: no window has valid ground truth at both ends: mode oracle runs without speeds")
    dr_speeds = given.get("cnn", speeds)
    dr, init = dead_reckoning(rec, init0, dr_speeds, config, window_s)
    dr_ng, _ = dead_reckoning(rec, init0, dr_speeds, config, window_s, gate=False)
    dr_or, _ = dead_reckoning(rec, init0, given["oracle"], config, window_s)
    paths: dict[str, PathResult] = {}
    for mode in PATH_MODES + EXTRA_PATH_MODES:
        paths[mode] = path_experiment(
            rec, init, mode, given.get(mode, speeds), config=config, window_s=window_s
        )
        if log:
            log(f"{rec.name}: path {mode} RMSE {paths[mode].rmse_m:.2f} m")
    truth_all = _truth_at(rec, rec.imu_t_ns[init.start : init.stop])
    ok_all = truth_valid_mask(rec, rec.imu_t_ns[init.start : init.stop], config)
    entry: dict[str, Any] = {
        "name": rec.name,
        "source": rec.source,
        "ground_truth": rec.ground_truth,
        "duration_s": rec.duration_s,
        "distance_m": dr.distance_m,
        "speed": speed,
        "path_rmse_m": {m: paths[m].rmse_m for m in PATH_MODES + EXTRA_PATH_MODES},
        "path": {
            "duration_s": float(rec.imu_t_ns[init.stop - 1] - rec.imu_t_ns[init.start]) / NS_PER_S,
            "n_samples": int(init.stop - init.start),
            "n_valid_truth": int(ok_all.sum()),
            "n_fixes": int(paths["cnn"].fix_t_ns.size),
            "fix_interval_s": config.fix_interval_s,
            "init_still": init.still,
            "imu_quiet_at_start": init.imu_quiet,
            "initial_yaw_rad": init.yaw_rad,
            "initial_roll_pitch_rad": [init.roll_rad, init.pitch_rad],
        },
        "dead_reckoning": {
            "final_error_m": dr.final_error_m,
            "final_error_pct": dr.final_error_pct,
            "ate_m": dr.ate_m,
            "distance_m": dr.distance_m,
            "speeds_in": dr.speeds_in,
            "speeds_applied": dr.speeds_applied,
            "speeds_rejected_gate": dr.speeds_rejected_gate,
        },
        "dead_reckoning_no_gate": {
            "final_error_m": dr_ng.final_error_m,
            "final_error_pct": dr_ng.final_error_pct,
            "ate_m": dr_ng.ate_m,
        },
        "dead_reckoning_oracle": {
            "final_error_m": dr_or.final_error_m,
            "final_error_pct": dr_or.final_error_pct,
            "ate_m": dr_or.ate_m,
            "speeds_in": dr_or.speeds_in,
            "speeds_applied": dr_or.speeds_applied,
            "speeds_rejected_gate": dr_or.speeds_rejected_gate,
        },
        "n_speed_measurements": len(speeds),
        "n_oracle_speeds": len(given["oracle"]),
        "wall_s": 0.0,
    }
    arrays: dict[str, Any] = {
        "speed_pred": p_lab,
        "speed_true": y_lab,
        "speed_var": v_lab,
        "modes": np.asarray(ws.mode),
        "path_sq_err": {},
        "path_err": {},
    }
    for mode, pr in paths.items():
        e = pr.error_m[np.isfinite(pr.error_m)]
        arrays["path_sq_err"][mode] = (float(np.sum(e**2)), int(e.size))
        arrays["path_err"][mode] = e[::50].copy()
    if plot is not None:
        plot(
            rec,
            {
                "paths": paths,
                "dead_reckoning": dr,
                "truth_m": truth_all[::10],
                "window_end_ns": ws.t_end_ns,
                "speed_pred": p_lab,
                "speed_true": y_lab,
                "speed_var": v_lab,
                "modes": ws.mode,
                "entry": entry,
            },
        )
    entry["wall_s"] = time.perf_counter() - t_start
    return entry, arrays


def _median(values: Sequence[float]) -> float:
    finite = [v for v in values if math.isfinite(v)]
    return float(np.median(finite)) if finite else math.nan


def pool_results(entries: Sequence[dict[str, Any]], arrays: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """The report's ``pooled`` block from the per-sequence entries and arrays."""
    pred = np.concatenate([a["speed_pred"] for a in arrays]) if arrays else np.zeros(0)
    true = np.concatenate([a["speed_true"] for a in arrays]) if arrays else np.zeros(0)
    var = np.concatenate([a["speed_var"] for a in arrays]) if arrays else np.zeros(0)
    modes = np.concatenate([a["modes"] for a in arrays]) if arrays else np.zeros(0, dtype=str)
    means = (
        np.concatenate(
            [
                np.full(a["speed_true"].size, e["speed"]["mean_baseline_mps"])
                for e, a in zip(entries, arrays, strict=True)
            ]
        )
        if arrays
        else np.zeros(0)
    )
    out: dict[str, Any] = {"n_sequences": len(entries), "n_windows": int(true.size)}
    if true.size:
        out["speed_rmse_mps"] = rmse(pred, true)
        out["speed_rmse_const_mps"] = rmse(np.full(true.size, CONSTANT_BASELINE_MPS), true)
        out["speed_rmse_mean_mps"] = rmse(means, true)
        out["coverage_1sigma"] = coverage(pred, true, var, 1.0)
        out["coverage_2sigma"] = coverage(pred, true, var, 2.0)
        out["by_mode"] = {
            str(m): {
                "rmse_mps": rmse(pred[modes == m], true[modes == m]),
                "rmse_const_mps": rmse(
                    np.full(int((modes == m).sum()), CONSTANT_BASELINE_MPS), true[modes == m]
                ),
                "coverage_1sigma": coverage(pred[modes == m], true[modes == m], var[modes == m], 1.0),
                "n": int((modes == m).sum()),
            }
            for m in sorted(set(modes.tolist()))
        }
    else:
        out.update(
            speed_rmse_mps=math.nan,
            speed_rmse_const_mps=math.nan,
            speed_rmse_mean_mps=math.nan,
            coverage_1sigma=math.nan,
            coverage_2sigma=math.nan,
            by_mode={},
        )
    # Path numbers pool the sequences that start standing (roll and pitch can be initialised);
    # ``path_rmse_m_all`` pools every sequence.
    still = [e["path"]["init_still"] for e in entries]
    pools = {"path_rmse_m": [a for a, ok in zip(arrays, still, strict=True) if ok], "path_rmse_m_all": arrays}
    for key, pool in pools.items():
        path_k: dict[str, float] = {}
        for mode in PATH_MODES + EXTRA_PATH_MODES:
            s = sum(a["path_sq_err"][mode][0] for a in pool)
            n = sum(a["path_sq_err"][mode][1] for a in pool)
            path_k[mode] = math.sqrt(s / n) if n else math.nan
        out[key] = path_k
    path = out["path_rmse_m"]
    out["path_pool_excluded"] = [e["name"] for e, ok in zip(entries, still, strict=True) if not ok]
    out["path_rmse_m_median"] = {
        m: _median([e["path_rmse_m"][m] for e in entries]) for m in PATH_MODES + EXTRA_PATH_MODES
    }
    for mode in ("cnn", "oracle"):
        out[f"path_rmse_ratio_{mode}_constant"] = (
            path[mode] / path["constant"]
            if path["constant"] and math.isfinite(path["constant"])
            else math.nan
        )
    out["dead_reckoning_final_error_pct_median"] = _median(
        [e["dead_reckoning"]["final_error_pct"] for e in entries]
    )
    out["dead_reckoning_oracle_final_error_pct_median"] = _median(
        [e["dead_reckoning_oracle"]["final_error_pct"] for e in entries]
    )
    out["dead_reckoning_ate_m_median"] = _median([e["dead_reckoning"]["ate_m"] for e in entries])
    out["dead_reckoning_no_gate_final_error_pct_median"] = _median(
        [e["dead_reckoning_no_gate"]["final_error_pct"] for e in entries]
    )
    out["dead_reckoning_speeds_rejected_share"] = sum(
        e["dead_reckoning"]["speeds_rejected_gate"] for e in entries
    ) / max(sum(e["dead_reckoning"]["speeds_in"] for e in entries), 1)
    out["distance_m"] = float(sum(e["distance_m"] for e in entries))
    out["duration_s"] = float(sum(e["duration_s"] for e in entries))
    return out


# ------------------------------------------------------------------------------- cross-validation


@dataclass(frozen=True)
class FoldModel:
    """One leave-sequences-out fold: its test, training and validation sequences, model file."""

    index: int
    test_sequences: tuple[str, ...]
    train_sequences: tuple[str, ...]
    val_sequences: tuple[str, ...]
    path: Path
    key: str
    cached: bool
    wall_s: float
    training_mean_speed_mps: float

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["path"] = str(self.path)
        for k in ("test_sequences", "train_sequences", "val_sequences"):
            d[k] = list(d[k])
        return d


def fold_key(
    train_sequences: Sequence[str],
    val_sequences: Sequence[str],
    train_config: Any,
    windowing: WindowingConfig,
    ground_truth: str,
) -> str:
    """Cache key (16 hex digits) of a fold model: its sequences and the training settings."""
    cfg = {k: v for k, v in asdict(train_config).items() if k != "progress"}
    blob = json.dumps(
        {
            "train": sorted(train_sequences),
            "val": sorted(val_sequences),
            "config": cfg,
            "windowing": asdict(windowing),
            "ground_truth": ground_truth,
            "package_version": __version__,
        },
        sort_keys=True,
    )
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _val_sequences(names: Sequence[str], seed: int) -> list[str]:
    """Held-out training sequences for early stopping, as :func:`training.cross_validate` picks them."""
    from deep_speed_ins.speed.training import sequence_folds  # noqa: PLC0415

    if len(names) < 3:
        return []
    k = min(5, len(names))
    return sequence_folds(names, k)[seed % k]


def prepare_fold_models(
    data: WindowSet,
    folds: int,
    train_config: Any,
    windowing: WindowingConfig,
    cache_dir: Path,
    *,
    ground_truth: str,
    log: Log | None = None,
) -> list[FoldModel]:
    """Train (or reuse from ``cache_dir``) one model per leave-sequences-out fold of ``data``.

    Folds: :func:`deep_speed_ins.speed.training.sequence_folds` (sorted names dealt round-robin). Fold ``k``
    trains with seed ``seed + 1000 k`` and stops early on held-out training sequences (seed
    ``seed + k``), its variance scale fitted there, exactly like the LSO cross-validation of
    :func:`deep_speed_ins.speed.training.cross_validate` that the shipped model's card reports.
    """
    from deep_speed_ins.speed.model_file import save_model  # noqa: PLC0415
    from deep_speed_ins.speed.training import random_window_folds, sequence_folds, train_model  # noqa: PLC0415

    names = data.sequence_names()
    groups = sequence_folds(names, folds)
    cache_dir.mkdir(parents=True, exist_ok=True)
    out: list[FoldModel] = []
    for k, test in enumerate(groups):
        train_names = sorted(n for n in names if n not in test)
        val_names = _val_sequences(train_names, train_config.seed + k)
        key = fold_key(train_names, val_names, train_config, windowing, ground_truth)
        path = cache_dir / f"fold-{key}.safetensors"
        train_all = data.subset(~np.isin(data.sequence, test))
        mean_speed = float(np.mean(train_all.speed_mps))
        start = time.perf_counter()
        cached = path.is_file()
        if not cached:
            if val_names:
                is_val = np.isin(train_all.sequence, val_names)
            else:
                is_val = random_window_folds(len(train_all), 10, train_config.seed + k + 7919) == 0
            cfg_k = replace(train_config, seed=train_config.seed + 1000 * k)
            res = train_model(
                train_all.subset(~is_val), train_all.subset(is_val), cfg_k, desc=f"fold {k + 1}"
            )
            save_model(
                path,
                res.model,
                architecture=train_config.architecture,
                hyperparameters=res.hyperparameters,
                window_s=windowing.window_s,
                rate_hz=windowing.rate_hz,
                normalization=res.normalization,
                extra_metadata={
                    "variance_scale": res.variance_scale,
                    "training": {
                        "data": {
                            "sequences": train_names,
                            "validation_sequences": val_names,
                            "test_sequences": list(test),
                            "ground_truth": ground_truth,
                            "n_windows": len(train_all),
                        },
                        "config": {k2: v for k2, v in asdict(train_config).items() if k2 != "progress"},
                        "windowing": asdict(windowing),
                        "best_epoch": res.best_epoch,
                        "training_mean_speed_mps": mean_speed,
                        "fold_key": key,
                        "command": "deep-speed-ins evaluate --cross-validate",
                    },
                },
            )
        wall = time.perf_counter() - start
        if log:
            log(
                f"fold {k + 1}/{folds} ({', '.join(test)}): "
                f"{'cached' if cached else 'trained'} {path} {wall:.0f} s"
            )
        out.append(
            FoldModel(
                k, tuple(test), tuple(train_names), tuple(val_names), path, key, cached, wall, mean_speed
            )
        )
    return out


# ---------------------------------------------------------------------------------------- driver


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, (np.floating, float)):
        f = float(value)
        return f if math.isfinite(f) else None
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (np.bool_,)):
        return bool(value)
    if isinstance(value, Path):
        return str(value)
    return value


@dataclass
class _RunState:
    entries: list[dict[str, Any]] = field(default_factory=list)
    arrays: list[dict[str, Any]] = field(default_factory=list)


def run_evaluation(
    inputs: Sequence[str | os.PathLike[str]],
    *,
    config: EvalConfig,
    model_path: Path | None = None,
    cross_validate: bool = False,
    folds: int = 5,
    train_config: Any = None,
    fold_cache_dir: Path = Path("eval-out/folds"),
    plots_dir: Path | None = None,
    plot_sequences: Sequence[str] | None = None,
    imu_topic: str | None = None,
    pose_topic: str = "/ground_truth/odom",
    log: Log | None = None,
) -> dict[str, Any]:
    """Evaluate every sequence/bag under ``inputs``; returns the report (module docstring).

    ``model_path``: the model file (default: the shipped model); with ``cross_validate`` one model per
    fold is trained with ``train_config`` (default: the shipped model's training configuration) on
    windows at hop 0.2 s and cached in ``fold_cache_dir``. ``plot_sequences``: names whose per-sequence
    figures go to ``plots_dir`` (default: the first two); pooled figures always go there when given.
    """
    from deep_speed_ins.speed.inference import SpeedEstimator  # noqa: PLC0415
    from deep_speed_ins.speed.model_file import default_model_path, read_metadata  # noqa: PLC0415

    started = time.perf_counter()
    paths = discover_inputs(inputs)
    file_path = Path(model_path) if model_path is not None else default_model_path()
    shipped_meta = read_metadata(file_path)
    model_block: dict[str, Any] = {
        "source": "cross_validated" if cross_validate else "file",
        "path": str(file_path),
        "weights_sha256": shipped_meta.get("weights_sha256"),
        "training_sequences": list(shipped_meta.get("training", {}).get("data", {}).get("sequences") or []),
        "folds": [],
    }
    fold_of: dict[str, FoldModel] = {}
    if cross_validate:
        from deep_speed_ins.speed.training import TrainConfig  # noqa: PLC0415

        if train_config is None:
            stored = dict(shipped_meta.get("training", {}).get("config") or {})
            train_config = TrainConfig(**{**stored, "progress": False})
        windowing = WindowingConfig(
            hop_s=0.2, max_truth_gap_s=config.max_truth_gap_s, max_step_speed_mps=config.max_step_speed_mps
        )
        sets = []
        for p in paths:
            rec_cfg = replace(config, hop_s=0.2)
            sets.append(load_recording(p, rec_cfg, imu_topic=imu_topic, pose_topic=pose_topic).labelled)
            if log:
                log(f"training windows of {p.name}: {len(sets[-1])}")
        data = concat_window_sets(sets)
        del sets
        fold_models = prepare_fold_models(
            data, folds, train_config, windowing, fold_cache_dir, ground_truth=config.ground_truth, log=log
        )
        del data
        for fm in fold_models:
            for name in fm.test_sequences:
                fold_of[name] = fm
        model_block["folds"] = [fm.as_dict() for fm in fold_models]
        model_block["train_config"] = {k: v for k, v in asdict(train_config).items() if k != "progress"}
    wanted = list(plot_sequences) if plot_sequences is not None else [p.name for p in paths[:2]]
    plotter: Callable[[Recording, dict[str, Any]], None] | None = None
    if plots_dir is not None:
        from deep_speed_ins.evaluation import plots  # noqa: PLC0415

        plots_dir.mkdir(parents=True, exist_ok=True)
        out_dir = plots_dir

        def plot_one(rec: Recording, data: dict[str, Any]) -> None:
            if rec.name in wanted:
                plots.plot_sequence(out_dir, rec, data)

        plotter = plot_one

    state = _RunState()
    cache: dict[Path, Any] = {}
    for p in paths:
        rec = load_recording(p, config, imu_topic=imu_topic, pose_topic=pose_topic)
        if cross_validate:
            fm = fold_of[rec.name]
            mpath = fm.path
            trained_on = list(fm.train_sequences)
            mean_speed = fm.training_mean_speed_mps
        else:
            mpath = file_path
            trained_on = model_block["training_sequences"]
            mean_speed = math.nan
        if mpath not in cache:
            cache = {mpath: SpeedEstimator.load(mpath)}
        model = cache[mpath]
        if not math.isfinite(mean_speed):
            meta_mean = model.metadata.get("training", {}).get("training_mean_speed_mps")
            mean_speed = float(meta_mean) if isinstance(meta_mean, (int, float)) else math.nan
        mean_source = "training"
        if not math.isfinite(mean_speed):
            # No training mean known (a model file that does not store one): the sequence's own mean,
            # which favours the baseline.
            mean_source = "own_sequence"
            mean_speed = (
                float(np.mean(rec.labelled.speed_mps)) if len(rec.labelled) else CONSTANT_BASELINE_MPS
            )
        entry, arrays = evaluate_recording(
            rec, model, config, mean_baseline_mps=mean_speed, plot=plotter, log=log
        )
        entry["speed"]["mean_baseline_source"] = mean_source
        entry["model_path"] = str(mpath)
        entry["model_training_sequences"] = trained_on
        entry["in_sample"] = (rec.name in trained_on) if (trained_on or cross_validate) else None
        state.entries.append(entry)
        state.arrays.append(arrays)
        if log:
            s = entry["speed"]
            log(
                f"{rec.name}: speed RMSE {s['rmse_mps']:.3f} m/s (const {s['rmse_const_mps']:.3f}), path "
                f"none/const/cnn {entry['path_rmse_m']['none']:.2f}/{entry['path_rmse_m']['constant']:.2f}/"
                f"{entry['path_rmse_m']['cnn']:.2f} m (oracle {entry['path_rmse_m']['oracle']:.2f}), "
                f"DR {entry['dead_reckoning']['final_error_pct']:.1f} % "
                f"(oracle {entry['dead_reckoning_oracle']['final_error_pct']:.1f}), "
                f"{entry['wall_s']:.0f} s"
            )
        del rec
    pooled = pool_results(state.entries, state.arrays)
    if plots_dir is not None:
        from deep_speed_ins.evaluation import plots  # noqa: PLC0415

        plots.plot_pooled(plots_dir, state.arrays)
    report = {
        "report_version": REPORT_VERSION,
        "package_version": __version__,
        "ground_truth": config.ground_truth,
        "config": asdict(config),
        "model": model_block,
        "sequences": state.entries,
        "pooled": pooled,
        "wall_s": time.perf_counter() - started,
    }
    out: dict[str, Any] = _jsonable(report)
    return out
