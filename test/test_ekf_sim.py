"""The EKF on simulated recordings: a still device, a walk with stops (speed vs no speed), consistency.

Every recording uses the simulator's phone-grade noise (:class:`ImuNoiseConfig` defaults) with exact
grid stamps (``stamp_jitter_s = 0``: the EKF is fed grid samples, which the resampling stream
guarantees in the real pipeline); dropouts stay on unless said otherwise.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from deep_speed_ins.ekf.config import EkfConfig, SpeedMode
from deep_speed_ins.ekf.filter import InsEkf
from deep_speed_ins.ekf.gating import chi2_quantile
from deep_speed_ins.ekf.layout import boxminus, boxplus
from deep_speed_ins.ekf.records import SpeedMeasurement
from deep_speed_ins.geometry import quat_conj, quat_log, quat_mul, quat_to_euler_rpy
from deep_speed_ins.imu.config import ImuStreamConfig
from deep_speed_ins.imu.stream import ImuStream
from deep_speed_ins.sim.simulator import ImuNoiseConfig, SimConfig, SimRecording, simulate


def _noise(**changes: float) -> ImuNoiseConfig:
    return dataclasses.replace(ImuNoiseConfig(), stamp_jitter_s=0.0, **changes)


def _truth_state(rec: SimRecording, k: int) -> np.ndarray:
    return np.concatenate(
        [
            rec.position_m[k],
            rec.velocity_mps[k],
            rec.orientation_wxyz[k],
            rec.accel_bias_mps2[k],
            rec.gyro_bias_rad_s[k],
        ]
    )


def test_still_device_for_ten_minutes_stays_within_10_cm() -> None:
    """Table-still phone, realistic noise and biases, automatic still initialisation, ZUPTs."""
    rec = simulate("still", 600.0, seed=21, config=SimConfig(noise=_noise()))
    f = InsEkf(EkfConfig())
    worst = 0.0
    for part in np.array_split(np.arange(rec.imu_t_ns.shape[0]), 120):
        f.on_imu_batch(rec.imu_t_ns[part], rec.gyro_rad_s[part], rec.accel_mps2[part])
        if f.initialized:
            worst = max(worst, float(np.linalg.norm(f.estimate().position_m)))
    c = f.counters
    assert f.initialized
    assert c["initializations"] == 1
    assert c["zupts"] > 0.95 * rec.imu_t_ns.shape[0]
    assert worst < 0.1
    assert float(np.linalg.norm(f.estimate().velocity_nav_mps)) < 0.05


def _run_walk(rec: SimRecording, cfg: EkfConfig, seed: int, k0: int) -> tuple[float, InsEkf]:
    """Start at truth (sample k0, standing) with a calibrated gyro and an unknown accelerometer bias;
    feed window speeds (truth + N(0, 0.1^2)) 0.1 s after each window end. Returns the largest
    horizontal error over the run."""
    P0 = cfg.initial_covariance()
    P0[12:15, 12:15] = np.eye(3) * 2e-4**2
    f = InsEkf(cfg)
    t, g, a = rec.imu_t_ns, rec.gyro_rad_s, rec.accel_mps2
    kt = int(rec.imu_truth_index[k0])
    f.initialize(
        int(t[k0]),
        rec.position_m[kt],
        rec.velocity_mps[kt],
        rec.orientation_wxyz[kt],
        None,
        rec.gyro_bias_rad_s[kt],
        P0,
    )
    rng = np.random.default_rng(seed)
    hop, win = cfg.clone_interval_ns, cfg.window_ns
    ends = np.arange((int(t[k0]) // hop + 1) * hop + win, int(t[-1]) - 10**8, hop)
    speed = np.maximum(rec.window_speed_mps(ends, cfg.window_s) + rng.normal(size=ends.shape[0]) * 0.1, 0.0)
    worst = 0.0
    i = k0 + 1
    for te, s in zip(ends, speed, strict=True):
        j = int(np.searchsorted(t, te + 100_000_000, side="right"))
        f.on_imu_batch(t[i:j], g[i:j], a[i:j])
        i = j
        est = f.estimate()
        kt = int(np.searchsorted(rec.truth_t_ns, est.t_ns))
        worst = max(worst, float(np.linalg.norm(est.position_m[:2] - rec.position_m[kt, :2])))
        f.on_speed(SpeedMeasurement(int(te) - win, int(te), float(s), 0.01))
    return worst, f


def test_walk_with_stops_true_speed_within_3_percent_and_none_diverges() -> None:
    """Three minutes of walking with stops.

    The heading is unobservable from speeds and ZUPTs, so the error a gyro-bias random walk alone
    causes is outside what the speed constraint can fix; with the simulator's default (3e-5
    rad/s^2/sqrt(Hz)) it is about 3 % of the distance at 1 sigma after 3 minutes. This test uses a
    better gyro (5e-6) so that it measures the filter: the accelerometer bias is unknown, the gyro
    bias calibrated at the start (sigma 2e-4 rad/s), the biases then random-walk.
    """
    rec = simulate(
        "walk_stops", 180.0, seed=31, config=SimConfig(noise=_noise(gyro_bias_rw_rad_s2_rthz=5e-6))
    )
    distance = rec.walked_distance_m()
    assert distance > 100.0
    cfg = EkfConfig(gyro_bias_rw_rad_s2_rthz=5e-6)
    err_cnn, f_cnn = _run_walk(rec, cfg, 1, 100)
    err_none_zupt, _ = _run_walk(rec, dataclasses.replace(cfg, speed_mode=SpeedMode.NONE), 1, 100)
    err_ins, f_ins = _run_walk(
        rec, dataclasses.replace(cfg, speed_mode=SpeedMode.NONE, zupt_enabled=False), 1, 100
    )
    c = f_cnn.counters
    assert c["speed_applied"] > 250
    assert c["rollbacks"] > 250
    assert c["zupts"] > 3000
    assert err_cnn < 0.03 * distance
    # without speed but with ZUPTs at the stops the INS is bounded but worse; pure INS diverges
    assert err_none_zupt > err_cnn
    assert err_ins > 100.0 * err_cnn
    assert f_ins.counters["zupts"] == 0
    print(
        f"walk {distance:.0f} m: cnn {err_cnn:.2f} m, none+zupt {err_none_zupt:.2f} m, "
        f"pure INS {err_ins:.0f} m"
    )


def test_filter_consistency_nees_within_chi2_band() -> None:
    """Monte-Carlo NEES over 24 walks of 15 s: initial errors drawn from P0, true speeds with noise.

    It checks the near-linear regime (initial tilt sigma 2 mrad, calibrated biases): with a large
    roll uncertainty the unobservable cross-track drift grows until the speed's nonlinearity matters
    and an EKF becomes overconfident.
    """
    runs = 24
    base = EkfConfig(
        initial_roll_pitch_sigma_rad=0.002,
        initial_accel_bias_sigma_mps2=5e-3,
        initial_gyro_bias_sigma_rad_s=2e-4,
    )
    nees9 = np.zeros(runs)
    nees15 = np.zeros(runs)
    for r in range(runs):
        rec = simulate("walk", 19.0, seed=100 + r, config=SimConfig(noise=_noise(dropout_probability=0.0)))
        P0 = base.initial_covariance()
        rng = np.random.default_rng(r)
        k0 = 400
        x0 = boxplus(_truth_state(rec, k0), np.linalg.cholesky(P0) @ rng.standard_normal(15))
        f = InsEkf(base)
        t = rec.imu_t_ns
        f.initialize(int(t[k0]), x0[0:3], x0[3:6], x0[6:10], x0[10:13], x0[13:16], P0)
        hop, win = base.clone_interval_ns, base.window_ns
        for i in range(k0 + 1, t.shape[0], 50):
            j = min(i + 50, t.shape[0])
            f.on_imu_batch(t[i:j], rec.gyro_rad_s[i:j], rec.accel_mps2[i:j])
            te = f.t_ns
            if te % hop == 0 and te - win >= t[k0]:
                s = float(rec.window_speed_mps(te, 2.0)[0]) + rng.normal() * 0.1
                f.on_speed(SpeedMeasurement(te - win, te, s, 0.01))
        e = boxminus(_truth_state(rec, t.shape[0] - 1), f.nominal_state())
        P = f.covariance()
        nees9[r] = e[:9] @ np.linalg.solve(P[:9, :9], e[:9])
        nees15[r] = e @ np.linalg.solve(P, e)
        assert f.counters["speed_applied"] >= 25
    for nees, dof in ((nees9, 9), (nees15, 15)):
        lo = chi2_quantile(0.025, dof * runs) / runs
        hi = chi2_quantile(0.975, dof * runs) / runs
        print(f"NEES {dof}-dof: mean {nees.mean():.2f}, 95 % band [{lo:.2f}, {hi:.2f}]")
        assert lo <= float(nees.mean()) <= hi, (dof, float(nees.mean()), lo, hi)


def _walk_tilt(seed: int) -> tuple[int, float, float]:
    """Still initialisation, then noisy total speeds (sigma 0.1) every hop on a 60 s walk with turns:
    applied speeds, final tilt error (rad) and its largest ratio to the filter's tilt sigma."""
    rec = simulate("walk_turns", 60.0, seed=seed, config=SimConfig(noise=_noise()))
    cfg = EkfConfig()
    f = InsEkf(cfg)
    stream = ImuStream(ImuStreamConfig(), emit_windows=False)
    stream.push_imu_batch(rec.imu_t_ns, rec.gyro_rad_s, rec.accel_mps2)
    grid = stream.pop_samples()
    hop, win = cfg.clone_interval_ns, cfg.window_ns
    rng = np.random.default_rng(4)
    applied = 0
    for k in range(grid.t_ns.shape[0]):
        te = int(grid.t_ns[k])
        f.on_imu(te, grid.gyro_rad_s[k], grid.accel_mps2[k])
        if f.initialized and te % hop == 0 and te - win >= rec.truth_t_ns[0]:
            s = float(rec.window_speed_mps(te, 2.0)[0]) + rng.normal() * 0.1
            applied += f.on_speed(SpeedMeasurement(te - win, te, max(s, 0.0), 0.01)).accepted
    k = int(np.searchsorted(rec.truth_t_ns, f.t_ns))
    dtheta = quat_log(quat_mul(f.nominal_state()[6:10], quat_conj(rec.orientation_wxyz[k])))
    sd = np.sqrt(np.diag(f.covariance())[6:8])
    return applied, float(np.linalg.norm(dtheta[:2])), float(np.max(np.abs(dtheta[:2]) / sd))


TILT_SEEDS = tuple(range(41, 47))


def test_attitude_error_small_on_walk_with_speed() -> None:
    """The speed-aided filter keeps the tilt within a few tens of mrad over 60 s walks (six seeds)."""
    runs = [_walk_tilt(seed) for seed in TILT_SEEDS]
    applied = [r[0] for r in runs]
    tilt = [r[1] for r in runs]
    print("applied", applied, "tilt mrad", [round(1000 * x, 1) for x in tilt])
    assert min(applied) >= 60  # most of the 0.5 s hops of every walk give an applied speed
    assert float(np.median(tilt)) < 0.025
    assert max(tilt) < 0.05


@pytest.mark.xfail(
    strict=True,
    raises=AssertionError,
    reason="known tilt overconfidence (docs/FILTER.md): on these walks the tilt error reaches 8-17 "
    "of the filter's own sigmas at the end",
)
def test_tilt_covariance_is_consistent_on_walks() -> None:
    ratios = [_walk_tilt(seed)[2] for seed in TILT_SEEDS]
    assert max(ratios) < 4.0, ratios


def test_nominal_mechanization_tracks_a_noiseless_walk() -> None:
    """The filter's nominal propagation alone (no updates) against the simulator's exact truth."""
    rec = simulate("walk", 20.0, seed=61, config=SimConfig(noise=ImuNoiseConfig.noiseless()))
    f = InsEkf(EkfConfig(speed_mode=SpeedMode.NONE, zupt_enabled=False))
    f.initialize(int(rec.imu_t_ns[0]), rec.position_m[0], rec.velocity_mps[0], rec.orientation_wxyz[0])
    f.on_imu_batch(rec.imu_t_ns[1:], rec.gyro_rad_s[1:], rec.accel_mps2[1:])
    x = f.nominal_state()
    assert float(np.linalg.norm(x[0:3] - rec.position_m[-1])) < 0.1
    assert float(np.linalg.norm(x[3:6] - rec.velocity_mps[-1])) < 0.01
    assert float(np.linalg.norm(quat_log(quat_mul(x[6:10], quat_conj(rec.orientation_wxyz[-1]))))) < 1e-3


def _still_while_moving(scenario: str, cfg: EkfConfig) -> tuple[int, int, int]:
    """Samples the still detector calls still while the device moves faster than 0.2 m/s, while it
    stands (< 0.05 m/s), and the standing samples after initialisation (phone noise, seed 41)."""
    rec = simulate(scenario, 60.0, seed=41, config=SimConfig(noise=_noise()))
    f = InsEkf(cfg)
    speed = np.linalg.norm(rec.velocity_mps[rec.imu_truth_index], axis=1)
    false_still = true_still = standing = 0
    for k in range(rec.imu_t_ns.shape[0]):
        f.on_imu(int(rec.imu_t_ns[k]), rec.gyro_rad_s[k], rec.accel_mps2[k])
        if not f.initialized:
            continue
        standing += int(speed[k] < 0.05)
        false_still += int(f.is_still and speed[k] > 0.2)
        true_still += int(f.is_still and speed[k] < 0.05)
    return false_still, true_still, standing


@pytest.mark.parametrize("scenario", ["walk_turns", "stairs", "walk_stops"])
def test_still_detector_does_not_fire_when_walking_starts(scenario: str) -> None:
    """The detector decides for the end of its window, so it lags a smooth start: the accelerometer
    spread alone called 19-37 samples per minute still at > 0.2 m/s here (every one at a start or a
    stop), and their ZUPTs pulled the gyro bias 3-4 sigma off. With the half-window mean change in
    the statistic, (almost) none, and most of the standing is still found."""
    false_still, true_still, standing = _still_while_moving(scenario, EkfConfig())
    assert false_still <= 5
    assert true_still > 0.5 * standing


def test_turns_after_straight_walking_keep_speeds_accepted() -> None:
    """Noiseless IMU, heading from the truth, true window speeds + N(0, 0.1^2): only the filter can
    lose here. After a straight stretch the cross-track velocity is unobserved (sigma ~0.9 m/s after
    8 s); at the turn a first-order speed step made a 0.77 m/s velocity change for a 0.2 m/s
    innovation and the filter gated 65 of 117 speeds (50 with the still detector fixed alone).
    Iterated speed updates keep every speed and the tilt."""
    rec = simulate("walk_turns", 60.0, seed=41, config=SimConfig(noise=ImuNoiseConfig.noiseless()))
    yaw0 = float(quat_to_euler_rpy(rec.orientation_wxyz[100])[2])
    cfg = EkfConfig(initial_yaw_rad=yaw0)
    f = InsEkf(cfg)
    t = rec.imu_t_ns
    hop, win = cfg.clone_interval_ns, cfg.window_ns
    rng = np.random.default_rng(4)
    results = []
    i = 0
    for te in range((int(t[0]) // hop + 1) * hop, int(t[-1]) + 1, hop):
        j = int(np.searchsorted(t, te, side="right"))
        f.on_imu_batch(t[i:j], rec.gyro_rad_s[i:j], rec.accel_mps2[i:j])
        i = j
        if f.initialized and te - win >= t[0]:
            s = float(rec.window_speed_mps(te, cfg.window_s)[0]) + rng.normal() * 0.1
            results.append(f.on_speed(SpeedMeasurement(te - win, te, max(s, 0.0), 0.01)))
    applied = sum(r.accepted for r in results)
    gated = sum(r.reason == "rejected_gate" for r in results)
    kt = int(np.searchsorted(rec.truth_t_ns, f.t_ns))
    x = f.nominal_state()
    tilt = float(np.linalg.norm(quat_log(quat_mul(x[6:10], quat_conj(rec.orientation_wxyz[kt])))[:2]))
    horizontal_m = float(np.linalg.norm(x[0:2] - rec.position_m[kt, :2]))
    assert len(results) >= 110
    assert gated <= 2
    assert applied >= len(results) - 4  # the first windows have no clone yet
    assert tilt < 0.005
    assert horizontal_m < 0.15 * rec.walked_distance_m()
