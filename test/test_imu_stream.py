"""Tests of the IMU stream core: validation, resampling, gaps, windows, resets, batch equivalence."""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray

from deep_speed_ins.errors import ConfigError
from deep_speed_ins.imu.config import ImuStreamConfig
from deep_speed_ins.imu.stream import COUNTER_NAMES, ImuSamples, ImuStream, ImuWindow

T0_NS = 1_700_000_000_123_456_789  # a realistic Unix-time stamp: grid arithmetic must stay exact in int64
PERIOD_NS = 10_000_000
REJECTIONS = (
    "rejected_non_finite",
    "rejected_saturated",
    "rejected_malformed",
    "rejected_out_of_order",
    "rejected_duplicate",
)


def jittered_stamps(
    rate_hz: float, duration_s: float, rng: np.random.Generator, start_ns: int = T0_NS
) -> NDArray[np.int64]:
    """Stamps at ``rate_hz`` with +-20 % period jitter, strictly increasing, ``(n,)`` int64."""
    period = 1e9 / rate_hz
    n = int(duration_s * rate_hz)
    jitter = rng.uniform(-0.2, 0.2, n) * period
    return (start_ns + np.round(np.arange(n) * period + jitter)).astype(np.int64)


def linear(
    t_ns: NDArray[np.int64], offset: NDArray[np.float64], slope: NDArray[np.float64]
) -> NDArray[np.float64]:
    """``offset + slope * (t - T0)`` in seconds, ``(n, 3)``; time differences taken in exact int64."""
    dt_s = (t_ns - T0_NS).astype(np.float64) * 1e-9
    return offset[None, :] + slope[None, :] * dt_s[:, None]


def windows_equal(a: list[ImuWindow], b: list[ImuWindow]) -> bool:
    return len(a) == len(b) and all(
        x.t_start_ns == y.t_start_ns and x.t_end_ns == y.t_end_ns and np.array_equal(x.data, y.data)
        for x, y in zip(a, b, strict=True)
    )


def samples_equal(a: ImuSamples, b: ImuSamples) -> bool:
    return (
        np.array_equal(a.t_ns, b.t_ns)
        and np.array_equal(a.gyro_rad_s, b.gyro_rad_s)
        and np.array_equal(a.accel_mps2, b.accel_mps2)
    )


def rows_of(samples: ImuSamples) -> NDArray[np.float32]:
    return np.hstack((samples.gyro_rad_s, samples.accel_mps2)).astype(np.float32)


# ------------------------------------------------------------------------------------------------ config


def test_config_defaults_and_derived_integers() -> None:
    cfg = ImuStreamConfig()
    assert cfg.period_ns == 10_000_000
    assert cfg.window_samples == 200
    assert cfg.window_ns == 2_000_000_000
    assert cfg.hop_samples == 50
    assert cfg.hop_ns == 500_000_000
    assert cfg.max_gap_ns == 100_000_000
    assert cfg.backward_jump_reset_ns == 1_000_000_000
    assert cfg.max_stream_lag_ns is None
    assert 150.0 < cfg.accel_saturation_mps2 < 16 * 9.80665  # just below +-16 g
    assert 34.0 < cfg.gyro_saturation_rad_s < np.radians(2000.0)  # just below +-2000 deg/s
    fast = ImuStreamConfig(rate_hz=2000.0, window_s=1.0, hop_s=0.25, max_stream_lag_s=0.5)
    assert (fast.period_ns, fast.window_samples, fast.hop_ns) == (500_000, 2000, 250_000_000)
    assert fast.max_stream_lag_ns == 500_000_000
    assert ImuStreamConfig(rate_hz=20.0).period_ns == 50_000_000


@pytest.mark.parametrize(
    ("kwargs", "fragment"),
    [
        ({"rate_hz": 10.0}, "rate_hz"),
        ({"rate_hz": 2500.0}, "rate_hz"),
        ({"rate_hz": float("nan")}, "rate_hz"),
        ({"rate_hz": float("inf")}, "rate_hz"),
        ({"rate_hz": "100"}, "rate_hz"),
        ({"rate_hz": True}, "rate_hz"),
        ({"rate_hz": 30.0}, "non-integer grid period"),
        ({"window_s": 2.005}, "window_s"),
        ({"window_s": -2.0}, "window_s"),
        ({"hop_s": 0.3333}, "hop_s"),
        ({"hop_s": 3.0}, "hop_s"),
        ({"max_gap_s": 0.005}, "max_gap_s"),
        ({"max_gap_s": 0.0}, "max_gap_s"),
        ({"accel_units": "G"}, "accel_units"),
        ({"standard_gravity_mps2": 0.0}, "standard_gravity_mps2"),
        ({"backward_jump_reset_s": float("nan")}, "backward_jump_reset_s"),
        ({"max_stream_lag_s": 0.05}, "max_stream_lag_s"),
        ({"max_stream_lag_s": -1.0}, "max_stream_lag_s"),
        ({"accel_saturation_mps2": 0.0}, "accel_saturation_mps2"),
        ({"gyro_saturation_rad_s": float("inf")}, "gyro_saturation_rad_s"),
    ],
)
def test_config_rejects_invalid_values_with_one_line(kwargs: dict[str, Any], fragment: str) -> None:
    with pytest.raises(ConfigError) as info:
        ImuStreamConfig(**kwargs)
    message = str(info.value)
    assert fragment in message
    assert "\n" not in message
    assert isinstance(info.value, ValueError)


def test_stream_rejects_a_non_config() -> None:
    with pytest.raises(ConfigError):
        ImuStream({"rate_hz": 100.0})  # type: ignore[arg-type]


# ---------------------------------------------------------------------------------------------- resampling


@pytest.mark.parametrize("input_hz", [37.0, 100.0, 250.0, 2000.0])
def test_resampling_is_exact_on_linear_signals(input_hz: float) -> None:
    rng = np.random.default_rng(int(input_hz))
    t = jittered_stamps(input_hz, 6.0, rng)
    g_off, g_slope = rng.normal(size=3), rng.normal(size=3)
    a_off, a_slope = rng.normal(size=3) * 5.0, rng.normal(size=3) * 3.0
    stream = ImuStream()
    stream.push_imu_batch(t, linear(t, g_off, g_slope), linear(t, a_off, a_slope))
    out = stream.pop_samples()

    first = -(-int(t[0]) // PERIOD_NS) * PERIOD_NS
    expected_t = np.arange(first, int(t[-1]) + 1, PERIOD_NS, dtype=np.int64)
    np.testing.assert_array_equal(out.t_ns, expected_t)  # every grid instant, nothing outside the data
    assert out.t_ns.dtype == np.int64
    np.testing.assert_allclose(out.gyro_rad_s, linear(out.t_ns, g_off, g_slope), rtol=0, atol=1e-12)
    np.testing.assert_allclose(out.accel_mps2, linear(out.t_ns, a_off, a_slope), rtol=0, atol=1e-12)
    c = stream.counters
    assert c["samples_out"] == expected_t.shape[0]
    assert c["gaps"] == 0
    assert c["grid_lost"] == 0


def test_samples_on_the_grid_are_copied_exactly() -> None:
    rng = np.random.default_rng(1)
    t = T0_NS - T0_NS % PERIOD_NS + PERIOD_NS * np.arange(300, dtype=np.int64)
    gyro, accel = rng.normal(size=(300, 3)), rng.normal(size=(300, 3))
    stream = ImuStream()
    stream.push_imu_batch(t, gyro, accel)
    out = stream.pop_samples()
    assert np.array_equal(out.t_ns, t)
    assert np.array_equal(out.gyro_rad_s, gyro)
    assert np.array_equal(out.accel_mps2, accel)


def test_split_streams_at_different_rates_and_offsets() -> None:
    rng = np.random.default_rng(2)
    tg = jittered_stamps(400.0, 5.0, rng, start_ns=T0_NS + 1_300_000)
    ta = jittered_stamps(97.0, 5.0, rng, start_ns=T0_NS + 4_100_000)
    g_off, g_slope, a_off, a_slope = (rng.normal(size=3) for _ in range(4))
    gyro, accel = linear(tg, g_off, g_slope), linear(ta, a_off, a_slope)

    stream = ImuStream()
    stream.push_gyro_batch(tg, gyro)
    stream.push_accel_batch(ta, accel)
    out = stream.pop_samples()
    first = -(-max(int(tg[0]), int(ta[0])) // PERIOD_NS) * PERIOD_NS
    last = min(int(tg[-1]), int(ta[-1])) // PERIOD_NS * PERIOD_NS
    np.testing.assert_array_equal(out.t_ns, np.arange(first, last + 1, PERIOD_NS))
    np.testing.assert_allclose(out.gyro_rad_s, linear(out.t_ns, g_off, g_slope), rtol=0, atol=1e-12)
    np.testing.assert_allclose(out.accel_mps2, linear(out.t_ns, a_off, a_slope), rtol=0, atol=1e-12)

    # Interleaving the two streams in arrival order gives exactly the same output.
    merged = sorted([(int(x), 0, i) for i, x in enumerate(tg)] + [(int(x), 1, i) for i, x in enumerate(ta)])
    live = ImuStream()
    for stamp, which, i in merged:
        if which == 0:
            live.push_gyro(stamp, gyro[i])
        else:
            live.push_accel(stamp, accel[i])
    assert samples_equal(live.pop_samples(), out)
    assert live.counters["accepted_gyro"] == tg.shape[0]
    assert live.counters["accepted_accel"] == ta.shape[0]


def test_g_units_are_converted() -> None:
    rng = np.random.default_rng(3)
    t = jittered_stamps(200.0, 3.0, rng)
    gyro, accel_g = rng.normal(size=(t.shape[0], 3)), rng.normal(size=(t.shape[0], 3))
    reference = ImuStream()
    reference.push_imu_batch(t, gyro, accel_g * 9.80665)
    in_g = ImuStream(ImuStreamConfig(accel_units="g"))
    in_g.push_imu_batch(t, gyro, accel_g)
    assert samples_equal(in_g.pop_samples(), reference.pop_samples())
    assert windows_equal(in_g.pop_windows(), reference.pop_windows())

    moon = ImuStream(ImuStreamConfig(accel_units="g", standard_gravity_mps2=1.625))
    moon.push_accel(0, [0.0, 0.0, 2.0])
    moon.push_accel(PERIOD_NS, [0.0, 0.0, 2.0])
    moon.push_gyro(0, [0.0, 0.0, 0.0])
    moon.push_gyro(PERIOD_NS, [0.0, 0.0, 0.0])
    np.testing.assert_array_equal(moon.pop_samples().accel_mps2, [[0.0, 0.0, 3.25]] * 2)


# ------------------------------------------------------------------------------------------------- windows


def test_windows_equal_slices_of_the_resampled_signal_and_end_on_hops() -> None:
    rng = np.random.default_rng(4)
    t = jittered_stamps(150.0, 12.0, rng)
    stream = ImuStream()
    stream.push_imu_batch(t, rng.normal(size=(t.shape[0], 3)), rng.normal(size=(t.shape[0], 3)))
    out = stream.pop_samples()
    windows = stream.pop_windows()
    cfg = stream.config
    rows = rows_of(out)
    index = {int(x): k for k, x in enumerate(out.t_ns)}
    w = cfg.window_samples
    expected_ends = [int(x) for k, x in enumerate(out.t_ns) if k >= w - 1 and int(x) % cfg.hop_ns == 0]
    assert [win.t_end_ns for win in windows] == expected_ends
    assert len(windows) >= 19  # 12 s of data, 2 s windows every 0.5 s
    for win in windows:
        assert win.t_end_ns % cfg.hop_ns == 0
        assert win.t_end_ns - win.t_start_ns == cfg.window_ns
        assert win.data.dtype == np.float32
        assert win.data.shape == (w, 6)
        k = index[win.t_end_ns]
        assert int(out.t_ns[k - w + 1]) == win.t_start_ns + cfg.period_ns
        assert np.array_equal(win.data, rows[k - w + 1 : k + 1])
    assert stream.counters["windows_out"] == len(windows)
    assert stream.pop_windows() == []
    assert stream.pop_samples().t_ns.shape == (0,)


def test_windows_are_copies() -> None:
    rng = np.random.default_rng(5)
    t = jittered_stamps(100.0, 3.0, rng)
    stream = ImuStream()
    stream.push_imu_batch(t, rng.normal(size=(t.shape[0], 3)), rng.normal(size=(t.shape[0], 3)))
    first = stream.pop_windows()
    kept = [w.data.copy() for w in first]
    stream.push_imu_batch(
        t + 3_000_000_000, rng.normal(size=(t.shape[0], 3)), rng.normal(size=(t.shape[0], 3))
    )
    assert len(stream.pop_windows()) > 0
    assert all(np.array_equal(a, w.data) for a, w in zip(kept, first, strict=True))


# ------------------------------------------------------------------------------------------ faults, counters


def test_counters_match_injected_faults_exactly() -> None:
    rng = np.random.default_rng(6)
    n = 600
    t = jittered_stamps(100.0, n / 100.0, rng)
    gyro, accel = rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
    stream, clean = ImuStream(), ImuStream()
    bad = {
        "rejected_non_finite": 0,
        "rejected_duplicate": 0,
        "rejected_out_of_order": 0,
        "rejected_malformed": 0,
    }
    for i in range(n):
        stream.push_imu(int(t[i]), gyro[i], accel[i])
        clean.push_imu(int(t[i]), gyro[i], accel[i])
        if i % 50 == 10:  # NaN in one component of one half
            g = gyro[i].copy()
            g[i % 3] = np.nan
            stream.push_imu(int(t[i]) + 1_000, g, accel[i])
            bad["rejected_non_finite"] += 1
        if i % 70 == 20:
            a = accel[i].copy()
            a[2] = -np.inf
            stream.push_imu(int(t[i]) + 2_000, gyro[i], a)
            bad["rejected_non_finite"] += 1
        if i % 40 == 5:  # a duplicate of the sample just accepted
            stream.push_imu(int(t[i]), gyro[i] + 1.0, accel[i])
            bad["rejected_duplicate"] += 1
        if i % 45 == 30:  # 30 ms late
            stream.push_imu(int(t[i]) - 30_000_000, gyro[i], accel[i])
            bad["rejected_out_of_order"] += 1
        if i == 100:
            stream.push_imu(-5, gyro[i], accel[i])
            stream.push_imu(100.5, gyro[i], accel[i])  # type: ignore[arg-type]
            stream.push_imu(float(t[i]) + 1e6, gyro[i], accel[i])  # type: ignore[arg-type]
            stream.push_imu(True, gyro[i], accel[i])
            bad["rejected_non_finite"] += 4
        if i == 200:
            stream.push_imu(int(t[i]) + 5, gyro[i][:2], accel[i])
            stream.push_imu(int(t[i]) + 6, gyro[i], "abc")
            bad["rejected_malformed"] += 2
    c = stream.counters
    offered = n + sum(bad.values())
    assert c["gyro_in"] == c["accel_in"] == offered
    assert c["accepted_gyro"] == c["accepted_accel"] == n
    for key, value in bad.items():
        assert c[key] == value, key
    assert offered == c["accepted_gyro"] + sum(c[k] for k in REJECTIONS)
    assert c["time_resets"] == 0
    assert set(COUNTER_NAMES) <= set(c)
    # Rejected samples leave no trace in the output.
    assert samples_equal(stream.pop_samples(), clean.pop_samples())
    assert windows_equal(stream.pop_windows(), clean.pop_windows())


@pytest.mark.parametrize("batch", [False, True])
def test_saturated_samples_are_rejected_like_missing_ones(batch: bool) -> None:
    """A component at or beyond the clip level (either sign, gyro or accel, after the g conversion)
    rejects the sample, counted once in rejected_saturated; NaN takes precedence; the stamp of a
    saturated sample is not judged; the output is that of the stream without those samples."""
    cfg = ImuStreamConfig(accel_units="g")
    rng = np.random.default_rng(12)
    n = 400
    t = jittered_stamps(100.0, n / 100.0, rng)
    gyro = rng.normal(size=(n, 3))
    accel = rng.normal(size=(n, 3)) * 0.5
    accel[:, 2] += 1.0
    limit_g = cfg.accel_saturation_mps2 / cfg.standard_gravity_mps2
    sat = np.zeros(n, dtype=bool)
    for k, i in enumerate(range(20, n - 20, 37)):
        if k % 3 == 0:
            gyro[i, k % 3] = (-1.0) ** k * cfg.gyro_saturation_rad_s
        elif k % 3 == 1:
            accel[i, k % 3] = (-1.0) ** k * 16.0  # a 16 g clip: at or beyond the limit after conversion
        else:
            gyro[i, 0] = 1e3
        sat[i] = True
    accel[15, 1] = 0.999 * limit_g  # just below: accepted
    nan_and_sat = 50  # both NaN and saturated: counted as non-finite
    gyro[nan_and_sat, 0], gyro[nan_and_sat, 1] = np.nan, 1e3
    stamps = t.copy()
    late = int(np.flatnonzero(sat)[1])
    stamps[late] = int(t[late - 1]) - 5_000_000  # saturated and out of order: counted saturated only
    stream, clean = ImuStream(cfg), ImuStream(cfg)
    keep = ~sat
    keep[nan_and_sat] = False
    if batch:
        stream.push_imu_batch(stamps, gyro, accel)
        clean.push_imu_batch(stamps[keep], gyro[keep], accel[keep])
    else:
        for i in range(n):
            stream.push_imu(int(stamps[i]), gyro[i], accel[i])
        for j in np.flatnonzero(keep).tolist():
            clean.push_imu(int(stamps[j]), gyro[j], accel[j])
    c = stream.counters
    assert c["rejected_saturated"] == int(sat.sum())
    assert c["rejected_non_finite"] == 1
    assert c["rejected_out_of_order"] == c["rejected_duplicate"] == 0
    assert c["accepted_gyro"] == n - int(sat.sum()) - 1
    assert c["gyro_in"] == c["accepted_gyro"] + sum(c[k] for k in REJECTIONS)
    assert c["gaps"] == 0  # single rejected samples are interpolated across
    assert samples_equal(stream.pop_samples(), clean.pop_samples())
    assert windows_equal(stream.pop_windows(), clean.pop_windows())


def test_a_saturated_run_longer_than_max_gap_is_a_gap() -> None:
    stream = ImuStream()
    t = T0_NS + PERIOD_NS * np.arange(300, dtype=np.int64)
    accel = np.tile([0.0, 0.0, 9.81], (300, 1))
    accel[100:120, 0] = 200.0  # 0.2 s clipped (a knock on the phone)
    stream.push_gyro_batch(t, np.zeros((300, 3)))
    stream.push_accel_batch(t, accel)
    c = stream.counters
    assert c["rejected_saturated"] == 20
    assert c["gaps"] == 1
    assert c["grid_lost"] == 21  # the grid instants strictly between t[99] and t[120] (stamps off the grid)
    out = stream.pop_samples()
    assert not bool(np.any((out.t_ns >= t[100]) & (out.t_ns <= t[119])))


def test_split_stream_counters_are_per_stream() -> None:
    stream = ImuStream()
    for k in range(5):
        stream.push_gyro(k * PERIOD_NS, [0.0, 0.0, float(k)])
    stream.push_gyro(4 * PERIOD_NS, [0.0, 0.0, 9.0])  # duplicate
    stream.push_gyro(2 * PERIOD_NS, [0.0, 0.0, 9.0])  # out of order
    stream.push_accel(0, [0.0, 0.0, np.nan])
    stream.push_accel(PERIOD_NS, [0.0, 0.0, 9.81])
    stream.push_accel(3 * PERIOD_NS, [0.0, 0.0, 9.81])
    stream.push_accel(2 * PERIOD_NS, [0.0, 0.0, 9.81])  # out of order for accel
    c = stream.counters
    assert (c["gyro_in"], c["accepted_gyro"], c["accel_in"], c["accepted_accel"]) == (7, 5, 4, 2)
    assert (c["rejected_duplicate"], c["rejected_out_of_order"], c["rejected_non_finite"]) == (1, 2, 1)
    out = stream.pop_samples()
    np.testing.assert_array_equal(out.t_ns, [PERIOD_NS, 2 * PERIOD_NS, 3 * PERIOD_NS])
    np.testing.assert_array_equal(out.gyro_rad_s[:, 2], [1.0, 2.0, 3.0])


def test_bad_batch_shapes_raise_but_bad_values_do_not() -> None:
    stream = ImuStream()
    with pytest.raises(ValueError, match="gyro_rad_s"):
        stream.push_imu_batch(np.arange(3), np.zeros((3, 2)), np.zeros((3, 3)))
    with pytest.raises(ValueError, match="accel"):
        stream.push_accel_batch(np.arange(3), np.zeros((4, 3)))
    with pytest.raises(ValueError, match="1-D"):
        stream.push_gyro_batch(np.zeros((2, 2)), np.zeros((2, 3)))
    stream.push_imu_batch(
        np.array([0.0, 1.5, np.nan, -1.0, 4e18 * 2, 10.0]), np.zeros((6, 3)), np.full((6, 3), np.inf)
    )
    assert stream.counters["rejected_non_finite"] == 6
    stream.push_imu_batch([], [], [])
    assert stream.counters["gyro_in"] == 6


# -------------------------------------------------------------------------------------------------- gaps


def test_a_gap_is_not_interpolated_restarts_the_window_and_is_counted() -> None:
    rng = np.random.default_rng(7)
    t = jittered_stamps(100.0, 10.0, rng)
    gap_lo, gap_hi = int(t[400]), int(t[431])  # about 0.31 s without gyro
    keep = (t <= gap_lo) | (t >= gap_hi)
    stream = ImuStream()
    stream.push_accel_batch(t, rng.normal(size=(t.shape[0], 3)))
    stream.push_gyro_batch(t[keep], rng.normal(size=(int(keep.sum()), 3)))
    out = stream.pop_samples()
    windows = stream.pop_windows()
    c = stream.counters
    assert c["gaps"] == 1
    inside = (out.t_ns > gap_lo) & (out.t_ns < gap_hi)
    assert not inside.any()
    lost = (gap_hi - 1) // PERIOD_NS - gap_lo // PERIOD_NS
    assert c["grid_lost"] == lost
    assert c["samples_out"] == out.t_ns.shape[0]
    assert not any(w.t_start_ns < gap_hi and w.t_end_ns > gap_lo for w in windows)  # none spans the gap
    after = [w for w in windows if w.t_start_ns >= gap_lo]
    first_after = int(out.t_ns[np.argmax(out.t_ns > gap_lo)])
    earliest_end = first_after + (stream.config.window_samples - 1) * PERIOD_NS
    assert after[0].t_end_ns == -(-earliest_end // stream.config.hop_ns) * stream.config.hop_ns


def test_gap_threshold_is_exact_and_overlapping_gaps_count_once() -> None:
    cfg = ImuStreamConfig()
    for spacing_ns, gaps in ((cfg.max_gap_ns, 0), (cfg.max_gap_ns + 1, 1)):
        stream = ImuStream(cfg)
        t = np.array([0, PERIOD_NS, PERIOD_NS + spacing_ns, 2 * PERIOD_NS + spacing_ns], dtype=np.int64)
        stream.push_imu_batch(t, np.zeros((4, 3)), np.zeros((4, 3)))
        assert stream.counters["gaps"] == gaps, spacing_ns
        assert stream.counters["samples_out"] == (13 if gaps == 0 else 3)  # 0, 10 and 120 ms

    rng = np.random.default_rng(8)
    t = jittered_stamps(100.0, 8.0, rng)
    for holes, expected in (((slice(200, 240), slice(220, 260)), 1), ((slice(200, 240), slice(500, 540)), 2)):
        keep_g = np.ones(t.shape[0], dtype=bool)
        keep_a = np.ones(t.shape[0], dtype=bool)
        keep_g[holes[0]] = False
        keep_a[holes[1]] = False
        stream = ImuStream()
        stream.push_gyro_batch(t[keep_g], np.zeros((int(keep_g.sum()), 3)))
        stream.push_accel_batch(t[keep_a], np.zeros((int(keep_a.sum()), 3)))
        assert stream.counters["gaps"] == expected


def test_streams_starting_apart_are_not_a_gap() -> None:
    stream = ImuStream()
    tg = np.arange(0, 3_000_000_000, 5_000_000, dtype=np.int64)
    ta = np.arange(1_234_567_890, 3_000_000_000, 10_000_000, dtype=np.int64)
    stream.push_gyro_batch(tg, np.zeros((tg.shape[0], 3)))
    stream.push_accel_batch(ta, np.ones((ta.shape[0], 3)))
    out = stream.pop_samples()
    assert stream.counters["gaps"] == 0
    assert stream.counters["grid_lost"] == 0
    assert int(out.t_ns[0]) == 1_240_000_000


# ------------------------------------------------------------------------------------------------ resets


def test_backward_jump_resets_and_starts_a_new_epoch() -> None:
    rng = np.random.default_rng(9)
    t = jittered_stamps(100.0, 4.0, rng)
    gyro, accel = rng.normal(size=(t.shape[0], 3)), rng.normal(size=(t.shape[0], 3))
    n = t.shape[0]
    looped = ImuStream()  # the bag loops: the second half of the batch starts the clock over
    looped.push_imu_batch(np.concatenate((t, t)), np.vstack((gyro, gyro[::-1])), np.vstack((accel, accel)))
    c = looped.counters
    assert c["time_resets"] == 1
    assert c["rejected_out_of_order"] == 0
    assert c["accepted_gyro"] == 2 * n
    first, second = ImuStream(), ImuStream()
    first.push_imu_batch(t, gyro, accel)
    second.push_imu_batch(t, gyro[::-1].copy(), accel)
    a, b = first.pop_samples(), second.pop_samples()
    out = looped.pop_samples()  # both epochs are kept, the second starting fresh
    m = a.t_ns.shape[0]
    assert out.t_ns.shape[0] == m + b.t_ns.shape[0]
    assert samples_equal(ImuSamples(out.t_ns[:m], out.gyro_rad_s[:m], out.accel_mps2[:m]), a)
    assert samples_equal(ImuSamples(out.t_ns[m:], out.gyro_rad_s[m:], out.accel_mps2[m:]), b)
    assert windows_equal(looped.pop_windows(), first.pop_windows() + second.pop_windows())

    # A jump back shorter than backward_jump_reset_s is out of order, sample by sample, until caught up.
    small = ImuStream()
    small.push_imu_batch(t[:200], gyro[:200], accel[:200])
    back = t[200:260] - 500_000_000
    small.push_imu_batch(back, gyro[200:260], accel[200:260])
    expected = int(np.count_nonzero(back <= t[199]))
    assert small.counters["rejected_out_of_order"] + small.counters["rejected_duplicate"] == expected
    assert small.counters["time_resets"] == 0


def test_reset_keeps_counters_and_restarts_windows() -> None:
    rng = np.random.default_rng(10)
    t = jittered_stamps(100.0, 6.0, rng)
    gyro, accel = rng.normal(size=(t.shape[0], 3)), rng.normal(size=(t.shape[0], 3))
    stream = ImuStream()
    stream.push_imu_batch(t[:300], gyro[:300], accel[:300])
    before = stream.counters
    stream.pop_windows()
    stream.reset()
    assert stream.counters == before
    assert stream.buffered_inputs == 0
    stream.push_imu_batch(t[300:], gyro[300:], accel[300:])
    fresh = ImuStream()
    fresh.push_imu_batch(t[300:], gyro[300:], accel[300:])
    assert windows_equal(stream.pop_windows(), fresh.pop_windows())
    assert stream.counters["gaps"] == 0


# --------------------------------------------------------------------------------------- batch vs single


def push_events(stream: ImuStream, events: list[tuple[str, Any, Any, Any]], batch: bool) -> None:
    """Replay ``(kind, t, gyro, accel)`` chunks either as batches or one sample at a time."""
    for kind, t, gyro, accel in events:
        if batch:
            if kind == "imu":
                stream.push_imu_batch(t, gyro, accel)
            elif kind == "gyro":
                stream.push_gyro_batch(t, gyro)
            else:
                stream.push_accel_batch(t, accel)
            continue
        for i in range(len(t)):
            stamp = t[i].item() if isinstance(t, np.ndarray) else t[i]
            if kind == "imu":
                stream.push_imu(stamp, gyro[i], accel[i])
            elif kind == "gyro":
                stream.push_gyro(stamp, gyro[i])
            else:
                stream.push_accel(stamp, accel[i])


def faulty(
    t: NDArray[np.int64], values: NDArray[np.float64], rng: np.random.Generator, rate: float
) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """Inject NaN/Inf values, duplicates, late stamps, a gap and a bag loop into one stream."""
    t = t.copy()
    values = values.copy()
    n = t.shape[0]
    values[rng.choice(n, size=max(1, int(rate * n)), replace=False), rng.integers(0, 3)] = np.nan
    values[rng.choice(n, size=max(1, int(rate * n)), replace=False), 0] = np.inf
    dup = rng.choice(np.arange(1, n), size=max(1, int(rate * n)), replace=False)
    t[dup] = t[dup - 1]
    late = rng.choice(np.arange(1, n), size=max(1, int(rate * n)), replace=False)
    t[late] -= 40_000_000
    keep = np.ones(n, dtype=bool)
    keep[n // 3 : n // 3 + max(2, n // 20)] = False  # a gap
    loop = (2 * n) // 3
    t[loop:] -= t[loop] - t[0]  # the clock jumps back to the start
    return t[keep], values[keep]


@pytest.mark.parametrize("mode", ["imu", "split"])
def test_batch_equals_per_sample_with_faults(mode: str) -> None:
    rng = np.random.default_rng(11 if mode == "imu" else 12)
    events: list[tuple[str, Any, Any, Any]] = []
    if mode == "imu":
        t = jittered_stamps(120.0, 9.0, rng)
        tf, gf = faulty(t, rng.normal(size=(t.shape[0], 3)), rng, 0.02)
        accel = rng.normal(size=(tf.shape[0], 3))
        accel[5, 1] = np.nan
        for lo in range(0, tf.shape[0], 333):
            events.append(("imu", tf[lo : lo + 333], gf[lo : lo + 333], accel[lo : lo + 333]))
    else:
        tg = jittered_stamps(210.0, 8.0, rng, start_ns=T0_NS + 777)
        ta = jittered_stamps(50.0, 8.0, rng, start_ns=T0_NS + 3_000_000)
        tgf, gf = faulty(tg, rng.normal(size=(tg.shape[0], 3)), rng, 0.01)
        taf, af = faulty(ta, rng.normal(size=(ta.shape[0], 3)), rng, 0.01)
        for k in range(4):  # alternate quarter chunks of each stream
            g_sl = slice(k * tgf.shape[0] // 4, (k + 1) * tgf.shape[0] // 4)
            a_sl = slice(k * taf.shape[0] // 4, (k + 1) * taf.shape[0] // 4)
            events.append(("gyro", tgf[g_sl], gf[g_sl], None))
            events.append(("accel", taf[a_sl], None, af[a_sl]))
    single, batch = ImuStream(), ImuStream()
    push_events(single, events, batch=False)
    push_events(batch, events, batch=True)
    assert single.counters == batch.counters
    c = batch.counters
    assert c["time_resets"] >= 1
    assert c["gaps"] >= 1
    assert c["rejected_non_finite"] > 0
    assert c["rejected_duplicate"] > 0
    assert c["rejected_out_of_order"] > 0
    assert c["windows_out"] > 0
    assert samples_equal(single.pop_samples(), batch.pop_samples())
    assert windows_equal(single.pop_windows(), batch.pop_windows())


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**32 - 1),
    rates=st.tuples(st.sampled_from([25.0, 100.0, 333.0, 1000.0]), st.sampled_from([20.0, 100.0, 150.0])),
    grid_hz=st.sampled_from([50.0, 100.0, 200.0]),
    chunk_s=st.floats(0.005, 0.7),
    lag_s=st.sampled_from([None, 0.5]),
)
def test_property_batch_chunking_never_changes_the_result(
    seed: int, rates: tuple[float, float], grid_hz: float, chunk_s: float, lag_s: float | None
) -> None:
    rng = np.random.default_rng(seed)
    rate_g, rate_a = rates
    cfg = ImuStreamConfig(rate_hz=grid_hz, window_s=0.5, hop_s=0.1, max_stream_lag_s=lag_s)
    tg, gyro = faulty(jittered_stamps(rate_g, 5.0, rng), rng.normal(size=(int(5 * rate_g), 3)), rng, 0.02)
    ta, accel = faulty(jittered_stamps(rate_a, 5.0, rng), rng.normal(size=(int(5 * rate_a), 3)), rng, 0.02)
    events: list[tuple[str, Any, Any, Any]] = []
    ig = ia = 0
    while ig < tg.shape[0] or ia < ta.shape[0]:  # chunks of random duration, alternating streams
        step_g = max(1, int(rng.uniform(0.2, 1.8) * chunk_s * rate_g))
        step_a = max(1, int(rng.uniform(0.2, 1.8) * chunk_s * rate_a))
        events.append(("gyro", tg[ig : ig + step_g], gyro[ig : ig + step_g], None))
        events.append(("accel", ta[ia : ia + step_a], None, accel[ia : ia + step_a]))
        ig, ia = ig + step_g, ia + step_a
    single, batch = ImuStream(cfg), ImuStream(cfg)
    push_events(single, events, batch=False)
    push_events(batch, events, batch=True)
    assert single.counters == batch.counters
    assert batch.counters["time_resets"] >= 1
    assert samples_equal(single.pop_samples(), batch.pop_samples())
    assert windows_equal(single.pop_windows(), batch.pop_windows())


# ------------------------------------------------------------------------------- outputs, lag, throughput


@pytest.mark.parametrize(("emit_samples", "emit_windows"), [(False, True), (True, False), (False, False)])
def test_disabled_outputs_are_not_accumulated(emit_samples: bool, emit_windows: bool) -> None:
    rng = np.random.default_rng(13)
    t = jittered_stamps(100.0, 5.0, rng)
    gyro, accel = rng.normal(size=(t.shape[0], 3)), rng.normal(size=(t.shape[0], 3))
    full = ImuStream()
    full.push_imu_batch(t, gyro, accel)
    part = ImuStream(emit_samples=emit_samples, emit_windows=emit_windows)
    for i in range(t.shape[0]):
        part.push_imu(int(t[i]), gyro[i], accel[i])
    assert part.counters == full.counters  # the work is still done and counted
    assert part.counters["windows_out"] > 0
    samples, windows = part.pop_samples(), part.pop_windows()
    if emit_samples:
        assert samples_equal(samples, full.pop_samples())
    else:
        assert samples.t_ns.shape == (0,)
        assert samples.gyro_rad_s.shape == (0, 3)
    if emit_windows:
        assert windows_equal(windows, full.pop_windows())
    else:
        assert windows == []


def test_lag_bound_limits_buffering_when_a_stream_is_silent() -> None:
    tg = np.arange(0, 10_000_000_000, 2_500_000, dtype=np.int64)  # 10 s of gyro at 400 Hz, no accel yet
    unbounded = ImuStream()
    bounded = ImuStream(ImuStreamConfig(max_stream_lag_s=1.0))
    for stream in (unbounded, bounded):
        stream.push_gyro_batch(tg, np.zeros((tg.shape[0], 3)))
    assert unbounded.buffered_inputs == tg.shape[0]
    assert bounded.buffered_inputs <= 402
    ta = np.arange(0, 10_000_000_000, 10_000_000, dtype=np.int64)
    for stream in (unbounded, bounded):
        stream.push_accel_batch(ta, np.zeros((ta.shape[0], 3)))
    assert unbounded.counters["samples_out"] == 1000
    produced = bounded.pop_samples().t_ns
    assert produced.shape[0] < 110
    assert int(produced[-1]) == 9_990_000_000
    assert bounded.counters["grid_lost_to_lag"] == 0  # accel had not started: nothing to lose yet

    # A stream that stalls after starting: instants more than the bound behind are lost and counted.
    stall = ImuStream(ImuStreamConfig(max_stream_lag_s=0.5))
    for k in range(10):  # the first second arrives interleaved in 0.1 s chunks, well within the bound
        stall.push_gyro_batch(tg[40 * k : 40 * k + 40], np.zeros((40, 3)))
        stall.push_accel_batch(ta[10 * k : 10 * k + 10], np.zeros((10, 3)))
    stall.push_gyro_batch(tg[400:1600], np.zeros((1200, 3)))  # gyro runs on to 4 s, accel stopped at 0.99 s
    c = stall.counters
    assert c["samples_out"] == 100  # 0 .. 0.99 s
    assert c["grid_lost_to_lag"] == (3_490_000_000 - 990_000_000) // PERIOD_NS  # (0.99 s, 3.4975 s]
    assert c["grid_lost"] == c["grid_lost_to_lag"]
    assert c["gaps"] == 1
    assert stall.buffered_inputs <= 202


def test_one_hour_batch_replay_is_fast() -> None:
    rng = np.random.default_rng(14)
    t = jittered_stamps(100.0, 3600.0, rng)
    gyro, accel = rng.normal(size=(t.shape[0], 3)), rng.normal(size=(t.shape[0], 3))
    stream = ImuStream()
    started = time.perf_counter()
    stream.push_imu_batch(t, gyro, accel)
    windows = stream.pop_windows()
    elapsed_s = time.perf_counter() - started
    assert stream.counters["samples_out"] >= 359_990
    assert len(windows) >= 7190
    assert elapsed_s < 5.0, f"{elapsed_s:.2f} s for one hour at 100 Hz"
