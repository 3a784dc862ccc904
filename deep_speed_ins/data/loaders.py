"""Loading recordings as training / evaluation windows: ADVIO and Aalto sequence folders (CSV), bags
with a ground-truth odometry topic, and simulated recordings; discovery of sequence folders."""

from __future__ import annotations

import os
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from deep_speed_ins.bags.messages import stamp_to_ns
from deep_speed_ins.data.datasets import (
    WindowingConfig,
    WindowSet,
    concat_window_sets,
    load_csv,
    read_labels,
    seconds_to_ns,
    windows_from_arrays,
)
from deep_speed_ins.data.velocity_labels import device_orientations, fit_mounting, fit_world_rotation
from deep_speed_ins.errors import BagError, ConfigError, DataError
from deep_speed_ins.geometry import quat_mul, quat_normalize
from deep_speed_ins.units import NS_PER_S

__all__ = [
    "RawSequence",
    "device_orientation_of",
    "discover_sequences",
    "load_aalto_sequence",
    "load_advio_sequence",
    "load_bag",
    "load_many",
    "load_sequence",
    "load_simulation",
    "mode_intervals",
    "read_raw_sequence",
]

_AALTO_IMU_KIND = 34  # row kinds in the Aalto data.csv
_AALTO_POSE_KIND = 7
MAX_MOUNTING_RELATIVE_RESIDUAL = 0.05
"""Velocity labels only where the camera -> IMU gyro fit leaves under 5 % of the rate energy."""

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]
I64 = NDArray[np.int64]


class RawSequence(NamedTuple):
    """One recording folder as read from its CSV files, before any resampling.

    Stamps are integer ns on the recording's clock, rows sorted by time; values are as recorded
    (device frame, rad/s and m/s^2). The ground truth is y up, as both datasets store it:
    ``truth_position_yup_m`` ``(k, 3)`` and ``truth_orientation_wxyz`` ``(k, 4)``: the orientation of
    the ARKit *camera* frame (not the IMU's; :func:`deep_speed_ins.data.velocity_labels.fit_mounting`
    relates them), for the Aalto pose rows built from their Euler angles ``(rx, ry, rz)`` as
    ``Ry Rx Rz`` (ARKit's ``eulerAngles`` order; checked by the gyro fit, see models/README.md).
    ``merged``: gyro and accel share their instants. ``pressure_*``: the barometer (ADVIO's
    ``iphone/barometer.csv``, kPa there, Pa here), None where the folder has none.
    """

    name: str
    source: str
    ground_truth: str
    merged: bool
    gyro_t_ns: I64
    gyro_rad_s: F64
    accel_t_ns: I64
    accel_mps2: F64
    truth_t_ns: I64
    truth_position_yup_m: F64
    truth_orientation_wxyz: F64 | None
    labels: list[tuple[float, float, str]]
    pressure_t_ns: I64 | None = None
    pressure_pa: F64 | None = None


def read_raw_sequence(
    folder: str | os.PathLike[str], *, ground_truth: str = "pose", source: str | None = None
) -> RawSequence:
    """Read an ADVIO or Aalto sequence folder (module docstring, ``../shared/data/README.md``).

    ``ground_truth`` (ADVIO only; Aalto recordings carry ARKit poses): ``"pose"``
    (``ground-truth/pose.csv``) or ``"arkit"`` (``iphone/arkit.csv``). ``source``: ``"advio"`` or
    ``"aalto"`` to read that layout (a missing file is then named), None to tell them apart by
    their files. Raises :class:`DataError` with one line when a file is missing or malformed.
    """
    root = Path(folder)
    if ground_truth not in ("pose", "arkit"):
        raise ConfigError(f"ground_truth must be 'pose' or 'arkit', got {ground_truth!r}")
    if source not in (None, "advio", "aalto"):
        raise ConfigError(f"source must be 'advio', 'aalto' or None, got {source!r}")
    labels_path = root / "labels.csv"
    if source is None:
        if (root / "iphone" / "accelerometer.csv").is_file():
            source = "advio"
        elif (root / "iphone" / "imu-gyro.csv").is_file():
            source = "aalto"
        else:
            raise DataError(f"{root} is neither an ADVIO nor an Aalto sequence folder")
    if source == "advio":
        accel = load_csv(root / "iphone" / "accelerometer.csv", 4)
        gyro = load_csv(root / "iphone" / "gyro.csv", 4)
        truth_path = (
            root / "ground-truth" / "pose.csv" if ground_truth == "pose" else root / "iphone" / "arkit.csv"
        )
        truth = load_csv(truth_path, 8)
        t0_s = float(min(accel[0, 0], gyro[0, 0]))
        t_last_s = float(max(accel[-1, 0], gyro[-1, 0]))
        baro_path = root / "iphone" / "barometer.csv"
        baro = load_csv(baro_path, 2) if baro_path.is_file() else None
        return RawSequence(
            name=root.name,
            source="advio",
            ground_truth=ground_truth,
            merged=False,
            gyro_t_ns=seconds_to_ns(gyro[:, 0]),
            gyro_rad_s=gyro[:, 1:4],
            accel_t_ns=seconds_to_ns(accel[:, 0]),
            accel_mps2=accel[:, 1:4],
            truth_t_ns=seconds_to_ns(truth[:, 0]),
            truth_position_yup_m=truth[:, 1:4],
            truth_orientation_wxyz=truth[:, 4:8],
            labels=read_labels(labels_path, t0_s, t_last_s) if labels_path.is_file() else [],
            pressure_t_ns=None if baro is None else seconds_to_ns(baro[:, 0]),
            pressure_pa=None if baro is None else baro[:, 1] * 1000.0,
        )
    data = load_csv(root / "iphone" / "imu-gyro.csv", 6)
    imu = data[data[:, 1] == _AALTO_IMU_KIND]
    pose = data[data[:, 1] == _AALTO_POSE_KIND]
    if imu.shape[0] < 2 or pose.shape[0] < 2 or data.shape[1] < 8:
        raise DataError(
            f"{root}: imu-gyro.csv needs >= 8 columns and IMU (34) and pose (7) rows, "
            f"got {data.shape[1]} columns, {imu.shape[0]} and {pose.shape[0]} rows"
        )
    if not np.all(np.isfinite(imu[:, :8])):
        raise DataError(f"{root}: imu-gyro.csv: non-finite IMU values")
    t_ns = seconds_to_ns(imu[:, 0])
    return RawSequence(
        name=root.name,
        source="aalto",
        ground_truth="arkit",
        merged=True,
        gyro_t_ns=t_ns,
        gyro_rad_s=imu[:, 2:5],
        accel_t_ns=t_ns,
        accel_mps2=imu[:, 5:8],
        truth_t_ns=seconds_to_ns(pose[:, 0]),
        truth_position_yup_m=pose[:, 3:6],
        truth_orientation_wxyz=_arkit_euler_to_quat(pose[:, 6:9]),
        labels=(
            read_labels(labels_path, float(imu[0, 0]), float(imu[-1, 0])) if labels_path.is_file() else []
        ),
    )


def _arkit_euler_to_quat(euler_rad: F64) -> F64:
    """Quaternions ``(k, 4)`` of ARKit Euler angles ``(k, 3)`` ``(rx, ry, rz)``: ``R = Ry Rx Rz``."""
    half = 0.5 * euler_rad
    c, s = np.cos(half), np.sin(half)
    zeros = np.zeros(euler_rad.shape[0])
    qx = np.stack([c[:, 0], s[:, 0], zeros, zeros], axis=1)
    qy = np.stack([c[:, 1], zeros, s[:, 1], zeros], axis=1)
    qz = np.stack([c[:, 2], zeros, zeros, s[:, 2]], axis=1)
    return quat_normalize(quat_mul(quat_mul(qy, qx), qz))


def device_orientation_of(raw: RawSequence) -> tuple[tuple[I64, F64] | None, int, dict[str, Any]]:
    """The IMU-frame orientation of ``raw`` for velocity labels: ``((t_ns, q_nd) or None,
    truth_offset_ns, report)``; None when the orientation is missing or the gyro fit is poor."""
    if raw.truth_orientation_wxyz is None:
        return None, 0, {"method": "none", "reason": "no ground-truth orientation"}
    try:
        fit = fit_mounting(raw.gyro_t_ns, raw.gyro_rad_s, raw.truth_t_ns, raw.truth_orientation_wxyz)
    except DataError as err:
        return None, 0, {"method": "none", "reason": str(err)}
    report: dict[str, Any] = {"method": "gyro-aligned camera->IMU rotation (Kabsch)", **fit.as_dict()}
    if fit.relative_residual > MAX_MOUNTING_RELATIVE_RESIDUAL:
        report["reason"] = f"relative residual above {MAX_MOUNTING_RELATIVE_RESIDUAL}: no velocity labels"
        return None, 0, report
    offset_ns = round(fit.time_offset_s * NS_PER_S)
    q_nd = device_orientations(raw.truth_orientation_wxyz, fit)
    try:
        world = fit_world_rotation(
            raw.truth_t_ns,
            raw.truth_position_yup_m,
            up_axis=1,
            orientation_t_ns=raw.truth_t_ns,
            q_nd=q_nd,
            accel_t_ns=raw.accel_t_ns,
            accel_mps2=raw.accel_mps2,
            truth_offset_ns=offset_ns,
        )
    except DataError as err:
        return None, 0, {**report, "reason": str(err)}
    report.update(world.as_dict())
    report["method"] += " + accel-aligned attitude-world -> position-world rotation (Kabsch)"
    return (raw.truth_t_ns, device_orientations(raw.truth_orientation_wxyz, fit, world)), offset_ns, report


def _windows_of(raw: RawSequence, config: WindowingConfig | None) -> WindowSet:
    orientation, offset_ns, velocity_report = device_orientation_of(raw)
    return windows_from_arrays(
        raw.name,
        raw.gyro_t_ns,
        raw.gyro_rad_s,
        raw.accel_t_ns,
        raw.accel_mps2,
        truth_t_ns=raw.truth_t_ns,
        position_m=raw.truth_position_yup_m,
        config=config,
        up_axis=1,
        labels=raw.labels,
        merged=raw.merged,
        source=raw.source,
        ground_truth=raw.ground_truth,
        device_orientation=orientation,
        truth_offset_ns=offset_ns,
        velocity_label=velocity_report,
        pressure=(
            None
            if raw.pressure_t_ns is None or raw.pressure_pa is None
            else (raw.pressure_t_ns, raw.pressure_pa)
        ),
    )


def load_advio_sequence(
    folder: str | os.PathLike[str],
    *,
    ground_truth: str = "pose",
    config: WindowingConfig | None = None,
) -> WindowSet:
    """Load an ADVIO sequence folder (``iphone/accelerometer.csv``, ``iphone/gyro.csv``, ...).

    ``ground_truth``: ``"pose"`` (``ground-truth/pose.csv``, the default) or ``"arkit"``
    (``iphone/arkit.csv``; tracking losses screened out). Both have y up.
    """
    return _windows_of(read_raw_sequence(folder, ground_truth=ground_truth, source="advio"), config)


def load_aalto_sequence(
    folder: str | os.PathLike[str], *, config: WindowingConfig | None = None
) -> WindowSet:
    """Load an Aalto recording (``iphone/imu-gyro.csv``: kind 34 = IMU rows, kind 7 = ARKit pose rows).

    IMU rows are ``t, 34, gx, gy, gz, ax, ay, az, ...`` (aligned gyro/accel); pose rows are
    ``t, 7, frame, x, y, z, ...`` (ARKit, y up, tracking losses screened out).
    """
    return _windows_of(read_raw_sequence(folder, source="aalto"), config)


_POSE_TYPES = (
    "nav_msgs/msg/Odometry",
    "geometry_msgs/msg/PoseStamped",
    "geometry_msgs/msg/PoseWithCovarianceStamped",
    "nav_msgs/Odometry",
    "geometry_msgs/PoseStamped",
    "geometry_msgs/PoseWithCovarianceStamped",
)


def _position_of(msg: Any) -> Any:
    pose = msg.pose
    return pose.pose.position if hasattr(pose, "pose") else pose.position


def load_bag(
    path: str | os.PathLike[str],
    *,
    imu_topic: str,
    pose_topic: str,
    config: WindowingConfig | None = None,
    name: str | None = None,
    labels: Sequence[tuple[float, float, str]] = (),
) -> WindowSet:
    """Load a rosbag2 folder or ROS 1 ``.bag`` with a ``sensor_msgs/Imu`` and a pose topic.

    The pose topic is ``nav_msgs/Odometry``, ``geometry_msgs/PoseStamped`` or
    ``PoseWithCovarianceStamped`` in an ENU (z up) frame; header stamps are used for both. The IMU is
    taken as REP-145 (as ``sensor_msgs/Imu`` defines it) and checked like every other source.
    """
    from rosbags.highlevel import AnyReader  # noqa: PLC0415  (heavy import, only for bags)

    bag = Path(path)
    if not bag.exists():
        raise BagError(f"bag {bag} does not exist")
    try:
        with AnyReader([bag]) as reader:
            imu_conns = [c for c in reader.connections if c.topic == imu_topic]
            pose_conns = [c for c in reader.connections if c.topic == pose_topic]
            if not imu_conns:
                raise BagError(f"{bag}: no topic {imu_topic!r}")
            if not pose_conns:
                raise BagError(f"{bag}: no topic {pose_topic!r}")
            if pose_conns[0].msgtype not in _POSE_TYPES:
                raise BagError(f"{bag}: {pose_topic!r} is {pose_conns[0].msgtype}, not a pose/odometry type")
            n_imu = sum(c.msgcount for c in imu_conns)
            n_pose = sum(c.msgcount for c in pose_conns)
            imu_t = np.empty(n_imu, dtype=np.int64)
            imu_v = np.empty((n_imu, 6))
            pose_t = np.empty(n_pose, dtype=np.int64)
            pose_p = np.empty((n_pose, 3))
            i = j = 0
            for conn, _, raw in reader.messages(connections=imu_conns + pose_conns):
                msg: Any = reader.deserialize(raw, conn.msgtype)
                if conn.topic == imu_topic:
                    w, f = msg.angular_velocity, msg.linear_acceleration
                    imu_t[i] = stamp_to_ns(msg.header.stamp)
                    imu_v[i] = (w.x, w.y, w.z, f.x, f.y, f.z)
                    i += 1
                else:
                    p = _position_of(msg)
                    pose_t[j] = stamp_to_ns(msg.header.stamp)
                    pose_p[j] = (p.x, p.y, p.z)
                    j += 1
    except BagError:
        raise
    except Exception as err:  # rosbags raises many reader/deserialisation error types
        raise BagError(
            f"{bag}: unreadable bag ({str(err).splitlines()[0] if str(err) else type(err).__name__})"
        ) from err
    imu_t, imu_v, pose_t, pose_p = imu_t[:i], imu_v[:i], pose_t[:j], pose_p[:j]
    if i < 2 or j < 2:
        raise BagError(f"{bag}: needs >= 2 IMU and pose messages, got {i} and {j}")
    o_imu = np.argsort(imu_t, kind="stable")
    o_pose = np.argsort(pose_t, kind="stable")
    t_ns = imu_t[o_imu]
    return windows_from_arrays(
        name or bag.stem,
        t_ns,
        imu_v[o_imu, 0:3],
        t_ns,
        imu_v[o_imu, 3:6],
        truth_t_ns=pose_t[o_pose],
        position_m=pose_p[o_pose],
        config=config,
        up_axis=2,
        labels=labels,
        merged=True,
        source="bag",
        ground_truth=f"bag:{pose_topic}",
    )


def mode_intervals(
    t_ns: I64, mode_index: NDArray[np.int64], names: Sequence[str]
) -> list[tuple[float, float, str]]:
    """Runs of equal ``mode_index`` ``(m,)`` at instants ``t_ns`` ``(m,)`` as ``(start_s, end_s, name)``."""
    if t_ns.size == 0:
        return []
    change = np.flatnonzero(np.diff(mode_index) != 0) + 1
    starts = np.concatenate([[0], change])
    ends = np.concatenate([change, [t_ns.size - 1]])
    return [
        (float(t_ns[a]) / NS_PER_S, float(t_ns[b]) / NS_PER_S + 1e-9, str(names[int(mode_index[a])]))
        for a, b in zip(starts, ends, strict=True)
    ]


def load_simulation(
    recording: Any,
    *,
    config: WindowingConfig | None = None,
    name: str | None = None,
    pressure: tuple[I64, F64] | None = None,
) -> WindowSet:
    """Windows and labels of a :class:`deep_speed_ins.sim.simulator.SimRecording` (ENU, z up);
    ``pressure`` (e.g. its ``barometer()``) gives the windows their barometric vertical speed."""
    from deep_speed_ins.sim.simulator import MODE_NAMES  # noqa: PLC0415

    return windows_from_arrays(
        name or f"sim-{recording.scenario}-{recording.seed}",
        recording.imu_t_ns,
        recording.gyro_rad_s,
        recording.imu_t_ns,
        recording.accel_mps2,
        truth_t_ns=recording.truth_t_ns,
        position_m=recording.position_m,
        config=config,
        up_axis=2,
        labels=mode_intervals(recording.truth_t_ns, recording.mode, MODE_NAMES),
        merged=True,
        source="simulator",
        ground_truth="simulator",
        device_orientation=(recording.truth_t_ns, recording.orientation_wxyz),
        velocity_label={"method": "simulator truth"},
        pressure=pressure,
    )


def discover_sequences(root: str | os.PathLike[str]) -> list[Path]:
    """ADVIO and Aalto sequence folders under ``root`` (itself a sequence, or a tree holding them)."""
    base = Path(root)
    if _kind_of(base) is not None:
        return [base]
    found = sorted(
        p.parent.parent for p in base.rglob("iphone/*.csv") if _kind_of(p.parent.parent) is not None
    )
    return sorted(set(found))


def _kind_of(folder: Path) -> str | None:
    if (folder / "iphone" / "accelerometer.csv").is_file() and (folder / "iphone" / "gyro.csv").is_file():
        return "advio"
    if (folder / "iphone" / "imu-gyro.csv").is_file():
        return "aalto"
    return None


def load_sequence(
    folder: str | os.PathLike[str],
    *,
    config: WindowingConfig | None = None,
    ground_truth: str = "pose",
) -> WindowSet:
    """Load an ADVIO or Aalto sequence folder, telling them apart by their files."""
    p = Path(folder)
    kind = _kind_of(p)
    if kind == "advio":
        return load_advio_sequence(p, ground_truth=ground_truth, config=config)
    if kind == "aalto":
        return load_aalto_sequence(p, config=config)
    raise DataError(f"{p} is neither an ADVIO nor an Aalto sequence folder")


def load_many(
    folders: Iterable[str | os.PathLike[str]],
    *,
    config: WindowingConfig | None = None,
    ground_truth: str = "pose",
) -> WindowSet:
    """All sequences found under ``folders`` (see :func:`discover_sequences`), concatenated."""
    sets = [
        load_sequence(seq, config=config, ground_truth=ground_truth)
        for folder in folders
        for seq in discover_sequences(folder)
    ]
    if not sets:
        raise DataError("no ADVIO or Aalto sequences found")
    return concat_window_sets(sets)
