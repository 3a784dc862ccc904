"""The IMU topics of a bag: one ``sensor_msgs/Imu`` topic, or split accelerometer and gyroscope topics.

:func:`find_imu_topics` finds them automatically when the bag has exactly one Imu topic, or no Imu topic
and exactly one candidate of each split kind (``AccelStamped`` / ``Vector3Stamped`` with ``acc`` in the
name; ``TwistStamped`` / ``Vector3Stamped`` with ``gyr`` in the name); named topics are checked.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Final

from deep_speed_ins.bags.messages import (
    MSGTYPE_ACCEL_STAMPED,
    MSGTYPE_IMU,
    MSGTYPE_TWIST_STAMPED,
    MSGTYPE_VECTOR3_STAMPED,
)
from deep_speed_ins.errors import BagError

__all__ = ["ACCEL_TYPES", "GYRO_TYPES", "ImuTopics", "find_imu_topics"]

ACCEL_TYPES: Final[tuple[str, ...]] = (MSGTYPE_ACCEL_STAMPED, MSGTYPE_VECTOR3_STAMPED)
GYRO_TYPES: Final[tuple[str, ...]] = (MSGTYPE_TWIST_STAMPED, MSGTYPE_VECTOR3_STAMPED)


@dataclass(frozen=True)
class ImuTopics:
    """The IMU input of a bag: one Imu topic, or split accel and gyro topics (with their types)."""

    imu: str | None = None
    accel: str | None = None
    accel_type: str | None = None
    gyro: str | None = None
    gyro_type: str | None = None

    @property
    def names(self) -> tuple[str, ...]:
        """The topic names read."""
        return tuple(t for t in (self.imu, self.accel, self.gyro) if t is not None)

    @property
    def split(self) -> bool:
        """Whether the input is split into accel and gyro topics."""
        return self.imu is None


def _listing(types: Mapping[str, str]) -> str:
    return ", ".join(f"{name} ({kind})" for name, kind in sorted(types.items())) or "none"


def find_imu_topics(
    types: Mapping[str, str],
    *,
    imu_topic: str | None = None,
    accel_topic: str | None = None,
    gyro_topic: str | None = None,
) -> ImuTopics:
    """The IMU topics of a bag with topic -> type ``types`` (module docstring); BagError when unclear."""

    def need(topic: str, allowed: Sequence[str], what: str) -> str:
        if topic not in types:
            raise BagError(f"the bag has no topic {topic} (topics: {_listing(types)})")
        if types[topic] not in allowed:
            raise BagError(
                f"topic {topic} holds {types[topic]}, which is not {what} ({' or '.join(allowed)})"
            )
        return types[topic]

    if imu_topic is not None:
        need(imu_topic, (MSGTYPE_IMU,), "an IMU message")
        return ImuTopics(imu=imu_topic)
    if accel_topic is not None and gyro_topic is not None:
        return ImuTopics(
            accel=accel_topic,
            accel_type=need(accel_topic, ACCEL_TYPES, "an accelerometer message"),
            gyro=gyro_topic,
            gyro_type=need(gyro_topic, GYRO_TYPES, "a gyroscope message"),
        )
    imus = sorted(t for t, k in types.items() if k == MSGTYPE_IMU)
    if len(imus) == 1:
        return ImuTopics(imu=imus[0])
    if len(imus) > 1:
        raise BagError(
            f"the bag has {len(imus)} sensor_msgs/msg/Imu topics ({', '.join(imus)}); "
            "name one with --imu-topic"
        )
    accels = sorted(
        t
        for t, k in types.items()
        if k == MSGTYPE_ACCEL_STAMPED or (k == MSGTYPE_VECTOR3_STAMPED and "acc" in t.lower())
    )
    gyros = sorted(
        t
        for t, k in types.items()
        if k == MSGTYPE_TWIST_STAMPED or (k == MSGTYPE_VECTOR3_STAMPED and "gyr" in t.lower())
    )
    if len(accels) == 1 and len(gyros) == 1 and accels[0] != gyros[0]:
        return ImuTopics(
            accel=accels[0], accel_type=types[accels[0]], gyro=gyros[0], gyro_type=types[gyros[0]]
        )
    raise BagError(
        f"cannot tell the IMU input of the bag (topics: {_listing(types)}); name it with --imu-topic or "
        "--accel-topic and --gyro-topic"
    )
