"""The ROS 1 part of the bag corpus: record layout, a recording writer, and the damaged ``.bag`` files.

ROS 1 bags are an input format of ``replay`` (:mod:`deep_speed_ins.bags.ros1` converts their messages to
ROS 2 CDR on reading), so they have a corpus of their own:

* :func:`write_ros1_recording`: a simulated recording as a ROS 1 bag file, written independently of the
  package's encoders (the clean bag of :func:`support.fault_corpus.write_clean_bag` with storage
  ``"rosbag1"``).
* :func:`ros1_records`: the records of a ROS 1 bag (:class:`Ros1Record`).
* :func:`add_ros1_cases`: damaged copies of a clean ROS 1 bag (called by
  :func:`support.fault_corpus.bag_corpus`): truncation at many offsets (the bag header, mid-chunk, index
  data, the index at the end), bit flips in the bag header, in chunk and message record headers, in
  index-data, connection and chunk-info records and in payloads, a missing or cut index, cut payloads,
  unknown types and a non-standard ``sensor_msgs/Imu`` definition, bz2 and lz4 chunks clean and damaged,
  zero-length files and directories named ``.bag``.
* :func:`unindexed_ros1_bag` and :func:`small_ros1_bag`: the unindexed ROS 1 bag that the rosbag2
  corpora carry as a foreign format.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from deep_speed_ins.bags.messages import (
    MSGTYPE_ACCEL_STAMPED,
    MSGTYPE_IMU,
    MSGTYPE_ODOMETRY,
    MSGTYPE_TWIST_STAMPED,
    MSGTYPE_VECTOR3_STAMPED,
    TOPIC_GROUND_TRUTH,
    TOPIC_IMU,
)
from deep_speed_ins.errors import ConfigError
from deep_speed_ins.geometry import quat_conj, quat_rotate
from deep_speed_ins.sim.simulator import SimRecording
from support.corpus_cases import (
    ANY_OUTCOME,
    MCAP_MAGIC,
    UNKNOWN_MSGDEF,
    UNKNOWN_MSGTYPE,
    CaseBuilder,
    Outcome,
    flip_bit,
    seeded_offsets,
)

__all__ = [
    "Ros1Record",
    "add_ros1_cases",
    "ros1_records",
    "small_ros1_bag",
    "unindexed_ros1_bag",
    "write_ros1_recording",
]

# ---------------------------------------------------------------------------------------- ROS 1 layout

_ROS1_OP_MESSAGE, _ROS1_OP_BAG_HEADER, _ROS1_OP_INDEX, _ROS1_OP_CHUNK = 0x02, 0x03, 0x04, 0x05
_ROS1_OP_CHUNK_INFO, _ROS1_OP_CONNECTION = 0x06, 0x07
_ROS1_MAGIC = b"#ROSBAG V2.0\n"
# Offsets in a ROS 1 sensor_msgs/Imu with frame "imu_link": seq 4, stamp 8, frame_id 4 + 8, then doubles
# (orientation 4, covariance 9, angular velocity 3, covariance 9) before linear_acceleration.x.
_ROS1_IMU_SEQ, _ROS1_IMU_STAMP, _ROS1_IMU_FRAME_LENGTH = 0, 4, 12
_ROS1_IMU_ACCEL_X = 24 + 8 * 25


@dataclass(frozen=True)
class Ros1Record:
    """One ROS 1 bag record: file offset, opcode, header and data lengths, whether it lies inside a
    chunk, and its header fields as ``(name, value offset, value length)``."""

    offset: int
    opcode: int
    header_length: int
    data_length: int
    in_chunk: bool
    fields: tuple[tuple[str, int, int], ...]

    @property
    def data_offset(self) -> int:
        """File offset of the record's data."""
        return self.offset + 4 + self.header_length + 4

    @property
    def end(self) -> int:
        """File offset just past the record."""
        return self.data_offset + self.data_length

    def field(self, name: str) -> tuple[int, int]:
        """File offset and length of the value of header field ``name``."""
        for key, off, size in self.fields:
            if key == name:
                return off, size
        raise ConfigError(f"a ROS 1 record at byte {self.offset} has no field {name!r}")

    def value(self, data: bytes, name: str) -> bytes:
        """The value of header field ``name`` in the file ``data``."""
        off, size = self.field(name)
        return data[off : off + size]


def _ros1_fields(data: bytes, pos: int, stop: int) -> tuple[tuple[str, int, int], ...]:
    """The ``name=value`` fields of a ROS 1 header in ``data[pos:stop]``: (name, value offset, length)."""
    fields: list[tuple[str, int, int]] = []
    while pos + 4 <= stop:
        (size,) = struct.unpack_from("<I", data, pos)
        entry = data[pos + 4 : pos + 4 + size]
        eq = entry.index(b"=")
        fields.append((entry[:eq].decode(), pos + 4 + eq + 1, size - eq - 1))
        pos += 4 + size
    return tuple(fields)


def _ros1_record(data: bytes, off: int, in_chunk: bool) -> Ros1Record:
    (header_length,) = struct.unpack_from("<I", data, off)
    fields = _ros1_fields(data, off + 4, off + 4 + header_length)
    (data_length,) = struct.unpack_from("<I", data, off + 4 + header_length)
    op = next(data[v] for k, v, _ in fields if k == "op")
    return Ros1Record(off, op, header_length, data_length, in_chunk, fields)


def ros1_records(data: bytes) -> list[Ros1Record]:
    """Every record of a ROS 1 bag (version 2.0, uncompressed chunks), chunk contents included, in file
    order."""
    if data[: len(_ROS1_MAGIC)] != _ROS1_MAGIC:
        raise ConfigError("not a ROS 1 bag (version 2.0)")
    out: list[Ros1Record] = []
    off = len(_ROS1_MAGIC)
    while off + 8 <= len(data):
        rec = _ros1_record(data, off, False)
        out.append(rec)
        if rec.opcode == _ROS1_OP_CHUNK:
            if rec.value(data, "compression") != b"none":
                raise ConfigError("compressed ROS 1 chunks are not supported here")
            pos = rec.data_offset
            while pos + 8 <= rec.end:
                inner = _ros1_record(data, pos, True)
                out.append(inner)
                pos = inner.end
        off = rec.end
    return out


def _ros1_imu_messages(data: bytes, recs: list[Ros1Record]) -> list[Ros1Record]:
    """The message data records of ``/imu``, in file order."""
    imu_conns = {
        r.value(data, "conn")
        for r in recs
        if r.opcode == _ROS1_OP_CONNECTION and r.value(data, "topic") == TOPIC_IMU.encode()
    }
    return [r for r in recs if r.opcode == _ROS1_OP_MESSAGE and r.value(data, "conn") in imu_conns]


# ------------------------------------------------------------------------------------- ROS 1 recording

_SPLIT_TYPES = {
    "accel": (MSGTYPE_ACCEL_STAMPED, MSGTYPE_VECTOR3_STAMPED),
    "gyro": (MSGTYPE_TWIST_STAMPED, MSGTYPE_VECTOR3_STAMPED),
}


def write_ros1_recording(
    path: str | Path,
    recording: SimRecording,
    *,
    split: tuple[str, str] | None = None,
    chunk_bytes: int = 64 * 1024,
) -> Path:
    """A :class:`~deep_speed_ins.sim.simulator.SimRecording` as a new ROS 1 bag file, written independently
    of this package's encoders (``rosbags.rosbag1.Writer``, messages built and serialised with the
    ROS 1 Noetic type store, ``Header.seq`` counting up): the same data as
    :func:`deep_speed_ins.sim.recording_bag.write_recording` writes, ``/imu`` and ``/ground_truth/odom``.

    ``split`` = ``(accel_type, gyro_type)`` writes ``/accel`` (``AccelStamped`` or ``Vector3Stamped``)
    and ``/gyro`` (``TwistStamped`` or ``Vector3Stamped``) instead of ``/imu``. ``chunk_bytes`` is the
    writer's chunk threshold (small, so that a short bag has several chunks to damage). Messages are
    written in stamp order, ties in the order IMU, ground truth (the order ``write_recording`` keeps).
    """
    from rosbags.rosbag1 import Writer, WriterError
    from rosbags.typesys import Stores, get_typestore

    out = Path(path)
    if out.exists():
        raise ConfigError(f"{out} already exists; not overwriting")
    if split is not None and (split[0] not in _SPLIT_TYPES["accel"] or split[1] not in _SPLIT_TYPES["gyro"]):
        raise ConfigError(f"split must be (accel type, gyro type) from {_SPLIT_TYPES}, got {split!r}")
    if chunk_bytes < 1:
        raise ConfigError(f"chunk_bytes must be positive, got {chunk_bytes}")
    store = get_typestore(Stores.ROS1_NOETIC)
    ty = store.types
    rec = recording
    noise = rec.config.noise
    gyro_var = noise.gyro_noise_std_rad_s(rec.imu_rate_hz) ** 2
    accel_var = noise.accel_noise_std_mps2(rec.imu_rate_hz) ** 2
    velocity_body = quat_rotate(quat_conj(rec.orientation_wxyz), rec.velocity_mps)
    seqs: dict[str, int] = {}

    def header(topic: str, t_ns: int, frame_id: str) -> Any:
        seq = seqs.get(topic, 0)
        seqs[topic] = seq + 1
        sec, nsec = divmod(int(t_ns), 1_000_000_000)
        stamp = ty["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec)
        return ty["std_msgs/msg/Header"](seq=seq, stamp=stamp, frame_id=frame_id)

    def vec(v: Any) -> Any:
        return ty["geometry_msgs/msg/Vector3"](x=float(v[0]), y=float(v[1]), z=float(v[2]))

    zero = np.zeros(3)
    items: list[tuple[int, int, str, str, Any]] = []  # (stamp, tie order, topic, type, message)
    for i, t_ns in enumerate(rec.imu_t_ns.tolist()):
        gyro, accel = rec.gyro_rad_s[i], rec.accel_mps2[i]
        if split is None:
            orientation_cov = np.zeros(9)
            orientation_cov[0] = -1.0
            msg = ty[MSGTYPE_IMU](
                header=header(TOPIC_IMU, t_ns, "imu_link"),
                orientation=ty["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
                orientation_covariance=orientation_cov,
                angular_velocity=vec(gyro),
                angular_velocity_covariance=np.diag(np.full(3, gyro_var)).reshape(9),
                linear_acceleration=vec(accel),
                linear_acceleration_covariance=np.diag(np.full(3, accel_var)).reshape(9),
            )
            items.append((t_ns, 0, TOPIC_IMU, MSGTYPE_IMU, msg))
            continue
        for k, (topic, kind, value) in enumerate((("/gyro", split[1], gyro), ("/accel", split[0], accel))):
            head = header(topic, t_ns, "imu_link")
            if kind == MSGTYPE_VECTOR3_STAMPED:
                msg = ty[kind](header=head, vector=vec(value))
            elif kind == MSGTYPE_ACCEL_STAMPED:
                msg = ty[kind](
                    header=head, accel=ty["geometry_msgs/msg/Accel"](linear=vec(value), angular=vec(zero))
                )
            else:
                msg = ty[kind](
                    header=head, twist=ty["geometry_msgs/msg/Twist"](linear=vec(zero), angular=vec(value))
                )
            items.append((t_ns, k, topic, kind, msg))
    for i, t_ns in enumerate(rec.truth_t_ns.tolist()):
        p, q = rec.position_m[i], rec.orientation_wxyz[i]
        pose = ty["geometry_msgs/msg/Pose"](
            position=ty["geometry_msgs/msg/Point"](x=float(p[0]), y=float(p[1]), z=float(p[2])),
            orientation=ty["geometry_msgs/msg/Quaternion"](
                x=float(q[1]), y=float(q[2]), z=float(q[3]), w=float(q[0])
            ),
        )
        twist = ty["geometry_msgs/msg/Twist"](
            linear=vec(velocity_body[i]), angular=vec(rec.angular_rate_body_rad_s[i])
        )
        msg = ty[MSGTYPE_ODOMETRY](
            header=header(TOPIC_GROUND_TRUTH, t_ns, "odom"),
            child_frame_id="imu_link",
            pose=ty["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
            twist=ty["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=np.zeros(36)),
        )
        items.append((t_ns, 2, TOPIC_GROUND_TRUTH, MSGTYPE_ODOMETRY, msg))
    items.sort(key=lambda item: (item[0], item[1]))
    try:
        with Writer(out) as writer:
            writer.chunk_threshold = chunk_bytes
            conns: dict[str, Any] = {}
            for t_ns, _, topic, kind, msg in items:
                if topic not in conns:
                    conns[topic] = writer.add_connection(topic, kind, typestore=store)
                writer.write(conns[topic], t_ns, store.serialize_ros1(msg, kind))
    except (WriterError, OSError) as err:
        out.unlink(missing_ok=True)
        raise ConfigError(f"cannot write ROS 1 bag {out}: {err}") from err
    return out


# -------------------------------------------------------------------------------------- unindexed bag


def unindexed_ros1_bag(data: bytes) -> bytes:
    """A ROS 1 bag with ``index_pos`` 0 in its bag header, what ``rosbag record`` leaves when it dies."""
    header = ros1_records(data)[0]
    out = bytearray(data)
    off, size = header.field("index_pos")
    out[off : off + size] = bytes(size)
    return bytes(out)


def small_ros1_bag(root: Path) -> bytes:
    """A small valid ROS 1 bag (sensor_msgs/Imu), as bytes."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC)
    imu = store.types["sensor_msgs/msg/Imu"]
    header = store.types["std_msgs/msg/Header"]
    time = store.types["builtin_interfaces/msg/Time"]
    vec = store.types["geometry_msgs/msg/Vector3"]
    quat = store.types["geometry_msgs/msg/Quaternion"]
    path = root / ".ros1_scratch.bag"
    path.unlink(missing_ok=True)
    with Writer(path) as writer:
        conn = writer.add_connection("/imu", "sensor_msgs/msg/Imu", typestore=store)
        for i in range(20):
            t_ns = 1_000_000_000 + i * 10_000_000
            msg = imu(
                header=header(
                    seq=i, stamp=time(sec=t_ns // 10**9, nanosec=t_ns % 10**9), frame_id="imu_link"
                ),
                orientation=quat(x=0.0, y=0.0, z=0.0, w=1.0),
                orientation_covariance=np.zeros(9),
                angular_velocity=vec(x=0.0, y=0.0, z=0.0),
                angular_velocity_covariance=np.zeros(9),
                linear_acceleration=vec(x=0.0, y=0.0, z=9.81),
                linear_acceleration_covariance=np.zeros(9),
            )
            writer.write(conn, t_ns, store.serialize_ros1(msg, "sensor_msgs/msg/Imu"))
    data = path.read_bytes()
    path.unlink()
    return data


# ----------------------------------------------------------------------------------------- ROS 1 cases


def _ros1_rebuild(
    b: CaseBuilder,
    name: str,
    *,
    imu_type: str | None = None,
    imu_md5sum: str | None = None,
    cut_imu: tuple[int, ...] = (),
    keep_bytes: int = 60,
    extra_unknown: int = 0,
    compression: str | None = None,
) -> Path:
    """A new ROS 1 bag written with rosbags from the clean one's messages: ``/imu`` declared as
    ``imu_type`` (with its own definition) or with the definition hash ``imu_md5sum``, the ``/imu``
    messages at positions ``cut_imu`` cut to ``keep_bytes``, ``extra_unknown`` messages on an extra
    topic of a type no type store knows, chunks compressed with ``compression`` (bz2, lz4). Every
    length and index of the file stays valid."""
    from rosbags.rosbag1 import Reader, Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC)
    path = b.case_path(name)
    with Reader(b.clean) as reader:
        conns = list(reader.connections)
        messages = [(c.topic, int(t), bytes(raw)) for c, t, raw in reader.messages()]
    writer = Writer(path)
    writer.chunk_threshold = 64 * 1024
    if compression is not None:
        writer.set_compression(Writer.CompressionFormat[compression.upper()])
    with writer:
        out = {}
        for c in conns:
            if c.topic == TOPIC_IMU and imu_type is not None:
                out[c.topic] = writer.add_connection(
                    c.topic, imu_type, msgdef=UNKNOWN_MSGDEF, md5sum="0" * 32
                )
            elif c.topic == TOPIC_IMU and imu_md5sum is not None:
                msgdef = store.generate_msgdef(c.msgtype, ros_version=1)[0]
                out[c.topic] = writer.add_connection(c.topic, c.msgtype, msgdef=msgdef, md5sum=imu_md5sum)
            else:
                out[c.topic] = writer.add_connection(c.topic, c.msgtype, typestore=store)
        extra = None
        if extra_unknown:
            extra = writer.add_connection(
                "/vendor/raw", UNKNOWN_MSGTYPE, msgdef=UNKNOWN_MSGDEF, md5sum="0" * 32
            )
        imu_index = 0
        cut = set(cut_imu)
        for topic, t_ns, raw in messages:
            data = raw
            if topic == TOPIC_IMU:
                if imu_index in cut:
                    data = raw[:keep_bytes]
                imu_index += 1
                if extra is not None and imu_index <= extra_unknown:
                    writer.write(extra, t_ns, bytes(48))
            writer.write(out[topic], t_ns, data)
    return path


def add_ros1_cases(b: CaseBuilder, rng: np.random.Generator) -> None:
    """Damaged copies of a clean uncompressed ROS 1 bag. rosbags reads a ROS 1 bag through its index
    (the connection and chunk-info records at ``index_pos``, written last) and the index-data records
    after each chunk, so anything that loses them is refused; damage inside the chunks is found while
    reading (read up to it) or is different data (counted or filtered)."""
    data = b.data
    n = len(data)
    recs = ros1_records(data)
    top = [r for r in recs if not r.in_chunk]
    header = top[0]
    chunks = [r for r in top if r.opcode == _ROS1_OP_CHUNK]
    indexes = [r for r in top if r.opcode == _ROS1_OP_INDEX]
    index_conns = [r for r in top if r.opcode == _ROS1_OP_CONNECTION]
    chunk_infos = [r for r in top if r.opcode == _ROS1_OP_CHUNK_INFO]
    imu = _ros1_imu_messages(data, recs)
    if header.opcode != _ROS1_OP_BAG_HEADER or len(chunks) < 3 or not index_conns or not chunk_infos:
        raise ConfigError("the clean ROS 1 bag needs a bag header, at least 3 chunks and an index")
    (index_pos,) = struct.unpack_from("<Q", data, header.field("index_pos")[0])
    refused = frozenset({Outcome.REFUSED})
    replayed = frozenset({Outcome.REPLAYED})
    read_on = frozenset({Outcome.PARTIAL, Outcome.REPLAYED})

    # Zero-length, directories, wrong names and foreign formats.
    b.file("zero_length.bag", "zero-length file", b"", refused, "bare 0 B file")
    path = b.case_path("directory_named_like_a_bag.bag")
    path.mkdir()
    b.add(path.name, "a directory instead of a file", path, refused, "empty folder x.bag")
    path = b.case_path("bag_inside_a_directory.bag")
    path.mkdir()
    (path / "clean.bag").write_bytes(data)
    b.add(path.name, "a directory instead of a file", path, refused, "folder x.bag holding a ROS 1 bag")
    b.file("text_file.bag", "wrong extension or foreign format", b"not a bag\n" * 40, refused, "plain text")
    b.file(
        "mcap_magic.bag",
        "wrong extension or foreign format",
        MCAP_MAGIC + data[len(MCAP_MAGIC) :],
        refused,
        "MCAP magic in front of a ROS 1 bag",
    )
    b.file(
        "version_1_2.bag",
        "wrong extension or foreign format",
        data.replace(b"#ROSBAG V2.0", b"#ROSBAG V1.2", 1),
        refused,
        "ROS 1 bag format 1.2 (not supported)",
    )
    b.file(
        "ros1_named_mcap.mcap",
        "wrong extension or foreign format",
        data,
        replayed,
        "a ROS 1 bag named .mcap: recognised by its magic and read",
    )

    # Missing index: unindexed (a recorder that died), the index cut off, one chunk's index data cut.
    b.file("index_pos_zero.bag", "missing or cut index", unindexed_ros1_bag(data), refused, "index_pos 0")
    b.file("index_cut_off.bag", "missing or cut index", data[:index_pos], refused, "cut at index_pos")
    b.file(
        "index_data_removed.bag",
        "missing or cut index",
        data[: indexes[0].offset] + data[indexes[0].end :],
        refused,
        "the first chunk's first index-data record removed (offsets after it shift)",
    )

    # Truncation: the index is at the end, so any cut loses it.
    cuts = {
        "magic": 5,
        "bag_header": header.offset + 30,
        "bag_header_padding": header.data_offset + 2000,
        "first_chunk_header": chunks[0].offset + 10,
        "mid_first_message": imu[0].data_offset + 20,
        "between_chunk_and_index": chunks[1].end,
        "mid_index_data": indexes[2].offset + 40,
        "mid_last_chunk": (chunks[-1].data_offset + chunks[-1].end) // 2,
        "mid_index_connections": index_conns[len(index_conns) // 2].offset + 25,
        "mid_chunk_info": chunk_infos[len(chunk_infos) // 2].offset + 30,
        "last_byte": n - 1,
    }
    for k, frac in enumerate((0.2, 0.35, 0.5, 0.65, 0.8, 0.9, 0.97)):
        cuts[f"at_{round(frac * 100)}pct"] = int(n * frac) + k * 7
    for i, off in enumerate(seeded_offsets(header.end, n, 6, rng)):
        cuts[f"seeded_{i}"] = off
    for name, off in cuts.items():
        b.file(f"truncated_{name}.bag", "truncation", data[:off], refused, f"cut at byte {off} of {n}")

    def flip(
        name: str,
        fault_class: str,
        off: int,
        bit: int,
        expected: frozenset[Outcome],
        *,
        undecodable: int | None = None,
    ) -> None:
        path = b.case_path(f"bitflip_{name}.bag")
        path.write_bytes(flip_bit(data, off, bit))
        b.add(path.name, fault_class, path, expected, f"byte {off} bit {bit}", undecodable=undecodable)

    # Bit flips in the bag header.
    head = "bit flip in the bag header"
    flip("magic", head, 3, 1, refused)
    flip("header_op", head, header.field("op")[0], 0, refused)
    flip("header_index_pos_high", head, header.field("index_pos")[0] + 3, 4, refused)
    flip("header_conn_count", head, header.field("conn_count")[0], 3, refused)
    flip("header_chunk_count", head, header.field("chunk_count")[0], 0, ANY_OUTCOME)
    flip("header_field_name", head, header.field("index_pos")[0] - 3, 2, refused)
    flip("header_padding", head, header.data_offset + 100, 0, replayed)
    # Bit flips in record headers: chunk headers are read on opening, message records while reading.
    record = "bit flip in record headers"
    mid = imu[len(imu) // 2]
    flip("chunk_compression", record, chunks[1].field("compression")[0], 1, refused)
    flip("chunk_size", record, chunks[1].field("size")[0] + 2, 5, ANY_OUTCOME)
    flip("chunk_header_length", record, chunks[2].offset + 1, 3, refused)
    flip("message_header_length", record, mid.offset + 1, 2, read_on)
    flip("message_op", record, mid.field("op")[0], 1, read_on)
    flip("message_time", record, mid.field("time")[0] + 1, 0, read_on)
    flip("message_conn", record, imu[len(imu) // 3].field("conn")[0], 4, read_on)
    flip("message_data_length", record, mid.end - mid.data_length - 2, 3, read_on)
    # Bit flips in the index (index-data records, read on opening; their entries, used while reading).
    index = "bit flip in the index"
    flip("index_data_count", index, indexes[1].field("count")[0], 2, refused)
    flip("index_data_version", index, indexes[0].field("ver")[0], 1, refused)
    flip("index_entry_time", index, indexes[1].data_offset + 12 * 5 + 1, 0, ANY_OUTCOME)
    flip("index_entry_offset", index, indexes[1].data_offset + 12 * 7 + 8, 3, ANY_OUTCOME)
    flip("chunk_info_pos", index, chunk_infos[1].field("chunk_pos")[0] + 1, 2, refused)
    flip("chunk_info_count", index, chunk_infos[1].field("count")[0], 3, ANY_OUTCOME)
    flip("chunk_info_start_time", index, chunk_infos[1].field("start_time")[0] + 5, 1, ANY_OUTCOME)
    # Bit flips in the connection records of the index (the ones the reader uses).
    conn = "bit flip in connection records"
    imu_conn = next(r for r in index_conns if r.value(data, "topic") == TOPIC_IMU.encode())
    # The connection's data is a second header: type, md5sum, message_definition, ...
    conn_data = replace(imu_conn, fields=_ros1_fields(data, imu_conn.data_offset, imu_conn.end))
    flip("connection_topic", conn, imu_conn.field("topic")[0] + 2, 0, ANY_OUTCOME)
    flip("connection_md5sum", conn, conn_data.field("md5sum")[0] + 4, 1, refused)
    flip("connection_type", conn, conn_data.field("type")[0] + 14, 2, refused)
    flip("connection_definition", conn, conn_data.field("message_definition")[0] + 40, 0, replayed)
    flip("connection_id", conn, imu_conn.field("conn")[0], 3, ANY_OUTCOME)
    # Bit flips in payloads: different data, counted or filtered, never fatal.
    pay = "bit flip in ROS 1 payload"
    flip("payload_accel_mantissa", pay, imu[len(imu) // 2].data_offset + _ROS1_IMU_ACCEL_X + 2, 3, replayed)
    flip(
        "payload_accel_exponent", pay, imu[len(imu) // 2 + 7].data_offset + _ROS1_IMU_ACCEL_X + 7, 6, replayed
    )
    flip("payload_stamp_seconds", pay, imu[len(imu) // 3].data_offset + _ROS1_IMU_STAMP + 2, 4, replayed)
    flip("payload_seq", pay, imu[len(imu) // 4].data_offset + _ROS1_IMU_SEQ, 5, replayed)
    flip(
        "payload_frame_id_length",
        pay,
        imu[len(imu) // 6].data_offset + _ROS1_IMU_FRAME_LENGTH,
        2,
        replayed,
        undecodable=1,
    )
    for i, off in enumerate(seeded_offsets(len(_ROS1_MAGIC), n, 8, rng)):
        bit = int(rng.integers(0, 8))
        flip(f"seeded_{i}", "bit flip anywhere (seeded)", off, bit, ANY_OUTCOME)

    # Valid files written through rosbags: cut payloads, unknown and non-standard types, compression.
    cut = (50, 51, 300, 420)
    path = _ros1_rebuild(b, "cut_payloads.bag", cut_imu=cut)
    b.add(
        path.name,
        "cut payload (message shorter than its type)",
        path,
        replayed,
        f"{len(cut)} /imu messages cut to 60 B",
        undecodable=len(cut),
    )
    path = _ros1_rebuild(b, "cut_payloads_to_nothing.bag", cut_imu=(10, 11, 12), keep_bytes=0)
    b.add(
        path.name,
        "cut payload (message shorter than its type)",
        path,
        replayed,
        "3 /imu messages of 0 B",
        undecodable=3,
    )
    unknown = "unknown message types / non-standard definitions"
    path = _ros1_rebuild(b, "imu_topic_unknown_type.bag", imu_type=UNKNOWN_MSGTYPE)
    b.add(path.name, unknown, path, refused, "/imu declared as a type no type store knows")
    path = _ros1_rebuild(b, "imu_topic_other_md5sum.bag", imu_md5sum="0123456789abcdef" * 2)
    b.add(path.name, unknown, path, refused, "/imu a sensor_msgs/Imu whose definition hash is not Noetic's")
    path = _ros1_rebuild(b, "extra_topic_unknown_type.bag", extra_unknown=40)
    b.add(path.name, unknown, path, replayed, "an extra topic of an unknown type beside /imu")
    compressed = "compressed chunks (bz2, lz4), clean and damaged"
    for codec in ("bz2", "lz4"):
        path = _ros1_rebuild(b, f"compressed_{codec}.bag", compression=codec)
        b.add(path.name, compressed, path, replayed, f"{codec} chunks, undamaged")
        packed = path.read_bytes()
        first = _ros1_record(packed, _ros1_record(packed, len(_ROS1_MAGIC), False).end, False)
        # bz2 checks a CRC of every block; lz4 frames are checked in their header only.
        where = first.data_length // 2 if codec == "bz2" else 4
        b.file(
            f"compressed_{codec}_bitflip.bag",
            compressed,
            flip_bit(packed, first.data_offset + where, 3),
            frozenset({Outcome.PARTIAL}),
            f"a bit flipped in the first {codec} chunk, {where} bytes into its data",
        )
