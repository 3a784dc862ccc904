"""Fault suite, live load: both nodes as processes, fed a simulated walk by a publisher process.

(a) 100 Hz for LOAD_S with inference running: every IMU message is received (zero drops), one speed per
    0.5 s hop after the first 2 s window, the odometry is finite.
(b) 1 kHz for LOAD_S: every message is accounted for, ``published == received + imu_missing`` exactly in
    each node (also in a third node with a one-message queue, which must overflow), resident memory of
    each node grows by less than 20 MB from the end of a 10 s warm-up to the end, every node is still
    up, the outputs are finite.

Why the accounting is exact. Before the data, the feeder sends NaN primers (rejected by the nodes,
``rejected_total``) all stamped one period before the first data stamp, until both nodes report input;
then the data on a uniform grid, then for a second NaN trailers stamped at the next grid instant. The
nodes' :class:`~deep_speed_ins.nodes.imu_input.MissingCounter` sees one uniform stamp sequence from
the last primer to the first trailer, so a loss anywhere in the data, the first and the last message
included (the last ones can be lost in transit), is an interval of several periods. Hence for each
node ``(messages_in - rejected_total) + imu_missing == published``.

The feeder (this file run as a script, ``python test/test_faults_load.py --rate-hz ...``; also used by
test_faults_signals.py) paces with absolute deadlines (``t0 + k / rate``), never ``sleep(period)``,
so a busy 2-core machine delays messages but does not slow the stream down.

``LOAD_S`` is 30 s in the default suite (``make test``; the two tests take about 40 s each) and 60 s in
``make faults``, which sets ``DEEP_SPEED_INS_LOAD_S=60`` for the table of docs/FAULTS.md. Run inside the
loopback-only namespace: ``scripts/loopback_ns.sh .venv/bin/python -m pytest -q test/test_faults_load.py``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from test_nodes_harness import REPO_ROOT, NodeProcess, RosTester, Status, child_env, node_command, wait_until

from deep_speed_ins.bags.messages import stamp_to_ns
from deep_speed_ins.errors import ModelFileError
from deep_speed_ins.imu.config import ImuStreamConfig
from deep_speed_ins.imu.stream import ImuStream
from deep_speed_ins.speed.model_file import default_model_path

FEEDER = Path(__file__).resolve()
NS = 1_000_000_000
HOP_NS = 500_000_000
WINDOW_NS = 2_000_000_000
DIAGNOSTICS = {"diagnostics_period_s": 0.25, "no_input_timeout_s": 5.0}
WARM_UP_S = 10.0
RSS_GROWTH_LIMIT_MB = 20.0
# Seconds of data in each load test (the RSS check covers LOAD_S - WARM_UP_S of them).
LOAD_S = float(os.environ.get("DEEP_SPEED_INS_LOAD_S", "30"))
if not LOAD_S > WARM_UP_S:
    raise ValueError(f"DEEP_SPEED_INS_LOAD_S must exceed the {WARM_UP_S:g} s warm-up, got {LOAD_S:g}")


# ------------------------------------------------------------------------------------------ the feeder


def walk_on_grid(rate_hz: float, duration_s: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """A simulated walk (starts standing) resampled to ``rate_hz``: gyro ``(n, 3)``, accel ``(n, 3)``."""
    from deep_speed_ins.sim.simulator import simulate

    rec = simulate("walk_stops", duration_s + 1.0, seed=seed)
    n = round(duration_s * rate_hz)
    rel_s = np.arange(n) / rate_hz
    src_s = (rec.imu_t_ns - rec.imu_t_ns[0]) / 1e9
    gyro = np.stack([np.interp(rel_s, src_s, rec.gyro_rad_s[:, k]) for k in range(3)], axis=1)
    accel = np.stack([np.interp(rel_s, src_s, rec.accel_mps2[:, k]) for k in range(3)], axis=1)
    return gyro, accel


def feeder_command(
    rate_hz: float, duration_s: float, start_ns: int, subscribers: int, seed: int = 1
) -> list[str]:
    """The command line of a feeder process (see :func:`_feed`)."""
    return [
        sys.executable,
        str(FEEDER),
        "--rate-hz",
        repr(rate_hz),
        "--duration-s",
        repr(duration_s),
        "--start-ns",
        str(start_ns),
        "--subscribers",
        str(subscribers),
        "--seed",
        str(seed),
    ]


def _feed(args: argparse.Namespace) -> int:
    """Publish NaN primers until a line arrives on stdin, then the walk; print a JSON summary line."""
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from sensor_msgs.msg import Imu

    period_ns = round(NS / args.rate_hz)
    start_ns = int(args.start_ns)
    if start_ns % period_ns:
        raise SystemExit("--start-ns must be a multiple of the period")
    gyro, accel = walk_on_grid(args.rate_hz, args.duration_s, args.seed)
    go = threading.Event()

    def wait_for_go() -> None:
        sys.stdin.readline()
        go.set()

    threading.Thread(target=wait_for_go, daemon=True).start()
    rclpy.init()
    node = rclpy.create_node("imu_feeder")
    pub = node.create_publisher(Imu, "imu", 1000)
    msg = Imu()
    msg.header.frame_id = "phone_imu"
    msg.orientation_covariance[0] = -1.0
    primers = published = trailers = 0
    late_max_s = 0.0
    try:
        while pub.get_subscription_count() < args.subscribers:
            time.sleep(0.02)
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(start_ns - period_ns, NS)
        msg.linear_acceleration.x = math.nan
        while not go.wait(0.02):
            pub.publish(msg)
            primers += 1
        t0 = time.monotonic() + 0.05
        for k in range(gyro.shape[0]):
            deadline = t0 + k / args.rate_hz
            delay = deadline - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                late_max_s = max(late_max_s, -delay)
            msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(start_ns + k * period_ns, NS)
            g, a = gyro[k], accel[k]
            msg.angular_velocity.x, msg.angular_velocity.y, msg.angular_velocity.z = (
                float(g[0]),
                float(g[1]),
                float(g[2]),
            )
            msg.linear_acceleration.x, msg.linear_acceleration.y, msg.linear_acceleration.z = (
                float(a[0]),
                float(a[1]),
                float(a[2]),
            )
            pub.publish(msg)
            published += 1
        wall_s = time.monotonic() - t0
        # Trailers: NaN messages (rejected like the primers) stamped at the next grid instant, for a
        # second. The newest data messages can be lost in transit too, and losses after the last
        # message a node receives are invisible to stamp-gap counting; the first trailer a node
        # receives closes that interval, so the tail is counted like any other loss.
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(start_ns + gyro.shape[0] * period_ns, NS)
        msg.angular_velocity.x = msg.angular_velocity.y = msg.angular_velocity.z = 0.0
        msg.linear_acceleration.x, msg.linear_acceleration.y, msg.linear_acceleration.z = math.nan, 0.0, 0.0
        trailer_end = time.monotonic() + 1.0
        while time.monotonic() < trailer_end:
            pub.publish(msg)
            trailers += 1
            time.sleep(0.02)
        time.sleep(0.5)  # the last best-effort samples are still in flight
    except (KeyboardInterrupt, ExternalShutdownException):
        wall_s = math.nan
    finally:
        node.destroy_node()  # type: ignore[no-untyped-call]
        rclpy.utilities.try_shutdown()
    print(
        json.dumps(
            {
                "published": published,
                "primers": primers,
                "trailers": trailers,
                "late_max_s": late_max_s,
                "wall_s": wall_s,
            }
        ),
        flush=True,
    )
    return 0


def _feeder_main() -> int:
    parser = argparse.ArgumentParser(description="IMU feeder of the live fault-suite tests")
    parser.add_argument("--rate-hz", type=float, required=True)
    parser.add_argument("--duration-s", type=float, required=True)
    parser.add_argument("--start-ns", type=int, required=True)
    parser.add_argument("--subscribers", type=int, default=1)
    parser.add_argument("--seed", type=int, default=1)
    return _feed(parser.parse_args())


# ------------------------------------------------------------------------------------------- the tests


class Feeder:
    """A feeder process: :meth:`go` ends the priming, :meth:`result` waits for its summary."""

    def __init__(self, cmd: list[str], log_path: Path) -> None:
        self._log_path = log_path
        self._log = log_path.open("w")
        self.proc = subprocess.Popen(
            cmd,
            cwd=REPO_ROOT,
            env=child_env(),
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=self._log,
            text=True,
        )

    def go(self) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write("go\n")
        self.proc.stdin.flush()

    def result(self, timeout_s: float) -> dict[str, Any]:
        try:
            out, _ = self.proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.communicate()
            pytest.fail(f"feeder did not finish within {timeout_s} s: {self._log_path.read_text()}")
        assert self.proc.returncode == 0, self._log_path.read_text()
        return dict(json.loads(out.strip().splitlines()[-1]))

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.communicate()
        self._log.close()


def rss_mb(pid: int) -> float:
    """Resident set size of process ``pid`` (``VmRSS`` of ``/proc/PID/status``) in MB."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    raise AssertionError(f"no VmRSS for pid {pid}")


def received_data(status: Status) -> int:
    """IMU data messages a node received: every message but the rejected NaN primers."""
    return int(status.number("messages_in") - status.number("rejected_total"))


def accounted(status: Status) -> int:
    return received_data(status) + int(status.number("imu_missing"))


def expected_window_ends(rate_hz: float, duration_s: float, start_ns: int) -> list[int]:
    """The window ends the stream core produces from the feeder's stamps (its own offline run)."""
    period_ns = round(NS / rate_hz)
    n = round(duration_s * rate_hz)
    t = start_ns + np.arange(n, dtype=np.int64) * period_ns
    stream = ImuStream(ImuStreamConfig())
    stream.push_imu_batch(t, np.zeros((n, 3)), np.tile([0.0, 0.0, 9.81], (n, 1)))
    return [w.t_end_ns for w in stream.pop_windows()]


def grid_start_ns() -> int:
    """A start stamp on the hop grid, about now (the nodes do not care; it reads well in logs)."""
    return (time.time_ns() // HOP_NS + 4) * HOP_NS


@dataclass
class LoadRun:
    rate_hz: float
    start_ns: int
    feeder: dict[str, Any]
    statuses: dict[str, Status]
    speeds: list[Any]
    odom: dict[str, list[Any]]
    rss_warm_mb: dict[str, float]
    rss_end_mb: dict[str, float]
    alive: dict[str, bool]
    exits: dict[str, int]
    logs: dict[str, str]


def shipped_model(tmp: Path) -> Path:
    try:
        return default_model_path()
    except ModelFileError:
        from test_replay_harness import tiny_model

        return tiny_model(tmp / "tiny.safetensors")


def _load_run(tmp: Path, rate_hz: float, duration_s: float, small_queue_node: bool) -> LoadRun:
    tmp.mkdir(parents=True, exist_ok=True)
    from geometry_msgs.msg import TwistWithCovarianceStamped
    from nav_msgs.msg import Odometry

    model = shipped_model(tmp)
    nodes = {
        "speed_node": NodeProcess(
            node_command("deep_speed_ins.nodes.speed_node", {"model_path": str(model), **DIAGNOSTICS}),
            tmp / "speed.log",
        ),
        "ekf_node": NodeProcess(
            node_command("deep_speed_ins.nodes.ekf_node", {"speed_mode": "cnn", **DIAGNOSTICS}),
            tmp / "ekf.log",
        ),
    }
    if small_queue_node:
        # One message of queue: at 1 kHz it overflows whenever the node is a millisecond late.
        nodes["ekf_small_queue"] = NodeProcess(
            node_command(
                "deep_speed_ins.nodes.ekf_node",
                {"speed_mode": "none", "imu_queue_depth": 1, **DIAGNOSTICS},
                {"odom": "odom_small_queue"},
                name="ekf_small_queue",
            ),
            tmp / "ekf_small_queue.log",
        )
    start_ns = grid_start_ns()
    feeder = Feeder(feeder_command(rate_hz, duration_s, start_ns, len(nodes)), tmp / "feeder.log")
    tester = RosTester("load_tester")
    names = {key: f"/{key}: IMU input" for key in nodes}
    try:
        speeds = tester.collect(TwistWithCovarianceStamped, "speed", depth=1000)
        odom = {"ekf_node": tester.collect(Odometry, "odom", depth=20000)}
        if small_queue_node:
            odom["ekf_small_queue"] = tester.collect(Odometry, "odom_small_queue", depth=20000)

        def primed() -> bool:
            found = [tester.latest_status(n) for n in names.values()]
            return all(s is not None and s.number("messages_in") > 0 for s in found) or not all(
                p.running for p in nodes.values()
            )

        assert wait_until(primed, 120.0, 0.05), {k: p.log()[-2000:] for k, p in nodes.items()}
        for key, proc in nodes.items():
            assert proc.running, f"{key} died:\n{proc.log()}"
        feeder.go()
        time.sleep(WARM_UP_S)
        rss_warm = {key: rss_mb(proc.proc.pid) for key, proc in nodes.items()}
        result = feeder.result(duration_s + 120.0)

        def settled() -> bool:
            found = [tester.latest_status(n) for n in names.values()]
            return all(s is not None and accounted(s) >= result["published"] for s in found)

        wait_until(settled, 30.0, 0.1)
        time.sleep(1.0)  # the last speeds and odometry are in flight
        statuses = {}
        for key, name in names.items():
            status = tester.latest_status(name)
            assert status is not None, f"no diagnostics from {key}"
            statuses[key] = status
        rss_end = {key: rss_mb(proc.proc.pid) for key, proc in nodes.items()}
        alive = {key: proc.running for key, proc in nodes.items()}
        got_speeds = speeds.items
        got_odom = {key: c.items for key, c in odom.items()}
    finally:
        tester.close()
        feeder.kill()
    exits = {key: proc.stop()[0] for key, proc in nodes.items()}
    logs = {key: proc.log() for key, proc in nodes.items()}
    for proc in nodes.values():
        proc.kill()
    return LoadRun(
        rate_hz, start_ns, result, statuses, got_speeds, got_odom, rss_warm, rss_end, alive, exits, logs
    )


def _odometry_is_finite(msgs: list[Any]) -> bool:
    rows = [
        (
            m.pose.pose.position.x,
            m.pose.pose.position.y,
            m.pose.pose.position.z,
            m.pose.pose.orientation.w,
            m.twist.twist.linear.x,
            *m.pose.covariance,
        )
        for m in msgs
    ]
    return bool(rows) and bool(np.all(np.isfinite(np.array(rows))))


def _summary(run: LoadRun) -> dict[str, dict[str, Any]]:
    keys = (
        "messages_in",
        "rejected_total",
        "rejected_non_finite",
        "rejected_duplicate",
        "rejected_out_of_order",
        "imu_missing",
        "imu_pauses",
        "dds_messages_lost",
        "input_period_ms",
        "gaps",
    )
    out: dict[str, dict[str, Any]] = {
        key: {k: s.values.get(k) for k in keys} for key, s in run.statuses.items()
    }
    out["feeder"] = run.feeder
    out["rss_mb"] = {"warm": run.rss_warm_mb, "end": run.rss_end_mb}
    return out


@pytest.mark.dds
@pytest.mark.faults
def test_100_hz_load_with_inference_drops_nothing(tmp_path: Path, fault_record: Any) -> None:
    duration_s = LOAD_S
    # One run, no repeat: the bursty losses late in a full suite (ekf_node missing thousands of
    # messages with its queue never full and no DDS loss) were rclpy's MultiThreadedExecutor starving
    # the intake; the nodes spin a SingleThreadedExecutor now (nodes/node_main.py).
    run = _load_run(tmp_path / "run", 100.0, duration_s, small_queue_node=False)
    summary = _summary(run)
    print(summary)
    published = int(run.feeder["published"])
    assert published == round(duration_s * 100.0)
    for status in run.statuses.values():
        assert received_data(status) == published, summary  # zero drops
        assert status.number("imu_missing") == 0, summary
        assert status.number("dds_messages_lost") == 0, summary
    ends = expected_window_ends(100.0, duration_s, run.start_ns)
    # One per 0.5 s hop after the first 2 s window: the last stamp is start + duration - 10 ms.
    assert ends[0] == run.start_ns + WINDOW_NS
    assert len(ends) == int((duration_s - 0.01 - 2.0) // 0.5) + 1
    assert np.all(np.diff(ends) == HOP_NS)
    assert [stamp_to_ns(m.header.stamp) for m in run.speeds] == ends, summary
    assert all(math.isfinite(m.twist.twist.linear.x) and m.twist.covariance[0] > 0 for m in run.speeds)
    odom = run.odom["ekf_node"]
    assert len(odom) > 0.9 * published, summary  # one per grid sample after the initialisation
    assert _odometry_is_finite(odom)
    assert all(run.alive.values()), run.logs
    assert run.exits == {"speed_node": 0, "ekf_node": 0}, run.logs
    fault_record(
        "live load",
        f"100 Hz IMU for {duration_s:g} s into both nodes with inference running",
        published * len(run.statuses),
        "every message received by both nodes (imu_missing 0), one speed per 0.5 s hop, odometry finite",
    )


@pytest.mark.dds
@pytest.mark.faults
def test_1_khz_load_counts_every_drop_and_memory_stays_flat(tmp_path: Path, fault_record: Any) -> None:
    duration_s = LOAD_S
    # One run, no repeat (see the 100 Hz test: the node that stopped receiving for its last ~30 s was
    # the MultiThreadedExecutor's starvation).
    run = _load_run(tmp_path / "run", 1000.0, duration_s, small_queue_node=True)
    summary = _summary(run)
    print(summary)
    published = int(run.feeder["published"])
    assert published == round(duration_s * 1000.0)
    for key, status in run.statuses.items():
        assert accounted(status) == published, (key, summary)  # published == received + counted drops
        assert abs(status.number("input_period_ms") - 1.0) < 0.01, summary
    assert all(run.alive.values()), run.logs
    assert set(run.exits.values()) == {0}, run.logs
    for key in run.rss_end_mb:
        growth = run.rss_end_mb[key] - run.rss_warm_mb[key]
        assert growth < RSS_GROWTH_LIMIT_MB, (key, summary)
    # On a loaded 2-core machine the nodes' intake falls far behind 1 kHz (measured: 30-60 % of the
    # messages received); windows restart at the gaps, so only some hops have a speed.
    assert len(run.speeds) > 0, summary
    assert all(math.isfinite(m.twist.twist.linear.x) for m in run.speeds)
    for key, odom in run.odom.items():
        assert _odometry_is_finite(odom), key
    dropped = {key: int(s.number("imu_missing")) for key, s in run.statuses.items()}
    fault_record(
        "live load",
        f"1 kHz IMU for {duration_s:g} s (10x the model rate) into both nodes",
        published * 2,
        f"both nodes stay up, RSS growth < {RSS_GROWTH_LIMIT_MB:g} MB after a {WARM_UP_S:g} s warm-up, "
        "outputs finite, every drop counted: published == received + imu_missing exactly",
    )
    print(f"drops counted (imu_missing): {dropped}")
    assert dropped["ekf_small_queue"] > 0, summary  # a one-message queue at 1 kHz overflows
    fault_record(
        "live load",
        "IMU queue overflow (1 kHz into a node with a one-message queue)",
        dropped["ekf_small_queue"],
        "no crash; each message the queue overwrote counted in imu_missing (published == received + "
        "imu_missing); DDS's message_lost event stays 0 for such drops",
    )


if __name__ == "__main__":
    raise SystemExit(_feeder_main())
