"""The replay's fast paths pinned to their reference paths: the batch filter path of the odometry
pipeline (InsEkf.on_imu_batch_states, OdometryPipeline._process_batch_run) equals the per-sample loop
bit for bit, speeds, fallback, decimation and clock resets included."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from test_replay_harness import OraclePredictor, walk

from deep_speed_ins.ekf.config import EkfConfig
from deep_speed_ins.ekf.filter import InsEkf
from deep_speed_ins.ekf.records import SpeedMeasurement
from deep_speed_ins.imu.config import ImuStreamConfig
from deep_speed_ins.imu.stream import ImuStream
from deep_speed_ins.pipeline.odometry import OdometryBatch, OdometryPipeline
from deep_speed_ins.pipeline.speed import SpeedPipeline
from deep_speed_ins.sim.simulator import SimRecording

STREAM = ImuStreamConfig(max_stream_lag_s=1.0)
FIELDS = [f.name for f in dataclasses.fields(OdometryBatch)]


@pytest.fixture(scope="module")
def rec() -> SimRecording:
    # Standing first (the filter initialises), then walking with stops; noise, jitter, dropouts.
    return walk(20.0, seed=5, dropout_probability=0.01)


def _grid(rec: SimRecording) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    stream = ImuStream(STREAM)
    stream.push_imu_batch(rec.imu_t_ns, rec.gyro_rad_s, rec.accel_mps2)
    s = stream.pop_samples()
    return s.t_ns, s.gyro_rad_s, s.accel_mps2


def _speeds(rec: SimRecording) -> list[SpeedMeasurement]:
    sp = SpeedPipeline(STREAM, OraclePredictor(rec))
    sp.push_imu_batch(rec.imu_t_ns, rec.gyro_rad_s, rec.accel_mps2)
    return sp.process()


def test_on_imu_batch_states_equals_per_sample_on_imu(rec: SimRecording) -> None:
    """Chunks of the grid through on_imu_batch_states give, row by row, exactly the nominal state and
    core covariance that on_imu + nominal_state/covariance give, with speeds arriving between chunks
    (late: rollback; ahead of the IMU: held inside the filter and applied mid-chunk)."""
    t, g, a = _grid(rec)
    speeds = _speeds(rec)
    ref, fast = InsEkf(EkfConfig()), InsEkf(EkfConfig())
    sizes = [37, 1, 120, 64, 5]
    start, c = 0, 0
    ref_x: list[np.ndarray] = []
    ref_p: list[np.ndarray] = []
    fast_x: list[np.ndarray] = []
    fast_p: list[np.ndarray] = []
    applied = 0
    while start < t.shape[0]:
        stop = min(t.shape[0], start + sizes[c % len(sizes)])
        c += 1
        for i in range(start, stop):
            used = ref.on_imu(int(t[i]), g[i], a[i])
            if used and ref.initialized:
                ref_x.append(ref.nominal_state())
                ref_p.append(ref.covariance())
        used_b, x, p = fast.on_imu_batch_states(t[start:stop], g[start:stop], a[start:stop])
        keep = used_b & np.isfinite(x[:, 0])
        fast_x.extend(x[keep])
        fast_p.extend(p[keep])
        # Speeds ending up to 0.6 s after the newest sample arrive now: some late, some ahead.
        while speeds and speeds[0].t_end_ns <= int(t[stop - 1]) + 600_000_000:
            m = speeds.pop(0)
            r1, r2 = ref.on_speed(m), fast.on_speed(m)
            assert (r1.accepted, r1.reason, r1.replayed_samples) == (
                r2.accepted,
                r2.reason,
                r2.replayed_samples,
            )
            np.testing.assert_array_equal(r1.nis, r2.nis)
            applied += 1
        start = stop
    assert applied > 30
    assert ref.counters["rollbacks"] >= 5
    assert ref.counters["speed_held"] >= 5
    assert len(ref_x) == len(fast_x) > 1500
    np.testing.assert_array_equal(np.array(fast_x), np.array(ref_x))
    np.testing.assert_array_equal(np.array(fast_p), np.array(ref_p))
    np.testing.assert_array_equal(fast.covariance(full=True), ref.covariance(full=True))
    assert fast.counters == ref.counters


def _per_sample_only(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(OdometryPipeline, "_batch_run_end", lambda self, i, t_ns, breaks: i)


def _drive(
    rec: SimRecording, passes: int, publish_rate_hz: float, broken: bool
) -> tuple[OdometryBatch, dict[str, int], list[tuple[int, str]]]:
    """Both pipelines as the replay drives them, in uneven chunks, over ``passes`` loops of ``rec``
    (clock resets), speeds pushed after each chunk (some late, some ahead of the filter)."""
    t0 = int(rec.truth_t_ns[0])
    oracle = OraclePredictor(rec, nan_after_ns=t0 + 8_000_000_000 if broken else None)
    sp = SpeedPipeline(STREAM, oracle)
    op = OdometryPipeline(STREAM, EkfConfig(), speed_timeout_s=1.0, publish_rate_hz=publish_rate_hz)
    out: list[OdometryBatch] = []
    n = rec.imu_t_ns.shape[0]
    sizes = [411, 7, 150, 1, 999]
    for _ in range(passes):
        start, c = 0, 0
        held_back: list[SpeedMeasurement] = []
        while start < n:
            stop = min(n, start + sizes[c % len(sizes)])
            c += 1
            sl = slice(start, stop)
            sp.push_imu_batch(rec.imu_t_ns[sl], rec.gyro_rad_s[sl], rec.accel_mps2[sl])
            op.push_imu_batch(rec.imu_t_ns[sl], rec.gyro_rad_s[sl], rec.accel_mps2[sl])
            new = sp.process()
            # Every other speed goes in before the odometry runs (held), the rest after it (late).
            for m in new[::2]:
                op.push_speed(m)
            held_back.extend(new[1::2])
            out.append(op.process())
            for m in held_back:
                op.push_speed(m)
            held_back = []
            start = stop
    rows = OdometryBatch(*(np.concatenate([getattr(b, f) for b in out]) for f in FIELDS))
    return rows, op.counters, [(e.t_ns, e.kind) for e in op.pop_events()]


@pytest.mark.parametrize(
    ("passes", "publish_rate_hz", "broken"),
    [(1, 0.0, False), (2, 10.0, True), (1, 25.0, False)],
    ids=["every-sample", "looped-decimated-fallback", "decimated"],
)
def test_pipeline_batch_path_equals_the_per_sample_loop(
    rec: SimRecording, monkeypatch: pytest.MonkeyPatch, passes: int, publish_rate_hz: float, broken: bool
) -> None:
    calls = {"on_imu": 0}
    on_imu = InsEkf.on_imu

    def counting(self: InsEkf, t_ns: int, gyro: np.ndarray, accel: np.ndarray) -> bool:
        calls["on_imu"] += 1
        return on_imu(self, t_ns, gyro, accel)

    monkeypatch.setattr(InsEkf, "on_imu", counting)
    fast, fast_counters, fast_events = _drive(rec, passes, publish_rate_hz, broken)
    per_sample_calls_fast = calls["on_imu"]
    with monkeypatch.context() as m:
        _per_sample_only(m)
        calls["on_imu"] = 0
        ref, ref_counters, ref_events = _drive(rec, passes, publish_rate_hz, broken)
    grid = ref_counters["samples"]
    assert calls["on_imu"] == grid  # the reference really is the per-sample loop
    # The batch path carries most samples (the rest: before initialisation, the fallback, resets).
    assert per_sample_calls_fast < (0.8 if broken else 0.15) * grid
    assert len(fast) == len(ref) > 100 * passes
    for name in FIELDS:
        np.testing.assert_array_equal(getattr(fast, name), getattr(ref, name), err_msg=name)
    assert fast_counters == ref_counters
    assert fast_events == ref_events
    assert ref_counters["speed_applied"] >= 4 * passes
    assert ref_counters["speeds_held"] >= 4 * passes  # applied by the batch path at their window end
    if broken:
        assert ref_counters["fallback_activations"] >= 2
        assert ref_counters["time_resets"] == 1
