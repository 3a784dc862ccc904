"""Streaming reads: a bag's messages a chunk at a time, in log-time order, with bounded memory however
long the bag, damaged bags read up to the damage (the replay's and ``play``'s input path; no rclpy).

An indexed single-file mcap bag is read through its chunks' message indexes with numpy, without
per-message Python (:meth:`BagStream.batches`); every other bag through rosbags. Bags rosbags refuses are
salvaged (:mod:`deep_speed_ins.bags.salvage`), ROS 1 bags converted to ROS 2 CDR
(:mod:`deep_speed_ins.bags.ros1`).
"""

from __future__ import annotations

import contextlib
import itertools
import struct
from collections.abc import Collection, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray
from rosbags.rosbag2 import Reader
from rosbags.rosbag2.storage_mcap import McapReader
from rosbags.rosbag2.storage_mcap import decompress as mcap_decompress
from rosbags.rosbag2.storage_mcap import msgsrc as mcap_msgsrc

from deep_speed_ins.bags.reader import TopicSummary
from deep_speed_ins.bags.ros1 import Ros1Bag
from deep_speed_ins.bags.salvage import SqliteSalvage, db3_file, lone_mcap_file
from deep_speed_ins.bags.storage import STORAGE_ROS1, one_line, storage_of, stream_errors
from deep_speed_ins.errors import BagError

__all__ = ["BagStream", "RawBatch", "RawMessage"]

IntArray = NDArray[np.int64]


class RawMessage(NamedTuple):
    """One serialised message: topic, type, log time (ns) and its CDR bytes."""

    topic: str
    msgtype: str
    log_ns: int
    data: bytes | memoryview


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
      converted to ROS 2 CDR (:mod:`deep_speed_ins.bags.ros1`); :attr:`unconverted` names its topics
      of a type that does not convert;
    * an error while reading (any storage) ends the iteration: :attr:`damage` then says where it
      stopped (messages read, last log time, the error) instead of raising.
    """

    def __init__(self, path: str | Path, topics: Collection[str] | None = None) -> None:
        self.path = Path(path)
        if not self.path.exists():
            raise BagError(f"bag {self.path} does not exist")
        self.storage = storage_of(self.path)
        self.salvaged = False
        self.damage: str | None = None
        self.messages_read = 0
        self.last_log_ns = -1
        self._wanted = None if topics is None else frozenset(topics)
        self._reader: Reader | Ros1Bag | None = None
        self._salvage: SqliteSalvage | None = None
        self.unconverted: dict[str, str] = {}
        reader: Reader | Ros1Bag | None = None
        if self.storage == STORAGE_ROS1:
            reader = Ros1Bag(self.path)
            try:
                reader.open()
            except stream_errors() as err:
                raise BagError(f"cannot open ROS 1 bag {self.path}: {one_line(err)}") from err
        else:
            try:
                reader = Reader(self.path)
                reader.open()
            except stream_errors() as err:
                reader = self._open_refused(err)
        if reader is not None:
            self._reader = reader
            try:
                if isinstance(reader, Ros1Bag):
                    self.unconverted = reader.unconverted()
                self.topics = tuple(
                    TopicSummary(name, info.msgtype or "", int(info.msgcount))
                    for name, info in sorted(reader.topics.items())
                )
                count = reader.message_count
                self.start_ns = int(reader.start_time) if count else 0
                self.end_ns = int(reader.end_time) - 1 if count else 0
            except stream_errors() as err:
                self.close()
                raise BagError(f"cannot read bag {self.path}: {one_line(err)}") from err

    def _open_refused(self, first_error: BaseException) -> Reader | None:
        """Salvage a bag rosbags refused: a sqlite3 file directly (returns None), or the folder's only
        ``.mcap`` file without its ``metadata.yaml`` (returns its reader); BagError when neither opens."""
        db3 = db3_file(self.path)
        if db3 is not None:
            self._open_sqlite_salvage(db3, first_error)
            return None
        mcap = lone_mcap_file(self.path)
        if mcap is None:
            raise BagError(f"cannot open bag {self.path}: {one_line(first_error)}") from first_error
        try:
            reader = Reader(mcap)
            reader.open()
        except stream_errors() as err:
            first, second = one_line(first_error), one_line(err)
            why = first if second == first else f"{first} (mcap: {second})"
            raise BagError(f"cannot open bag {self.path}: {why}") from err
        self.storage = "mcap"
        self.salvaged = True
        return reader

    def _open_sqlite_salvage(self, db3: Path, first_error: BaseException) -> None:
        """Open a sqlite3 bag that rosbags refused, with the stdlib driver; topics must be readable."""
        salvage = SqliteSalvage(db3, self.path, first_error)
        self._salvage = salvage
        self.storage = "sqlite3"
        self.salvaged = True
        found = [
            TopicSummary(name, kind, salvage.counts.get(i, 0)) for i, (name, kind) in salvage.topics.items()
        ]
        self.topics = tuple(sorted(found, key=lambda t: t.name))
        self.start_ns = salvage.start_ns
        self.end_ns = salvage.end_ns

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
            with contextlib.suppress(*stream_errors()):
                reader.close()
        salvage, self._salvage = self._salvage, None
        if salvage is not None:
            salvage.close()

    def _rosbags_messages(self) -> Iterator[RawMessage]:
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

    def _salvaged_sqlite_messages(self) -> Iterator[RawMessage]:
        assert self._salvage is not None
        for name, msgtype, t_ns, raw in self._salvage.messages(self._wanted):
            yield RawMessage(name, msgtype, t_ns, raw)

    def batches(self, max_messages: int = 4096) -> Iterator[RawBatch]:
        """:meth:`chunks` in columns: :class:`RawBatch` es of at most ``max_messages`` messages, the same
        messages in the same order, stopping early on damage the same way. An indexed single-file mcap
        bag is read through its message indexes without per-message Python (one mcap chunk, about
        1 MiB, in memory at a time); other bags are :meth:`chunks` converted."""
        if max_messages < 1:
            raise BagError(f"max_messages must be >= 1, got {max_messages}")
        fast = None
        if self._reader is not None and self._salvage is None:
            conns = [c for c in self._reader.connections if self._wanted is None or c.topic in self._wanted]
            fast = _mcap_fast_source(self._reader, self._wanted) if conns else iter(())
        if fast is None:
            for chunk in self.chunks(max_messages):
                yield RawBatch.of(chunk)
            return
        errors = stream_errors()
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
            f"(at {where}): {one_line(err)}"
        )

    def chunks(self, max_messages: int = 4096) -> Iterator[list[RawMessage]]:
        """Lists of at most ``max_messages`` messages, in log-time order; stops early on damage."""
        if max_messages < 1:
            raise BagError(f"max_messages must be >= 1, got {max_messages}")
        source = self._salvaged_sqlite_messages() if self._salvage is not None else self._rosbags_messages()
        chunk: list[RawMessage] = []
        errors = stream_errors()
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


def _mcap_fast_source(reader: Reader | Ros1Bag, wanted: frozenset[str] | None) -> Iterator[RawBatch] | None:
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
