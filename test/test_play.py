"""``deep-speed-ins play``: every message published unchanged and in order, paced by --rate, /clock for
use_sim_time, --loop, SIGINT exits 0, bad bags and topics exit 2 with one line (before rclpy starts)."""

from __future__ import annotations

import signal
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from test_nodes_harness import NodeProcess, RosTester, wait_until
from test_replay_harness import raw_messages, walk, write_imu_bag, zero_padding

from deep_speed_ins import cli
from deep_speed_ins.bags.messages import TOPIC_GROUND_TRUTH, TOPIC_IMU, stamp_to_ns
from deep_speed_ins.sim.simulator import SimRecording

RATE = 4.0


@pytest.fixture(scope="module")
def rec() -> SimRecording:
    return walk(6.0, seed=4)


@pytest.fixture(scope="module")
def bag(tmp_path_factory: pytest.TempPathFactory, rec: SimRecording) -> Path:
    return write_imu_bag(tmp_path_factory.mktemp("play") / "walk", rec)


def _play(bag: Path, log: Path, *extra: str) -> NodeProcess:
    cmd = [sys.executable, "-m", "deep_speed_ins.cli", "play", str(bag), *extra]
    return NodeProcess(cmd, log)


def test_bad_input_exits_2_with_one_line_before_ros_starts(
    tmp_path: Path, bag: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    garbage = tmp_path / "x.mcap"
    garbage.write_bytes(b"not a bag")
    for argv, message in (
        (["play", str(tmp_path / "missing")], "does not exist"),
        (["play", str(garbage)], "cannot open bag"),
        (["play", str(bag), "--topics", "/nope"], "no topic /nope"),
        (["play", str(bag), "--rate", "0"], "positive"),
        (["play", str(bag), "--subscribers", "0"], "N >= 1"),
        (["play", str(bag), "--subscribers", "=2"], "TOPIC=N"),
        (["play", str(bag), "--subscribers", "/imu=x"], "TOPIC=N"),
    ):
        assert cli.main(argv) == 2
        err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
        assert len(err) == 1, err
        assert message in err[0], err


def test_subscriber_counts_per_topic() -> None:
    from deep_speed_ins.commands.play import _subscriber_count

    assert _subscriber_count("2") == (None, 2)
    assert _subscriber_count("/pressure=1") == ("/pressure", 1)
    assert _subscriber_count("/a=b=3") == ("/a=b", 3)


@pytest.mark.dds
def test_play_publishes_every_message_in_order_paced_with_clock(
    tmp_path: Path, bag: Path, rec: SimRecording
) -> None:
    from nav_msgs.msg import Odometry
    from rclpy.serialization import serialize_message
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import Imu

    tester = RosTester("play_checker")
    try:
        imu = tester.collect(Imu, TOPIC_IMU, depth=5000)
        truth = tester.collect(Odometry, TOPIC_GROUND_TRUTH, depth=5000)
        clock = tester.collect(Clock, "/clock", depth=5000)
        player = _play(
            bag, tmp_path / "play.log", "--rate", str(RATE), "--clock", "50", "--wait-for-subscribers", "20"
        )
        rc = player.wait(60.0)
        log = player.log()
        assert rc == 0, log
        expected_imu = raw_messages(bag, TOPIC_IMU)
        expected_truth = raw_messages(bag, TOPIC_GROUND_TRUTH)
        assert wait_until(
            lambda: len(imu) == len(expected_imu) and len(truth) == len(expected_truth), 10.0
        ), (
            len(imu),
            len(truth),
        )
    finally:
        tester.close()
    # Reliable publisher and subscriber: every message, in order, byte for byte the bag's (but for the
    # alignment padding, which rclpy's serializer leaves uninitialised).
    assert [zero_padding(serialize_message(m)) for m in imu.items] == [raw for _, raw in expected_imu]
    assert [zero_padding(serialize_message(m), 2) for m in truth.items] == [raw for _, raw in expected_truth]
    stamps = [stamp_to_ns(m.header.stamp) for m in imu.items]
    assert stamps == rec.imu_t_ns.tolist()
    # /clock: the playback time, increasing, spanning the bag. Ticks come at 50 per wall second, so
    # their count measures the wall time of the playback: bag time / wall time is the rate.
    bag_s = (expected_truth[-1][0] - expected_imu[0][0]) / 1e9
    ticks = np.array([stamp_to_ns(c.clock) for c in clock.items])
    assert np.all(np.diff(ticks) >= 0)
    assert ticks[0] >= expected_imu[0][0]
    assert ticks[-1] <= expected_truth[-1][0]
    assert ticks[-1] - ticks[0] > 0.9 * bag_s * 1e9
    measured_rate = (ticks[-1] - ticks[0]) / 1e9 / (ticks.shape[0] / 50.0)
    assert measured_rate == pytest.approx(RATE, rel=0.2)
    assert "Played" in log


@pytest.mark.dds
def test_loop_repeats_until_sigint_which_exits_zero(tmp_path: Path, bag: Path, rec: SimRecording) -> None:
    from sensor_msgs.msg import Imu

    tester = RosTester("loop_checker")
    try:
        imu = tester.collect(Imu, TOPIC_IMU, depth=10000)
        n = rec.imu_t_ns.shape[0]
        player = _play(
            bag,
            tmp_path / "loop.log",
            "--rate",
            "20",
            "--loop",
            "--topics",
            TOPIC_IMU,
            "--wait-for-subscribers",
            "20",
        )
        assert wait_until(lambda: len(imu) > 2 * n + 10, 60.0), player.log()
        rc, took_s = player.stop(signal.SIGINT)
        assert rc == 0, player.log()
        assert took_s < 5.0
        time.sleep(0.3)
        stamps = np.array([stamp_to_ns(m.header.stamp) for m in imu.items])
    finally:
        tester.close()
    jumps = np.flatnonzero(np.diff(stamps) < 0)
    assert jumps.shape[0] >= 2  # each new pass starts again at the bag's first stamp
    assert stamps[jumps[0] + 1] == rec.imu_t_ns[0]
    assert "Played" in player.log()
    assert "pass" in player.log()
