"""ekf_node as a real process over DDS: odometry frames/stamps/covariances, tracking, split topics,
bad data, the speed-timeout fallback, sim time, looped bags, forward gaps, exit; no torch import.

The speed source is the simulator's exact window speed (published on ``speed`` by the test, a little
late as a real speed node would be), so tracking can be bounded: the speed constrains the distance
walked in every 2 s window, so the odometry's window speeds must match the truth closely, and the
distance from the start must match within a few percent (heading, unobservable without a compass,
is not bounded here). The exact check is that the node equals the core run offline on the same
inputs: the filter applies late speeds by rollback, so once every speed is in, the node's state is
that of the offline filter which applied each speed on time.
"""

from __future__ import annotations

import math
import signal
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from geometry_msgs.msg import AccelStamped, TwistWithCovarianceStamped, Vector3Stamped
from nav_msgs.msg import Odometry
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import Imu
from test_nodes_harness import (
    NodeProcess,
    RosTester,
    Status,
    accel_msg,
    chunks,
    flow,
    gyro_msg,
    imu_msg,
    modules_imported_by,
    node_command,
    prime,
    require_dds,
    wait_published,
    wait_subscribed,
)

from deep_speed_ins.bags.messages import stamp_to_ns
from deep_speed_ins.ekf.config import EkfConfig, SpeedMode
from deep_speed_ins.ekf.filter import InsEkf
from deep_speed_ins.ekf.records import OdometryEstimate, SpeedMeasurement, VelocityMeasurement
from deep_speed_ins.geometry import quat_from_euler_rpy, quat_to_euler_rpy, quat_to_rotmat
from deep_speed_ins.imu.config import ImuStreamConfig
from deep_speed_ins.imu.stream import ImuStream
from deep_speed_ins.nodes.conversions import ns_to_stamp, velocity_measurement_to_msg
from deep_speed_ins.sim.simulator import SimRecording, simulate

EKF_NODE = "deep_speed_ins.nodes.ekf_node"
HOP_NS = 500_000_000
WINDOW_NS = 2_000_000_000
PERIOD_NS = 10_000_000
SPEED_DELAY_NS = 100_000_000
SPEED_VARIANCE_MPS2 = 0.01
VELOCITY_COVARIANCE = np.eye(3) * 0.01
FAST_DIAGNOSTICS = {"diagnostics_period_s": 0.25, "no_input_timeout_s": 0.5}
INJECT = {"nan": 6, "ooo": 4, "dup": 3}
NAN_SPEEDS = 2
DEVICE_TO_BODY_RPY_RAD = (0.3, -0.2, 1.0)
STANDARD_GRAVITY_MPS2 = 9.80665


def speed_msg(
    t_end_ns: int, speed_mps: float, variance_mps2: float = SPEED_VARIANCE_MPS2
) -> TwistWithCovarianceStamped:
    """A speed message as speed_node publishes it, without horizontal/vertical parts."""
    msg = TwistWithCovarianceStamped()
    msg.header.stamp = ns_to_stamp(t_end_ns)
    msg.header.frame_id = "phone_imu"
    msg.twist.twist.linear.x = float(speed_mps)
    msg.twist.twist.linear.y = math.nan
    msg.twist.twist.linear.z = math.nan
    cov = np.zeros(36)
    cov[0], cov[7], cov[14] = variance_mps2, -1.0, -1.0
    msg.twist.covariance = cov
    return msg


def window_ends(rec: SimRecording, last_ns: int) -> np.ndarray:
    first = int(rec.imu_t_ns[0]) + WINDOW_NS
    return np.arange(-(-first // HOP_NS) * HOP_NS, last_ns + 1, HOP_NS, dtype=np.int64)


@dataclass
class EkfRun:
    rec: SimRecording
    yaw0_rad: float
    odom: dict[str, list[Odometry]]
    offline_final: OdometryEstimate
    offline_velocity_final: OdometryEstimate
    offline_odom_count: int
    statuses: dict[str, list[Status]]
    primers: dict[str, dict[str, int]]
    speeds_sent: int
    exits: dict[str, tuple[int, float]]
    logs: dict[str, str]


def _offline(
    rec: SimRecording,
    inject: dict[int, str],
    ends: np.ndarray,
    speeds: np.ndarray,
    yaw0: float,
    *,
    velocities: np.ndarray | None = None,
) -> tuple[OdometryEstimate, int, int]:
    """The core on the same IMU messages (injections included) with every speed applied on time.

    Returns the final estimate, the number of estimates (one per grid sample once initialised) and the
    stamp of the first one. ``velocities`` (k, 3): speed mode velocity with these window velocities.
    """
    stream = ImuStream(ImuStreamConfig(max_stream_lag_s=1.0), emit_windows=False)
    mode = SpeedMode.CNN if velocities is None else SpeedMode.VELOCITY
    ekf = InsEkf(EkfConfig(initial_yaw_rad=yaw0, speed_mode=mode))
    by_end = dict(zip(ends.tolist(), speeds.tolist(), strict=True))
    vel_by_end = {} if velocities is None else dict(zip(ends.tolist(), velocities, strict=True))
    published = 0
    first_ns = -1
    for i in range(rec.imu_t_ns.shape[0]):
        t = int(rec.imu_t_ns[i])
        g, a = rec.gyro_rad_s[i], rec.accel_mps2[i]
        stream.push_imu(t, g, a)
        if i in inject:
            _push_injection(stream, inject[i], t, g, a)
        samples = stream.pop_samples()
        for k in range(samples.t_ns.shape[0]):
            ts = int(samples.t_ns[k])
            ekf.on_imu(ts, samples.gyro_rad_s[k], samples.accel_mps2[k])
            if ts in vel_by_end:
                ekf.on_velocity(VelocityMeasurement(ts - WINDOW_NS, ts, vel_by_end[ts], VELOCITY_COVARIANCE))
            elif ts in by_end:
                ekf.on_speed(SpeedMeasurement(ts - WINDOW_NS, ts, by_end[ts], SPEED_VARIANCE_MPS2))
            if ekf.initialized:
                published += 1
                first_ns = ts if first_ns < 0 else first_ns
    return ekf.estimate(), published, first_ns


def _push_injection(stream: ImuStream, kind: str, t: int, g: np.ndarray, a: np.ndarray) -> None:
    if kind == "nan":
        stream.push_imu(t + 1_000_000, g, [math.nan, a[1], a[2]])
    elif kind == "ooo":
        stream.push_imu(t - 300_000_000, g, a)
    elif kind == "dup":
        stream.push_imu(t, g, a)


def _injection_plan(n: int) -> dict[int, str]:
    rng = np.random.default_rng(3)
    kinds = [k for k, count in INJECT.items() for _ in range(count)]
    picks = sorted(rng.choice(np.arange(300, n - 300), len(kinds), replace=False).tolist())
    rng.shuffle(kinds)
    return dict(zip(picks, kinds, strict=True))


@pytest.fixture(scope="module")
def ekf_run(tmp_path_factory: pytest.TempPathFactory) -> EkfRun:
    require_dds()
    tmp = tmp_path_factory.mktemp("ekf_nodes")
    rec = simulate("walk", 31.0, seed=2)
    yaw0 = float(quat_to_euler_rpy(rec.orientation_wxyz[0])[2])
    main_end = int(rec.imu_t_ns[0]) + 30 * 1_000_000_000
    ends = window_ends(rec, main_end)
    speeds = rec.window_speed_mps(ends, WINDOW_NS / 1e9)
    n = rec.imu_t_ns.shape[0]
    inject = _injection_plan(n)
    offline_final, offline_count, first_odom_ns = _offline(rec, inject, ends, speeds, yaw0)
    velocities = rec.window_velocity_body_mps(ends, WINDOW_NS / 1e9)
    offline_vel_final, _, _ = _offline(rec, inject, ends, speeds, yaw0, velocities=velocities)

    common = {"initial_yaw_rad": yaw0, **FAST_DIAGNOSTICS}
    nodes = {
        "imu": NodeProcess(node_command(EKF_NODE, common, {"odom": "odom_imu"}, "ekf_imu"), tmp / "imu.log"),
        "split": NodeProcess(
            node_command(
                EKF_NODE,
                {
                    **common,
                    "input_mode": "split",
                    "accel_msg_type": "accel_stamped",
                    "gyro_msg_type": "vector3_stamped",
                    "device_to_body_rpy_rad": list(DEVICE_TO_BODY_RPY_RAD),
                },
                {"odom": "odom_split", "speed": "speed_split"},
                "ekf_split",
            ),
            tmp / "split.log",
        ),
        "vel": NodeProcess(
            node_command(
                EKF_NODE,
                {**common, "speed_mode": "velocity"},
                {"odom": "odom_vel", "velocity": "velocity_vel"},
                "ekf_vel",
            ),
            tmp / "vel.log",
        ),
    }
    tester = RosTester("ekf_tester")
    try:
        odom = {key: tester.collect(Odometry, f"odom_{key}", depth=5000) for key in nodes}
        imu_pub = tester.publisher(Imu, "imu")
        accel_pub = tester.publisher(AccelStamped, "accel")
        gyro_pub = tester.publisher(Vector3Stamped, "gyro")
        speed_pubs = {
            "imu": tester.publisher(TwistWithCovarianceStamped, "speed"),
            "split": tester.publisher(TwistWithCovarianceStamped, "speed_split"),
        }
        velocity_pub = tester.publisher(TwistWithCovarianceStamped, "velocity_vel")
        pubs = (imu_pub, accel_pub, gyro_pub, *speed_pubs.values(), velocity_pub)
        assert wait_subscribed(pubs, nodes.values()), [n.log() for n in nodes.values()]
        for key, node in nodes.items():
            assert wait_published(tester, f"odom_{key}", node), node.log()
        t0 = int(rec.imu_t_ns[0])
        nan3 = [math.nan] * 3
        body_to_device = quat_to_rotmat(quat_from_euler_rpy(*DEVICE_TO_BODY_RPY_RAD)).T

        def primer() -> None:
            imu_pub.publish(imu_msg(t0, nan3, nan3))
            accel_pub.publish(accel_msg(t0, nan3, AccelStamped))
            gyro_pub.publish(gyro_msg(t0, nan3, Vector3Stamped))

        primers = prime(
            tester,
            {
                "/ekf_imu: IMU input": ["imu"],
                "/ekf_split: IMU input": ["accel", "gyro"],
                "/ekf_vel: IMU input": ["imu"],
            },
            primer,
        )
        main = int(np.searchsorted(rec.imu_t_ns, main_end, side="right"))
        j = 0
        sent_speeds = 0
        nan_speed_at = {int(ends[10]), int(ends[30])}

        def publish_speeds(until_ns: int) -> None:
            nonlocal j, sent_speeds
            while j < ends.shape[0] and ends[j] + SPEED_DELAY_NS <= until_ns:
                for pub in speed_pubs.values():
                    pub.publish(speed_msg(int(ends[j]), float(speeds[j])))
                te = int(ends[j])
                vm = VelocityMeasurement(te - WINDOW_NS, te, velocities[j], VELOCITY_COVARIANCE)
                velocity_pub.publish(velocity_measurement_to_msg(vm, "phone_imu"))
                if int(ends[j]) in nan_speed_at:
                    speed_pubs["imu"].publish(speed_msg(int(ends[j]), math.nan))
                sent_speeds += 1
                j += 1

        def odom_reached(target: int) -> bool:
            if target < first_odom_ns:
                return True  # nothing expected before the filter initialises
            return all(
                (m := c.last()) is not None and stamp_to_ns(m.header.stamp) >= target for c in odom.values()
            )

        for lo, hi in ((0, main), (main, n)):
            for start, stop in chunks(rec.imu_t_ns[lo:hi], HOP_NS // 2):
                for i in range(lo + start, lo + stop):
                    t = int(rec.imu_t_ns[i])
                    g, a = rec.gyro_rad_s[i], rec.accel_mps2[i]
                    imu_pub.publish(imu_msg(t, g, a))
                    # The split node gets device-frame vectors and rotates them back to the body frame.
                    accel_pub.publish(accel_msg(t, body_to_device @ a, AccelStamped))
                    gyro_pub.publish(gyro_msg(t, body_to_device @ g, Vector3Stamped))
                    kind = inject.get(i)
                    if kind == "nan":
                        imu_pub.publish(imu_msg(t + 1_000_000, g, [math.nan, a[1], a[2]]))
                    elif kind == "ooo":
                        imu_pub.publish(imu_msg(t - 300_000_000, g, a))
                    elif kind == "dup":
                        imu_pub.publish(imu_msg(t, g, a))
                    if hi == main:
                        publish_speeds(t)
                target = (int(rec.imu_t_ns[lo + stop - 1]) // PERIOD_NS) * PERIOD_NS - PERIOD_NS
                flow(partial(odom_reached, target), HOP_NS // 2)
            if hi == main:
                # Every speed goes out, and the nodes take them, before the tail's IMU samples.
                publish_speeds(2**62)
                for key in nodes:
                    want = sent_speeds + (NAN_SPEEDS if key == "imu" else 0)
                    tester.wait_status(f"/ekf_{key}: filter", partial(_speeds_in_reached, want), 10.0)
        assert j == ends.shape[0]
        for key in nodes:
            tester.wait_status(f"/ekf_{key}: IMU input", lambda s: "no IMU input" in s.message, 5.0)
        statuses = {key: tester.statuses(f"/ekf_{key}:") for key in nodes}
        odom_items = {key: c.items for key, c in odom.items()}
    finally:
        tester.close()
    exits = {
        "imu": nodes["imu"].stop(signal.SIGINT),
        "split": nodes["split"].stop(signal.SIGTERM),
        "vel": nodes["vel"].stop(signal.SIGINT),
    }
    logs = {key: node.log() for key, node in nodes.items()}
    for node in nodes.values():
        node.kill()
    return EkfRun(
        rec,
        yaw0,
        odom_items,
        offline_final,
        offline_vel_final,
        offline_count,
        statuses,
        primers,
        sent_speeds,
        exits,
        logs,
    )


def _speeds_in_reached(want: int, status: Status) -> bool:
    return status.number("speed_messages_in") >= want


def _last(statuses: list[Status], suffix: str) -> Status:
    found = [s for s in statuses if s.name.endswith(suffix)]
    assert found, f"no '{suffix}' diagnostics"
    return found[-1]


@pytest.mark.dds
def test_odometry_frames_stamps_and_covariances(ekf_run: EkfRun) -> None:
    for key in ("imu", "split"):
        msgs = ekf_run.odom[key]
        assert len(msgs) == ekf_run.offline_odom_count, ekf_run.logs[key]
        stamps = np.array([stamp_to_ns(m.header.stamp) for m in msgs])
        assert np.all(np.diff(stamps) > 0)
        assert np.all(stamps % PERIOD_NS == 0)
        assert all(m.header.frame_id == "odom" and m.child_frame_id == "base_link" for m in msgs)
        for m in msgs[:: max(1, len(msgs) // 50)]:
            for cov in (
                np.array(m.pose.covariance).reshape(6, 6),
                np.array(m.twist.covariance).reshape(6, 6),
            ):
                assert np.all(np.isfinite(cov))
                assert np.all(np.diag(cov) > 0.0)
                np.testing.assert_allclose(cov, cov.T, atol=1e-12 * np.max(np.abs(cov)))
            q = m.pose.pose.orientation
            assert math.isclose(q.w**2 + q.x**2 + q.y**2 + q.z**2, 1.0, rel_tol=1e-9)


def _position(m: Odometry) -> np.ndarray:
    p = m.pose.pose.position
    return np.array([p.x, p.y, p.z])


@pytest.mark.dds
def test_node_ends_in_the_state_of_the_core_run_offline(ekf_run: EkfRun) -> None:
    ref = ekf_run.offline_final
    for key in ("imu", "split"):
        last = ekf_run.odom[key][-1]
        assert stamp_to_ns(last.header.stamp) == ref.t_ns
        np.testing.assert_allclose(_position(last), ref.position_m, rtol=0, atol=1e-6)  # exact for imu
        np.testing.assert_allclose(
            np.array(last.pose.covariance).reshape(6, 6), ref.pose_covariance, rtol=1e-6, atol=1e-12
        )
        v = last.twist.twist.linear
        np.testing.assert_allclose([v.x, v.y, v.z], ref.velocity_body_mps, rtol=0, atol=1e-6)


@pytest.mark.dds
def test_odometry_tracks_the_simulated_walk(ekf_run: EkfRun) -> None:
    rec = ekf_run.rec
    msgs = ekf_run.odom["imu"]
    by_t = {stamp_to_ns(m.header.stamp): _position(m) for m in msgs}
    ends = [t for t in sorted(by_t) if t % HOP_NS == 0 and t - WINDOW_NS in by_t]
    assert len(ends) > 40
    got = np.array([np.linalg.norm(by_t[t] - by_t[t - WINDOW_NS]) for t in ends]) / (WINDOW_NS / 1e9)
    truth = rec.window_speed_mps(np.array(ends), WINDOW_NS / 1e9)
    # Exact speeds (sigma 0.1 m/s) arrive 0.1 s after their window ends, so the published (causal)
    # odometry lags them: ~0.14 m/s RMS here (0.05 m/s for the filter fed on time). The bound sits
    # well below what a missing constraint gives (constant 0.75 m/s: 0.51 m/s; none: 20 m/s).
    assert np.sqrt(np.mean((got - truth) ** 2)) < 0.25


@pytest.mark.dds
@pytest.mark.xfail(
    strict=True,
    raises=AssertionError,
    reason=(
        "known limitation (README status): a total-speed-only update cannot tell horizontal from "
        "vertical motion, and with the real-like gait the filter puts part of the walk into vertical "
        "velocity: the straight-line distance comes out 12 % short (bound 10 %)"
    ),
)
def test_odometry_keeps_the_straight_line_distance_of_the_walk(ekf_run: EkfRun) -> None:
    rec = ekf_run.rec
    by_t = {stamp_to_ns(m.header.stamp): _position(m) for m in ekf_run.odom["imu"]}
    t_first, t_last = min(by_t), max(by_t)
    dist = np.linalg.norm(by_t[t_last][:2] - by_t[t_first][:2])
    true_dist = np.linalg.norm((rec.position_at(t_last) - rec.position_at(t_first))[0, :2])
    assert true_dist > 30.0
    assert abs(dist / true_dist - 1.0) < 0.1


@pytest.mark.dds
def test_split_topics_in_a_rotated_device_frame_end_in_the_same_state_as_imu(ekf_run: EkfRun) -> None:
    """Split accel/gyro topics, published in a device frame that device_to_body_rpy_rad undoes."""
    a, b = ekf_run.odom["imu"][-1], ekf_run.odom["split"][-1]
    assert a.header.stamp == b.header.stamp
    # Only the rotation's rounding (1e-16 relative) separates the two inputs.
    np.testing.assert_allclose(_position(a), _position(b), rtol=0, atol=1e-6)
    assert len(ekf_run.odom["imu"]) == len(ekf_run.odom["split"])


@pytest.mark.dds
def test_velocity_mode_takes_the_velocity_topic_and_ends_in_the_core_state(ekf_run: EkfRun) -> None:
    """speed_mode:=velocity: the window velocities on ``velocity`` (0.1 s late, as a speed node sends
    them) give the state of the core fed them on time, and hold the straight-line distance of the walk
    that the total speed alone cannot (test_odometry_keeps_the_straight_line_distance_of_the_walk)."""
    ref = ekf_run.offline_velocity_final
    msgs = ekf_run.odom["vel"]
    last = msgs[-1]
    assert stamp_to_ns(last.header.stamp) == ref.t_ns
    np.testing.assert_allclose(_position(last), ref.position_m, rtol=0, atol=1e-6)
    f = _last(ekf_run.statuses["vel"], "filter")
    assert f.number("speed_messages_in") == ekf_run.speeds_sent
    assert f.number("filter_velocity_applied") >= ekf_run.speeds_sent - 3
    assert f.number("filter_velocity_too_late") == 0
    assert f.number("filter_speed_in") == 0
    assert f.values["speed_mode"] == "velocity"
    assert f.level == 0
    rec = ekf_run.rec
    by_t = {stamp_to_ns(m.header.stamp): _position(m) for m in msgs}
    t_first, t_last = min(by_t), max(by_t)
    dist = np.linalg.norm(by_t[t_last][:2] - by_t[t_first][:2])
    true_dist = np.linalg.norm((rec.position_at(t_last) - rec.position_at(t_first))[0, :2])
    assert true_dist > 30.0
    assert abs(dist / true_dist - 1.0) < 0.05


@pytest.mark.dds
def test_bad_imu_and_speed_data_are_counted_exactly(ekf_run: EkfRun) -> None:
    n = ekf_run.rec.imu_t_ns.shape[0]
    imu = _last(ekf_run.statuses["imu"], "IMU input")
    primed = ekf_run.primers["/ekf_imu: IMU input"]["imu"]
    assert imu.number("messages_in") == primed + n + sum(INJECT.values())
    assert imu.number("rejected_non_finite") == primed + INJECT["nan"]
    assert imu.number("rejected_out_of_order") == INJECT["ooo"]
    assert imu.number("rejected_duplicate") == INJECT["dup"]
    split = _last(ekf_run.statuses["split"], "IMU input")
    split_primed = sum(ekf_run.primers["/ekf_split: IMU input"].values())
    assert split.number("messages_in") == split_primed + 2 * n
    assert split.number("rejected_total") == split_primed
    f_imu = _last(ekf_run.statuses["imu"], "filter")
    f_split = _last(ekf_run.statuses["split"], "filter")
    assert f_imu.number("speed_messages_in") == ekf_run.speeds_sent + NAN_SPEEDS
    assert f_imu.number("filter_speed_rejected_non_finite") == NAN_SPEEDS
    assert f_split.number("speed_messages_in") == ekf_run.speeds_sent
    assert f_split.number("filter_speed_rejected_non_finite") == 0
    for f in (f_imu, f_split):
        assert f.number("filter_speed_applied") >= ekf_run.speeds_sent - 3
        assert f.number("filter_speed_too_late") == 0
        assert f.values["fallback_active"] == "false"
        assert f.number("fallback_entries") == 0
        assert f.level == 0
        assert math.isfinite(f.number("nis_speed_mean"))
        assert f.number("odom_published") == ekf_run.offline_odom_count


@pytest.mark.dds
@pytest.mark.faults
def test_sigint_and_sigterm_exit_zero_within_two_seconds(ekf_run: EkfRun, fault_record: Any) -> None:
    for key, (rc, seconds) in ekf_run.exits.items():
        assert rc == 0, ekf_run.logs[key]
        assert seconds < 2.0, f"{key} took {seconds:.2f} s"
        assert "Traceback" not in ekf_run.logs[key]
    fault_record(
        "signals",
        "SIGINT / SIGTERM to ekf_node after its input stopped (imu: SIGINT, split topics: SIGTERM)",
        len(ekf_run.exits),
        "exit status 0 within 2 s, no traceback (while processing: test_faults_signals.py)",
    )


# ------------------------------------------------------------------ fallback, sim time, loop, gap


@dataclass
class FallbackRun:
    degraded: Status | None
    resumed: Status | None
    looped: Status | None
    looped_input: Status | None
    gap_input: Status | None
    odom_before_loop: list[Odometry]
    odom_after_loop: list[Odometry]
    clock_range_ns: tuple[int, int]
    exit: tuple[int, float]
    log: str


@pytest.fixture(scope="module")
def fallback_run(tmp_path_factory: pytest.TempPathFactory) -> FallbackRun:
    require_dds()
    tmp = tmp_path_factory.mktemp("ekf_fallback")
    rec = simulate("walk", 26.0, seed=4)
    t0 = int(rec.imu_t_ns[0])
    s = 1_000_000_000
    # A forward jump: 0.4 s of IMU lost at 6 s (a gap, not a reset).
    keep = ~((rec.imu_t_ns > t0 + 6 * s) & (rec.imu_t_ns < t0 + 6 * s + 400_000_000))
    stamps, gyro, accel = rec.imu_t_ns[keep], rec.gyro_rad_s[keep], rec.accel_mps2[keep]
    ends = window_ends(rec, int(stamps[-1]))
    speeds = dict(zip(ends.tolist(), rec.window_speed_mps(ends, 2.0).tolist(), strict=True))
    params = {
        "speed_timeout_s": 1.5,
        "use_sim_time": True,
        "publish_rate_hz": 20.0,
        "accel_units": "g",  # the publisher below sends g; the filter only initialises if converted
        **FAST_DIAGNOSTICS,
    }
    node = NodeProcess(node_command(EKF_NODE, params, name="ekf_fb"), tmp / "fallback.log")
    tester = RosTester("fallback_tester")
    clock_seen: list[int] = []
    try:
        odom = tester.collect(Odometry, "odom", depth=5000)
        imu_pub = tester.publisher(Imu, "imu")
        speed_pub = tester.publisher(TwistWithCovarianceStamped, "speed")
        clock_pub = tester.publisher(Clock, "/clock", depth=10)
        assert wait_subscribed((imu_pub, speed_pub, clock_pub), [node]), node.log()

        def tick(t_ns: int) -> None:
            clock_pub.publish(Clock(clock=ns_to_stamp(t_ns)))
            clock_seen.append(t_ns)

        tick(t0)
        nan3 = [math.nan] * 3
        prime(tester, {"/ekf_fb: IMU input": ["imu"]}, lambda: imu_pub.publish(imu_msg(t0, nan3, nan3)))

        def caught_up(before: int, target: int | None) -> bool:
            """Odometry reached ``target`` since ``before`` messages (None: nothing expected yet)."""
            return target is None or (len(odom) > before and stamp_to_ns(odom.last().header.stamp) >= target)

        def feed(lo_s: float, hi_s: float, with_speeds: bool) -> None:
            idx = np.flatnonzero((stamps >= t0 + lo_s * s) & (stamps < t0 + hi_s * s))
            todo = [int(e) for e in ends if t0 + lo_s * s <= e < t0 + hi_s * s] if with_speeds else []
            before = len(odom)
            for start, stop in chunks(stamps[idx], HOP_NS // 2):
                for i in idx[start:stop]:
                    t = int(stamps[i])
                    imu_pub.publish(imu_msg(t, gyro[i], accel[i] / STANDARD_GRAVITY_MPS2))
                    while todo and todo[0] + SPEED_DELAY_NS <= t:
                        t_end = todo.pop(0)
                        speed_pub.publish(speed_msg(t_end, speeds[t_end]))
                last = int(stamps[idx[stop - 1]])
                tick(last)
                target = (last // 50_000_000) * 50_000_000 - 50_000_000
                flow(partial(caught_up, before, target if last - t0 >= 2 * s else None), HOP_NS // 2)

        feed(0.0, 12.0, with_speeds=True)
        gap_input = tester.wait_status("/ekf_fb: IMU input", lambda st: st.number("gaps") >= 1, 5.0)
        feed(12.0, 18.0, with_speeds=False)
        degraded = tester.wait_status(
            "/ekf_fb: filter", lambda st: st.values["fallback_active"] == "true", 5.0
        )
        feed(18.0, 25.0, with_speeds=True)
        resumed = tester.wait_status(
            "/ekf_fb: filter",
            lambda st: st.values["fallback_active"] == "false" and st.number("fallback_entries") == 1,
            5.0,
        )
        before = odom.items
        # The bag loops: stamps jump back to the start.
        feed(0.0, 4.0, with_speeds=True)
        looped = tester.wait_status("/ekf_fb: filter", lambda st: st.number("time_resets") >= 1, 5.0)
        looped_input = tester.wait_status("/ekf_fb: IMU input", lambda st: st.number("time_resets") >= 1, 5.0)
        after = odom.items[len(before) :]
    finally:
        tester.close()
    result = node.stop(signal.SIGINT)
    log = node.log()
    node.kill()
    return FallbackRun(
        degraded,
        resumed,
        looped,
        looped_input,
        gap_input,
        before,
        after,
        (min(clock_seen), max(clock_seen)),
        result,
        log,
    )


@pytest.mark.dds
def test_speed_timeout_falls_back_to_constant_speed_and_returns(fallback_run: FallbackRun) -> None:
    degraded = fallback_run.degraded
    assert degraded is not None, fallback_run.log
    assert degraded.level == 1
    assert "degraded" in degraded.message
    assert degraded.number("speed_age_s") > 1.5
    assert degraded.number("fallback_speeds_applied") > 0
    resumed = fallback_run.resumed
    assert resumed is not None, fallback_run.log
    assert resumed.level == 0
    assert resumed.number("fallback_entries") == 1
    assert "constant pseudo-speed" in fallback_run.log
    assert "speeds resumed" in fallback_run.log


@pytest.mark.dds
def test_diagnostics_are_stamped_with_the_sim_clock(fallback_run: FallbackRun) -> None:
    lo, hi = fallback_run.clock_range_ns
    for st in (fallback_run.degraded, fallback_run.resumed):
        assert st is not None
        assert lo <= st.stamp_ns <= hi  # the simulated 2023 clock, not the machine's wall clock


@pytest.mark.dds
def test_publish_rate_decimates_the_grid(fallback_run: FallbackRun) -> None:
    stamps = np.array([stamp_to_ns(m.header.stamp) for m in fallback_run.odom_before_loop])
    buckets = stamps // 50_000_000
    assert np.all(np.diff(buckets) >= 1)  # at most one message per 50 ms of IMU time
    assert np.median(np.diff(stamps)) == 50_000_000


@pytest.mark.dds
def test_forward_jump_is_a_gap_and_a_looped_bag_resets_the_filter(fallback_run: FallbackRun) -> None:
    gap = fallback_run.gap_input
    assert gap is not None
    assert gap.number("gaps") == 1
    assert gap.number("time_resets") == 0
    looped, looped_input = fallback_run.looped, fallback_run.looped_input
    assert looped is not None, fallback_run.log
    assert looped_input is not None, fallback_run.log
    assert looped.number("time_resets") == 1
    assert looped_input.number("time_resets") == 1
    assert looped.number("filter_initializations") == 2  # counters are kept across the reset
    assert fallback_run.odom_after_loop, "no odometry after the loop"
    last_before = stamp_to_ns(fallback_run.odom_before_loop[-1].header.stamp)
    first_after = stamp_to_ns(fallback_run.odom_after_loop[0].header.stamp)
    assert first_after < last_before - 10_000_000_000
    p = _position(fallback_run.odom_after_loop[0])
    assert np.linalg.norm(p) < 0.5  # restarted at the origin
    assert "jumped backward" in fallback_run.log
    assert fallback_run.exit[0] == 0


# ----------------------------------------------------------------------------------- start-up


def test_ekf_node_does_not_import_torch() -> None:
    """Nor anything else it does not use (memory: issue #14): plotting, the simulator, the smoother's
    gtsam and scipy, rosbags (the nodes take only the message layouts from bags.messages)."""
    unused = (
        "torch",
        "matplotlib",
        "gtsam",
        "scipy",
        "rosbags",
        "deep_speed_ins.sim",
        "deep_speed_ins.speed",
    )
    assert modules_imported_by("deep_speed_ins.nodes.ekf_node", unused) == []


BAD_EKF_PARAMS: list[tuple[dict[str, object], str]] = [
    ({"speed_mode": "fast"}, "speed_mode must be one of cnn, constant, none"),
    ({"publish_tf": True}, "tf2_ros is not importable"),
    ({"rate_hz": 100}, "parameter rate_hz must be a double"),
    ({"max_gap_s": 20.0}, "parameter max_gap_s must be within [0.0005, 10]"),
    ({"hop_s": 3.0}, "hop_s=3.0 must not exceed window_s=2.0"),
    ({"odom_frame_id": "base_link"}, "odom_frame_id and base_frame_id must differ"),
]


@pytest.mark.dds
def test_bad_parameters_stop_ekf_node_with_one_clear_line(tmp_path: Path) -> None:
    procs = [
        NodeProcess(node_command(EKF_NODE, params), tmp_path / f"bad{i}.log")
        for i, (params, _) in enumerate(BAD_EKF_PARAMS)
    ]
    try:
        for proc, (params, expected) in zip(procs, BAD_EKF_PARAMS, strict=True):
            rc = proc.wait(60.0)
            lines = [line for line in proc.log().splitlines() if line.strip()]
            assert rc == 2, (params, proc.log())
            assert len(lines) == 1, (params, lines)
            assert lines[0].startswith("ekf_node: error: "), (params, lines)
            assert expected in lines[0], (params, lines[0])
    finally:
        for proc in procs:
            proc.kill()
