"""Deterministic corpora of damaged bags and attacked model files for the fault-tolerance suite.

Nothing here is random at run time: every generator takes a seed, and the same inputs give the same
files byte for byte. The corpora are built from clean files written by the package itself:

* :func:`write_clean_bag`: a short simulated walk (:func:`deep_speed_ins.sim.simulator.simulate`) written
  with :class:`deep_speed_ins.bags.writer.BagWriter` (``/imu`` and ``/ground_truth/odom``, mcap or sqlite3).
* :func:`bag_corpus`: damaged copies of a clean bag, each a :class:`BagCase` with a name, a fault class
  and the outcome classes ``deep-speed-ins replay`` may give it (:class:`Outcome`): truncation at many
  offsets (file header, mid-chunk / mid-page, index, summary, footer), bit flips in headers, record or
  page framing and CDR payloads, missing or garbled ``metadata.yaml``, a cut MCAP summary, unknown
  message and topic types, cut payloads (CDR shorter than its type), empty or mistyped sqlite3 columns,
  zero-length files, a directory where a file should be, wrong extensions and foreign formats
  (an unindexed ROS 1 bag among them).
* the same for a ROS 1 ``.bag`` file (:func:`write_clean_bag` with storage ``"rosbag1"``, written by
  :func:`write_ros1_recording`; :func:`ros1_records` maps its records): truncation at many offsets (the
  bag header, mid-chunk, index data, the index at the end), bit flips in the bag header, in chunk and
  message record headers, in index-data, connection and chunk-info records and in payloads, a missing
  or cut index, cut payloads, unknown types and a non-standard ``sensor_msgs/Imu`` definition, bz2 and
  lz4 chunks clean and damaged, zero-length files and directories named ``.bag``.
* :func:`model_corpus`: attacked copies of a model file (``models/speed_cnn_default.safetensors``),
  each a :class:`ModelCase` with the phrase its one-line refusal must contain: a pickle whose
  unpickling would create a file (a ``__reduce__`` to :meth:`pathlib.Path.touch` of a sentinel; never
  anything destructive), a ``torch.save`` file carrying the same payload, flipped bytes in the tensor
  data and in the header, wrong tensor shapes, extra / missing tensors and non-finite weights (all with a
  recomputed, valid hash, so that the check itself is what refuses them), a wrong rate and a wrong window
  (valid hash), an unsupported format version, truncated and empty files, and a directory.

ROS 1 bags are an input format of ``replay`` (:mod:`deep_speed_ins.bags.ros1` converts their messages to
ROS 2 CDR on reading), so they have a corpus of their own.
"""

from __future__ import annotations

import enum
import json
import pathlib
import pickle
import shutil
import sqlite3
import struct
from collections.abc import Callable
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
from deep_speed_ins.bags.reader import summarize_bag
from deep_speed_ins.bags.storage import STORAGE_ROS1, STORAGES
from deep_speed_ins.errors import ConfigError
from deep_speed_ins.geometry import quat_conj, quat_rotate
from deep_speed_ins.sim.recording_bag import write_recording
from deep_speed_ins.sim.simulator import SimRecording, simulate

__all__ = [
    "MCAP_MAGIC",
    "BagCase",
    "McapRecord",
    "ModelCase",
    "Outcome",
    "Ros1Record",
    "TouchOnUnpickle",
    "bag_corpus",
    "mcap_records",
    "model_corpus",
    "ros1_records",
    "write_clean_bag",
    "write_ros1_recording",
]

MCAP_MAGIC = b"\x89MCAP0\r\n"
_OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 0x03, 0x04, 0x05, 0x06
_OP_MESSAGE_INDEX, _OP_CHUNK_INDEX, _OP_STATISTICS, _OP_DATA_END = 0x07, 0x08, 0x0B, 0x0F
_FOOTER_BYTES = 37  # opcode 1, length 8, summary_start 8, summary_offset_start 8, crc 4, magic 8
_MESSAGE_PREFIX = 22  # channel_id u16, sequence u32, log_time u64, publish_time u64
# CDR offset of linear_acceleration.x in an Imu message with frame "imu_link": encapsulation 4, stamp 8,
# frame_id 4 + 9, padding to 8 (first double at 24 after the encapsulation), then 25 doubles before it.
_IMU_ACCEL_X = 4 + 24 + 8 * 25
_IMU_STAMP = 4  # CDR offset of header.stamp.sec
_MIN_IMU_MESSAGES = 500  # the cases pick /imu messages up to number 420


class Outcome(enum.Enum):
    """What ``deep-speed-ins replay`` does with a damaged bag.

    * ``REFUSED``: non-zero exit (2), exactly one line ``deep-speed-ins: error: ...`` on stderr, no
      traceback, no output bag.
    * ``PARTIAL``: non-zero exit (2), one line saying the bag is damaged and where reading stopped; the
      output is a finished bag with what could be read, and the printed summary says where it stopped.
    * ``REPLAYED``: exit 0, every output finite, an output bag that opens (the damage left a readable
      bag: a flipped bit in a float is different data; bad messages are counted, never fatal).
    """

    REFUSED = "refused"
    PARTIAL = "partial"
    REPLAYED = "replayed"


_ANY = frozenset(Outcome)


@dataclass(frozen=True)
class BagCase:
    """One damaged bag: ``path`` is what ``replay`` is given; ``expected`` the outcomes allowed."""

    name: str
    fault_class: str
    storage: str
    path: Path
    expected: frozenset[Outcome]
    detail: str
    undecodable: int | None = None
    """For cut payloads: exactly how many IMU messages can no longer be decoded."""

    def __post_init__(self) -> None:
        if not self.name or not self.fault_class:
            raise ConfigError("a bag case needs a name and a fault class")
        if not self.expected:
            raise ConfigError(f"bag case {self.name}: at least one expected outcome")


@dataclass(frozen=True)
class ModelCase:
    """One attacked model file: loading must fail with one line containing ``message``."""

    name: str
    fault_class: str
    path: Path
    message: str
    detail: str

    def __post_init__(self) -> None:
        if not self.name or not self.fault_class or not self.message:
            raise ConfigError("a model case needs a name, a fault class and an expected message")


# ------------------------------------------------------------------------------------------- clean bag


def write_clean_bag(
    path: str | Path, storage: str = "mcap", *, duration_s: float = 10.0, seed: int = 0
) -> Path:
    """A simulated walk (``walk_stops``: standing first, so the filter initialises) as a new bag:
    a rosbag2 folder (``storage`` mcap or sqlite3), or a ROS 1 ``.bag`` file (``"rosbag1"``, written
    by :func:`write_ros1_recording`; ``path`` should end in ``.bag``)."""
    if storage not in (*STORAGES, STORAGE_ROS1):
        raise ConfigError(f"storage must be one of {', '.join((*STORAGES, STORAGE_ROS1))}, got {storage!r}")
    recording = simulate("walk_stops", duration_s, seed=seed)
    if storage == STORAGE_ROS1:
        write_ros1_recording(path, recording)
    else:
        write_recording(path, recording, storage)
    return Path(path)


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


# ------------------------------------------------------------------------------------------ MCAP layout


@dataclass(frozen=True)
class McapRecord:
    """One MCAP record: file offset of its opcode, the opcode, the content length; ``in_chunk``."""

    offset: int
    opcode: int
    length: int
    in_chunk: bool

    @property
    def content(self) -> int:
        """File offset of the record's content."""
        return self.offset + 9

    @property
    def end(self) -> int:
        """File offset just past the record."""
        return self.offset + 9 + self.length


def mcap_records(data: bytes) -> list[McapRecord]:
    """Every record of an uncompressed MCAP file, chunk contents included, in file order."""
    if data[:8] != MCAP_MAGIC:
        raise ConfigError("not an MCAP file")
    out: list[McapRecord] = []
    off = 8
    stop = len(data) - 8
    while off + 9 <= stop:
        op = data[off]
        (length,) = struct.unpack_from("<Q", data, off + 1)
        out.append(McapRecord(off, op, length, False))
        if op == _OP_CHUNK:
            pos = off + 9 + 28
            (comp_len,) = struct.unpack_from("<I", data, pos)
            if data[pos + 4 : pos + 4 + comp_len]:
                raise ConfigError("compressed MCAP chunks are not supported here")
            pos += 4 + comp_len
            (records_len,) = struct.unpack_from("<Q", data, pos)
            pos += 8
            end = pos + records_len
            while pos + 9 <= end:
                (inner,) = struct.unpack_from("<Q", data, pos + 1)
                out.append(McapRecord(pos, data[pos], inner, True))
                pos += 9 + inner
        off += 9 + length
    return out


# ----------------------------------------------------------------------------------------- helpers


def _data_file(bag: Path) -> Path:
    files = sorted(f for f in bag.iterdir() if f.suffix in (".mcap", ".db3"))
    if len(files) != 1:
        raise ConfigError(f"{bag} must hold exactly one .mcap or .db3 file")
    return files[0]


class _Builder:
    """Writes the cases of one corpus into ``root``, one folder (or file) per case."""

    def __init__(self, clean: Path, storage: str, root: Path) -> None:
        self.clean = clean
        self.storage = storage
        self.root = root
        data_file = clean if clean.is_file() else _data_file(clean)
        self.data_name = data_file.name
        self.data = data_file.read_bytes()
        self.cases: list[BagCase] = []

    def _case_dir(self, name: str) -> Path:
        path = self.root / name
        if path.exists():
            raise ConfigError(f"duplicate case name {name}")
        return path

    def add(
        self,
        name: str,
        fault_class: str,
        path: Path,
        expected: frozenset[Outcome],
        detail: str,
        *,
        undecodable: int | None = None,
    ) -> None:
        self.cases.append(BagCase(name, fault_class, self.storage, path, expected, detail, undecodable))

    def copy(self, name: str) -> Path:
        """A copy of the clean bag folder."""
        path = self._case_dir(name)
        shutil.copytree(self.clean, path)
        return path

    def with_data(
        self, name: str, fault_class: str, data: bytes, expected: frozenset[Outcome], detail: str
    ) -> None:
        """The clean folder with its data file replaced by ``data``."""
        path = self.copy(name)
        (path / self.data_name).write_bytes(data)
        self.add(name, fault_class, path, expected, detail)

    def file(
        self, name: str, fault_class: str, data: bytes, expected: frozenset[Outcome], detail: str
    ) -> None:
        """A bare file ``name`` (the name carries the extension)."""
        path = self._case_dir(name)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data)
        self.add(name, fault_class, path, expected, detail)


def _flip(data: bytes, offset: int, bit: int = 0) -> bytes:
    out = bytearray(data)
    out[offset] ^= 1 << bit
    return bytes(out)


def _spread(lo: int, hi: int, count: int, rng: np.random.Generator) -> list[int]:
    """``count`` distinct seeded offsets in ``[lo, hi)``."""
    if hi - lo <= count:
        return list(range(lo, hi))
    return sorted(int(x) for x in rng.choice(np.arange(lo, hi), size=count, replace=False))


# -------------------------------------------------------------------------------------- common cases


def _common_cases(b: _Builder) -> None:
    """Faults that do not depend on the storage's internals."""
    ext = b.data_name.rsplit(".", 1)[1]
    # Truncation to nothing and zero-length files.
    b.with_data(
        "zero_length_in_folder", "zero-length file", b"", frozenset({Outcome.REFUSED}), "data file 0 B"
    )
    b.file(f"zero_length.{ext}", "zero-length file", b"", frozenset({Outcome.REFUSED}), "bare 0 B file")
    # Missing / garbled metadata.yaml.
    path = b.copy("metadata_removed")
    (path / "metadata.yaml").unlink()
    b.add(
        "metadata_removed",
        "missing metadata (metadata.yaml removed or garbled)",
        path,
        frozenset({Outcome.REPLAYED}),
        "metadata.yaml deleted: the data file alone is read (salvaged)",
    )
    garbles: dict[str, Callable[[str], str]] = {
        "metadata_unclosed_yaml": lambda text: text[: len(text) // 2] + "\n  [unclosed: {\n",
        "metadata_not_a_mapping": lambda _text: "- just\n- a list\n",
        "metadata_wrong_version": lambda text: text.replace("version: ", "version: 99", 1),
        "metadata_unknown_storage": lambda text: text.replace(
            f"storage_identifier: {b.storage}", "storage_identifier: floppy"
        ),
        "metadata_binary_noise": lambda _text: "\x00\x01\x02\xff\xfe" * 50,
    }
    for name, garble in garbles.items():
        path = b.copy(name)
        meta = path / "metadata.yaml"
        meta.write_text(garble(meta.read_text()), errors="surrogateescape")
        b.add(
            name,
            "missing metadata (metadata.yaml removed or garbled)",
            path,
            frozenset({Outcome.REPLAYED}),
            "metadata.yaml unusable: the data file alone is read (salvaged)",
        )
    path = b.copy("metadata_only")
    (path / b.data_name).unlink()
    b.add(
        "metadata_only",
        "missing data file",
        path,
        frozenset({Outcome.REFUSED}),
        "metadata.yaml names a data file that is gone",
    )
    # A directory where a file should be.
    path = b.copy("data_file_is_a_directory")
    (path / b.data_name).unlink()
    (path / b.data_name).mkdir()
    b.add(
        "data_file_is_a_directory",
        "a directory instead of a file",
        path,
        frozenset({Outcome.REFUSED}),
        f"{b.data_name} is a directory",
    )
    path = b._case_dir(f"directory_named_like_a_bag.{ext}")
    path.mkdir()
    b.add(
        path.name, "a directory instead of a file", path, frozenset({Outcome.REFUSED}), "empty folder x.mcap"
    )
    path = b._case_dir("empty_directory")
    path.mkdir()
    b.add(path.name, "a directory instead of a file", path, frozenset({Outcome.REFUSED}), "empty folder")
    # Wrong extensions and foreign formats.
    other = "db3" if ext == "mcap" else "mcap"
    b.file(
        f"wrong_extension.{other}",
        "wrong extension or foreign format",
        b.data,
        frozenset({Outcome.REFUSED}),
        f"a .{ext} file named .{other}",
    )
    b.file(
        "wrong_extension.bag2",
        "wrong extension or foreign format",
        b.data,
        frozenset({Outcome.REFUSED}),
        "unknown extension",
    )
    b.file(
        f"text_file.{ext}",
        "wrong extension or foreign format",
        b"hello, this is not a bag\n" * 40,
        frozenset({Outcome.REFUSED}),
        "plain text",
    )
    b.file(
        "ros1_unindexed.bag",
        "wrong extension or foreign format",
        _unindexed(_ros1_bag_bytes(b.root)),
        frozenset({Outcome.REFUSED}),
        "a ROS 1 bag without its index (a recorder that died: reindex it first)",
    )


def _unindexed(data: bytes) -> bytes:
    """A ROS 1 bag with ``index_pos`` 0 in its bag header, what ``rosbag record`` leaves when it dies."""
    header = ros1_records(data)[0]
    out = bytearray(data)
    off, size = header.field("index_pos")
    out[off : off + size] = bytes(size)
    return bytes(out)


def _ros1_bag_bytes(root: Path) -> bytes:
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


# ------------------------------------------------------------------------------------------ MCAP cases


def _mcap_cases(b: _Builder, rng: np.random.Generator) -> None:
    data = b.data
    n = len(data)
    recs = mcap_records(data)
    top = [r for r in recs if not r.in_chunk]
    chunks = [r for r in top if r.opcode == _OP_CHUNK]
    messages = [r for r in recs if r.opcode == _OP_MESSAGE]
    header = top[0]
    data_end = next(r for r in top if r.opcode == _OP_DATA_END)
    summary_start = data_end.end
    footer = n - _FOOTER_BYTES  # the footer record; the end magic follows it
    refused = frozenset({Outcome.REFUSED})

    # Truncation: an MCAP file cut anywhere has lost its footer and end magic, so it is refused.
    cuts = {
        "magic": 4,
        "after_magic": 8,
        "mid_header": header.content + 2,
        "after_header": header.end,
        "chunk_opcode": chunks[0].offset + 1,
        "mid_chunk_prefix": chunks[0].content + 10,
        "mid_first_message": messages[0].content + 5,
        "between_messages": messages[len(messages) // 3].offset,
        "mid_last_chunk": (chunks[-1].content + chunks[-1].end) // 2,
        "message_index": next(r for r in top if r.opcode == _OP_MESSAGE_INDEX).content + 3,
        "data_end": data_end.offset,
        "summary_start": summary_start,
        "mid_summary": (summary_start + footer) // 2,
        "chunk_index": next(r for r in top if r.opcode == _OP_CHUNK_INDEX).content + 4,
        "statistics": next(r for r in top if r.opcode == _OP_STATISTICS).content + 4,
        "footer": footer + 5,
        "end_magic": n - 4,
        "last_byte": n - 1,
    }
    for i, off in enumerate(_spread(header.end, summary_start, 6, rng)):
        cuts[f"seeded_{i}"] = off
    for name, off in cuts.items():
        b.with_data(f"truncated_{name}", "truncation", data[:off], refused, f"cut at byte {off} of {n}")

    # The summary cut off cleanly (footer rewritten without it): the reader scans the data section.
    footer_rec = bytearray(data[footer:])
    struct.pack_into("<QQ", footer_rec, 9, 0, 0)
    b.with_data(
        "summary_cut",
        "missing metadata (MCAP summary cut)",
        data[:summary_start] + bytes(footer_rec),
        frozenset({Outcome.REPLAYED}),
        "summary section removed, footer says none",
    )

    # Bit flips in headers and framing: refused or read up to the damage, never a traceback.
    flips = {
        "start_magic": (0, 0, refused),
        "header_opcode": (8, 1, refused),
        "header_profile": (header.content + 4, 1, refused),
        "end_magic": (n - 3, 2, refused),
        "footer_opcode": (footer, 3, refused),
        "footer_summary_offset": (footer + 9 + 6, 7, refused),
        # The reader finds chunks through the summary's chunk index, so damaged chunk framing may go
        # unnoticed when the records inside are intact; any outcome is allowed, never a traceback.
        "chunk_opcode": (chunks[0].offset, 4, _ANY),
        "chunk_length": (chunks[0].offset + 1 + 5, 6, _ANY),
        "chunk_records_length": (chunks[0].content + 28 + 4 + 5, 5, _ANY),
        "message_opcode": (messages[len(messages) // 2].offset, 2, _ANY),
        "message_length": (messages[len(messages) // 2].offset + 1 + 6, 3, _ANY),
        "message_channel_id": (messages[len(messages) // 4].content, 4, _ANY),
        "chunk_index_offset": (next(r for r in top if r.opcode == _OP_CHUNK_INDEX).content + 16 + 5, 1, _ANY),
        "schema_record": (next(r for r in top if r.opcode == _OP_SCHEMA).content + 3, 0, _ANY),
    }
    for name, (off, bit, expected) in flips.items():
        b.with_data(
            f"bitflip_{name}",
            "bit flip in headers or record framing",
            _flip(data, off, bit),
            expected,
            f"byte {off} bit {bit}",
        )
    imu_msgs = _imu_messages(data, recs)
    # Bit flips in CDR payloads: different data, counted or filtered, never fatal.
    payload = {
        "accel_mantissa": (imu_msgs[len(imu_msgs) // 2] + _IMU_ACCEL_X + 2, 3),
        "accel_exponent": (imu_msgs[len(imu_msgs) // 2 + 7] + _IMU_ACCEL_X + 7, 6),
        "stamp_seconds": (imu_msgs[len(imu_msgs) // 3] + _IMU_STAMP + 2, 4),
        "cdr_encapsulation": (imu_msgs[len(imu_msgs) // 5] + 1, 0),
        "frame_id_length": (imu_msgs[len(imu_msgs) // 6] + 12, 2),
    }
    for name, (off, bit) in payload.items():
        b.with_data(
            f"bitflip_payload_{name}",
            "bit flip in CDR payload",
            _flip(data, off, bit),
            frozenset({Outcome.REPLAYED}),
            f"byte {off} bit {bit}",
        )
    for i, off in enumerate(_spread(8, n, 8, rng)):
        bit = int(rng.integers(0, 8))
        b.with_data(
            f"bitflip_seeded_{i}",
            "bit flip anywhere (seeded)",
            _flip(data, off, bit),
            _ANY,
            f"byte {off} bit {bit}",
        )


def _imu_messages(data: bytes, recs: list[McapRecord]) -> list[int]:
    """File offsets of the CDR data of every /imu message."""
    channels: dict[int, str] = {}
    for r in recs:
        if r.opcode == _OP_CHANNEL:
            (cid,) = struct.unpack_from("<H", data, r.content)
            (tlen,) = struct.unpack_from("<I", data, r.content + 4)  # after channel id and schema id
            channels[cid] = data[r.content + 8 : r.content + 8 + tlen].decode()
    out = []
    for r in recs:
        if r.opcode == _OP_MESSAGE:
            (cid,) = struct.unpack_from("<H", data, r.content)
            if channels.get(cid) == TOPIC_IMU:
                out.append(r.content + _MESSAGE_PREFIX)
    return out


_UNKNOWN_TYPE = "vendor_msgs/msg/RawImu"
_UNKNOWN_MSGDEF = "float64[6] values\n"
_UNKNOWN_HASH = "RIHS01_" + "0" * 64


def _rebuild(
    b: _Builder,
    name: str,
    *,
    imu_type: str | None = None,
    cut_imu: tuple[int, ...] = (),
    keep_bytes: int = 60,
    extra_unknown: int = 0,
) -> Path:
    """A new bag written with rosbags from the clean one's messages: ``/imu`` declared as ``imu_type``,
    the ``/imu`` messages at positions ``cut_imu`` cut to ``keep_bytes``, and ``extra_unknown`` messages
    on an extra topic of a type no type store knows. Every length and index of the file stays valid."""
    from rosbags.rosbag2 import Reader, StoragePlugin, Writer

    from deep_speed_ins.bags.messages import typestore

    path = b._case_dir(name)
    with Reader(b.clean) as reader:
        conns = list(reader.connections)
        messages = [(c.topic, int(t), bytes(raw)) for c, t, raw in reader.messages()]
    plugin = StoragePlugin.MCAP if b.storage == "mcap" else StoragePlugin.SQLITE3
    with Writer(path, version=Writer.VERSION_LATEST, storage_plugin=plugin) as writer:
        out = {}
        for c in conns:
            if c.topic == TOPIC_IMU and imu_type is not None:
                out[c.topic] = writer.add_connection(
                    c.topic, imu_type, msgdef=_UNKNOWN_MSGDEF, rihs01=_UNKNOWN_HASH
                )
            else:
                out[c.topic] = writer.add_connection(c.topic, c.msgtype, typestore=typestore())
        extra = None
        if extra_unknown:
            extra = writer.add_connection(
                "/vendor/raw", _UNKNOWN_TYPE, msgdef=_UNKNOWN_MSGDEF, rihs01=_UNKNOWN_HASH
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
                    writer.write(extra, t_ns, b"\x00\x01\x00\x00" + bytes(48))
            writer.write(out[topic], t_ns, data)
    return path


def _rebuilt_cases(b: _Builder) -> None:
    """Cases written through rosbags (valid files): cut payloads and unknown types."""
    cut = (50, 51, 300, 420)
    path = _rebuild(b, "cut_payloads", cut_imu=cut)
    b.add(
        path.name,
        "cut payload (CDR shorter than its type)",
        path,
        frozenset({Outcome.REPLAYED}),
        f"{len(cut)} /imu messages cut to 60 B",
        undecodable=len(cut),
    )
    path = _rebuild(b, "cut_payloads_to_header", cut_imu=(10, 11, 12), keep_bytes=4)
    b.add(
        path.name,
        "cut payload (CDR shorter than its type)",
        path,
        frozenset({Outcome.REPLAYED}),
        "3 /imu messages cut to their 4-byte CDR header",
        undecodable=3,
    )
    path = _rebuild(b, "imu_topic_unknown_type", imu_type=_UNKNOWN_TYPE)
    b.add(
        path.name,
        "unknown message types / unknown topic types",
        path,
        frozenset({Outcome.REFUSED}),
        "/imu declared as a type no type store knows: no IMU topic left",
    )
    path = _rebuild(b, "extra_topic_unknown_type", extra_unknown=40)
    b.add(
        path.name,
        "unknown message types / unknown topic types",
        path,
        frozenset({Outcome.REPLAYED}),
        "an extra topic of an unknown type beside /imu",
    )


# ---------------------------------------------------------------------------------------- sqlite cases


def _sqlite_cases(b: _Builder, rng: np.random.Generator) -> None:
    data = b.data
    n = len(data)
    (page_size,) = struct.unpack_from(">H", data, 16)
    pages = n // page_size
    refused = frozenset({Outcome.REFUSED})
    partial = frozenset({Outcome.PARTIAL})
    # Truncation: header cut -> refused; the message table cut -> read up to the cut.
    cuts = {"magic": 6, "header": 60, "first_page": page_size - 100, "schema_pages": 3 * page_size + 10}
    for k, frac in enumerate((0.2, 0.35, 0.5, 0.65, 0.8, 0.9, 0.97)):
        cuts[f"at_{round(frac * 100)}pct"] = int(n * frac) // page_size * page_size + (k * 517) % page_size
    for i, off in enumerate(_spread(8 * page_size, n - page_size, 6, rng)):
        cuts[f"seeded_{i}"] = off
    early = 4 * page_size  # pages 1-4: schema and the topics table
    for name, off in cuts.items():
        expected = refused if off < early else frozenset({Outcome.PARTIAL})
        b.with_data(f"truncated_{name}", "truncation", data[:off], expected, f"cut at byte {off} of {n}")
    # Pages overwritten (a bad sector, a torn write).
    for k, frac in enumerate((0.3, 0.6, 0.85)):
        page = int(pages * frac)
        damaged = bytearray(data)
        damaged[page * page_size : (page + 2) * page_size] = bytes([0xFF if k % 2 == 0 else 0x00]) * (
            2 * page_size
        )
        b.with_data(
            f"pages_overwritten_{k}", "pages overwritten", bytes(damaged), partial, f"pages {page}-{page + 1}"
        )
    # Bit flips in the file header and page framing.
    leaf_pages = [p for p in range(6, pages) if data[p * page_size] == 0x0D]
    flips = {
        "magic": (0, 1, refused),
        "page_size": (16, 2, refused),
        "page_type_of_a_leaf": (
            leaf_pages[len(leaf_pages) // 2] * page_size,
            1,
            _ANY,
        ),
        "cell_count_of_a_leaf": (leaf_pages[len(leaf_pages) // 3] * page_size + 3, 6, _ANY),
        "cell_pointer_of_a_leaf": (leaf_pages[len(leaf_pages) // 4] * page_size + 8 + 1, 3, _ANY),
        "schema_page": (100 + 8, 2, _ANY),
    }
    for name, (off, bit, expected) in flips.items():
        b.with_data(
            f"bitflip_{name}",
            "bit flip in headers or page framing",
            _flip(data, off, bit),
            expected,
            f"byte {off} bit {bit}",
        )
    for i, off in enumerate(_spread(100, n, 8, rng)):
        bit = int(rng.integers(0, 8))
        b.with_data(
            f"bitflip_seeded_{i}",
            "bit flip anywhere (seeded)",
            _flip(data, off, bit),
            _ANY,
            f"byte {off} bit {bit}",
        )
    # Edits through SQL: payload bit flips, NULL and mistyped columns, stray topic ids, dropped tables.
    imu_id = _sql_one(b.clean, f"SELECT id FROM topics WHERE name = '{TOPIC_IMU}'")
    imu_rows = _sql_ids(b.clean, f"SELECT id FROM messages WHERE topic_id = {imu_id} ORDER BY id")

    def sql(
        name: str,
        fault_class: str,
        edit: Callable[[sqlite3.Connection], None],
        expected: frozenset[Outcome],
        detail: str,
        *,
        undecodable: int | None = None,
    ) -> None:
        path = b.copy(name)
        db = sqlite3.connect(path / b.data_name)
        try:
            edit(db)
            db.commit()
        finally:
            db.close()
        b.add(name, fault_class, path, expected, detail, undecodable=undecodable)

    def flip_blob(row: int, offset: int, bit: int) -> Callable[[sqlite3.Connection], None]:
        def edit(db: sqlite3.Connection) -> None:
            (raw,) = db.execute("SELECT data FROM messages WHERE id = ?", (row,)).fetchone()
            db.execute("UPDATE messages SET data = ? WHERE id = ?", (_flip(bytes(raw), offset, bit), row))

        return edit

    def update(statement: str, rows: list[int]) -> Callable[[sqlite3.Connection], None]:
        def edit(db: sqlite3.Connection) -> None:
            for row in rows:
                db.execute(statement, (row,))

        return edit

    def run(*statements: str) -> Callable[[sqlite3.Connection], None]:
        def edit(db: sqlite3.Connection) -> None:
            for statement in statements:
                db.execute(statement)

        return edit

    replayed = frozenset({Outcome.REPLAYED})
    payload_flips = (
        ("accel_mantissa", _IMU_ACCEL_X + 2, 3),
        ("accel_exponent", _IMU_ACCEL_X + 7, 6),
        ("stamp_seconds", _IMU_STAMP + 2, 4),
        ("cdr_encapsulation", 1, 0),
        ("frame_id_length", 12, 2),
    )
    for k, (name, offset, bit) in enumerate(payload_flips):
        row = imu_rows[100 + 37 * k]
        sql(
            f"bitflip_payload_{name}",
            "bit flip in CDR payload",
            flip_blob(row, offset, bit),
            replayed,
            f"/imu row {row}: byte {offset} bit {bit}",
        )
    rows = [imu_rows[k] for k in (50, 51, 300, 420)]
    sql(
        "empty_payloads",
        "empty or mistyped sqlite3 columns",
        update("UPDATE messages SET data = x'' WHERE id = ?", rows),
        replayed,
        f"{len(rows)} /imu messages with a 0-byte blob",
        undecodable=len(rows),
    )
    sql(
        "text_payloads",
        "empty or mistyped sqlite3 columns",
        update("UPDATE messages SET data = 'not a blob' WHERE id = ?", rows),
        replayed,
        f"{len(rows)} /imu messages with TEXT data",
        undecodable=len(rows),
    )
    sql(
        "negative_timestamp",
        "empty or mistyped sqlite3 columns",
        update("UPDATE messages SET timestamp = -5 WHERE id = ?", [imu_rows[200]]),
        _ANY,
        "one /imu message with a negative log time",
    )
    sql(
        "text_timestamp",
        "empty or mistyped sqlite3 columns",
        update("UPDATE messages SET timestamp = 'soon' WHERE id = ?", [imu_rows[210]]),
        _ANY,
        "one /imu message with a TEXT log time",
    )
    sql(
        "unknown_topic_id",
        "unknown message types / unknown topic types",
        update("UPDATE messages SET topic_id = 99 WHERE id = ?", [imu_rows[220]]),
        _ANY,
        "a message on a topic id that does not exist",
    )
    sql("topics_table_dropped", "missing tables", run("DROP TABLE topics"), refused, "no topics table")
    sql("messages_table_dropped", "missing tables", run("DROP TABLE messages"), refused, "no messages table")


def _sql_ids(bag: Path, query: str) -> list[int]:
    db = sqlite3.connect(f"file:{_data_file(bag)}?mode=ro", uri=True)
    try:
        return [int(r[0]) for r in db.execute(query)]
    finally:
        db.close()


def _sql_one(bag: Path, query: str) -> int:
    db = sqlite3.connect(f"file:{_data_file(bag)}?mode=ro", uri=True)
    try:
        row = db.execute(query).fetchone()
    finally:
        db.close()
    return int(row[0])


# ------------------------------------------------------------------------------------------ ROS 1 cases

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


def _ros1_rebuild(
    b: _Builder,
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
    path = b._case_dir(name)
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
                    c.topic, imu_type, msgdef=_UNKNOWN_MSGDEF, md5sum="0" * 32
                )
            elif c.topic == TOPIC_IMU and imu_md5sum is not None:
                msgdef = store.generate_msgdef(c.msgtype, ros_version=1)[0]
                out[c.topic] = writer.add_connection(c.topic, c.msgtype, msgdef=msgdef, md5sum=imu_md5sum)
            else:
                out[c.topic] = writer.add_connection(c.topic, c.msgtype, typestore=store)
        extra = None
        if extra_unknown:
            extra = writer.add_connection(
                "/vendor/raw", _UNKNOWN_TYPE, msgdef=_UNKNOWN_MSGDEF, md5sum="0" * 32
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


def _ros1_cases(b: _Builder, rng: np.random.Generator) -> None:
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
    path = b._case_dir("directory_named_like_a_bag.bag")
    path.mkdir()
    b.add(path.name, "a directory instead of a file", path, refused, "empty folder x.bag")
    path = b._case_dir("bag_inside_a_directory.bag")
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
    b.file("index_pos_zero.bag", "missing or cut index", _unindexed(data), refused, "index_pos 0")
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
    for i, off in enumerate(_spread(header.end, n, 6, rng)):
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
        path = b._case_dir(f"bitflip_{name}.bag")
        path.write_bytes(_flip(data, off, bit))
        b.add(path.name, fault_class, path, expected, f"byte {off} bit {bit}", undecodable=undecodable)

    # Bit flips in the bag header.
    head = "bit flip in the bag header"
    flip("magic", head, 3, 1, refused)
    flip("header_op", head, header.field("op")[0], 0, refused)
    flip("header_index_pos_high", head, header.field("index_pos")[0] + 3, 4, refused)
    flip("header_conn_count", head, header.field("conn_count")[0], 3, refused)
    flip("header_chunk_count", head, header.field("chunk_count")[0], 0, _ANY)
    flip("header_field_name", head, header.field("index_pos")[0] - 3, 2, refused)
    flip("header_padding", head, header.data_offset + 100, 0, replayed)
    # Bit flips in record headers: chunk headers are read on opening, message records while reading.
    record = "bit flip in record headers"
    mid = imu[len(imu) // 2]
    flip("chunk_compression", record, chunks[1].field("compression")[0], 1, refused)
    flip("chunk_size", record, chunks[1].field("size")[0] + 2, 5, _ANY)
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
    flip("index_entry_time", index, indexes[1].data_offset + 12 * 5 + 1, 0, _ANY)
    flip("index_entry_offset", index, indexes[1].data_offset + 12 * 7 + 8, 3, _ANY)
    flip("chunk_info_pos", index, chunk_infos[1].field("chunk_pos")[0] + 1, 2, refused)
    flip("chunk_info_count", index, chunk_infos[1].field("count")[0], 3, _ANY)
    flip("chunk_info_start_time", index, chunk_infos[1].field("start_time")[0] + 5, 1, _ANY)
    # Bit flips in the connection records of the index (the ones the reader uses).
    conn = "bit flip in connection records"
    imu_conn = next(r for r in index_conns if r.value(data, "topic") == TOPIC_IMU.encode())
    # The connection's data is a second header: type, md5sum, message_definition, ...
    conn_data = replace(imu_conn, fields=_ros1_fields(data, imu_conn.data_offset, imu_conn.end))
    flip("connection_topic", conn, imu_conn.field("topic")[0] + 2, 0, _ANY)
    flip("connection_md5sum", conn, conn_data.field("md5sum")[0] + 4, 1, refused)
    flip("connection_type", conn, conn_data.field("type")[0] + 14, 2, refused)
    flip("connection_definition", conn, conn_data.field("message_definition")[0] + 40, 0, replayed)
    flip("connection_id", conn, imu_conn.field("conn")[0], 3, _ANY)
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
    for i, off in enumerate(_spread(len(_ROS1_MAGIC), n, 8, rng)):
        bit = int(rng.integers(0, 8))
        flip(f"seeded_{i}", "bit flip anywhere (seeded)", off, bit, _ANY)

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
    path = _ros1_rebuild(b, "imu_topic_unknown_type.bag", imu_type=_UNKNOWN_TYPE)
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
            _flip(packed, first.data_offset + where, 3),
            frozenset({Outcome.PARTIAL}),
            f"a bit flipped in the first {codec} chunk, {where} bytes into its data",
        )


# ----------------------------------------------------------------------------------------- the corpus


def bag_corpus(clean: str | Path, root: str | Path, *, seed: int = 0) -> list[BagCase]:
    """Damaged copies of the clean bag folder ``clean`` (mcap or sqlite3, at least 500 ``/imu`` messages,
    e.g. from :func:`write_clean_bag`) written under ``root``; ``seed`` picks the seeded offsets."""
    clean_path, root_path = Path(clean), Path(root)
    if clean_path.is_file():
        storage = STORAGE_ROS1
    else:
        storage = "mcap" if _data_file(clean_path).suffix == ".mcap" else "sqlite3"
    root_path.mkdir(parents=True, exist_ok=True)
    imu_messages = summarize_bag(clean_path).count(TOPIC_IMU)
    if imu_messages < _MIN_IMU_MESSAGES:
        raise ConfigError(
            f"the clean bag needs at least {_MIN_IMU_MESSAGES} {TOPIC_IMU} messages, "
            f"{clean_path} has {imu_messages}"
        )
    builder = _Builder(clean_path, storage, root_path)
    rng = np.random.default_rng(seed)
    if storage == STORAGE_ROS1:
        _ros1_cases(builder, rng)
        return builder.cases
    _common_cases(builder)
    _rebuilt_cases(builder)
    if storage == "mcap":
        _mcap_cases(builder, rng)
    else:
        _sqlite_cases(builder, rng)
    return builder.cases


# ------------------------------------------------------------------------------------------ model files


class TouchOnUnpickle:
    """Pickles to "call ``pathlib.Path.touch(sentinel)``": unpickling it creates an empty file.

    Harmless on purpose (an empty file in a folder the test owns): it shows whether a loader unpickles.
    """

    def __init__(self, sentinel: Path) -> None:
        self.sentinel = Path(sentinel)

    def __reduce__(self) -> tuple[Callable[..., Any], tuple[pathlib.Path]]:
        return (pathlib.Path.touch, (self.sentinel,))


def _split_model(blob: bytes) -> tuple[dict[str, Any], bytes]:
    (n,) = struct.unpack_from("<Q", blob, 0)
    return json.loads(blob[8 : 8 + n]), blob[8 + n :]


def _join_model(header: dict[str, Any], body: bytes) -> bytes:
    raw = json.dumps(header).encode()
    raw += b" " * (-len(raw) % 8)
    return struct.pack("<Q", len(raw)) + raw + body


def _rewritten(blob: bytes, change: Callable[[dict[str, Any]], None]) -> bytes:
    """The model file with its ``deep_speed_ins`` metadata changed (tensors and hash untouched)."""
    header, body = _split_model(blob)
    inner = json.loads(header["__metadata__"]["deep_speed_ins"])
    change(inner)
    header["__metadata__"]["deep_speed_ins"] = json.dumps(inner, sort_keys=True)
    return _join_model(header, body)


def _retensored(blob: bytes, change: Callable[[dict[str, Any]], None]) -> bytes:
    """The model file with its tensors changed and the hash recomputed, so the hash stays valid."""
    import torch
    from safetensors.torch import load as st_load
    from safetensors.torch import save as st_save

    from deep_speed_ins.speed.model_file import METADATA_KEY, weights_sha256

    header, _ = _split_model(blob)
    tensors: dict[str, torch.Tensor] = dict(st_load(blob))
    change(tensors)
    inner = json.loads(header["__metadata__"][METADATA_KEY])
    inner["weights_sha256"] = weights_sha256(tensors)
    return bytes(st_save(tensors, metadata={METADATA_KEY: json.dumps(inner, sort_keys=True)}))


def model_corpus(model: str | Path, root: str | Path, sentinel: str | Path) -> list[ModelCase]:
    """Attacked copies of the model file ``model`` under ``root``; ``sentinel`` is the file the pickle
    payloads would create (it must not exist afterwards)."""
    import torch

    src, out, mark = Path(model), Path(root), Path(sentinel)
    out.mkdir(parents=True, exist_ok=True)
    blob = src.read_bytes()
    header, body = _split_model(blob)
    header_len = len(blob) - len(body) - 8
    cases: list[ModelCase] = []

    def add(name: str, fault_class: str, data: bytes | None, message: str, detail: str) -> None:
        path = out / name
        if data is None:
            path.mkdir()
        else:
            path.write_bytes(data)
        cases.append(ModelCase(name, fault_class, path, message, detail))

    payload = {"state_dict": TouchOnUnpickle(mark)}
    add(
        "pickle.pt",
        "pickle that would create a file",
        pickle.dumps(payload),
        "not a safetensors",
        "__reduce__ -> Path.touch",
    )
    add(
        "pickle_named.safetensors",
        "pickle that would create a file",
        pickle.dumps(payload, protocol=2),
        "not a safetensors",
        "same payload, protocol 2, a .safetensors name",
    )
    saved = out / "torch_save.pt"
    torch.save(payload, saved)
    cases.append(
        ModelCase(saved.name, "torch.save file (pickle inside)", saved, "not a safetensors", "torch.save zip")
    )
    first = min((v["data_offsets"][0], k) for k, v in header.items() if k != "__metadata__")[1]
    start = 8 + header_len + int(header[first]["data_offsets"][0])
    add(
        "flipped_tensor_byte.safetensors",
        "flipped byte in tensor data",
        _flip(blob, start + 3, 2),
        "hash mismatch",
        "first tensor, byte 3",
    )
    add(
        "flipped_last_byte.safetensors",
        "flipped byte in tensor data",
        _flip(blob, len(blob) - 1, 7),
        "hash mismatch",
        "last byte",
    )
    digest_at = blob.index(b"weights_sha256") + len("weights_sha256") + 6
    add(
        "flipped_hash_char.safetensors",
        "flipped byte in the header",
        _flip(blob, digest_at, 0),
        "hash mismatch",
        "a hex digit of the recorded hash",
    )
    add(
        "flipped_header_length.safetensors",
        "flipped byte in the header",
        _flip(blob, 5, 1),
        "bad header length",
        "header length field",
    )
    add(
        "flipped_header_brace.safetensors",
        "flipped byte in the header",
        _flip(blob, 8, 2),
        "header is not JSON",
        "the opening brace",
    )
    offsets_at = blob.index(b'"data_offsets"') + len('"data_offsets":[')
    add(
        "flipped_data_offset.safetensors",
        "flipped byte in the header",
        _flip(blob, offsets_at, 3),
        "safetensors",
        "a digit of a tensor's data offsets",
    )

    def widen(tensors: dict[str, torch.Tensor]) -> None:
        name = sorted(tensors)[-1]
        t = tensors[name]
        tensors[name] = torch.cat([t.reshape(-1), t.reshape(-1)[:1]]).contiguous()

    def transpose(tensors: dict[str, torch.Tensor]) -> None:
        name = next(
            k for k in sorted(tensors) if tensors[k].ndim >= 2 and tensors[k].shape[0] != tensors[k].shape[1]
        )
        tensors[name] = tensors[name].transpose(0, 1).contiguous()

    def extra(tensors: dict[str, torch.Tensor]) -> None:
        tensors["backdoor.weight"] = torch.zeros(4, dtype=torch.float16)

    def missing(tensors: dict[str, torch.Tensor]) -> None:
        del tensors[sorted(tensors)[0]]

    def non_finite(tensors: dict[str, torch.Tensor]) -> None:
        name = next(k for k in sorted(tensors) if tensors[k].is_floating_point())
        t = tensors[name].clone()
        t.reshape(-1)[0] = float("nan")
        tensors[name] = t

    add(
        "wrong_shape_flat.safetensors",
        "wrong tensor shapes (valid hash)",
        _retensored(blob, widen),
        "shape mismatch",
        "a tensor one element longer",
    )
    add(
        "wrong_shape_transposed.safetensors",
        "wrong tensor shapes (valid hash)",
        _retensored(blob, transpose),
        "shape mismatch",
        "a tensor transposed",
    )
    add(
        "extra_tensor.safetensors",
        "extra or missing tensors (valid hash)",
        _retensored(blob, extra),
        "unexpected ['backdoor.weight']",
        "one more tensor",
    )
    add(
        "missing_tensor.safetensors",
        "extra or missing tensors (valid hash)",
        _retensored(blob, missing),
        "do not fit the architecture",
        "one tensor fewer",
    )
    add(
        "nan_weight.safetensors",
        "non-finite weights (valid hash)",
        _retensored(blob, non_finite),
        "not finite",
        "a NaN weight",
    )

    def rate(meta: dict[str, Any]) -> None:
        meta["rate_hz"] = 200.0
        meta["window_samples"] = round(meta["window_s"] * 200.0)

    def window(meta: dict[str, Any]) -> None:
        meta["window_s"] = 1.0
        meta["window_samples"] = round(meta["rate_hz"] * 1.0)

    def version(meta: dict[str, Any]) -> None:
        meta["format_version"] = 2

    def samples(meta: dict[str, Any]) -> None:
        meta["window_samples"] = int(meta["window_samples"]) + 1

    add(
        "wrong_rate.safetensors",
        "wrong rate or window in the metadata (valid hash)",
        _rewritten(blob, rate),
        "rate_hz is 200 Hz, but 100 Hz is expected",
        "rate_hz 200",
    )
    add(
        "wrong_window.safetensors",
        "wrong rate or window in the metadata (valid hash)",
        _rewritten(blob, window),
        "window_s is 1 s, but 2 s is expected",
        "window_s 1",
    )
    add(
        "inconsistent_window_samples.safetensors",
        "wrong rate or window in the metadata (valid hash)",
        _rewritten(blob, samples),
        "window_samples",
        "window_samples != window_s * rate_hz",
    )
    add(
        "format_version_2.safetensors",
        "unsupported format version",
        _rewritten(blob, version),
        "format 2 is not supported",
        "format_version 2",
    )
    for name, cut, message in (
        ("truncated_length.safetensors", 5, "only 5 bytes"),
        ("truncated_header.safetensors", 8 + header_len // 2, "bad header length"),
        ("truncated_data.safetensors", 8 + header_len + len(body) // 2, "unreadable safetensors data"),
        ("truncated_last_byte.safetensors", len(blob) - 1, "unreadable safetensors data"),
    ):
        add(name, "truncated file", blob[:cut], message, f"cut at byte {cut} of {len(blob)}")
    add("empty.safetensors", "empty file", b"", "only 0 bytes", "0 B")
    add("directory.safetensors", "a directory instead of a file", None, "cannot read model file", "a folder")
    return cases
