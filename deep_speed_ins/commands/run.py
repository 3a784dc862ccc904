"""``deep-speed-ins run``: ``speed_node`` and ``ekf_node`` as two processes under one command.

For the pip path, which has no ``ros2 launch``. The nodes run as two child processes, as ``ros2 launch``
starts them: in one process under one MultiThreadedExecutor the pair fell behind a bridge that was
already streaming when it started (measured: in 2 of 3 starts the odometry ran at 14-45 % of the IMU
rate and never caught up; rclpy 7.1's MultiThreadedExecutor re-yields queued tasks while its spin thread
holds the GIL), while two processes kept up in every start. Parameters come, in this order (later wins),
from the shared ``config/deep_speed_ins.yaml``, ``config/speed_node.yaml``, ``config/ekf_node.yaml``,
every ``--params-file``, the ``--model`` / ``--speed-mode`` / ``--use-sim-time`` options, and
``--ros-args ...`` (remappings such as ``-r imu:=/phone/imu`` apply to both nodes). The children's
output passes through; a refused start-up (bad parameter or model) prints its one line once (the same
line from both nodes is shown once), stops the other node and exits with status 2. Ctrl-C or SIGTERM is
passed on once, to ``speed_node`` first and to ``ekf_node`` when it has exited (two participants leaving
at once can deadlock Fast DDS 2.14's participant deletion: see ``nodes.node_main.TEARDOWN_TIMEOUT_S``);
they stop within 2 s and ``run`` exits with status 0.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import IO, TYPE_CHECKING

from deep_speed_ins.errors import PROG_ENV, READY_FILE_ENV, ConfigError

if TYPE_CHECKING:
    from deep_speed_ins.commands import Subparsers

__all__ = ["CONFIG_FILES", "config_dir", "default_params_files", "register", "run"]

CONFIG_FILES: tuple[str, ...] = ("deep_speed_ins.yaml", "speed_node.yaml", "ekf_node.yaml")
"""The shipped parameter files, in the order they are applied."""

_SPEED_MODES = ("cnn", "constant", "none")
EXIT_REFUSED = 2  # a node refused to start (bad parameter or model): nodes.node_main.EXIT_CONFIG_ERROR


def config_dir() -> Path:
    """The folder of the shipped YAML files: ``config/`` of a source checkout, else the ament share.

    Raises ConfigError when none holds ``deep_speed_ins.yaml``.
    """
    candidates = [Path(__file__).resolve().parent.parent.parent / "config"]
    for candidate in candidates:
        if (candidate / CONFIG_FILES[0]).is_file():
            return candidate
    try:
        from ament_index_python.packages import get_package_share_directory  # noqa: PLC0415  (optional)

        candidates.append(Path(get_package_share_directory("deep_speed_ins")) / "config")
    except (ImportError, LookupError, ValueError, OSError):  # not installed, or no ament environment
        pass
    candidates.append(Path(sys.prefix) / "share" / "deep_speed_ins" / "config")
    for candidate in candidates[1:]:
        if (candidate / CONFIG_FILES[0]).is_file():
            return candidate
    raise ConfigError(f"{CONFIG_FILES[0]} not found (searched {', '.join(str(c) for c in candidates)})")


def default_params_files() -> list[Path]:
    """The shipped parameter files that exist, shared file first."""
    folder = config_dir()
    return [folder / name for name in CONFIG_FILES if (folder / name).is_file()]


def register(subparsers: Subparsers) -> None:
    """Add the ``run`` parser."""
    parser = subparsers.add_parser(
        "run",
        help="run speed_node and ekf_node (two processes; no ros2 launch needed)",
        description=(
            "Run speed_node and ekf_node (two processes, as ros2 launch would), with the shipped "
            "parameter files. Topics: imu (or accel/gyro) in; speed, odom, /diagnostics out."
        ),
    )
    parser.add_argument(
        "--params-file",
        action="append",
        type=Path,
        default=[],
        metavar="YAML",
        help="extra ROS parameter file",
    )
    parser.add_argument(
        "--model",
        type=Path,
        metavar="FILE",
        help="speed model file (default: the shipped one; --speed-mode velocity: the shipped velocity model)",
    )
    parser.add_argument(
        "--speed-mode", choices=_SPEED_MODES, help="EKF speed constraint (default: from YAML)"
    )
    parser.add_argument("--use-sim-time", action="store_true", help="both nodes use /clock")
    parser.add_argument(
        "--ros-args",
        dest="ros_args",
        nargs=argparse.REMAINDER,
        default=[],
        metavar="ARG",
        help="everything after it goes to ROS (e.g. --ros-args -r imu:=/phone/imu)",
    )
    parser.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    return run(
        params_files=[Path(p) for p in args.params_file],
        model=None if args.model is None else Path(args.model),
        speed_mode=None if args.speed_mode is None else str(args.speed_mode),
        use_sim_time=bool(args.use_sim_time),
        ros_args=[str(a) for a in args.ros_args],
    )


def run(
    *,
    params_files: Sequence[Path] = (),
    model: Path | None = None,
    speed_mode: str | None = None,
    use_sim_time: bool = False,
    ros_args: Sequence[str] = (),
) -> int:
    """Start both node processes and wait until Ctrl-C / SIGTERM (status 0) or until one stops; returns
    the worst child status (2 after a refused start-up, printed once).

    Raises ConfigError for a parameter file that does not exist.
    """
    files = [*default_params_files(), *params_files]
    for path in files:
        if not path.is_file():
            raise ConfigError(f"parameter file {path} does not exist")
    common = ["--ros-args"]
    for path in files:
        common += ["--params-file", str(path)]
    common += [a for a in ros_args if a != "--ros-args"]
    # Node-qualified: rcl lets a node's own entries in the YAML files win over unqualified ones.
    speed = ["-p", "speed_node:use_sim_time:=true"] if use_sim_time else []
    ekf = ["-p", "ekf_node:use_sim_time:=true"] if use_sim_time else []
    if model is None and speed_mode == "velocity":  # the shipped model with the velocity head
        from deep_speed_ins.speed.model_file import default_velocity_model_path  # noqa: PLC0415

        model = default_velocity_model_path()
    speed += ["-p", f"speed_node:model_path:={model}"] if model is not None else []
    ekf += ["-p", f"ekf_node:speed_mode:={speed_mode}"] if speed_mode is not None else []
    commands = {
        "speed_node": [sys.executable, "-m", "deep_speed_ins.nodes.speed_node", *common, *speed],
        "ekf_node": [sys.executable, "-m", "deep_speed_ins.nodes.ekf_node", *common, *ekf],
    }
    return _supervise(commands)


def _supervise(commands: dict[str, list[str]]) -> int:
    relay = _StartupRelay()
    children: dict[str, subprocess.Popen[bytes]] = {}
    stopping = threading.Event()
    stop_signal: list[int] = []  # the signal to pass on, once set
    signalled: set[str] = set()

    def forward(signum: int, _frame: object) -> None:
        if stopping.is_set():
            return
        stopping.set()
        stop_signal.append(signum)

    def pass_on_stop() -> None:
        """Signal the children in start order, each once the one before it has exited."""
        if not stop_signal:
            return
        for name, child in children.items():
            if child.poll() is not None:
                continue
            if name not in signalled:
                signalled.add(name)
                child.send_signal(stop_signal[0])
            return  # wait for this one before the next

    previous = {sig: signal.signal(sig, forward) for sig in (signal.SIGINT, signal.SIGTERM)}
    statuses: dict[str, int] = {}
    with tempfile.TemporaryDirectory(prefix="deep-speed-ins-run-") as tmp:
        ready = {name: Path(tmp) / f"{name}.ready" for name in commands}
        try:
            for name, cmd in commands.items():
                env = {**os.environ, PROG_ENV: "deep-speed-ins", READY_FILE_ENV: str(ready[name])}
                # Own sessions: a terminal's Ctrl-C reaches only this process, which passes it on once.
                child = subprocess.Popen(cmd, env=env, stderr=subprocess.PIPE, start_new_session=True)
                children[name] = child
                assert child.stderr is not None
                threading.Thread(target=relay.pump, args=(child.stderr,), daemon=True).start()
            while len(statuses) < len(children):
                pass_on_stop()
                if not relay.released and all(path.exists() for path in ready.values()):
                    relay.release()  # both started: their output from now on as it comes
                for name, child in children.items():
                    if name in statuses or child.poll() is None:
                        continue
                    statuses[name] = int(child.returncode)
                    if not stopping.is_set():  # one node stopped on its own: stop the other one too
                        stopping.set()
                        stop_signal.append(signal.SIGTERM)
                time.sleep(0.02)
        finally:
            for child in children.values():
                if child.poll() is None:
                    try:
                        child.wait(timeout=10.0)
                    except subprocess.TimeoutExpired:
                        child.kill()
                        child.wait()
            relay.finish(refused=any(status == EXIT_REFUSED for status in statuses.values()))
            for sig, handler in previous.items():
                signal.signal(sig, handler)
    worst = max(statuses.values(), default=0)
    return worst if worst > 0 else 0


class _StartupRelay:
    """The children's stderr, held back until both nodes have started, then passed through line by
    line. A refused start-up shows only its error lines, each once (a bad shared parameter refuses both
    nodes with the same line)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._held: list[bytes] = []
        self.released = False
        self._open = 0
        self._closed = threading.Condition(self._lock)

    def pump(self, stream: IO[bytes]) -> None:
        with self._lock:
            self._open += 1
        try:
            for line in stream:
                with self._lock:
                    if self.released:
                        _write(line)
                    else:
                        self._held.append(line)
        finally:
            with self._lock:
                self._open -= 1
                self._closed.notify_all()

    def release(self) -> None:
        with self._lock:
            for line in self._held:
                _write(line)
            self._held = []
            self.released = True

    def finish(self, refused: bool) -> None:
        """After the children exited: wait for their streams to end, then show what is held (after a
        refused start-up: only the distinct error lines)."""
        with self._lock:
            self._closed.wait_for(lambda: self._open == 0, timeout=2.0)
            held, self._held = self._held, []
            if refused:
                errors = [line for line in held if line.startswith(b"deep-speed-ins: error: ")]
                held = list(dict.fromkeys(errors))
            for line in held:
                _write(line)
            self.released = True


def _write(line: bytes) -> None:
    sys.stderr.buffer.write(line)
    sys.stderr.buffer.flush()
