"""Fault suite, signals: SIGINT and SIGTERM to nodes that are processing, and Ctrl-C to a replay.

* Two speed_node / ekf_node pairs run as processes on one 100 Hz IMU stream (the feeder of
  test_faults_load.py); while IMU keeps arriving and each node is producing output, each node gets
  SIGINT or SIGTERM (both signals, both node kinds): exit status 0 within 2 s, no traceback. The same
  signals after the input stopped are checked in test_nodes_speed.py / test_nodes_ekf.py, Ctrl-C of
  ``deep-speed-ins run`` in test_nodes_run.py.
* ``deep-speed-ins replay`` as a subprocess, SIGINT part-way through a 5 min simulated bag: exit status
  130 (documented: ``deep_speed_ins.commands.replay.EXIT_INTERRUPTED``) with one error line, and the
  output bag is finalised (it opens), holds a contiguous prefix of the odometry and speeds, and every
  message in it is complete (decodes, finite, on the grid). test_replay.py checks the same in-process
  with an injected KeyboardInterrupt.

Run inside the loopback-only namespace: ``scripts/loopback_ns.sh .venv/bin/python -m pytest -q
test/test_faults_signals.py``.
"""

from __future__ import annotations

import signal
import subprocess
import sys
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from test_faults_load import DIAGNOSTICS, Feeder, feeder_command, grid_start_ns, shipped_model
from test_nodes_harness import (
    REPO_ROOT,
    Collector,
    NodeProcess,
    RosTester,
    child_env,
    node_command,
    wait_until,
)
from test_replay_harness import walk, write_imu_bag

from deep_speed_ins.bags.reader import read_odometry, read_speed
from deep_speed_ins.commands.replay import EXIT_INTERRUPTED

PERIOD_NS = 10_000_000
HOP_NS = 500_000_000


def _reached(collector: Collector, count: int) -> bool:
    return len(collector) >= count


@pytest.mark.dds
@pytest.mark.faults
def test_sigint_and_sigterm_while_processing_exit_zero_within_2_s(tmp_path: Path, fault_record: Any) -> None:
    from geometry_msgs.msg import TwistWithCovarianceStamped
    from nav_msgs.msg import Odometry

    model = shipped_model(tmp_path)
    nodes: dict[str, NodeProcess] = {}
    for pair in ("a", "b"):
        nodes[f"speed_{pair}"] = NodeProcess(
            node_command(
                "deep_speed_ins.nodes.speed_node",
                {"model_path": str(model), **DIAGNOSTICS},
                {"speed": f"speed_{pair}"},
                name=f"speed_{pair}",
            ),
            tmp_path / f"speed_{pair}.log",
        )
        nodes[f"ekf_{pair}"] = NodeProcess(
            node_command(
                "deep_speed_ins.nodes.ekf_node",
                {"speed_mode": "cnn", **DIAGNOSTICS},
                {"speed": f"speed_{pair}", "odom": f"odom_{pair}"},
                name=f"ekf_{pair}",
            ),
            tmp_path / f"ekf_{pair}.log",
        )
    # Longer than the test: the input is still flowing when the last node is signalled.
    feeder = Feeder(feeder_command(100.0, 300.0, grid_start_ns(), len(nodes)), tmp_path / "feeder.log")
    tester = RosTester("signal_tester")
    outputs: dict[str, Collector] = {}
    plan = {
        "ekf_a": signal.SIGTERM,
        "speed_a": signal.SIGINT,
        "ekf_b": signal.SIGINT,
        "speed_b": signal.SIGTERM,
    }
    exits: dict[str, tuple[int, float]] = {}
    try:
        for pair in ("a", "b"):
            outputs[f"speed_{pair}"] = tester.collect(TwistWithCovarianceStamped, f"speed_{pair}", depth=1000)
            outputs[f"ekf_{pair}"] = tester.collect(Odometry, f"odom_{pair}", depth=20000)

        def primed() -> bool:
            found = [tester.latest_status(f"/{key}: IMU input") for key in nodes]
            return all(s is not None and s.number("messages_in") > 0 for s in found) or not all(
                p.running for p in nodes.values()
            )

        assert wait_until(primed, 120.0, 0.05), {k: p.log()[-2000:] for k, p in nodes.items()}
        for key, proc in nodes.items():
            assert proc.running, f"{key} died:\n{proc.log()}"
        feeder.go()
        assert wait_until(lambda: all(len(c) >= 3 for c in outputs.values()), 60.0), {
            k: len(c) for k, c in outputs.items()
        }
        for key, sig in plan.items():
            # Processing: a new output (a speed, or 10 odometry rows) arrives, then the signal at once.
            want = len(outputs[key]) + (1 if key.startswith("speed") else 10)
            grown = wait_until(partial(_reached, outputs[key], want), 10.0)
            assert grown, f"{key} stopped producing output before its signal"
            assert feeder.proc.poll() is None  # the IMU input is still flowing
            exits[key] = nodes[key].stop(sig)
    finally:
        tester.close()
        feeder.kill()
        logs = {key: proc.log() for key, proc in nodes.items()}
        for proc in nodes.values():
            proc.kill()
    for key, (rc, seconds) in exits.items():
        assert rc == 0, logs[key]
        assert seconds < 2.0, f"{key} took {seconds:.2f} s to exit"
        assert "Traceback" not in logs[key]
        # No callback queued before the signal runs on the destroyed node (node_main drops them).
        assert "was never retrieved" not in logs[key], logs[key]
    print({key: f"rc {rc}, {seconds:.2f} s" for key, (rc, seconds) in exits.items()})
    for sig in (signal.SIGINT, signal.SIGTERM):
        for kind in ("speed_node", "ekf_node"):
            cases = sum(1 for key, s in plan.items() if s == sig and key.startswith(kind.split("_")[0]))
            fault_record(
                "signals",
                f"{sig.name} to {kind} while it is processing IMU input",
                cases,
                "exit status 0 within 2 s, no traceback",
            )


def test_replay_interrupted_mid_way_leaves_a_valid_finalised_bag(tmp_path: Path, fault_record: Any) -> None:
    # Long enough that the replay is still running well after its first megabyte (at 300 s it once
    # finished between that check and the signal on a loaded machine).
    duration_s = 900.0
    rec = walk(duration_s, seed=21)
    bag = write_imu_bag(tmp_path / "long", rec)
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "deep_speed_ins.cli", "replay", str(bag), "--out", str(out)]
    proc = subprocess.Popen(
        [*cmd, "--chunk-messages", "512"],
        cwd=REPO_ROOT,
        env=child_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )

    def written_bytes() -> int:
        # rosbags creates out/out.mcap and the writer renames it to out/out_0.mcap at once: a file the
        # glob saw may be gone by the time it is measured.
        total = 0
        for f in out.glob("*.mcap") if out.is_dir() else ():
            try:
                total += f.stat().st_size
            except FileNotFoundError:
                continue
        return total

    try:
        # Mid-way: the writer has flushed some output (its chunks are about 1 MB), the process still runs.
        started = wait_until(lambda: written_bytes() > 1_000_000 or proc.poll() is not None, 120.0, 0.002)
        assert started, "replay wrote nothing within 120 s"
        assert proc.poll() is None, "the replay finished before it could be interrupted"
        sent_at_bytes = written_bytes()
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=60.0)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert proc.returncode == EXIT_INTERRUPTED, stderr
    assert len(lines) == 1, stderr
    assert lines[0].startswith("deep-speed-ins: error: interrupted"), stderr
    assert "INTERRUPTED" in stdout
    # Finalised: the bag opens and reads to the end (metadata, index and every message complete).
    odom = read_odometry(out)
    speed = read_speed(out)
    full_rows = duration_s * 100
    n = odom.t_ns.shape[0]
    print(f"interrupted at {sent_at_bytes} bytes written: {n} odometry rows, {speed.t_ns.shape[0]} speeds")
    assert 100 < n < 0.95 * full_rows  # part-way, with a real part of the output in the bag
    assert np.all(np.diff(odom.t_ns) == PERIOD_NS)  # a contiguous prefix: nothing lost in between
    for arr in (odom.position_m, odom.orientation_wxyz, odom.velocity_body_mps, odom.pose_covariance):
        assert np.all(np.isfinite(arr))
    np.testing.assert_allclose(np.linalg.norm(odom.orientation_wxyz, axis=1), 1.0, atol=1e-9)
    assert speed.t_ns.shape[0] > 0
    assert np.all(np.diff(speed.t_ns) == HOP_NS)
    assert np.all(speed.t_ns % HOP_NS == 0)
    assert np.all(np.isfinite(speed.speed_mps))
    assert np.all(speed.variance_mps2 > 0)
    assert speed.t_ns[-1] <= odom.t_ns[-1] + HOP_NS  # the speeds of what was replayed, no further
    fault_record(
        "signals",
        "SIGINT to deep-speed-ins replay part-way through a bag",
        1,
        f"exit {EXIT_INTERRUPTED} with one error line; the output bag is finalised and holds a contiguous, "
        "complete prefix of /odom and /speed",
    )
