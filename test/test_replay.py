"""Offline replay (deep_speed_ins.replay.bag_replay, ``deep-speed-ins replay``): output layout, accuracy with
true
speeds, determinism, chunking invariance, split and looped inputs, bad and damaged bags, Ctrl-C."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from test_replay_harness import (
    OraclePredictor,
    raw_messages,
    tiny_model,
    walk,
    write_imu_bag,
    write_looped_bag,
    write_split_bag,
    zero_padding,
)

from deep_speed_ins import cli
from deep_speed_ins.bags.codec import encode_imu_batch
from deep_speed_ins.bags.messages import MSGTYPE_IMU, TOPIC_GROUND_TRUTH, TOPIC_IMU, TOPIC_ODOM, TOPIC_SPEED
from deep_speed_ins.bags.reader import read_odometry, read_speed, summarize_bag
from deep_speed_ins.bags.storage import STORAGES
from deep_speed_ins.bags.writer import BagWriter
from deep_speed_ins.ekf.records import SpeedMeasurement
from deep_speed_ins.errors import BagError, ConfigError, ModelFileError
from deep_speed_ins.geometry import quat_to_rotmat
from deep_speed_ins.metrics import path_length_m
from deep_speed_ins.pipeline.odometry import OdometryPipeline
from deep_speed_ins.replay.bag_replay import replay_bag
from deep_speed_ins.replay.options import ReplayOptions
from deep_speed_ins.sim.simulator import SimRecording

HOP_NS = 500_000_000


@pytest.fixture(scope="module")
def rec() -> SimRecording:
    # 20 s: standing (initialisation), walking with stops; phone-grade noise, jitter, dropouts.
    return walk(20.0, seed=3)


@pytest.fixture(scope="module")
def bag(tmp_path_factory: pytest.TempPathFactory, rec: SimRecording) -> Path:
    return write_imu_bag(tmp_path_factory.mktemp("in") / "walk", rec)


def _one_error_line(err: str) -> str:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith("deep-speed-ins: error: ")
    assert "Traceback" not in err
    return lines[0]


def _aligned_errors_m(rec: SimRecording, out: Path) -> tuple[np.ndarray, float]:
    """Position errors of /odom against the truth, the trajectory turned and moved onto the truth at the
    filter's first row (its heading is the arbitrary initial_yaw_rad), and the distance walked."""
    odo = read_odometry(out)
    idx = np.searchsorted(rec.truth_t_ns, odo.t_ns)
    assert np.array_equal(rec.truth_t_ns[idx], odo.t_ns)  # rows sit on truth instants (the 100 Hz grid)
    d_rot = quat_to_rotmat(rec.orientation_wxyz[idx[0]]) @ quat_to_rotmat(odo.orientation_wxyz[0]).T
    yaw = np.arctan2(d_rot[1, 0], d_rot[0, 0])
    rz = np.array([[np.cos(yaw), -np.sin(yaw), 0.0], [np.sin(yaw), np.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
    aligned = (odo.position_m - odo.position_m[0]) @ rz.T + rec.position_m[idx[0]]
    walked = float(
        np.sum(np.linalg.norm(np.diff(rec.walker_position_m[idx[0] : idx[-1] + 1], axis=0), axis=1))
    )
    return np.linalg.norm(aligned - rec.position_m[idx], axis=1), walked


@pytest.mark.parametrize("storage", STORAGES)
def test_replay_writes_the_node_layout(tmp_path: Path, rec: SimRecording, bag: Path, storage: str) -> None:
    out = tmp_path / "out"
    summary = replay_bag(bag, out, ReplayOptions(storage=storage), predictor=OraclePredictor(rec))
    assert summary.complete
    assert summary.storage == storage
    assert summarize_bag(out).storage == storage
    speed = read_speed(out)
    odo = read_odometry(out)
    # One speed per window end: every hop from 2 s (the first full window) to the end.
    assert speed.t_ns.tolist() == list(
        range(int(rec.truth_t_ns[0]) + 2_000_000_000, int(rec.imu_t_ns[-1]) + 1, HOP_NS)
    )
    assert speed.frame_id == "imu_link"
    np.testing.assert_allclose(speed.speed_mps, rec.window_speed_mps(speed.t_ns, 2.0), atol=1e-6)
    assert np.all(speed.variance_mps2 > 0)
    assert np.all(np.isfinite(speed.horizontal_mps))
    # Odometry at every 100 Hz grid instant after the still initialisation, in the ekf_node layout.
    assert (odo.frame_id, odo.child_frame_id) == ("odom", "base_link")
    assert np.all(np.diff(odo.t_ns) == 10_000_000)
    assert odo.t_ns[0] - rec.truth_t_ns[0] <= 1_100_000_000
    assert odo.t_ns.shape[0] >= 1880
    for name in (
        "position_m",
        "orientation_wxyz",
        "velocity_body_mps",
        "pose_covariance",
        "twist_covariance",
    ):
        assert np.all(np.isfinite(getattr(odo, name))), name
    np.testing.assert_allclose(np.linalg.norm(odo.orientation_wxyz, axis=1), 1.0, atol=1e-9)
    assert np.all(np.linalg.eigvalsh(odo.pose_covariance) > -1e-12)
    # The summary agrees with the bag.
    assert summary.messages_in == {
        TOPIC_IMU: rec.imu_t_ns.shape[0],
        TOPIC_GROUND_TRUTH: rec.truth_t_ns.shape[0],
    }
    assert summary.ground_truth_topic == TOPIC_GROUND_TRUTH
    assert summary.ground_truth_path_length_m == pytest.approx(path_length_m(rec.position_m), rel=1e-9)
    assert summary.messages_out == {TOPIC_SPEED: speed.t_ns.shape[0], TOPIC_ODOM: odo.t_ns.shape[0]}
    path = float(np.sum(np.linalg.norm(np.diff(odo.position_m, axis=0), axis=1)))
    assert summary.estimated_path_length_m == pytest.approx(path, rel=1e-12)
    assert summary.final_position_m == pytest.approx(tuple(odo.position_m[-1]), abs=1e-12)
    assert summary.duration_s == pytest.approx((rec.imu_t_ns[-1] - rec.imu_t_ns[0]) / 1e9, abs=1e-9)
    assert summary.counters["speed_applied"] > 25
    assert summary.warnings == ()


def test_true_speeds_bound_the_trajectory(tmp_path: Path, rec: SimRecording, bag: Path) -> None:
    """With exact window speeds (sigma 0.1 m/s) the remaining error is heading drift: the gyro bias left
    after the 1 s still initialisation (phone grade: about 1e-3 rad/s) turns a 16 m walk by a few
    hundredths of a radian, well under a metre, and ZUPTs at the stops bound the rest. The constant
    0.75 m/s pseudo-speed (the walker does 1.3 m/s) must be clearly worse."""
    cnn = tmp_path / "cnn"
    replay_bag(bag, cnn, ReplayOptions(), predictor=OraclePredictor(rec))
    const = tmp_path / "const"
    replay_bag(bag, const, ReplayOptions(speed_mode="constant"))
    err_cnn, walked = _aligned_errors_m(rec, cnn)
    err_const, _ = _aligned_errors_m(rec, const)
    assert walked > 12.0  # the walk is 14.0 m
    assert err_cnn[-1] < 0.05 * walked  # measured 0.29 m of 16.3 m
    assert float(err_cnn.max()) < 3.0  # measured 2.0 m
    assert err_const[-1] > 2.0 * err_cnn[-1]  # measured 1.35 m
    assert not (const / "metadata.yaml").read_text().count(TOPIC_SPEED)


def test_velocity_mode_applies_the_window_velocities_and_writes_them(
    tmp_path: Path, rec: SimRecording, bag: Path
) -> None:
    """Speed mode velocity: a model with the velocity head (here the exact window velocities, sigma 0.1
    m/s per axis) drives the filter through the velocity update and its messages go to /velocity; a
    speed-only model is refused with one line."""
    out = tmp_path / "vel"
    summary = replay_bag(
        bag, out, ReplayOptions(speed_mode="velocity"), predictor=OraclePredictor(rec, velocity=True)
    )
    assert summary.complete
    assert summary.counters["ekf_velocity_applied"] > 25
    assert summary.counters["ekf_speed_applied"] == 0
    err, walked = _aligned_errors_m(rec, out)
    assert err[-1] < 0.04 * walked  # measured 0.29 m of 14.0 m (exact speeds: 0.34 m)
    assert float(err.max()) < 0.8  # measured 0.30 m (exact speeds: 2.0 m)
    vel = read_speed(out, "/velocity")
    spd = read_speed(out)
    assert np.array_equal(vel.t_ns, spd.t_ns)
    truth = rec.window_velocity_body_mps(vel.t_ns, 2.0)
    got = np.stack([vel.speed_mps, vel.horizontal_mps, vel.vertical_mps], axis=1)  # linear x, y, z
    assert np.max(np.abs(got - truth)) < 1e-6  # float32 of the exact velocity
    with pytest.raises(ConfigError, match="velocity head"):
        replay_bag(bag, tmp_path / "x", ReplayOptions(speed_mode="velocity"), predictor=OraclePredictor(rec))


def test_given_speeds_replay_like_a_model_that_predicts_them(
    tmp_path: Path, rec: SimRecording, bag: Path
) -> None:
    """Speeds given to replay_bag (the demo's oracle) reach the filter exactly when a model's would."""
    via_model = tmp_path / "model"
    replay_bag(bag, via_model, ReplayOptions(), predictor=OraclePredictor(rec, sigma_mps=0.1))
    ends = read_speed(via_model).t_ns
    parts = [x.astype(np.float32).tolist() for x in rec.window_speed_parts_mps(ends, 2.0)]
    var = float(np.float32(0.1**2))
    speeds = [
        SpeedMeasurement(int(t) - 2_000_000_000, int(t), s, var, h, var, v, var)
        for t, s, h, v in zip(ends.tolist(), *parts, strict=True)
    ]
    given = tmp_path / "given"
    summary = replay_bag(bag, given, ReplayOptions(), speeds=speeds[::-1])  # any order
    assert summary.complete
    assert summary.counters["speed_applied"] > 25
    for topic in (TOPIC_SPEED, TOPIC_ODOM):
        assert raw_messages(given, topic) == raw_messages(via_model, topic), topic
    with pytest.raises(ConfigError, match="speed_mode cnn"):
        replay_bag(bag, tmp_path / "x", ReplayOptions(speed_mode="constant"), speeds=speeds)


def test_replay_is_deterministic_through_the_cli(
    tmp_path: Path, bag: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The CLI with a real (small, untrained) model file: two runs give byte-identical messages."""
    model = tiny_model(tmp_path / "tiny.safetensors")
    outs = [tmp_path / "a", tmp_path / "b"]
    for out in outs:
        assert cli.main(["replay", str(bag), "--out", str(out), "--model", str(model), "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "complete" in text
    assert "/odom" in text
    assert "real time" in text
    for topic in (TOPIC_SPEED, TOPIC_ODOM):
        first, second = raw_messages(outs[0], topic), raw_messages(outs[1], topic)
        assert len(first) > 30
        assert first == second


def test_output_does_not_depend_on_the_chunking(tmp_path: Path, rec: SimRecording, bag: Path) -> None:
    """Streaming in chunks of 97 messages gives the same bytes as chunks of 4096 (memory is per chunk)."""
    outs = []
    for chunk in (97, 4096):
        out = tmp_path / f"c{chunk}"
        replay_bag(bag, out, ReplayOptions(chunk_messages=chunk), predictor=OraclePredictor(rec))
        outs.append(out)
    for topic in (TOPIC_SPEED, TOPIC_ODOM):
        assert raw_messages(outs[0], topic) == raw_messages(outs[1], topic)


def test_a_chunk_longer_than_the_hold_queue_drops_no_speed(tmp_path: Path) -> None:
    """A chunk's speeds wait in the odometry pipeline's hold queue (256) until its IMU is processed; a
    chunk spanning more window ends (here 40 000 messages of a sqlite3 bag, 200 s, 400 window ends; a
    real 30 Hz ROS 1 bag did this at the default chunk size; an mcap bag is read an mcap chunk, about
    30 s, at a time) once dropped the oldest 30-150 of them. Now every speed is applied, and the output
    equals the replay in small chunks."""
    rec = walk(200.0, seed=4)
    bag = write_imu_bag(tmp_path / "long", rec, "sqlite3", ground_truth=False)
    outs, summaries = [], []
    for chunk in (40_000, 1024):
        out = tmp_path / f"c{chunk}"
        summaries.append(
            replay_bag(bag, out, ReplayOptions(chunk_messages=chunk), predictor=OraclePredictor(rec))
        )
        outs.append(out)
    for summary in summaries:
        assert summary.counters["speeds_dropped_overflow"] == 0, summary.format()
        assert summary.counters["speeds_in"] == summary.messages_out[TOPIC_SPEED] > 390
    for topic in (TOPIC_SPEED, TOPIC_ODOM):
        assert raw_messages(outs[0], topic) == raw_messages(outs[1], topic)


def test_split_topics_are_found_and_replay_like_combined(
    tmp_path: Path, rec: SimRecording, bag: Path
) -> None:
    split = write_split_bag(tmp_path / "split", rec, "sqlite3")
    a, b = tmp_path / "combined_out", tmp_path / "split_out"
    replay_bag(bag, a, ReplayOptions(), predictor=OraclePredictor(rec))
    summary = replay_bag(split, b, ReplayOptions(), predictor=OraclePredictor(rec))
    assert summary.imu_topics == ("/phone/accel", "/phone/gyro")
    assert summary.counters["stream_grid_lost_to_lag"] == 0
    assert raw_messages(a, TOPIC_ODOM) == raw_messages(b, TOPIC_ODOM)
    assert raw_messages(a, TOPIC_SPEED) == raw_messages(b, TOPIC_SPEED)


def test_a_looped_bag_resets_and_repeats(tmp_path: Path, rec: SimRecording) -> None:
    looped = write_looped_bag(tmp_path / "looped", rec)
    out = tmp_path / "out"
    summary = replay_bag(looped, out, ReplayOptions(), predictor=OraclePredictor(rec))
    assert summary.counters["time_resets"] == 1
    assert any("clock reset" in w for w in summary.warnings)
    assert summary.duration_s == pytest.approx(2 * (rec.imu_t_ns[-1] - rec.imu_t_ns[0]) / 1e9, abs=1e-6)
    odo = read_odometry(out)
    back = np.flatnonzero(np.diff(odo.t_ns) < 0)
    assert back.shape[0] == 1
    first, second = odo.position_m[: back[0] + 1], odo.position_m[back[0] + 1 :]
    np.testing.assert_array_equal(first, second)  # the second pass starts from scratch, identically
    assert summary.estimated_path_length_m == pytest.approx(
        2 * float(np.sum(np.linalg.norm(np.diff(first, axis=0), axis=1)))
    )


def test_the_summary_says_what_it_measures_beside_the_ground_truth(
    tmp_path: Path, rec: SimRecording, bag: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The estimate's path length is named as such; the ground truth's (read a chunk at a time) beside
    it: the simulated phone's path, a few % longer than the walker's (gait bob and hand sway)."""
    out, js = tmp_path / "out", tmp_path / "summary.json"
    argv = ["replay", str(bag), "--out", str(out), "--speed-mode", "constant", "--chunk-messages", "97"]
    assert cli.main([*argv, "--summary-json", str(js), "--quiet"]) == 0
    text = capsys.readouterr().out
    report = json.loads(js.read_text())
    truth_m = path_length_m(rec.position_m)
    assert report["ground_truth_topic"] == TOPIC_GROUND_TRUTH
    assert report["ground_truth_path_length_m"] == pytest.approx(truth_m, abs=1e-6)  # JSON: 6 decimals
    walked_m = rec.walked_distance_m()  # 14.0 m; the phone's path 14.3 m
    assert walked_m < report["ground_truth_path_length_m"] < 1.05 * walked_m
    odo = read_odometry(out)
    estimated_m = path_length_m(odo.position_m)
    assert report["estimated_path_length_m"] == pytest.approx(estimated_m, abs=1e-6)
    assert "distance_m" not in report
    line = (
        f"estimated path length {report['estimated_path_length_m']:.2f} m "
        f"(ground truth {report['ground_truth_path_length_m']:.2f} m)"
    )
    assert line in text
    assert "distance" not in text
    # Without a ground-truth topic: null, and the text says nothing about one.
    bare = write_imu_bag(tmp_path / "bare", rec, ground_truth=False)
    js2 = tmp_path / "bare.json"
    argv = ["replay", str(bare), "--out", str(tmp_path / "out2"), "--speed-mode", "constant", "--quiet"]
    assert cli.main([*argv, "--summary-json", str(js2)]) == 0
    text = capsys.readouterr().out
    report2 = json.loads(js2.read_text())
    assert report2["ground_truth_topic"] is None
    assert report2["ground_truth_path_length_m"] is None
    # the estimate is the same, up to the rounding of its sum over other chunks
    assert report2["estimated_path_length_m"] == pytest.approx(report["estimated_path_length_m"], abs=2e-6)
    assert f"estimated path length {report2['estimated_path_length_m']:.2f} m, final position" in text
    assert "ground truth" not in text
    # A named topic of another type is not measured, with a warning.
    other = replay_bag(
        bag, tmp_path / "out3", ReplayOptions(speed_mode="constant", ground_truth_topic=TOPIC_IMU)
    )
    assert other.ground_truth_path_length_m is None
    assert any(f"ground-truth topic {TOPIC_IMU} holds" in w for w in other.warnings)


def test_params_file_summary_json_and_inputs(
    tmp_path: Path, bag: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    params = tmp_path / "ekf.yaml"
    params.write_text(
        "ekf_node:\n  ros__parameters:\n    speed_mode: constant\n    publish_rate_hz: 10.0\n"
        "    odom_frame_id: world\n    speed_timeout_s: 3.0\n"
        "/**:\n  ros__parameters:\n    rate_hz: 100.0\n    input_mode: imu\n"
    )
    out, js = tmp_path / "out", tmp_path / "summary.json"
    argv = ["replay", str(bag), "--out", str(out), "--params-file", str(params), "--include-inputs"]
    assert cli.main([*argv, "--summary-json", str(js), "--storage", "sqlite3"]) == 0
    capsys.readouterr()
    report = json.loads(js.read_text())
    assert report["speed_mode"] == "constant"
    assert report["complete"] is True
    assert set(report) >= {
        "duration_s",
        "estimated_path_length_m",
        "messages_in",
        "messages_out",
        "rejected",
        "warnings",
    }
    odo = read_odometry(out)
    assert odo.frame_id == "world"
    assert np.all(np.diff(odo.t_ns) == 100_000_000)  # 10 Hz on absolute-time buckets
    assert report["messages_out"][TOPIC_ODOM] == odo.t_ns.shape[0]
    for topic in (TOPIC_IMU, TOPIC_GROUND_TRUTH):
        assert raw_messages(out, topic) == raw_messages(bag, topic)  # copied unchanged
    assert TOPIC_SPEED not in report["messages_out"]


@pytest.mark.parametrize("storage", STORAGES)
def test_corrupt_and_unreadable_bags_exit_2_with_one_line(
    tmp_path: Path, rec: SimRecording, storage: str, capsys: pytest.CaptureFixture[str]
) -> None:
    good = write_imu_bag(tmp_path / "good", rec, storage)
    cases: list[tuple[Path, str]] = []
    truncated = tmp_path / "truncated"
    shutil.copytree(good, truncated)
    data = next(f for f in truncated.iterdir() if f.suffix in (".mcap", ".db3"))
    data.write_bytes(data.read_bytes()[: data.stat().st_size // 2])
    if storage == "mcap":
        cases.append(
            (truncated, "cannot open bag")
        )  # footer gone; sqlite3 reads up to the cut (test_faults_bags)
    garbage = tmp_path / f"garbage.{'mcap' if storage == 'mcap' else 'db3'}"
    garbage.write_bytes(
        b"\x89MCAP0\r\n" + bytes(range(256)) * 8 if storage == "mcap" else b"SQLite format 3\0" + b"x" * 4000
    )
    cases.append((garbage, "cannot open bag"))
    for path, message in cases:
        assert (
            cli.main(
                ["replay", str(path), "--out", str(tmp_path / f"out_{path.name}"), "--speed-mode", "none"]
            )
            == 2
        )
        line = _one_error_line(capsys.readouterr().err)
        assert message in line
        assert not (tmp_path / f"out_{path.name}").exists()


def test_bad_topics_and_arguments_exit_2_with_one_line(
    tmp_path: Path, rec: SimRecording, bag: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    two = tmp_path / "two_imus"
    t = rec.imu_t_ns[:50]
    raws = encode_imu_batch(t, rec.gyro_rad_s[:50], rec.accel_mps2[:50])
    with BagWriter(two) as writer:
        writer.write_raw([("/imu_a", MSGTYPE_IMU, t, raws), ("/imu_b", MSGTYPE_IMU, t, raws)])
    cases = [
        (["replay", str(tmp_path / "missing"), "--out", str(tmp_path / "o1")], "does not exist"),
        (["replay", str(bag), "--out", str(tmp_path / "o2"), "--imu-topic", "/nope"], "no topic /nope"),
        (
            ["replay", str(bag), "--out", str(tmp_path / "o3"), "--imu-topic", TOPIC_GROUND_TRUTH],
            "not an IMU",
        ),
        (["replay", str(two), "--out", str(tmp_path / "o4")], "name one with --imu-topic"),
        (["replay", str(bag), "--out", str(bag)], "already exists"),
        (
            ["replay", str(bag), "--out", str(tmp_path / "o5"), "--model", str(tmp_path / "no.safetensors")],
            "model",
        ),
        (["replay", str(bag), "--out", str(tmp_path / "o6"), "--publish-rate-hz", "-1"], "publish_rate_hz"),
        (["replay", str(bag), "--out", str(tmp_path / "o7"), "--accel-topic", "/a"], "both"),
    ]
    for argv, message in cases:
        assert cli.main(argv) == 2, argv
        assert message in _one_error_line(capsys.readouterr().err), argv
    assert (
        cli.main(
            [
                "replay",
                str(two),
                "--out",
                str(tmp_path / "o8"),
                "--imu-topic",
                "/imu_b",
                "--speed-mode",
                "none",
            ]
        )
        == 3  # the topic is read (50 messages), but half a second is too short to initialise
    )
    out = capsys.readouterr()
    assert "/imu_b 50" in out.out
    assert "never initialised" in _one_error_line(out.err)


def test_a_damaged_sqlite_bag_yields_what_could_be_read(
    tmp_path: Path, rec: SimRecording, capsys: pytest.CaptureFixture[str]
) -> None:
    damaged = write_imu_bag(tmp_path / "damaged", rec, "sqlite3")
    db = next(damaged.glob("*.db3"))
    data = bytearray(db.read_bytes())
    page = 4096
    middle = (len(data) // page) // 2
    data[middle * page : (middle + 3) * page] = b"\xff" * (3 * page)  # three pages of the table overwritten
    db.write_bytes(bytes(data))
    out = tmp_path / "out"
    argv = ["replay", str(damaged), "--out", str(out), "--speed-mode", "constant", "--include-inputs"]
    assert cli.main(argv) == 2
    captured = capsys.readouterr()
    line = _one_error_line(captured.err)
    assert "damaged" in line
    assert "reading stopped after" in line
    assert "holds what could be read" in line
    assert "Stopped:" in captured.out
    assert "INCOMPLETE" in captured.out
    # The output is a finished bag with the odometry up to where reading stopped.
    odo = read_odometry(out)
    stop_s = float(line.split("at log time ")[1].split(" ns")[0]) / 1e9
    assert 3.0 < (odo.t_ns[-1] - rec.truth_t_ns[0]) / 1e9 <= stop_s - rec.truth_t_ns[0] / 1e9 + 1e-9
    assert summarize_bag(out).count(TOPIC_IMU) > 500


def test_ctrl_c_leaves_a_finalised_bag(
    tmp_path: Path, bag: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    calls = {"n": 0}
    original = OdometryPipeline.process

    def interrupt_on_third(self: OdometryPipeline) -> object:
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return original(self)

    monkeypatch.setattr(OdometryPipeline, "process", interrupt_on_third)
    out = tmp_path / "out"
    argv = [
        "replay",
        str(bag),
        "--out",
        str(out),
        "--speed-mode",
        "constant",
        "--quiet",
        "--chunk-messages",
        "300",
    ]
    assert cli.main(argv) == 130
    err = capsys.readouterr()
    assert "interrupted" in _one_error_line(err.err)
    assert "INTERRUPTED" in err.out
    summary = summarize_bag(out)  # finalised: metadata and index written
    assert 0 < summary.count(TOPIC_ODOM) < 2000


def test_replay_bag_refuses_before_writing(tmp_path: Path, bag: Path) -> None:
    with pytest.raises(BagError, match="already exists"):
        replay_bag(bag, bag)
    with pytest.raises(BagError, match="no topic"):
        replay_bag(bag, tmp_path / "o", ReplayOptions(speed_mode="none", imu_topic="/x"))
    assert not (tmp_path / "o").exists()


def test_replay_speed_messages_are_byte_for_byte_the_speed_nodes() -> None:
    """The replay's fast encoder writes exactly what speed_node publishes for the same measurement."""
    from rclpy.serialization import serialize_message

    from deep_speed_ins.bags.codec import encode_speed_batch
    from deep_speed_ins.bags.messages import MSGTYPE_SPEED, speed_message, typestore
    from deep_speed_ins.ekf.records import SpeedMeasurement
    from deep_speed_ins.nodes.conversions import speed_measurement_to_msg

    t_end = np.array([1_700_000_002_000_000_000, 1_700_000_002_500_000_000], dtype=np.int64)
    both = [SpeedMeasurement(int(t) - 2_000_000_000, int(t), 1.25, 0.01, 1.2, 0.02, 0.1, 0.03) for t in t_end]
    total_only = [SpeedMeasurement(int(t) - 2_000_000_000, int(t), 0.5, 0.04) for t in t_end]
    raws = encode_speed_batch(
        t_end,
        np.array([1.25, 1.25]),
        np.array([0.01, 0.01]),
        frame_id="phone",
        horizontal=(np.array([1.2, 1.2]), np.array([0.02, 0.02])),
        vertical=(np.array([0.1, 0.1]), np.array([0.03, 0.03])),
    )
    expected = [zero_padding(serialize_message(speed_measurement_to_msg(m, "phone"))) for m in both]
    assert [bytes(r) for r in raws] == expected
    store = typestore()
    one = speed_message(
        int(t_end[0]), 1.25, 0.01, frame_id="phone", horizontal=(1.2, 0.02), vertical=(0.1, 0.03)
    )
    assert zero_padding(bytes(store.serialize_cdr(one, MSGTYPE_SPEED))) == expected[0]
    raws = encode_speed_batch(t_end, np.array([0.5, 0.5]), np.array([0.04, 0.04]), frame_id="p")
    expected = [zero_padding(serialize_message(speed_measurement_to_msg(m, "p"))) for m in total_only]
    assert [bytes(r) for r in raws] == expected
    one = speed_message(int(t_end[1]), 0.5, 0.04, frame_id="p")
    assert zero_padding(bytes(store.serialize_cdr(one, MSGTYPE_SPEED))) == expected[1]


def test_the_shipped_velocity_model_beats_the_constant_and_no_speed_on_the_demo_walk(tmp_path: Path) -> None:
    """``make demo``'s walk (60 s, mixed, seed 0), replayed offline: speed mode velocity with the shipped
    velocity model against the constant pseudo-speed and no speed (ZUPTs only), scored against the truth
    over the whole track. Measured: final / largest error 5.0 / 7.1 m (10.1 % of 50 m), constant 26.2 /
    41.9 m, none 2.4 / 38.4 m, CNN speed 42.7 / 42.7 m."""
    from deep_speed_ins.commands.demo import DEMO_DURATION_S, DEMO_SCENARIO, track_errors
    from deep_speed_ins.sim.recording_bag import write_recording
    from deep_speed_ins.sim.simulator import simulate
    from deep_speed_ins.speed.model_file import default_velocity_model_path

    try:
        default_velocity_model_path()
    except ModelFileError as err:
        pytest.skip(f"no shipped velocity model: {err}")
    demo = simulate(DEMO_SCENARIO, DEMO_DURATION_S, seed=0)
    bag = tmp_path / "walk.mcap"
    write_recording(bag, demo, storage="mcap")
    errors = {}
    for mode in ("velocity", "constant", "none"):
        replay_bag(bag, tmp_path / mode, ReplayOptions(speed_mode=mode))
        errors[mode] = track_errors(demo, read_odometry(tmp_path / mode), None)
    vel = errors["velocity"]
    assert vel.final_percent < 15.0
    assert vel.final_m < 0.5 * errors["constant"].final_m
    for other in ("constant", "none"):  # none may end near the truth by chance: the largest error tells
        assert vel.max_m < 0.5 * errors[other].max_m, other
    assert read_speed(tmp_path / "velocity", "/velocity").t_ns.shape[0] > 100
