"""``deep-speed-ins demo``: the built-in demonstration (``make demo``), with nothing but the repository.

1. Simulates a 60 s "mixed" walk (standing, walking, turns, stairs, standing) into ``OUT/walk.mcap``
   (``/imu``, the phone's barometer on ``/pressure`` and the exact ``/ground_truth/odom``). Every bag
   here is a single MCAP file (named ``.mcap``: :func:`~deep_speed_ins.bags.writer.bag_files`).
2. Runs the package on it. Inside the loopback-only network namespace (``DEEP_SPEED_INS_NETNS=1``,
   which ``make demo`` arranges) ``speed_node`` and ``ekf_node`` run live as processes (shared
   parameter files, ``use_sim_time``), ``deep-speed-ins play`` publishes the bag with ``/clock`` in real
   time (:data:`LIVE_RATE`: on a busy 2-core machine a faster playback lets the speed node fall behind
   ekf_node's 2 s speed timeout), and this process records ``/speed`` and ``/odom`` into
   ``OUT/odometry.mcap``. Elsewhere (or with ``--offline``) the offline ``replay``, the same core, writes
   that bag instead. The offline replay always runs too, as the reference the live run is compared with.
3. Runs the constant-pseudo-speed baseline (offline replay, ``speed_mode`` constant) into
   ``OUT/baseline_constant.mcap``, and the oracle (the same offline replay given the simulator's exact
   window speeds, total, horizontal and vertical, with sigma
   :data:`~deep_speed_ins.evaluation.config.ORACLE_SIGMA_MPS`, at every window end the CNN run got a
   speed
   for: the bound any speed model can give this filter) into ``OUT/baseline_oracle.mcap``.
4. Writes ``OUT/demo.png`` (trajectory and speed against the ground truth, matplotlib Agg) and
   ``OUT/summary.json``, and prints the errors: speed RMSE of the CNN against the true window speeds,
   final and largest position error, and the final error in % of the distance walked, for the CNN,
   the constant baseline and the oracle.

Trajectories are compared after turning and moving the estimate onto the truth at the filter's first
row: the filter starts with heading ``initial_yaw_rad`` (heading is unobservable without a compass),
so only the shape and length of the path are judged. Old demo bags in ``OUT`` are replaced; anything
else there that is not a rosbag2 bag is never removed. The printed summary holds no wall times, so the
offline demo prints the same text on every run.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from deep_speed_ins.bags.messages import (
    MSGTYPE_ODOMETRY,
    MSGTYPE_SPEED,
    TOPIC_ODOM,
    TOPIC_PRESSURE,
    TOPIC_SPEED,
    stamp_to_ns,
)
from deep_speed_ins.bags.reader import OdometryArrays, SpeedArrays, read_odometry, read_speed
from deep_speed_ins.bags.storage import is_rosbag2
from deep_speed_ins.bags.writer import BagWriter
from deep_speed_ins.commands import non_negative_int
from deep_speed_ins.commands.simulate import describe_recording
from deep_speed_ins.ekf.records import SpeedMeasurement, VelocityMeasurement
from deep_speed_ins.errors import BagError, DeepSpeedInsError, ModelFileError
from deep_speed_ins.evaluation.config import ORACLE_SIGMA_MPS
from deep_speed_ins.evaluation.experiments import oracle_measurements
from deep_speed_ins.geometry import quat_to_rotmat
from deep_speed_ins.metrics import path_length_m
from deep_speed_ins.replay.bag_replay import replay_bag
from deep_speed_ins.replay.options import ReplayOptions
from deep_speed_ins.replay.summary import ReplaySummary
from deep_speed_ins.sim.recording_bag import write_recording
from deep_speed_ins.sim.simulator import MODE_NAMES, SimRecording, simulate
from deep_speed_ins.units import NS_PER_S

if TYPE_CHECKING:
    from deep_speed_ins.commands import Subparsers

__all__ = [
    "BASELINE_BAG_NAME",
    "DEMO_BAG_NAME",
    "DEMO_DURATION_S",
    "DEMO_SCENARIO",
    "LIVE_RATE",
    "ODOMETRY_BAG_NAME",
    "ORACLE_BAG_NAME",
    "ORACLE_VELOCITY_BAG_NAME",
    "PLOT_NAME",
    "VELOCITY_BAG_NAME",
    "TrackErrors",
    "oracle_speeds",
    "oracle_velocities",
    "register",
    "run",
    "track_errors",
]

DEMO_BAG_NAME = "walk.mcap"
ODOMETRY_BAG_NAME = "odometry.mcap"
BASELINE_BAG_NAME = "baseline_constant.mcap"
ORACLE_BAG_NAME = "baseline_oracle.mcap"
ORACLE_VELOCITY_BAG_NAME = "baseline_oracle_velocity.mcap"
VELOCITY_BAG_NAME = "odometry_velocity.mcap"
PLOT_NAME = "demo.png"
SUMMARY_NAME = "summary.json"
DEMO_DURATION_S = 60.0
DEMO_SCENARIO = "mixed"
LIVE_RATE = 1.0
_REPO_ROOT = Path(__file__).resolve().parent.parent.parent
_LIVE_TIMEOUT_S = 120.0

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


def register(subparsers: Subparsers) -> None:
    """Add the ``demo`` parser."""
    parser = subparsers.add_parser(
        "demo",
        help="simulate a walk, run the nodes on it (live inside the loopback namespace), plot and score",
        description=(
            f"Simulate a {DEMO_DURATION_S:g} s '{DEMO_SCENARIO}' walk into OUT/{DEMO_BAG_NAME}, run "
            f"speed_node and ekf_node on it (live over DDS inside scripts/loopback_ns.sh, else the offline "
            f"replay), write "
            f"OUT/{ODOMETRY_BAG_NAME}, OUT/{BASELINE_BAG_NAME}, OUT/{ORACLE_BAG_NAME}, OUT/{PLOT_NAME} and "
            "print the errors."
        ),
    )
    parser.add_argument("--out", required=True, type=Path, metavar="DIR", help="output folder")
    parser.add_argument("--seed", type=non_negative_int, default=0, help="random seed (default 0)")
    parser.add_argument(
        "--offline", action="store_true", help="use the offline replay even inside the namespace"
    )
    parser.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    return run(Path(args.out), seed=int(args.seed), live=None if not args.offline else False)


def _remove_old_bag(bag: Path) -> None:
    """Remove a previous demo bag (a single ``.mcap`` file, or the folder of an older release); refuse
    to remove anything that is not a rosbag2 bag."""
    if not bag.exists() and not bag.is_symlink():
        return
    if not is_rosbag2(bag):
        raise BagError(f"{bag} exists and is not a rosbag2 bag; not removing it")
    if bag.is_dir():
        shutil.rmtree(bag)
    else:
        bag.unlink()


# ------------------------------------------------------------------------------------------ scoring


@dataclass(frozen=True)
class TrackErrors:
    """Errors of one run against the simulator's truth (module docstring for the alignment)."""

    final_m: float
    max_m: float
    walked_m: float
    speed_rmse_mps: float | None
    aligned_xy_m: FloatArray  # (n, 2) the aligned estimate, for the plot
    speed_rmse_by_mode_mps: dict[str, float] = field(default_factory=dict)

    @property
    def final_percent(self) -> float:
        """Final error in % of the distance walked."""
        return 100.0 * self.final_m / self.walked_m if self.walked_m > 0 else math.nan


def track_errors(rec: SimRecording, odom: OdometryArrays, speed: SpeedArrays | None) -> TrackErrors:
    """Position errors of ``odom`` (rows on truth instants) and the speed RMSE of ``speed`` against
    the true window speeds."""
    if odom.t_ns.shape[0] == 0:
        raise DeepSpeedInsError("the run produced no odometry (the filter never initialised)")
    idx = np.clip(np.searchsorted(rec.truth_t_ns, odom.t_ns), 0, rec.truth_t_ns.shape[0] - 1)
    truth = rec.position_at(odom.t_ns)
    d_rot = quat_to_rotmat(rec.orientation_wxyz[idx[0]]) @ quat_to_rotmat(odom.orientation_wxyz[0]).T
    yaw = math.atan2(d_rot[1, 0], d_rot[0, 0])
    rz = np.array(
        [[math.cos(yaw), -math.sin(yaw), 0.0], [math.sin(yaw), math.cos(yaw), 0.0], [0.0, 0.0, 1.0]]
    )
    aligned = (odom.position_m - odom.position_m[0]) @ rz.T + truth[0]
    err = np.linalg.norm(aligned - truth, axis=1)
    walked = path_length_m(rec.walker_position_m[idx[0] : idx[-1] + 1])
    rmse = None
    by_mode: dict[str, float] = {}
    if speed is not None and speed.t_ns.shape[0] > 0:
        inside = (speed.t_ns - 2_000_000_000 >= rec.truth_t_ns[0]) & (speed.t_ns <= rec.truth_t_ns[-1])
        t_end = speed.t_ns[inside]
        sq = (speed.speed_mps[inside] - rec.window_speed_mps(t_end, 2.0)) ** 2
        rmse = float(np.sqrt(np.mean(sq)))
        # The mode at the middle of each window.
        mid = np.clip(np.searchsorted(rec.truth_t_ns, t_end - NS_PER_S), 0, rec.mode.shape[0] - 1)
        for k, name in enumerate(MODE_NAMES):
            sel = rec.mode[mid] == k
            if np.any(sel):
                by_mode[name] = float(np.sqrt(np.mean(sq[sel])))
    return TrackErrors(float(err[-1]), float(err.max()), walked, rmse, aligned[:, :2], by_mode)


def oracle_speeds(
    rec: SimRecording, t_end_ns: IntArray, window_s: float, sigma_mps: float = ORACLE_SIGMA_MPS
) -> list[SpeedMeasurement]:
    """The simulator's exact window speeds (total, horizontal, vertical) for the window ends
    ``t_end_ns`` ``(k,)`` whose window lies inside the truth span, each with sigma ``sigma_mps``."""
    window_ns = round(window_s * NS_PER_S)
    ends = t_end_ns[(t_end_ns - window_ns >= rec.truth_t_ns[0]) & (t_end_ns <= rec.truth_t_ns[-1])]
    total, horizontal, vertical = rec.window_speed_parts_mps(ends, window_s)
    return oracle_measurements(ends, window_ns, total, horizontal, vertical, sigma_mps=sigma_mps)


def oracle_velocities(
    rec: SimRecording, t_end_ns: IntArray, window_s: float, sigma_mps: float = ORACLE_SIGMA_MPS
) -> list[SpeedMeasurement]:
    """:func:`oracle_speeds`, each carrying the simulator's exact window velocity in the body frame at the
    window end (covariance ``sigma_mps^2 I``): what speed mode ``velocity`` applies."""
    speeds = oracle_speeds(rec, t_end_ns, window_s, sigma_mps)
    ends = np.array([m.t_end_ns for m in speeds], dtype=np.int64)
    v = rec.window_velocity_body_mps(ends, window_s)
    cov = np.eye(3) * sigma_mps**2
    return [
        dataclasses.replace(m, velocity=VelocityMeasurement(m.t_start_ns, m.t_end_ns, v[i], cov))
        for i, m in enumerate(speeds)
    ]


def _offline_run(
    walk_bag: Path,
    out_bag: Path,
    rec: SimRecording,
    options: ReplayOptions,
    speeds: Sequence[SpeedMeasurement] | None = None,
) -> tuple[ReplaySummary, TrackErrors, OdometryArrays]:
    """A baseline: the offline replay of ``walk_bag`` into ``out_bag`` (``speeds``: given instead of
    the CNN's), scored against the truth without a speed RMSE."""
    summary = replay_bag(walk_bag, out_bag, options, speeds=speeds)
    odom = read_odometry(out_bag)
    return summary, track_errors(rec, odom, None), odom


# ---------------------------------------------------------------------------------------- live run


def _node_command(module: str, params_files: list[Path], params: dict[str, str]) -> list[str]:
    cmd = [sys.executable, "-m", module, "--ros-args"]
    for path in params_files:
        cmd += ["--params-file", str(path)]
    for key, value in params.items():
        cmd += ["-p", f"{key}:={value}"]
    return cmd


def _child_env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(_REPO_ROOT), *filter(None, [env.get("PYTHONPATH")])])
    env.setdefault("PYTHONUNBUFFERED", "1")
    return env


def _wait(pred: Any, timeout_s: float, interval_s: float = 0.05) -> bool:
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            return False
        time.sleep(interval_s)
    return True


def _live_run(walk_bag: Path, out_bag: Path, logs: Path, expected: tuple[int, int], first_ns: int) -> float:
    """speed_node + ekf_node + play over DDS; records /speed and /odom into ``out_bag``; returns the
    wall time of the playback."""
    import rclpy  # noqa: PLC0415  (only inside the loopback namespace)
    from diagnostic_msgs.msg import DiagnosticArray  # noqa: PLC0415
    from geometry_msgs.msg import TwistWithCovarianceStamped  # noqa: PLC0415
    from nav_msgs.msg import Odometry  # noqa: PLC0415
    from rclpy.context import Context  # noqa: PLC0415
    from rclpy.executors import SingleThreadedExecutor  # noqa: PLC0415
    from rclpy.serialization import serialize_message  # noqa: PLC0415
    from rclpy.signals import SignalHandlerOptions  # noqa: PLC0415
    from sensor_msgs.msg import Imu  # noqa: PLC0415

    logs.mkdir(parents=True, exist_ok=True)
    config = _REPO_ROOT / "config"
    shared = [p for p in (config / "deep_speed_ins.yaml",) if p.is_file()]
    common = {"use_sim_time": "true", "imu_queue_depth": "2000"}
    commands = {
        "speed_node": _node_command(
            "deep_speed_ins.nodes.speed_node",
            shared + [p for p in (config / "speed_node.yaml",) if p.is_file()],
            common,
        ),
        "ekf_node": _node_command(
            "deep_speed_ins.nodes.ekf_node",
            shared + [p for p in (config / "ekf_node.yaml",) if p.is_file()],
            common,
        ),
    }
    procs: dict[str, subprocess.Popen[bytes]] = {}
    handles = []
    context = Context()
    rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node("deep_speed_ins_demo_recorder", context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    lock = threading.Lock()
    odom: list[Any] = []
    speeds: list[Any] = []
    imu_seen: dict[str, int] = {}

    last_status: dict[str, dict[str, str]] = {}

    def on_diagnostics(msg: Any) -> None:
        for status in msg.status:
            values = {kv.key: kv.value for kv in status.values}
            with lock:
                last_status[status.name] = values
                if status.name.endswith(": IMU input"):
                    imu_seen[status.name] = int(float(values.get("messages_in", "0")))

    def keep(store: list[Any]) -> Any:
        def callback(msg: Any) -> None:
            with lock:
                store.append(msg)

        return callback

    odom_sub = node.create_subscription(Odometry, TOPIC_ODOM, keep(odom), 20000)
    speed_sub = node.create_subscription(TwistWithCovarianceStamped, TOPIC_SPEED, keep(speeds), 2000)
    node.create_subscription(DiagnosticArray, "/diagnostics", on_diagnostics, 100)
    primer_pub = node.create_publisher(Imu, "/imu", 10)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    try:
        for name, cmd in commands.items():
            log = (logs / f"{name}.log").open("w")
            handles.append(log)
            procs[name] = subprocess.Popen(
                cmd, cwd=_REPO_ROOT, env=_child_env(), stdout=log, stderr=subprocess.STDOUT
            )

        def alive() -> None:
            for name, proc in procs.items():
                if proc.poll() is not None:
                    raise DeepSpeedInsError(
                        f"{name} exited with status {proc.returncode}; see {logs / (name + '.log')}"
                    )

        # Best-effort subscriptions may miss the first samples after discovery: NaN primers (rejected
        # and counted by the nodes) until both report IMU input.
        primer = Imu()
        primer.header.stamp.sec = max(0, first_ns // NS_PER_S - 10)
        primer.linear_acceleration.x = math.nan

        def primed() -> bool:
            alive()
            primer_pub.publish(primer)
            matched = odom_sub.get_publisher_count() > 0 and speed_sub.get_publisher_count() > 0
            with lock:
                return matched and len(imu_seen) >= 2 and all(v > 0 for v in imu_seen.values())

        if not _wait(primed, 90.0, 0.1):
            raise DeepSpeedInsError(f"the nodes did not start receiving IMU messages; see {logs}")
        play = [sys.executable, "-m", "deep_speed_ins.cli", "play", str(walk_bag), "--rate", str(LIVE_RATE)]
        # --delay: the nodes must also match play's publisher before its first best-effort sample
        # (discovery on a loaded machine can take a second or two).
        play += ["--clock", "100", "--wait-for-subscribers", "30", "--subscribers", "2", "--delay", "3.0"]
        play += ["--topics", "/imu", TOPIC_PRESSURE, "--subscribers", f"{TOPIC_PRESSURE}=1"]
        start = time.monotonic()
        with (logs / "play.log").open("w") as play_log:
            player = subprocess.run(
                play,
                cwd=_REPO_ROOT,
                env=_child_env(),
                stdout=play_log,
                stderr=subprocess.STDOUT,
                timeout=_LIVE_TIMEOUT_S,
                check=False,
            )
        wall_s = time.monotonic() - start
        if player.returncode != 0:
            raise DeepSpeedInsError(f"play exited with status {player.returncode}; see {logs / 'play.log'}")

        def complete() -> bool:
            with lock:
                return len(odom) >= expected[0] and len(speeds) >= expected[1]

        _wait(complete, 30.0)
        time.sleep(1.0)  # a last round of diagnostics
        with lock:
            odom_msgs, speed_msgs = list(odom), list(speeds)
            (logs / "diagnostics.json").write_text(json.dumps(last_status, indent=2, sort_keys=True) + "\n")
    finally:
        # One node after the other (SIGINT: they exit 0): two participants leaving at once can deadlock
        # Fast DDS's participant deletion (nodes.node_main.TEARDOWN_TIMEOUT_S).
        for proc in procs.values():
            if proc.poll() is None:
                proc.send_signal(2)
            try:
                proc.wait(timeout=10.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        for handle in handles:
            handle.close()
        executor.shutdown(timeout_sec=2.0)
        spinner.join(timeout=5.0)
        node.destroy_node()  # type: ignore[no-untyped-call]
        rclpy.utilities.try_shutdown(context=context)
    with BagWriter(out_bag) as writer:
        batches = []
        for topic, msgtype, msgs in (
            (TOPIC_SPEED, MSGTYPE_SPEED, speed_msgs),
            (TOPIC_ODOM, MSGTYPE_ODOMETRY, odom_msgs),
        ):
            stamps = np.array([stamp_to_ns(m.header.stamp) for m in msgs], np.int64)
            batches.append((topic, msgtype, stamps, [serialize_message(m) for m in msgs]))
        writer.write_raw(batches)
    return wall_s


# -------------------------------------------------------------------------------------------- plot


def _plot(
    path: Path, rec: SimRecording, runs: dict[str, tuple[TrackErrors, OdometryArrays, SpeedArrays | None]]
) -> None:
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt  # noqa: PLC0415

    fig, (ax_xy, ax_v) = plt.subplots(1, 2, figsize=(13, 5.5))
    ax_xy.plot(rec.position_m[:, 0], rec.position_m[:, 1], "k-", lw=2, label="ground truth")
    for (label, (errors, _, _)), style in zip(
        runs.items(), ("C0-", "C3--", "C2:", "C1-.", "C4-"), strict=False
    ):
        ax_xy.plot(
            errors.aligned_xy_m[:, 0],
            errors.aligned_xy_m[:, 1],
            style,
            label=f"{label} ({errors.final_percent:.1f} % end error)",
        )
    ax_xy.set(xlabel="east (m)", ylabel="north (m)", title="Trajectory (aligned at the first filter output)")
    ax_xy.axis("equal")
    ax_xy.legend(loc="best", fontsize=8)
    t0 = rec.truth_t_ns[0]
    ends = np.arange(t0 + 2_000_000_000, rec.truth_t_ns[-1] + 1, 500_000_000)
    ax_v.plot((ends - t0) / 1e9, rec.window_speed_mps(ends, 2.0), "k-", lw=2, label="true window speed")
    for (label, (errors, odom, speed)), color in zip(
        runs.items(), ("C0", "C3", "C2", "C1", "C4"), strict=False
    ):
        if speed is not None:
            rmse = f", RMSE {errors.speed_rmse_mps:.2f} m/s" if errors.speed_rmse_mps is not None else ""
            ax_v.plot(
                (speed.t_ns - t0) / 1e9,
                speed.speed_mps,
                "o",
                color=color,
                ms=3,
                label=f"CNN speed ({label}{rmse})",
            )
        v = np.linalg.norm(odom.velocity_body_mps, axis=1)
        ax_v.plot(
            (odom.t_ns - t0) / 1e9, v, "-", color=color, lw=0.6, alpha=0.6, label=f"filter |v| ({label})"
        )
    ax_v.set(xlabel="time (s)", ylabel="speed (m/s)", title="Speed")
    ax_v.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# --------------------------------------------------------------------------------------------- run


def run(out: Path, seed: int = 0, live: bool | None = None) -> int:
    """The demonstration (module docstring); ``live`` None: live inside the loopback namespace."""
    use_live = os.environ.get("DEEP_SPEED_INS_NETNS") == "1" if live is None else live
    out.mkdir(parents=True, exist_ok=True)
    bags = {
        name: out / name for name in (DEMO_BAG_NAME, ODOMETRY_BAG_NAME, BASELINE_BAG_NAME, ORACLE_BAG_NAME)
    }
    for bag in bags.values():
        _remove_old_bag(bag)
    recording = simulate(DEMO_SCENARIO, DEMO_DURATION_S, seed=seed)
    summary = write_recording(bags[DEMO_BAG_NAME], recording, storage="mcap", barometer=True)
    print(describe_recording(summary, recording))
    segments = "; ".join(
        f"{s.kind} {s.duration_s:.1f} s" for s in recording.segments if s.end_ns > s.start_ns
    )
    print(f"Schedule: {segments}.")

    reference = out / ".offline_reference.mcap"  # live mode: the offline replay to compare with
    _remove_old_bag(reference)
    try:
        offline = replay_bag(
            bags[DEMO_BAG_NAME],
            reference if use_live else bags[ODOMETRY_BAG_NAME],
            ReplayOptions(speed_mode="cnn"),
        )
        if use_live:
            wall_s = _live_run(
                bags[DEMO_BAG_NAME],
                bags[ODOMETRY_BAG_NAME],
                out / "logs",
                (int(offline.messages_out.get(TOPIC_ODOM, 0)), int(offline.messages_out.get(TOPIC_SPEED, 0))),
                int(recording.imu_t_ns[0]),
            )
            mode = f"live: speed_node + ekf_node over DDS, the bag played at {LIVE_RATE:g}x with /clock"
            print(f"Live run took {wall_s:.1f} s of wall time.", file=sys.stderr)
            reference_odom = read_odometry(reference)
        else:
            mode = "offline replay (the nodes' core; DDS runs only inside scripts/loopback_ns.sh)"
        baseline, base_errors, base_odom = _offline_run(
            bags[DEMO_BAG_NAME], bags[BASELINE_BAG_NAME], recording, ReplayOptions(speed_mode="constant")
        )
    finally:
        if reference.is_dir():
            shutil.rmtree(reference)
        else:
            reference.unlink(missing_ok=True)
    odom, speed = read_odometry(bags[ODOMETRY_BAG_NAME]), read_speed(bags[ODOMETRY_BAG_NAME])
    cnn_options = ReplayOptions(speed_mode="cnn")
    oracle, oracle_errors, oracle_odom = _offline_run(
        bags[DEMO_BAG_NAME],
        bags[ORACLE_BAG_NAME],
        recording,
        cnn_options,
        oracle_speeds(recording, speed.t_ns, cnn_options.stream.window_s),
    )
    vel_bag = out / ORACLE_VELOCITY_BAG_NAME
    _remove_old_bag(vel_bag)
    oracle_v, oracle_v_errors, oracle_v_odom = _offline_run(
        bags[DEMO_BAG_NAME],
        vel_bag,
        recording,
        ReplayOptions(speed_mode="velocity"),
        oracle_velocities(recording, speed.t_ns, cnn_options.stream.window_s),
    )
    cnn_v_bag = out / VELOCITY_BAG_NAME
    _remove_old_bag(cnn_v_bag)
    cnn_v: tuple[ReplaySummary, TrackErrors, OdometryArrays] | None = None
    from deep_speed_ins.speed.model_file import default_velocity_model_path  # noqa: PLC0415

    try:
        default_velocity_model_path()
    except ModelFileError as err:
        print(f"No velocity model ({err}): the CNN velocity run is skipped.", file=sys.stderr)
    else:
        cnn_v = _offline_run(bags[DEMO_BAG_NAME], cnn_v_bag, recording, ReplayOptions(speed_mode="velocity"))
    cnn_errors = track_errors(recording, odom, speed)
    runs = {
        "CNN speed": (cnn_errors, odom, speed),
        "constant 0.75 m/s": (base_errors, base_odom, None),
        "oracle speed": (oracle_errors, oracle_odom, None),
        "oracle velocity": (oracle_v_errors, oracle_v_odom, None),
    }
    if cnn_v is not None:
        runs["CNN velocity"] = (cnn_v[1], cnn_v[2], None)
    _plot(out / PLOT_NAME, recording, runs)
    agreement = None
    if use_live and reference_odom.t_ns.shape == odom.t_ns.shape:
        agreement = float(np.linalg.norm(odom.position_m[-1] - reference_odom.position_m[-1]))
    elif use_live:
        print(
            f"warning: the live run recorded {odom.t_ns.shape[0]} odometry messages, the offline replay "
            f"{reference_odom.t_ns.shape[0]}",
            file=sys.stderr,
        )
    report = {
        "mode": "live" if use_live else "offline",
        "walked_m": round(cnn_errors.walked_m, 3),
        "cnn": _errors_dict(cnn_errors),
        "constant_baseline": _errors_dict(base_errors),
        "oracle": {**_errors_dict(oracle_errors), "sigma_mps": ORACLE_SIGMA_MPS},
        "oracle_velocity": {**_errors_dict(oracle_v_errors), "sigma_mps": ORACLE_SIGMA_MPS},
        "odometry_messages": int(odom.t_ns.shape[0]),
        "speed_messages": int(speed.t_ns.shape[0]),
        "live_vs_offline_final_m": agreement,
        "offline_replay_warnings": list(offline.warnings),
        "baseline_warnings": list(baseline.warnings),
        "oracle_warnings": list(oracle.warnings),
        "oracle_velocity_warnings": list(oracle_v.warnings),
    }
    if cnn_v is not None:
        report["cnn_velocity"] = _errors_dict(cnn_v[1])
        report["cnn_velocity_warnings"] = list(cnn_v[0].warnings)
    (out / SUMMARY_NAME).write_text(json.dumps(report, indent=2) + "\n")
    print(f"Run: {mode}; {odom.t_ns.shape[0]} odometry and {speed.t_ns.shape[0]} speed messages.")
    print(
        f"CNN speed: speed RMSE {cnn_errors.speed_rmse_mps:.3f} m/s against the true 2 s window speeds; "
        f"final position error {cnn_errors.final_m:.2f} m ({cnn_errors.final_percent:.1f} % of "
        f"{cnn_errors.walked_m:.1f} m walked), largest {cnn_errors.max_m:.2f} m."
    )
    modes = ", ".join(f"{name} {value:.3f}" for name, value in cnn_errors.speed_rmse_by_mode_mps.items())
    print(f"CNN speed RMSE by motion mode (m/s): {modes}.")
    print(
        f"Constant 0.75 m/s baseline (offline replay): final position error {base_errors.final_m:.2f} m "
        f"({base_errors.final_percent:.1f} %), largest {base_errors.max_m:.2f} m."
    )
    print(
        f"Oracle speeds (the simulator's exact window speeds, sigma {ORACLE_SIGMA_MPS:g} m/s, offline "
        "replay; the bound any speed model can give this filter): final position error "
        f"{oracle_errors.final_m:.2f} m ({oracle_errors.final_percent:.1f} %), largest "
        f"{oracle_errors.max_m:.2f} m."
    )
    print(
        f"Oracle velocity (the exact window velocity in the body frame, sigma {ORACLE_SIGMA_MPS:g} m/s per "
        "axis, speed mode velocity: the bound of a learned direction of motion): final position error "
        f"{oracle_v_errors.final_m:.2f} m ({oracle_v_errors.final_percent:.1f} %), largest "
        f"{oracle_v_errors.max_m:.2f} m."
    )
    if cnn_v is not None:
        e = cnn_v[1]
        print(
            "CNN velocity (the shipped velocity model's window velocities, speed mode velocity, offline "
            f"replay): final position error {e.final_m:.2f} m ({e.final_percent:.1f} %), "
            f"largest {e.max_m:.2f} m."
        )
    if agreement is not None:
        print(f"Live and offline runs end {agreement * 1000:.1f} mm apart (the same core).")
    print(
        f"Wrote {bags[ODOMETRY_BAG_NAME]}, {bags[BASELINE_BAG_NAME]}, {bags[ORACLE_BAG_NAME]}, {vel_bag}, "
        + (f"{cnn_v_bag}, " if cnn_v is not None else "")
        + f"{out / PLOT_NAME}, {out / SUMMARY_NAME}."
    )
    return 0


def _errors_dict(e: TrackErrors) -> dict[str, float | None]:
    return {
        "final_position_error_m": round(e.final_m, 4),
        "final_position_error_percent": round(e.final_percent, 3),
        "max_position_error_m": round(e.max_m, 4),
        "speed_rmse_mps": None if e.speed_rmse_mps is None else round(e.speed_rmse_mps, 4),
        **{f"speed_rmse_{k}_mps": round(v, 4) for k, v in e.speed_rmse_by_mode_mps.items()},
    }
