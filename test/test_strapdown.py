"""Strapdown mechanization: the exact reference reproduces simulated walks; the cheap step is second order."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.typing import NDArray
from support.strapdown import StrapdownResult, integrate_strapdown, strapdown_step

from deep_speed_ins.errors import ConfigError
from deep_speed_ins.geometry import quat_conj, quat_exp, quat_log, quat_mul, quat_rotate
from deep_speed_ins.sim.simulator import ImuNoiseConfig, SimConfig, SimRecording, simulate


def _noiseless(rate_hz: float = 100.0, jitter_s: float = 0.0, dropout: float = 0.0) -> SimConfig:
    noise = ImuNoiseConfig(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, stamp_jitter_s=jitter_s, dropout_probability=dropout)
    return SimConfig(imu_rate_hz=rate_hz, noise=noise)


def _integrate(rec: SimRecording) -> StrapdownResult:
    return integrate_strapdown(
        rec.imu_t_ns,
        rec.gyro_rad_s,
        rec.accel_mps2,
        rec.position_m[0],
        rec.velocity_mps[0],
        rec.orientation_wxyz[0],
        rec.gravity_mps2,
    )


def _errors(rec: SimRecording, res: StrapdownResult) -> tuple[float, float, float]:
    """Max position (m), velocity (m/s) and attitude (rad) error over the stamps."""
    idx = rec.imu_truth_index
    dp = np.linalg.norm(res.position_m - rec.position_m[idx], axis=1).max()
    dv = np.linalg.norm(res.velocity_mps - rec.velocity_mps[idx], axis=1).max()
    dq = quat_mul(quat_conj(rec.orientation_wxyz[idx]), res.orientation_wxyz)
    da = np.linalg.norm(quat_log(dq), axis=1).max()
    return float(dp), float(dv), float(da)


def _run_steps(rec: SimRecording) -> NDArray[np.float64]:
    """Final position of the chain of :func:`strapdown_step` calls."""
    q, v, p = rec.orientation_wxyz[0], rec.velocity_mps[0], rec.position_m[0]
    t_s = (rec.imu_t_ns - rec.imu_t_ns[0]) / 1e9
    for k in range(t_s.shape[0] - 1):
        q, v, p = strapdown_step(
            q,
            v,
            p,
            rec.gyro_rad_s[k],
            rec.gyro_rad_s[k + 1],
            rec.accel_mps2[k],
            rec.accel_mps2[k + 1],
            float(t_s[k + 1] - t_s[k]),
            rec.gravity_mps2,
        )
    return np.asarray(p, dtype=np.float64)


@pytest.mark.parametrize(
    ("scenario", "pos_tol_m"), [("swing", 0.01), ("walk_turns", 0.002), ("mixed", 0.002)]
)
def test_reference_reproduces_sixty_seconds_of_walking(scenario: str, pos_tol_m: float) -> None:
    rec = simulate(scenario, 60.0, seed=3, config=_noiseless())
    res = _integrate(rec)
    dp, dv, da = _errors(rec, res)
    assert dp < pos_tol_m
    assert dv < 10.0 * pos_tol_m / 60.0
    assert da < 2e-6
    np.testing.assert_allclose(np.linalg.norm(res.orientation_wxyz, axis=1), 1.0, atol=1e-12)
    np.testing.assert_array_equal(res.position_m[0], rec.position_m[0])


def test_reference_is_fourth_order() -> None:
    errs = []
    for rate in (100.0, 200.0):
        rec = simulate("swing", 20.0, seed=4, config=_noiseless(rate))
        errs.append(_errors(rec, _integrate(rec))[0])
    assert errs[0] / errs[1] > 10.0  # 16 for a clean fourth order


def test_reference_handles_jittered_stamps_and_dropouts() -> None:
    rec = simulate("walk_turns", 60.0, seed=5, config=_noiseless(jitter_s=2e-3, dropout=0.02))
    assert rec.imu_t_ns.shape[0] < rec.truth_t_ns.shape[0] - 60
    # Start from the exact state at the nominal first instant (the truth there, then the samples after it).
    after = (rec.imu_t_ns > rec.truth_t_ns[0]) & (rec.imu_t_ns <= rec.truth_t_ns[-1])
    t_ns = np.concatenate([rec.truth_t_ns[:1], rec.imu_t_ns[after]])
    gyro = np.concatenate([rec.angular_rate_body_rad_s[:1], rec.gyro_rad_s[after]])
    accel = np.concatenate([rec.specific_force_body_mps2[:1], rec.accel_mps2[after]])
    gaps = np.diff(t_ns)
    assert gaps.min() < 9_000_000
    assert gaps.max() > 15_000_000
    res = integrate_strapdown(
        t_ns, gyro, accel, rec.position_m[0], rec.velocity_mps[0], rec.orientation_wxyz[0], rec.gravity_mps2
    )
    err = np.linalg.norm(res.position_m - rec.position_at(t_ns), axis=1)
    assert err.max() < 0.01


def test_euler_is_not_good_enough() -> None:
    """The test above is sensitive: plain first-order Euler misses by orders of magnitude."""
    rec = simulate("walk_turns", 30.0, seed=6, config=_noiseless())
    q, v, p = rec.orientation_wxyz[0], rec.velocity_mps[0].copy(), rec.position_m[0].copy()
    g_n = np.array([0.0, 0.0, -rec.gravity_mps2])
    for k in range(rec.imu_t_ns.shape[0] - 1):
        a = quat_rotate(q, rec.accel_mps2[k]) + g_n
        p = p + v * 0.01
        v = v + a * 0.01
        q = quat_mul(q, quat_exp(rec.gyro_rad_s[k] * 0.01))
    euler_err = float(np.linalg.norm(p - rec.position_m[-1]))
    ref_err = _errors(rec, _integrate(rec))[0]
    assert euler_err > 0.5
    assert ref_err < 1e-3 * euler_err


def test_still_device_stays_put_and_constant_rotation_is_exact() -> None:
    rec = simulate("still", 10.0, seed=7, config=_noiseless())
    res = _integrate(rec)
    np.testing.assert_allclose(res.position_m, rec.position_m, atol=1e-9)
    np.testing.assert_allclose(res.velocity_mps, 0.0, atol=1e-10)
    # Spinning about a tilted axis at 2 rad/s while at rest: the attitude is exp(omega t).
    n = 501
    t_ns = np.arange(n, dtype=np.int64) * 10_000_000
    omega = np.array([0.6, -0.8, 1.7])
    q_true = quat_exp(np.outer(t_ns / 1e9, omega))
    f_b = quat_rotate(quat_conj(q_true), np.array([0.0, 0.0, 9.81]))
    res = integrate_strapdown(t_ns, np.tile(omega, (n, 1)), f_b, np.zeros(3), np.zeros(3), q_true[0])
    assert np.linalg.norm(quat_log(quat_mul(quat_conj(q_true), res.orientation_wxyz)), axis=1).max() < 1e-10
    assert np.abs(res.position_m).max() < 1e-6


def test_step_is_second_order_with_documented_accuracy() -> None:
    errs = []
    for rate in (100.0, 200.0):
        rec = simulate("walk", 60.0, seed=8, config=_noiseless(rate))
        errs.append(float(np.linalg.norm(_run_steps(rec) - rec.position_m[-1])))
    assert 0.05 < errs[0] < 0.4  # documented: 0.1-0.35 m in 60 s at 100 Hz, phone in front
    assert 3.6 < errs[0] / errs[1] < 4.4  # second order
    # A constant rate and force are integrated exactly (rotation) and with the midpoint rule.
    q1, v1, p1 = strapdown_step(
        np.array([1.0, 0.0, 0.0, 0.0]),
        np.zeros(3),
        np.zeros(3),
        [0, 0, 1.0],
        [0, 0, 1.0],
        [0, 0, 9.81],
        [0, 0, 9.81],
        0.5,
    )
    np.testing.assert_allclose(q1, [math.cos(0.25), 0.0, 0.0, math.sin(0.25)], atol=1e-15)
    np.testing.assert_allclose(v1, 0.0, atol=1e-15)
    np.testing.assert_allclose(p1, 0.0, atol=1e-15)


def test_invalid_inputs_raise_config_error() -> None:
    t = np.arange(5, dtype=np.int64) * 10_000_000
    z = np.zeros((5, 3))
    q0 = np.array([1.0, 0.0, 0.0, 0.0])
    with pytest.raises(ConfigError, match="strictly increasing"):
        integrate_strapdown(t[::-1].copy(), z, z, np.zeros(3), np.zeros(3), q0)
    with pytest.raises(ConfigError, match="gyro_rad_s"):
        integrate_strapdown(t, z[:4], z, np.zeros(3), np.zeros(3), q0)
    with pytest.raises(ConfigError, match="integer"):
        integrate_strapdown(t.astype(np.float64), z, z, np.zeros(3), np.zeros(3), q0)
    with pytest.raises(ConfigError, match="dt_s"):
        strapdown_step(q0, np.zeros(3), np.zeros(3), z[0], z[0], z[0], z[0], 0.0)
