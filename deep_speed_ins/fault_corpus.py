"""Deterministic corpora of damaged bags and attacked model files for the fault-tolerance suite.

Nothing here is random at run time: every generator takes a seed, and the same inputs give the same
files byte for byte. The corpora are built from clean files written by the package itself:

* :func:`write_clean_bag`: a short simulated walk (:func:`deep_speed_ins.simulator.simulate`) written
  with :class:`deep_speed_ins.bag_io.BagWriter` (``/imu`` and ``/ground_truth/odom``, mcap or sqlite3).
* :func:`bag_corpus`: damaged copies of a clean bag, each a :class:`BagCase` with a name, a fault class
  and the outcome classes ``deep-speed-ins replay`` may give it (:class:`Outcome`): truncation at many
  offsets (file header, mid-chunk / mid-page, index, summary, footer), bit flips in headers, record or
  page framing and CDR payloads, missing or garbled ``metadata.yaml``, a cut MCAP summary, unknown
  message and topic types, cut payloads (CDR shorter than its type), empty or mistyped sqlite3 columns,
  zero-length files, a directory where a file should be, wrong extensions and foreign formats
  (a ROS 1 bag, which ``replay`` does not read).
* :func:`model_corpus`: attacked copies of a model file (``models/speed_cnn_default.safetensors``),
  each a :class:`ModelCase` with the phrase its one-line refusal must contain: a pickle whose
  unpickling would create a file (a ``__reduce__`` to :meth:`pathlib.Path.touch` of a sentinel; never
  anything destructive), a ``torch.save`` file carrying the same payload, flipped bytes in the tensor
  data and in the header, wrong tensor shapes, extra / missing tensors and non-finite weights (all with a
  recomputed, valid hash, so that the check itself is what refuses them), a wrong rate and a wrong window
  (valid hash), an unsupported format version, truncated and empty files, and a directory.

ROS 1 ``.bag`` files are not an input format of ``replay`` (:mod:`deep_speed_ins.bag_io` reads rosbag2
only), so the corpus has one as a foreign format that must be refused, not as a storage to damage.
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
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from deep_speed_ins.bag_io import STORAGES, TOPIC_IMU, summarize_bag, write_recording
from deep_speed_ins.errors import ConfigError
from deep_speed_ins.simulator import simulate

__all__ = [
    "MCAP_MAGIC",
    "BagCase",
    "McapRecord",
    "ModelCase",
    "Outcome",
    "TouchOnUnpickle",
    "bag_corpus",
    "mcap_records",
    "model_corpus",
    "write_clean_bag",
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
    """A simulated walk (``walk_stops``: standing first, so the filter initialises) as a new bag."""
    if storage not in STORAGES:
        raise ConfigError(f"storage must be one of {', '.join(STORAGES)}, got {storage!r}")
    recording = simulate("walk_stops", duration_s, seed=seed)
    write_recording(path, recording, storage)
    return Path(path)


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
        self.data_name = _data_file(clean).name
        self.data = _data_file(clean).read_bytes()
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
        "ros1.bag",
        "wrong extension or foreign format",
        _ros1_bag_bytes(b.root),
        frozenset({Outcome.REFUSED}),
        "a ROS 1 bag (not read by replay)",
    )


def _ros1_bag_bytes(root: Path) -> bytes:
    """A small valid ROS 1 bag (sensor_msgs/Imu), as bytes."""
    from rosbags.rosbag1 import Writer  # noqa: PLC0415  (only for this case)
    from rosbags.typesys import Stores, get_typestore  # noqa: PLC0415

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
    from rosbags.rosbag2 import Reader, StoragePlugin, Writer  # noqa: PLC0415

    from deep_speed_ins.bag_io import typestore  # noqa: PLC0415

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


# ----------------------------------------------------------------------------------------- the corpus


def bag_corpus(clean: str | Path, root: str | Path, *, seed: int = 0) -> list[BagCase]:
    """Damaged copies of the clean bag folder ``clean`` (mcap or sqlite3, at least 500 ``/imu`` messages,
    e.g. from :func:`write_clean_bag`) written under ``root``; ``seed`` picks the seeded offsets."""
    clean_path, root_path = Path(clean), Path(root)
    data_file = _data_file(clean_path)
    storage = "mcap" if data_file.suffix == ".mcap" else "sqlite3"
    root_path.mkdir(parents=True, exist_ok=True)
    imu_messages = summarize_bag(clean_path).count(TOPIC_IMU)
    if imu_messages < _MIN_IMU_MESSAGES:
        raise ConfigError(
            f"the clean bag needs at least {_MIN_IMU_MESSAGES} {TOPIC_IMU} messages, "
            f"{clean_path} has {imu_messages}"
        )
    builder = _Builder(clean_path, storage, root_path)
    rng = np.random.default_rng(seed)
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
    import torch  # noqa: PLC0415  (model files only)
    from safetensors.torch import load as st_load  # noqa: PLC0415
    from safetensors.torch import save as st_save  # noqa: PLC0415

    from deep_speed_ins.model_file import METADATA_KEY, weights_sha256  # noqa: PLC0415

    header, _ = _split_model(blob)
    tensors: dict[str, torch.Tensor] = dict(st_load(blob))
    change(tensors)
    inner = json.loads(header["__metadata__"][METADATA_KEY])
    inner["weights_sha256"] = weights_sha256(tensors)
    return bytes(st_save(tensors, metadata={METADATA_KEY: json.dumps(inner, sort_keys=True)}))


def model_corpus(model: str | Path, root: str | Path, sentinel: str | Path) -> list[ModelCase]:
    """Attacked copies of the model file ``model`` under ``root``; ``sentinel`` is the file the pickle
    payloads would create (it must not exist afterwards)."""
    import torch  # noqa: PLC0415  (model files only)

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
