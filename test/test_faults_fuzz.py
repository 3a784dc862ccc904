"""Fault suite (issue #8): fuzzed IMU and speed streams through the core pipelines, ``replay`` and the nodes.

The faulted streams come from :mod:`support.fault_injection` (seeded), which also says what
every counter must end at; the tests hold the pipelines to those numbers exactly, check that every
output is finite, that nothing is interpolated across a gap, and that the velocity covariance grows
over each gap and comes back down after it.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from support.fault_injection import (
    FAULT_CLEAN,
    FAULT_DUPLICATE,
    FAULT_NON_FINITE,
    FAULT_OUT_OF_ORDER,
    FAULT_SATURATED,
    ORIENTATION_GARBAGE,
    ORIENTATION_ZERO,
    FaultConfig,
    FaultedStreams,
    SpeedMessages,
    inject_faults,
)

from deep_speed_ins.ekf.config import EkfConfig, SpeedMode
from deep_speed_ins.ekf.records import SpeedMeasurement
from deep_speed_ins.imu.stream import COUNTER_NAMES
from deep_speed_ins.pipeline.config import NODE_STREAM_DEFAULTS
from deep_speed_ins.pipeline.odometry import OdometryBatch, OdometryPipeline
from deep_speed_ins.pipeline.speed import SpeedPipeline
from deep_speed_ins.sim.simulator import ImuNoiseConfig, SimConfig, SimRecording, simulate

STREAM = NODE_STREAM_DEFAULTS
EKF = EkfConfig(speed_mode=SpeedMode.CNN)
IMU_RATE_HZ = 40.0  # 10 000+ IMU messages and 500+ speeds (one per 0.5 s hop) from one 300 s walk
RECOVERY_S = 12.0  # after a gap the velocity variance is back within RECOVERY_FACTOR of its level
RECOVERY_FACTOR = 3.0  # before the gap (measured on this walk: 1.2 to 8.9 s)


def fuzz_recording() -> SimRecording:
    """The clean recording every fuzz test faults: 300 s of walking with stops at 40 Hz, no dropouts."""
    noise = ImuNoiseConfig(dropout_probability=0.0)
    return simulate("walk_stops", 300.0, seed=3, config=SimConfig(imu_rate_hz=IMU_RATE_HZ, noise=noise))


@pytest.fixture(scope="module")
def faulted() -> FaultedStreams:
    return inject_faults(fuzz_recording(), STREAM, FaultConfig(seed=11))


def speed_measurement(speeds: SpeedMessages, k: int) -> SpeedMeasurement:
    """Message ``k`` as the EKF node reads it: the speed message, through the node's conversion."""
    from deep_speed_ins.nodes.conversions import speed_msg_to_measurement

    return speed_msg_to_measurement(speed_message_of(speeds, k), STREAM.window_ns)


def concat(batches: list[OdometryBatch]) -> OdometryBatch:
    batches = [b for b in batches if len(b)]
    if not batches:
        return OdometryBatch.empty()
    names = (
        "t_ns",
        "position_m",
        "orientation_wxyz",
        "velocity_nav_mps",
        "velocity_body_mps",
        "angular_rate_body_rad_s",
        "pose_covariance",
        "twist_covariance",
    )
    return OdometryBatch(*(np.concatenate([getattr(b, n) for b in batches]) for n in names))


def run_core(
    f: FaultedStreams, *, speed_pipeline: SpeedPipeline | None
) -> tuple[OdometryPipeline, OdometryBatch]:
    """Deliver the streams in their order: the IMU up to each speed's slot (batches), then the speed."""
    odo = OdometryPipeline(STREAM, EKF)
    imu, speeds = f.imu, f.speed
    rows: list[OdometryBatch] = []
    start = 0
    for k in range(len(speeds) + 1):
        stop = int(speeds.deliver_after[k]) + 1 if k < len(speeds) else len(imu)
        if stop > start:
            for pipe in (odo, speed_pipeline):
                if pipe is not None:
                    pipe.push_imu_batch(
                        imu.t_ns[start:stop], imu.gyro_rad_s[start:stop], imu.accel_mps2[start:stop]
                    )
            rows.append(odo.process())
            start = stop
        if k < len(speeds):
            odo.push_speed(speed_measurement(speeds, k))
    rows.append(odo.process())
    return odo, concat(rows)


def velocity_trace(batch: OdometryBatch) -> np.ndarray:
    return np.asarray(np.trace(batch.twist_covariance[:, :3, :3], axis1=1, axis2=2))


def position_trace(batch: OdometryBatch) -> np.ndarray:
    return np.asarray(np.trace(batch.pose_covariance[:, :3, :3], axis1=1, axis2=2))


def all_finite(batch: OdometryBatch) -> bool:
    return all(
        bool(np.isfinite(getattr(batch, n)).all())
        for n in (
            "position_m",
            "orientation_wxyz",
            "velocity_nav_mps",
            "velocity_body_mps",
            "angular_rate_body_rad_s",
            "pose_covariance",
            "twist_covariance",
        )
    )


def check_gaps(f: FaultedStreams, odom: OdometryBatch) -> list[float]:
    """Per gap: no row inside it; position and velocity variance grow over it; within RECOVERY_S after
    it the velocity variance falls back to at most RECOVERY_FACTOR times its level just before the gap
    (ZUPTs and speeds pull it down; while walking it breathes with the heading uncertainty, so the
    bound is on the minimum over the recovery window). Returns the recovery time of each gap (s)."""
    vel, pos, t = velocity_trace(odom), position_trace(odom), odom.t_ns
    out = []
    for a, b in f.expected.gap_intervals_ns:
        assert not bool(np.any((t > a) & (t < b))), "odometry inside a gap: interpolated across it"
        i_before = int(np.searchsorted(t, a, side="right")) - 1
        i_after = int(np.searchsorted(t, b, side="left"))
        assert i_before >= 0
        assert t[-1] > b + round(RECOVERY_S * 1e9)
        # the first row after a gap already carries that sample's ZUPT or speed, which can take some
        # position variance back through its velocity correlation (measured: 2 % on one gap)
        assert pos[i_after] > 0.95 * pos[i_before]
        assert vel[i_after] > 10.0 * vel[i_before]
        window = (t >= b) & (t <= b + round(RECOVERY_S * 1e9))
        recovered = np.flatnonzero(window & (vel <= RECOVERY_FACTOR * vel[i_before]))
        assert recovered.size > 0, f"velocity variance not back within {RECOVERY_S} s of the gap at {b}"
        out.append((int(t[recovered[0]]) - b) / 1e9)
    return out


def check_stream_counters(counters: dict[str, int], f: FaultedStreams, prefix: str) -> None:
    got = {k: counters[f"{prefix}{k}"] for k in COUNTER_NAMES}
    assert got == f.expected.stream


def check_speed_counters(counters: dict[str, int], f: FaultedStreams) -> None:
    exp = f.expected.speed
    for key, value in exp.items():
        assert counters.get(key, 0) == value, key
    # Every offer ends in exactly one place: a filter outcome, a pipeline rejection, or still held.
    outcomes = sum(
        v for k, v in counters.items() if k.startswith("speed_") and not k.startswith("speed_pipeline")
    )
    rejected = counters["speeds_rejected_duplicate"] + counters["speeds_dropped_stale"]
    rejected += counters["speeds_dropped_overflow"]
    assert outcomes + rejected == exp["speeds_in"]
    assert counters["ekf_speed_rejected_non_finite"] == exp["speed_non_finite"]


def record_faults(fault_record: Any, f: FaultedStreams, where: str) -> None:
    imu, speeds = f.imu, f.speed
    fault_record(
        "imu stream",
        f"NaN/Inf in accel or gyro values ({where})",
        imu.count(FAULT_NON_FINITE),
        "rejected, counted exactly in rejected_non_finite; no non-finite output",
    )
    fault_record(
        "imu stream",
        f"saturated reading at the clip level ({where})",
        imu.count(FAULT_SATURATED),
        "rejected like a missing sample, counted exactly in rejected_saturated",
    )
    fault_record(
        "imu stream",
        f"duplicated stamp ({where})",
        imu.count(FAULT_DUPLICATE),
        "rejected, counted exactly in rejected_duplicate",
    )
    fault_record(
        "imu stream",
        f"out-of-order stamp ({where})",
        imu.count(FAULT_OUT_OF_ORDER),
        "rejected, counted exactly in rejected_out_of_order",
    )
    fault_record(
        "imu stream",
        f"gap 0.2 s to 10 s ({where})",
        len(f.expected.gap_intervals_ns),
        "counted (gaps, grid_lost exact); no output inside; velocity variance grows and recovers",
    )
    fault_record(
        "imu stream",
        f"zero or garbage orientation fields ({where})",
        int(np.count_nonzero(imu.orientation_fault != 0)),
        "ignored: outputs unchanged, nothing counted",
    )
    if where != "replay":
        fault_record(
            "speed stream",
            f"NaN/Inf in speed values or variances ({where})",
            speeds.count(FAULT_NON_FINITE),
            "rejected, counted exactly in speed_non_finite; never held or applied",
        )
        fault_record(
            "speed stream",
            f"duplicated speed message ({where})",
            speeds.count(FAULT_DUPLICATE),
            "rejected, counted exactly in speeds_rejected_duplicate",
        )
        fault_record(
            "speed stream",
            f"out-of-order speed message ({where})",
            speeds.count(FAULT_OUT_OF_ORDER),
            "applied by rollback; final state equals in-order delivery",
        )


# ------------------------------------------------------------------------------------------ the core


@pytest.mark.faults
def test_fuzzed_streams_through_the_core_pipelines(faulted: FaultedStreams, fault_record: Any) -> None:
    f = faulted
    assert len(f.imu) >= 10_000
    assert len(f.speed) >= 500
    for tag in (FAULT_NON_FINITE, FAULT_SATURATED, FAULT_DUPLICATE, FAULT_OUT_OF_ORDER):
        assert f.imu.count(tag) > 0
    for tag in (FAULT_NON_FINITE, FAULT_DUPLICATE, FAULT_OUT_OF_ORDER):
        assert f.speed.count(tag) > 0
    assert np.count_nonzero(f.imu.orientation_fault == ORIENTATION_ZERO) > 0
    assert np.count_nonzero(f.imu.orientation_fault == ORIENTATION_GARBAGE) > 0

    from deep_speed_ins.speed.inference import SpeedEstimator
    from deep_speed_ins.speed.model_file import default_model_path

    estimator = SpeedEstimator.load(
        default_model_path(),
        num_threads=1,
        expected_window_s=STREAM.window_s,
        expected_rate_hz=STREAM.rate_hz,
    )
    speed_pipe = SpeedPipeline(STREAM, estimator)
    odo, odom = run_core(f, speed_pipeline=speed_pipe)
    cnn = speed_pipe.process()

    counters = odo.counters
    check_stream_counters(counters, f, "stream_")
    check_speed_counters(counters, f)
    assert counters["ekf_gaps"] == f.expected.filter_gaps
    assert counters["ekf_rejected_non_finite"] == counters["ekf_rejected_dt_nonpositive"] == 0
    assert counters["time_resets"] == counters["non_finite_resets"] == 0
    # Valid speeds are used: applied, or skipped as standing still (near-zero displacement: ZUPTs).
    valid = f.speed.count(FAULT_CLEAN) + f.speed.count(FAULT_OUT_OF_ORDER)
    used = counters["speed_applied"] + counters.get("speed_near_zero_displacement", 0)
    assert used >= 0.95 * valid
    assert len(odom) == counters["odometry_out"] > 0
    assert all_finite(odom)
    assert np.all(np.diff(odom.t_ns) > 0)
    check_gaps(f, odom)

    sc = speed_pipe.counters
    check_stream_counters(sc, f, "stream_")
    assert sc["windows"] == f.expected.stream["windows_out"]
    assert sc["speeds_out"] + sc["speeds_non_finite"] == sc["windows"]
    assert sc["speeds_non_finite"] == 0  # every window is finite: the stream kept the faults out
    assert all(math.isfinite(m.speed_mps) and math.isfinite(m.variance_mps2) for m in cnn)
    record_faults(fault_record, f, "core pipelines")


@pytest.mark.faults
def test_out_of_order_speeds_end_in_the_state_of_in_order_delivery(faulted: FaultedStreams) -> None:
    """The late half of each swapped pair is applied by rollback: the final state is the same."""
    f = faulted
    speeds = f.speed
    order = np.argsort(speeds.t_end_ns, kind="stable")
    in_order = SpeedMessages(
        t_end_ns=speeds.t_end_ns[order],
        speed_mps=speeds.speed_mps[order],
        variance_mps2=speeds.variance_mps2[order],
        fault=speeds.fault[order],
        deliver_after=np.maximum.accumulate(speeds.deliver_after[order]),
    )
    sorted_streams = FaultedStreams(imu=f.imu, speed=in_order, expected=f.expected, config=f.config)
    odo_a, _ = run_core(f, speed_pipeline=None)
    odo_b, _ = run_core(sorted_streams, speed_pipeline=None)
    np.testing.assert_allclose(odo_a.ekf.nominal_state(), odo_b.ekf.nominal_state(), rtol=0, atol=1e-9)
    np.testing.assert_allclose(odo_a.ekf.covariance(), odo_b.ekf.covariance(), rtol=0, atol=1e-12)
    assert odo_a.counters["speed_applied"] == odo_b.counters["speed_applied"]


# ---------------------------------------------------------------------------------------- replay


class FaultyModel:
    """The shipped model, except that the outputs of the windows numbered in ``bad`` (in prediction
    order) come out NaN or Inf, as a broken model would give them."""

    def __init__(self, model: Any, bad: set[int]) -> None:
        self._model = model
        self._bad = bad
        self._seen = 0
        self.window_s = model.window_s
        self.rate_hz = model.rate_hz
        self.window_samples = model.window_samples

    def predict(self, windows: np.ndarray) -> Any:
        import dataclasses

        out = self._model.predict(windows)
        speed = out.speed_mps.copy()
        variance = out.variance_mps2.copy()
        for j in range(windows.shape[0]):
            if self._seen + j in self._bad:
                speed[j] = np.float32(math.nan) if (self._seen + j) % 2 else speed[j]
                variance[j] = variance[j] if (self._seen + j) % 2 else np.float32(math.inf)
        self._seen += windows.shape[0]
        return dataclasses.replace(out, speed_mps=speed, variance_mps2=variance)


def write_imu_bag(path: Path, f: FaultedStreams, *, garbage_orientation: bool) -> None:
    """The IMU messages in delivery order (log time: the newest stamp so far, so readers keep the
    order of duplicates and swapped pairs), orientation fields as faulted or all clean."""
    from deep_speed_ins.bags.messages import MSGTYPE_IMU, TOPIC_IMU, imu_message
    from deep_speed_ins.bags.writer import BagWriter

    imu = f.imu
    log_ns = np.maximum.accumulate(imu.t_ns)

    def items() -> Any:
        for i in range(len(imu)):
            kw: dict[str, Any] = {}
            if garbage_orientation:
                kw = {
                    "orientation_wxyz": imu.orientation_wxyz[i],
                    "orientation_covariance": imu.orientation_covariance[i],
                }
            msg = imu_message(int(imu.t_ns[i]), imu.gyro_rad_s[i], imu.accel_mps2[i], frame_id="phone", **kw)
            yield int(log_ns[i]), msg

    with BagWriter(path, "mcap") as writer:
        writer.write_interleaved([(TOPIC_IMU, MSGTYPE_IMU, items())])


@pytest.mark.faults
def test_fuzzed_bag_through_replay(faulted: FaultedStreams, tmp_path: Path, fault_record: Any) -> None:
    from deep_speed_ins.bags.reader import read_odometry, read_speed
    from deep_speed_ins.replay.bag_replay import replay_bag
    from deep_speed_ins.replay.options import ReplayOptions
    from deep_speed_ins.speed.inference import SpeedEstimator
    from deep_speed_ins.speed.model_file import default_model_path

    f = faulted
    model = SpeedEstimator.load(default_model_path(), num_threads=1)
    windows = len(f.expected.window_ends_ns)
    bad = set(np.random.default_rng(5).choice(windows, size=windows // 100, replace=False).tolist())
    write_imu_bag(tmp_path / "faulted.mcap", f, garbage_orientation=True)
    write_imu_bag(tmp_path / "clean_orientation.mcap", f, garbage_orientation=False)
    opts = ReplayOptions(stream=STREAM)
    summary = replay_bag(
        tmp_path / "faulted.mcap", tmp_path / "out.mcap", opts, predictor=FaultyModel(model, bad)
    )
    reference = replay_bag(
        tmp_path / "clean_orientation.mcap", tmp_path / "ref.mcap", opts, predictor=FaultyModel(model, bad)
    )
    assert summary.complete
    c = summary.counters
    check_stream_counters(c, f, "stream_")
    check_stream_counters(c, f, "speed_pipeline_stream_")
    assert c["speed_pipeline_windows"] == windows
    assert c["speed_pipeline_speeds_non_finite"] == len(bad)
    assert c["speed_pipeline_speeds_out"] == windows - len(bad)
    assert c["ekf_gaps"] == f.expected.filter_gaps
    assert c["time_resets"] == c["non_finite_resets"] == 0
    assert summary.rejected["imu non finite"] == f.expected.stream["rejected_non_finite"]
    assert summary.rejected["imu duplicate"] == f.expected.stream["rejected_duplicate"]
    assert summary.rejected["imu out of order"] == f.expected.stream["rejected_out_of_order"]

    odom = read_odometry(tmp_path / "out.mcap")
    speeds = read_speed(tmp_path / "out.mcap")
    assert odom.t_ns.shape[0] == c["odometry_out"] > 0
    for arr in (odom.position_m, odom.orientation_wxyz, odom.pose_covariance, odom.twist_covariance):
        assert bool(np.isfinite(arr).all())
    assert speeds.t_ns.shape[0] == windows - len(bad)
    assert bool(np.isfinite(speeds.speed_mps).all())
    assert bool(np.isfinite(speeds.variance_mps2).all())
    batch = OdometryBatch(
        t_ns=odom.t_ns,
        position_m=odom.position_m,
        orientation_wxyz=odom.orientation_wxyz,
        velocity_nav_mps=np.zeros_like(odom.position_m),
        velocity_body_mps=odom.velocity_body_mps,
        angular_rate_body_rad_s=odom.angular_rate_body_rad_s,
        pose_covariance=odom.pose_covariance,
        twist_covariance=odom.twist_covariance,
    )
    check_gaps(f, batch)

    # Garbage orientation fields change nothing: the same bag with clean ones gives identical output.
    ref = read_odometry(tmp_path / "ref.mcap")
    assert reference.counters == c
    np.testing.assert_array_equal(ref.t_ns, odom.t_ns)
    np.testing.assert_array_equal(ref.position_m, odom.position_m)
    np.testing.assert_array_equal(ref.pose_covariance, odom.pose_covariance)
    np.testing.assert_array_equal(read_speed(tmp_path / "ref.mcap").speed_mps, speeds.speed_mps)

    record_faults(fault_record, f, "replay")
    fault_record(
        "speed model",
        "NaN/Inf model output (replay)",
        len(bad),
        "not published, counted exactly in speeds_non_finite",
    )


# ----------------------------------------------------------------------------------------------- DDS

PUBLISH_PERIOD_S = 0.0005  # paced bursts: a best-effort reader whose process is busy (inference) loses
CHUNK, BACKLOG = 100, 400  # samples from its socket, so at most BACKLOG messages are ever in flight


def imu_message_of(imu: Any, i: int) -> Any:
    """Message ``i`` as ``sensor_msgs/Imu``, its faulted orientation fields included."""
    from test_nodes_harness import imu_msg

    msg = imu_msg(int(imu.t_ns[i]), imu.gyro_rad_s[i], imu.accel_mps2[i])
    q, cov = imu.orientation_wxyz[i], imu.orientation_covariance[i]
    msg.orientation.w, msg.orientation.x, msg.orientation.y, msg.orientation.z = (float(v) for v in q)
    msg.orientation_covariance = np.asarray(cov, dtype=np.float64)
    return msg


def speed_message_of(speeds: SpeedMessages, k: int) -> Any:
    from geometry_msgs.msg import TwistWithCovarianceStamped

    from deep_speed_ins.nodes.conversions import ns_to_stamp

    msg = TwistWithCovarianceStamped()
    msg.header.stamp = ns_to_stamp(int(speeds.t_end_ns[k]))
    msg.header.frame_id = "phone_imu"
    v, var = speeds.speed_mps[k], speeds.variance_mps2[k]
    lin = msg.twist.twist.linear
    lin.x, lin.y, lin.z = float(v[0]), float(v[1]), float(v[2])
    cov = np.zeros(36)
    cov[0], cov[7], cov[14] = float(var[0]), float(var[1]), float(var[2])
    msg.twist.covariance = cov
    return msg


@pytest.mark.faults
@pytest.mark.dds
def test_fuzzed_streams_over_dds_into_both_nodes(
    faulted: FaultedStreams, tmp_path: Path, fault_record: Any
) -> None:
    """The same IMU and speed messages published to speed_node and ekf_node processes (the speed node's
    own output remapped away, so the filter gets exactly the faulted speeds): every diagnostics counter
    equals the expectation, plus the NaN primers the harness sends before the data."""
    import time

    from geometry_msgs.msg import TwistWithCovarianceStamped
    from nav_msgs.msg import Odometry
    from sensor_msgs.msg import Imu
    from test_faults_time import odometry_arrays
    from test_nodes_harness import NodeProcess, RosTester, imu_msg, node_command, prime, wait_until

    f = faulted
    imu, speeds = f.imu, f.speed
    exp = f.expected.stream
    common = {"imu_queue_depth": 10000, "diagnostics_period_s": 0.25, "no_input_timeout_s": 30.0}
    nodes = {
        "speed_node": NodeProcess(
            node_command(
                "deep_speed_ins.nodes.speed_node",
                {**common, "max_pending_windows": 1000},
                remaps={"speed": "cnn_speed"},
                name="fuzz_speed",
            ),
            tmp_path / "speed.log",
        ),
        "ekf_node": NodeProcess(
            node_command(
                "deep_speed_ins.nodes.ekf_node",
                {**common, "publish_rate_hz": 20.0, "speed_timeout_s": 30.0},
                name="fuzz_ekf",
            ),
            tmp_path / "ekf.log",
        ),
    }
    names = {"speed_node": "/fuzz_speed", "ekf_node": "/fuzz_ekf"}
    tester = RosTester("fuzz_publisher")
    try:
        odom = tester.collect(Odometry, "/odom", depth=10000)
        cnn = tester.collect(TwistWithCovarianceStamped, "/cnn_speed", depth=2000)
        imu_pub = tester.publisher(Imu, "/imu", depth=10000)
        speed_pub = tester.publisher(TwistWithCovarianceStamped, "/speed", depth=1000)
        up = wait_until(
            lambda: (
                (tester.node.count_subscribers("/imu") >= 2 and tester.node.count_subscribers("/speed") >= 1)
                or not all(n.running for n in nodes.values())
            ),
            90.0,
        )
        assert up, {k: n.log() for k, n in nodes.items()}
        nan3 = [math.nan] * 3
        primers = prime(
            tester,
            {f"{names[n]}: IMU input": ["imu"] for n in nodes},
            lambda: imu_pub.publish(imu_msg(int(imu.t_ns[0]) - 10 * 10**9, nan3, nan3)),
        )

        def received(node: str, count: int = len(imu)) -> bool:
            st = tester.latest_status(f"{names[node]}: IMU input")
            want = count + primers[f"{names[node]}: IMU input"]["imu"]
            return st is not None and int(st.number("messages_in")) >= want

        start = time.monotonic()
        k = 0
        for i in range(len(imu)):
            if i % CHUNK == 0 and i >= BACKLOG:  # flow control: at most BACKLOG messages in flight
                behind = i - BACKLOG
                assert wait_until(lambda: all(received(n, behind) for n in nodes), 30.0, 0.02)  # noqa: B023
            imu_pub.publish(imu_message_of(imu, i))
            while k < len(speeds) and speeds.deliver_after[k] <= i:
                speed_pub.publish(speed_message_of(speeds, k))
                k += 1
            time.sleep(PUBLISH_PERIOD_S)
        while k < len(speeds):
            speed_pub.publish(speed_message_of(speeds, k))
            k += 1
        publish_s = time.monotonic() - start

        def settled() -> bool:
            filt = tester.latest_status(f"{names['ekf_node']}: filter")
            inf = tester.latest_status(f"{names['speed_node']}: speed inference")
            return (
                all(received(n) for n in nodes)
                and filt is not None
                and int(filt.number("speed_messages_in")) >= len(speeds)
                and inf is not None
                and int(inf.number("speeds_published")) + int(inf.number("windows_dropped_backlog"))
                >= len(f.expected.window_ends_ns)
            )

        if not wait_until(settled, 60.0, 0.1):
            keys = (
                "messages_in",
                "rejected_total",
                "speed_messages_in",
                "speeds_published",
                "windows_pending",
            )
            report = {
                st.name: {key: st.values.get(key) for key in keys}
                for n in names.values()
                for st in [tester.latest_status(f"{n}: IMU input"), tester.latest_status(n)]
                if st is not None
            }
            pytest.fail(f"nodes did not take every message: {report}, {len(imu)} IMU, {len(speeds)} speeds")
        seen = len(tester.statuses(f"{names['ekf_node']}: filter"))
        wait_until(lambda: len(tester.statuses(f"{names['ekf_node']}: filter")) >= seen + 2, 5.0)
        inputs = {n: tester.latest_status(f"{names[n]}: IMU input") for n in nodes}
        filt = tester.latest_status(f"{names['ekf_node']}: filter")
        inference = tester.latest_status(f"{names['speed_node']}: speed inference")
        for name, node in nodes.items():
            assert node.running, f"{name} died:\n{node.log()}"
        live_odom = odometry_arrays(odom.items)
        cnn_speeds = cnn.items
    finally:
        tester.close()
    exits = {name: node.stop()[0] for name, node in nodes.items()}
    assert exits == {"speed_node": 0, "ekf_node": 0}
    print(f"published {len(imu)} IMU + {len(speeds)} speed messages in {publish_s:.1f} s")

    for name, st in inputs.items():
        assert st is not None
        n_primers = primers[f"{names[name]}: IMU input"]["imu"]
        got = {
            key: int(st.number(key)) for key in ("messages_in", "rejected_non_finite", "rejected_saturated")
        }
        got.update({key: int(st.number(key)) for key in ("rejected_out_of_order", "rejected_duplicate")})
        got.update({key: int(st.number(key)) for key in ("gaps", "grid_lost", "time_resets")})
        got["samples_out"] = int(st.number("grid_samples_out"))
        got["windows_out"] = int(st.number("windows_out"))
        want = {key: exp[key] for key in got if key != "messages_in"}
        want["messages_in"] = len(imu) + n_primers  # DDS dropped nothing
        want["rejected_non_finite"] += n_primers
        assert got == want, name
    assert filt is not None
    assert int(filt.number("speed_messages_in")) == len(speeds)  # DDS dropped nothing
    assert int(filt.number("filter_speed_rejected_non_finite")) == f.expected.speed["speed_non_finite"]
    assert int(filt.number("speeds_rejected_duplicate")) == f.expected.speed["speeds_rejected_duplicate"]
    assert int(filt.number("speeds_dropped_stale")) == 0
    assert int(filt.number("filter_gaps")) == f.expected.filter_gaps
    assert int(filt.number("time_resets")) == int(filt.number("non_finite_resets")) == 0
    assert int(filt.number("speed_message_errors")) == 0
    assert inference is not None
    assert int(inference.number("windows_dropped_backlog")) == 0
    assert int(inference.number("speeds_non_finite")) == 0
    assert int(inference.number("speeds_published")) == len(f.expected.window_ends_ns) == len(cnn_speeds)
    assert all(math.isfinite(m.twist.twist.linear.x) for m in cnn_speeds)
    assert live_odom.t_ns.shape[0] == int(filt.number("odom_published")) > 1000
    for arr in (live_odom.position_m, live_odom.orientation_wxyz, live_odom.pose_covariance):
        assert bool(np.isfinite(arr).all())
    a_b = np.array(f.expected.gap_intervals_ns)
    inside = (live_odom.t_ns[:, None] > a_b[:, 0]) & (live_odom.t_ns[:, None] < a_b[:, 1])
    assert not bool(inside.any()), "odometry inside a gap"
    record_faults(fault_record, f, "nodes over DDS")


# --------------------------------------------------------------------------------- the generator


def test_fault_injection_is_seeded_and_validates_its_config() -> None:
    from deep_speed_ins.errors import ConfigError
    from deep_speed_ins.imu.config import ImuStreamConfig

    noise = ImuNoiseConfig(dropout_probability=0.0)  # dropouts would make rejected samples gaps
    rec = simulate("walk_stops", 60.0, seed=1, config=SimConfig(imu_rate_hz=IMU_RATE_HZ, noise=noise))
    cfg = FaultConfig(seed=4, gap_count=2, gap_spacing_s=5.0)
    a, b = inject_faults(rec, STREAM, cfg), inject_faults(rec, STREAM, cfg)
    np.testing.assert_array_equal(a.imu.t_ns, b.imu.t_ns)
    np.testing.assert_array_equal(a.imu.fault, b.imu.fault)
    np.testing.assert_array_equal(a.speed.speed_mps, b.speed.speed_mps)
    assert a.expected == b.expected
    other = inject_faults(rec, STREAM, FaultConfig(seed=5, gap_count=2, gap_spacing_s=5.0))
    assert not np.array_equal(other.imu.fault, a.imu.fault)
    gaps_s = sorted((q - p) / 1e9 for p, q in a.expected.gap_intervals_ns)
    assert gaps_s[0] == pytest.approx(0.2, abs=0.03)  # the shortest and the longest gap of the mix
    assert gaps_s[-1] == pytest.approx(10.0, abs=0.03)
    for bad in ({"imu_non_finite_rate": 0.5}, {"gap_min_s": 0.0}, {"separation": 1}, {"seed": -1}):
        with pytest.raises(ConfigError):
            FaultConfig(**bad)
    with pytest.raises(ConfigError, match="clip levels"):
        inject_faults(rec, ImuStreamConfig(accel_saturation_mps2=500.0), cfg)
    with pytest.raises(ConfigError, match="too short"):
        inject_faults(rec, STREAM, FaultConfig(gap_count=8))
    with pytest.raises(ConfigError, match="spacing"):
        inject_faults(simulate("walk", 20.0, seed=1, config=SimConfig(imu_rate_hz=20.0)), STREAM, cfg)
