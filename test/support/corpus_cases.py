"""The shared parts of the fault corpora: case records, the case builder, byte-level helpers, MCAP layout.

* :class:`Outcome`, :class:`BagCase` and :class:`ModelCase`: what one damaged bag or attacked model file
  is, and what ``deep-speed-ins replay`` (or the model loader) may do with it.
* :class:`CaseBuilder`: writes the cases of one bag corpus (:func:`support.fault_corpus.bag_corpus`) into
  a folder, one folder or file per case.
* :func:`flip_bit`, :func:`seeded_offsets`, :func:`bag_data_file`: flip one bit, pick seeded offsets,
  find a rosbag2 folder's data file.
* :func:`mcap_records`: the record layout of an uncompressed MCAP file (:class:`McapRecord`), and the
  MCAP opcodes and sizes the cases aim at.

Nothing here is random at run time: the seeded helpers take a generator, and the same inputs give the
same bytes.
"""

from __future__ import annotations

import enum
import shutil
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from deep_speed_ins.errors import ConfigError

__all__ = [
    "ANY_OUTCOME",
    "MCAP_FOOTER_BYTES",
    "MCAP_MAGIC",
    "MCAP_MESSAGE_PREFIX",
    "MCAP_OP_CHANNEL",
    "MCAP_OP_CHUNK",
    "MCAP_OP_CHUNK_INDEX",
    "MCAP_OP_DATA_END",
    "MCAP_OP_MESSAGE",
    "MCAP_OP_MESSAGE_INDEX",
    "MCAP_OP_SCHEMA",
    "MCAP_OP_STATISTICS",
    "UNKNOWN_MSGDEF",
    "UNKNOWN_MSGTYPE",
    "BagCase",
    "CaseBuilder",
    "McapRecord",
    "ModelCase",
    "Outcome",
    "bag_data_file",
    "flip_bit",
    "mcap_records",
    "seeded_offsets",
]

# ------------------------------------------------------------------------------------------- constants

MCAP_MAGIC = b"\x89MCAP0\r\n"
MCAP_OP_SCHEMA, MCAP_OP_CHANNEL, MCAP_OP_MESSAGE, MCAP_OP_CHUNK = 0x03, 0x04, 0x05, 0x06
MCAP_OP_MESSAGE_INDEX, MCAP_OP_CHUNK_INDEX, MCAP_OP_STATISTICS, MCAP_OP_DATA_END = 0x07, 0x08, 0x0B, 0x0F
MCAP_FOOTER_BYTES = 37  # opcode 1, length 8, summary_start 8, summary_offset_start 8, crc 4, magic 8
MCAP_MESSAGE_PREFIX = 22  # channel_id u16, sequence u32, log_time u64, publish_time u64
# A message type that no type store knows, and its definition (for the unknown-type cases).
UNKNOWN_MSGTYPE = "vendor_msgs/msg/RawImu"
UNKNOWN_MSGDEF = "float64[6] values\n"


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


ANY_OUTCOME = frozenset(Outcome)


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


# ----------------------------------------------------------------------------------------- MCAP layout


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
        if op == MCAP_OP_CHUNK:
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


# --------------------------------------------------------------------------------------------- helpers


def bag_data_file(bag: Path) -> Path:
    """The one data file (``.mcap`` or ``.db3``) of the rosbag2 folder ``bag``."""
    files = sorted(f for f in bag.iterdir() if f.suffix in (".mcap", ".db3"))
    if len(files) != 1:
        raise ConfigError(f"{bag} must hold exactly one .mcap or .db3 file")
    return files[0]


class CaseBuilder:
    """Writes the cases of one corpus into ``root``, one folder (or file) per case."""

    def __init__(self, clean: Path, storage: str, root: Path) -> None:
        self.clean = clean
        self.storage = storage
        self.root = root
        data_file = clean if clean.is_file() else bag_data_file(clean)
        self.data_name = data_file.name
        self.data = data_file.read_bytes()
        self.cases: list[BagCase] = []

    def case_path(self, name: str) -> Path:
        """The path of a new case ``name`` under ``root`` (not created); a duplicate name is an error."""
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
        path = self.case_path(name)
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
        path = self.case_path(name)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data)
        self.add(name, fault_class, path, expected, detail)


def flip_bit(data: bytes, offset: int, bit: int = 0) -> bytes:
    """``data`` with bit ``bit`` of byte ``offset`` flipped."""
    out = bytearray(data)
    out[offset] ^= 1 << bit
    return bytes(out)


def seeded_offsets(lo: int, hi: int, count: int, rng: np.random.Generator) -> list[int]:
    """``count`` distinct seeded offsets in ``[lo, hi)``."""
    if hi - lo <= count:
        return list(range(lo, hi))
    return sorted(int(x) for x in rng.choice(np.arange(lo, hi), size=count, replace=False))
