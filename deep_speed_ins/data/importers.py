"""Real recordings -> rosbag2 bags: ADVIO and Aalto folders to ``/imu`` and ``/ground_truth/odom``.

The CSV files are read with the loaders' readers of :mod:`deep_speed_ins.data.datasets` (seconds ->
integer nanoseconds by rounding, rows sorted by time), and the accelerometer is taken as it is there:
already m/s^2 specific force with the REP-145 sign (the check :func:`~deep_speed_ins.data.datasets.
check_accel_convention` is run and reported, nothing is flipped).

IMU (``sensor_msgs/Imu``, ``frame_id`` ``imu_link``, no orientation: ``orientation_covariance[0] = -1``,
the other covariances zero = unknown, REP-145):

* ADVIO records accelerometer (~102 Hz) and gyroscope (100 Hz) at different instants. By default they
  are aligned by :class:`~deep_speed_ins.imu.stream.ImuStream` onto its absolute-time 100 Hz grid (the
  resampling the nodes, the replay and training all use) and ``/imu`` carries the grid samples,
  stamped with the grid instants of the recording clock. Replaying such a bag therefore reproduces the
  training loader's windows bit for bit (the stream copies on-grid samples exactly); gaps longer than
  ``max_gap_s`` stay gaps. With ``split`` the raw streams are kept instead, with their recorded stamps,
  as ``/accel`` (``geometry_msgs/AccelStamped``) and ``/gyro`` (``geometry_msgs/TwistStamped``), the
  split input of the nodes (``input_mode:=split``) and of the replay.
* The Aalto ``imu-gyro.csv`` IMU rows are already aligned: ``/imu`` carries them with their recorded
  stamps.

Ground truth (``nav_msgs/Odometry`` on ``/ground_truth/odom``, ``frame_id`` ``map``, ``child_frame_id``
``ground_truth``): the dataset's position turned from its y-up frame into a z-up one (``x, y, z ->
x, -z, y``, a rotation of +90 degrees about x, so the frame stays right-handed; the heading is the
dataset's, not the filter's). The ADVIO orientation is rotated the same way; it is the reference's
orientation, not the IMU's (see :mod:`deep_speed_ins.data.datasets`). The Aalto ARKit rows carry no usable
orientation: identity with the rotation variances -1 (unknown). The twist is not provided: zeros with
twist variances -1. Stamps are the recording clock (seconds since the start of the sequence).

The data is CC BY-NC and not ours: write bags outside the repository (tests use ``tmp_path``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray

from deep_speed_ins.bags.codec import CdrRows, encode_imu_batch, encode_odometry_batch, encode_vector_batch
from deep_speed_ins.bags.messages import (
    MSGTYPE_ACCEL_STAMPED,
    MSGTYPE_IMU,
    MSGTYPE_ODOMETRY,
    MSGTYPE_TWIST_STAMPED,
    TOPIC_GROUND_TRUTH,
    TOPIC_IMU,
    UNKNOWN_VARIANCE,
)
from deep_speed_ins.bags.storage import STORAGES
from deep_speed_ins.bags.writer import BagWriter
from deep_speed_ins.data.datasets import check_accel_convention
from deep_speed_ins.data.loaders import read_raw_sequence
from deep_speed_ins.errors import BagError, ConfigError, DataError
from deep_speed_ins.geometry import quat_mul, quat_normalize
from deep_speed_ins.imu.config import ImuStreamConfig
from deep_speed_ins.imu.stream import ImuStream
from deep_speed_ins.units import NS_PER_S

__all__ = [
    "GROUND_TRUTH_CHILD_FRAME",
    "GROUND_TRUTH_FRAME",
    "IMU_FRAME",
    "SOURCES",
    "TOPIC_ACCEL",
    "TOPIC_GYRO",
    "ImportSummary",
    "import_aalto",
    "import_advio",
    "import_recording",
    "y_up_to_z_up",
]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

SOURCES: Final[tuple[str, ...]] = ("advio", "aalto")
TOPIC_ACCEL: Final = "/accel"
TOPIC_GYRO: Final = "/gyro"
IMU_FRAME: Final = "imu_link"
GROUND_TRUTH_FRAME: Final = "map"
GROUND_TRUTH_CHILD_FRAME: Final = "ground_truth"
_AALTO_IMU_KIND: Final = 34
_AALTO_POSE_KIND: Final = 7
_CHUNK_NS: Final = 10 * NS_PER_S
# +90 degrees about x: (x, y, z)_y-up -> (x, -z, y)_z-up.
_Q_Y_UP_TO_Z_UP: Final = np.array([math.cos(math.pi / 4), math.sin(math.pi / 4), 0.0, 0.0])


@dataclass(frozen=True)
class ImportSummary:
    """What an import wrote. ``imu_layout``: ``grid`` (aligned onto the stream grid), ``recorded``
    (one stream, recorded stamps) or ``split`` (raw accel and gyro topics)."""

    path: Path
    storage: str
    source: str
    imu_layout: str
    topics: dict[str, int]
    start_s: float
    end_s: float
    accel_check: dict[str, Any]
    grid_counters: dict[str, int] | None = None
    labels: tuple[tuple[float, float, str], ...] = ()

    @property
    def duration_s(self) -> float:
        """Span of the IMU stamps."""
        return self.end_s - self.start_s

    def format(self) -> str:
        """One paragraph for the command line."""
        topics = ", ".join(f"{t} {n}" for t, n in sorted(self.topics.items()))
        check = self.accel_check
        sign = "REP-145 sign" if check["rep145"] else "NOT the REP-145 sign"
        text = (
            f"Wrote {self.path} ({self.storage}) from {self.source}: {topics}; IMU {self.imu_layout}, "
            f"{self.duration_s:.1f} s (stamps {self.start_s:.3f}..{self.end_s:.3f} s). Accelerometer at rest "
            f"{check['norm_mps2']:.2f} m/s^2 ({sign})."
        )
        if self.grid_counters is not None and self.grid_counters.get("gaps", 0):
            gaps, lost = self.grid_counters["gaps"], self.grid_counters["grid_lost"]
            text += f" {gaps} gap(s) left unfilled ({lost} samples)."
        return text


def y_up_to_z_up(
    position_m: FloatArray, orientation_wxyz: FloatArray | None = None
) -> tuple[FloatArray, FloatArray | None]:
    """Positions (n, 3) and orientations (n, 4) of a y-up frame in the z-up frame (module docstring)."""
    p = np.column_stack((position_m[:, 0], -position_m[:, 2], position_m[:, 1]))
    if orientation_wxyz is None:
        return p, None
    return p, quat_normalize(quat_mul(_Q_Y_UP_TO_Z_UP, orientation_wxyz))


def _check_out(out: Path, storage: str) -> None:
    if storage not in STORAGES:
        raise ConfigError(f"storage must be one of {', '.join(STORAGES)}, got {storage!r}")
    if out.exists():
        raise BagError(f"{out} already exists; not overwriting")


def _accel_report(
    t_a: IntArray, a: FloatArray, t_g: IntArray, g: FloatArray, labels: list[tuple[float, float, str]]
) -> dict[str, Any]:
    still = [
        (round(s * NS_PER_S), round(e * NS_PER_S))
        for s, e, mode in labels
        if mode == "standing" and e - s >= 1.0
    ]
    c = check_accel_convention(t_a, a, t_g, g, still_intervals_ns=still)
    return {
        "mean_mps2": [round(v, 3) for v in c.mean_mps2],
        "norm_mps2": round(c.norm_mps2, 3),
        "rep145": c.rep145,
        "still_interval_s": [round(v, 2) for v in c.still_interval_s],
    }


def _ground_truth_raws(t_ns: IntArray, p: FloatArray, q: FloatArray | None) -> CdrRows:
    n = t_ns.shape[0]
    pose_cov = np.zeros((n, 6, 6))
    if q is None:
        q = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
        pose_cov[:, [3, 4, 5], [3, 4, 5]] = UNKNOWN_VARIANCE
    twist_cov = np.zeros((6, 6))
    twist_cov[np.arange(6), np.arange(6)] = UNKNOWN_VARIANCE
    zeros = np.zeros((n, 3))
    return encode_odometry_batch(
        t_ns,
        p,
        q,
        zeros,
        zeros,
        pose_covariance=pose_cov,
        twist_covariance=twist_cov,
        frame_id=GROUND_TRUTH_FRAME,
        child_frame_id=GROUND_TRUTH_CHILD_FRAME,
    )


def _write_in_chunks(writer: BagWriter, streams: list[tuple[str, str, IntArray, Any]]) -> None:
    """Write ``(topic, msgtype, t_ns, encode(sel) -> raws)`` streams merged by time, 10 s at a time."""
    if not streams:
        return
    start = min(int(t[0]) for _, _, t, _ in streams if t.size)
    end = max(int(t[-1]) for _, _, t, _ in streams if t.size)
    for lo in range(start, end + 1, _CHUNK_NS):
        batches = []
        for topic, msgtype, t, encode in streams:
            sel = slice(int(np.searchsorted(t, lo)), int(np.searchsorted(t, lo + _CHUNK_NS)))
            if sel.stop > sel.start:
                batches.append((topic, msgtype, t[sel], encode(sel)))
        writer.write_raw(batches)


def _strictly_increasing(t_ns: IntArray, *arrays: FloatArray) -> tuple[IntArray, tuple[FloatArray, ...]]:
    """Drop rows whose stamp repeats the previous one (a bag's header stamps should increase)."""
    keep = np.concatenate(([True], np.diff(t_ns) > 0))
    return t_ns[keep], tuple(a[keep] for a in arrays)


def import_advio(
    folder: str | Path,
    out: str | Path,
    *,
    storage: str = "mcap",
    split: bool = False,
    ground_truth: str = "pose",
    stream_config: ImuStreamConfig | None = None,
) -> ImportSummary:
    """An ADVIO sequence folder to a bag (module docstring). ``ground_truth``: ``pose`` (ground-truth/
    pose.csv) or ``arkit`` (iphone/arkit.csv)."""
    root, outp = Path(folder), Path(out)
    _check_out(outp, storage)
    if ground_truth not in ("pose", "arkit"):
        raise ConfigError(f"ground_truth must be 'pose' or 'arkit', got {ground_truth!r}")
    raw = read_raw_sequence(root, ground_truth=ground_truth, source="advio")
    assert raw.truth_orientation_wxyz is not None
    t_a, (a,) = _strictly_increasing(raw.accel_t_ns, raw.accel_mps2)
    t_g, (g,) = _strictly_increasing(raw.gyro_t_ns, raw.gyro_rad_s)
    t_truth, (p_yup, q_yup) = _strictly_increasing(
        raw.truth_t_ns, raw.truth_position_yup_m, raw.truth_orientation_wxyz
    )
    t0_s, t1_s = float(min(t_a[0], t_g[0])) / NS_PER_S, float(max(t_a[-1], t_g[-1])) / NS_PER_S
    truth_file = Path("ground-truth/pose.csv") if ground_truth == "pose" else Path("iphone/arkit.csv")
    labels = raw.labels
    check = _accel_report(t_a, a, t_g, g, labels)
    p, q_or_none = y_up_to_z_up(p_yup, q_yup)
    assert q_or_none is not None
    q = q_or_none
    streams: list[tuple[str, str, IntArray, Any]] = [
        (TOPIC_GROUND_TRUTH, MSGTYPE_ODOMETRY, t_truth, lambda s: _ground_truth_raws(t_truth[s], p[s], q[s]))
    ]
    grid_counters: dict[str, int] | None = None
    if split:
        streams += [
            (
                TOPIC_ACCEL,
                MSGTYPE_ACCEL_STAMPED,
                t_a,
                lambda s: encode_vector_batch(MSGTYPE_ACCEL_STAMPED, t_a[s], a[s], frame_id=IMU_FRAME),
            ),
            (
                TOPIC_GYRO,
                MSGTYPE_TWIST_STAMPED,
                t_g,
                lambda s: encode_vector_batch(MSGTYPE_TWIST_STAMPED, t_g[s], g[s], frame_id=IMU_FRAME),
            ),
        ]
        layout = "split"
        start_s, end_s = t0_s, t1_s
    else:
        stream = ImuStream(stream_config or ImuStreamConfig(), emit_samples=True, emit_windows=False)
        stream.push_gyro_batch(t_g, g)
        stream.push_accel_batch(t_a, a)
        grid = stream.pop_samples()
        if grid.t_ns.shape[0] == 0:
            raise DataError(f"{root}: the accelerometer and gyroscope never overlap; nothing to write")
        grid_counters = stream.counters
        t_i, w_i, f_i = grid.t_ns, grid.gyro_rad_s, grid.accel_mps2
        streams.append(
            (
                TOPIC_IMU,
                MSGTYPE_IMU,
                t_i,
                lambda s: encode_imu_batch(t_i[s], w_i[s], f_i[s], frame_id=IMU_FRAME),
            )
        )
        layout = "grid"
        start_s, end_s = float(t_i[0]) / NS_PER_S, float(t_i[-1]) / NS_PER_S
    with BagWriter(outp, storage) as writer:
        _write_in_chunks(writer, streams)
    return ImportSummary(
        path=outp,
        storage=storage,
        source=f"advio ({root.name}, ground truth {truth_file})",
        imu_layout=layout,
        topics={topic: int(t.shape[0]) for topic, _, t, _ in streams},
        start_s=start_s,
        end_s=end_s,
        accel_check=check,
        grid_counters=grid_counters,
        labels=tuple(labels),
    )


def import_aalto(folder: str | Path, out: str | Path, *, storage: str = "mcap") -> ImportSummary:
    """An Aalto recording (``iphone/imu-gyro.csv``) to a bag (module docstring)."""
    root, outp = Path(folder), Path(out)
    _check_out(outp, storage)
    raw = read_raw_sequence(root, source="aalto")
    t_i, (w, f) = _strictly_increasing(raw.gyro_t_ns, raw.gyro_rad_s, raw.accel_mps2)
    t_p, (p_yup,) = _strictly_increasing(raw.truth_t_ns, raw.truth_position_yup_m)
    t0_s, t1_s = float(t_i[0]) / NS_PER_S, float(t_i[-1]) / NS_PER_S
    labels = raw.labels
    check = _accel_report(t_i, f, t_i, w, labels)
    p, _ = y_up_to_z_up(p_yup)
    streams: list[tuple[str, str, IntArray, Any]] = [
        (TOPIC_IMU, MSGTYPE_IMU, t_i, lambda s: encode_imu_batch(t_i[s], w[s], f[s], frame_id=IMU_FRAME)),
        (TOPIC_GROUND_TRUTH, MSGTYPE_ODOMETRY, t_p, lambda s: _ground_truth_raws(t_p[s], p[s], None)),
    ]
    with BagWriter(outp, storage) as writer:
        _write_in_chunks(writer, streams)
    return ImportSummary(
        path=outp,
        storage=storage,
        source=f"aalto ({root.name}, ground truth ARKit)",
        imu_layout="recorded",
        topics={topic: int(t.shape[0]) for topic, _, t, _ in streams},
        start_s=t0_s,
        end_s=t1_s,
        accel_check=check,
        labels=tuple(labels),
    )


def import_recording(source: str, folder: str | Path, out: str | Path, **options: Any) -> ImportSummary:
    """:func:`import_advio` or :func:`import_aalto` by ``source`` (one of :data:`SOURCES`)."""
    if source == "advio":
        return import_advio(folder, out, **options)
    if source == "aalto":
        unknown = sorted(set(options) - {"storage"})
        if unknown:
            raise ConfigError(f"aalto import takes no {', '.join(unknown)} option")
        return import_aalto(folder, out, **options)
    raise ConfigError(f"unknown source {source!r}; expected one of {', '.join(SOURCES)}")
