"""Helpers of the node tests (real node processes, an in-process tester node), and their own checks.

Every helper that starts rclpy is used only by tests marked ``dds`` (the conftest guard keeps them in
the loopback-only network namespace). Feeding is flow-controlled: the tester publishes a chunk of IMU
data, then waits until the nodes under test have produced the output that chunk completes, so the
best-effort IMU queues never overflow however slow the shared machine is.
"""

from __future__ import annotations

import atexit
import contextlib
import itertools
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import dds_unavailable_reason
from geometry_msgs.msg import AccelStamped, TwistStamped, Vector3Stamped
from rclpy.utilities import try_shutdown
from sensor_msgs.msg import Imu

from deep_speed_ins.bags.messages import stamp_to_ns
from deep_speed_ins.nodes.conversions import ns_to_stamp

REPO_ROOT = Path(__file__).resolve().parent.parent
SHARED_PARAMS = REPO_ROOT / "config" / "deep_speed_ins.yaml"
IMU_FRAME = "phone_imu"


def require_dds() -> None:
    """Skip (under CI=true: fail) unless this process may start DDS (see conftest.py).

    The conftest guard is a function-scoped fixture, and module-scoped fixtures run before it, so
    every fixture and helper here that starts rclpy or a node calls this first.
    """
    reason = dds_unavailable_reason()
    if reason is None:
        return
    if os.environ.get("CI", "").lower() == "true":
        pytest.fail(f"CI=true and DDS cannot be isolated: {reason}")
    pytest.skip(f"DDS test skipped: {reason}")


def wait_until(pred: Callable[[], bool], timeout_s: float, interval_s: float = 0.01) -> bool:
    """Poll ``pred`` until it is true or ``timeout_s`` passed; returns its last value."""
    deadline = time.monotonic() + timeout_s
    while True:
        if pred():
            return True
        if time.monotonic() > deadline:
            return False
        time.sleep(interval_s)


def _param_text(value: object) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_param_text(v) for v in value) + "]"
    return str(value)


def node_command(
    module: str,
    params: Mapping[str, object] | None = None,
    remaps: Mapping[str, str] | None = None,
    name: str | None = None,
    params_files: Sequence[Path] = (SHARED_PARAMS,),
) -> list[str]:
    """``python -m <module> --ros-args ...`` with parameter files, ``-p`` values and remaps."""
    cmd = [sys.executable, "-m", module, "--ros-args"]
    for path in params_files:
        cmd += ["--params-file", str(path)]
    if name is not None:
        cmd += ["-r", f"__node:={name}"]
    for key, value in (params or {}).items():
        cmd += ["-p", f"{key}:={_param_text(value)}"]
    for src, dst in (remaps or {}).items():
        cmd += ["-r", f"{src}:={dst}"]
    return cmd


def child_env() -> dict[str, str]:
    """The environment of node processes: this one, with the source checkout importable."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO_ROOT), *filter(None, [env.get("PYTHONPATH")])])
    env.setdefault("PYTHONUNBUFFERED", "1")
    return env


def modules_imported_by(module: str, unwanted: Sequence[str]) -> list[str]:
    """The modules named in ``unwanted`` (top-level names or dotted prefixes) that importing ``module``
    loads, in a fresh interpreter with the source checkout importable."""
    names = tuple(unwanted)
    code = (
        f"import json, sys, {module}; "
        f"names = {names!r}; "
        "print(json.dumps([m for m in sys.modules if m.split('.')[0] in names or m.startswith(names)]))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        cwd=REPO_ROOT,
        env=child_env(),
        capture_output=True,
        text=True,
        check=True,
    )
    found: list[str] = json.loads(out.stdout)
    return found


_STARTED: list[subprocess.Popen[bytes]] = []


@atexit.register
def _kill_leftovers() -> None:
    """No node outlives the test process, even when a test is interrupted before its clean-up."""
    for proc in _STARTED:
        if proc.poll() is None:
            _kill_tree(proc)


def _descendants(pid: int) -> list[int]:
    """Every process below ``pid`` (from ``/proc``; children of ``run`` live in their own sessions)."""
    found: list[int] = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            children = [int(c) for c in (task / "children").read_text().split()]
        except OSError:
            continue
        for child in children:
            found += [child, *_descendants(child)]
    return found


def _kill_tree(proc: subprocess.Popen[bytes]) -> None:
    """SIGKILL ``proc`` and its descendants (a process left behind would load the rest of the suite)."""
    for pid in [*_descendants(proc.pid), proc.pid]:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)
    proc.wait()


class NodeProcess:
    """A node (or command) started as a real process; stderr and stdout go to a log file."""

    def __init__(self, cmd: Sequence[str], log_path: Path) -> None:
        require_dds()
        self.cmd = list(cmd)
        self.log_path = log_path
        self._log = log_path.open("w")
        self.proc = subprocess.Popen(
            self.cmd, cwd=REPO_ROOT, env=child_env(), stdout=self._log, stderr=subprocess.STDOUT
        )
        _STARTED.append(self.proc)

    def log(self) -> str:
        """Everything the process wrote so far."""
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text()

    @property
    def running(self) -> bool:
        """Whether the process has not exited yet."""
        return self.proc.poll() is None

    def wait(self, timeout_s: float) -> int:
        """Wait for the exit status (kills the process on timeout and fails the test)."""
        try:
            return self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            _kill_tree(self.proc)
            pytest.fail(f"{self.cmd[:3]} did not exit within {timeout_s} s; log:\n{self.log()}")
        finally:
            self._log.close()

    def stop(self, sig: int = signal.SIGINT, timeout_s: float = 10.0) -> tuple[int, float]:
        """Send ``sig`` and wait; returns ``(exit status, seconds it took)``."""
        start = time.monotonic()
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        rc = self.wait(timeout_s)
        return rc, time.monotonic() - start

    def kill(self) -> None:
        """Kill it, and what it started, if still running (fixture clean-up)."""
        if self.proc.poll() is None:
            _kill_tree(self.proc)
        if not self._log.closed:
            self._log.close()


class Collector:
    """Messages received on one topic, in arrival order (thread-safe)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._items: list[Any] = []

    def __call__(self, msg: Any) -> None:
        with self._lock:
            self._items.append(msg)

    @property
    def items(self) -> list[Any]:
        with self._lock:
            return list(self._items)

    def __len__(self) -> int:
        with self._lock:
            return len(self._items)

    def last(self) -> Any:
        with self._lock:
            return self._items[-1] if self._items else None


@dataclass(frozen=True)
class Status:
    """One DiagnosticStatus as plain values."""

    name: str
    level: int
    message: str
    values: dict[str, str]
    stamp_ns: int

    def number(self, key: str) -> float:
        return float(self.values[key])


class RosTester:
    """An in-process rclpy node (own context, spun in a thread) that publishes and collects."""

    def __init__(self, name: str = "tester") -> None:
        require_dds()
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions

        self.context = Context()
        rclpy.init(context=self.context, signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()
        self.diagnostics = self.collect(DiagnosticArray, "/diagnostics", depth=200)

    def _spin(self) -> None:
        from rclpy.executors import ExternalShutdownException

        with contextlib.suppress(ExternalShutdownException):
            self.executor.spin()

    def collect(self, msg_type: Any, topic: str, depth: int = 1000) -> Collector:
        """Subscribe ``topic`` (reliable, ``depth``) into a new Collector."""
        collector = Collector()
        self.node.create_subscription(msg_type, topic, collector, depth)
        return collector

    def publisher(self, msg_type: Any, topic: str, depth: int = 1000) -> Any:
        return self.node.create_publisher(msg_type, topic, depth)

    def statuses(self, name_part: str) -> list[Status]:
        """Every received status whose name contains ``name_part``, oldest first."""
        out = []
        for array in self.diagnostics.items:
            for s in array.status:
                if name_part in s.name:
                    values = {kv.key: kv.value for kv in s.values}
                    level = s.level[0] if isinstance(s.level, bytes) else int(s.level)
                    out.append(Status(s.name, level, s.message, values, stamp_to_ns(array.header.stamp)))
        return out

    def latest_status(self, name_part: str) -> Status | None:
        found = self.statuses(name_part)
        return found[-1] if found else None

    def wait_status(self, name_part: str, pred: Callable[[Status], bool], timeout_s: float) -> Status | None:
        """The first status received from now on that satisfies ``pred``, or None on timeout."""
        seen = len(self.statuses(name_part))
        hit: list[Status] = []

        def check() -> bool:
            hit[:] = [s for s in self.statuses(name_part)[seen:] if pred(s)]
            return bool(hit)

        return hit[0] if wait_until(check, timeout_s, 0.05) else None

    def close(self) -> None:
        self.executor.shutdown(timeout_sec=2.0)
        self._thread.join(timeout=5.0)
        self.node.destroy_node()  # type: ignore[no-untyped-call]
        try_shutdown(context=self.context)


def wait_subscribed(pubs: Iterable[Any], procs: Iterable[NodeProcess], timeout_s: float = 60.0) -> bool:
    """Wait until every publisher of ``pubs`` has a subscriber; stop early when a process exits."""
    pub_list, proc_list = list(pubs), list(procs)

    def ready() -> bool:
        return not all(p.running for p in proc_list) or all(p.get_subscription_count() > 0 for p in pub_list)

    return wait_until(ready, timeout_s, 0.05) and all(p.running for p in proc_list)


def wait_published(tester: RosTester, topic: str, proc: NodeProcess, timeout_s: float = 60.0) -> bool:
    """Wait until ``topic`` has a publisher in the graph; stop early when ``proc`` exits."""

    def ready() -> bool:
        return not proc.running or tester.node.count_publishers(topic) > 0

    return wait_until(ready, timeout_s, 0.05) and proc.running


def at_least(collectors: Iterable[Collector], count: int) -> bool:
    """Whether every collector holds ``count`` messages or more."""
    return all(len(c) >= count for c in collectors)


def wait_matched(pub_or_sub: Any, timeout_s: float = 30.0) -> bool:
    """Wait until a publisher has a subscriber (or a subscription a publisher)."""
    count = getattr(pub_or_sub, "get_subscription_count", None) or pub_or_sub.get_publisher_count
    return wait_until(lambda: count() > 0, timeout_s, 0.05)


def prime(
    tester: RosTester,
    inputs: Mapping[str, Sequence[str]],
    publish_primer: Callable[[], None],
    timeout_s: float = 30.0,
) -> dict[str, dict[str, int]]:
    """Make sure nodes receive their best-effort IMU topics before real data is sent.

    A publisher can see its subscriber before the subscriber accepts its samples, so the first
    messages of a test could be lost. This publishes NaN primer samples (rejected and counted by the
    nodes as ``rejected_non_finite``) until, for every ``status name -> topics`` of ``inputs``, the
    node's IMU-input diagnostics show each topic received one. Returns, once the counts are stable,
    the primers each node received per topic.
    """
    deadline = time.monotonic() + timeout_s

    def primed(name: str, topics: Sequence[str]) -> bool:
        status = tester.latest_status(name)
        return status is not None and all(status.number(f"messages_in_{t}") > 0 for t in topics)

    while not all(primed(name, topics) for name, topics in inputs.items()):
        if time.monotonic() > deadline:
            pytest.fail(f"no IMU primer arrived within {timeout_s} s at {sorted(inputs)}")
        publish_primer()
        time.sleep(0.05)
    seen = {name: len(tester.statuses(name)) for name in inputs}
    wait_until(lambda: all(len(tester.statuses(n)) >= seen[n] + 2 for n in inputs), 10.0)
    counts: dict[str, dict[str, int]] = {}
    for name, topics in inputs.items():
        status = tester.latest_status(name)
        assert status is not None
        counts[name] = {t: int(status.number(f"messages_in_{t}")) for t in topics}
    return counts


def imu_msg(t_ns: int, gyro: Sequence[float], accel: Sequence[float], frame_id: str = IMU_FRAME) -> Imu:
    """A ``sensor_msgs/Imu`` with header stamp ``t_ns`` (orientation unknown: covariance[0] = -1)."""
    msg = Imu()
    msg.header.stamp = ns_to_stamp(t_ns)
    msg.header.frame_id = frame_id
    msg.orientation_covariance[0] = -1.0
    msg.angular_velocity.x, msg.angular_velocity.y, msg.angular_velocity.z = (float(v) for v in gyro)
    msg.linear_acceleration.x, msg.linear_acceleration.y, msg.linear_acceleration.z = (
        float(v) for v in accel
    )
    return msg


def accel_msg(t_ns: int, accel: Sequence[float], msg_type: Any, frame_id: str = IMU_FRAME) -> Any:
    """An ``AccelStamped`` (``accel.linear``) or ``Vector3Stamped`` accelerometer message."""
    msg = msg_type()
    msg.header.stamp = ns_to_stamp(t_ns)
    msg.header.frame_id = frame_id
    vec = msg.accel.linear if msg_type is AccelStamped else msg.vector
    vec.x, vec.y, vec.z = (float(v) for v in accel)
    return msg


def gyro_msg(t_ns: int, gyro: Sequence[float], msg_type: Any, frame_id: str = IMU_FRAME) -> Any:
    """A ``TwistStamped`` (``twist.angular``) or ``Vector3Stamped`` gyroscope message."""
    msg = msg_type()
    msg.header.stamp = ns_to_stamp(t_ns)
    msg.header.frame_id = frame_id
    vec = msg.twist.angular if msg_type is TwistStamped else msg.vector
    vec.x, vec.y, vec.z = (float(v) for v in gyro)
    return msg


def flow(caught_up: Callable[[], bool], chunk_ns: int, speedup: float = 8.0, timeout_s: float = 10.0) -> bool:
    """Flow control after publishing ``chunk_ns`` of IMU time: at most ``speedup`` x real time, and
    then until ``caught_up()`` (the nodes produced what the chunk completes) or ``timeout_s``."""
    time.sleep(chunk_ns / 1e9 / speedup)
    return wait_until(caught_up, timeout_s)


def chunks(t_ns: np.ndarray, chunk_ns: int) -> Iterator[tuple[int, int]]:
    """``(start, stop)`` index ranges of consecutive ``chunk_ns``-long pieces of sorted stamps ``(n,)``."""
    n = t_ns.shape[0]
    start = 0
    while start < n:
        stop = int(np.searchsorted(t_ns, t_ns[start] + chunk_ns, side="left"))
        stop = max(stop, start + 1)
        yield start, stop
        start = stop


# ---------------------------------------------------------------------------------------------- tests


def test_param_text_is_what_ros_parses() -> None:
    assert _param_text(True) == "true"
    assert _param_text(2.0) == "2.0"
    assert _param_text(3) == "3"
    assert _param_text([0.0, 1.5, -2.0]) == "[0.0, 1.5, -2.0]"
    cmd = node_command("m", {"a": 1.0, "b": "x"}, {"imu": "/phone/imu"}, name="n")
    assert cmd[4:] == [
        "--params-file",
        str(SHARED_PARAMS),
        "-r",
        "__node:=n",
        "-p",
        "a:=1.0",
        "-p",
        "b:=x",
        "-r",
        "imu:=/phone/imu",
    ]


def test_chunks_cover_every_index_once() -> None:
    t = np.cumsum(np.full(1000, 10_000_000, dtype=np.int64))
    pieces = list(chunks(t, 250_000_000))
    assert pieces[0][0] == 0
    assert pieces[-1][1] == 1000
    assert all(a[1] == b[0] for a, b in itertools.pairwise(pieces))
    assert all(t[stop - 1] - t[start] < 250_000_000 for start, stop in pieces)


def test_message_builders_round_trip() -> None:
    t_ns = 1_700_000_000_123_456_789
    imu = imu_msg(t_ns, [0.1, 0.2, 0.3], [1.0, 2.0, 9.81])
    assert stamp_to_ns(imu.header.stamp) == t_ns
    assert imu.header.frame_id == IMU_FRAME
    assert (imu.angular_velocity.z, imu.linear_acceleration.z) == (0.3, 9.81)
    for msg_type in (AccelStamped, Vector3Stamped):
        a = accel_msg(t_ns, [1.0, 2.0, 3.0], msg_type)
        vec = a.accel.linear if msg_type is AccelStamped else a.vector
        assert (vec.x, vec.y, vec.z) == (1.0, 2.0, 3.0)
    for msg_type in (TwistStamped, Vector3Stamped):
        g = gyro_msg(t_ns, [4.0, 5.0, 6.0], msg_type)
        vec = g.twist.angular if msg_type is TwistStamped else g.vector
        assert (vec.x, vec.y, vec.z) == (4.0, 5.0, 6.0)
