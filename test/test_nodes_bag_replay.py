"""A simulated walk bag played over DDS (``deep-speed-ins play``, with /clock) into speed_node and ekf_node
running as processes, recorded, and checked: against the simulator's ground truth, and against the
offline ``replay`` of the same bag (the same core, deep_speed_ins.pipeline, so they must agree).

Agreement: the nodes apply each speed when it arrives (inference and DDS latency) by the filter's
rollback, the replay right after the sample at its window end; both reach the same state once a speed is
in. Speeds agree to float32 rounding (torch's results depend on the batch: the node batches the windows
it finds queued, the replay a chunk's worth), which the filter can amplify to centimetres.

Run inside the loopback-only namespace: ``scripts/loopback_ns.sh .venv/bin/python -m pytest -q
test/test_nodes_bag_replay.py``.
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass

import numpy as np
import pytest
from test_nodes_harness import NodeProcess, RosTester, node_command, wait_until
from test_replay_harness import tiny_model, walk, write_imu_bag

from deep_speed_ins.bags.messages import stamp_to_ns
from deep_speed_ins.bags.reader import OdometryArrays, SpeedArrays, read_odometry, read_speed
from deep_speed_ins.errors import ModelFileError
from deep_speed_ins.geometry import quat_to_rotmat
from deep_speed_ins.replay.bag_replay import replay_bag
from deep_speed_ins.replay.options import ReplayOptions
from deep_speed_ins.replay.summary import ReplaySummary
from deep_speed_ins.sim.simulator import SimRecording
from deep_speed_ins.speed.model_file import default_model_path

RATE = 1.0  # real time: on the shared 2-core machine a faster playback makes speeds arrive late
BAG_S = 30.0
FAST_DIAGNOSTICS = {"diagnostics_period_s": 0.25, "no_input_timeout_s": 5.0}
# The fallback to the constant pseudo-speed is tested in test_nodes_ekf / test_replay_pipeline; here a
# speed node lagging on a busy machine must not trigger it, or live and offline would differ by design.
SPEED_TIMEOUT_S = 10.0


@dataclass
class NodesRun:
    rec: SimRecording
    shipped_model: bool
    live_odom: OdometryArrays
    live_speed: SpeedArrays
    offline_odom: OdometryArrays
    offline_speed: SpeedArrays
    offline: ReplaySummary
    live_fallbacks: int
    statuses: dict[str, dict[str, str]]
    logs: dict[str, str]
    exits: dict[str, int]

    def accounting(self) -> str:
        """Where messages went, stage by stage: play's /imu, each node's intake (received, inferred
        missing, DDS-reported lost), the EKF's odometry published, and the recorder's."""
        played = next((line for line in self.logs.get("play", "").splitlines() if "Played" in line), "?")
        parts = [f"play: {played.strip()}"]
        for node in ("speed_node", "ekf_node"):
            v = self.statuses.get(f"/{node}: IMU input", {})
            parts.append(
                f"{node}: messages_in {v.get('messages_in')}, imu_missing {v.get('imu_missing')}, "
                f"dds_messages_lost {v.get('dds_messages_lost')}, rejected {v.get('rejected_total')}, "
                f"gaps {v.get('gaps')}"
            )
        f = self.statuses.get("/ekf_node: filter", {})
        parts.append(
            f"ekf_node: odom_published {f.get('odom_published')}, initializations "
            f"{f.get('filter_initializations')}; recorder: {self.live_odom.t_ns.shape[0]} odometry of "
            f"{int(self.offline.counters['odometry_out'])} offline, {self.live_speed.t_ns.shape[0]} speeds"
        )
        return "; ".join(parts)


def _odometry_arrays(msgs: list) -> OdometryArrays:  # type: ignore[type-arg]
    n = len(msgs)
    t = np.array([stamp_to_ns(m.header.stamp) for m in msgs], dtype=np.int64)
    p = np.array([[m.pose.pose.position.x, m.pose.pose.position.y, m.pose.pose.position.z] for m in msgs])
    q = np.array(
        [
            [
                m.pose.pose.orientation.w,
                m.pose.pose.orientation.x,
                m.pose.pose.orientation.y,
                m.pose.pose.orientation.z,
            ]
            for m in msgs
        ]
    )
    v = np.array([[m.twist.twist.linear.x, m.twist.twist.linear.y, m.twist.twist.linear.z] for m in msgs])
    w = np.array([[m.twist.twist.angular.x, m.twist.twist.angular.y, m.twist.twist.angular.z] for m in msgs])
    pc = np.array([np.asarray(m.pose.covariance).reshape(6, 6) for m in msgs]).reshape(n, 6, 6)
    tc = np.array([np.asarray(m.twist.covariance).reshape(6, 6) for m in msgs]).reshape(n, 6, 6)
    frame = msgs[0].header.frame_id if msgs else ""
    child = msgs[0].child_frame_id if msgs else ""
    return OdometryArrays(t, p, q, v, w, pc, tc, frame, child)


def _speed_arrays(msgs: list) -> SpeedArrays:  # type: ignore[type-arg]
    t = np.array([stamp_to_ns(m.header.stamp) for m in msgs], dtype=np.int64)
    lin = np.array([[m.twist.twist.linear.x, m.twist.twist.linear.y, m.twist.twist.linear.z] for m in msgs])
    cov = np.array([np.asarray(m.twist.covariance) for m in msgs])
    frame = msgs[0].header.frame_id if msgs else ""
    return SpeedArrays(t, lin[:, 0], cov[:, 0], lin[:, 1], cov[:, 7], lin[:, 2], cov[:, 14], frame)


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> NodesRun:
    """The live run, once: a node that loses IMU samples fails the tests below (the start-up losses a
    repeat once covered came from rclpy's MultiThreadedExecutor starving the intake; the nodes spin a
    SingleThreadedExecutor now)."""
    return _run_once(tmp_path_factory)


def _run_once(tmp_path_factory: pytest.TempPathFactory) -> NodesRun:
    from geometry_msgs.msg import TwistWithCovarianceStamped
    from nav_msgs.msg import Odometry
    from sensor_msgs.msg import Imu

    tmp = tmp_path_factory.mktemp("bag_replay_nodes")
    # Standing (the filters initialise), walking with stops; phone-grade noise, jitter, dropouts.
    rec = walk(BAG_S, seed=11, scenario="walk_stops")
    bag = write_imu_bag(tmp / "walk", rec)
    try:
        model = default_model_path()
        shipped = True
    except ModelFileError:
        model = tiny_model(tmp / "tiny.safetensors")  # agreement still holds; accuracy is skipped
        shipped = False
    offline = replay_bag(
        bag, tmp / "offline", ReplayOptions(model_path=model, speed_timeout_s=SPEED_TIMEOUT_S)
    )
    assert offline.complete, offline.format()

    # A deep IMU queue (20 s at RATE): a node stalled by a busy machine catches up instead of losing samples.
    params = {"use_sim_time": True, "imu_queue_depth": 2000, **FAST_DIAGNOSTICS}
    nodes = {
        "speed": NodeProcess(
            node_command("deep_speed_ins.nodes.speed_node", {**params, "model_path": str(model)}),
            tmp / "speed.log",
        ),
        "ekf": NodeProcess(
            node_command("deep_speed_ins.nodes.ekf_node", {**params, "speed_timeout_s": SPEED_TIMEOUT_S}),
            tmp / "ekf.log",
        ),
    }
    tester = RosTester("bag_replay_recorder")
    player: NodeProcess | None = None
    try:
        odom = tester.collect(Odometry, "/odom", depth=20000)
        speed = tester.collect(TwistWithCovarianceStamped, "/speed", depth=2000)
        primer_pub = tester.publisher(Imu, "/imu")
        ready = wait_until(
            lambda: (
                (
                    tester.node.count_subscribers("/imu") >= 2  # both nodes
                    and tester.node.count_publishers("/odom") >= 1
                    and tester.node.count_publishers("/speed") >= 1
                )
                or not all(n.running for n in nodes.values())
            ),
            90.0,
        )
        for name, node in nodes.items():
            assert node.running, f"{name} died:\n{node.log()}"
        assert ready, "nodes did not come up"
        # Best-effort subscriptions may miss the first samples after discovery: send NaN primers (the
        # nodes reject and count them) until both nodes' diagnostics show IMU input.
        nan_imu = Imu()
        nan_imu.header.stamp.sec = int(rec.imu_t_ns[0] // 1_000_000_000) - 10
        nan_imu.linear_acceleration.x = math.nan

        def primed() -> bool:
            primer_pub.publish(nan_imu)
            statuses = [tester.latest_status(f"/{n}: IMU input") for n in ("speed_node", "ekf_node")]
            return all(s is not None and s.number("messages_in") > 0 for s in statuses)

        assert wait_until(primed, 30.0, 0.05), "no IMU primer reached the nodes"
        cmd = [
            sys.executable,
            "-m",
            "deep_speed_ins.cli",
            "play",
            str(bag),
            "--rate",
            str(RATE),
            "--clock",
            "100",
        ]
        # Both nodes must match play's /imu publisher (/ground_truth/odom has no subscriber: not played,
        # it made play wait its whole timeout), and --delay: they must also accept its first samples.
        wait = ["--topics", "/imu", "--wait-for-subscribers", "20", "--subscribers", "2", "--delay", "2.0"]
        player = NodeProcess([*cmd, *wait], tmp / "play.log")
        assert player.wait(BAG_S / RATE + 60.0) == 0, player.log()
        last = int(offline.counters["odometry_out"])
        wait_until(lambda: len(odom) >= last and len(speed) >= offline.messages_out["/speed"], 30.0)
        time.sleep(0.5)  # anything beyond (there must be nothing) arrives too
        live_odom, live_speed = _odometry_arrays(odom.items), _speed_arrays(speed.items)
        filter_status = tester.latest_status("/ekf_node: filter")
        fallbacks = -1 if filter_status is None else int(filter_status.number("fallback_entries"))
        statuses = {
            name: ({} if (st := tester.latest_status(name)) is None else st.values)
            for name in (
                "/ekf_node: filter",
                "/ekf_node: IMU input",
                "/speed_node: IMU input",
                "/speed_node: speed inference",
            )
        }
    finally:
        tester.close()
        if player is not None:
            player.kill()
    exits = {name: node.stop()[0] for name, node in nodes.items()}
    logs = {name: node.log() for name, node in nodes.items()}
    logs["play"] = "" if player is None else player.log()
    for node in nodes.values():
        node.kill()
    return NodesRun(
        rec=rec,
        shipped_model=shipped,
        live_odom=live_odom,
        live_speed=live_speed,
        offline_odom=read_odometry(tmp / "offline"),
        offline_speed=read_speed(tmp / "offline"),
        offline=offline,
        live_fallbacks=fallbacks,
        statuses=statuses,
        logs=logs,
        exits=exits,
    )


@pytest.mark.dds
def test_live_odometry_is_complete_monotonic_and_finite(run: NodesRun) -> None:
    print(run.accounting())
    live, offline = run.live_odom, run.offline_odom
    assert live.t_ns.shape[0] == offline.t_ns.shape[0] > 2800, run.accounting()
    np.testing.assert_array_equal(live.t_ns, offline.t_ns)  # one row per grid sample after the initialisation
    assert np.all(np.diff(live.t_ns) == 10_000_000)
    assert (live.frame_id, live.child_frame_id) == ("odom", "base_link")
    for arr in (live.position_m, live.orientation_wxyz, live.velocity_body_mps, live.pose_covariance):
        assert np.all(np.isfinite(arr))
    np.testing.assert_allclose(np.linalg.norm(live.orientation_wxyz, axis=1), 1.0, atol=1e-9)
    assert run.exits == {"speed": 0, "ekf": 0}, run.logs


@pytest.mark.dds
def test_live_speeds_equal_the_offline_replay(run: NodesRun) -> None:
    live, offline = run.live_speed, run.offline_speed
    missing = sorted(set(offline.t_ns.tolist()) - set(live.t_ns.tolist()))
    inputs = {
        k: {f: v.get(f) for f in ("messages_in", "gaps", "grid_lost", "rejected_total")}
        for k, v in run.statuses.items()
        if "IMU" in k
    }
    assert not missing, ((np.array(missing) - int(run.rec.truth_t_ns[0])) / 1e9, inputs)
    np.testing.assert_array_equal(live.t_ns, offline.t_ns)
    t0, hop = int(run.rec.truth_t_ns[0]), 500_000_000
    expected = np.arange(t0 + 2_000_000_000, int(run.rec.imu_t_ns[-1]) + 1, hop)  # every window end from 2 s
    np.testing.assert_array_equal(live.t_ns, expected)
    np.testing.assert_allclose(live.speed_mps, offline.speed_mps, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(live.variance_mps2, offline.variance_mps2, rtol=1e-4, atol=1e-9)


@pytest.mark.dds
def test_live_odometry_agrees_with_the_offline_replay(run: NodesRun) -> None:
    """Once a speed is in, live and offline hold the same state, up to the speeds themselves: the node
    runs the network on the windows it finds queued (usually one), the replay on a chunk's worth, and
    torch's results depend on the batch in the 7th digit. The filter amplifies that (gate and stillness
    decisions near their thresholds can flip), so the runs end within centimetres rather than bit for
    bit: measured 0-8 cm final over this 22 m walk, 0 when the node's batches reproduce the replay's
    numbers. The last row of a hop (10 ms before the next window end) agrees to 1 mm when that hop's
    speed arrived within the hop and no decision flipped yet: measured 64-100 % of hops. In-flight rows
    lack one update, up to about 0.5 m here (RMS over all rows 0.005-0.11 m alone, 0.25 m with a max of
    1.28 m in a loaded CI run, where speeds arrived hops late): how far they stray depends on the
    machine's latency, so that RMS is printed, not asserted. Asserted: the runs end together, and most
    hop ends (settled rows) agree to centimetres."""
    assert run.live_fallbacks == 0, "the speed node fell more than 10 s behind: the machine is overloaded"
    live, offline = run.live_odom, run.offline_odom
    diff = np.linalg.norm(live.position_m - offline.position_m, axis=1)
    hop_last = (live.t_ns + 10_000_000) % 500_000_000 == 0
    hop_last &= live.t_ns > run.offline_speed.t_ns[0]
    agree = diff[hop_last] < 1e-3
    rms = float(np.sqrt(np.mean(diff**2)))
    print(
        f"live vs offline: {np.mean(agree) * 100:.0f} % of {agree.shape[0]} hop ends within 1 mm, "
        f"max {diff.max():.3f} m, RMS {rms:.3f} m, final {diff[-1] * 1e3:.3f} mm"
    )
    # The share of hop ends within 1 mm depends on how the node's inference batches fell (scheduling),
    # so it is reported above, not asserted; the bounds below hold on every run.
    wanted = (
        "messages_in",
        "filter_speed_too_late",
        "filter_speed_applied",
        "fallback_entries",
        "filter_rollbacks",
    )
    details = {k: {f: v[f] for f in wanted if f in v} for k, v in run.statuses.items()}
    assert float(diff[-1]) < 0.2, details
    # A filter that diverged from the replay (not merely lagging it) misses this on most hop ends.
    assert float(np.median(diff[hop_last])) < 0.05, details


@pytest.mark.dds
def test_live_run_tracks_the_ground_truth(run: NodesRun) -> None:
    """Bounds with the shipped model (trained on real phone data; leave-sequences-out speed RMSE 0.17
    m/s). Measured on this walk: speed RMSE 0.16 m/s, final error 0.7 m of 22 m walked. The speed bound
    0.3 m/s is well below a constant-speed guess (about 0.6 m/s here, standing included) and the
    trajectory, aligned to the truth at the filter's first row (the heading is unobservable), must end
    within 10 % of the distance walked (the constant pseudo-speed ends at 8-30 % on such walks)."""
    if not run.shipped_model:
        pytest.skip("no shipped speed model: ground-truth bounds need the trained network")
    rec = run.rec
    truth_speed = rec.window_speed_mps(run.live_speed.t_ns, 2.0)
    rmse = float(np.sqrt(np.mean((run.live_speed.speed_mps - truth_speed) ** 2)))
    live = run.live_odom
    idx = np.searchsorted(rec.truth_t_ns, live.t_ns)
    d_rot = quat_to_rotmat(rec.orientation_wxyz[idx[0]]) @ quat_to_rotmat(live.orientation_wxyz[0]).T
    yaw = np.arctan2(d_rot[1, 0], d_rot[0, 0])
    rz = np.array([[np.cos(yaw), -np.sin(yaw), 0.0], [np.sin(yaw), np.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
    aligned = (live.position_m - live.position_m[0]) @ rz.T + rec.position_m[idx[0]]
    err = np.linalg.norm(aligned - rec.position_m[idx], axis=1)
    walked = float(
        np.sum(np.linalg.norm(np.diff(rec.walker_position_m[idx[0] : idx[-1] + 1], axis=0), axis=1))
    )
    print(f"live run: speed RMSE {rmse:.3f} m/s, final error {err[-1]:.2f} m of {walked:.1f} m walked")
    assert rmse < 0.3
    assert err[-1] < 0.10 * walked
