"""The mcap fast paths of the bag writer and stream pinned to rosbags: the batch writer (write_raw) writes
byte for byte the bag that rosbags' per-message writer writes, and the index-driven streaming reader
yields exactly the messages, order and bytes of rosbags' reader; the fast CDR decode equals rosbags'
deserializer."""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from deep_speed_ins.bags import stream as bag_stream
from deep_speed_ins.bags import writer as bag_writer
from deep_speed_ins.bags.codec import (
    CdrRows,
    decode_imu_batch,
    encode_imu_batch,
    encode_odometry_batch,
    encode_speed_batch,
)
from deep_speed_ins.bags.messages import MSGTYPE_IMU, MSGTYPE_ODOMETRY, MSGTYPE_SPEED, typestore
from deep_speed_ins.bags.stream import BagStream, RawMessage
from deep_speed_ins.bags.writer import BagWriter

Batches = list[tuple[str, str, np.ndarray, Sequence[memoryview]]]


def _batches(seed: int) -> Batches:
    """Three topics with interleaved, partly equal stamps, more than 2 MiB in all (chunk boundaries)."""
    rng = np.random.default_rng(seed)
    n = 3000
    t = 1_700_000_000_000_000_000 + np.arange(n, dtype=np.int64) * 10_000_000
    imu = encode_imu_batch(t, rng.normal(size=(n, 3)), rng.normal(size=(n, 3)), frame_id="phone")
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    cov = np.broadcast_to(np.eye(6) * 0.01, (n, 6, 6))
    odom = encode_odometry_batch(
        t, rng.normal(size=(n, 3)), q, rng.normal(size=(n, 3)), rng.normal(size=(n, 3)), pose_covariance=cov
    )
    ts = t[::50]
    speed = encode_speed_batch(ts, rng.uniform(0, 2, ts.shape[0]), np.full(ts.shape[0], 0.01))
    return [
        ("/imu", MSGTYPE_IMU, t, imu),
        ("/odom", MSGTYPE_ODOMETRY, t, odom),
        ("/speed", MSGTYPE_SPEED, ts, speed),
    ]


def _write(path: Path, batches: Batches, pieces: int, *, rows: bool = False) -> None:
    """``batches`` written in ``pieces`` calls; ``rows``: each piece's payloads as the encoders give
    them (:class:`CdrRows`, written as whole runs) rather than a list of memoryviews."""
    with BagWriter(path, "mcap") as writer:
        n = batches[0][2].shape[0]
        bounds = np.linspace(0, n, pieces + 1).astype(int)
        for a, b in itertools.pairwise(bounds):
            part: list[tuple[str, str, np.ndarray, Sequence[memoryview]]] = []
            for topic, kind, t, raws in batches:
                sel = (t >= batches[0][2][a]) & (t < (batches[0][2][b] if b < n else np.iinfo(np.int64).max))
                idx = np.flatnonzero(sel)
                if rows:
                    assert isinstance(raws, CdrRows)
                    part.append((topic, kind, t[idx], CdrRows(raws.rows[idx])))
                else:
                    part.append((topic, kind, t[idx], [raws[i] for i in idx.tolist()]))
            writer.write_raw(part)


def _files(bag: Path) -> dict[str, bytes]:
    return {f.name: f.read_bytes() for f in sorted(bag.iterdir())}


@pytest.mark.parametrize(
    ("pieces", "rows", "shuffled"), [(1, False, False), (7, False, False), (1, True, False), (7, True, True)]
)
def test_batch_mcap_writer_is_byte_identical_to_rosbags(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, pieces: int, rows: bool, shuffled: bool
) -> None:
    """The batch writer against rosbags' message-by-message ``write``, byte for byte: payloads as lists
    or as :class:`CdrRows` runs, batches in stamp order or shuffled (runs broken up by the merge)."""
    batches = _batches(1)
    if shuffled:
        perm = np.random.default_rng(3).permutation(batches[1][2].shape[0])
        topic, kind, t, raws = batches[1]
        assert isinstance(raws, CdrRows)
        batches[1] = (topic, kind, t[perm], CdrRows(raws.rows[perm]))
    (tmp_path / "fast").mkdir()
    (tmp_path / "slow").mkdir()
    calls = {"n": 0}
    fast_write = bag_writer._mcap_write_sorted

    def counting(*args: object) -> None:
        calls["n"] += 1
        fast_write(*args)  # type: ignore[arg-type]

    monkeypatch.setattr(bag_writer, "_mcap_write_sorted", counting)
    _write(tmp_path / "fast" / "bag", batches, pieces, rows=rows)
    assert calls["n"] == pieces
    with monkeypatch.context() as m:
        m.setattr(bag_writer, "McapWriter", type("NotMcap", (), {}))  # forces rosbags' per-message write
        _write(tmp_path / "slow" / "bag", batches, pieces)
    fast, slow = _files(tmp_path / "fast" / "bag"), _files(tmp_path / "slow" / "bag")
    assert fast.keys() == slow.keys() == {"bag_0.mcap", "metadata.yaml"}
    assert len(fast["bag_0.mcap"]) > 2 * 2**20  # several chunks
    assert fast == slow


def _read_all(path: Path, topics: set[str] | None, chunk: int) -> list[RawMessage]:
    with BagStream(path, topics=topics) as bag:
        out = [m for c in bag.chunks(chunk) for m in c]
        assert bag.damage is None
    return out


@pytest.mark.parametrize("topics", [None, {"/imu"}, {"/odom", "/speed"}])
def test_index_reader_yields_what_rosbags_yields(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, topics: set[str] | None
) -> None:
    path = tmp_path / "bag"
    _write(path, _batches(2), 3)
    fast = _read_all(path, topics, 1000)
    with monkeypatch.context() as m:
        m.setattr(bag_stream, "_mcap_fast_source", lambda reader, wanted: None)
        slow = _read_all(path, topics, 1000)
    assert len(fast) == len(slow) > 0
    for a, b in zip(fast, slow, strict=True):
        assert (a.topic, a.msgtype, a.log_ns) == (b.topic, b.msgtype, b.log_ns)
        assert bytes(a.data) == bytes(b.data)
    expected = sum(t.shape[0] for name, _, t, _ in _batches(2) if topics is None or name in topics)
    assert len(fast) == expected


def test_index_reader_is_used_and_overlapping_chunks_fall_back(tmp_path: Path) -> None:
    path = tmp_path / "bag"
    _write(path, _batches(3), 2)
    from rosbags.rosbag2 import Reader

    with Reader(path) as reader:
        assert bag_stream._mcap_fast_source(reader, None) is not None
        mcap = reader.storage.storages[0]  # type: ignore[attr-defined]
        assert len(mcap.chunks) >= 2
        first = mcap.chunks[0]
        mcap.chunks[0] = first._replace(message_end_time=mcap.chunks[1].message_start_time + 1)
        assert bag_stream._mcap_fast_source(reader, None) is None


def test_fast_imu_decode_equals_the_rosbags_deserializer() -> None:
    rng = np.random.default_rng(4)
    n = 500
    t = rng.integers(0, 2**40, n).astype(np.int64) * 1000 + rng.integers(0, 999, n)
    gyro, accel = rng.normal(size=(n, 3)), rng.normal(size=(n, 3)) * 10
    raws = encode_imu_batch(t, gyro, accel, frame_id="imu_frame_x", gyro_variance=0.1)
    got = decode_imu_batch(raws)
    assert got.undecodable == 0
    assert got.frame_id == "imu_frame_x"
    store = typestore()
    for i, raw in enumerate(raws):
        m: Any = store.deserialize_cdr(bytes(raw), MSGTYPE_IMU)
        assert int(got.t_ns[i]) == m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec
        v = m.angular_velocity
        a = m.linear_acceleration
        assert got.values[i].tolist() == [v.x, v.y, v.z, a.x, a.y, a.z]


def _batched(path: Path, topics: set[str] | None, size: int) -> tuple[list[RawMessage], str | None]:
    with BagStream(path, topics=topics) as bag:
        got = [m for b in bag.batches(size) for m in b.messages()]
        return got, bag.damage


def _chunked(path: Path, topics: set[str] | None, size: int) -> tuple[list[RawMessage], str | None]:
    with BagStream(path, topics=topics) as bag:
        return [m for c in bag.chunks(size) for m in c], bag.damage


def _same(a: list[RawMessage], b: list[RawMessage]) -> None:
    assert [(m.topic, m.msgtype, m.log_ns) for m in a] == [(m.topic, m.msgtype, m.log_ns) for m in b]
    assert [bytes(m.data) for m in a] == [bytes(m.data) for m in b]


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_batches_are_the_chunks_in_columns(tmp_path: Path, storage: str) -> None:
    path = tmp_path / "bag"
    batches = _batches(5)
    with BagWriter(path, storage) as writer:
        writer.write_raw(batches)
    for topics in (None, {"/imu", "/speed"}):
        got, damage = _batched(path, topics, 777)
        ref, ref_damage = _chunked(path, topics, 777)
        assert damage is None
        assert ref_damage is None
        _same(got, ref)
    with BagStream(path, topics={"/imu"}) as bag:
        sizes = [len(b) for b in bag.batches(1000)]
        assert max(sizes) <= 1000
        assert sum(sizes) == 3000
        assert bag.messages_read == 3000


@pytest.mark.parametrize("where", [0.3, 0.55, 0.8])
def test_a_damaged_mcap_chunk_reads_as_rosbags_reads_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, where: float
) -> None:
    """Garbage inside a chunk: the message index no longer matches its records, so that chunk is read
    by rosbags' own record scan; the messages and the damage report are rosbags' (chunks()): reading
    stops at the damaged chunk, with what came before it."""
    path = tmp_path / "bag"
    _write(path, _batches(6), 2)
    mcap = path / "bag_0.mcap"
    data = bytearray(mcap.read_bytes())
    at = int(where * len(data))
    data[at : at + 3000] = bytes(range(256)) * 11 + bytes(184)  # payloads and record headers
    mcap.write_bytes(bytes(data))
    with monkeypatch.context() as m:
        m.setattr(bag_stream, "_mcap_fast_source", lambda reader, wanted: None)
        ref, ref_damage = _chunked(path, None, 500)
    got, damage = _batched(path, None, 500)
    _same(got, ref)
    assert damage == ref_damage
    assert damage is not None
    assert "is damaged" in damage
    assert len(got) < 6060
