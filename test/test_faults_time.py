"""Fault suite (issue #8): time jumps. A looped bag (the stamps jump back each lap, as ``play --loop``
and ``ros2 bag play -l`` under ``use_sim_time`` give) must reset cleanly: the next lap's output equals
the first lap's, the reset is counted once per lap. A forward jump is a gap: counted, covariance
grows, nothing interpolated across it. Offline through ``replay`` and live through both nodes.
"""

from __future__ import annotations

import itertools
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from support.fault_injection import expected_grid
from test_replay_harness import walk, write_looped_bag

from deep_speed_ins.bags.codec import encode_imu_batch
from deep_speed_ins.bags.messages import MSGTYPE_IMU, TOPIC_IMU
from deep_speed_ins.bags.reader import OdometryArrays, SpeedArrays, read_odometry, read_speed
from deep_speed_ins.bags.writer import BagWriter
from deep_speed_ins.pipeline.config import NODE_STREAM_DEFAULTS
from deep_speed_ins.replay.bag_replay import replay_bag
from deep_speed_ins.replay.options import ReplayOptions

S = 1_000_000_000
LAPS = 3
JUMP_S = 5.0


def odometry_arrays(msgs: list[Any]) -> OdometryArrays:
    """Received ``nav_msgs/Odometry`` messages as arrays (copied from test_nodes_bag_replay)."""
    from deep_speed_ins.bags.messages import stamp_to_ns

    n = len(msgs)
    t = np.array([stamp_to_ns(m.header.stamp) for m in msgs], dtype=np.int64)
    pose = [m.pose.pose for m in msgs]
    p = np.array([[q.position.x, q.position.y, q.position.z] for q in pose]).reshape(n, 3)
    q = np.array([[q.orientation.w, q.orientation.x, q.orientation.y, q.orientation.z] for q in pose])
    tw = [m.twist.twist for m in msgs]
    v = np.array([[w.linear.x, w.linear.y, w.linear.z] for w in tw]).reshape(n, 3)
    w = np.array([[w.angular.x, w.angular.y, w.angular.z] for w in tw]).reshape(n, 3)
    pc = np.array([np.asarray(m.pose.covariance).reshape(6, 6) for m in msgs]).reshape(n, 6, 6)
    tc = np.array([np.asarray(m.twist.covariance).reshape(6, 6) for m in msgs]).reshape(n, 6, 6)
    frame = msgs[0].header.frame_id if msgs else ""
    child = msgs[0].child_frame_id if msgs else ""
    return OdometryArrays(t, p, q.reshape(n, 4), v, w, pc, tc, frame, child)


def speed_arrays(msgs: list[Any]) -> SpeedArrays:
    """Received speed messages as arrays (copied from test_nodes_bag_replay)."""
    from deep_speed_ins.bags.messages import stamp_to_ns

    n = len(msgs)
    t = np.array([stamp_to_ns(m.header.stamp) for m in msgs], dtype=np.int64)
    lin = np.array([[m.twist.twist.linear.x, m.twist.twist.linear.y, m.twist.twist.linear.z] for m in msgs])
    cov = np.array([np.asarray(m.twist.covariance) for m in msgs]).reshape(n, 36)
    lin = lin.reshape(n, 3)
    frame = msgs[0].header.frame_id if msgs else ""
    return SpeedArrays(t, lin[:, 0], cov[:, 0], lin[:, 1], cov[:, 7], lin[:, 2], cov[:, 14], frame)


def laps_of(t_ns: np.ndarray) -> list[slice]:
    """Index ranges between backward jumps of ``t_ns``."""
    back = np.flatnonzero(np.diff(t_ns) < 0) + 1
    bounds = [0, *back.tolist(), t_ns.shape[0]]
    return [slice(a, b) for a, b in itertools.pairwise(bounds)]


def assert_laps_equal_odometry(odom: OdometryArrays, laps: list[slice]) -> None:
    first = laps[0]
    for lap in laps[1:]:
        np.testing.assert_array_equal(odom.t_ns[lap], odom.t_ns[first])
        for name in (
            "position_m",
            "orientation_wxyz",
            "velocity_body_mps",
            "pose_covariance",
            "twist_covariance",
        ):
            np.testing.assert_allclose(
                getattr(odom, name)[lap], getattr(odom, name)[first], rtol=0, atol=1e-12
            )


def assert_laps_equal_speeds(speeds: SpeedArrays, laps: list[slice], rtol: float) -> None:
    first = laps[0]
    for lap in laps[1:]:
        np.testing.assert_array_equal(speeds.t_ns[lap], speeds.t_ns[first])
        np.testing.assert_allclose(speeds.speed_mps[lap], speeds.speed_mps[first], rtol=rtol, atol=1e-7)
        np.testing.assert_allclose(
            speeds.variance_mps2[lap], speeds.variance_mps2[first], rtol=rtol, atol=1e-9
        )


@pytest.mark.faults
def test_looped_bag_in_replay_resets_once_per_lap_with_no_stale_state(
    tmp_path: Path, fault_record: Any
) -> None:
    rec = walk(12.0, seed=5)
    bag = write_looped_bag(tmp_path / "looped", rec, passes=LAPS)
    summary = replay_bag(bag, tmp_path / "out", ReplayOptions(speed_mode="cnn"))
    assert summary.complete
    c = summary.counters
    assert c["time_resets"] == LAPS - 1
    assert c["stream_time_resets"] == c["speed_pipeline_stream_time_resets"] == LAPS - 1
    assert c["ekf_resets"] == LAPS - 1
    assert c["non_finite_resets"] == 0
    assert c["speeds_dropped_stale"] == 0  # the replay holds each speed in its own epoch
    odom, speeds = read_odometry(tmp_path / "out"), read_speed(tmp_path / "out")
    laps = laps_of(odom.t_ns)
    assert len(laps) == LAPS
    assert laps[0].stop > 900
    assert_laps_equal_odometry(odom, laps)
    speed_laps = laps_of(speeds.t_ns)
    assert len(speed_laps) == LAPS
    assert speed_laps[0].stop >= 20
    assert_laps_equal_speeds(speeds, speed_laps, rtol=0.0)  # the same batches: bit for bit
    fault_record(
        "time",
        "backward jump: looped bag (replay)",
        LAPS - 1,
        "reset counted once per lap; every lap's /odom and /speed equal the first lap's",
    )


def write_jump_bag(path: Path, t_ns: np.ndarray, gyro: np.ndarray, accel: np.ndarray) -> None:
    with BagWriter(path) as writer:
        writer.write_raw([(TOPIC_IMU, MSGTYPE_IMU, t_ns, encode_imu_batch(t_ns, gyro, accel))])


@pytest.mark.faults
def test_forward_jump_in_replay_is_a_gap(tmp_path: Path, fault_record: Any) -> None:
    rec = walk(20.0, seed=6)
    t = rec.imu_t_ns.copy()
    t0 = int(t[0])
    later = t > t0 + 9 * S
    t[later] += round(JUMP_S * S)  # the clock jumps 5 s forward at 9 s; no sample is lost
    a, b = int(t[~later][-1]), int(t[later][0])
    write_jump_bag(tmp_path / "jump", t, rec.gyro_rad_s, rec.accel_mps2)
    summary = replay_bag(tmp_path / "jump", tmp_path / "out", ReplayOptions(speed_mode="cnn"))
    c = summary.counters
    _, lost, gaps = expected_grid(t, NODE_STREAM_DEFAULTS)
    assert gaps == 1
    assert lost >= 490
    assert c["stream_gaps"] == c["speed_pipeline_stream_gaps"] == 1
    assert c["stream_grid_lost"] == lost
    assert c["ekf_gaps"] == 1
    assert c["time_resets"] == 0
    odom, speeds = read_odometry(tmp_path / "out"), read_speed(tmp_path / "out")
    assert not bool(np.any((odom.t_ns > a) & (odom.t_ns < b))), "odometry inside the jump"
    spans = (speeds.t_ns - 2 * S < b) & (speeds.t_ns > a)
    assert not bool(spans.any()), "a speed window spans the jump"
    assert bool(np.any(speeds.t_ns > b))  # windows restart after it
    i_before = int(np.searchsorted(odom.t_ns, a, side="right")) - 1
    i_after = int(np.searchsorted(odom.t_ns, b, side="left"))
    pos = np.trace(odom.pose_covariance[:, :3, :3], axis1=1, axis2=2)
    vel = np.trace(odom.twist_covariance[:, :3, :3], axis1=1, axis2=2)
    assert pos[i_after] > pos[i_before]
    assert vel[i_after] > 10.0 * vel[i_before]
    assert np.all(np.isfinite(odom.position_m))
    fault_record(
        "time",
        "forward jump of 5 s (replay)",
        1,
        "a gap: counted (gaps, grid_lost exact), no output or speed window across it, covariance grows",
    )


# ------------------------------------------------------------------------------------------- nodes


@pytest.mark.faults
@pytest.mark.dds
def test_looped_bag_into_both_nodes_under_sim_time(tmp_path: Path, fault_record: Any) -> None:
    """``play --loop --clock`` into speed_node and ekf_node (``use_sim_time``; the filter in
    ``speed_mode`` constant, so its output does not depend on when speeds arrive): the second lap's
    odometry equals the first lap's to 1e-9, the speeds to float32 rounding of the batching (the node
    batches what it finds queued), and each node counts one reset per lap."""
    from geometry_msgs.msg import TwistWithCovarianceStamped
    from nav_msgs.msg import Odometry
    from sensor_msgs.msg import Imu
    from test_nodes_harness import NodeProcess, RosTester, node_command, wait_until

    rec = walk(8.0, seed=9)
    bag = tmp_path / "lap"
    write_looped_bag(bag, rec, passes=1)
    offline = replay_bag(bag, tmp_path / "offline", ReplayOptions(speed_mode="constant"))
    rows_per_lap = int(offline.counters["odometry_out"])
    params = {"use_sim_time": True, "imu_queue_depth": 2000, "diagnostics_period_s": 0.25}
    nodes = {
        "speed": NodeProcess(node_command("deep_speed_ins.nodes.speed_node", params), tmp_path / "speed.log"),
        "ekf": NodeProcess(
            node_command("deep_speed_ins.nodes.ekf_node", {**params, "speed_mode": "constant"}),
            tmp_path / "ekf.log",
        ),
    }
    tester = RosTester("loop_recorder")
    player: NodeProcess | None = None
    try:
        odom = tester.collect(Odometry, "/odom", depth=20000)
        speed = tester.collect(TwistWithCovarianceStamped, "/speed", depth=2000)
        primer_pub = tester.publisher(Imu, "/imu")
        ready = wait_until(
            lambda: (
                (tester.node.count_subscribers("/imu") >= 2 and tester.node.count_publishers("/odom") >= 1)
                or not all(n.running for n in nodes.values())
            ),
            90.0,
        )
        assert ready, {k: n.log() for k, n in nodes.items()}
        nan_imu = Imu()
        nan_imu.header.stamp.sec = int(rec.imu_t_ns[0] // S) - 10
        nan_imu.linear_acceleration.x = math.nan

        def primed() -> bool:
            primer_pub.publish(nan_imu)
            statuses = [tester.latest_status(f"/{n}: IMU input") for n in ("speed_node", "ekf_node")]
            return all(s is not None and s.number("messages_in") > 0 for s in statuses)

        assert wait_until(primed, 30.0, 0.05), "no IMU primer reached the nodes"
        cmd = [sys.executable, "-m", "deep_speed_ins.cli", "play", str(bag), "--loop", "--clock", "100"]
        # Both nodes must have matched /imu before the first message (play waits for one by default).
        waits = ["--wait-for-subscribers", "20", "--subscribers", "2", "--delay", "2.0"]
        player = NodeProcess([*cmd, *waits], tmp_path / "play.log")

        def two_laps() -> bool:
            t = np.array([m.header.stamp.sec * S + m.header.stamp.nanosec for m in odom.items[-5:]])
            return len(odom) > 2 * rows_per_lap and bool(t.size) and int(t[-1]) > int(rec.imu_t_ns[0]) + 3 * S

        assert wait_until(two_laps, 60.0, 0.1), f"{len(odom)} odometry rows; player:\n{player.log()}"
        player.kill()
        status = {n: tester.latest_status(f"/{n}: IMU input") for n in ("speed_node", "ekf_node")}
        filt = tester.latest_status("/ekf_node: filter")
        live_odom, live_speed = odometry_arrays(odom.items), speed_arrays(speed.items)
        for name, node in nodes.items():
            assert node.running, f"{name} died:\n{node.log()}"
    finally:
        tester.close()
        if player is not None:
            player.kill()
    exits = {name: node.stop()[0] for name, node in nodes.items()}
    assert exits == {"speed": 0, "ekf": 0}
    laps = laps_of(live_odom.t_ns)
    assert len(laps) >= 2
    assert laps[0].stop - laps[0].start == rows_per_lap  # nothing lost in the first lap
    full = [laps[0], slice(laps[1].start, laps[1].start + rows_per_lap)]
    assert_laps_equal_odometry(live_odom, full)
    np.testing.assert_array_equal(live_odom.t_ns[laps[0]], read_odometry(tmp_path / "offline").t_ns)
    speed_laps = laps_of(live_speed.t_ns)
    n_first = speed_laps[0].stop
    assert len(speed_laps) >= 2
    # The last windows of a lap can be discarded by the reset when the jump reaches the speed node
    # before their inference ran (seen once: 11 of 13); every speed that is published must equal the
    # first lap's at the same offset.
    n_second = min(speed_laps[1].stop - speed_laps[1].start, n_first)
    assert n_second >= n_first - 2
    assert_laps_equal_speeds(live_speed, [slice(0, n_second), slice(n_first, n_first + n_second)], rtol=1e-5)
    resets_seen = len(laps) - 1
    for name in ("speed_node", "ekf_node"):
        st = status[name]
        assert st is not None
        assert int(st.number("time_resets")) in (resets_seen, resets_seen + 1)  # a lap may just have begun
    assert filt is not None
    assert int(filt.number("time_resets")) in (resets_seen, resets_seen + 1)
    fault_record(
        "time",
        "backward jump: looped bag under use_sim_time (nodes)",
        resets_seen,
        "reset counted once per lap in both nodes; the next lap's odometry and speeds equal the first's",
    )
