"""Whole-topic reads of a bag into arrays, and a bag's summary; no rclpy.

A bag is a rosbag2 bag (mcap or sqlite3) or a ROS 1 ``.bag`` file (:mod:`deep_speed_ins.bags.ros1`, its
messages converted to ROS 2 on reading). Data time is the **header stamp** (integer nanoseconds); the
writers also use it as the message log time. Readers return messages in log-time order. Every failure
to open or parse a bag (missing path, corrupt file, unknown storage, missing topic, wrong type) raises
:class:`~deep_speed_ins.errors.BagError` with a one-line message. Messages are deserialised with rosbags
and split into arrays through the layouts of :mod:`deep_speed_ins.bags.messages`. Long bags are read a
chunk at a time with :class:`~deep_speed_ins.bags.stream.BagStream`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray
from rosbags.rosbag2 import Reader

from deep_speed_ins.bags.codec import fields_of_message
from deep_speed_ins.bags.messages import (
    IMU_ANGULAR_VELOCITY,
    IMU_DOUBLES,
    IMU_LINEAR_ACCELERATION,
    MSGTYPE_FLUID_PRESSURE,
    MSGTYPE_IMU,
    MSGTYPE_ODOMETRY,
    MSGTYPE_SPEED,
    ODOM_DOUBLES,
    PRESSURE_DOUBLES,
    SPEED_DOUBLES,
    TOPIC_ODOM,
    TOPIC_SPEED,
    Message,
    odometry_parts,
    speed_parts,
    stamp_to_ns,
    typestore,
)
from deep_speed_ins.bags.ros1 import Ros1Bag
from deep_speed_ins.bags.storage import READ_ERRORS, is_ros1_bag, one_line, storage_of
from deep_speed_ins.errors import BagError
from deep_speed_ins.units import NS_PER_S

__all__ = [
    "BagSummary",
    "ImuArrays",
    "OdometryArrays",
    "SpeedArrays",
    "TopicSummary",
    "open_reader",
    "read_imu",
    "read_odometry",
    "read_pressure",
    "read_speed",
    "summarize_bag",
]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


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
# Reading.


def open_reader(path: str | Path) -> Reader | Ros1Bag:
    """An open rosbag2 ``Reader``, or a :class:`~deep_speed_ins.bags.ros1.Ros1Bag` for a ROS 1 bag;
    BagError (one line) when it cannot be opened."""
    p = Path(path)
    if not p.exists():
        raise BagError(f"bag {p} does not exist")
    reader: Reader | Ros1Bag
    try:
        reader = Ros1Bag(p) if is_ros1_bag(p) else Reader(p)
        reader.open()
    except READ_ERRORS as err:
        raise BagError(f"cannot open bag {p}: {one_line(err)}") from err
    return reader


def summarize_bag(path: str | Path) -> BagSummary:
    """Topics, message types, counts and time span of a bag (from its metadata)."""
    reader = open_reader(path)
    try:
        topics = tuple(
            TopicSummary(name, info.msgtype or "", int(info.msgcount))
            for name, info in sorted(reader.topics.items())
        )
        count = reader.message_count
        start = reader.start_time if count else 0
        end = reader.end_time - 1 if count else 0
    except READ_ERRORS as err:
        raise BagError(f"cannot read bag {path}: {one_line(err)}") from err
    finally:
        reader.close()
    return BagSummary(Path(path), storage_of(Path(path)), topics, int(start), int(end))


def _read_messages(path: str | Path, topic: str | None, msgtype: str) -> tuple[str, list[Message]]:
    """All messages of ``topic`` (or of the only topic of ``msgtype`` when None), in log-time order."""
    reader = open_reader(path)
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
        if isinstance(reader, Ros1Bag) and any(c.topic in reader.unconverted() for c in conns):
            raise BagError(
                f"ROS 1 topic {names[0]} of {path} holds {msgtype} with a non-standard message definition "
                "(md5sum); it cannot be converted to ROS 2"
            )
        store = typestore()
        msgs = [store.deserialize_cdr(raw, msgtype) for _, _, raw in reader.messages(connections=conns)]
    except READ_ERRORS as err:
        raise BagError(f"cannot read {topic or msgtype} from bag {path}: {one_line(err)}") from err
    finally:
        reader.close()
    return names[0], msgs


def _stamps_and_fields(msgs: list[Message], msgtype: str, k: int) -> tuple[IntArray, FloatArray]:
    """Header stamps (n,) and float64 fields (n, k) of deserialised messages."""
    t = np.fromiter((stamp_to_ns(m.header.stamp) for m in msgs), dtype=np.int64, count=len(msgs))
    fields = np.empty((len(msgs), k))
    for i, m in enumerate(msgs):
        fields[i] = fields_of_message(m, msgtype)
    return t, fields


def read_imu(path: str | Path, topic: str | None = None) -> ImuArrays:
    """IMU samples of ``topic`` (default: the bag's only ``sensor_msgs/Imu`` topic), header stamps."""
    _, msgs = _read_messages(path, topic, MSGTYPE_IMU)
    t, fields = _stamps_and_fields(msgs, MSGTYPE_IMU, IMU_DOUBLES)
    gyro = np.ascontiguousarray(fields[:, IMU_ANGULAR_VELOCITY])
    accel = np.ascontiguousarray(fields[:, IMU_LINEAR_ACCELERATION])
    return ImuArrays(t, gyro, accel)


def read_odometry(path: str | Path, topic: str = TOPIC_ODOM) -> OdometryArrays:
    """Odometry of ``topic`` as arrays (header stamps; frame ids of the first message)."""
    _, msgs = _read_messages(path, topic, MSGTYPE_ODOMETRY)
    t, fields = _stamps_and_fields(msgs, MSGTYPE_ODOMETRY, ODOM_DOUBLES)
    frame = str(msgs[0].header.frame_id) if msgs else ""
    child = str(msgs[0].child_frame_id) if msgs else ""
    return OdometryArrays(t, *odometry_parts(fields), frame, child)


def read_pressure(path: str | Path, topic: str | None = None) -> tuple[IntArray, FloatArray] | None:
    """Barometer readings ``(t_ns (n,), pressure_pa (n,))`` of ``topic`` (default: the bag's only
    ``sensor_msgs/FluidPressure`` topic; None when it has none or several), sorted by header stamp."""
    if topic is None:
        reader = open_reader(path)
        try:
            found = sorted({c.topic for c in reader.connections if c.msgtype == MSGTYPE_FLUID_PRESSURE})
        finally:
            reader.close()
        if len(found) != 1:
            return None
        topic = found[0]
    _, msgs = _read_messages(path, topic, MSGTYPE_FLUID_PRESSURE)
    t, fields = _stamps_and_fields(msgs, MSGTYPE_FLUID_PRESSURE, PRESSURE_DOUBLES)
    order = np.argsort(t, kind="stable")
    return t[order], np.ascontiguousarray(fields[order, 0])


def read_speed(path: str | Path, topic: str = TOPIC_SPEED) -> SpeedArrays:
    """Speeds of ``topic`` (the layout of :mod:`deep_speed_ins.bags.messages`) as arrays, header stamps."""
    _, msgs = _read_messages(path, topic, MSGTYPE_SPEED)
    t, fields = _stamps_and_fields(msgs, MSGTYPE_SPEED, SPEED_DOUBLES)
    frame = str(msgs[0].header.frame_id) if msgs else ""
    return SpeedArrays(t, *speed_parts(fields), frame)
