"""``deep-speed-ins run`` (both nodes in one process: the pip path) and the ``ros2 launch`` file."""

from __future__ import annotations

import ast
import math
import signal
from functools import partial
from pathlib import Path

import numpy as np
import pytest
from geometry_msgs.msg import TwistWithCovarianceStamped
from nav_msgs.msg import Odometry
from sensor_msgs.msg import Imu
from test_nodes_harness import (
    REPO_ROOT,
    NodeProcess,
    RosTester,
    Status,
    at_least,
    chunks,
    flow,
    imu_msg,
    prime,
    wait_until,
)
from test_nodes_speed import offline_windows, save_small_model

from deep_speed_ins.bags.messages import stamp_to_ns
from deep_speed_ins.commands.run import CONFIG_FILES, config_dir, default_params_files
from deep_speed_ins.sim.simulator import simulate

HOP_NS = 500_000_000


def _speeds_in_reached(want: int, status: Status) -> bool:
    """Every speed received, and all but the last handed to the filter: the EKF node has worked through
    its IMU backlog (on a slow machine it is still behind when the last speed message arrives)."""
    return status.number("speed_messages_in") >= want and status.number("filter_speed_in") >= want - 1


def _run_command(*args: str) -> list[str]:
    import sys

    return [sys.executable, "-m", "deep_speed_ins.cli", "run", *args]


def test_shipped_parameter_files_are_found_shared_first() -> None:
    assert config_dir() == REPO_ROOT / "config"
    assert [p.name for p in default_params_files()] == list(CONFIG_FILES)


@pytest.mark.dds
def test_run_starts_both_nodes_that_talk_and_stops_cleanly(tmp_path: Path) -> None:
    model = save_small_model(tmp_path / "small.safetensors")
    rec = simulate("walk", 12.0, seed=8)
    windows = offline_windows(rec)
    ends = np.array([w.t_end_ns for w in windows], dtype=np.int64)
    proc = NodeProcess(
        _run_command("--model", str(model), "--ros-args", "-p", "diagnostics_period_s:=0.25"),
        tmp_path / "run.log",
    )
    tester = RosTester("run_tester")
    try:
        speeds = tester.collect(TwistWithCovarianceStamped, "speed", depth=500)
        odom = tester.collect(Odometry, "odom", depth=5000)
        pub = tester.publisher(Imu, "imu")
        wait_until(lambda: pub.get_subscription_count() >= 2 or not proc.running, 60.0)
        assert proc.running, proc.log()
        # The nodes are two processes: a speed published before the speed node's publisher matched the
        # EKF's subscription would be lost (the topic is volatile), so wait until it counts both
        # subscribers, the EKF and this tester.
        matched = tester.wait_status(
            "/speed_node: speed inference", lambda s: s.number("speed_subscribers") >= 2, 30.0
        )
        assert matched is not None, proc.log()
        nan3 = [math.nan] * 3
        t0 = int(rec.imu_t_ns[0])
        prime(
            tester,
            {"/speed_node: IMU input": ["imu"], "/ekf_node: IMU input": ["imu"]},
            lambda: pub.publish(imu_msg(t0, nan3, nan3)),
        )
        for start, stop in chunks(rec.imu_t_ns, HOP_NS):
            for i in range(start, stop):
                pub.publish(imu_msg(int(rec.imu_t_ns[i]), rec.gyro_rad_s[i], rec.accel_mps2[i]))
            due = int(np.count_nonzero(ends <= rec.imu_t_ns[stop - 1]))
            flow(partial(at_least, [speeds], due), HOP_NS)
        want = len(windows)
        ekf = tester.wait_status("/ekf_node: filter", partial(_speeds_in_reached, want), 10.0)
        got_speeds = speeds.items
        got_odom = odom.items
    finally:
        tester.close()
    rc, seconds = proc.stop(signal.SIGINT)
    log = proc.log()
    proc.kill()
    assert [stamp_to_ns(m.header.stamp) for m in got_speeds] == ends.tolist(), log
    assert ekf is not None, log  # the EKF received every speed the speed node published
    assert ekf.number("speed_messages_in") == want
    # A speed that reaches the EKF node after the last IMU sample it processed waits for the next IMU
    # sample to be handed to the filter (the pipeline applies a speed after the sample at its window
    # end); after the last sample of the stream that can be the final speed, depending on which arrived
    # first. Every earlier one must be in the filter. (An untrained model's speeds may then be gated.)
    assert want - 1 <= ekf.number("filter_speed_in") <= want
    assert len(got_odom) > 900
    assert got_odom[-1].header.frame_id == "odom"
    assert rc == 0, log
    assert seconds < 2.0, log
    assert "Traceback" not in log


@pytest.mark.dds
def test_run_started_into_a_streaming_bridge_keeps_up(tmp_path: Path) -> None:
    """A phone bridge is usually streaming already when ``run`` starts. Measured before ``run`` started
    two processes: in 2 of 3 such starts the one-process pair published odometry at 14-45 % of the IMU
    rate and stayed behind. Here a 100 Hz ``Imu`` stream on the system clock (+-3 ms stamp jitter) runs
    from 2 s before the start; within 12 s of the start, the odometry must come at the IMU rate (at
    least 90 % over the last 3 s) and the EKF's input must not lag its stamps."""
    import threading
    import time

    tester = RosTester("bridge_tester")
    stop = threading.Event()
    odom_arrivals: list[float] = []
    proc: NodeProcess | None = None
    try:
        tester.node.create_subscription(
            Odometry, "odom", lambda _m: odom_arrivals.append(time.monotonic()), 5000
        )
        pub = tester.publisher(Imu, "imu")
        rng = np.random.default_rng(1)

        def bridge() -> None:
            t_next = time.time_ns()
            while not stop.is_set():
                wait_ns = t_next - time.time_ns()
                if wait_ns > 0:
                    time.sleep(wait_ns / 1e9)
                    continue
                stamp = t_next + int(rng.integers(-3_000_000, 3_000_001))
                accel = [float(v) for v in rng.normal(0.0, 0.02, 3) + np.array([0.0, 0.0, 9.81])]
                pub.publish(imu_msg(stamp, [float(v) for v in rng.normal(0.0, 1e-3, 3)], accel))
                t_next += 10_000_000

        threading.Thread(target=bridge, daemon=True).start()
        time.sleep(2.0)
        proc = NodeProcess(
            _run_command("--ros-args", "-p", "diagnostics_period_s:=0.5"), tmp_path / "run.log"
        )
        started = time.monotonic()

        def keeping_up() -> bool:
            now = time.monotonic()
            recent = sum(1 for t in odom_arrivals[-400:] if t > now - 3.0)
            return now - started > 4.0 and recent >= 270

        caught_up = wait_until(lambda: keeping_up() or not proc.running, 12.0, 0.1)
        assert proc.running, proc.log()
        recent = sum(1 for t in odom_arrivals if t > time.monotonic() - 3.0)
        assert caught_up, f"{recent} odometry messages in the last 3 s (100 Hz input); {proc.log()[-2000:]}"
        status = tester.wait_status("/ekf_node: IMU input", lambda s: True, 5.0)
        assert status is not None
        assert float(status.values["input_backlog_ms"]) < 250.0, status.values
    finally:
        stop.set()
        tester.close()
        if proc is not None:
            rc, _seconds = proc.stop(signal.SIGINT)
            proc.kill()
    assert rc == 0


@pytest.mark.dds
def test_run_refuses_a_missing_model_with_one_line(tmp_path: Path) -> None:
    proc = NodeProcess(_run_command("--model", str(tmp_path / "nope.safetensors")), tmp_path / "bad.log")
    rc = proc.wait(60.0)
    lines = [line for line in proc.log().splitlines() if line.strip()]
    assert rc == 2
    assert len(lines) == 1
    assert lines[0].startswith("deep-speed-ins: error: ")
    assert "nope.safetensors" in lines[0]


def test_launch_file_starts_both_executables_with_the_shipped_config() -> None:
    path = REPO_ROOT / "launch" / "deep_speed_ins_launch.py"
    tree = ast.parse(path.read_text())
    assert any(isinstance(n, ast.FunctionDef) and n.name == "generate_launch_description" for n in tree.body)
    strings = {n.value for n in ast.walk(tree) if isinstance(n, ast.Constant) and isinstance(n.value, str)}
    assert {"speed_node", "ekf_node", "deep_speed_ins.yaml", "speed_node.yaml", "ekf_node.yaml"} <= strings
    for name in ("deep_speed_ins.yaml", "speed_node.yaml", "ekf_node.yaml"):
        assert (REPO_ROOT / "config" / name).is_file()
    setup = (REPO_ROOT / "setup.py").read_text()
    assert "speed_node = deep_speed_ins.nodes.speed_node:main" in setup
    assert "ekf_node = deep_speed_ins.nodes.ekf_node:main" in setup
