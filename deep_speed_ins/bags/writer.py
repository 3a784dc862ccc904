"""Writing rosbag2 bags (mcap or sqlite3) with rosbags, and the batch mcap writer behind it.

Naming (:func:`bag_files`), the one rule for every bag the package writes (``simulate``, ``replay``,
``import``, the demo): a path ``NAME`` becomes the folder ``NAME/`` holding ``NAME_0.mcap`` (sqlite3:
``NAME_0.db3``) and a ``metadata.yaml`` that lists it, as ``ros2 bag record -o NAME`` names them. A path
that ends in the storage's suffix (``walk.mcap``, sqlite3 ``walk.db3``) becomes that single file, its
metadata inside it (rosbags and rosbag2 open it as a bag; Foxglove opens the ``.mcap``); the other
storage's suffix is refused.

One message per row, log time = header stamp (integer nanoseconds). Messages are serialised by the
batch codec (:mod:`deep_speed_ins.bags.codec`) in the layouts of :mod:`deep_speed_ins.bags.messages`.
An uncompressed mcap bag is written by :func:`_mcap_write_sorted`: byte for byte what rosbags writes
message by message, without its per-message Python (``test/test_bag_io_fast_paths.py`` pins it). Every
failure to create or write a bag raises :class:`~deep_speed_ins.errors.BagError` with one line.
"""

from __future__ import annotations

import collections
import io
import shutil
import sqlite3
import struct
from collections.abc import Iterable, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray
from rosbags.interfaces import Connection
from rosbags.rosbag2 import Writer, WriterError
from rosbags.rosbag2.enums import CompressionMode
from rosbags.rosbag2.storage_mcap import McapWriter
from rosbags.rosbag2.storage_mcap import write_record as mcap_write_record
from rosbags.rosbag2.storage_mcap import write_string as mcap_write_string
from rosbags.rosbag2.storage_sqlite3 import Sqlite3Writer

from deep_speed_ins.bags.codec import CdrRows, encode_imu_batch, encode_odometry_batch, encode_speed_batch
from deep_speed_ins.bags.messages import (
    MSGTYPE_IMU,
    MSGTYPE_ODOMETRY,
    MSGTYPE_SPEED,
    Message,
    stamps_ns,
    typestore,
)
from deep_speed_ins.bags.storage import STORAGE_PLUGINS, STORAGE_SUFFIXES, STORAGES
from deep_speed_ins.errors import BagError

__all__ = ["BagFiles", "BagWriter", "bag_files"]

IntArray = NDArray[np.int64]


class BagFiles(NamedTuple):
    """Where :class:`BagWriter` puts a bag: ``data_file`` (the ``.mcap`` / ``.db3``) and ``metadata``
    (``metadata.yaml``; None for a single-file bag, whose metadata is inside the data file)."""

    data_file: Path
    metadata: Path | None


def bag_files(path: str | Path, storage: str) -> BagFiles:
    """The files of the bag written at ``path`` with ``storage`` (the naming rule in the module docstring);
    BagError for an unknown storage or the other storage's suffix."""
    p = Path(path)
    if storage not in STORAGE_SUFFIXES:
        raise BagError(f"unknown bag storage {storage!r}; expected one of {', '.join(STORAGES)}")
    suffix = STORAGE_SUFFIXES[storage]
    if p.suffix == suffix:
        return BagFiles(p, None)
    other = [s for s, ext in STORAGE_SUFFIXES.items() if ext == p.suffix]
    if other:
        raise BagError(
            f"{p} names a {other[0]} file but the storage is {storage}; name it NAME{suffix} or NAME"
        )
    return BagFiles(p / f"{p.name}_0{suffix}", p / "metadata.yaml")


class BagWriter:
    """Writes a new rosbag2 bag; a context manager.

    ``path`` is the bag folder, or a single ``.mcap`` / ``.db3`` file (:func:`bag_files`); it must not
    exist. ``storage`` is ``"mcap"`` (default) or ``"sqlite3"``. Connections are added on the first
    message of each topic. Leaving the ``with`` block closes the bag (index and metadata written);
    leaving it through an exception removes the unfinished bag, so no half-written bag is left behind.
    Each ``write_*`` writes a batch: one message per row, log time = header stamp.

    rosbags names its data file after the folder it writes (``F/F.mcap``); the file is moved to its
    name as soon as it is created, before any message, so a bag being written already holds its data
    file under its final name (a single file's ``metadata.yaml``, which it does not keep, goes to a
    staging folder ``.NAME.mcap.partial`` beside it, removed on closing).
    """

    def __init__(self, path: str | Path, storage: str = "mcap") -> None:
        self.path = Path(path)
        self.files = bag_files(self.path, storage)
        if self.path.exists():
            raise BagError(f"{self.path} already exists; not overwriting")
        self.storage = storage
        single = self.files.metadata is None
        self._folder = self.path.with_name(f".{self.path.name}.partial") if single else self.path
        if single and self._folder.exists():
            raise BagError(f"{self._folder} already exists (left by an interrupted write?); not overwriting")
        try:
            self._writer = Writer(
                self._folder, version=Writer.VERSION_LATEST, storage_plugin=STORAGE_PLUGINS[storage]
            )
        except (WriterError, OSError) as err:
            raise BagError(f"cannot create bag {self.path}: {err}") from err
        self._connections: dict[str, tuple[str, Connection]] = {}
        self._open = False

    def __enter__(self) -> BagWriter:
        try:
            self._writer.open()
        except (WriterError, OSError) as err:
            raise BagError(f"cannot create bag {self.path}: {err}") from err
        try:
            self._name_data_file()
        except (sqlite3.Error, OSError) as err:
            self._discard()
            raise BagError(f"cannot create bag {self.path}: {err}") from err
        self._open = True
        return self

    def _name_data_file(self) -> None:
        """Move the data file rosbags just created (``F/F.mcap``) to :attr:`files` and point its storage
        there; rosbags takes the name in ``metadata.yaml`` (and inside the file) from ``storage.path``."""
        storage = self._writer.storage
        assert storage is not None
        created, target = Path(storage.path), self.files.data_file
        if isinstance(storage, Sqlite3Writer):
            # Its schema is committed; reopened under the new name so that its journal follows it.
            storage.conn.close()
            created.replace(target)
            storage.conn = sqlite3.connect(f"file:{target}", uri=True)
            storage.cursor = storage.conn.cursor()
        else:
            created.replace(target)  # the open mcap file is written on under its new name
        storage.path = target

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
                if self.files.metadata is None:
                    shutil.rmtree(self._folder)  # the staging folder: only a metadata.yaml
            except (WriterError, OSError) as err:
                self._discard()
                raise BagError(f"cannot finish bag {self.path}: {err}") from err
        else:
            self._discard()

    def _discard(self) -> None:
        try:
            self._writer.abort()
        finally:
            shutil.rmtree(self._folder, ignore_errors=True)
            if self.files.metadata is None:
                self.files.data_file.unlink(missing_ok=True)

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
        t = stamps_ns("write_imu", t_ns)
        raws = encode_imu_batch(
            t,
            gyro_rad_s,
            accel_mps2,
            frame_id=frame_id,
            gyro_variance=gyro_variance,
            accel_variance=accel_variance,
            orientation_wxyz=orientation_wxyz,
        )
        self.write_raw([(topic, MSGTYPE_IMU, t, raws)])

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
        t = stamps_ns("write_odometry", t_ns)
        raws = encode_odometry_batch(
            t,
            position_m,
            orientation_wxyz,
            velocity_body_mps,
            angular_rate_body_rad_s,
            pose_covariance=pose_covariance,
            twist_covariance=twist_covariance,
            frame_id=frame_id,
            child_frame_id=child_frame_id,
        )
        self.write_raw([(topic, MSGTYPE_ODOMETRY, t, raws)])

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
        """Speed messages (the layout of :mod:`deep_speed_ins.bags.messages`): t_ns, speed, variance (n,);
        ``horizontal`` / ``vertical`` = ``(speed (n,), variance (n,))`` or None (NaN, variance -1)."""
        t = stamps_ns("write_speed", t_ns)
        raws = encode_speed_batch(
            t, speed_mps, variance_mps2, frame_id=frame_id, horizontal=horizontal, vertical=vertical
        )
        self.write_raw([(topic, MSGTYPE_SPEED, t, raws)])

    def write_raw(self, batches: Sequence[tuple[str, str, ArrayLike, Sequence[bytes | memoryview]]]) -> None:
        """Write already serialised CDR messages: ``(topic, msgtype, t_ns (n,), raws (n,))`` batches,
        merged by log time ``t_ns`` (ties keep the order of ``batches``, then of each batch).

        ``raws`` come from the ``encode_*_batch`` functions or straight from another bag.
        """
        conns = [self._connection(topic, msgtype) for topic, msgtype, _, _ in batches]
        stamps = [stamps_ns(f"write_raw {topic}", t) for topic, _, t, _ in batches]
        for (topic, _, _, raws), t in zip(batches, stamps, strict=True):
            if len(raws) != t.shape[0]:
                raise BagError(f"write_raw {topic}: {t.shape[0]} stamps but {len(raws)} messages")
        if not stamps:
            return
        all_t = np.concatenate(stamps)
        kind = np.concatenate([np.full(t.shape[0], k, dtype=np.int64) for k, t in enumerate(stamps)])
        index = np.concatenate([np.arange(t.shape[0], dtype=np.int64) for t in stamps])
        order = np.argsort(all_t, kind="stable")
        storage = self._writer.storage
        try:
            if isinstance(storage, McapWriter) and self._writer.compression_mode == CompressionMode.NONE:
                ids = np.array([c.id for c in conns], dtype=np.int64)[kind[order]]
                payloads = _MergedPayloads([raws for _, _, _, raws in batches], kind[order], index[order])
                _mcap_write_sorted(self._writer, storage, ids, all_t[order], payloads)
                return
            write = self._writer.write
            rows = zip(all_t[order].tolist(), kind[order].tolist(), index[order].tolist(), strict=True)
            for t_ns, k, i in rows:
                write(conns[k], t_ns, batches[k][3][i])
        except (WriterError, OSError) as err:
            raise BagError(f"cannot write to {self.path}: {err}") from err

    def write_interleaved(self, streams: Sequence[tuple[str, str, Iterable[tuple[int, Message]]]]) -> None:
        """Write several ``(topic, msgtype, items)`` streams merged in stamp order.

        ``items`` yields ``(t_ns, message)`` with messages from :mod:`deep_speed_ins.bags.messages`
        (``imu_message``, ``odometry_message``, ``speed_message``); ties keep the order of ``streams``.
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


_MCAP_MESSAGE_HEADER = np.dtype(
    [("op", "u1"), ("length", "<u8"), ("channel", "<u2"), ("sequence", "<u4"), ("log", "<u8"), ("pub", "<u8")]
)  # packed: the opcode and record length, then the Message record's fixed fields (31 bytes)
_MCAP_CHUNK_BYTES = 2**20  # rosbags closes a chunk once it holds more than this


class _MergedPayloads:
    """The payloads of several batches in merged (log time) order: batch ``kinds[j]``, message
    ``index[j]`` for the ``j``-th record. Runs of consecutive messages of one :class:`CdrRows` batch are
    joined with their record headers as whole arrays; other payloads message by message."""

    def __init__(self, raws: Sequence[Sequence[Any]], kinds: IntArray, index: IntArray) -> None:
        self._raws = raws
        self._kinds = kinds
        self._index = index
        m = kinds.shape[0]
        lengths = np.empty(m, dtype=np.int64)
        for k, batch in enumerate(raws):
            sel = kinds == k
            if isinstance(batch, CdrRows):
                lengths[sel] = batch.width
            elif sel.any():
                lengths[sel] = np.fromiter((len(batch[i]) for i in index[sel].tolist()), dtype=np.int64)
        self.lengths = lengths
        # A run: consecutive records of one batch whose messages follow each other in that batch.
        breaks = (
            np.flatnonzero((np.diff(kinds) != 0) | (np.diff(index) != 1)) + 1 if m > 1 else np.zeros(0, int)
        )
        self._run_starts = np.concatenate(([0], breaks)).astype(np.int64)

    def records(self, headers: NDArray[np.uint8], start: int, stop: int) -> list[Any]:
        """The bytes of records ``start..stop-1``: each header row of ``headers`` (one per record of
        the whole merge) followed by its payload, as parts to join."""
        parts: list[Any] = []
        starts = self._run_starts
        r = int(np.searchsorted(starts, start, side="right")) - 1
        while r < starts.shape[0] and starts[r] < stop:
            a = max(int(starts[r]), start)
            b = min(int(starts[r + 1]) if r + 1 < starts.shape[0] else self._kinds.shape[0], stop)
            batch = self._raws[int(self._kinds[a])]
            first = int(self._index[a])
            if isinstance(batch, CdrRows):
                parts.append(np.concatenate((headers[a:b], batch.rows[first : first + b - a]), axis=1).data)
            else:
                for j in range(a, b):
                    parts.append(headers[j].data)
                    parts.append(batch[int(self._index[j])])
            r += 1
        return parts


def _mcap_write_sorted(
    writer: Writer, storage: McapWriter, channel_ids: IntArray, t_ns: IntArray, payloads: _MergedPayloads
) -> None:
    """Append Message records (sorted by log time) to rosbags' mcap storage in one pass per chunk:
    byte for byte what ``writer.write`` does message by message (record layout, chunk boundaries,
    chunk index, statistics, the metadata's counts and time span; no message compression), without
    its per-message Python."""
    lengths = payloads.lengths
    m = int(lengths.shape[0])
    if m == 0:
        return
    size = _MCAP_MESSAGE_HEADER.itemsize
    record = size + lengths
    head = np.zeros(m, dtype=_MCAP_MESSAGE_HEADER)
    head["op"] = 0x05
    head["length"] = size - 9 + lengths
    head["channel"] = channel_ids
    head["log"] = t_ns
    head["pub"] = t_ns
    headers = head.view(np.uint8).reshape(m, size)
    start = 0
    while start < m:
        chunk = storage.chunk
        pos0 = chunk.bio.tell()
        ends = pos0 + np.cumsum(record[start:])
        over = np.flatnonzero(ends > _MCAP_CHUNK_BYTES)
        stop = start + int(over[0]) + 1 if over.shape[0] else m
        offsets = np.concatenate(([pos0], ends[: stop - start - 1]))
        chunk.bio.write(b"".join(payloads.records(headers, start, stop)))
        seg_t = t_ns[start:stop]
        t_min, t_max = int(seg_t.min()), int(seg_t.max())
        chunk.message_start_time = min(chunk.message_start_time, t_min)
        chunk.message_end_time = max(chunk.message_end_time, t_max)
        storage.message_start_time = min(storage.message_start_time, t_min)
        storage.message_end_time = max(storage.message_end_time, t_max)
        writer.min_timestamp = min(writer.min_timestamp, t_min)
        writer.max_timestamp = max(writer.max_timestamp, t_max)
        seg_ids = channel_ids[start:stop]
        for cid in dict.fromkeys(seg_ids.tolist()):  # first-appearance order, as the index is written
            rows = np.flatnonzero(seg_ids == cid)
            chunk.msgs[cid].extend(zip(seg_t[rows].tolist(), offsets[rows].tolist(), strict=True))
            storage.channel_stats[cid] += int(rows.shape[0])
            writer.counts[cid] += int(rows.shape[0])
        if over.shape[0]:
            _mcap_close_chunk(storage)
        start = stop


def _mcap_close_chunk(storage: McapWriter) -> None:
    """``storage.close_chunk()`` (rosbags 0.11, uncompressed chunks) byte for byte, with the message
    index entries written by numpy instead of two ``write_uint64`` calls per message."""
    chunk = storage.chunk
    rec = io.BytesIO()
    rec.write(struct.pack("<QQQI", chunk.message_start_time, chunk.message_end_time, chunk.bio.tell(), 0))
    compressed = storage.compressor(chunk.bio.getvalue())
    mcap_write_string(rec, storage.compression)
    rec.write(struct.pack("<Q", len(compressed)))
    rec.write(compressed)
    chunk_start = storage.bio.tell()
    mcap_write_record(storage.bio, 0x06, rec)
    chunk_end = storage.bio.tell()
    offsets: list[tuple[int, int]] = []
    for cid, msgs in chunk.msgs.items():
        offsets.append((cid, storage.bio.tell()))
        rec = io.BytesIO()
        rec.write(struct.pack("<HI", cid, len(msgs) * 16))
        rec.write(np.array(msgs, dtype="<u8").reshape(-1).tobytes())
        mcap_write_record(storage.bio, 0x07, rec)
    rec = io.BytesIO()
    rec.write(
        struct.pack(
            "<QQQQI",
            chunk.message_start_time,
            chunk.message_end_time,
            chunk_start,
            chunk_end - chunk_start,
            len(offsets) * 10,
        )
    )
    for cid, offset in offsets:
        rec.write(struct.pack("<HQ", cid, offset))
    rec.write(struct.pack("<Q", storage.bio.tell() - chunk_end))
    mcap_write_string(rec, storage.compression)
    rec.write(struct.pack("<QQ", len(compressed), chunk.bio.tell()))
    storage.chunks.append(rec)
    storage.chunk = type(chunk)(2**63 - 1, 0, io.BytesIO(), collections.defaultdict(list))
