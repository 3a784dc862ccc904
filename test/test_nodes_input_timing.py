"""The IMU-input diagnostics tell the truth about timing (issue #14): a node taken in on time says OK; a
stream that arrives behind its stamps (a backlog: here the publisher sends each message 0.6 s after its
stamp) is a WARN within about a second (a node that starts behind on a loaded machine says so too,
until it has caught up: measured 1.5 s behind once during a full suite run), with the backlog in
``input_backlog_ms``; the stamp-based ``input_age`` and ``odom_latency`` are reported. Real ekf_node
process, loopback DDS, system clock."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
from test_nodes_harness import NodeProcess, RosTester, imu_msg, node_command, prime, wait_until

EKF_NODE = "deep_speed_ins.nodes.ekf_node"
PERIOD_NS = 10_000_000
STILL_ACCEL = (0.0, 0.0, 9.81)


@pytest.mark.dds
def test_a_backlog_is_a_warn_within_a_second(tmp_path: Path) -> None:
    from sensor_msgs.msg import Imu

    params = {"speed_mode": "none", "diagnostics_period_s": 0.25, "no_input_timeout_s": 2.0}
    node = NodeProcess(node_command(EKF_NODE, params), tmp_path / "ekf.log")
    tester = RosTester("timing_tester")
    try:
        pub = tester.publisher(Imu, "/imu")
        assert wait_until(lambda: pub.get_subscription_count() > 0 or not node.running, 60.0), node.log()
        nan = imu_msg(time.time_ns() - 60 * 1_000_000_000, (0.0, 0.0, 0.0), (float("nan"), 0.0, 9.81))
        prime(tester, {"/ekf_node: IMU input": ["imu"]}, lambda: pub.publish(nan))
        rng = np.random.default_rng(0)

        next_stamp = [(time.time_ns() // PERIOD_NS + 1) * PERIOD_NS]

        def stream(seconds: float, lag_ns: int) -> None:
            """Standing-still IMU at 100 Hz on the system clock, stamps continuing on the 10 ms grid,
            each message sent ``lag_ns`` after its stamp."""
            end = next_stamp[0] + round(seconds * 1e9)
            while next_stamp[0] < end:
                stamp = next_stamp[0]
                wait_ns = stamp + lag_ns - time.time_ns()
                if wait_ns > 0:
                    time.sleep(wait_ns / 1e9)
                gyro = rng.normal(0.0, 1e-3, 3).tolist()
                accel = (np.array(STILL_ACCEL) + rng.normal(0.0, 0.01, 3)).tolist()
                pub.publish(imu_msg(stamp, gyro, accel))
                next_stamp[0] = stamp + PERIOD_NS

        # On time: the node may start behind (a loaded machine, the first samples); it must catch up.
        # At least 3 s: the filter initialises after a still second and then publishes odometry.
        ok = None
        begin = time.monotonic()
        while time.monotonic() < begin + 20.0:
            stream(0.5, 0)
            ok = tester.latest_status("/ekf_node: IMU input")
            caught_up = ok is not None and ok.level == 0 and float(ok.values["input_backlog_ms"]) < 100.0
            if caught_up and time.monotonic() > begin + 3.0:
                break
        assert ok is not None
        assert ok.level == 0, (ok.message, ok.values)
        assert float(ok.values["input_backlog_ms"]) < 100.0, ok.values
        assert 90.0 < float(ok.values["expected_rate_hz"]) < 110.0, ok.values
        assert float(ok.values["input_age_p50_ms"]) < 100.0, ok.values
        filt = tester.latest_status("/ekf_node: filter")
        assert filt is not None
        assert 0.0 <= float(filt.values["odom_latency_p50_ms"]) < 100.0, filt.values
        sent_at = time.monotonic()
        stream(1.5, 600_000_000)
        warned = [
            s for s in tester.statuses("/ekf_node: IMU input") if s.level == 1 and "behind" in s.message
        ]
        assert warned, [s.message for s in tester.statuses("/ekf_node: IMU input")[-8:]]
        first_warn = warned[0]
        assert 450.0 < float(first_warn.values["input_backlog_ms"]) < 900.0, first_warn.values
        assert time.monotonic() - sent_at < 3.0
    finally:
        tester.close()
        node.kill()
