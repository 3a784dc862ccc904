"""The batch CDR codec: serialised messages <-> numpy arrays, one array per batch (the replay's speed).

CDR (little endian) of the fixed-layout messages of :mod:`deep_speed_ins.bags.messages`: a header
(stamp: int32 sec, uint32 nanosec; ``frame_id`` string), maybe more strings, then only float64 fields.
With equal string lengths the layout is the same for every message of a batch, so a batch is an
``(n, bytes)`` array read or written by numpy in one pass. A batch that is not uniform (big endian,
varying frame ids, malformed data) is decoded message by message with rosbags
(``Typestore.deserialize_cdr``) instead; the results are identical either way, and
``test/test_bag_codec.py`` pins both directions against rosbags' ``serialize_cdr`` /
``deserialize_cdr`` for every type here. Stamps are integer nanoseconds.
"""

from __future__ import annotations

import functools
import operator
import struct
from collections.abc import Callable, Iterator, Sequence
from typing import Any, NamedTuple, overload

import numpy as np
from numpy.typing import ArrayLike, NDArray
from rosbags.interfaces import Nodetype

from deep_speed_ins.bags.messages import (
    ACCEL_FIELDS,
    GYRO_FIELDS,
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
    VECTOR_DOUBLES,
    Message,
    diagonal_covariances,
    imu_fields,
    odometry_fields,
    odometry_parts,
    speed_fields,
    stamp_to_ns,
    stamps_ns,
    typestore,
    vector_fields,
    velocity_fields,
)
from deep_speed_ins.errors import BagError
from deep_speed_ins.units import NS_PER_S

__all__ = [
    "CODEC_MSGTYPES",
    "CdrRows",
    "DecodedVectors",
    "Raws",
    "decode_accel_batch",
    "decode_fields_batch",
    "decode_gyro_batch",
    "decode_imu_batch",
    "decode_odometry_batch",
    "decode_pressure_batch",
    "encode_imu_batch",
    "encode_odometry_batch",
    "encode_pressure_batch",
    "encode_speed_batch",
    "encode_vector_batch",
    "encode_velocity_batch",
    "fields_of_message",
]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

_CDR_LE = b"\x00\x01\x00\x00"
_STRINGS_AND_DOUBLES: dict[str, tuple[int, int]] = {
    MSGTYPE_IMU: (1, IMU_DOUBLES),
    MSGTYPE_ODOMETRY: (2, ODOM_DOUBLES),
    MSGTYPE_SPEED: (1, SPEED_DOUBLES),
    MSGTYPE_FLUID_PRESSURE: (1, PRESSURE_DOUBLES),
    **{msgtype: (1, k) for msgtype, k in VECTOR_DOUBLES.items()},
}
"""Per message type: its strings (``header.frame_id`` included) and float64 fields after the stamp."""
CODEC_MSGTYPES: tuple[str, ...] = tuple(_STRINGS_AND_DOUBLES)
"""The message types this codec reads and writes."""

Raws = Sequence[bytes | memoryview] | NDArray[np.uint8]
"""Serialised messages: a sequence of byte strings, or a (n, width) uint8 array of equal-length ones."""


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


# --------------------------------------------------------------------------------------------------
# Encoding.


class CdrRows(Sequence[memoryview]):
    """A batch of serialised messages of equal length: the rows of a ``(n, width)`` uint8 array.

    A sequence of memoryviews (one per message, made when asked for), so it goes wherever a list of
    serialised messages goes; :class:`~deep_speed_ins.bags.writer.BagWriter` writes it as whole runs
    of rows instead of message by message."""

    __slots__ = ("rows",)

    def __init__(self, rows: NDArray[np.uint8]) -> None:
        if rows.ndim != 2 or rows.dtype != np.uint8 or not rows.flags.c_contiguous:
            raise BagError(
                f"CdrRows needs a C-contiguous (n, width) uint8 array, got {rows.dtype} {rows.shape}"
            )
        self.rows = rows

    def __len__(self) -> int:
        return int(self.rows.shape[0])

    @overload
    def __getitem__(self, index: int) -> memoryview: ...

    @overload
    def __getitem__(self, index: slice) -> CdrRows: ...

    def __getitem__(self, index: int | slice) -> memoryview | CdrRows:
        if isinstance(index, slice):
            return CdrRows(np.ascontiguousarray(self.rows[index]))
        return memoryview(self.rows[index])

    def __iter__(self) -> Iterator[memoryview]:
        view = self.rows.reshape(-1).data
        width = int(self.rows.shape[1])
        return (view[i * width : (i + 1) * width] for i in range(len(self)))

    @property
    def width(self) -> int:
        """Bytes per message."""
        return int(self.rows.shape[1])


def _strings_block(strings: Sequence[str]) -> tuple[bytes, int]:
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


def _encode_uniform_rows(t_ns: IntArray, strings: Sequence[str], doubles: FloatArray) -> CdrRows:
    """CDR messages ``header(t, strings[0]) + strings[1:] + doubles (n, k)``, one row each."""
    n, k = doubles.shape
    if t_ns.shape != (n,):
        raise BagError(f"encode: {t_ns.shape[0]} stamps for {n} messages")
    if n and (t_ns.min() < 0 or t_ns.max() // NS_PER_S >= 2**31):
        raise BagError("encode: stamps must be non-negative and below 2**31 s")
    prefix, off = _strings_block(strings)
    width = 4 + off + 8 * k
    rows = np.empty((n, width), dtype=np.uint8)  # every byte is written below
    rows[:, 0:4] = np.frombuffer(_CDR_LE, dtype=np.uint8)
    sec, nanosec = np.divmod(t_ns, NS_PER_S)
    rows[:, 4:8] = sec.astype("<i4").view(np.uint8).reshape(n, 4)
    rows[:, 8:12] = nanosec.astype("<u4").view(np.uint8).reshape(n, 4)
    rows[:, 12 : 4 + off] = np.frombuffer(prefix, dtype=np.uint8)
    rows[:, 4 + off :] = np.ascontiguousarray(doubles, dtype="<f8").view(np.uint8).reshape(n, 8 * k)
    return CdrRows(rows)


def encode_imu_batch(
    t_ns: ArrayLike,
    gyro_rad_s: ArrayLike,
    accel_mps2: ArrayLike,
    *,
    frame_id: str = "imu_link",
    gyro_variance: ArrayLike | None = None,
    accel_variance: ArrayLike | None = None,
    orientation_wxyz: ArrayLike | None = None,
) -> CdrRows:
    """``sensor_msgs/Imu`` CDR messages, the layout of :func:`~deep_speed_ins.bags.messages.imu_message`:
    gyro/accel (n, 3), variances a scalar, (3,) or (n, 3) on the covariance diagonals (None: zeros,
    unknown); ``orientation_wxyz`` (n, 4) or None (identity quaternion, ``orientation_covariance[0] = -1``:
    no estimate)."""
    where = "encode_imu_batch"
    t = stamps_ns(where, t_ns)
    n = t.shape[0]
    fields = imu_fields(
        where,
        gyro_rad_s,
        accel_mps2,
        n,
        gyro_covariance=diagonal_covariances(where, gyro_variance, n),
        accel_covariance=diagonal_covariances(where, accel_variance, n),
        orientation_wxyz=orientation_wxyz,
    )
    return _encode_uniform_rows(t, [frame_id], fields)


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
) -> CdrRows:
    """``nav_msgs/Odometry`` CDR messages, the layout of
    :func:`~deep_speed_ins.bags.messages.odometry_message`: position (n, 3), orientation (n, 4)
    ``[w, x, y, z]``, body twist (n, 3) + (n, 3), covariances (6, 6) or (n, 6, 6)."""
    where = "encode_odometry_batch"
    t = stamps_ns(where, t_ns)
    fields = odometry_fields(
        where,
        position_m,
        orientation_wxyz,
        velocity_body_mps,
        angular_rate_body_rad_s,
        t.shape[0],
        pose_covariance=pose_covariance,
        twist_covariance=twist_covariance,
    )
    return _encode_uniform_rows(t, [frame_id, child_frame_id], fields)


def encode_speed_batch(
    t_ns: ArrayLike,
    speed_mps: ArrayLike,
    variance_mps2: ArrayLike,
    *,
    frame_id: str = "imu_link",
    horizontal: tuple[ArrayLike, ArrayLike] | None = None,
    vertical: tuple[ArrayLike, ArrayLike] | None = None,
) -> CdrRows:
    """Speed CDR messages, the layout of ``speed_node`` (:mod:`deep_speed_ins.bags.messages`): a part not
    provided is NaN with variance -1, the angular part and every other covariance entry 0."""
    where = "encode_speed_batch"
    t = stamps_ns(where, t_ns)
    fields = speed_fields(
        where, speed_mps, variance_mps2, t.shape[0], horizontal=horizontal, vertical=vertical
    )
    return _encode_uniform_rows(t, [frame_id], fields)


def encode_velocity_batch(
    t_ns: ArrayLike, velocity_mps: ArrayLike, covariance_mps2: ArrayLike, *, frame_id: str = "imu_link"
) -> CdrRows:
    """Velocity CDR messages, the layout of ``speed_node``'s ``/velocity``
    (:mod:`deep_speed_ins.bags.messages`): velocities (n, 3), covariances (n, 3, 3)."""
    where = "encode_velocity_batch"
    t = stamps_ns(where, t_ns)
    return _encode_uniform_rows(
        t, [frame_id], velocity_fields(where, velocity_mps, covariance_mps2, t.shape[0])
    )


def encode_pressure_batch(
    t_ns: ArrayLike, pressure_pa: ArrayLike, *, variance_pa2: float = 0.0, frame_id: str = "barometer"
) -> CdrRows:
    """``sensor_msgs/FluidPressure`` CDR messages: ``fluid_pressure`` (n,) in Pa, ``variance`` (0:
    unknown, as the message defines it)."""
    t = stamps_ns("encode_pressure_batch", t_ns)
    p = np.asarray(pressure_pa, dtype=np.float64)
    if p.shape != t.shape:
        raise BagError(
            f"encode_pressure_batch: {p.shape[0] if p.ndim else 1} pressures for {t.shape[0]} stamps"
        )
    return _encode_uniform_rows(t, [frame_id], np.column_stack([p, np.full(p.shape, float(variance_pa2))]))


def encode_vector_batch(
    msgtype: str, t_ns: ArrayLike, vectors: ArrayLike, *, frame_id: str = "imu_link"
) -> CdrRows:
    """Split-IMU CDR messages: ``AccelStamped`` (``accel.linear``), ``TwistStamped`` (``twist.angular``)
    or ``Vector3Stamped`` (``vector``) holding ``vectors`` (n, 3); the other half of a message is zero."""
    where = "encode_vector_batch"
    t = stamps_ns(where, t_ns)
    return _encode_uniform_rows(t, [frame_id], vector_fields(where, msgtype, vectors, t.shape[0]))


# --------------------------------------------------------------------------------------------------
# Decoding.


def _as_byte_strings(raws: Raws) -> Sequence[bytes | memoryview]:
    return [bytes(r) for r in raws] if isinstance(raws, np.ndarray) else raws


def _decode_uniform_rows(raws: Raws, n_strings: int, n_doubles: int) -> DecodedVectors | None:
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


@functools.cache
def _float64_getters(msgtype: str) -> tuple[tuple[Callable[[Message], Any], int], ...]:
    """``(getter, size)`` for each float64 field of ``msgtype`` in definition order (size 0: a scalar,
    else a fixed array), from the type store's definition; the header and strings are skipped."""
    store = typestore()
    found: list[tuple[Callable[[Message], Any], int]] = []

    def walk(typename: str, path: tuple[str, ...]) -> None:
        for name, (nodetype, desc) in store.fielddefs[typename][1]:
            where = (*path, name)
            getter = operator.attrgetter(".".join(where))
            if nodetype == Nodetype.NAME and desc == "std_msgs/msg/Header":
                continue
            if nodetype == Nodetype.NAME:
                walk(str(desc), where)
            elif nodetype == Nodetype.BASE and desc[0] == "float64":
                found.append((getter, 0))
            elif nodetype == Nodetype.ARRAY and desc[0] == (Nodetype.BASE, ("float64", 0)):
                found.append((getter, int(desc[1])))
            elif not (nodetype == Nodetype.BASE and desc[0] == "string"):
                raise BagError(f"{msgtype}: field {'.'.join(where)} is neither float64 nor a string")

    walk(msgtype, ())
    return tuple(found)


def fields_of_message(msg: Message, msgtype: str) -> FloatArray:
    """The float64 fields (k,) of a rosbags message of ``msgtype`` in definition order: what the CDR
    holds after its header and strings, and what :mod:`~deep_speed_ins.bags.messages` names."""
    parts: list[Any] = []
    for getter, size in _float64_getters(msgtype):
        value = getter(msg)
        if size:
            parts.extend(np.asarray(value, dtype=np.float64).tolist())
        else:
            parts.append(value)
    return np.array(parts, dtype=np.float64)


def _decode_with_rosbags(raws: Sequence[bytes | memoryview], msgtype: str, k: int) -> DecodedVectors:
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
            row = fields_of_message(msg, msgtype)
            stamp = stamp_to_ns(msg.header.stamp)
        except Exception:  # any malformed CDR: the message is dropped and counted
            continue
        if m == 0:
            frame = str(msg.header.frame_id)
        t[m] = stamp
        values[m] = row
        index[m] = i
        m += 1
    return DecodedVectors(t[:m], values[:m], frame, index[:m], len(raws))


def decode_fields_batch(raws: Raws, msgtype: str) -> DecodedVectors:
    """CDR messages of ``msgtype`` (one of :data:`CODEC_MSGTYPES`) -> their float64 fields (n, k)
    (:mod:`~deep_speed_ins.bags.messages`), header stamps and the first ``frame_id``."""
    if msgtype not in _STRINGS_AND_DOUBLES:
        raise BagError(f"decode: {msgtype} is not one of {', '.join(sorted(_STRINGS_AND_DOUBLES))}")
    n_strings, n_doubles = _STRINGS_AND_DOUBLES[msgtype]
    fast = _decode_uniform_rows(raws, n_strings, n_doubles)
    return fast if fast is not None else _decode_with_rosbags(_as_byte_strings(raws), msgtype, n_doubles)


def _select_fields(decoded: DecodedVectors, *parts: slice) -> DecodedVectors:
    """``decoded`` with only the fields ``parts`` (side by side, contiguous) as its values."""
    values = decoded.values
    return decoded._replace(values=np.ascontiguousarray(np.hstack([values[:, p] for p in parts])))


def decode_imu_batch(raws: Raws) -> DecodedVectors:
    """``sensor_msgs/Imu`` CDR messages -> values (n, 6) ``[gx, gy, gz, ax, ay, az]`` (header stamps)."""
    return _select_fields(
        decode_fields_batch(raws, MSGTYPE_IMU), IMU_ANGULAR_VELOCITY, IMU_LINEAR_ACCELERATION
    )


def _decode_vector_part(raws: Raws, msgtype: str, parts: dict[str, slice], what: str) -> DecodedVectors:
    if msgtype not in parts:
        raise BagError(f"cannot read a {what} from {msgtype}; expected one of {', '.join(sorted(parts))}")
    return _select_fields(decode_fields_batch(raws, msgtype), parts[msgtype])


def decode_accel_batch(raws: Raws, msgtype: str) -> DecodedVectors:
    """Accelerometer messages (``AccelStamped``: ``accel.linear``; ``Vector3Stamped``) -> values (n, 3)."""
    return _decode_vector_part(raws, msgtype, ACCEL_FIELDS, "accelerometer")


def decode_gyro_batch(raws: Raws, msgtype: str) -> DecodedVectors:
    """Gyroscope messages (``TwistStamped``: ``twist.angular``; ``Vector3Stamped``) -> values (n, 3)."""
    return _decode_vector_part(raws, msgtype, GYRO_FIELDS, "gyroscope")


def decode_pressure_batch(raws: Raws) -> DecodedVectors:
    """``sensor_msgs/FluidPressure`` CDR messages -> values (n, 1): the pressure in Pa (header stamps)."""
    return _select_fields(decode_fields_batch(raws, MSGTYPE_FLUID_PRESSURE), slice(0, 1))


def decode_odometry_batch(raws: Sequence[bytes | memoryview]) -> tuple[IntArray, FloatArray, FloatArray]:
    """``nav_msgs/Odometry`` messages -> t_ns (n,), position_m (n, 3), orientation_wxyz (n, 4).

    Undecodable messages are dropped.
    """
    decoded = decode_fields_batch(raws, MSGTYPE_ODOMETRY)
    parts = odometry_parts(decoded.values)
    return decoded.t_ns, parts.position_m, parts.orientation_wxyz
