"""Simulator: determinism, exact ground truth, gait realism, scenarios, noise statistics."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from numpy.typing import NDArray

from deep_speed_ins.errors import ConfigError
from deep_speed_ins.geometry import quat_conj, quat_mul, quat_rotate, roll_pitch_from_accel
from deep_speed_ins.sim.schedule import SCENARIOS
from deep_speed_ins.sim.simulator import (
    MODE_ELEVATOR,
    MODE_NAMES,
    MODE_STAIRS,
    MODE_STANDING,
    ImuNoiseConfig,
    SimConfig,
    SimRecording,
    simulate,
    step_frequency_for_speed,
)

NOISELESS = SimConfig(noise=ImuNoiseConfig.noiseless())


def _t_s(rec: SimRecording) -> NDArray[np.float64]:
    return np.asarray((rec.truth_t_ns - rec.truth_t_ns[0]) / 1e9, dtype=np.float64)


def _derivative5(y: NDArray[np.float64], h: float) -> NDArray[np.float64]:
    """Five-point central difference (error h^4 y^(5) / 30) at samples 2 .. n-3."""
    return np.asarray((y[:-4] - 8.0 * y[1:-3] + 8.0 * y[3:-1] - y[4:]) / (12.0 * h), dtype=np.float64)


def _peak_hz(x: NDArray[np.float64], rate_hz: float, lo_hz: float = 0.3) -> float:
    x = x - x.mean()
    spec = np.abs(np.fft.rfft(x * np.hanning(x.size)))
    freqs = np.fft.rfftfreq(x.size, 1.0 / rate_hz)
    spec[freqs < lo_hz] = 0.0
    return float(freqs[int(np.argmax(spec))])


def _segment_slices(rec: SimRecording, kind: str, margin_s: float = 0.0) -> list[slice]:
    out = []
    for s in rec.segments:
        if s.kind == kind:
            i0 = int(np.searchsorted(rec.truth_t_ns, s.start_ns + round(margin_s * 1e9)))
            i1 = int(np.searchsorted(rec.truth_t_ns, s.end_ns - round(margin_s * 1e9)))
            out.append(slice(i0, i1))
    return out


def test_deterministic_by_seed_and_trajectory_shared_by_noise_settings() -> None:
    a = simulate("mixed", 20.0, seed=5)
    b = simulate("mixed", 20.0, seed=5)
    c = simulate("mixed", 20.0, seed=6)
    clean = simulate("mixed", 20.0, seed=5, config=NOISELESS)
    for name in ("imu_t_ns", "gyro_rad_s", "accel_mps2", "position_m", "orientation_wxyz", "gyro_rad_s"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert not np.allclose(a.position_m, c.position_m)
    assert not np.allclose(a.gyro_rad_s[:100], c.gyro_rad_s[:100])
    np.testing.assert_array_equal(a.position_m, clean.position_m)
    np.testing.assert_array_equal(a.orientation_wxyz, clean.orientation_wxyz)


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_every_scenario_has_consistent_shapes_and_labels(scenario: str) -> None:
    rec = simulate(scenario, 12.0, seed=1)
    m = rec.truth_t_ns.shape[0]
    assert m == 1201
    assert np.all(np.diff(rec.truth_t_ns) == 10_000_000)
    assert rec.truth_t_ns[0] % 10_000_000 == 0
    assert np.all(np.diff(rec.imu_t_ns) > 0)
    assert rec.mode.min() >= 0
    assert rec.mode.max() < len(MODE_NAMES)
    np.testing.assert_allclose(np.linalg.norm(rec.orientation_wxyz, axis=1), 1.0, atol=1e-12)
    assert np.all(np.isfinite(rec.gyro_rad_s))
    assert np.all(np.isfinite(rec.accel_mps2))
    assert rec.segments[0].start_ns == rec.truth_t_ns[0]
    assert rec.segments[-1].end_ns == rec.truth_t_ns[-1]
    for prev, nxt in zip(rec.segments[:-1], rec.segments[1:], strict=True):
        assert prev.end_ns == nxt.start_ns
    assert sum(rec.mode_durations_s().values()) == pytest.approx(rec.duration_s)
    with pytest.raises(ValueError, match="read-only"):
        rec.position_m[0, 0] = 1.0


@pytest.mark.parametrize("scenario", ["walk_turns", "swing", "stairs", "elevator"])
def test_truth_is_an_exact_derivative_chain(scenario: str) -> None:
    rec = simulate(scenario, 20.0, seed=2, config=NOISELESS)
    h = 1.0 / rec.imu_rate_hz
    v_num = _derivative5(rec.position_m, h)
    a_num = _derivative5(rec.velocity_mps, h)
    assert np.abs(v_num - rec.velocity_mps[2:-2]).max() < 2e-5
    assert np.abs(a_num - rec.acceleration_nav_mps2[2:-2]).max() < 1e-3
    # Body angular rate from the quaternion: omega = 2 vec(q^* dq/dt), signs aligned to the centre.
    q = rec.orientation_wxyz
    sign = np.ones(q.shape[0])
    for k in range(1, q.shape[0]):
        sign[k] = sign[k - 1] * (1.0 if np.dot(q[k], q[k - 1]) >= 0.0 else -1.0)
    qc = q * sign[:, None]
    dq = _derivative5(qc, h)
    omega_num = 2.0 * quat_mul(quat_conj(qc[2:-2]), dq)[:, 1:]
    assert np.abs(omega_num - rec.angular_rate_body_rad_s[2:-2]).max() < 3e-5
    # Specific force is R^T (a - g_n), and the noiseless IMU is the truth itself.
    f = quat_rotate(quat_conj(q), rec.acceleration_nav_mps2 + np.array([0.0, 0.0, rec.gravity_mps2]))
    np.testing.assert_allclose(f, rec.specific_force_body_mps2, atol=1e-12)
    np.testing.assert_array_equal(rec.imu_t_ns, rec.truth_t_ns)
    np.testing.assert_array_equal(rec.accel_mps2, rec.specific_force_body_mps2)


def test_still_flat_device_reads_plus_g_on_z() -> None:
    rec = simulate("still", 5.0, seed=3, config=NOISELESS)
    np.testing.assert_allclose(
        rec.accel_mps2, np.tile([0.0, 0.0, 9.81], (rec.accel_mps2.shape[0], 1)), atol=1e-12
    )
    np.testing.assert_allclose(rec.gyro_rad_s, 0.0, atol=1e-15)
    assert np.ptp(rec.position_m, axis=0).max() == 0.0
    assert set(rec.mode.tolist()) == {MODE_STANDING}


def test_noise_statistics_match_the_config() -> None:
    noise = ImuNoiseConfig(stamp_jitter_s=1e-3, dropout_probability=0.05)
    rec = simulate("still", 60.0, seed=4, config=SimConfig(noise=noise))
    idx = rec.imu_truth_index
    gyro_white = rec.gyro_rad_s - rec.angular_rate_body_rad_s[idx] - rec.gyro_bias_rad_s[idx]
    accel_white = rec.accel_mps2 - rec.specific_force_body_mps2[idx] - rec.accel_bias_mps2[idx]
    np.testing.assert_allclose(gyro_white.std(axis=0), noise.gyro_noise_std_rad_s(100.0), rtol=0.1)
    np.testing.assert_allclose(accel_white.std(axis=0), noise.accel_noise_std_mps2(100.0), rtol=0.1)
    dt = 0.01
    gyro_steps = np.diff(rec.gyro_bias_rad_s, axis=0) / math.sqrt(dt)
    accel_steps = np.diff(rec.accel_bias_mps2, axis=0) / math.sqrt(dt)
    np.testing.assert_allclose(gyro_steps.std(axis=0), noise.gyro_bias_rw_rad_s2_rthz, rtol=0.1)
    np.testing.assert_allclose(accel_steps.std(axis=0), noise.accel_bias_rw_mps2_s_rthz, rtol=0.1)
    jitter_ns = rec.imu_t_ns - rec.truth_t_ns[idx]
    assert jitter_ns.std() == pytest.approx(1e6, rel=0.1)
    assert np.abs(jitter_ns).max() <= 0.45e7
    assert 1.0 - idx.size / rec.truth_t_ns.size == pytest.approx(0.05, abs=0.01)


def test_initial_biases_spread_as_configured() -> None:
    noise = ImuNoiseConfig()
    cfg = SimConfig(noise=noise)
    gyro0 = np.array([simulate("still", 0.1, seed=s, config=cfg).gyro_bias_rad_s[0] for s in range(300)])
    accel0 = np.array([simulate("still", 0.1, seed=s, config=cfg).accel_bias_mps2[0] for s in range(300)])
    assert gyro0.std() == pytest.approx(noise.gyro_bias_sigma_rad_s, rel=0.15)
    assert accel0.std() == pytest.approx(noise.accel_bias_sigma_mps2, rel=0.15)


def test_jittered_samples_are_the_imu_at_the_actual_instant() -> None:
    noise = ImuNoiseConfig(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, stamp_jitter_s=2e-3, dropout_probability=0.0)
    rec = simulate("swing", 10.0, seed=5, config=SimConfig(noise=noise))
    t_truth = _t_s(rec)
    t_meas = (rec.imu_t_ns - rec.truth_t_ns[0]) / 1e9
    inner = slice(5, -5)
    errs_actual = []
    errs_nominal = []
    for axis in range(3):
        truth = rec.angular_rate_body_rad_s[:, axis]
        # Cubic spline-free check: a fine linear interpolation of the exact truth is accurate to
        # ~h^2 w''/8, far below the error of taking the nominal instant (~jitter * w').
        interp = np.interp(t_meas, t_truth, truth)
        errs_actual.append(np.abs(rec.gyro_rad_s[inner, axis] - interp[inner]).max())
        errs_nominal.append(np.abs(rec.gyro_rad_s[inner, axis] - truth[rec.imu_truth_index][inner]).max())
    assert max(errs_actual) < 0.2 * max(errs_nominal)


def test_step_frequency_from_the_accel_spectrum() -> None:
    for speed in (1.0, 1.3, 1.6):
        cfg = SimConfig(walking_speed_mps=speed)
        rec = simulate("walk", 60.0, seed=6, config=cfg)
        steady = rec.imu_t_ns > rec.truth_t_ns[0] + 5_000_000_000
        peak = _peak_hz(np.linalg.norm(rec.accel_mps2[steady], axis=1), rec.imu_rate_hz)
        assert 1.6 <= peak <= 2.2
        assert peak == pytest.approx(step_frequency_for_speed(speed), abs=0.03)
    assert step_frequency_for_speed(1.0) < step_frequency_for_speed(1.3) < step_frequency_for_speed(1.6)


def test_gait_bounce_sway_and_surge() -> None:
    rec = simulate("walk", 40.0, seed=7, config=NOISELESS)
    step_hz = rec.config.step_hz
    steady = slice(int(5 * rec.imu_rate_hz), None)
    rel = rec.position_m[steady] - rec.walker_position_m[steady]
    bounce = rel[:, 2]
    half_ptp = 0.5 * float(np.ptp(bounce))
    cfg = rec.config
    # About a cm (the fitted bounce, its harmonic, the step-to-step wander and hand jitter).
    assert 0.8 * cfg.bounce_amplitude_m < half_ptp < 2.0 * cfg.bounce_amplitude_m + 2.0 * cfg.hand_jitter_m
    assert _peak_hz(bounce, rec.imu_rate_hz, lo_hz=0.6) == pytest.approx(step_hz, abs=0.05)
    # Lateral sway at half the step frequency, perpendicular to the (straight) walking direction.
    direction = rec.walker_position_m[-1, :2] - rec.walker_position_m[steady.start, :2]
    direction /= np.linalg.norm(direction)
    lateral = rel[:, 0] * -direction[1] + rel[:, 1] * direction[0]
    assert _peak_hz(lateral, rec.imu_rate_hz, lo_hz=0.6) == pytest.approx(0.5 * step_hz, abs=0.05)
    # Forward speed oscillates at the step frequency around the walking speed.
    forward = rec.velocity_mps[steady, :2] @ direction
    assert forward.mean() == pytest.approx(rec.config.walking_speed_mps, abs=0.02)
    assert forward.std() == pytest.approx(cfg.surge_speed_amplitude_mps / math.sqrt(2.0), rel=0.25)
    assert _peak_hz(forward, rec.imu_rate_hz, lo_hz=0.6) == pytest.approx(step_hz, abs=0.05)


def test_front_holding_faces_the_user() -> None:
    rec = simulate("walk", 6.0, seed=8, config=NOISELESS)
    standing = rec.mode[rec.imu_truth_index] == MODE_STANDING
    _, pitch = roll_pitch_from_accel(rec.accel_mps2[standing].mean(axis=0))
    assert math.degrees(pitch) == pytest.approx(-45.0, abs=3.0)  # top of the phone raised
    # The screen normal (body z) points up and back toward the walker.
    z_nav = quat_rotate(rec.orientation_wxyz, np.array([0.0, 0.0, 1.0]))
    x_nav = quat_rotate(rec.orientation_wxyz, np.array([1.0, 0.0, 0.0]))
    assert np.all(z_nav[:, 2] > 0.5)
    assert np.all(np.sum(z_nav[:, :2] * x_nav[:, :2], axis=1) < 0.0)
    assert np.abs(rec.gyro_rad_s[standing]).max() < 0.3  # small hand jitter only


def test_turns_change_heading_smoothly() -> None:
    rec = simulate("walk_turns", 60.0, seed=9, config=NOISELESS)
    turns = [s for s in rec.segments if s.kind == "turn" and s.end_ns < rec.truth_t_ns[-1] - 10**9]
    assert len(turns) >= 3
    v = np.gradient(rec.walker_position_m[:, :2], axis=0)
    heading = np.unwrap(np.arctan2(v[:, 1], v[:, 0]))
    for s in turns:
        i0 = int(np.searchsorted(rec.truth_t_ns, s.start_ns)) - 5
        i1 = int(np.searchsorted(rec.truth_t_ns, s.end_ns)) + 5
        change = math.degrees(heading[i1] - heading[i0])
        assert min(abs(abs(change) - 90.0), abs(abs(change) - 180.0)) < 0.01
    assert np.abs(rec.angular_rate_body_rad_s).max() < 2.5


def test_stops_are_standing_still() -> None:
    rec = simulate("walk_stops", 60.0, seed=10, config=NOISELESS)
    stops = _segment_slices(rec, "stand", margin_s=0.0)
    assert len(stops) >= 3
    walker_speed = np.linalg.norm(np.gradient(rec.walker_position_m, 0.01, axis=0), axis=1)
    device_speed = np.linalg.norm(rec.velocity_mps, axis=1)
    for sl in stops:
        assert np.all(rec.mode[sl] == MODE_STANDING)
        assert walker_speed[sl.start + 2 : sl.stop - 2].max() < 1e-9
        assert device_speed[sl].max() < 0.08  # hand sway only
        assert np.sqrt(np.mean(device_speed[sl] ** 2)) < 0.04


def test_stairs_climb_the_expected_height() -> None:
    cfg = SimConfig(noise=ImuNoiseConfig.noiseless())
    rec = simulate("stairs", 60.0, seed=11, config=cfg)
    rate = cfg.stair_rise_m * cfg.stair_step_frequency_hz
    assert 0.2 <= rate <= 0.35
    flights = [s for s in rec.segments if s.kind.startswith("stairs") and s.end_ns < rec.truth_t_ns[-1]]
    assert len(flights) >= 3
    for s in flights:
        i0 = int(np.searchsorted(rec.truth_t_ns, s.start_ns))
        i1 = int(np.searchsorted(rec.truth_t_ns, s.end_ns))
        assert np.all(rec.mode[i0:i1] == MODE_STAIRS)
        sign = 1.0 if s.kind == "stairs_up" else -1.0
        expected = sign * rate * (s.duration_s - cfg.stair_ramp_s)
        climbed = rec.walker_position_m[i1, 2] - rec.walker_position_m[i0, 2]
        assert climbed == pytest.approx(expected, abs=1e-6)
        mid = slice(i0 + 150, i1 - 150)
        assert np.all(
            np.abs(np.gradient(rec.walker_position_m[mid, 2], 0.01)) == pytest.approx(rate, abs=1e-6)
        )
        device_climb = rec.position_m[i1, 2] - rec.position_m[i0, 2]
        assert device_climb == pytest.approx(expected, abs=0.06)


def test_elevator_moves_vertically_with_the_phone_still() -> None:
    cfg = SimConfig(noise=ImuNoiseConfig.noiseless())
    rec = simulate("elevator", 60.0, seed=12, config=cfg)
    rides = [s for s in rec.segments if s.kind.startswith("elevator") and s.end_ns < rec.truth_t_ns[-1]]
    assert len(rides) >= 2
    for s in rides:
        i0 = int(np.searchsorted(rec.truth_t_ns, s.start_ns))
        i1 = int(np.searchsorted(rec.truth_t_ns, s.end_ns))
        assert np.all(rec.mode[i0:i1] == MODE_ELEVATOR)
        sign = 1.0 if s.kind == "elevator_up" else -1.0
        dz = rec.walker_position_m[i1, 2] - rec.walker_position_m[i0, 2]
        assert dz == pytest.approx(
            sign * cfg.elevator_speed_mps * (s.duration_s - cfg.elevator_ramp_s), abs=1e-6
        )
        assert np.ptp(rec.walker_position_m[i0:i1, :2], axis=0).max() == 0.0
        device_xy = rec.position_m[i0:i1, :2]
        assert np.ptp(device_xy, axis=0).max() < 0.05
        vz = rec.velocity_mps[i0:i1, 2]
        assert np.abs(vz).max() == pytest.approx(cfg.elevator_speed_mps, abs=0.1)
        az = rec.acceleration_nav_mps2[i0:i1, 2]
        assert 0.8 < np.abs(az).max() < 1.4
        assert np.abs(rec.angular_rate_body_rad_s[i0:i1]).max() < 0.3


def test_swinging_phone_is_a_pendulum_at_half_the_step_frequency() -> None:
    rec = simulate("swing", 30.0, seed=13, config=NOISELESS)
    step_hz = rec.config.step_hz
    steady = slice(int(4 * rec.imu_rate_hz), int(12 * rec.imu_rate_hz))  # before the first turn
    gyro = rec.gyro_rad_s[steady]
    assert 2.0 < np.abs(gyro).max() < 6.0
    assert _peak_hz(gyro[:, 2], rec.imu_rate_hz) == pytest.approx(0.5 * step_hz, abs=0.1)
    rel = rec.position_m[steady] - rec.walker_position_m[steady]
    heading = rec.walker_position_m[steady.stop, :2] - rec.walker_position_m[steady.start, :2]
    heading /= np.linalg.norm(heading)
    forward = rel[:, :2] @ heading
    amplitude = 0.5 * float(np.ptp(forward))
    expected = rec.config.arm_radius_m * math.sin(rec.config.swing_amplitude_rad)
    assert amplitude == pytest.approx(expected, abs=0.05)


def test_window_speed_label() -> None:
    rec = simulate("walk_stops", 40.0, seed=14, config=NOISELESS)
    ends = rec.truth_t_ns[200::50]
    speed = rec.window_speed_mps(ends, 2.0)
    i_end = np.searchsorted(rec.truth_t_ns, ends)
    manual = np.linalg.norm(rec.position_m[i_end] - rec.position_m[i_end - 200], axis=1) / 2.0
    np.testing.assert_allclose(speed, manual, rtol=0, atol=1e-12)
    total, horizontal, vertical = rec.window_speed_parts_mps(ends, 2.0)
    np.testing.assert_allclose(total, np.hypot(horizontal, vertical), atol=1e-12)
    walker_speed = np.linalg.norm(np.gradient(rec.walker_position_m, 0.01, axis=0), axis=1)
    cruising = np.array(
        [np.ptp(walker_speed[i - 200 : i + 1]) < 1e-6 and walker_speed[i] > 1.0 for i in i_end]
    )
    still = np.array([walker_speed[i - 200 : i + 1].max() < 1e-9 for i in i_end])
    assert cruising.sum() >= 5
    assert still.sum() >= 2
    assert np.all(np.abs(speed[cruising] - rec.config.walking_speed_mps) < 0.05)
    assert np.all(speed[still] < 0.03)
    with pytest.raises(ConfigError):
        rec.window_speed_mps(rec.truth_t_ns[:1], 2.0)


def test_config_validation() -> None:
    with pytest.raises(ConfigError, match="imu_rate_hz"):
        SimConfig(imu_rate_hz=5.0)
    with pytest.raises(ConfigError, match="dropout_probability"):
        ImuNoiseConfig(dropout_probability=0.9)
    with pytest.raises(ConfigError, match="holding"):
        SimConfig(holding="pocket")
    with pytest.raises(ConfigError, match="unknown scenario"):
        simulate("run", 5.0)
    with pytest.raises(ConfigError, match="table"):
        simulate("walk", 5.0, config=SimConfig(holding="table"))
    with pytest.raises(ConfigError, match="duration_s"):
        simulate("walk", -1.0)


def test_other_rates_and_ten_minutes_are_fast() -> None:
    rec = simulate(
        "walk", 3.0, seed=15, config=SimConfig(imu_rate_hz=400.0, noise=ImuNoiseConfig.noiseless())
    )
    assert np.all(np.diff(rec.truth_t_ns) == 2_500_000)
    start = time.perf_counter()
    long = simulate("mixed", 600.0, seed=15)
    elapsed = time.perf_counter() - start
    assert long.truth_t_ns.shape[0] == 60_001
    assert elapsed < 3.0


def test_stairs_have_their_own_gait_and_the_truth_stays_exact() -> None:
    from deep_speed_ins.sim.gait_stats import frame_windows, window_statistics

    cfg = SimConfig(
        imu_rate_hz=400.0,  # finite differences of the truth: truncation error ~h^4
        noise=ImuNoiseConfig.noiseless(),
        stair_step_frequency_hz=1.5,
        stair_bounce_amplitude_m=0.03,
        stair_bounce_harmonic_ratio=0.2,
        stair_gait_amplitude_variability=0.3,
        gait_phase_variability_rad=0.3,
    )
    rec = simulate("stairs", 45.0, seed=16, config=cfg)
    h = 1.0 / rec.imu_rate_hz
    # Exact derivative chain through the frequency changes, the wander and the harmonic.
    assert np.abs(_derivative5(rec.position_m, h) - rec.velocity_mps[2:-2]).max() < 2e-5
    assert np.abs(_derivative5(rec.velocity_mps, h) - rec.acceleration_nav_mps2[2:-2]).max() < 1e-3
    q = rec.orientation_wxyz
    flips = np.concatenate([[1.0], np.where(np.sum(q[1:] * q[:-1], axis=1) >= 0.0, 1.0, -1.0)])
    qc = q * np.cumprod(flips)[:, None]
    omega_num = 2.0 * quat_mul(quat_conj(qc[2:-2]), _derivative5(qc, h))[:, 1:]
    assert np.abs(omega_num - rec.angular_rate_body_rad_s[2:-2]).max() < 3e-5
    # Each mode steps at its own frequency (fitted gait otherwise).
    rec = simulate("stairs", 45.0, seed=16, config=SimConfig(stair_step_frequency_hz=1.5))
    w, _, modes = frame_windows(rec.gyro_rad_s, rec.accel_mps2, rec.mode[rec.imu_truth_index], 200, 50)
    stats = window_statistics(w, rec.imu_rate_hz)
    stairs_hz = np.median(stats.step_frequency_hz[modes == MODE_STAIRS])
    walking_hz = np.median(stats.step_frequency_hz[modes == 1])
    assert stairs_hz == pytest.approx(1.5, abs=0.05)
    assert walking_hz == pytest.approx(rec.config.step_hz, abs=0.05)
    with pytest.raises(ConfigError, match="stair_step_frequency_hz"):
        SimConfig(stair_step_frequency_hz=5.0)
    with pytest.raises(ConfigError, match="gait_amplitude_variability"):
        SimConfig(gait_amplitude_variability=-0.1)
