"""The shared processing chains (deep_speed_ins.pipeline): equal to the filter's own API, batch = per
sample, the speed latency model, the cnn fallback, clock resets, decimation, the device rotation."""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np
import pytest
from test_replay_harness import OraclePredictor, walk

from deep_speed_ins.ekf.config import EkfConfig, SpeedMode
from deep_speed_ins.ekf.filter import InsEkf
from deep_speed_ins.ekf.records import SpeedMeasurement
from deep_speed_ins.errors import ConfigError
from deep_speed_ins.geometry import quat_from_euler_rpy, quat_to_rotmat
from deep_speed_ins.imu.config import ImuStreamConfig
from deep_speed_ins.imu.stream import ImuStream
from deep_speed_ins.pipeline.odometry import OdometryBatch, OdometryPipeline, odometry_from_states
from deep_speed_ins.pipeline.speed import SpeedPipeline
from deep_speed_ins.sim.simulator import SimRecording

STREAM = ImuStreamConfig(max_stream_lag_s=1.0)
FIELDS = [f.name for f in dataclasses.fields(OdometryBatch)]


@pytest.fixture(scope="module")
def rec() -> SimRecording:
    # Standing first (the filter initialises), then walking with stops; phone-grade noise, jitter, dropouts.
    return walk(20.0, seed=3, dropout_probability=0.01)


def _grid(rec: SimRecording) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    stream = ImuStream(STREAM)
    stream.push_imu_batch(rec.imu_t_ns, rec.gyro_rad_s, rec.accel_mps2)
    s = stream.pop_samples()
    return s.t_ns, s.gyro_rad_s, s.accel_mps2


def _assert_batches_equal(a: OdometryBatch, b: OdometryBatch, atol: float = 0.0) -> None:
    assert len(a) == len(b)
    for name in FIELDS:
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=0, atol=atol, err_msg=name)


def _concat(batches: list[OdometryBatch]) -> OdometryBatch:
    return OdometryBatch(*(np.concatenate([getattr(b, n) for b in batches]) for n in FIELDS))


def test_rows_equal_the_filter_estimate_at_every_sample(rec: SimRecording) -> None:
    """odometry_from_states (vectorised) == InsEkf.estimate() sample by sample, gaps included."""
    cfg = EkfConfig(speed_mode=SpeedMode.CONSTANT)
    t, g, a = _grid(rec)
    # A 0.3 s hole: a filter gap (dt > max_dt_s) inside the run.
    keep = (t < t[800]) | (t > t[800] + 300_000_000)
    t, g, a = t[keep], g[keep], a[keep]
    ekf = InsEkf(cfg)
    expected, states, covs, gyro, stamps = [], [], [], [], []
    for i in range(t.shape[0]):
        used = ekf.on_imu(int(t[i]), g[i], a[i])
        if used and ekf.initialized:
            expected.append(ekf.estimate())
            states.append(ekf.nominal_state())
            covs.append(ekf.covariance())
            gyro.append(g[i])
            stamps.append(int(t[i]))
    assert ekf.counters["gaps"] == 1
    rows = odometry_from_states(np.array(stamps), np.array(states), np.array(covs), np.array(gyro), cfg)
    assert len(rows) == len(expected) > 1500
    for i, est in enumerate(expected):
        got = rows.estimate(i)
        assert got.t_ns == est.t_ns
        for name in ("position_m", "orientation_wxyz", "velocity_nav_mps", "velocity_body_mps"):
            np.testing.assert_allclose(getattr(got, name), getattr(est, name), rtol=0, atol=1e-12)
        for name in ("angular_rate_body_rad_s", "pose_covariance", "twist_covariance"):
            np.testing.assert_allclose(getattr(got, name), getattr(est, name), rtol=1e-12, atol=1e-15)


def test_pipeline_equals_a_hand_fed_filter(rec: SimRecording) -> None:
    """OdometryPipeline == the filter fed by hand, speeds applied right after the sample at t_end."""
    oracle = OraclePredictor(rec)
    speeds = SpeedPipeline(STREAM, oracle)
    speeds.push_imu_batch(rec.imu_t_ns, rec.gyro_rad_s, rec.accel_mps2)
    measurements = speeds.process()
    assert len(measurements) == speeds.counters["windows"] == speeds.counters["stream_windows_out"] > 30
    assert all(
        m.t_end_ns % STREAM.hop_ns == 0 and m.t_end_ns - m.t_start_ns == STREAM.window_ns
        for m in measurements
    )

    cfg = EkfConfig()
    pipe = OdometryPipeline(STREAM, cfg)
    pipe.push_imu_batch(rec.imu_t_ns, rec.gyro_rad_s, rec.accel_mps2)
    for m in measurements:
        assert pipe.push_speed(m).pending  # all ahead of the filter: held
    rows = pipe.process()
    assert pipe.held_speeds == 0
    assert pipe.counters["speed_applied"] > 0.8 * len(measurements)
    assert pipe.counters["fallback_activations"] == 0

    t, g, a = _grid(rec)
    by_end = {m.t_end_ns: m for m in measurements}
    ekf = InsEkf(cfg)
    pos = []
    for i in range(t.shape[0]):
        used = ekf.on_imu(int(t[i]), g[i], a[i])
        if used and ekf.initialized:
            pos.append(ekf.estimate().position_m)
        due = by_end.get(int(t[i]))
        if due is not None and ekf.initialized:
            ekf.on_speed(due)
    np.testing.assert_array_equal(rows.position_m, np.array(pos))


def test_batch_and_per_sample_pushes_agree_and_late_speeds_roll_back(rec: SimRecording) -> None:
    """Live style (one sample at a time, each speed arriving 0.3 s of data late) ends in the state of
    replay style (one batch, speeds on time); odometry before an arrival may differ, after it is equal."""
    oracle = OraclePredictor(rec)
    cfg = EkfConfig()
    # Replay style.
    sp_b = SpeedPipeline(STREAM, oracle)
    op_b = OdometryPipeline(STREAM, cfg)
    sp_b.push_imu_batch(rec.imu_t_ns, rec.gyro_rad_s, rec.accel_mps2)
    op_b.push_imu_batch(rec.imu_t_ns, rec.gyro_rad_s, rec.accel_mps2)
    measurements = sp_b.process()
    for m in measurements:
        op_b.push_speed(m)
    batch = op_b.process()
    # Live style.
    sp_l = SpeedPipeline(STREAM, oracle)
    op_l = OdometryPipeline(STREAM, cfg)
    late: list[SpeedMeasurement] = []
    rows: list[OdometryBatch] = []
    for i in range(rec.imu_t_ns.shape[0]):
        t = int(rec.imu_t_ns[i])
        sp_l.push_imu(t, rec.gyro_rad_s[i], rec.accel_mps2[i])
        op_l.push_imu(t, rec.gyro_rad_s[i], rec.accel_mps2[i])
        late.extend(sp_l.process())
        rows.append(op_l.process())
        while late and late[0].t_end_ns + 300_000_000 <= t:
            op_l.push_speed(late.pop(0))
    for m in late:  # the last ones arrive after the data ended
        op_l.push_speed(m)
    live = _concat(rows)
    assert op_l.counters["ekf_rollbacks"] > 20
    assert live.t_ns.tolist() == batch.t_ns.tolist()
    # After the last speed's arrival both filters hold the same state.
    np.testing.assert_allclose(op_l.ekf.nominal_state(), op_b.ekf.nominal_state(), rtol=0, atol=1e-9)
    np.testing.assert_allclose(live.position_m[-1], batch.position_m[-1], atol=1e-9)
    # Rows are equal except between a window end and its speed's arrival (+ one input period of slack),
    # where the live filter does not have that speed yet.
    ends = np.array(sorted(m.t_end_ns for m in measurements), dtype=np.int64)
    since = live.t_ns[:, None] - ends[None, :]
    waiting = np.any((since >= 0) & (since < 300_000_000 + 50_000_000), axis=1)
    assert 0.3 < float(np.mean(~waiting)) < 0.5
    np.testing.assert_allclose(live.position_m[~waiting], batch.position_m[~waiting], rtol=0, atol=1e-9)
    np.testing.assert_allclose(
        live.pose_covariance[~waiting], batch.pose_covariance[~waiting], rtol=1e-9, atol=1e-15
    )
    assert float(np.abs(live.position_m[waiting] - batch.position_m[waiting]).max()) > 1e-6


def test_fallback_starts_after_the_timeout_and_ends_when_speeds_resume(rec: SimRecording) -> None:
    cfg = EkfConfig()
    t0 = int(rec.truth_t_ns[0])  # a whole second: grid and window ends are offsets from it
    broken = OraclePredictor(rec, nan_after_ns=t0 + 8_000_000_000)
    sp = SpeedPipeline(STREAM, broken)
    op = OdometryPipeline(STREAM, cfg, speed_timeout_s=2.0)
    sp.push_imu_batch(rec.imu_t_ns, rec.gyro_rad_s, rec.accel_mps2)
    op.push_imu_batch(rec.imu_t_ns, rec.gyro_rad_s, rec.accel_mps2)
    good = sp.process()
    assert sp.counters["speeds_non_finite"] > 10
    assert max(m.t_end_ns for m in good) == t0 + 8_000_000_000
    for m in good:
        op.push_speed(m)
    op.process()
    events = op.pop_events()
    on = [e for e in events if e.kind == "fallback_on"]
    assert len(on) == 1
    # The last speed ended at 8.0 s: the first grid sample more than 2 s later is 10.01 s.
    assert on[0].t_ns == t0 + 10_010_000_000
    assert op.fallback_active
    assert op.counters["fallback_speeds_applied"] > 5
    assert math.isclose(op.last_speed_age_s, (int(op.ekf.t_ns) - (t0 + 8_000_000_000)) / 1e9)
    # A speed arriving now ends the fallback.
    t_end = (int(op.ekf.t_ns) // STREAM.hop_ns) * STREAM.hop_ns
    op.push_speed(SpeedMeasurement(t_end - STREAM.window_ns, t_end, 1.0, 0.01))
    assert not op.fallback_active
    assert [e.kind for e in op.pop_events()] == ["fallback_off"]
    assert op.counters["fallback_recoveries"] == 1


def test_a_backlog_of_late_speeds_does_not_flap_the_fallback(rec: SimRecording) -> None:
    """A speed node 3 s behind (timeout 2 s): the fallback starts once; the late speeds are applied as
    they come but end it only when one is within the timeout again."""
    oracle = OraclePredictor(rec)
    speeds = SpeedPipeline(STREAM, oracle)
    speeds.push_imu_batch(rec.imu_t_ns, rec.gyro_rad_s, rec.accel_mps2)
    measurements = speeds.process()
    op = OdometryPipeline(STREAM, EkfConfig(max_speed_delay_s=5.0), speed_timeout_s=2.0)
    late = list(measurements)
    t0 = int(rec.truth_t_ns[0])
    for i in range(rec.imu_t_ns.shape[0]):
        t = int(rec.imu_t_ns[i])
        op.push_imu(t, rec.gyro_rad_s[i], rec.accel_mps2[i])
        op.process()
        # 3 s late until 12 s, then on time.
        delay = 3_000_000_000 if t < t0 + 12_000_000_000 else 0
        while late and late[0].t_end_ns + delay <= t:
            op.push_speed(late.pop(0))
    kinds = [e.kind for e in op.pop_events()]
    assert kinds.count("fallback_on") == 1
    assert kinds.count("fallback_off") == 1
    assert op.counters["speed_applied"] > 25


def test_clock_reset_restarts_the_filter_and_drops_old_speeds(rec: SimRecording) -> None:
    cfg = EkfConfig()
    op = OdometryPipeline(STREAM, cfg)
    op.push_imu_batch(rec.imu_t_ns, rec.gyro_rad_s, rec.accel_mps2)
    first = op.process()
    # A speed for a window beyond the data: held; then the clock jumps back (looped bag).
    t_future = (int(rec.imu_t_ns[-1]) // STREAM.hop_ns + 2) * STREAM.hop_ns
    assert op.push_speed(SpeedMeasurement(t_future - STREAM.window_ns, t_future, 1.0, 0.01)).pending
    head = 500  # the first 5 s of the second pass
    op.push_imu_batch(rec.imu_t_ns[:head], rec.gyro_rad_s[:head], rec.accel_mps2[:head])
    assert op.held_speeds == 0
    assert op.counters["speeds_dropped_stale"] == 1
    # An old epoch's speed still in flight (it ends near the old epoch's last stamp, far ahead of the
    # new epoch's IMU) is refused; a speed just ahead of the new IMU is the new epoch's and is held.
    t_old = t_future - 2 * STREAM.hop_ns
    assert op.push_speed(SpeedMeasurement(t_old - STREAM.window_ns, t_old, 1.0, 0.01)).reason == "stale"
    assert op.counters["speeds_dropped_stale"] == 2
    op.push_imu_batch(rec.imu_t_ns[head:], rec.gyro_rad_s[head:], rec.accel_mps2[head:])
    second = op.process()
    assert op.counters["time_resets"] == 1
    kinds = [e.kind for e in op.pop_events()]
    assert kinds == ["initialized", "fallback_on", "time_reset", "initialized", "fallback_on"]
    assert op.counters["ekf_initializations"] == 2
    # The second pass starts from scratch: the same rows as the first (mode cnn without speeds falls
    # back identically in both passes).
    _assert_batches_equal(first, second)
    # Once the new epoch has passed the old one's end, a speed ahead of the IMU (a lagging IMU topic)
    # is held, however far ahead.
    later = rec.imu_t_ns + (rec.imu_t_ns[-1] - rec.imu_t_ns[0]) + 10_000_000
    op.push_imu_batch(later, rec.gyro_rad_s, rec.accel_mps2)
    t_ahead = (int(later[-1]) // STREAM.hop_ns + 8) * STREAM.hop_ns
    assert op.push_speed(SpeedMeasurement(t_ahead - STREAM.window_ns, t_ahead, 1.0, 0.01)).pending


def test_publish_rate_decimates_on_absolute_time(rec: SimRecording) -> None:
    full = OdometryPipeline(STREAM, EkfConfig(speed_mode=SpeedMode.CONSTANT))
    dec = OdometryPipeline(STREAM, EkfConfig(speed_mode=SpeedMode.CONSTANT), publish_rate_hz=10.0)
    for p in (full, dec):
        p.push_imu_batch(rec.imu_t_ns, rec.gyro_rad_s, rec.accel_mps2)
    a, b = full.process(), dec.process()
    buckets = a.t_ns // 100_000_000
    first_in_bucket = np.concatenate(([True], np.diff(buckets) != 0))
    np.testing.assert_array_equal(b.t_ns, a.t_ns[first_in_bucket])
    np.testing.assert_array_equal(b.position_m, a.position_m[first_in_bucket])
    assert abs(len(b) - len(a) / 10) <= 2


def test_device_rotation_is_applied_before_the_stream(rec: SimRecording) -> None:
    """Data recorded in a device frame rotated by R_db, with device_to_body = R_bd: the same odometry."""
    rpy = (0.3, -0.2, 1.1)
    r_bd = quat_to_rotmat(quat_from_euler_rpy(*rpy))
    gyro_dev = rec.gyro_rad_s @ r_bd  # v_dev = R_bd^T v_body, row-wise
    accel_dev = rec.accel_mps2 @ r_bd
    plain = OdometryPipeline(STREAM, EkfConfig(speed_mode=SpeedMode.CONSTANT))
    plain.push_imu_batch(rec.imu_t_ns, rec.gyro_rad_s, rec.accel_mps2)
    rotated = OdometryPipeline(STREAM, EkfConfig(speed_mode=SpeedMode.CONSTANT), device_to_body_rpy_rad=rpy)
    half = rec.imu_t_ns.shape[0] // 2
    rotated.push_imu_batch(rec.imu_t_ns[:half], gyro_dev[:half], accel_dev[:half])
    for i in range(half, rec.imu_t_ns.shape[0]):  # the per-sample path rotates too
        rotated.push_imu(int(rec.imu_t_ns[i]), gyro_dev[i], accel_dev[i])
    _assert_batches_equal(plain.process(), rotated.process(), atol=1e-6)


def test_split_pushes_in_slices_equal_combined(rec: SimRecording) -> None:
    """Split topics pushed gyro-then-accel in slices shorter than the lag bound (as the replay does)
    give the combined stream's speeds; one whole-recording gyro batch first would lose them to the
    bound (a stream lagging more than max_stream_lag_s is given up)."""
    oracle = OraclePredictor(rec)
    combined, split, unsliced = (SpeedPipeline(STREAM, oracle) for _ in range(3))
    combined.push_imu_batch(rec.imu_t_ns, rec.gyro_rad_s, rec.accel_mps2)
    t = rec.imu_t_ns
    edges = np.searchsorted(t, np.arange(t[0], t[-1] + 500_000_000, 500_000_000))
    for a, b in itertools.pairwise(edges):
        split.push_gyro_batch(t[a:b], rec.gyro_rad_s[a:b])
        split.push_accel_batch(t[a:b], rec.accel_mps2[a:b])
    unsliced.push_gyro_batch(t, rec.gyro_rad_s)
    unsliced.push_accel_batch(t, rec.accel_mps2)
    expected = combined.process()
    assert len(expected) > 30
    assert split.process() == expected
    assert unsliced.process() == []
    assert unsliced.counters["stream_samples_out"] <= 101  # only the last second (the lag bound) is left


def test_speed_pipeline_backlog_and_model_checks(rec: SimRecording) -> None:
    oracle = OraclePredictor(rec, components=False)
    sp = SpeedPipeline(STREAM, oracle, max_pending_windows=4, max_batch=3)
    sp.push_imu_batch(rec.imu_t_ns, rec.gyro_rad_s, rec.accel_mps2)
    out = sp.process()
    c = sp.counters
    assert len(out) == 4
    assert c["windows_dropped"] == c["windows"] - 4 > 0
    assert c["predict_calls"] == 2  # 4 windows in batches of at most 3
    assert out[-1].t_end_ns == max(m.t_end_ns for m in out)
    assert all(m.horizontal_mps is None and m.vertical_variance_mps2 is None for m in out)

    class WrongWindow(OraclePredictor):
        window_s = 1.0

    with pytest.raises(ConfigError, match="windows at"):
        SpeedPipeline(STREAM, WrongWindow(rec))


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"speed_timeout_s": 0.0}, "speed_timeout_s"),
        ({"publish_rate_hz": -1.0}, "publish_rate_hz"),
        ({"publish_rate_hz": 500.0}, "must not exceed"),
        ({"max_held": 0}, "max_held"),
        ({"device_to_body_rpy_rad": (0.0, math.nan, 0.0)}, "three finite angles"),
    ],
)
def test_bad_settings_are_one_line_config_errors(kwargs: dict[str, object], message: str) -> None:
    with pytest.raises(ConfigError, match=message) as exc:
        OdometryPipeline(STREAM, EkfConfig(), **kwargs)  # type: ignore[arg-type]
    assert "\n" not in str(exc.value)
    with pytest.raises(ConfigError, match="disagree"):
        OdometryPipeline(STREAM, EkfConfig(clone_interval_s=1.0))


def test_given_start_and_grid_samples_equal_a_hand_fed_filter(rec: SimRecording) -> None:
    """initialize + process_grid + speeds at their window ends (the evaluation's dead reckoning) ==
    InsEkf fed the same by hand, bit for bit; no fallback without a timeout, however long the gap."""
    from deep_speed_ins.imu.stream import ImuSamples

    t, g, a = _grid(rec)
    oracle = OraclePredictor(rec)
    speeds = SpeedPipeline(STREAM, oracle)
    speeds.push_imu_batch(rec.imu_t_ns, rec.gyro_rad_s, rec.accel_mps2)
    measurements = [m for m in speeds.process() if m.t_end_ns < t[400] or m.t_end_ns > t[1200]]
    cfg = EkfConfig()
    q0 = rec.orientation_wxyz[0]
    ref = InsEkf(cfg)
    ref.initialize(int(t[0]), np.zeros(3), np.zeros(3), q0)
    pipe = OdometryPipeline(STREAM, cfg, speed_timeout_s=None)
    pipe.initialize(int(t[0]), np.zeros(3), np.zeros(3), q0)
    i = 1
    for m in measurements:
        j = int(np.searchsorted(t, m.t_end_ns, side="right"))
        if j > i:
            ref.on_imu_batch(t[i:j], g[i:j], a[i:j])
            pipe.process_grid(ImuSamples(t[i:j], g[i:j], a[i:j]))
            i = j
        got, want = pipe.push_speed(m), ref.on_speed(m)
        assert (got.accepted, got.reason, got.innovation) == (want.accepted, want.reason, want.innovation)
        np.testing.assert_array_equal(got.nis, want.nis)  # NaN when not applied
        np.testing.assert_array_equal(pipe.ekf.nominal_state(), ref.nominal_state())
    np.testing.assert_array_equal(pipe.ekf.covariance(full=True), ref.covariance(full=True))
    assert pipe.counters["fallback_activations"] == 0
    assert pipe.counters["ekf_speed_applied"] == ref.counters["speed_applied"] > 10
    with pytest.raises(ConfigError, match="grid instant"):
        pipe.process_grid(ImuSamples(t[1:3] + 1, g[1:3], a[1:3]))
