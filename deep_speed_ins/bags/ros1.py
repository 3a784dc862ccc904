"""ROS 1 bags, read with ``rosbags.rosbag1`` and converted on reading to ROS 2.

A ROS 1 bag (a file named ``.bag`` or starting with the ``#ROSBAG V2.0`` magic; storage ``"rosbag1"``)
has every message converted, byte level, to the ROS 2 CDR of the same type (``Typestore.ros1_to_cdr``
with the Jazzy store: the ``Header.seq`` field is dropped, stamps and everything else are copied).
Everything downstream (:class:`~deep_speed_ins.bags.stream.BagStream`, the batch decoders,
:func:`~deep_speed_ins.bags.reader.read_imu` ...) therefore sees exactly what a rosbag2 bag of the same
data gives, byte for byte, and the rosbag2 paths (the mcap batch fast path included) are unchanged.
Supported: every type whose ROS 1 definition hash (the connection's md5sum) is Noetic's and whose Noetic
and Jazzy wire formats agree, among them ``sensor_msgs/Imu``, ``nav_msgs/Odometry``,
``geometry_msgs/TwistWithCovarianceStamped``, ``AccelStamped``, ``TwistStamped`` and ``Vector3Stamped``.
A topic of any other type (unknown, or a non-standard definition under a standard name) is listed with
its type and its messages are yielded with empty data, which no decoder accepts, so nothing is misread
(:meth:`Ros1Bag.unconverted` names such topics; ``read_*`` and ``replay`` refuse one as their input,
with one line); a message that does not convert is yielded empty too and counted as undecodable.
rosbags reads a ROS 1 bag through its index, so one without (truncated, a cut index, a recorder that
died) is refused with one line; damage found while reading the chunks ends the read where it is, as for
rosbag2. Output is always rosbag2 (:class:`~deep_speed_ins.bags.writer.BagWriter`).
"""

from __future__ import annotations

import contextlib
import functools
from collections.abc import Collection, Iterator
from pathlib import Path
from typing import Any

from rosbags.interfaces import Connection, Nodetype
from rosbags.rosbag1 import Reader as Ros1Reader
from rosbags.rosbag1 import ReaderError as Ros1ReaderError
from rosbags.serde import SerdeError
from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.store import Typestore

from deep_speed_ins.bags.messages import typestore
from deep_speed_ins.bags.storage import READ_ERRORS

__all__ = ["Ros1Bag", "ros1_convertible"]


@functools.cache
def _ros1_typestore() -> Typestore:
    """The ROS 1 Noetic type store: the definitions ROS 1 bags are checked against."""
    return get_typestore(Stores.ROS1_NOETIC)


@functools.cache
def ros1_convertible(msgtype: str, md5sum: str) -> bool:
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


class Ros1Bag:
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
        return {c.topic: c.msgtype for c in self.connections if not ros1_convertible(c.msgtype, c.digest)}

    def messages(
        self, connections: Collection[Connection] = ()
    ) -> Iterator[tuple[Connection, int, bytes | memoryview]]:
        """``(connection, log time ns, ROS 2 CDR)`` in log-time order; empty data where the message's
        type or the message itself does not convert."""
        store = typestore()
        for conn, t_ns, raw in self._reader.messages(connections=connections):
            data: bytes | memoryview = b""
            if ros1_convertible(conn.msgtype, conn.digest):
                with contextlib.suppress(SerdeError, *READ_ERRORS):
                    data = store.ros1_to_cdr(raw, conn.msgtype)
            yield conn, t_ns, data
