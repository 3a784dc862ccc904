"""ROS 1 ``.bag`` files as input (issue #6): every reader sees what a rosbag2 bag of the same data gives.

The ROS 1 bags are written independently of the package's encoders (``rosbags.rosbag1.Writer``, messages
built and serialised with the ROS 1 Noetic type store, ``Header.seq`` counting up:
:func:`support.ros1_corpus.write_ros1_recording`); the rosbag2 twins are written with
:class:`~deep_speed_ins.bags.writer.BagWriter`. The damaged-bag corpus of the ROS 1 format is in
``test_faults_bags.py``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag1 import Reader as Ros1Reader
from rosbags.rosbag1 import Writer as Ros1Writer
from rosbags.typesys import Stores, get_typestore
from support.ros1_corpus import write_ros1_recording
from test_replay_harness import OraclePredictor

from deep_speed_ins import cli
from deep_speed_ins.bags.codec import encode_vector_batch
from deep_speed_ins.bags.messages import (
    MSGTYPE_ACCEL_STAMPED,
    MSGTYPE_IMU,
    MSGTYPE_TWIST_STAMPED,
    MSGTYPE_VECTOR3_STAMPED,
    TOPIC_GROUND_TRUTH,
    TOPIC_IMU,
    TOPIC_ODOM,
    TOPIC_SPEED,
)
from deep_speed_ins.bags.reader import read_imu, read_odometry, read_speed, summarize_bag
from deep_speed_ins.bags.storage import STORAGE_ROS1
from deep_speed_ins.bags.stream import BagStream, RawMessage
from deep_speed_ins.bags.writer import BagWriter
from deep_speed_ins.data.loaders import load_bag
from deep_speed_ins.errors import BagError
from deep_speed_ins.evaluation.recordings import load_recording
from deep_speed_ins.replay.bag_replay import replay_bag
from deep_speed_ins.replay.options import ReplayOptions
from deep_speed_ins.replay.summary import ReplaySummary
from deep_speed_ins.sim.recording_bag import write_recording
from deep_speed_ins.sim.simulator import SimRecording, simulate

_UNKNOWN_TYPE = "vendor_msgs/msg/RawImu"
_UNKNOWN_MSGDEF = "float64[6] values\n"


@pytest.fixture(scope="module")
def rec() -> SimRecording:
    # Standing first (the filter initialises), then walking with stops; 10 s, 100 Hz, phone-grade noise.
    return simulate("walk_stops", 10.0, seed=4)


@pytest.fixture(scope="module")
def twins(tmp_path_factory: pytest.TempPathFactory, rec: SimRecording) -> tuple[Path, Path]:
    """The same recording as a ROS 1 bag and as a rosbag2 mcap bag."""
    root = tmp_path_factory.mktemp("twins")
    ros1 = write_ros1_recording(root / "walk.bag", rec)
    ros2 = root / "walk_mcap"
    write_recording(ros2, rec)
    return ros1, ros2


def _messages(path: Path, topics: set[str] | None = None) -> list[RawMessage]:
    with BagStream(path, topics=topics) as bag:
        assert bag.damage is None
        out = [m._replace(data=bytes(m.data)) for chunk in bag.chunks(512) for m in chunk]
        assert bag.damage is None
    return out


def _replay(inp: Path, out: Path, rec: SimRecording | None = None, **options: object) -> ReplaySummary:
    """Replay with the shipped CNN, or with the true speeds of ``rec`` (exact, batch-independent)."""
    predictor = None if rec is None else OraclePredictor(rec)
    return replay_bag(inp, out, ReplayOptions(**options), predictor=predictor)  # type: ignore[arg-type]


def _assert_same_summary(a: ReplaySummary, b: ReplaySummary) -> None:
    # Every counter but the number of model calls, which follows the read batches (one per mcap chunk
    # for rosbag2, ``chunk_messages`` for ROS 1); the windows and their results are the same.
    calls = "speed_pipeline_predict_calls"
    assert {k: v for k, v in a.counters.items() if k != calls} == {
        k: v for k, v in b.counters.items() if k != calls
    }
    assert a.messages_in == b.messages_in
    assert a.messages_out == b.messages_out
    assert a.rejected == b.rejected
    assert a.final_position_m == b.final_position_m
    # A sum over the read batches: its rounding follows their boundaries (the rows summed are identical).
    assert a.estimated_path_length_m == pytest.approx(b.estimated_path_length_m, rel=1e-12)
    if b.ground_truth_path_length_m is None:
        assert a.ground_truth_path_length_m is None
    else:
        assert a.ground_truth_path_length_m == pytest.approx(b.ground_truth_path_length_m, rel=1e-12)
    assert a.duration_s == b.duration_s
    assert a.damage is None
    assert b.damage is None


def test_messages_convert_to_the_rosbag2_cdr_byte_for_byte(
    twins: tuple[Path, Path], rec: SimRecording
) -> None:
    ros1, ros2 = twins
    n_imu, n_truth = rec.imu_t_ns.shape[0], rec.truth_t_ns.shape[0]
    with BagStream(ros1) as bag:
        assert bag.storage == STORAGE_ROS1
        assert not bag.salvaged
        assert bag.unconverted == {}
        assert [(t.name, t.msgtype, t.count) for t in bag.topics] == [
            (TOPIC_GROUND_TRUTH, "nav_msgs/msg/Odometry", n_truth),
            (TOPIC_IMU, MSGTYPE_IMU, n_imu),
        ]
    a, b = _messages(ros1), _messages(ros2)
    assert len(a) == len(b) == n_imu + n_truth
    assert a == b  # topic, type, log time and the CDR bytes of every message, in the same order
    # The column batches (the replay's input) hold the same bytes too.
    with BagStream(ros1) as one, BagStream(ros2) as two:
        cols_a = [m for batch in one.batches(300) for m in batch.messages()]
        cols_b = [m for batch in two.batches(300) for m in batch.messages()]
    assert [(m.topic, m.log_ns, bytes(m.data)) for m in cols_a] == [
        (m.topic, m.log_ns, bytes(m.data)) for m in cols_b
    ]


def _assert_same_fields(a: tuple[object, ...], b: tuple[object, ...]) -> None:
    """Two reader records (arrays and frame ids) are equal, arrays bit for bit (NaN where NaN)."""
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        if isinstance(x, np.ndarray):
            assert isinstance(y, np.ndarray)
            assert x.dtype == y.dtype
            assert np.array_equal(x, y, equal_nan=True)
        else:
            assert x == y


def _by_topic(path: Path) -> dict[str, list[RawMessage]]:
    out: dict[str, list[RawMessage]] = {}
    for m in _messages(path):
        out.setdefault(m.topic, []).append(m)
    return out


def _assert_same_outputs(out1: Path, out2: Path) -> None:
    """Both output bags are rosbag2 (mcap) and hold the same messages on every topic, byte for byte.
    (Across topics, messages with equal log times are written in the order of their read batch, so only
    the order within a topic is compared.)"""
    assert summarize_bag(out1).storage == "mcap"
    assert _by_topic(out1) == _by_topic(out2)
    odo1, odo2 = read_odometry(out1), read_odometry(out2)
    _assert_same_fields(odo1, odo2)
    sp1, sp2 = read_speed(out1), read_speed(out2)
    _assert_same_fields(sp1, sp2)
    assert np.all(np.isfinite(odo1.position_m))
    assert np.all(np.isfinite(sp1.speed_mps))


def test_replay_of_a_ros1_bag_is_identical_to_the_rosbag2_replay(
    tmp_path: Path, twins: tuple[Path, Path], rec: SimRecording
) -> None:
    """True speeds (an exact predictor): the default chunking, inputs copied, bit for bit."""
    ros1, ros2 = twins
    s1 = _replay(ros1, tmp_path / "out1", rec, include_inputs=True)
    s2 = _replay(ros2, tmp_path / "out2", rec, include_inputs=True)
    _assert_same_summary(s1, s2)
    assert s1.warnings == s2.warnings
    assert s1.messages_out[TOPIC_ODOM] > 800
    assert s1.messages_out[TOPIC_SPEED] >= 14
    assert set(_by_topic(tmp_path / "out1")) == {TOPIC_ODOM, TOPIC_SPEED, TOPIC_IMU, TOPIC_GROUND_TRUTH}
    _assert_same_outputs(tmp_path / "out1", tmp_path / "out2")


def test_cnn_replay_of_a_ros1_bag_is_identical_to_the_rosbag2_replay(
    tmp_path: Path, twins: tuple[Path, Path]
) -> None:
    """The shipped CNN. Its float rounding depends on how many windows one model call holds (torch picks
    its kernels by batch size), and the model is called once per read batch, whose boundaries differ
    (an mcap bag is read per mcap chunk, a ROS 1 bag per ``chunk_messages``). With 8 messages a batch
    every call holds one window, so both replays are bit for bit the same; at the default chunking
    they agree to float rounding (measured: 4e-7 m in the final position, 1e-7 m/s in a speed)."""
    ros1, ros2 = twins
    s1 = _replay(ros1, tmp_path / "out1", chunk_messages=8)
    s2 = _replay(ros2, tmp_path / "out2", chunk_messages=8)
    _assert_same_summary(s1, s2)
    assert s1.counters["speed_pipeline_predict_calls"] == s1.messages_out[TOPIC_SPEED] >= 14
    _assert_same_outputs(tmp_path / "out1", tmp_path / "out2")
    _replay(ros1, tmp_path / "default1")
    _replay(ros2, tmp_path / "default2")
    odo1, odo2 = read_odometry(tmp_path / "default1"), read_odometry(tmp_path / "default2")
    assert np.array_equal(odo1.t_ns, odo2.t_ns)
    np.testing.assert_allclose(odo1.position_m, odo2.position_m, rtol=0.0, atol=1e-5)
    sp1, sp2 = read_speed(tmp_path / "default1"), read_speed(tmp_path / "default2")
    assert np.array_equal(sp1.t_ns, sp2.t_ns)
    np.testing.assert_allclose(sp1.speed_mps, sp2.speed_mps, rtol=0.0, atol=1e-5)


def test_readers_agree_on_ros1_and_rosbag2(twins: tuple[Path, Path], rec: SimRecording) -> None:
    ros1, ros2 = twins
    imu1, imu2 = read_imu(ros1), read_imu(ros2)
    _assert_same_fields(imu1, imu2)
    assert np.array_equal(imu1.t_ns, rec.imu_t_ns)
    assert np.array_equal(imu1.gyro_rad_s, rec.gyro_rad_s)
    odo1, odo2 = read_odometry(ros1, TOPIC_GROUND_TRUTH), read_odometry(ros2, TOPIC_GROUND_TRUTH)
    _assert_same_fields(odo1, odo2)
    assert (odo1.frame_id, odo1.child_frame_id) == ("odom", "imu_link")
    sum1, sum2 = summarize_bag(ros1), summarize_bag(ros2)
    assert (sum1.storage, sum2.storage) == (STORAGE_ROS1, "mcap")
    assert sum1.topics == sum2.topics
    assert (sum1.start_ns, sum1.end_ns) == (sum2.start_ns, sum2.end_ns)
    with pytest.raises(BagError, match="no topic /speed"):
        read_speed(ros1)
    # The evaluation and training loaders read ROS 1 bags to the same recording / windows.
    r1, r2 = load_recording(ros1), load_recording(ros2)
    assert r1.window_data.shape[0] > 10
    assert np.array_equal(r1.window_data, r2.window_data)
    assert np.array_equal(r1.window_end_ns, r2.window_end_ns)
    assert np.array_equal(r1.truth_position_m, r2.truth_position_m)
    w1 = load_bag(ros1, imu_topic=TOPIC_IMU, pose_topic=TOPIC_GROUND_TRUTH)
    w2 = load_bag(ros2, imu_topic=TOPIC_IMU, pose_topic=TOPIC_GROUND_TRUTH)
    assert w1.windows.shape[0] > 10
    assert np.array_equal(w1.windows, w2.windows)
    assert np.array_equal(w1.speed_mps, w2.speed_mps)


@pytest.mark.parametrize(
    ("accel_type", "gyro_type"),
    [(MSGTYPE_ACCEL_STAMPED, MSGTYPE_TWIST_STAMPED), (MSGTYPE_VECTOR3_STAMPED, MSGTYPE_VECTOR3_STAMPED)],
)
def test_split_topic_ros1_bags_replay_like_rosbag2(
    tmp_path: Path, rec: SimRecording, accel_type: str, gyro_type: str
) -> None:
    ros1 = write_ros1_recording(tmp_path / "split.bag", rec, split=(accel_type, gyro_type))
    ros2 = tmp_path / "split_mcap"
    t = rec.imu_t_ns
    with BagWriter(ros2) as writer:
        writer.write_raw(
            [
                ("/gyro", gyro_type, t, encode_vector_batch(gyro_type, t, rec.gyro_rad_s)),
                ("/accel", accel_type, t, encode_vector_batch(accel_type, t, rec.accel_mps2)),
            ]
        )
    split_topics = {"/gyro", "/accel"}
    assert _messages(ros1, split_topics) == _messages(ros2, split_topics)
    # The ROS 2 twin holds only the split topics: the ROS 1 bag's ground truth is not looked for.
    s1 = _replay(ros1, tmp_path / "out1", chunk_messages=8, ground_truth_topic=None)
    s2 = _replay(ros2, tmp_path / "out2", chunk_messages=8, ground_truth_topic=None)
    assert s1.imu_topics == ("/accel", "/gyro")
    assert s1.ground_truth_path_length_m is None
    _assert_same_summary(s1, s2)
    assert s1.messages_out[TOPIC_SPEED] >= 14
    _assert_same_outputs(tmp_path / "out1", tmp_path / "out2")


def _copy_ros1(src: Path, dst: Path, *, imu_md5sum: str | None = None, extra_unknown: int = 0) -> Path:
    """``src`` rewritten: ``/imu`` declared with the definition hash ``imu_md5sum``, plus ``extra_unknown``
    messages on ``/vendor/raw`` of a type no type store knows."""
    store = get_typestore(Stores.ROS1_NOETIC)
    with Ros1Reader(src) as reader:
        conns = list(reader.connections)
        messages = [(c.topic, int(t), bytes(raw)) for c, t, raw in reader.messages()]
    with Ros1Writer(dst) as writer:
        out = {}
        for c in conns:
            if c.topic == TOPIC_IMU and imu_md5sum is not None:
                msgdef = store.generate_msgdef(c.msgtype, ros_version=1)[0]
                out[c.topic] = writer.add_connection(c.topic, c.msgtype, msgdef=msgdef, md5sum=imu_md5sum)
            else:
                out[c.topic] = writer.add_connection(c.topic, c.msgtype, typestore=store)
        extra = (
            writer.add_connection("/vendor/raw", _UNKNOWN_TYPE, msgdef=_UNKNOWN_MSGDEF, md5sum="0" * 32)
            if extra_unknown
            else None
        )
        written = 0
        for topic, t_ns, raw in messages:
            if extra is not None and topic == TOPIC_IMU and written < extra_unknown:
                writer.write(extra, t_ns, bytes(48))
                written += 1
            writer.write(out[topic], t_ns, raw)
    return dst


def test_unknown_types_are_listed_and_skipped_as_for_rosbag2(
    tmp_path: Path, twins: tuple[Path, Path], rec: SimRecording
) -> None:
    ros1 = _copy_ros1(twins[0], tmp_path / "extra.bag", extra_unknown=40)
    with BagStream(ros1) as bag:
        assert bag.unconverted == {"/vendor/raw": _UNKNOWN_TYPE}
        assert bag.msgtype("/vendor/raw") == _UNKNOWN_TYPE
        assert {t.name: t.count for t in bag.topics}["/vendor/raw"] == 40
    extra = _messages(ros1, {"/vendor/raw"})
    assert len(extra) == 40
    assert all(m.data == b"" for m in extra)  # never handed on as if it were CDR
    s1 = _replay(ros1, tmp_path / "out1", rec, include_inputs=True)
    s2 = _replay(twins[1], tmp_path / "out2", rec, include_inputs=True)
    _assert_same_summary(s1, s2)
    assert "input topic /vendor/raw not copied: type vendor_msgs/msg/RawImu is not a ROS 2 Jazzy type" in (
        s1.warnings
    )
    _assert_same_outputs(tmp_path / "out1", tmp_path / "out2")


def test_a_non_standard_imu_definition_is_refused_not_misread(
    tmp_path: Path, twins: tuple[Path, Path], rec: SimRecording
) -> None:
    bag = _copy_ros1(twins[0], tmp_path / "odd.bag", imu_md5sum="0123456789abcdef" * 2)
    with BagStream(bag) as stream:
        assert stream.unconverted == {TOPIC_IMU: MSGTYPE_IMU}
    assert all(m.data == b"" for m in _messages(bag, {TOPIC_IMU}))
    # The other topic still reads.
    assert read_odometry(bag, TOPIC_GROUND_TRUTH).t_ns.shape == rec.truth_t_ns.shape
    with pytest.raises(BagError, match="non-standard message definition") as err:
        read_imu(bag)
    assert "\n" not in str(err.value)
    with pytest.raises(BagError, match="non-standard message definition"):
        _replay(bag, tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_cli_refuses_a_truncated_ros1_bag_with_one_line(
    tmp_path: Path, twins: tuple[Path, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    data = twins[0].read_bytes()
    for fraction in (0.1, 0.5, 0.999):
        cut = tmp_path / f"cut_{fraction}.bag"
        cut.write_bytes(data[: int(len(data) * fraction)])
        out = tmp_path / f"out_{fraction}"
        rc = cli.main(["replay", str(cut), "--out", str(out), "--quiet"])
        captured = capsys.readouterr()
        lines = [line for line in captured.err.splitlines() if line.strip()]
        assert rc == 2
        assert len(lines) == 1, captured.err
        assert lines[0].startswith("deep-speed-ins: error: cannot open ROS 1 bag "), lines[0]
        assert "Traceback" not in captured.err
        assert not out.exists()


# ------------------------------------------------------------------------------- real third-party bags

REAL_BAGS = {
    # name: (IMU messages, approximate IMU rate Hz) as the data README documents them
    "robot_localization_test1.bag": (11_865, 30.0),
    "robot_localization_test2.bag": (None, 50.0),
}


@pytest.mark.shared_data
@pytest.mark.parametrize("name", sorted(REAL_BAGS))
def test_real_ros1_bags_replay_without_losing_a_speed(tmp_path: Path, name: str) -> None:
    """robot_localization's own test bags (real wheeled-robot IMUs, 30 and 50 Hz, among odometry and
    GPS topics): replay reads every IMU message, writes finite odometry, and drops no speed. Test 1 once
    reported ``speed dropped overflow 30``: its 30 Hz IMU put 130 s into one 4096-message chunk, more
    window ends than the hold queue keeps. Windows ending before the filter starts are refused as such
    (``speed_not_initialized``), not dropped."""
    from conftest import shared_data_dir

    bag = shared_data_dir() / "bags" / name
    expected_imu, rate_hz = REAL_BAGS[name]
    summary = _replay(bag, tmp_path / "out", imu_topic="/imu/data")
    assert summary.complete, summary.format()
    imu_in = summary.messages_in["/imu/data"]
    if expected_imu is not None:
        assert imu_in == expected_imu
    assert summary.counters["speeds_dropped_overflow"] == 0, summary.format()
    assert summary.counters["speeds_dropped_stale"] == 0, summary.format()
    speeds = read_speed(tmp_path / "out")
    assert summary.counters["speeds_in"] == speeds.t_ns.shape[0] == summary.messages_out[TOPIC_SPEED]
    duration_s = imu_in / rate_hz
    assert speeds.t_ns.shape[0] > 0.8 * (duration_s - 2.0) / 0.5  # a speed every hop, nearly all
    odom = read_odometry(tmp_path / "out")
    assert odom.t_ns.shape[0] > 0
    assert np.all(np.isfinite(odom.position_m))
    assert np.all(np.diff(odom.t_ns) > 0)
