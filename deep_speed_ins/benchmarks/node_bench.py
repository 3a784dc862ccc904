"""Node latencies, intake limit and memory, measured through DDS (not a test; never fails on timing).

``run()`` starts ``speed_node`` and ``ekf_node`` as processes and an in-process publisher node, all in
the loopback-only network namespace (``make bench`` arranges it; refused elsewhere):

1. **Latency** (``WARMUP_S`` then ``LATENCY_S`` of a simulated walk in real time at 100 Hz): each IMU
   sample is published at the wall time of its header stamp (a 10 ms grid instant), so ``odom`` latency
   is receive time - odom stamp (intake, resampling, EKF, publish, DDS) and ``speed`` latency is receive
   time - window end (plus inference): p50 / p99 / max over the ``LATENCY_S`` after the warm-up, and the
   warm-up second (the filter's first second after it initialised) separately (``*_first_s_*``). Per
   stage, from the nodes' own diagnostics (stamp-based, each report over the last 512 messages; the
   median of the reports' p50, the largest p99 and max; only reports received once their 512-message
   window lies inside the measured ``LATENCY_S``, so none reaches back into the start-up):
   ``ekf_input_age_*`` (stamp -> ekf_node has the message), ``ekf_odom_publish_*`` (stamp -> odometry
   published), ``ekf_processing_*`` (message arrival -> published), ``speed_input_age_*``,
   ``speed_publish_*`` (window end -> speed published).
2. **Intake limit**: the same walk resampled to each rate of ``RATES_HZ`` for ``RATE_S`` each, in real
   time; a rate passes when both nodes' diagnostics count every message sent. The highest passing
   rate is ``max_imu_rate_hz_no_drop`` (0 if none); at the first failing rate
   (``intake_failing_rate_hz``) the fraction of the messages each node took in is reported.
3. **Memory**: resident set size of each node process (``/proc/<pid>/status``) after the latency run
   at 100 Hz (``*_rss_mb_after_100hz``) and at the end, after the highest intake step
   (``*_rss_mb``: DDS history and buffers grow with the rate), and at the end its parts:
   ``*_rss_anon_mb`` (the process's own heap, not shared), ``*_rss_file_mb`` (pages of shared
   libraries and mapped files, shared with every process that maps the same files and reclaimable)
   and ``*_rss_shmem_mb`` (shared memory: Fast DDS's shared-memory transport segments).

Uses the shipped model when present, else a freshly initialised default network of the same
architecture (timing depends on the architecture, not on the weight values).
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from deep_speed_ins.bags.messages import stamp_to_ns
from deep_speed_ins.benchmarks.bench_model import bench_model_path
from deep_speed_ins.sim.simulator import simulate
from deep_speed_ins.units import NS_PER_S

__all__ = ["FLOOR_S", "LATENCY_S", "RATES_HZ", "RATE_S", "WARMUP_S", "run"]

_STAGES = {  # benchmark key prefix: (status name, diagnostics key prefix)
    "ekf_input_age": ("/ekf_node: IMU input", "input_age"),
    "ekf_odom_publish": ("/ekf_node: filter", "odom_latency"),
    "ekf_processing": ("/ekf_node: filter", "odom_processing"),
    "speed_input_age": ("/speed_node: IMU input", "input_age"),
    "speed_publish": ("/speed_node: speed inference", "speed_latency"),
}

WARMUP_S = 1.0
LATENCY_S = 60.0
FLOOR_S = 30.0
RATES_HZ: tuple[float, ...] = (100.0, 200.0, 400.0, 800.0, 1600.0, 2000.0, 2400.0, 2800.0, 3200.0, 4000.0)
RATE_S = 30.0
_DIAG_PERIOD_S = 0.25
_STATS_WINDOW = 512  # messages each diagnostics latency report covers (nodes.diagnostics.LatencyStats)


def _model(tmp: Path) -> Path:
    return bench_model_path(tmp)[0]


def _rss_mb(pid: int, field: str = "VmRSS") -> float:
    """``field`` of ``/proc/<pid>/status`` in MB (``VmRSS``, or its parts ``RssAnon``, ``RssFile``)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(f"{field}:"):
            return int(line.split()[1]) / 1024.0
    return math.nan


def _start(module: str, params: dict[str, str], log: Path) -> subprocess.Popen[bytes]:
    cmd = [sys.executable, "-m", module, "--ros-args"]
    for key, value in params.items():
        cmd += ["-p", f"{key}:={value}"]
    env = dict(os.environ)
    root = str(Path(__file__).resolve().parent.parent.parent)
    env["PYTHONPATH"] = os.pathsep.join([root, *filter(None, [env.get("PYTHONPATH")])])
    with log.open("w") as out:
        return subprocess.Popen(cmd, env=env, stdout=out, stderr=subprocess.STDOUT)


class _Probe:
    """The publisher / receiver node, spun in a thread, recording receive times."""

    def __init__(self) -> None:
        import rclpy  # noqa: PLC0415  (the benchmark command imports this module without DDS)
        from diagnostic_msgs.msg import DiagnosticArray  # noqa: PLC0415
        from geometry_msgs.msg import TwistWithCovarianceStamped  # noqa: PLC0415
        from nav_msgs.msg import Odometry  # noqa: PLC0415
        from rclpy.context import Context  # noqa: PLC0415
        from rclpy.executors import SingleThreadedExecutor  # noqa: PLC0415
        from rclpy.signals import SignalHandlerOptions  # noqa: PLC0415
        from rclpy.utilities import try_shutdown  # noqa: PLC0415
        from sensor_msgs.msg import Imu  # noqa: PLC0415

        self._rclpy = rclpy
        self._try_shutdown = try_shutdown
        self.context = Context()
        rclpy.init(context=self.context, signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node("node_bench_probe", context=self.context)
        self.lock = threading.Lock()
        self.odom_latency_ms: list[tuple[int, float]] = []  # (stamp, latency)
        self.speed_latency_ms: list[tuple[int, float]] = []
        self.messages_in: dict[str, int] = {}
        self.stage_reports: dict[str, list[dict[str, float]]] = {}
        self.record_stages_from_ns: int | None = None  # reports received from then on are kept
        self.node.create_subscription(Odometry, "odom", self._on_odom, 1000)
        self.node.create_subscription(TwistWithCovarianceStamped, "speed", self._on_speed, 100)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag, 100)
        self.imu_pub = self.node.create_publisher(Imu, "imu", 1000)
        self.imu_type = Imu
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._thread = threading.Thread(target=self.executor.spin, daemon=True)
        self._thread.start()

    @staticmethod
    def _age(stamp: Any) -> tuple[int, float]:
        t = stamp_to_ns(stamp)
        return t, (time.time_ns() - t) / 1e6

    def _on_odom(self, msg: Any) -> None:
        with self.lock:
            self.odom_latency_ms.append(self._age(msg.header.stamp))

    def _on_speed(self, msg: Any) -> None:
        with self.lock:
            self.speed_latency_ms.append(self._age(msg.header.stamp))

    def _on_diag(self, msg: Any) -> None:
        for status in msg.status:
            values = {kv.key: kv.value for kv in status.values}
            with self.lock:
                if status.name.endswith(": IMU input"):
                    self.messages_in[status.name] = int(values["messages_in"])
                start = self.record_stages_from_ns
                if start is not None and time.time_ns() >= start:
                    numbers = {}
                    for key, value in values.items():
                        try:
                            numbers[key] = float(value)
                        except ValueError:
                            continue
                    self.stage_reports.setdefault(status.name, []).append(numbers)

    def imu(self, t_ns: int, gyro: np.ndarray, accel: np.ndarray) -> Any:
        msg = self.imu_type()
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(t_ns, NS_PER_S)
        msg.header.frame_id = "imu"
        msg.angular_velocity.x, msg.angular_velocity.y, msg.angular_velocity.z = (float(v) for v in gyro)
        msg.linear_acceleration.x, msg.linear_acceleration.y, msg.linear_acceleration.z = (
            float(v) for v in accel
        )
        return msg

    def counts(self) -> dict[str, int]:
        with self.lock:
            return dict(self.messages_in)

    def close(self) -> None:
        self.executor.shutdown(timeout_sec=2.0)
        self._thread.join(timeout=5.0)
        self.node.destroy_node()  # type: ignore[no-untyped-call]
        self._try_shutdown(context=self.context)


def _wait(pred: Any, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.02)
    return True


def _publish_real_time(probe: _Probe, rate_hz: float, duration_s: float, walk: Any) -> int:
    """Publish the walk resampled to ``rate_hz`` for ``duration_s``, each sample at its stamp's wall time."""
    period_ns = round(NS_PER_S / rate_hz)
    start_ns = (time.time_ns() // period_ns + 2) * period_ns
    n = round(duration_s * rate_hz)
    rel_s = np.arange(n) / rate_hz
    walk_t = (walk.imu_t_ns - walk.imu_t_ns[0]) / 1e9
    gyro = np.stack([np.interp(rel_s % walk_t[-1], walk_t, walk.gyro_rad_s[:, k]) for k in range(3)], axis=1)
    accel = np.stack([np.interp(rel_s % walk_t[-1], walk_t, walk.accel_mps2[:, k]) for k in range(3)], axis=1)
    for k in range(n):
        t_ns = start_ns + k * period_ns
        delay = (t_ns - time.time_ns()) / 1e9
        if delay > 0:
            time.sleep(delay)
        probe.imu_pub.publish(probe.imu(t_ns, gyro[k], accel[k]))
    return n


def _dds_floor(walk: Any, log: Path) -> dict[str, float]:
    """``dds_floor_odom_latency_*``: the probe's odometry latency through
    :mod:`~deep_speed_ins.benchmarks.dds_relay` (two hops, no filter), ``FLOOR_S`` at 100 Hz after a
    ``WARMUP_S`` second, before the nodes start."""
    relay = _start("deep_speed_ins.benchmarks.dds_relay", {}, log)
    probe = _Probe()
    try:
        if not _wait(lambda: probe.imu_pub.get_subscription_count() >= 1, 60.0):
            raise RuntimeError("dds_relay did not subscribe to imu within 60 s")
        _publish_real_time(probe, 100.0, WARMUP_S + 1.0, walk)
        measured_from_ns = time.time_ns()
        _publish_real_time(probe, 100.0, FLOOR_S, walk)
        time.sleep(0.5)
        with probe.lock:
            rows = np.array(probe.odom_latency_ms).reshape(-1, 2)
    finally:
        probe.close()
        relay.terminate()
        try:
            relay.wait(timeout=10)
        except subprocess.TimeoutExpired:
            relay.kill()
    return _percentiles("dds_floor_odom_latency", rows[rows[:, 0] >= measured_from_ns, 1])


def run() -> dict[str, float]:
    """Measure through DDS; see the module docstring for every key."""
    if os.environ.get("DEEP_SPEED_INS_NETNS") != "1":
        raise RuntimeError("node_bench starts DDS: run it inside scripts/loopback_ns.sh (make bench)")
    walk = simulate("walk", 30.0, seed=0)
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        floor = _dds_floor(walk, tmp / "relay.log")
        model = _model(tmp)
        diag = {"diagnostics_period_s": str(_DIAG_PERIOD_S)}
        speed = _start(
            "deep_speed_ins.nodes.speed_node", {"model_path": str(model), **diag}, tmp / "speed.log"
        )
        ekf = _start("deep_speed_ins.nodes.ekf_node", diag, tmp / "ekf.log")
        probe = _Probe()
        try:
            names = ("/speed_node: IMU input", "/ekf_node: IMU input")
            if not _wait(lambda: probe.imu_pub.get_subscription_count() >= 2, 60.0):
                raise RuntimeError("nodes did not subscribe to imu within 60 s")
            nan3 = np.full(3, math.nan)
            # Prime: NaN samples (rejected, counted) until both nodes report input.
            deadline = time.monotonic() + 30.0
            while not all(n in probe.counts() for n in names):
                if time.monotonic() > deadline:
                    raise RuntimeError("nodes received no IMU within 30 s")
                probe.imu_pub.publish(probe.imu(time.time_ns(), nan3, nan3))
                time.sleep(0.05)
            # The filter initialises after its first still second; then WARMUP_S more before measuring.
            _publish_real_time(probe, 100.0, 2.0 + WARMUP_S, walk)
            measured_from_ns = time.time_ns()
            with probe.lock:
                probe.stage_reports.clear()
                # a report covers the last _STATS_WINDOW messages: keep those whose window is measured
                probe.record_stages_from_ns = measured_from_ns + round(
                    (_STATS_WINDOW / 100.0 + 2 * _DIAG_PERIOD_S) * NS_PER_S
                )
            _publish_real_time(probe, 100.0, LATENCY_S, walk)
            time.sleep(1.0)
            with probe.lock:
                probe.record_stages_from_ns = None
                odom_all = np.array(probe.odom_latency_ms).reshape(-1, 2)
                speed_all = np.array(probe.speed_latency_ms).reshape(-1, 2)
                reports = {k: list(v) for k, v in probe.stage_reports.items()}
            odom_first = odom = speed_lat = np.zeros(0)
            if odom_all.size:  # the warm-up second: the first second of odometry after initialisation
                first = odom_all[:, 0] < odom_all[0, 0] + WARMUP_S * NS_PER_S
                odom_first = odom_all[first, 1]
                odom = odom_all[odom_all[:, 0] >= measured_from_ns, 1]
            if speed_all.size:
                speed_lat = speed_all[speed_all[:, 0] >= measured_from_ns, 1]
            rss_100hz = {"speed": _rss_mb(speed.pid), "ekf": _rss_mb(ekf.pid)}
            best_rate = 0.0
            failed: dict[str, float] = {"intake_failing_rate_hz": math.nan}
            for rate in RATES_HZ:
                time.sleep(3 * _DIAG_PERIOD_S)
                before = probe.counts()
                sent = _publish_real_time(probe, rate, RATE_S, walk)
                time.sleep(4 * _DIAG_PERIOD_S)
                after = probe.counts()
                if all(after.get(n, 0) - before.get(n, 0) == sent for n in names):
                    best_rate = rate
                else:
                    failed = {"intake_failing_rate_hz": rate}
                    for n, key in zip(names, ("speed", "ekf"), strict=True):
                        failed[f"intake_failing_{key}_node_received_fraction"] = (
                            after.get(n, 0) - before.get(n, 0)
                        ) / sent
                    break
            rss = {"speed": _rss_mb(speed.pid), "ekf": _rss_mb(ekf.pid)}
            parts = {
                f"{key}_node_rss_{part}_mb": _rss_mb(proc.pid, field)
                for key, proc in (("speed", speed), ("ekf", ekf))
                for part, field in (("anon", "RssAnon"), ("file", "RssFile"), ("shmem", "RssShmem"))
            }
        finally:
            probe.close()
            for proc in (speed, ekf):
                proc.terminate()
            for proc in (speed, ekf):
                try:
                    proc.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    proc.kill()
    out: dict[str, float] = {
        **_percentiles("odom_latency", odom),
        **_percentiles("odom_latency_first_s", odom_first),
        **floor,
        "dds_floor_measured_s": FLOOR_S,
        **_percentiles("speed_latency", speed_lat),
        "latency_measured_s": LATENCY_S,
        "max_imu_rate_hz_no_drop": best_rate,
        **failed,
        "intake_step_s": RATE_S,
        "ekf_node_rss_mb": rss["ekf"],
        "speed_node_rss_mb": rss["speed"],
        "ekf_node_rss_mb_after_100hz": rss_100hz["ekf"],
        "speed_node_rss_mb_after_100hz": rss_100hz["speed"],
        **parts,
    }
    for key, (status, prefix) in _STAGES.items():
        rows = reports.get(status, [])
        p50 = [r[f"{prefix}_p50_ms"] for r in rows if math.isfinite(r.get(f"{prefix}_p50_ms", math.nan))]
        p99 = [r[f"{prefix}_p99_ms"] for r in rows if math.isfinite(r.get(f"{prefix}_p99_ms", math.nan))]
        mx = [r[f"{prefix}_max_ms"] for r in rows if math.isfinite(r.get(f"{prefix}_max_ms", math.nan))]
        out[f"{key}_ms_p50"] = float(np.median(p50)) if p50 else math.nan
        out[f"{key}_ms_p99"] = max(p99) if p99 else math.nan
        out[f"{key}_ms_max"] = max(mx) if mx else math.nan
    return out


def _percentiles(key: str, values: np.ndarray) -> dict[str, float]:
    """``{key}_ms_p50``, ``_p99``, ``_max`` of ``values`` (NaN when empty)."""
    if values.size == 0:
        return {f"{key}_ms_p50": math.nan, f"{key}_ms_p99": math.nan, f"{key}_ms_max": math.nan}
    return {
        f"{key}_ms_p50": float(np.percentile(values, 50)),
        f"{key}_ms_p99": float(np.percentile(values, 99)),
        f"{key}_ms_max": float(np.max(values)),
    }


if __name__ == "__main__":
    print(run())
