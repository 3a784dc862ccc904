"""Reading rosbag2 bags (mcap or sqlite3) and ROS 1 ``.bag`` files, writing rosbag2, with ``rosbags``;
no rclpy.

Messages use the ROS 2 Jazzy type store:

* ``sensor_msgs/msg/Imu`` (:func:`imu_message`): body-frame angular rate and specific force. Without an
  orientation, ``orientation_covariance[0] = -1`` (REP-145); a covariance of all zeros means unknown.
* ``nav_msgs/msg/Odometry`` (:func:`odometry_message`): pose in ``frame_id``, twist in the body frame
  ``child_frame_id`` (REP-105/nav_msgs convention).
* ``geometry_msgs/msg/TwistWithCovarianceStamped`` (:func:`speed_message`) carries a window speed:
  ``linear.x`` = speed with variance ``covariance[0]``; ``linear.y`` / ``linear.z`` = its horizontal /
  vertical parts with ``covariance[7]`` / ``[14]``. A component that is not provided is NaN with
  variance -1, so it cannot be mistaken for a measurement; the angular part and every other covariance
  entry are 0 (the layout ``speed_node`` publishes, as the README documents).

Data time is the **header stamp** (integer nanoseconds); the writers also use it as the message log
time. Readers return messages in log-time order. Every failure to open, write or parse a bag (missing
path, corrupt file, unknown storage, missing topic, wrong type) raises :class:`BagError` with a
one-line message.

ROS 1 bags (a file named ``.bag`` or starting with the ``#ROSBAG V2.0`` magic; storage ``"rosbag1"``)
are read with ``rosbags.rosbag1`` and every message is converted on reading, byte level, to the ROS 2
CDR of the same type (``Typestore.ros1_to_cdr`` with the Jazzy store: the ``Header.seq`` field is
dropped, stamps and everything else are copied). Everything downstream (:class:`BagStream`, the batch
decoders, :func:`read_imu` ...) therefore sees exactly what a rosbag2 bag of the same data gives, byte
for byte, and the rosbag2 paths (the mcap batch fast path included) are unchanged. Supported: every type
whose ROS 1 definition hash (the connection's md5sum) is Noetic's and whose Noetic and Jazzy wire formats
agree, among them ``sensor_msgs/Imu``, ``nav_msgs/Odometry``, ``geometry_msgs/TwistWithCovarianceStamped``,
``AccelStamped``, ``TwistStamped`` and ``Vector3Stamped``. A topic of any other type (unknown, or a
non-standard definition under a standard name) is listed with its type and its messages are yielded
with empty data, which no decoder accepts, so nothing is misread (:attr:`BagStream.unconverted` names
such topics; ``read_*`` and ``replay`` refuse one as their input, with one line); a message that does
not convert is yielded empty too and counted as undecodable. rosbags reads a ROS 1 bag through its
index, so one without (truncated, a cut index, a recorder that died) is refused with one line; damage
found while reading the chunks ends the read where it is, as for rosbag2. Output is always rosbag2
(:class:`BagWriter`).
"""

from __future__ import annotations

import collections
import contextlib
import functools
import io
import itertools
import math
import shutil
import sqlite3
import struct
from collections.abc import Callable, Collection, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray
from rosbags.interfaces import Connection, Nodetype
from rosbags.rosbag1 import Reader as Ros1Reader
from rosbags.rosbag1 import ReaderError as Ros1ReaderError
from rosbags.rosbag2 import Reader, ReaderError, StoragePlugin, Writer, WriterError
from rosbags.rosbag2.enums import CompressionMode
from rosbags.rosbag2.storage_mcap import McapReader, McapWriter
from rosbags.rosbag2.storage_mcap import decompress as mcap_decompress
from rosbags.rosbag2.storage_mcap import msgsrc as mcap_msgsrc
from rosbags.rosbag2.storage_mcap import write_record as mcap_write_record
from rosbags.rosbag2.storage_mcap import write_string as mcap_write_string
from rosbags.serde import SerdeError
from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.store import Typestore

from deep_speed_ins.errors import BagError
from deep_speed_ins.geometry import quat_conj, quat_rotate
from deep_speed_ins.sim.simulator import SimRecording
from deep_speed_ins.units import NS_PER_S

__all__ = [
    "MSGTYPE_ACCEL_STAMPED",
    "MSGTYPE_IMU",
    "MSGTYPE_ODOMETRY",
    "MSGTYPE_SPEED",
    "MSGTYPE_TWIST_STAMPED",
    "MSGTYPE_VECTOR3_STAMPED",
    "STORAGES",
    "STORAGE_ROS1",
    "TOPIC_GROUND_TRUTH",
    "TOPIC_IMU",
    "TOPIC_ODOM",
    "TOPIC_SPEED",
    "BagStream",
    "BagSummary",
    "BagWriter",
    "DecodedVectors",
    "ImuArrays",
    "OdometryArrays",
    "RawBatch",
    "RawMessage",
    "SpeedArrays",
    "TopicSummary",
    "decode_accel_batch",
    "decode_gyro_batch",
    "decode_imu_batch",
    "decode_odometry_batch",
    "encode_imu_batch",
    "encode_odometry_batch",
    "encode_speed_batch",
    "encode_vector_batch",
    "imu_message",
    "odometry_message",
    "read_imu",
    "read_odometry",
    "read_speed",
    "speed_message",
    "summarize_bag",
    "typestore",
    "write_recording",
]

TOPIC_IMU = "/imu"
TOPIC_GROUND_TRUTH = "/ground_truth/odom"
TOPIC_SPEED = "/speed"
TOPIC_ODOM = "/odom"

MSGTYPE_IMU = "sensor_msgs/msg/Imu"
MSGTYPE_ODOMETRY = "nav_msgs/msg/Odometry"
MSGTYPE_SPEED = "geometry_msgs/msg/TwistWithCovarianceStamped"
MSGTYPE_ACCEL_STAMPED = "geometry_msgs/msg/AccelStamped"
MSGTYPE_VECTOR3_STAMPED = "geometry_msgs/msg/Vector3Stamped"
MSGTYPE_TWIST_STAMPED = "geometry_msgs/msg/TwistStamped"

STORAGES: tuple[str, ...] = ("mcap", "sqlite3")
_PLUGINS = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}
_SUFFIXES = {".mcap": "mcap", ".db3": "sqlite3"}
STORAGE_ROS1 = "rosbag1"
"""The storage name of a ROS 1 bag (read only; never an output storage)."""
_ROS1_MAGIC = b"#ROSBAG V2.0\n"
_UNKNOWN_VARIANCE = -1.0

# What a corrupt or truncated bag makes rosbags raise besides its own errors.
_READ_ERRORS = (
    ReaderError,
    Ros1ReaderError,
    SerdeError,  # malformed CDR in a message that must be deserialised
    OSError,
    ValueError,
    KeyError,
    IndexError,
    TypeError,
    AssertionError,
    EOFError,
    struct.error,
    OverflowError,  # rosbags seeking by a garbage record length in a damaged mcap chunk
    RuntimeError,  # lz4.frame reporting a damaged compressed chunk (ROS 1 or mcap)
)

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
Message = Any  # a rosbags message dataclass instance


@functools.cache
def typestore() -> Typestore:
    """The ROS 2 Jazzy type store (created once)."""
    return get_typestore(Stores.ROS2_JAZZY)


# --------------------------------------------------------------------------------------------------
# Records.


class ImuArrays(NamedTuple):
    """IMU samples: t_ns (n,) header stamps, gyro_rad_s (n, 3), accel_mps2 (n, 3)."""

    t_ns: IntArray
    gyro_rad_s: FloatArray
    accel_mps2: FloatArray


class OdometryArrays(NamedTuple):
    """Odometry: t_ns (n,), position_m (n, 3), orientation_wxyz (n, 4), velocity_body_mps (n, 3),
    angular_rate_body_rad_s (n, 3), pose_covariance (n, 6, 6), twist_covariance (n, 6, 6), and the
    frame ids of the first message."""

    t_ns: IntArray
    position_m: FloatArray
    orientation_wxyz: FloatArray
    velocity_body_mps: FloatArray
    angular_rate_body_rad_s: FloatArray
    pose_covariance: FloatArray
    twist_covariance: FloatArray
    frame_id: str
    child_frame_id: str


class SpeedArrays(NamedTuple):
    """Speeds, each (n,): NaN values with variance -1 where a component was not provided."""

    t_ns: IntArray
    speed_mps: FloatArray
    variance_mps2: FloatArray
    horizontal_mps: FloatArray
    horizontal_variance_mps2: FloatArray
    vertical_mps: FloatArray
    vertical_variance_mps2: FloatArray
    frame_id: str


@dataclass(frozen=True)
class TopicSummary:
    """One topic of a bag."""

    name: str
    msgtype: str
    count: int


@dataclass(frozen=True)
class BagSummary:
    """What a bag holds; times are message log times (ns)."""

    path: Path
    storage: str
    topics: tuple[TopicSummary, ...]
    start_ns: int
    end_ns: int

    @property
    def message_count(self) -> int:
        """Total number of messages."""
        return sum(t.count for t in self.topics)

    @property
    def duration_s(self) -> float:
        """Time from the first to the last message."""
        return max(0, self.end_ns - self.start_ns) / NS_PER_S

    def count(self, topic: str) -> int:
        """Messages on ``topic`` (0 when absent)."""
        return sum(t.count for t in self.topics if t.name == topic)


# --------------------------------------------------------------------------------------------------
# Message construction (one function per message type).


def _stamp(t_ns: int) -> Message:
    if t_ns < 0:
        raise BagError(f"stamps must be non-negative nanoseconds, got {t_ns}")
    sec, nanosec = divmod(int(t_ns), NS_PER_S)
    return typestore().types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec)


def _header(t_ns: int, frame_id: str) -> Message:
    return typestore().types["std_msgs/msg/Header"](stamp=_stamp(t_ns), frame_id=frame_id)


def _vector3(v: FloatArray) -> Message:
    return typestore().types["geometry_msgs/msg/Vector3"](x=float(v[0]), y=float(v[1]), z=float(v[2]))


def _quaternion(q_wxyz: FloatArray) -> Message:
    w, x, y, z = (float(c) for c in q_wxyz)
    return typestore().types["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w)


def _stamp_ns(header: Message) -> int:
    return int(header.stamp.sec) * NS_PER_S + int(header.stamp.nanosec)


def imu_message(
    t_ns: int,
    gyro_rad_s: ArrayLike,
    accel_mps2: ArrayLike,
    *,
    frame_id: str = "imu_link",
    gyro_covariance: ArrayLike | None = None,
    accel_covariance: ArrayLike | None = None,
    orientation_wxyz: ArrayLike | None = None,
    orientation_covariance: ArrayLike | None = None,
) -> Message:
    """A ``sensor_msgs/msg/Imu``; vectors (3,), quaternion (4,) ``[w, x, y, z]``, covariances (3, 3) or (9,).

    Covariances default to zeros (unknown). Without an orientation the quaternion is identity and
    ``orientation_covariance[0] = -1`` (no orientation estimate, REP-145).
    """
    cls = typestore().types[MSGTYPE_IMU]
    if orientation_wxyz is None:
        orientation = _quaternion(np.array([1.0, 0.0, 0.0, 0.0]))
        orientation_cov = np.zeros(9)
        orientation_cov[0] = _UNKNOWN_VARIANCE
    else:
        orientation = _quaternion(np.asarray(orientation_wxyz, dtype=np.float64))
        orientation_cov = _cov9(orientation_covariance)
    return cls(
        header=_header(t_ns, frame_id),
        orientation=orientation,
        orientation_covariance=orientation_cov,
        angular_velocity=_vector3(np.asarray(gyro_rad_s, dtype=np.float64)),
        angular_velocity_covariance=_cov9(gyro_covariance),
        linear_acceleration=_vector3(np.asarray(accel_mps2, dtype=np.float64)),
        linear_acceleration_covariance=_cov9(accel_covariance),
    )


def odometry_message(
    t_ns: int,
    position_m: ArrayLike,
    orientation_wxyz: ArrayLike,
    velocity_body_mps: ArrayLike,
    angular_rate_body_rad_s: ArrayLike,
    *,
    pose_covariance: ArrayLike | None = None,
    twist_covariance: ArrayLike | None = None,
    frame_id: str = "odom",
    child_frame_id: str = "base_link",
) -> Message:
    """A ``nav_msgs/msg/Odometry``: position (3,), ``q`` (4,) in ``frame_id``; twist (3,) + (3,) in the
    body frame ``child_frame_id``; covariances (6, 6) or (36,), default zeros."""
    ts = typestore().types
    p = np.asarray(position_m, dtype=np.float64)
    pose = ts["geometry_msgs/msg/Pose"](
        position=ts["geometry_msgs/msg/Point"](x=float(p[0]), y=float(p[1]), z=float(p[2])),
        orientation=_quaternion(np.asarray(orientation_wxyz, dtype=np.float64)),
    )
    twist = ts["geometry_msgs/msg/Twist"](
        linear=_vector3(np.asarray(velocity_body_mps, dtype=np.float64)),
        angular=_vector3(np.asarray(angular_rate_body_rad_s, dtype=np.float64)),
    )
    return ts[MSGTYPE_ODOMETRY](
        header=_header(t_ns, frame_id),
        child_frame_id=child_frame_id,
        pose=ts["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=_cov36(pose_covariance)),
        twist=ts["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=_cov36(twist_covariance)),
    )


def speed_message(
    t_ns: int,
    speed_mps: float,
    variance_mps2: float,
    *,
    frame_id: str = "imu_link",
    horizontal: tuple[float, float] | None = None,
    vertical: tuple[float, float] | None = None,
) -> Message:
    """A ``geometry_msgs/msg/TwistWithCovarianceStamped`` holding a window speed (module docstring), the
    layout ``speed_node`` publishes.

    ``horizontal`` / ``vertical`` are ``(speed_mps, variance_mps2)`` or None (NaN, variance -1).
    """
    ts = typestore().types
    nan = math.nan
    hx, hv = horizontal if horizontal is not None else (nan, _UNKNOWN_VARIANCE)
    vx, vv = vertical if vertical is not None else (nan, _UNKNOWN_VARIANCE)
    cov = np.zeros(36)
    cov[[0, 7, 14]] = [variance_mps2, hv, vv]
    twist = ts["geometry_msgs/msg/Twist"](
        linear=_vector3(np.array([speed_mps, hx, vx], dtype=np.float64)),
        angular=_vector3(np.zeros(3)),
    )
    return ts[MSGTYPE_SPEED](
        header=_header(t_ns, frame_id),
        twist=ts["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=cov),
    )


def _cov9(cov: ArrayLike | None) -> FloatArray:
    if cov is None:
        return np.zeros(9)
    arr = np.asarray(cov, dtype=np.float64).reshape(-1)
    if arr.shape != (9,):
        raise BagError(f"a 3x3 covariance must have 9 elements, got {arr.size}")
    return arr.copy()


def _cov36(cov: ArrayLike | None) -> FloatArray:
    if cov is None:
        return np.zeros(36)
    arr = np.asarray(cov, dtype=np.float64).reshape(-1)
    if arr.shape != (36,):
        raise BagError(f"a 6x6 covariance must have 36 elements, got {arr.size}")
    return arr.copy()


# --------------------------------------------------------------------------------------------------
# Array validation for the batch writers.


def _stamps(name: str, t_ns: ArrayLike) -> IntArray:
    t = np.asarray(t_ns)
    if t.ndim != 1 or not (np.issubdtype(t.dtype, np.integer) or t.size == 0):
        raise BagError(f"{name}: t_ns must be a 1-D integer array of nanoseconds, got {t.dtype} {t.shape}")
    if t.size and t.min() < 0:
        raise BagError(f"{name}: t_ns must be non-negative")
    return np.asarray(t, dtype=np.int64)


def _rows(name: str, what: str, value: ArrayLike, n: int, width: int) -> FloatArray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (n, width):
        raise BagError(f"{name}: {what} must have shape ({n}, {width}), got {arr.shape}")
    return arr


def _diag_variances(name: str, what: str, variance: ArrayLike | None, n: int) -> FloatArray | None:
    """Variance as a scalar, (3,) or (n, 3) -> (n, 9) diagonal covariances; None -> None (zeros)."""
    if variance is None:
        return None
    var = np.asarray(variance, dtype=np.float64)
    try:
        per_axis = np.broadcast_to(var, (n, 3))
    except ValueError as err:
        raise BagError(f"{name}: {what} must be a scalar, (3,) or ({n}, 3), got {var.shape}") from err
    out = np.zeros((n, 9))
    out[:, [0, 4, 8]] = per_axis
    return out


def _matrices(name: str, what: str, cov: ArrayLike | None, n: int) -> FloatArray | None:
    """(6, 6) or (n, 6, 6) -> (n, 36); None -> None (zeros)."""
    if cov is None:
        return None
    arr = np.asarray(cov, dtype=np.float64)
    try:
        full = np.broadcast_to(arr, (n, 6, 6))
    except ValueError as err:
        raise BagError(f"{name}: {what} must be (6, 6) or ({n}, 6, 6), got {arr.shape}") from err
    return np.asarray(full.reshape(n, 36), dtype=np.float64)


def _component(
    name: str, what: str, value: tuple[ArrayLike, ArrayLike] | None, n: int
) -> tuple[FloatArray, FloatArray] | None:
    if value is None:
        return None
    if len(value) != 2:
        raise BagError(f"{name}: {what} must be (speed_mps, variance_mps2)")
    speed = np.asarray(value[0], dtype=np.float64)
    var = np.asarray(value[1], dtype=np.float64)
    if speed.shape != (n,) or var.shape != (n,):
        raise BagError(f"{name}: {what} speeds and variances must have shape ({n},)")
    return speed, var


# --------------------------------------------------------------------------------------------------
# Writing.


class BagWriter:
    """Writes a new rosbag2 bag; a context manager.

    ``path`` is the bag directory (it must not exist); ``storage`` is ``"mcap"`` (default) or
    ``"sqlite3"``. Connections are added on the first message of each topic. Leaving the ``with``
    block closes the bag (index and metadata written); leaving it through an exception removes the
    unfinished bag, so no half-written bag is left behind. Each ``write_*`` writes a batch: one
    message per row, log time = header stamp.
    """

    def __init__(self, path: str | Path, storage: str = "mcap") -> None:
        self.path = Path(path)
        if storage not in _PLUGINS:
            raise BagError(f"unknown bag storage {storage!r}; expected one of {', '.join(STORAGES)}")
        if self.path.exists():
            raise BagError(f"{self.path} already exists; not overwriting")
        self.storage = storage
        try:
            self._writer = Writer(self.path, version=Writer.VERSION_LATEST, storage_plugin=_PLUGINS[storage])
        except (WriterError, OSError) as err:
            raise BagError(f"cannot create bag {self.path}: {err}") from err
        self._connections: dict[str, tuple[str, Connection]] = {}
        self._open = False

    def __enter__(self) -> BagWriter:
        try:
            self._writer.open()
        except (WriterError, OSError) as err:
            raise BagError(f"cannot create bag {self.path}: {err}") from err
        self._open = True
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self._open = False
        if exc_type is None:
            try:
                self._writer.close()
            except (WriterError, OSError) as err:
                self._discard()
                raise BagError(f"cannot finish bag {self.path}: {err}") from err
        else:
            self._discard()

    def _discard(self) -> None:
        try:
            self._writer.abort()
        finally:
            shutil.rmtree(self.path, ignore_errors=True)

    def _connection(self, topic: str, msgtype: str) -> Connection:
        if not self._open:
            raise BagError(f"bag {self.path} is not open; use BagWriter in a with block")
        known = self._connections.get(topic)
        if known is not None:
            if known[0] != msgtype:
                raise BagError(f"topic {topic} already holds {known[0]}, cannot write {msgtype}")
            return known[1]
        try:
            conn = self._writer.add_connection(topic, msgtype, typestore=typestore())
        except WriterError as err:
            raise BagError(f"cannot add topic {topic} to {self.path}: {err}") from err
        self._connections[topic] = (msgtype, conn)
        return conn

    def write_imu(
        self,
        topic: str,
        t_ns: ArrayLike,
        gyro_rad_s: ArrayLike,
        accel_mps2: ArrayLike,
        *,
        frame_id: str = "imu_link",
        gyro_variance: ArrayLike | None = None,
        accel_variance: ArrayLike | None = None,
        orientation_wxyz: ArrayLike | None = None,
    ) -> None:
        """``sensor_msgs/Imu`` messages: t_ns (n,), gyro (n, 3), accel (n, 3), orientation (n, 4) or None;
        variances a scalar, (3,) or (n, 3) (diagonal covariance), None = zeros (unknown)."""
        t = _stamps("write_imu", t_ns)
        raws = encode_imu_batch(
            t,
            gyro_rad_s,
            accel_mps2,
            frame_id=frame_id,
            gyro_variance=gyro_variance,
            accel_variance=accel_variance,
            orientation_wxyz=orientation_wxyz,
        )
        self.write_raw([(topic, MSGTYPE_IMU, t, raws)])

    def write_odometry(  # noqa: PLR0917  (the six arrays of an Odometry message)
        self,
        topic: str,
        t_ns: ArrayLike,
        position_m: ArrayLike,
        orientation_wxyz: ArrayLike,
        velocity_body_mps: ArrayLike,
        angular_rate_body_rad_s: ArrayLike,
        *,
        pose_covariance: ArrayLike | None = None,
        twist_covariance: ArrayLike | None = None,
        frame_id: str = "odom",
        child_frame_id: str = "base_link",
    ) -> None:
        """``nav_msgs/Odometry`` messages: t_ns (n,), position (n, 3), orientation (n, 4), body-frame twist
        (n, 3) + (n, 3); covariances (6, 6) for all or (n, 6, 6), None = zeros."""
        t = _stamps("write_odometry", t_ns)
        raws = encode_odometry_batch(
            t,
            position_m,
            orientation_wxyz,
            velocity_body_mps,
            angular_rate_body_rad_s,
            pose_covariance=pose_covariance,
            twist_covariance=twist_covariance,
            frame_id=frame_id,
            child_frame_id=child_frame_id,
        )
        self.write_raw([(topic, MSGTYPE_ODOMETRY, t, raws)])

    def write_speed(
        self,
        topic: str,
        t_ns: ArrayLike,
        speed_mps: ArrayLike,
        variance_mps2: ArrayLike,
        *,
        frame_id: str = "imu_link",
        horizontal: tuple[ArrayLike, ArrayLike] | None = None,
        vertical: tuple[ArrayLike, ArrayLike] | None = None,
    ) -> None:
        """Speed messages (:func:`speed_message` layout): t_ns, speed, variance (n,); ``horizontal`` /
        ``vertical`` = ``(speed (n,), variance (n,))`` or None (NaN, variance -1)."""
        t = _stamps("write_speed", t_ns)
        raws = encode_speed_batch(
            t, speed_mps, variance_mps2, frame_id=frame_id, horizontal=horizontal, vertical=vertical
        )
        self.write_raw([(topic, MSGTYPE_SPEED, t, raws)])

    def write_raw(self, batches: Sequence[tuple[str, str, ArrayLike, Sequence[bytes | memoryview]]]) -> None:
        """Write already serialised CDR messages: ``(topic, msgtype, t_ns (n,), raws (n,))`` batches,
        merged by log time ``t_ns`` (ties keep the order of ``batches``, then of each batch).

        ``raws`` come from the ``encode_*_batch`` functions or straight from another bag.
        """
        conns = [self._connection(topic, msgtype) for topic, msgtype, _, _ in batches]
        stamps = [_stamps(f"write_raw {topic}", t) for topic, _, t, _ in batches]
        for (topic, _, _, raws), t in zip(batches, stamps, strict=True):
            if len(raws) != t.shape[0]:
                raise BagError(f"write_raw {topic}: {t.shape[0]} stamps but {len(raws)} messages")
        if not stamps:
            return
        all_t = np.concatenate(stamps)
        kind = np.concatenate([np.full(t.shape[0], k, dtype=np.int64) for k, t in enumerate(stamps)])
        index = np.concatenate([np.arange(t.shape[0], dtype=np.int64) for t in stamps])
        order = np.argsort(all_t, kind="stable")
        storage = self._writer.storage
        try:
            if isinstance(storage, McapWriter) and self._writer.compression_mode == CompressionMode.NONE:
                ids = np.array([c.id for c in conns], dtype=np.int64)[kind[order]]
                data = [
                    batches[k][3][i] for k, i in zip(kind[order].tolist(), index[order].tolist(), strict=True)
                ]
                _mcap_write_sorted(self._writer, storage, ids, all_t[order], data)
                return
            write = self._writer.write
            rows = zip(all_t[order].tolist(), kind[order].tolist(), index[order].tolist(), strict=True)
            for t_ns, k, i in rows:
                write(conns[k], t_ns, batches[k][3][i])
        except (WriterError, OSError) as err:
            raise BagError(f"cannot write to {self.path}: {err}") from err

    def write_interleaved(self, streams: Sequence[tuple[str, str, Iterable[tuple[int, Message]]]]) -> None:
        """Write several ``(topic, msgtype, items)`` streams merged in stamp order.

        ``items`` yields ``(t_ns, message)`` with messages from :func:`imu_message`,
        :func:`odometry_message` or :func:`speed_message`; ties keep the order of ``streams``.
        """
        conns = [self._connection(topic, msgtype) for topic, msgtype, _ in streams]
        store = typestore()
        merged: list[tuple[int, int, Message]] = []
        for k, (_, _, items) in enumerate(streams):
            merged.extend((t, k, msg) for t, msg in items)
        merged.sort(key=lambda item: (item[0], item[1]))
        try:
            for t_ns, k, msg in merged:
                self._writer.write(conns[k], t_ns, store.serialize_cdr(msg, streams[k][1]))
        except (WriterError, OSError) as err:
            raise BagError(f"cannot write to {self.path}: {err}") from err


_MCAP_MESSAGE_HEADER = np.dtype(
    [("op", "u1"), ("length", "<u8"), ("channel", "<u2"), ("sequence", "<u4"), ("log", "<u8"), ("pub", "<u8")]
)  # packed: the opcode and record length, then the Message record's fixed fields (31 bytes)
_MCAP_CHUNK_BYTES = 2**20  # rosbags closes a chunk once it holds more than this


def _mcap_write_sorted(
    writer: Writer, storage: McapWriter, channel_ids: IntArray, t_ns: IntArray, raws: list[Any]
) -> None:
    """Append Message records (sorted by log time) to rosbags' mcap storage in one pass per chunk:
    byte for byte what ``writer.write`` does message by message (record layout, chunk boundaries,
    chunk index, statistics, the metadata's counts and time span; no message compression), without
    its per-message Python."""
    m = len(raws)
    if m == 0:
        return
    lengths = np.fromiter((len(r) for r in raws), dtype=np.int64, count=m)
    size = _MCAP_MESSAGE_HEADER.itemsize
    record = size + lengths
    head = np.zeros(m, dtype=_MCAP_MESSAGE_HEADER)
    head["op"] = 0x05
    head["length"] = size - 9 + lengths
    head["channel"] = channel_ids
    head["log"] = t_ns
    head["pub"] = t_ns
    headers = memoryview(head.tobytes())
    start = 0
    while start < m:
        chunk = storage.chunk
        pos0 = chunk.bio.tell()
        ends = pos0 + np.cumsum(record[start:])
        over = np.flatnonzero(ends > _MCAP_CHUNK_BYTES)
        stop = start + int(over[0]) + 1 if over.shape[0] else m
        offsets = np.concatenate(([pos0], ends[: stop - start - 1])).tolist()
        parts: list[Any] = []
        for i in range(start, stop):
            parts.append(headers[size * i : size * (i + 1)])
            parts.append(raws[i])
        chunk.bio.write(b"".join(parts))
        seg_t = t_ns[start:stop]
        t_min, t_max = int(seg_t.min()), int(seg_t.max())
        chunk.message_start_time = min(chunk.message_start_time, t_min)
        chunk.message_end_time = max(chunk.message_end_time, t_max)
        storage.message_start_time = min(storage.message_start_time, t_min)
        storage.message_end_time = max(storage.message_end_time, t_max)
        writer.min_timestamp = min(writer.min_timestamp, t_min)
        writer.max_timestamp = max(writer.max_timestamp, t_max)
        seg_ids = channel_ids[start:stop]
        stamps = seg_t.tolist()
        for cid in dict.fromkeys(seg_ids.tolist()):  # first-appearance order, as the index is written
            rows = np.flatnonzero(seg_ids == cid).tolist()
            chunk.msgs[cid].extend((stamps[r], offsets[r]) for r in rows)
            storage.channel_stats[cid] += len(rows)
            writer.counts[cid] += len(rows)
        if over.shape[0]:
            _mcap_close_chunk(storage)
        start = stop


def _mcap_close_chunk(storage: McapWriter) -> None:
    """``storage.close_chunk()`` (rosbags 0.11, uncompressed chunks) byte for byte, with the message
    index entries written by numpy instead of two ``write_uint64`` calls per message."""
    chunk = storage.chunk
    rec = io.BytesIO()
    rec.write(struct.pack("<QQQI", chunk.message_start_time, chunk.message_end_time, chunk.bio.tell(), 0))
    compressed = storage.compressor(chunk.bio.getvalue())
    mcap_write_string(rec, storage.compression)
    rec.write(struct.pack("<Q", len(compressed)))
    rec.write(compressed)
    chunk_start = storage.bio.tell()
    mcap_write_record(storage.bio, 0x06, rec)
    chunk_end = storage.bio.tell()
    offsets: list[tuple[int, int]] = []
    for cid, msgs in chunk.msgs.items():
        offsets.append((cid, storage.bio.tell()))
        rec = io.BytesIO()
        rec.write(struct.pack("<HI", cid, len(msgs) * 16))
        rec.write(np.array(msgs, dtype="<u8").reshape(-1).tobytes())
        mcap_write_record(storage.bio, 0x07, rec)
    rec = io.BytesIO()
    rec.write(
        struct.pack(
            "<QQQQI",
            chunk.message_start_time,
            chunk.message_end_time,
            chunk_start,
            chunk_end - chunk_start,
            len(offsets) * 10,
        )
    )
    for cid, offset in offsets:
        rec.write(struct.pack("<HQ", cid, offset))
    rec.write(struct.pack("<Q", storage.bio.tell() - chunk_end))
    mcap_write_string(rec, storage.compression)
    rec.write(struct.pack("<QQ", len(compressed), chunk.bio.tell()))
    storage.chunks.append(rec)
    storage.chunk = type(chunk)(2**63 - 1, 0, io.BytesIO(), collections.defaultdict(list))


def write_recording(
    path: str | Path,
    recording: SimRecording,
    storage: str = "mcap",
    *,
    ground_truth_every: int = 1,
) -> BagSummary:
    """Write a :class:`deep_speed_ins.sim.simulator.SimRecording` to a new bag and summarise it.

    ``/imu``: the measured samples (header stamp = ``imu_t_ns``, frame ``imu_link``, covariance diagonal
    = the white-noise variance of the noise model). ``/ground_truth/odom``: every
    ``ground_truth_every``-th truth sample, pose in ``odom`` (the ENU navigation frame), twist in the
    device frame ``imu_link``, covariances zero.
    """
    if not isinstance(ground_truth_every, int) or ground_truth_every < 1:
        raise BagError(f"ground_truth_every must be a positive int, got {ground_truth_every!r}")
    rec = recording
    noise = rec.config.noise
    gyro_var = noise.gyro_noise_std_rad_s(rec.imu_rate_hz) ** 2
    accel_var = noise.accel_noise_std_mps2(rec.imu_rate_hz) ** 2
    sel = slice(None, None, ground_truth_every)
    q = rec.orientation_wxyz[sel]
    velocity_body = quat_rotate(quat_conj(q), rec.velocity_mps[sel])
    imu = encode_imu_batch(
        rec.imu_t_ns,
        rec.gyro_rad_s,
        rec.accel_mps2,
        frame_id="imu_link",
        gyro_variance=gyro_var,
        accel_variance=accel_var,
    )
    truth_t = _stamps("write_recording", rec.truth_t_ns[sel])
    truth = encode_odometry_batch(
        truth_t,
        rec.position_m[sel],
        q,
        velocity_body,
        rec.angular_rate_body_rad_s[sel],
        frame_id="odom",
        child_frame_id="imu_link",
    )
    with BagWriter(path, storage) as writer:
        writer.write_raw(
            [
                (TOPIC_IMU, MSGTYPE_IMU, _stamps("write_recording", rec.imu_t_ns), imu),
                (TOPIC_GROUND_TRUTH, MSGTYPE_ODOMETRY, truth_t, truth),
            ]
        )
    return summarize_bag(path)


# --------------------------------------------------------------------------------------------------
# Reading.


def _is_ros1(path: Path) -> bool:
    """Whether ``path`` is a ROS 1 bag file: named ``.bag``, or starting with the ROS 1 magic."""
    if not path.is_file():
        return False
    if path.suffix == ".bag":
        return True
    try:
        with path.open("rb") as f:
            return f.read(len(_ROS1_MAGIC)) == _ROS1_MAGIC
    except OSError:
        return False


@functools.cache
def _ros1_typestore() -> Typestore:
    """The ROS 1 Noetic type store: the definitions ROS 1 bags are checked against."""
    return get_typestore(Stores.ROS1_NOETIC)


@functools.cache
def _ros1_convertible(msgtype: str, md5sum: str) -> bool:
    """Whether ROS 1 messages of ``msgtype`` with definition hash ``md5sum`` convert to the Jazzy CDR
    of ``msgtype`` by :meth:`Typestore.ros1_to_cdr`: the definition is Noetic's, and Noetic's and
    Jazzy's wire formats agree (up to ``Header.seq``, which the conversion drops)."""
    noetic, jazzy = _ros1_typestore(), typestore()
    if msgtype not in noetic.fielddefs or msgtype not in jazzy.fielddefs:
        return False
    if noetic.generate_msgdef(msgtype, ros_version=1)[1] != md5sum:
        return False
    return _same_wire_format(noetic, jazzy, msgtype)


def _same_wire_format(noetic: Typestore, jazzy: Typestore, msgtype: str) -> bool:
    """Whether ``msgtype`` has the same fields, in the same order and of the same types, in both stores,
    nested types included; ``std_msgs/msg/Header`` counts as the same (``ros1_to_cdr`` drops ``seq``)."""
    if msgtype == "std_msgs/msg/Header":
        return True
    if msgtype not in noetic.fielddefs or msgtype not in jazzy.fielddefs:
        return False
    ours, theirs = noetic.fielddefs[msgtype][1], jazzy.fielddefs[msgtype][1]
    if len(ours) != len(theirs):
        return False
    for (_, a), (_, b) in zip(ours, theirs, strict=True):
        if a != b:
            return False
        inner: Any = a[1][0] if a[0] in (Nodetype.ARRAY, Nodetype.SEQUENCE) else a
        if inner[0] == Nodetype.NAME and not _same_wire_format(noetic, jazzy, str(inner[1])):
            return False
    return True


class _Ros1Bag:
    """A ROS 1 bag behind the part of the rosbag2 ``Reader`` interface this module uses (``open``,
    ``close``, ``connections``, ``topics``, ``message_count``, ``start_time``, ``end_time``,
    ``messages``), its messages converted to ROS 2 CDR (module docstring)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._reader = Ros1Reader(path)
        self.is_open = False

    def open(self) -> None:
        """Open the bag; a chunk that holds messages of a connection the index does not define (a
        damaged connection id) is refused, rather than read as a topic without messages."""
        self._reader.open()
        self.is_open = True
        known = {c.id for c in self._reader.connections}
        for info in self._reader.chunk_infos:
            stray = sorted(set(info.connection_counts) - known)
            if stray:
                self.close()
                raise Ros1ReaderError(
                    f"the index looks damaged: the chunk at byte {info.pos} holds messages of connection "
                    f"{stray[0]}, which the bag does not define"
                )

    def close(self) -> None:
        if self.is_open:
            self.is_open = False
            self._reader.close()

    @property
    def connections(self) -> list[Connection]:
        return self._reader.connections

    @property
    def topics(self) -> dict[str, Any]:
        return self._reader.topics

    @property
    def message_count(self) -> int:
        return self._reader.message_count

    @property
    def start_time(self) -> int:
        return self._reader.start_time

    @property
    def end_time(self) -> int:
        return self._reader.end_time

    def unconverted(self) -> dict[str, str]:
        """Topics whose messages cannot be converted (topic -> ROS 1 type)."""
        return {c.topic: c.msgtype for c in self.connections if not _ros1_convertible(c.msgtype, c.digest)}

    def messages(
        self, connections: Collection[Connection] = ()
    ) -> Iterator[tuple[Connection, int, bytes | memoryview]]:
        """``(connection, log time ns, ROS 2 CDR)`` in log-time order; empty data where the message's
        type or the message itself does not convert."""
        store = typestore()
        for conn, t_ns, raw in self._reader.messages(connections=connections):
            data: bytes | memoryview = b""
            if _ros1_convertible(conn.msgtype, conn.digest):
                with contextlib.suppress(SerdeError, *_READ_ERRORS):
                    data = store.ros1_to_cdr(raw, conn.msgtype)
            yield conn, t_ns, data


def _storage_of(path: Path) -> str:
    if _is_ros1(path):
        return STORAGE_ROS1
    files = [path] if path.is_file() else sorted(path.iterdir())
    for f in files:
        if f.suffix in _SUFFIXES:
            return _SUFFIXES[f.suffix]
    return "unknown"


def _open_reader(path: str | Path) -> Reader | _Ros1Bag:
    p = Path(path)
    if not p.exists():
        raise BagError(f"bag {p} does not exist")
    reader: Reader | _Ros1Bag
    try:
        reader = _Ros1Bag(p) if _is_ros1(p) else Reader(p)
        reader.open()
    except _READ_ERRORS as err:
        raise BagError(f"cannot open bag {p}: {_one_line(err)}") from err
    return reader


def _one_line(err: BaseException, limit: int = 240) -> str:
    text = " ".join(str(err).split()) or type(err).__name__
    return text if len(text) <= limit else text[: limit - 3] + "..."


def summarize_bag(path: str | Path) -> BagSummary:
    """Topics, message types, counts and time span of a bag (from its metadata)."""
    reader = _open_reader(path)
    try:
        topics = tuple(
            TopicSummary(name, info.msgtype or "", int(info.msgcount))
            for name, info in sorted(reader.topics.items())
        )
        count = reader.message_count
        start = reader.start_time if count else 0
        end = reader.end_time - 1 if count else 0
    except _READ_ERRORS as err:
        raise BagError(f"cannot read bag {path}: {_one_line(err)}") from err
    finally:
        reader.close()
    return BagSummary(Path(path), _storage_of(Path(path)), topics, int(start), int(end))


def _read_messages(path: str | Path, topic: str | None, msgtype: str) -> tuple[str, list[Message]]:
    """All messages of ``topic`` (or of the only topic of ``msgtype`` when None), in log-time order."""
    reader = _open_reader(path)
    try:
        conns = [c for c in reader.connections if (c.topic == topic if topic else c.msgtype == msgtype)]
        names = sorted({c.topic for c in conns})
        if topic is None and len(names) != 1:
            found = ", ".join(names) if names else "none"
            raise BagError(
                f"bag {path} must hold exactly one {msgtype} topic to pick, found {found}; name one"
            )
        if not conns:
            have = ", ".join(sorted({c.topic for c in reader.connections})) or "none"
            raise BagError(f"bag {path} has no topic {topic} (topics: {have})")
        wrong = sorted({c.msgtype for c in conns if c.msgtype != msgtype})
        if wrong:
            raise BagError(f"topic {names[0]} in {path} holds {', '.join(wrong)}, expected {msgtype}")
        if isinstance(reader, _Ros1Bag) and any(c.topic in reader.unconverted() for c in conns):
            raise BagError(
                f"ROS 1 topic {names[0]} of {path} holds {msgtype} with a non-standard message definition "
                "(md5sum); it cannot be converted to ROS 2"
            )
        store = typestore()
        msgs = [store.deserialize_cdr(raw, msgtype) for _, _, raw in reader.messages(connections=conns)]
    except _READ_ERRORS as err:
        raise BagError(f"cannot read {topic or msgtype} from bag {path}: {_one_line(err)}") from err
    finally:
        reader.close()
    return names[0], msgs


def _xyz(vectors: list[Message]) -> FloatArray:
    out = np.empty((len(vectors), 3))
    for i, v in enumerate(vectors):
        out[i] = (v.x, v.y, v.z)
    return out


def read_imu(path: str | Path, topic: str | None = None) -> ImuArrays:
    """IMU samples of ``topic`` (default: the bag's only ``sensor_msgs/Imu`` topic), header stamps."""
    _, msgs = _read_messages(path, topic, MSGTYPE_IMU)
    t = np.fromiter((_stamp_ns(m.header) for m in msgs), dtype=np.int64, count=len(msgs))
    gyro = _xyz([m.angular_velocity for m in msgs])
    accel = _xyz([m.linear_acceleration for m in msgs])
    return ImuArrays(t, gyro, accel)


def read_odometry(path: str | Path, topic: str = TOPIC_ODOM) -> OdometryArrays:
    """Odometry of ``topic`` as arrays (header stamps; frame ids of the first message)."""
    _, msgs = _read_messages(path, topic, MSGTYPE_ODOMETRY)
    n = len(msgs)
    t = np.fromiter((_stamp_ns(m.header) for m in msgs), dtype=np.int64, count=n)
    position = _xyz([m.pose.pose.position for m in msgs])
    q = np.empty((n, 4))
    pose_cov = np.empty((n, 6, 6))
    twist_cov = np.empty((n, 6, 6))
    for i, m in enumerate(msgs):
        o = m.pose.pose.orientation
        q[i] = (o.w, o.x, o.y, o.z)
        pose_cov[i] = np.asarray(m.pose.covariance).reshape(6, 6)
        twist_cov[i] = np.asarray(m.twist.covariance).reshape(6, 6)
    velocity = _xyz([m.twist.twist.linear for m in msgs])
    rate = _xyz([m.twist.twist.angular for m in msgs])
    frame = str(msgs[0].header.frame_id) if msgs else ""
    child = str(msgs[0].child_frame_id) if msgs else ""
    return OdometryArrays(t, position, q, velocity, rate, pose_cov, twist_cov, frame, child)


def read_speed(path: str | Path, topic: str = TOPIC_SPEED) -> SpeedArrays:
    """Speeds of ``topic`` (:func:`speed_message` layout) as arrays, header stamps."""
    _, msgs = _read_messages(path, topic, MSGTYPE_SPEED)
    n = len(msgs)
    t = np.fromiter((_stamp_ns(m.header) for m in msgs), dtype=np.int64, count=n)
    linear = _xyz([m.twist.twist.linear for m in msgs])
    cov = np.empty((n, 36))
    for i, m in enumerate(msgs):
        cov[i] = np.asarray(m.twist.covariance)
    frame = str(msgs[0].header.frame_id) if msgs else ""
    return SpeedArrays(
        t,
        linear[:, 0].copy(),
        cov[:, 0].copy(),
        linear[:, 1].copy(),
        cov[:, 7].copy(),
        linear[:, 2].copy(),
        cov[:, 14].copy(),
        frame,
    )


# --------------------------------------------------------------------------------------------------
# Streaming reads: bounded memory however long the bag, damaged sqlite3 bags read up to the damage.


class RawMessage(NamedTuple):
    """One serialised message: topic, type, log time (ns) and its CDR bytes."""

    topic: str
    msgtype: str
    log_ns: int
    data: bytes | memoryview


def _stream_errors() -> tuple[type[BaseException], ...]:
    """What reading a damaged bag can raise: rosbags' own errors, sqlite (stdlib and apsw), I/O."""
    errors: list[type[BaseException]] = [*_READ_ERRORS, sqlite3.Error]
    try:
        import apsw  # noqa: PLC0415  (rosbags' sqlite driver; its errors escape mid-iteration)
    except ImportError:  # pragma: no cover - rosbags depends on it
        pass
    else:
        errors.append(apsw.Error)
    return tuple(errors)


def _db3_file(path: Path) -> Path | None:
    if path.is_file():
        return path if path.suffix == ".db3" else None
    if path.is_dir():
        files = sorted(path.glob("*.db3"))
        return files[0] if files else None
    return None


def _lone_mcap_file(path: Path) -> Path | None:
    """The only ``.mcap`` file of the bag folder ``path`` (None when there are none or several)."""
    if not path.is_dir():
        return None
    files = sorted(path.glob("*.mcap"))
    return files[0] if len(files) == 1 and files[0].is_file() else None


class BagStream:
    """Reads a bag's messages in log-time order, ``max_messages`` at a time; a context manager.

    Memory stays bounded whatever the bag's length: rosbags reads mcap chunk by chunk and sqlite3
    through a cursor, and :meth:`chunks` yields lists of at most ``max_messages`` :class:`RawMessage`;
    :meth:`batches` yields the same as :class:`RawBatch` columns (an indexed mcap bag read through its
    message indexes, no per-message Python: the replay's input path).

    ``topics`` (names) restricts reading; None reads everything. Damage is handled so that what can be
    read is read:

    * a bag that cannot be opened at all raises :class:`BagError` (one line);
    * a sqlite3 bag that rosbags refuses (damaged pages, a truncated file, lost ``metadata.yaml``) is
      opened directly with ``sqlite3`` (read-only, immutable) and read row by row in row order
      (``salvaged`` is True);
    * an mcap bag folder whose ``metadata.yaml`` is lost or unreadable is read from its only ``.mcap``
      file (``salvaged`` is True);
    * a ROS 1 bag is read through its index (rosbags needs it: a bag without one is refused) and
      converted to ROS 2 CDR (module docstring); :attr:`unconverted` names its topics of a type that
      does not convert;
    * an error while reading (any storage) ends the iteration: :attr:`damage` then says where it
      stopped (messages read, last log time, the error) instead of raising.
    """

    def __init__(self, path: str | Path, topics: Collection[str] | None = None) -> None:
        self.path = Path(path)
        if not self.path.exists():
            raise BagError(f"bag {self.path} does not exist")
        self.storage = _storage_of(self.path)
        self.salvaged = False
        self.damage: str | None = None
        self.messages_read = 0
        self.last_log_ns = -1
        self._wanted = None if topics is None else frozenset(topics)
        self._reader: Reader | _Ros1Bag | None = None
        self._db: sqlite3.Connection | None = None
        self._db_topics: dict[int, tuple[str, str]] = {}
        self.unconverted: dict[str, str] = {}
        reader: Reader | _Ros1Bag | None = None
        if self.storage == STORAGE_ROS1:
            reader = _Ros1Bag(self.path)
            try:
                reader.open()
            except _stream_errors() as err:
                raise BagError(f"cannot open ROS 1 bag {self.path}: {_one_line(err)}") from err
        else:
            try:
                reader = Reader(self.path)
                reader.open()
            except _stream_errors() as err:
                reader = self._open_refused(err)
        if reader is not None:
            self._reader = reader
            try:
                if isinstance(reader, _Ros1Bag):
                    self.unconverted = reader.unconverted()
                self.topics = tuple(
                    TopicSummary(name, info.msgtype or "", int(info.msgcount))
                    for name, info in sorted(reader.topics.items())
                )
                count = reader.message_count
                self.start_ns = int(reader.start_time) if count else 0
                self.end_ns = int(reader.end_time) - 1 if count else 0
            except _stream_errors() as err:
                self.close()
                raise BagError(f"cannot read bag {self.path}: {_one_line(err)}") from err

    def _open_refused(self, first_error: BaseException) -> Reader | None:
        """Salvage a bag rosbags refused: a sqlite3 file directly (returns None), or the folder's only
        ``.mcap`` file without its ``metadata.yaml`` (returns its reader); BagError when neither opens."""
        db3 = _db3_file(self.path)
        if db3 is not None:
            self._open_salvage(db3, first_error)
            return None
        mcap = _lone_mcap_file(self.path)
        if mcap is None:
            raise BagError(f"cannot open bag {self.path}: {_one_line(first_error)}") from first_error
        try:
            reader = Reader(mcap)
            reader.open()
        except _stream_errors() as err:
            first, second = _one_line(first_error), _one_line(err)
            why = first if second == first else f"{first} (mcap: {second})"
            raise BagError(f"cannot open bag {self.path}: {why}") from err
        self.storage = "mcap"
        self.salvaged = True
        return reader

    def _open_salvage(self, db3: Path, first_error: BaseException) -> None:
        """Open a sqlite3 bag that rosbags refused, with the stdlib driver; topics must be readable."""
        try:
            db = sqlite3.connect(f"file:{db3}?mode=ro&immutable=1", uri=True)
            # A truncated file's header claims more pages than the file has, which sqlite treats as
            # corrupt unless the schema is writable; the connection is read-only and immutable, so this
            # only lets the pages that exist be read.
            db.execute("PRAGMA writable_schema=ON")
            rows = db.execute("SELECT id, name, type FROM topics ORDER BY id").fetchall()
            db.execute("SELECT topic_id, timestamp, data FROM messages LIMIT 0").fetchall()
        except sqlite3.Error as err:
            raise BagError(
                f"cannot open bag {self.path}: {_one_line(first_error)} (sqlite3: {_one_line(err)})"
            ) from err
        if not rows or not all(
            isinstance(i, int) and isinstance(name, str) and name and isinstance(kind, str) and kind
            for i, name, kind in rows
        ):
            db.close()
            raise BagError(
                f"cannot open bag {self.path}: {_one_line(first_error)} "
                "(sqlite3: the topics table is empty or damaged)"
            )
        self._db = db
        self.storage = "sqlite3"
        self.salvaged = True
        self._db_topics = {int(i): (str(name), str(msgtype)) for i, name, msgtype in rows}
        counts: dict[int, int] = {}
        try:
            for topic_id, n in db.execute("SELECT topic_id, count(*) FROM messages GROUP BY topic_id"):
                counts[int(topic_id)] = int(n)
            span = db.execute("SELECT MIN(timestamp), MAX(timestamp) FROM messages").fetchone()
        except sqlite3.Error:
            span = (None, None)  # the counts are unknown; reading still goes as far as it can
        found = [TopicSummary(name, kind, counts.get(i, 0)) for i, (name, kind) in self._db_topics.items()]
        self.topics = tuple(sorted(found, key=lambda t: t.name))
        self.start_ns = int(span[0]) if span[0] is not None else 0
        self.end_ns = int(span[1]) if span[1] is not None else 0

    @property
    def message_count(self) -> int:
        """Messages on the selected topics according to the bag's index (0 when unknown)."""
        return sum(t.count for t in self.topics if self._wanted is None or t.name in self._wanted)

    def msgtype(self, topic: str) -> str | None:
        """Type of ``topic``, None when the bag has no such topic."""
        return next((t.msgtype for t in self.topics if t.name == topic), None)

    def __enter__(self) -> BagStream:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def close(self) -> None:
        """Release the bag (idempotent)."""
        reader, self._reader = self._reader, None
        if reader is not None:
            with contextlib.suppress(*_stream_errors()):
                reader.close()
        db, self._db = self._db, None
        if db is not None:
            db.close()

    def _raw_rosbags(self) -> Iterator[RawMessage]:
        assert self._reader is not None
        conns = [c for c in self._reader.connections if self._wanted is None or c.topic in self._wanted]
        if not conns:
            return
        fast = _mcap_fast_source(self._reader, self._wanted)
        if fast is not None:
            for batch in fast:
                yield from batch.messages()
            return
        for conn, t_ns, raw in self._reader.messages(connections=conns):
            yield RawMessage(conn.topic, conn.msgtype, int(t_ns), raw)

    def _raw_sqlite(self) -> Iterator[RawMessage]:
        assert self._db is not None
        ids = [i for i, (name, _) in self._db_topics.items() if self._wanted is None or name in self._wanted]
        if not ids:
            return
        marks = ",".join("?" for _ in ids)
        # Row order (insertion order, which recorders keep in log-time order): a table scan stops at the
        # first unreadable page, while the timestamp index of a damaged file may itself be damaged.
        query = f"SELECT topic_id, timestamp, data FROM messages WHERE topic_id IN ({marks}) ORDER BY id"
        cursor = self._db.execute(query, ids)
        topics = self._db_topics
        for topic_id, t_ns, raw in cursor:
            name, msgtype = topics[int(topic_id)]
            yield RawMessage(name, msgtype, int(t_ns), raw)

    def batches(self, max_messages: int = 4096) -> Iterator[RawBatch]:
        """:meth:`chunks` in columns: :class:`RawBatch` es of at most ``max_messages`` messages, the same
        messages in the same order, stopping early on damage the same way. An indexed single-file mcap
        bag is read through its message indexes without per-message Python (one mcap chunk, about
        1 MiB, in memory at a time); other bags are :meth:`chunks` converted."""
        if max_messages < 1:
            raise BagError(f"max_messages must be >= 1, got {max_messages}")
        fast = None
        if self._reader is not None and self._db is None:
            conns = [c for c in self._reader.connections if self._wanted is None or c.topic in self._wanted]
            fast = _mcap_fast_source(self._reader, self._wanted) if conns else iter(())
        if fast is None:
            for chunk in self.chunks(max_messages):
                yield RawBatch.of(chunk)
            return
        errors = _stream_errors()
        while True:
            try:
                batch = next(fast)
            except StopIteration:
                break
            except errors as err:
                self._stop_on_damage(err)
                break
            for a in range(0, len(batch), max_messages):
                part = batch.part(a, min(len(batch), a + max_messages))
                self.messages_read += len(part)
                self.last_log_ns = int(part.log_ns[-1])
                yield part

    def _stop_on_damage(self, err: BaseException) -> None:
        """Record where reading stopped because of ``err`` (:attr:`damage`, one line)."""
        where = f"log time {self.last_log_ns} ns" if self.last_log_ns >= 0 else "the first message"
        self.damage = (
            f"bag {self.path} is damaged: reading stopped after {self.messages_read} messages "
            f"(at {where}): {_one_line(err)}"
        )

    def chunks(self, max_messages: int = 4096) -> Iterator[list[RawMessage]]:
        """Lists of at most ``max_messages`` messages, in log-time order; stops early on damage."""
        if max_messages < 1:
            raise BagError(f"max_messages must be >= 1, got {max_messages}")
        source = self._raw_sqlite() if self._db is not None else self._raw_rosbags()
        chunk: list[RawMessage] = []
        errors = _stream_errors()
        while True:
            try:
                msg = next(source)
            except StopIteration:
                break
            except errors as err:
                self._stop_on_damage(err)
                break
            chunk.append(msg)
            self.messages_read += 1
            self.last_log_ns = msg.log_ns
            if len(chunk) >= max_messages:
                yield chunk
                chunk = []
        if chunk:
            yield chunk


@dataclass(frozen=True, eq=False)
class RawBatch:
    """Serialised messages in columns (what :meth:`BagStream.batches` yields), in log-time order.

    Message ``i``: topic ``topics[topic_code[i]]`` of type ``msgtypes[topic_code[i]]``, log time
    ``log_ns[i]``, CDR bytes ``buffer[start[i]:end[i]]``; arrays (m,).
    """

    topics: tuple[str, ...]
    msgtypes: tuple[str, ...]
    topic_code: IntArray
    log_ns: IntArray
    buffer: NDArray[np.uint8]
    start: IntArray
    end: IntArray

    def __len__(self) -> int:
        return int(self.log_ns.shape[0])

    @classmethod
    def of(cls, messages: Sequence[RawMessage]) -> RawBatch:
        """The columns of a list of :class:`RawMessage` (one copy of their bytes). A payload that is not
        bytes (a damaged sqlite3 bag can hold text) becomes empty: no message type decodes from it."""
        names = {(m.topic, m.msgtype): None for m in messages}
        codes = {key: k for k, key in enumerate(names)}
        datas = [m.data if isinstance(m.data, (bytes, bytearray, memoryview)) else b"" for m in messages]
        lengths = np.fromiter((len(d) for d in datas), dtype=np.int64, count=len(messages))
        end = np.cumsum(lengths)
        return cls(
            tuple(t for t, _ in names),
            tuple(k for _, k in names),
            np.fromiter((codes[(m.topic, m.msgtype)] for m in messages), np.int64, len(messages)),
            np.fromiter((m.log_ns for m in messages), np.int64, len(messages)),
            np.frombuffer(b"".join(datas), dtype=np.uint8),
            end - lengths,
            end,
        )

    def part(self, a: int, b: int) -> RawBatch:
        """Messages ``a..b-1`` (views, no copy)."""
        return RawBatch(
            self.topics,
            self.msgtypes,
            self.topic_code[a:b],
            self.log_ns[a:b],
            self.buffer,
            self.start[a:b],
            self.end[a:b],
        )

    def rows_of(self, topic: str) -> IntArray:
        """Indices of the messages of ``topic`` (m_topic,)."""
        codes = [k for k, name in enumerate(self.topics) if name == topic]
        return np.flatnonzero(np.isin(self.topic_code, codes)).astype(np.int64)

    def counts(self) -> dict[str, int]:
        """Messages per topic."""
        per_code = np.bincount(self.topic_code, minlength=len(self.topics))
        out: dict[str, int] = {}
        for name, n in zip(self.topics, per_code.tolist(), strict=True):
            if n:
                out[name] = out.get(name, 0) + int(n)
        return out

    def raws(self, rows: IntArray) -> list[memoryview]:
        """The CDR bytes of messages ``rows`` (views into :attr:`buffer`)."""
        view = self.buffer.data
        return [view[a:b] for a, b in zip(self.start[rows].tolist(), self.end[rows].tolist(), strict=True)]

    def matrix(self, rows: IntArray) -> NDArray[np.uint8] | None:
        """Messages ``rows`` as one (k, width) array when they all have the same length, else None."""
        if rows.shape[0] == 0:
            return None
        start = self.start[rows]
        lengths = self.end[rows] - start
        width = int(lengths[0])
        if not np.all(lengths == width):
            return None
        step = np.diff(start)
        if step.shape[0] and np.all(step == step[0]) and step[0] >= width:
            # Evenly spaced (one topic's records in a chunk): a strided view, no copy.
            base = self.buffer[int(start[0]) :]
            return np.lib.stride_tricks.as_strided(
                base, shape=(rows.shape[0], width), strides=(int(step[0]), 1), writeable=False
            )
        return np.frombuffer(b"".join(self.raws(rows)), dtype=np.uint8).reshape(rows.shape[0], width)

    def messages(self) -> list[RawMessage]:
        """Every message as a :class:`RawMessage` (views into :attr:`buffer`)."""
        view = self.buffer.data
        return [
            RawMessage(self.topics[c], self.msgtypes[c], t, view[a:b])
            for c, t, a, b in zip(
                self.topic_code.tolist(),
                self.log_ns.tolist(),
                self.start.tolist(),
                self.end.tolist(),
                strict=True,
            )
        ]


def _mcap_fast_source(reader: Reader | _Ros1Bag, wanted: frozenset[str] | None) -> Iterator[RawBatch] | None:
    """The messages of a single-file, indexed mcap bag, one :class:`RawBatch` per mcap chunk, found
    through the chunks' message indexes with numpy: what ``reader.messages`` yields (same order: by log
    time, chunk records in file order on ties), without its per-message Python. None when the bag is
    not of that kind (a ROS 1 bag, several files, per-message compression, no chunk index, chunks
    overlapping in time): use ``reader``."""
    if not isinstance(reader, Reader):
        return None
    storage: Any = reader.storage
    storages = getattr(storage, "storages", [storage])
    if len(storages) != 1 or not isinstance(storages[0], McapReader) or reader.compression_mode == "message":
        return None
    mcap = storages[0]
    chunks = sorted(mcap.chunks, key=lambda c: c.chunk_start_offset)
    if not chunks or mcap.bio is None:
        return None
    if any(a.message_end_time > b.message_start_time for a, b in itertools.pairwise(chunks)):
        return None  # rosbags merges overlapping chunks by time; keep its order by using it
    channels = {c.id: (c.topic, c.msgtype) for c in mcap.connections if wanted is None or c.topic in wanted}
    return _mcap_batches(mcap, chunks, channels)


def _mcap_batches(
    mcap: McapReader, chunks: list[Any], channels: dict[int, tuple[str, str]]
) -> Iterator[RawBatch]:
    bio = mcap.bio
    assert bio is not None
    ids_all = sorted(channels)
    topics = tuple(channels[c][0] for c in ids_all)
    msgtypes = tuple(channels[c][1] for c in ids_all)
    code_of = {c: k for k, c in enumerate(ids_all)}
    for chunk in chunks:
        ids = [
            cid for cid in chunk.message_index_offsets if cid in channels and chunk.channel_count.get(cid, 0)
        ]
        if not ids:
            continue
        bio.seek(chunk.chunk_start_offset + 9 + 24)
        (crc,) = struct.unpack("<I", bio.read(4))
        bio.seek(chunk.chunk_start_offset + 9 + 40 + len(chunk.compression))
        raw = mcap_decompress(
            bio.read(chunk.compressed_size), chunk.compression, chunk.uncompressed_size, crc
        )
        buf = np.frombuffer(raw, dtype=np.uint8)
        found = _indexed_records(bio, chunk, ids, buf)
        if found is None:  # an index that does not fit the records: rosbags' own record scan
            channel_map: Any = {cid: cid for cid in ids}
            scanned: list[Any] = [
                m for m in mcap_msgsrc(chunk, channel_map, -(2**63), 2**63, bio) if m.connection is not None
            ]
            lengths = np.array([len(m.data) for m in scanned], dtype=np.int64)
            end = np.cumsum(lengths)
            yield RawBatch(
                topics,
                msgtypes,
                np.array([code_of[m.connection] for m in scanned], dtype=np.int64),
                np.array([m.timestamp for m in scanned], dtype=np.int64),
                np.frombuffer(b"".join(m.data for m in scanned), dtype=np.uint8),
                end - lengths,
                end,
            )
            continue
        t, off, cid_of, end = found
        codes = np.array([code_of[c] for c in ids_all], dtype=np.int64)
        lookup = np.full(max(ids_all) + 1, -1, dtype=np.int64)
        lookup[np.array(ids_all, dtype=np.int64)] = codes
        yield RawBatch(topics, msgtypes, lookup[cid_of], t, buf, off + 31, end)


def _indexed_records(
    bio: Any, chunk: Any, ids: list[int], buf: NDArray[np.uint8]
) -> tuple[IntArray, IntArray, IntArray, IntArray] | None:
    """Log times, record offsets, channels and data ends (m,) of the chunk's messages of ``ids`` from
    its message indexes, sorted as rosbags sorts them; None when an index does not match the records."""
    stamps, offsets, owners = [], [], []
    for cid in ids:
        bio.seek(chunk.message_index_offsets[cid])
        head = bio.read(15)
        if len(head) != 15:
            return None
        op, _, index_cid, entries = struct.unpack("<BQHI", head)
        if op != 0x07 or index_cid != cid or entries % 16:
            return None
        body = bio.read(entries)
        if len(body) != entries:
            return None
        pairs = np.frombuffer(body, dtype="<u8").reshape(-1, 2).astype(np.int64)
        stamps.append(pairs[:, 0])
        offsets.append(pairs[:, 1])
        owners.append(np.full(pairs.shape[0], cid, dtype=np.int64))
    t = np.concatenate(stamps)
    off = np.concatenate(offsets)
    cid_of = np.concatenate(owners)
    if t.shape[0] != sum(chunk.channel_count.get(c, 0) for c in ids):
        return None
    order = np.lexsort((off, t))
    t, off, cid_of = t[order], off[order], cid_of[order]
    size = buf.shape[0]
    if off.shape[0] and (off.min() < 0 or off.max() + 31 > size):
        return None
    rec = buf[off[:, None] + np.arange(31)]
    length = np.ascontiguousarray(rec[:, 1:9]).view("<u8").reshape(-1).astype(np.int64)
    rec_cid = np.ascontiguousarray(rec[:, 9:11]).view("<u2").reshape(-1).astype(np.int64)
    rec_t = np.ascontiguousarray(rec[:, 15:23]).view("<u8").reshape(-1).astype(np.int64)
    end = off + 9 + length
    if not (np.all(rec[:, 0] == 0x05) and np.array_equal(rec_cid, cid_of) and np.array_equal(rec_t, t)):
        return None
    if end.shape[0] and (length.min() < 22 or end.max() > size):
        return None
    return t, off, cid_of, end


# --------------------------------------------------------------------------------------------------
# Fast batch codecs: CDR (little endian) of fixed-layout messages with numpy, one array per batch.
#
# Every message used here is a header (stamp: int32 sec, uint32 nanosec; frame_id string), maybe more
# strings, then only float64 fields. With equal string lengths the layout is the same for every message
# of a batch, so a batch is an ``(n, bytes)`` array. Anything else (big-endian, varying frame ids,
# malformed data) falls back to rosbags, message by message; the results are identical either way.

_CDR_LE = b"\x00\x01\x00\x00"
_IMU_DOUBLES = 37  # orientation 4, covariance 9, angular velocity 3, covariance 9, acceleration 3, cov 9
_ODOM_DOUBLES = 85  # position 3, orientation 4, pose covariance 36, linear 3, angular 3, twist covariance 36
_SPEED_DOUBLES = 42  # linear 3, angular 3, covariance 36
_VECTOR_DOUBLES = {MSGTYPE_ACCEL_STAMPED: 6, MSGTYPE_VECTOR3_STAMPED: 3, MSGTYPE_TWIST_STAMPED: 6}
_ACCEL_SLICE = {MSGTYPE_ACCEL_STAMPED: slice(0, 3), MSGTYPE_VECTOR3_STAMPED: slice(0, 3)}
_GYRO_SLICE = {MSGTYPE_TWIST_STAMPED: slice(3, 6), MSGTYPE_VECTOR3_STAMPED: slice(0, 3)}


class DecodedVectors(NamedTuple):
    """A decoded batch of ``offered`` messages: t_ns (m,) header stamps, values (m, k), frame_id of the
    first decoded message, and rows (m,): the position of each decoded message in the batch
    (undecodable messages are dropped, so ``m <= offered``)."""

    t_ns: IntArray
    values: FloatArray
    frame_id: str
    rows: IntArray
    offered: int

    @property
    def undecodable(self) -> int:
        """Messages that could not be decoded."""
        return self.offered - int(self.rows.shape[0])


def _strings_layout(strings: Sequence[str]) -> tuple[bytes, int]:
    """Payload bytes from offset 8 (after the stamp) to the first float64, and that offset."""
    buf = bytearray()
    off = 8
    for text in strings:
        pad = -off % 4
        buf += b"\0" * pad
        data = text.encode() + b"\0"
        buf += struct.pack("<I", len(data)) + data
        off += pad + 4 + len(data)
    pad = -off % 8
    buf += b"\0" * pad
    return bytes(buf), off + pad


def _encode_rows(t_ns: IntArray, strings: Sequence[str], doubles: FloatArray) -> list[memoryview]:
    """CDR messages ``header(t, strings[0]) + strings[1:] + doubles (n, k)``, one memoryview each."""
    n, k = doubles.shape
    if t_ns.shape != (n,):
        raise BagError(f"encode: {t_ns.shape[0]} stamps for {n} messages")
    if n and (t_ns.min() < 0 or t_ns.max() // NS_PER_S >= 2**31):
        raise BagError("encode: stamps must be non-negative and below 2**31 s")
    prefix, off = _strings_layout(strings)
    width = 4 + off + 8 * k
    rows = np.empty((n, width), dtype=np.uint8)  # every byte is written below
    rows[:, 0:4] = np.frombuffer(_CDR_LE, dtype=np.uint8)
    sec, nanosec = np.divmod(t_ns, NS_PER_S)
    rows[:, 4:8] = sec.astype("<i4").view(np.uint8).reshape(n, 4)
    rows[:, 8:12] = nanosec.astype("<u4").view(np.uint8).reshape(n, 4)
    rows[:, 12 : 4 + off] = np.frombuffer(prefix, dtype=np.uint8)
    rows[:, 4 + off :] = np.ascontiguousarray(doubles, dtype="<f8").view(np.uint8).reshape(n, 8 * k)
    view = rows.reshape(-1).data  # no copy: the views keep ``rows`` alive
    return [view[i * width : (i + 1) * width] for i in range(n)]


Raws = Sequence[bytes | memoryview] | NDArray[np.uint8]
"""Serialised messages: a sequence of byte strings, or a (n, width) uint8 array of equal-length ones."""


def _raw_list(raws: Raws) -> Sequence[bytes | memoryview]:
    return [bytes(r) for r in raws] if isinstance(raws, np.ndarray) else raws


def _decode_rows(raws: Raws, n_strings: int, n_doubles: int) -> DecodedVectors | None:
    """Vectorised decode of a uniform batch; None when the batch is not uniform (use the fallback)."""
    n = len(raws)
    if n == 0:
        return DecodedVectors(np.zeros(0, np.int64), np.zeros((0, n_doubles)), "", np.zeros(0, np.int64), 0)
    first = bytes(raws[0])
    width = len(first)
    if first[:4] != _CDR_LE:
        return None
    if not isinstance(raws, np.ndarray) and any(len(r) != width for r in raws):
        return None
    strings: list[str] = []
    off = 8
    for _ in range(n_strings):
        off += -off % 4
        if 4 + off + 4 > width:
            return None
        (length,) = struct.unpack_from("<I", first, 4 + off)
        if length < 1 or 4 + off + 4 + length > width:
            return None
        strings.append(first[4 + off + 4 : 4 + off + 3 + length].decode(errors="replace"))
        off += 4 + length
    off += -off % 8
    if width != 4 + off + 8 * n_doubles:
        return None
    rows = (
        raws
        if isinstance(raws, np.ndarray)
        else np.frombuffer(b"".join(raws), dtype=np.uint8).reshape(n, width)
    )
    if not np.array_equal(rows[:, 0:4], np.broadcast_to(rows[0, 0:4], (n, 4))):
        return None
    # Every row must have the first row's string lengths, or its doubles would sit elsewhere.
    pos = 8
    for text in strings:
        pos += -pos % 4
        lengths = np.ascontiguousarray(rows[:, 4 + pos : 8 + pos]).view("<u4").reshape(n)
        if not np.all(lengths == len(text.encode()) + 1):
            return None
        pos += 4 + len(text.encode()) + 1
    sec = np.ascontiguousarray(rows[:, 4:8]).view("<i4").reshape(n).astype(np.int64)
    nanosec = np.ascontiguousarray(rows[:, 8:12]).view("<u4").reshape(n).astype(np.int64)
    values = np.ascontiguousarray(rows[:, 4 + off :]).view("<f8").reshape(n, n_doubles).astype(np.float64)
    frame = strings[0] if strings else ""
    return DecodedVectors(sec * NS_PER_S + nanosec, values, frame, np.arange(n, dtype=np.int64), n)


def _decode_fallback(
    raws: Sequence[bytes | memoryview], msgtype: str, extract: Callable[[Message], Sequence[float]], k: int
) -> DecodedVectors:
    """Message-by-message decode with rosbags; undecodable messages are dropped and counted."""
    store = typestore()
    t = np.empty(len(raws), dtype=np.int64)
    values = np.empty((len(raws), k))
    index = np.empty(len(raws), dtype=np.int64)
    frame = ""
    m = 0
    for i, raw in enumerate(raws):
        try:
            msg: Message = store.deserialize_cdr(raw, msgtype)
            row = extract(msg)
            stamp = _stamp_ns(msg.header)
        except Exception:  # any malformed CDR: the message is dropped and counted
            continue
        if m == 0:
            frame = str(msg.header.frame_id)
        t[m] = stamp
        values[m] = row
        index[m] = i
        m += 1
    return DecodedVectors(t[:m], values[:m], frame, index[:m], len(raws))


def _xyz_of(v: Message) -> tuple[float, float, float]:
    return (float(v.x), float(v.y), float(v.z))


def decode_imu_batch(raws: Raws) -> DecodedVectors:
    """``sensor_msgs/Imu`` CDR messages -> values (n, 6) ``[gx, gy, gz, ax, ay, az]`` (header stamps)."""
    fast = _decode_rows(raws, 1, _IMU_DOUBLES)
    if fast is not None:
        v = fast.values
        return fast._replace(values=np.ascontiguousarray(np.hstack((v[:, 13:16], v[:, 25:28]))))
    return _decode_fallback(
        _raw_list(raws),
        MSGTYPE_IMU,
        lambda m: (*_xyz_of(m.angular_velocity), *_xyz_of(m.linear_acceleration)),
        6,
    )


def _vector_batch(raws: Raws, msgtype: str, slices: dict[str, slice], what: str) -> DecodedVectors:
    if msgtype not in slices:
        raise BagError(f"cannot read a {what} from {msgtype}; expected one of {', '.join(sorted(slices))}")
    part = slices[msgtype]
    fast = _decode_rows(raws, 1, _VECTOR_DOUBLES[msgtype])
    if fast is not None:
        return fast._replace(values=np.ascontiguousarray(fast.values[:, part]))

    def extract(m: Message) -> Sequence[float]:
        if msgtype == MSGTYPE_ACCEL_STAMPED:
            return _xyz_of(m.accel.linear)
        if msgtype == MSGTYPE_TWIST_STAMPED:
            return _xyz_of(m.twist.angular)
        return _xyz_of(m.vector)

    return _decode_fallback(_raw_list(raws), msgtype, extract, 3)


def decode_accel_batch(raws: Raws, msgtype: str) -> DecodedVectors:
    """Accelerometer messages (``AccelStamped``: ``accel.linear``; ``Vector3Stamped``) -> values (n, 3)."""
    return _vector_batch(raws, msgtype, _ACCEL_SLICE, "accelerometer")


def decode_gyro_batch(raws: Raws, msgtype: str) -> DecodedVectors:
    """Gyroscope messages (``TwistStamped``: ``twist.angular``; ``Vector3Stamped``) -> values (n, 3)."""
    return _vector_batch(raws, msgtype, _GYRO_SLICE, "gyroscope")


def decode_odometry_batch(raws: Sequence[bytes | memoryview]) -> tuple[IntArray, FloatArray, FloatArray]:
    """``nav_msgs/Odometry`` messages -> t_ns (n,), position_m (n, 3), orientation_wxyz (n, 4).

    Undecodable messages are dropped.
    """
    fast = _decode_rows(raws, 2, _ODOM_DOUBLES)
    if fast is None:

        def extract(m: Message) -> Sequence[float]:
            p, o = m.pose.pose.position, m.pose.pose.orientation
            return (p.x, p.y, p.z, o.w, o.x, o.y, o.z)

        slow = _decode_fallback(raws, MSGTYPE_ODOMETRY, extract, 7)
        return slow.t_ns, slow.values[:, 0:3].copy(), slow.values[:, 3:7].copy()
    v = fast.values
    q = np.ascontiguousarray(np.hstack((v[:, 6:7], v[:, 3:6])))  # CDR order x y z w -> w x y z
    return fast.t_ns, np.ascontiguousarray(v[:, 0:3]), q


def encode_imu_batch(
    t_ns: ArrayLike,
    gyro_rad_s: ArrayLike,
    accel_mps2: ArrayLike,
    *,
    frame_id: str = "imu_link",
    gyro_variance: ArrayLike | None = None,
    accel_variance: ArrayLike | None = None,
    orientation_wxyz: ArrayLike | None = None,
) -> list[memoryview]:
    """``sensor_msgs/Imu`` CDR messages, the layout of :func:`imu_message`: gyro/accel (n, 3), variances
    a scalar, (3,) or (n, 3) on the covariance diagonals (None: zeros, unknown); ``orientation_wxyz``
    (n, 4) or None (identity quaternion, ``orientation_covariance[0] = -1``: no estimate)."""
    t = _stamps("encode_imu_batch", t_ns)
    n = t.shape[0]
    doubles = np.zeros((n, _IMU_DOUBLES))
    if orientation_wxyz is None:
        doubles[:, 3] = 1.0  # w of the identity quaternion (CDR order x y z w)
        doubles[:, 4] = _UNKNOWN_VARIANCE
    else:
        q = _rows("encode_imu_batch", "orientation_wxyz", orientation_wxyz, n, 4)
        doubles[:, 0:3] = q[:, 1:4]
        doubles[:, 3] = q[:, 0]
    doubles[:, 13:16] = _rows("encode_imu_batch", "gyro_rad_s", gyro_rad_s, n, 3)
    doubles[:, 25:28] = _rows("encode_imu_batch", "accel_mps2", accel_mps2, n, 3)
    for variance, start in ((gyro_variance, 16), (accel_variance, 28)):
        diag = _diag_variances("encode_imu_batch", "variance", variance, n)
        if diag is not None:
            doubles[:, start : start + 9] = diag
    return _encode_rows(t, [frame_id], doubles)


def encode_odometry_batch(
    t_ns: ArrayLike,
    position_m: ArrayLike,
    orientation_wxyz: ArrayLike,
    velocity_body_mps: ArrayLike,
    angular_rate_body_rad_s: ArrayLike,
    *,
    pose_covariance: ArrayLike | None = None,
    twist_covariance: ArrayLike | None = None,
    frame_id: str = "odom",
    child_frame_id: str = "base_link",
) -> list[memoryview]:
    """``nav_msgs/Odometry`` CDR messages, the layout of :func:`odometry_message`: position (n, 3),
    orientation (n, 4) ``[w, x, y, z]``, body twist (n, 3) + (n, 3), covariances (6, 6) or (n, 6, 6)."""
    t = _stamps("encode_odometry_batch", t_ns)
    n = t.shape[0]
    q = _rows("encode_odometry_batch", "orientation_wxyz", orientation_wxyz, n, 4)
    doubles = np.zeros((n, _ODOM_DOUBLES))
    doubles[:, 0:3] = _rows("encode_odometry_batch", "position_m", position_m, n, 3)
    doubles[:, 3:6] = q[:, 1:4]
    doubles[:, 6] = q[:, 0]
    doubles[:, 43:46] = _rows("encode_odometry_batch", "velocity_body_mps", velocity_body_mps, n, 3)
    doubles[:, 46:49] = _rows("encode_odometry_batch", "angular_rate", angular_rate_body_rad_s, n, 3)
    for cov, start in ((pose_covariance, 7), (twist_covariance, 49)):
        full = _matrices("encode_odometry_batch", "covariance", cov, n)
        if full is not None:
            doubles[:, start : start + 36] = full
    return _encode_rows(t, [frame_id, child_frame_id], doubles)


def encode_speed_batch(
    t_ns: ArrayLike,
    speed_mps: ArrayLike,
    variance_mps2: ArrayLike,
    *,
    frame_id: str = "imu_link",
    horizontal: tuple[ArrayLike, ArrayLike] | None = None,
    vertical: tuple[ArrayLike, ArrayLike] | None = None,
) -> list[memoryview]:
    """Speed CDR messages, the layout of :func:`speed_message` and of ``speed_node``
    (:mod:`deep_speed_ins.nodes.conversions`): a part not provided is NaN with variance -1, the
    angular part and every other covariance entry 0."""
    t = _stamps("encode_speed_batch", t_ns)
    n = t.shape[0]
    speed = np.asarray(speed_mps, dtype=np.float64)
    var = np.asarray(variance_mps2, dtype=np.float64)
    if speed.shape != (n,) or var.shape != (n,):
        raise BagError(f"encode_speed_batch: speed_mps and variance_mps2 must have shape ({n},)")
    doubles = np.zeros((n, _SPEED_DOUBLES))
    doubles[:, 0] = speed
    doubles[:, 1:3] = math.nan
    doubles[:, 6] = var
    doubles[:, 6 + np.array([7, 14])] = _UNKNOWN_VARIANCE
    for part, column, cov_index in ((horizontal, 1, 7), (vertical, 2, 14)):
        comp = _component("encode_speed_batch", "component", part, n)
        if comp is not None:
            doubles[:, column] = comp[0]
            doubles[:, 6 + cov_index] = comp[1]
    return _encode_rows(t, [frame_id], doubles)


def encode_vector_batch(
    msgtype: str, t_ns: ArrayLike, vectors: ArrayLike, *, frame_id: str = "imu_link"
) -> list[memoryview]:
    """Split-IMU CDR messages: ``AccelStamped`` (``accel.linear``), ``TwistStamped`` (``twist.angular``)
    or ``Vector3Stamped`` (``vector``) holding ``vectors`` (n, 3); the other half of a message is zero."""
    if msgtype not in _VECTOR_DOUBLES:
        raise BagError(f"encode_vector_batch: {msgtype} is not one of {', '.join(sorted(_VECTOR_DOUBLES))}")
    t = _stamps("encode_vector_batch", t_ns)
    n = t.shape[0]
    doubles = np.zeros((n, _VECTOR_DOUBLES[msgtype]))
    column = 3 if msgtype == MSGTYPE_TWIST_STAMPED else 0
    doubles[:, column : column + 3] = _rows("encode_vector_batch", "vectors", vectors, n, 3)
    return _encode_rows(t, [frame_id], doubles)
