"""Deterministic corpora of damaged bags for the fault-tolerance suite.

Nothing here is random at run time: every generator takes a seed, and the same inputs give the same
files byte for byte. The corpora are built from clean files written by the package itself:

* :func:`write_clean_bag`: a short simulated walk (:func:`deep_speed_ins.sim.simulator.simulate`) written
  with :class:`deep_speed_ins.bags.writer.BagWriter` (``/imu`` and ``/ground_truth/odom``, mcap or sqlite3).
* :func:`bag_corpus`: damaged copies of a clean bag, each a :class:`~support.corpus_cases.BagCase` with a
  name, a fault class and the outcome classes ``deep-speed-ins replay`` may give it
  (:class:`~support.corpus_cases.Outcome`): truncation at many offsets (file header, mid-chunk /
  mid-page, index, summary, footer), bit flips in headers, record or page framing and CDR payloads,
  missing or garbled ``metadata.yaml``, a cut MCAP summary, unknown message and topic types, cut
  payloads (CDR shorter than its type), empty or mistyped sqlite3 columns, zero-length files, a
  directory where a file should be, wrong extensions and foreign formats (an unindexed ROS 1 bag among
  them).
* the same for a ROS 1 ``.bag`` file (:func:`write_clean_bag` with storage ``"rosbag1"``): the cases are
  in :mod:`support.ros1_corpus`.

The shared case records and helpers are in :mod:`support.corpus_cases`; the attacked model files in
:mod:`support.model_corpus`.
"""

from __future__ import annotations

import sqlite3
import struct
from collections.abc import Callable
from pathlib import Path

import numpy as np

from deep_speed_ins.bags.messages import TOPIC_IMU
from deep_speed_ins.bags.reader import summarize_bag
from deep_speed_ins.bags.storage import STORAGE_ROS1, STORAGES
from deep_speed_ins.errors import ConfigError
from deep_speed_ins.sim.recording_bag import write_recording
from deep_speed_ins.sim.simulator import simulate
from support.corpus_cases import (
    ANY_OUTCOME,
    MCAP_FOOTER_BYTES,
    MCAP_MESSAGE_PREFIX,
    MCAP_OP_CHANNEL,
    MCAP_OP_CHUNK,
    MCAP_OP_CHUNK_INDEX,
    MCAP_OP_DATA_END,
    MCAP_OP_MESSAGE,
    MCAP_OP_MESSAGE_INDEX,
    MCAP_OP_SCHEMA,
    MCAP_OP_STATISTICS,
    UNKNOWN_MSGDEF,
    UNKNOWN_MSGTYPE,
    BagCase,
    CaseBuilder,
    McapRecord,
    Outcome,
    bag_data_file,
    flip_bit,
    mcap_records,
    seeded_offsets,
)
from support.ros1_corpus import add_ros1_cases, small_ros1_bag, unindexed_ros1_bag, write_ros1_recording

__all__ = ["bag_corpus", "write_clean_bag"]

# CDR offset of linear_acceleration.x in an Imu message with frame "imu_link": encapsulation 4, stamp 8,
# frame_id 4 + 9, padding to 8 (first double at 24 after the encapsulation), then 25 doubles before it.
_IMU_ACCEL_X = 4 + 24 + 8 * 25
_IMU_STAMP = 4  # CDR offset of header.stamp.sec
_MIN_IMU_MESSAGES = 500  # the cases pick /imu messages up to number 420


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


# -------------------------------------------------------------------------------------- common cases


def _common_cases(b: CaseBuilder) -> None:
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
    path = b.case_path(f"directory_named_like_a_bag.{ext}")
    path.mkdir()
    b.add(
        path.name, "a directory instead of a file", path, frozenset({Outcome.REFUSED}), "empty folder x.mcap"
    )
    path = b.case_path("empty_directory")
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
        unindexed_ros1_bag(small_ros1_bag(b.root)),
        frozenset({Outcome.REFUSED}),
        "a ROS 1 bag without its index (a recorder that died: reindex it first)",
    )


# ------------------------------------------------------------------------------------------ MCAP cases


def _mcap_cases(b: CaseBuilder, rng: np.random.Generator) -> None:
    data = b.data
    n = len(data)
    recs = mcap_records(data)
    top = [r for r in recs if not r.in_chunk]
    chunks = [r for r in top if r.opcode == MCAP_OP_CHUNK]
    messages = [r for r in recs if r.opcode == MCAP_OP_MESSAGE]
    header = top[0]
    data_end = next(r for r in top if r.opcode == MCAP_OP_DATA_END)
    summary_start = data_end.end
    footer = n - MCAP_FOOTER_BYTES  # the footer record; the end magic follows it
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
        "message_index": next(r for r in top if r.opcode == MCAP_OP_MESSAGE_INDEX).content + 3,
        "data_end": data_end.offset,
        "summary_start": summary_start,
        "mid_summary": (summary_start + footer) // 2,
        "chunk_index": next(r for r in top if r.opcode == MCAP_OP_CHUNK_INDEX).content + 4,
        "statistics": next(r for r in top if r.opcode == MCAP_OP_STATISTICS).content + 4,
        "footer": footer + 5,
        "end_magic": n - 4,
        "last_byte": n - 1,
    }
    for i, off in enumerate(seeded_offsets(header.end, summary_start, 6, rng)):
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
        "chunk_opcode": (chunks[0].offset, 4, ANY_OUTCOME),
        "chunk_length": (chunks[0].offset + 1 + 5, 6, ANY_OUTCOME),
        "chunk_records_length": (chunks[0].content + 28 + 4 + 5, 5, ANY_OUTCOME),
        "message_opcode": (messages[len(messages) // 2].offset, 2, ANY_OUTCOME),
        "message_length": (messages[len(messages) // 2].offset + 1 + 6, 3, ANY_OUTCOME),
        "message_channel_id": (messages[len(messages) // 4].content, 4, ANY_OUTCOME),
        "chunk_index_offset": (
            next(r for r in top if r.opcode == MCAP_OP_CHUNK_INDEX).content + 16 + 5,
            1,
            ANY_OUTCOME,
        ),
        "schema_record": (next(r for r in top if r.opcode == MCAP_OP_SCHEMA).content + 3, 0, ANY_OUTCOME),
    }
    for name, (off, bit, expected) in flips.items():
        b.with_data(
            f"bitflip_{name}",
            "bit flip in headers or record framing",
            flip_bit(data, off, bit),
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
            flip_bit(data, off, bit),
            frozenset({Outcome.REPLAYED}),
            f"byte {off} bit {bit}",
        )
    for i, off in enumerate(seeded_offsets(8, n, 8, rng)):
        bit = int(rng.integers(0, 8))
        b.with_data(
            f"bitflip_seeded_{i}",
            "bit flip anywhere (seeded)",
            flip_bit(data, off, bit),
            ANY_OUTCOME,
            f"byte {off} bit {bit}",
        )


def _imu_messages(data: bytes, recs: list[McapRecord]) -> list[int]:
    """File offsets of the CDR data of every /imu message."""
    channels: dict[int, str] = {}
    for r in recs:
        if r.opcode == MCAP_OP_CHANNEL:
            (cid,) = struct.unpack_from("<H", data, r.content)
            (tlen,) = struct.unpack_from("<I", data, r.content + 4)  # after channel id and schema id
            channels[cid] = data[r.content + 8 : r.content + 8 + tlen].decode()
    out = []
    for r in recs:
        if r.opcode == MCAP_OP_MESSAGE:
            (cid,) = struct.unpack_from("<H", data, r.content)
            if channels.get(cid) == TOPIC_IMU:
                out.append(r.content + MCAP_MESSAGE_PREFIX)
    return out


_UNKNOWN_HASH = "RIHS01_" + "0" * 64


def _rebuild(
    b: CaseBuilder,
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

    path = b.case_path(name)
    with Reader(b.clean) as reader:
        conns = list(reader.connections)
        messages = [(c.topic, int(t), bytes(raw)) for c, t, raw in reader.messages()]
    plugin = StoragePlugin.MCAP if b.storage == "mcap" else StoragePlugin.SQLITE3
    with Writer(path, version=Writer.VERSION_LATEST, storage_plugin=plugin) as writer:
        out = {}
        for c in conns:
            if c.topic == TOPIC_IMU and imu_type is not None:
                out[c.topic] = writer.add_connection(
                    c.topic, imu_type, msgdef=UNKNOWN_MSGDEF, rihs01=_UNKNOWN_HASH
                )
            else:
                out[c.topic] = writer.add_connection(c.topic, c.msgtype, typestore=typestore())
        extra = None
        if extra_unknown:
            extra = writer.add_connection(
                "/vendor/raw", UNKNOWN_MSGTYPE, msgdef=UNKNOWN_MSGDEF, rihs01=_UNKNOWN_HASH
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


def _rebuilt_cases(b: CaseBuilder) -> None:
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
    path = _rebuild(b, "imu_topic_unknown_type", imu_type=UNKNOWN_MSGTYPE)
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


def _sqlite_cases(b: CaseBuilder, rng: np.random.Generator) -> None:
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
    for i, off in enumerate(seeded_offsets(8 * page_size, n - page_size, 6, rng)):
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
            ANY_OUTCOME,
        ),
        "cell_count_of_a_leaf": (leaf_pages[len(leaf_pages) // 3] * page_size + 3, 6, ANY_OUTCOME),
        "cell_pointer_of_a_leaf": (leaf_pages[len(leaf_pages) // 4] * page_size + 8 + 1, 3, ANY_OUTCOME),
        "schema_page": (100 + 8, 2, ANY_OUTCOME),
    }
    for name, (off, bit, expected) in flips.items():
        b.with_data(
            f"bitflip_{name}",
            "bit flip in headers or page framing",
            flip_bit(data, off, bit),
            expected,
            f"byte {off} bit {bit}",
        )
    for i, off in enumerate(seeded_offsets(100, n, 8, rng)):
        bit = int(rng.integers(0, 8))
        b.with_data(
            f"bitflip_seeded_{i}",
            "bit flip anywhere (seeded)",
            flip_bit(data, off, bit),
            ANY_OUTCOME,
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
            db.execute("UPDATE messages SET data = ? WHERE id = ?", (flip_bit(bytes(raw), offset, bit), row))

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
        ANY_OUTCOME,
        "one /imu message with a negative log time",
    )
    sql(
        "text_timestamp",
        "empty or mistyped sqlite3 columns",
        update("UPDATE messages SET timestamp = 'soon' WHERE id = ?", [imu_rows[210]]),
        ANY_OUTCOME,
        "one /imu message with a TEXT log time",
    )
    sql(
        "unknown_topic_id",
        "unknown message types / unknown topic types",
        update("UPDATE messages SET topic_id = 99 WHERE id = ?", [imu_rows[220]]),
        ANY_OUTCOME,
        "a message on a topic id that does not exist",
    )
    sql("topics_table_dropped", "missing tables", run("DROP TABLE topics"), refused, "no topics table")
    sql("messages_table_dropped", "missing tables", run("DROP TABLE messages"), refused, "no messages table")


def _sql_ids(bag: Path, query: str) -> list[int]:
    db = sqlite3.connect(f"file:{bag_data_file(bag)}?mode=ro", uri=True)
    try:
        return [int(r[0]) for r in db.execute(query)]
    finally:
        db.close()


def _sql_one(bag: Path, query: str) -> int:
    db = sqlite3.connect(f"file:{bag_data_file(bag)}?mode=ro", uri=True)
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
    if clean_path.is_file():
        storage = STORAGE_ROS1
    else:
        storage = "mcap" if bag_data_file(clean_path).suffix == ".mcap" else "sqlite3"
    root_path.mkdir(parents=True, exist_ok=True)
    imu_messages = summarize_bag(clean_path).count(TOPIC_IMU)
    if imu_messages < _MIN_IMU_MESSAGES:
        raise ConfigError(
            f"the clean bag needs at least {_MIN_IMU_MESSAGES} {TOPIC_IMU} messages, "
            f"{clean_path} has {imu_messages}"
        )
    builder = CaseBuilder(clean_path, storage, root_path)
    rng = np.random.default_rng(seed)
    if storage == STORAGE_ROS1:
        add_ros1_cases(builder, rng)
        return builder.cases
    _common_cases(builder)
    _rebuilt_cases(builder)
    if storage == "mcap":
        _mcap_cases(builder, rng)
    else:
        _sqlite_cases(builder, rng)
    return builder.cases
