"""Reading and writing rosbag2 bags (mcap or sqlite3) with ``rosbags``; no rclpy.

Messages use the ROS 2 Jazzy type store:

* ``sensor_msgs/msg/Imu`` (:func:`imu_message`): body-frame angular rate and specific force. Without an
  orientation, ``orientation_covariance[0] = -1`` (REP-145); a covariance of all zeros means unknown.
* ``nav_msgs/msg/Odometry`` (:func:`odometry_message`): pose in ``frame_id``, twist in the body frame
  ``child_frame_id`` (REP-105/nav_msgs convention).
* ``geometry_msgs/msg/TwistWithCovarianceStamped`` (:func:`speed_message`) carries a window speed:
  ``linear.x`` = speed with variance ``covariance[0]``; ``linear.y`` / ``linear.z`` = its horizontal /
  vertical parts with ``covariance[7]`` / ``[14]``. A component that is not provided (and the angular
  part) is NaN with variance -1, so it cannot be mistaken for a measurement.

Data time is the **header stamp** (integer nanoseconds); the writers also use it as the message log
time. Readers return messages in log-time order. Every failure to open, write or parse a bag (missing
path, corrupt file, unknown storage, missing topic, wrong type) raises :class:`BagError` with a
one-line message.
"""

from __future__ import annotations

import functools
import math
import shutil
import struct
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray
from rosbags.interfaces import Connection
from rosbags.rosbag2 import Reader, ReaderError, StoragePlugin, Writer, WriterError
from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.store import Typestore

from deep_speed_ins.errors import BagError
from deep_speed_ins.geometry import quat_conj, quat_rotate
from deep_speed_ins.simulator import SimRecording

__all__ = [
    "MSGTYPE_IMU",
    "MSGTYPE_ODOMETRY",
    "MSGTYPE_SPEED",
    "STORAGES",
    "TOPIC_GROUND_TRUTH",
    "TOPIC_IMU",
    "TOPIC_ODOM",
    "TOPIC_SPEED",
    "BagSummary",
    "BagWriter",
    "ImuArrays",
    "OdometryArrays",
    "SpeedArrays",
    "TopicSummary",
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

STORAGES: tuple[str, ...] = ("mcap", "sqlite3")
_PLUGINS = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}
_SUFFIXES = {".mcap": "mcap", ".db3": "sqlite3"}
_NS_PER_S = 1_000_000_000
_UNKNOWN_VARIANCE = -1.0

# What a corrupt or truncated bag makes rosbags raise besides its own errors.
_READ_ERRORS = (
    ReaderError,
    OSError,
    ValueError,
    KeyError,
    IndexError,
    TypeError,
    AssertionError,
    EOFError,
    struct.error,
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
        return max(0, self.end_ns - self.start_ns) / _NS_PER_S

    def count(self, topic: str) -> int:
        """Messages on ``topic`` (0 when absent)."""
        return sum(t.count for t in self.topics if t.name == topic)


# --------------------------------------------------------------------------------------------------
# Message construction (one function per message type).


def _stamp(t_ns: int) -> Message:
    if t_ns < 0:
        raise BagError(f"stamps must be non-negative nanoseconds, got {t_ns}")
    sec, nanosec = divmod(int(t_ns), _NS_PER_S)
    return typestore().types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec)


def _header(t_ns: int, frame_id: str) -> Message:
    return typestore().types["std_msgs/msg/Header"](stamp=_stamp(t_ns), frame_id=frame_id)


def _vector3(v: FloatArray) -> Message:
    return typestore().types["geometry_msgs/msg/Vector3"](x=float(v[0]), y=float(v[1]), z=float(v[2]))


def _quaternion(q_wxyz: FloatArray) -> Message:
    w, x, y, z = (float(c) for c in q_wxyz)
    return typestore().types["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w)


def _stamp_ns(header: Message) -> int:
    return int(header.stamp.sec) * _NS_PER_S + int(header.stamp.nanosec)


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
    """A ``geometry_msgs/msg/TwistWithCovarianceStamped`` holding a window speed (module docstring).

    ``horizontal`` / ``vertical`` are ``(speed_mps, variance_mps2)`` or None (NaN, variance -1).
    """
    ts = typestore().types
    nan = math.nan
    hx, hv = horizontal if horizontal is not None else (nan, _UNKNOWN_VARIANCE)
    vx, vv = vertical if vertical is not None else (nan, _UNKNOWN_VARIANCE)
    cov = np.zeros(36)
    cov[[0, 7, 14, 21, 28, 35]] = [
        variance_mps2,
        hv,
        vv,
        _UNKNOWN_VARIANCE,
        _UNKNOWN_VARIANCE,
        _UNKNOWN_VARIANCE,
    ]
    twist = ts["geometry_msgs/msg/Twist"](
        linear=_vector3(np.array([speed_mps, hx, vx], dtype=np.float64)),
        angular=_vector3(np.full(3, nan)),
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


def _imu_items(
    t_ns: ArrayLike,
    gyro_rad_s: ArrayLike,
    accel_mps2: ArrayLike,
    *,
    frame_id: str,
    gyro_variance: ArrayLike | None,
    accel_variance: ArrayLike | None,
    orientation_wxyz: ArrayLike | None,
) -> Iterator[tuple[int, Message]]:
    t = _stamps("write_imu", t_ns)
    n = t.shape[0]
    gyro = _rows("write_imu", "gyro_rad_s", gyro_rad_s, n, 3)
    accel = _rows("write_imu", "accel_mps2", accel_mps2, n, 3)
    q = None if orientation_wxyz is None else _rows("write_imu", "orientation_wxyz", orientation_wxyz, n, 4)
    gyro_cov = _diag_variances("write_imu", "gyro_variance", gyro_variance, n)
    accel_cov = _diag_variances("write_imu", "accel_variance", accel_variance, n)
    for i in range(n):
        yield (
            int(t[i]),
            imu_message(
                int(t[i]),
                gyro[i],
                accel[i],
                frame_id=frame_id,
                gyro_covariance=None if gyro_cov is None else gyro_cov[i],
                accel_covariance=None if accel_cov is None else accel_cov[i],
                orientation_wxyz=None if q is None else q[i],
            ),
        )


def _odometry_items(
    t_ns: ArrayLike,
    position_m: ArrayLike,
    orientation_wxyz: ArrayLike,
    velocity_body_mps: ArrayLike,
    angular_rate_body_rad_s: ArrayLike,
    *,
    pose_covariance: ArrayLike | None,
    twist_covariance: ArrayLike | None,
    frame_id: str,
    child_frame_id: str,
) -> Iterator[tuple[int, Message]]:
    t = _stamps("write_odometry", t_ns)
    n = t.shape[0]
    p = _rows("write_odometry", "position_m", position_m, n, 3)
    q = _rows("write_odometry", "orientation_wxyz", orientation_wxyz, n, 4)
    v = _rows("write_odometry", "velocity_body_mps", velocity_body_mps, n, 3)
    w = _rows("write_odometry", "angular_rate_body_rad_s", angular_rate_body_rad_s, n, 3)
    pose_cov = _matrices("write_odometry", "pose_covariance", pose_covariance, n)
    twist_cov = _matrices("write_odometry", "twist_covariance", twist_covariance, n)
    for i in range(n):
        yield (
            int(t[i]),
            odometry_message(
                int(t[i]),
                p[i],
                q[i],
                v[i],
                w[i],
                pose_covariance=None if pose_cov is None else pose_cov[i],
                twist_covariance=None if twist_cov is None else twist_cov[i],
                frame_id=frame_id,
                child_frame_id=child_frame_id,
            ),
        )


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


def _speed_items(
    t_ns: ArrayLike,
    speed_mps: ArrayLike,
    variance_mps2: ArrayLike,
    *,
    frame_id: str,
    horizontal: tuple[ArrayLike, ArrayLike] | None,
    vertical: tuple[ArrayLike, ArrayLike] | None,
) -> Iterator[tuple[int, Message]]:
    t = _stamps("write_speed", t_ns)
    n = t.shape[0]
    speed = np.asarray(speed_mps, dtype=np.float64)
    var = np.asarray(variance_mps2, dtype=np.float64)
    if speed.shape != (n,) or var.shape != (n,):
        raise BagError(f"write_speed: speed_mps and variance_mps2 must have shape ({n},)")
    hor = _component("write_speed", "horizontal", horizontal, n)
    ver = _component("write_speed", "vertical", vertical, n)
    for i in range(n):
        yield (
            int(t[i]),
            speed_message(
                int(t[i]),
                float(speed[i]),
                float(var[i]),
                frame_id=frame_id,
                horizontal=None if hor is None else (float(hor[0][i]), float(hor[1][i])),
                vertical=None if ver is None else (float(ver[0][i]), float(ver[1][i])),
            ),
        )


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

    def _write(self, topic: str, msgtype: str, items: Iterator[tuple[int, Message]]) -> None:
        conn = self._connection(topic, msgtype)
        store = typestore()
        try:
            for t_ns, msg in items:
                self._writer.write(conn, t_ns, store.serialize_cdr(msg, msgtype))
        except (WriterError, OSError) as err:
            raise BagError(f"cannot write {topic} to {self.path}: {err}") from err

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
        items = _imu_items(
            t_ns,
            gyro_rad_s,
            accel_mps2,
            frame_id=frame_id,
            gyro_variance=gyro_variance,
            accel_variance=accel_variance,
            orientation_wxyz=orientation_wxyz,
        )
        self._write(topic, MSGTYPE_IMU, items)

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
        items = _odometry_items(
            t_ns,
            position_m,
            orientation_wxyz,
            velocity_body_mps,
            angular_rate_body_rad_s,
            pose_covariance=pose_covariance,
            twist_covariance=twist_covariance,
            frame_id=frame_id,
            child_frame_id=child_frame_id,
        )
        self._write(topic, MSGTYPE_ODOMETRY, items)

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
        """Speed messages (:func:`speed_message`): t_ns, speed, variance (n,); ``horizontal`` /
        ``vertical`` = ``(speed (n,), variance (n,))`` or None (NaN, variance -1)."""
        items = _speed_items(
            t_ns, speed_mps, variance_mps2, frame_id=frame_id, horizontal=horizontal, vertical=vertical
        )
        self._write(topic, MSGTYPE_SPEED, items)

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


def write_recording(
    path: str | Path,
    recording: SimRecording,
    storage: str = "mcap",
    *,
    ground_truth_every: int = 1,
) -> BagSummary:
    """Write a :class:`deep_speed_ins.simulator.SimRecording` to a new bag and summarise it.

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
    imu = _imu_items(
        rec.imu_t_ns,
        rec.gyro_rad_s,
        rec.accel_mps2,
        frame_id="imu_link",
        gyro_variance=gyro_var,
        accel_variance=accel_var,
        orientation_wxyz=None,
    )
    truth = _odometry_items(
        rec.truth_t_ns[sel],
        rec.position_m[sel],
        q,
        velocity_body,
        rec.angular_rate_body_rad_s[sel],
        pose_covariance=None,
        twist_covariance=None,
        frame_id="odom",
        child_frame_id="imu_link",
    )
    with BagWriter(path, storage) as writer:
        writer.write_interleaved(
            [(TOPIC_IMU, MSGTYPE_IMU, imu), (TOPIC_GROUND_TRUTH, MSGTYPE_ODOMETRY, truth)]
        )
    return summarize_bag(path)


# --------------------------------------------------------------------------------------------------
# Reading.


def _storage_of(path: Path) -> str:
    files = [path] if path.is_file() else sorted(path.iterdir())
    for f in files:
        if f.suffix in _SUFFIXES:
            return _SUFFIXES[f.suffix]
    return "unknown"


def _open_reader(path: str | Path) -> Reader:
    p = Path(path)
    if not p.exists():
        raise BagError(f"bag {p} does not exist")
    try:
        reader = Reader(p)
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
