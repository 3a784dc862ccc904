"""Unit tests of the error-state EKF: Jacobians, kernels against the numpy reference, numerics,
rollback, input rejection, configuration. Simulator-driven accuracy tests are in test_ekf_sim.py."""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from support.ekf_reference import (
    position_measurement,
    process_noise,
    propagate_nominal,
    propagation_jacobian,
    right_jacobian,
    speed_measurement,
    velocity_measurement,
    zupt_measurement,
)

from deep_speed_ins.ekf import kernel_math, update_kernels
from deep_speed_ins.ekf.config import EkfConfig, SpeedMode
from deep_speed_ins.ekf.filter import InsEkf
from deep_speed_ins.ekf.gating import chi2_quantile
from deep_speed_ins.ekf.layout import COUNTER_NAMES, boxminus, boxplus
from deep_speed_ins.ekf.records import MeasurementResult, SpeedMeasurement, VelocityMeasurement
from deep_speed_ins.errors import ConfigError
from deep_speed_ins.geometry import (
    quat_exp,
    quat_from_euler_rpy,
    quat_mul,
    quat_normalize,
    quat_to_euler_rpy,
    quat_to_rotmat,
)

T0_NS = 1_700_000_000_000_000_000
PERIOD_NS = 10_000_000
G = np.array([0.0, 0.0, 9.81])


def _random_core(rng: np.random.Generator) -> np.ndarray:
    x = np.zeros(16)
    x[0:3] = rng.normal(size=3)
    x[3:6] = rng.normal(size=3)
    x[6:10] = quat_from_euler_rpy(*rng.uniform(-1.0, 1.0, 3))
    x[10:13] = rng.normal(size=3) * 0.1
    x[13:16] = rng.normal(size=3) * 0.05
    return x


def _numeric_jacobian(
    fun: Callable[[np.ndarray], np.ndarray], x: np.ndarray, n_err: int, eps: float
) -> np.ndarray:
    """Central differences of ``fun(x ⊞ dx)`` (vector output, boxminus when it is a state)."""
    cols = []
    for i in range(n_err):
        e = np.zeros(n_err)
        e[i] = eps
        cols.append((fun(boxplus(x, e)) - fun(boxplus(x, -e))) / (2.0 * eps))
    return np.stack(cols, axis=-1)


def _rel_err(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


# --------------------------------------------------------------------------------------------------
# Jacobians


@pytest.mark.parametrize("dt_s", [0.01, 0.05])
def test_propagation_jacobian_matches_finite_differences(dt_s: float) -> None:
    rng = np.random.default_rng(1)
    for _ in range(3):
        x = _random_core(rng)
        g0, g1 = rng.normal(size=3) * 2.0, rng.normal(size=3) * 2.0
        a0, a1 = rng.normal(size=3) * 3.0 + G, rng.normal(size=3) * 3.0 + G
        F = propagation_jacobian(x, g0, a0, g1, a1, dt_s)
        x1 = propagate_nominal(x, g0, a0, g1, a1, dt_s)

        def step(
            xp: np.ndarray, x1: np.ndarray = x1, u: tuple[np.ndarray, ...] = (g0, a0, g1, a1)
        ) -> np.ndarray:
            return boxminus(propagate_nominal(xp, u[0], u[1], u[2], u[3], dt_s), x1)

        Fn = _numeric_jacobian(step, x, 15, 1e-6)
        assert _rel_err(F, Fn) <= 1e-6
        # row blocks separately (position rows are small): each within 1e-6 of its own scale
        for r in (0, 3, 6):
            assert _rel_err(F[r : r + 3], Fn[r : r + 3]) <= 1e-6
        # the bias columns carry the subtle terms (right Jacobian, coning): check them on their own
        assert _rel_err(F[:9, 12:15], Fn[:9, 12:15]) <= 1e-6
        assert _rel_err(F[:9, 9:12], Fn[:9, 9:12]) <= 1e-6


def test_right_jacobian_small_and_large_angles() -> None:
    rng = np.random.default_rng(2)
    for scale in (1e-5, 1e-3, 0.3, 2.0):
        phi = rng.normal(size=3) * scale
        d = rng.normal(size=3) * 1e-7
        lhs = quat_exp(phi + d)
        rhs = quat_mul(quat_exp(phi), quat_exp(right_jacobian(phi) @ d))
        assert np.max(np.abs(lhs - rhs)) < 1e-13


def test_boxplus_boxminus_round_trip() -> None:
    rng = np.random.default_rng(3)
    x = np.concatenate([_random_core(rng), rng.normal(size=6)])
    dx = rng.normal(size=21) * 0.3
    assert np.allclose(boxminus(boxplus(x, dx), x), dx, atol=1e-12)
    # the attitude error is about the navigation axes: q_true = exp(dtheta) ⊗ q
    q = boxplus(x, dx)[6:10]
    assert np.allclose(q, quat_normalize(quat_mul(quat_exp(dx[6:9]), x[6:10])), atol=1e-15)


@pytest.mark.parametrize("component", ["total", "horizontal", "vertical"])
def test_speed_jacobian_through_clones(component: str) -> None:
    rng = np.random.default_rng(4)
    x = np.concatenate([_random_core(rng), rng.normal(size=9)])  # three clones
    h, H = speed_measurement(x, 0, 2, 2.0, component)
    d = x[22:25] - x[16:19]
    mask = {"total": [1, 1, 1], "horizontal": [1, 1, 0], "vertical": [0, 0, 1]}[component]
    assert h == pytest.approx(np.linalg.norm(d * mask) / 2.0, rel=1e-15)
    Hn = _numeric_jacobian(
        lambda xp: np.array([speed_measurement(xp, 0, 2, 2.0, component)[0]]), x, 24, 1e-6
    )[0]
    assert _rel_err(H, Hn) <= 1e-6
    assert np.all(H[:15] == 0.0)
    assert np.all(H[18:21] == 0.0)


def test_velocity_jacobian_through_attitude_and_clones() -> None:
    rng = np.random.default_rng(5)
    x = np.concatenate([_random_core(rng), rng.normal(size=9)])  # three clones
    h, H = velocity_measurement(x, 0, 2, 2.0)
    R_nb = quat_to_rotmat(x[6:10])
    assert np.allclose(R_nb @ h * 2.0, x[22:25] - x[16:19], atol=1e-14)
    Hn = _numeric_jacobian(lambda xp: velocity_measurement(xp, 0, 2, 2.0)[0], x, 24, 1e-6)
    assert _rel_err(H, Hn) <= 1e-6
    assert np.all(H[:, 0:6] == 0.0)
    assert np.all(H[:, 9:15] == 0.0)
    assert np.all(H[:, 18:21] == 0.0)
    # a rotation of the whole solution about the vertical leaves h unchanged: H N = 0 (yaw unobservable)
    N = np.zeros(24)
    N[0:3] = np.cross([0.0, 0.0, 1.0], x[0:3])
    N[3:6] = np.cross([0.0, 0.0, 1.0], x[3:6])
    N[8] = 1.0
    for j in range(3):
        N[15 + 3 * j : 18 + 3 * j] = np.cross([0.0, 0.0, 1.0], x[16 + 3 * j : 19 + 3 * j])
    assert np.max(np.abs(H @ N)) <= 1e-12


def test_zupt_and_position_jacobians() -> None:
    rng = np.random.default_rng(5)
    x = np.concatenate([_random_core(rng), rng.normal(size=6)])
    for fun in (zupt_measurement, position_measurement):
        _, H = fun(x)

        def value(
            xp: np.ndarray, fun: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]] = fun
        ) -> np.ndarray:
            return fun(xp)[0]

        Hn = _numeric_jacobian(value, x, 21, 1e-6)
        assert _rel_err(H, Hn) <= 1e-6


# --------------------------------------------------------------------------------------------------
# The kernels implement the reference model exactly


def _start(
    cfg: EkfConfig, rng: np.random.Generator, t_ns: int = T0_NS
) -> tuple[InsEkf, np.ndarray, np.ndarray]:
    x = _random_core(rng)
    A = rng.normal(size=(15, 15)) * 0.05
    P0 = A @ A.T + np.eye(15) * 1e-3
    f = InsEkf(cfg)
    f.initialize(t_ns, x[0:3], x[3:6], x[6:10], x[10:13], x[13:16], P0)
    return f, f.augmented_state(), f.covariance(full=True)


def test_kernel_propagation_and_clones_match_dense_numpy() -> None:
    """Nominal step, F P F^T + Q with static clones, clone creation and dropping: kernel == numpy."""
    cfg = EkfConfig(
        zupt_enabled=False,
        window_s=0.2,
        clone_interval_s=0.1,
        max_speed_delay_s=0.2,
        divergence_speed_mps=math.inf,  # random motion far beyond a walk: no divergence reset
    )
    rng = np.random.default_rng(6)
    f, x, P = _start(cfg, rng, T0_NS)
    times = list(f.clone_times_ns())
    keep_ns = cfg.window_ns + cfg.max_speed_delay_ns
    prev = None
    for k in range(1, 90):
        t = T0_NS + k * PERIOD_NS
        g, a = rng.normal(size=3) * 0.7, rng.normal(size=3) + G
        f.on_imu(t, g, a)
        g0, a0 = (g, a) if prev is None else prev
        prev = (g, a)
        n = P.shape[0]
        Fa = np.eye(n)
        Fa[:15, :15] = propagation_jacobian(x[:16], g0, a0, g, a, 0.01)
        x[:16] = propagate_nominal(x[:16], g0, a0, g, a, 0.01)
        Qa = np.zeros((n, n))
        Qa[:15, :15] = process_noise(0.01, cfg)
        P = Fa @ P @ Fa.T + Qa
        if t % cfg.clone_interval_ns == 0:
            keep = [i for i, tc in enumerate(times) if tc >= t - keep_ns]
            idx = list(range(15)) + [15 + 3 * i + j for i in keep for j in range(3)]
            P = P[np.ix_(idx, idx)]
            x = x[[*range(16), *[16 + 3 * i + j for i in keep for j in range(3)]]]
            times = [times[i] for i in keep] + [t]
            J = np.zeros((P.shape[0] + 3, P.shape[0]))
            J[: P.shape[0]] = np.eye(P.shape[0])
            J[P.shape[0] :, 0:3] = np.eye(3)
            P = J @ P @ J.T
            x = np.concatenate([x, x[0:3]])
        assert list(f.clone_times_ns()) == times
        assert np.max(np.abs(f.augmented_state() - x)) < 1e-12
        assert np.max(np.abs(f.covariance(full=True) - P)) <= 1e-13 * np.max(np.abs(P))
    assert len(times) == cfg.max_clones  # the history is full and old clones were dropped


def _dense_update(
    x: np.ndarray, P: np.ndarray, H: np.ndarray, r: np.ndarray, R: np.ndarray
) -> tuple[np.ndarray, np.ndarray, float]:
    S = H @ P @ H.T + R
    K = P @ H.T @ np.linalg.inv(S)
    ikh = np.eye(P.shape[0]) - K @ H
    return boxplus(x, K @ r), ikh @ P @ ikh.T + K @ R @ K.T, float(r @ np.linalg.solve(S, r))


def _dense_iekf(
    x: np.ndarray,
    P: np.ndarray,
    meas: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]],
    z: np.ndarray,
    R: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, float]:
    """Iterated EKF (Gauss-Newton) reference of the speed update: relinearise at each iterate until
    the linear prediction of the next one is within the kernel's tolerance of ``h``; NIS of the prior."""
    h0, H0 = meas(x)
    nis = float((z - h0) @ np.linalg.solve(H0 @ P @ H0.T + R, z - h0))
    hc, Hc, delta = h0, H0, np.zeros(P.shape[0])
    for _ in range(update_kernels.SPEED_MAX_RELINEARISATIONS):
        K = P @ Hc.T @ np.linalg.inv(Hc @ P @ Hc.T + R)
        step = K @ (z - hc + Hc @ delta)
        hn, Hn = meas(boxplus(x, step))
        residual = np.abs(hn - hc - Hc @ (step - delta))
        if np.all(residual <= update_kernels.SPEED_RELINEARISATION_TOL * np.sqrt(np.diag(R))):
            break
        hc, Hc, delta = hn, Hn, step
    x_post, P_post, _ = _dense_update(x, P, Hc, z - hc + Hc @ delta, R)
    return x_post, P_post, nis


def test_kernel_updates_match_dense_joseph() -> None:
    """The Joseph update of the unconstrained EKF (test_ekf_observability covers the constraint)."""
    cfg = EkfConfig(
        zupt_enabled=False,
        gating_probability=1.0,
        observability_constrained=False,
        divergence_speed_mps=math.inf,  # 5 m/s of random motion is no divergence here
    )
    rng = np.random.default_rng(7)
    f, _, _ = _start(cfg, rng, T0_NS)
    for k in range(1, 251):
        f.on_imu(T0_NS + k * PERIOD_NS, rng.normal(size=3) * 0.3, rng.normal(size=3) + G + [2.0, 0.0, 0.0])
    times = list(f.clone_times_ns())
    # speed: total, then horizontal + vertical jointly
    for m in (
        SpeedMeasurement(times[-5], times[-1], 1.2, 0.02),
        SpeedMeasurement(times[-5], times[-1], 1.0, 0.02, 0.9, 0.03, 0.2, 0.04),
    ):
        x, P = f.augmented_state(), f.covariance(full=True)
        js, je = times.index(m.t_start_ns), times.index(m.t_end_ns)
        parts = ("total",) if m.horizontal_mps is None else ("horizontal", "vertical")

        def meas(
            xs: np.ndarray, parts: tuple[str, ...] = parts, js: int = js, je: int = je
        ) -> tuple[np.ndarray, np.ndarray]:
            rows = [speed_measurement(xs, js, je, cfg.window_s, p) for p in parts]
            return np.array([h for h, _ in rows]), np.stack([row for _, row in rows])

        if m.horizontal_mps is None:
            z, R = np.array([m.speed_mps]), np.diag([m.variance_mps2])
        else:
            z = np.array([m.horizontal_mps, m.vertical_mps])
            R = np.diag([m.horizontal_variance_mps2, m.vertical_variance_mps2])
        H = meas(x)[1]
        x_ref, P_ref, nis = _dense_iekf(x, P, meas, z, R)
        res = f.on_speed(m)
        assert res.accepted
        assert res.dof == H.shape[0]
        assert res.nis == pytest.approx(nis, rel=1e-10)
        assert np.max(np.abs(f.augmented_state() - x_ref)) < 1e-12
        assert np.max(np.abs(f.covariance(full=True) - P_ref)) < 1e-12
    # window velocity (speed mode velocity: a filter in that mode from the same state)
    fv = InsEkf(dataclasses.replace(cfg, speed_mode=SpeedMode.VELOCITY))
    xf = f.nominal_state()
    fv.initialize(f.t_ns, xf[0:3], xf[3:6], xf[6:10], xf[10:13], xf[13:16], f.covariance())
    fv._fstate[:] = f._fstate
    fv._istate[:] = f._istate
    x, P = fv.augmented_state(), fv.covariance(full=True)
    js, je = times.index(times[-5]), times.index(times[-1])
    z = velocity_measurement(x, js, je, cfg.window_s)[0] + np.array([0.2, -0.1, 0.05])
    Rv = np.array([[0.02, 0.004, 0.0], [0.004, 0.03, -0.002], [0.0, -0.002, 0.01]])
    h, H = velocity_measurement(x, js, je, cfg.window_s)
    x_ref, P_ref, nis = _dense_update(x, P, H, z - h, Rv)
    res = fv.on_velocity(VelocityMeasurement(times[-5], times[-1], z, Rv))
    assert res.accepted
    assert res.dof == 3
    assert res.nis == pytest.approx(nis, rel=1e-10)
    assert np.max(np.abs(fv.augmented_state() - x_ref)) < 1e-12
    assert np.max(np.abs(fv.covariance(full=True) - P_ref)) < 1e-12
    assert fv.counters["velocity_applied"] == 1
    # position fix
    x, P = f.augmented_state(), f.covariance(full=True)
    z = x[0:3] + np.array([0.3, -0.2, 0.1])
    R = np.array([[0.04, 0.01, 0.0], [0.01, 0.05, 0.0], [0.0, 0.0, 0.09]])
    _, H = position_measurement(x)
    x_ref, P_ref, nis = _dense_update(x, P, H, z - x[0:3], R)
    res = f.on_position_fix(f.t_ns, z, R)
    assert res.accepted
    assert res.nis == pytest.approx(nis, rel=1e-10)
    assert np.max(np.abs(f.augmented_state() - x_ref)) < 1e-12
    assert np.max(np.abs(f.covariance(full=True) - P_ref)) < 1e-12


def test_kernel_quaternion_helpers_match_geometry() -> None:
    rng = np.random.default_rng(8)
    for _ in range(20):
        phi = rng.normal(size=3) * rng.choice([1e-9, 1e-4, 1.0])
        assert np.allclose(kernel_math.qexp(*phi), quat_exp(phi), atol=1e-16)
        q = quat_normalize(rng.normal(size=4))
        p = quat_normalize(rng.normal(size=4))
        assert np.allclose(kernel_math.qmul(*q, *p), quat_mul(q, p), atol=1e-15)
        r = np.empty((3, 3))
        kernel_math.rotmat(q[0], q[1], q[2], q[3], r)
        assert np.allclose(r, quat_to_rotmat(q), atol=1e-15)


# --------------------------------------------------------------------------------------------------
# Numerics


def test_covariance_stays_symmetric_psd_over_1e5_random_steps() -> None:
    """1e5 steps of random (valid) IMU samples, speeds, fixes and ZUPT-triggering still stretches."""
    cfg = EkfConfig(gating_probability=1.0)
    rng = np.random.default_rng(9)
    f = InsEkf(cfg)
    f.initialize(T0_NS, np.zeros(3), np.zeros(3), quat_from_euler_rpy(0.2, -0.1, 1.0))
    n_total, chunk = 100_000, 2_000
    worst_asym, worst_eig, worst_qnorm = 0.0, 0.0, 0.0
    for ci in range(n_total // chunk):
        t = T0_NS + (ci * chunk + 1 + np.arange(chunk, dtype=np.int64)) * PERIOD_NS
        still = ci % 5 == 4
        g = rng.normal(size=(chunk, 3)) * (1e-3 if still else 1.5)
        a = G + rng.normal(size=(chunk, 3)) * (0.01 if still else 3.0)
        for part in np.array_split(np.arange(chunk), 40):
            f.on_imu_batch(t[part], g[part], a[part])
            te = f.t_ns // cfg.clone_interval_ns * cfg.clone_interval_ns
            f.on_speed(SpeedMeasurement(te - cfg.window_ns, te, float(rng.uniform(0.0, 3.0)), 0.05))
            if rng.random() < 0.1:
                f.on_position_fix(f.t_ns, f.estimate().position_m + rng.normal(size=3), np.eye(3))
        P = f.covariance(full=True)
        worst_asym = max(worst_asym, float(np.max(np.abs(P - P.T))))
        worst_eig = min(worst_eig, float(np.min(np.linalg.eigvalsh(P)) / np.trace(P)))
        worst_qnorm = max(worst_qnorm, abs(float(np.linalg.norm(f.nominal_state()[6:10])) - 1.0))
    c = f.counters
    assert c["steps"] == n_total
    assert c["zupts"] > 1000
    assert c["speed_applied"] > 1000
    assert c["fix_applied"] > 100
    assert worst_asym <= 1e-12
    assert worst_eig >= -1e-12
    assert worst_qnorm <= 1e-9
    assert np.all(np.isfinite(f.augmented_state()))


def test_variance_ceiling_keeps_psd_and_counts() -> None:
    cfg = EkfConfig(
        speed_mode=SpeedMode.NONE, zupt_enabled=False, velocity_sigma_max_mps=0.5, position_sigma_max_m=2.0
    )
    rng = np.random.default_rng(10)
    f = InsEkf(cfg)
    f.initialize(T0_NS, np.zeros(3), np.zeros(3), [1.0, 0.0, 0.0, 0.0])
    n = 3000
    t = T0_NS + (1 + np.arange(n, dtype=np.int64)) * PERIOD_NS
    f.on_imu_batch(t, rng.normal(size=(n, 3)), G + rng.normal(size=(n, 3)) * 3.0)
    P = f.covariance(full=True)
    assert np.max(np.diag(P)[3:6]) <= 0.5**2 * (1 + 1e-12)
    assert np.max(np.diag(P)[0:3]) <= 2.0**2 * (1 + 1e-12)
    assert f.counters["variance_ceiling_hits"] > 0
    assert np.min(np.linalg.eigvalsh(P)) >= -1e-12 * np.trace(P)


# --------------------------------------------------------------------------------------------------
# Inputs, timing, rollback


def _walk_inputs(n: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A smooth synthetic motion: forward acceleration oscillating, slow turning, plus noise."""
    rng = np.random.default_rng(seed)
    t = T0_NS + (1 + np.arange(n, dtype=np.int64)) * PERIOD_NS
    s = np.arange(n) * 0.01
    g = np.stack([0.05 * np.sin(2 * s), 0.05 * np.cos(3 * s), 0.2 * np.sin(0.5 * s)], axis=1)
    a = G + np.stack([1.5 * np.sin(11.0 * s), 0.5 * np.cos(5.0 * s), 1.0 * np.sin(11.0 * s + 1)], axis=1)
    return t, g + rng.normal(size=(n, 3)) * 1e-3, a + rng.normal(size=(n, 3)) * 0.02


def _speeds_for(t: np.ndarray, cfg: EkfConfig) -> list[SpeedMeasurement]:
    hop, win = cfg.clone_interval_ns, cfg.window_ns
    first = (int(t[0]) // hop + 1) * hop + win
    return [
        SpeedMeasurement(te - win, te, 0.8 + 0.1 * math.sin(te / 1e9), 0.01)
        for te in range(first, int(t[-1]), hop)
    ]


def test_batch_equals_per_sample_bit_for_bit() -> None:
    cfg = EkfConfig()
    t, g, a = _walk_inputs(1500, 11)
    g[700:900] = 1e-4  # a still stretch: ZUPTs
    a[700:900] = G
    f1, f2 = InsEkf(cfg), InsEkf(cfg)
    for f in (f1, f2):
        f.initialize(T0_NS, np.zeros(3), [0.5, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0])
    for i in range(t.shape[0]):
        f1.on_imu(int(t[i]), g[i], a[i])
    used = f2.on_imu_batch(t, g, a)
    assert used.all()
    assert np.array_equal(f1.augmented_state(), f2.augmented_state())
    assert np.array_equal(f1.covariance(full=True), f2.covariance(full=True))
    assert f1.counters == f2.counters
    assert f1.counters["zupts"] > 100


@pytest.mark.parametrize("batch", [False, True])
def test_late_speed_gives_the_on_time_state(batch: bool) -> None:
    """Every speed delivered 2.1 s late (with position fixes in between) == delivered on time."""
    cfg = EkfConfig()
    t, g, a = _walk_inputs(2000, 12)
    delay_ns = 2_100_000_000
    speeds = [m for m in _speeds_for(t, cfg) if m.t_end_ns + delay_ns <= t[-1]]  # all delivered
    fixes = {int(t[k]): np.array([0.01 * k, 0.0, 0.0]) for k in (600, 1234)}

    def run(delay_ns: int) -> tuple[InsEkf, list[MeasurementResult]]:
        f = InsEkf(cfg)
        f.initialize(T0_NS, np.zeros(3), [0.5, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0])
        queue = sorted((m.t_end_ns + delay_ns, m.t_end_ns, m) for m in speeds)
        results = []
        step = 37 if batch else 1
        q = 0
        for i in range(0, t.shape[0], step):
            j = min(i + step, t.shape[0])
            if batch:
                f.on_imu_batch(t[i:j], g[i:j], a[i:j])
            else:
                f.on_imu(int(t[i]), g[i], a[i])
            if int(t[j - 1]) in fixes or any(int(tt) in fixes for tt in t[i:j]):
                for tt in t[i:j]:
                    if int(tt) in fixes:
                        f.on_position_fix(int(tt), fixes[int(tt)], np.eye(3) * 0.5)
            while q < len(queue) and queue[q][0] <= t[j - 1]:
                results.append(f.on_speed(queue[q][2]))
                q += 1
        return f, results

    f_on, _r_on = run(0)
    f_late, r_late = run(delay_ns)
    assert sum(r.accepted for r in r_late) > 20
    assert max(r.replayed_samples for r in r_late) >= 210
    assert f_late.counters["rollbacks"] > 20
    assert np.max(np.abs(f_late.augmented_state() - f_on.augmented_state())) <= 1e-6
    assert np.max(np.abs(f_late.covariance(full=True) - f_on.covariance(full=True))) <= 1e-6
    timeline = list(COUNTER_NAMES)
    assert {k: f_on.counters[k] for k in timeline} == {k: f_late.counters[k] for k in timeline}


def test_late_velocity_gives_the_on_time_state_and_bad_ones_are_counted() -> None:
    """Window velocities delivered 1.6 s late == delivered on time; invalid ones rejected and counted."""
    cfg = EkfConfig(speed_mode=SpeedMode.VELOCITY)
    t, g, a = _walk_inputs(1200, 13)
    delay_ns = 1_600_000_000
    cov = np.diag([0.02, 0.03, 0.01])
    vels = [
        VelocityMeasurement(m.t_start_ns, m.t_end_ns, np.array([m.speed_mps, 0.05, 0.0]), cov)
        for m in _speeds_for(t, cfg)
        if m.t_end_ns + delay_ns <= t[-1]
    ]

    def run(delay_ns: int) -> tuple[InsEkf, list[MeasurementResult]]:
        f = InsEkf(cfg)
        f.initialize(T0_NS, np.zeros(3), [0.5, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0])
        queue = sorted((m.t_end_ns + delay_ns, m.t_end_ns, m) for m in vels)
        results, q = [], 0
        for i in range(t.shape[0]):
            f.on_imu(int(t[i]), g[i], a[i])
            while q < len(queue) and queue[q][0] <= t[i]:
                results.append(f.on_velocity(queue[q][2]))
                q += 1
        return f, results

    f_on, r_on = run(0)
    f_late, r_late = run(delay_ns)
    assert sum(r.accepted for r in r_on) == sum(r.accepted for r in r_late) > 10
    assert f_late.counters["rollbacks"] > 10
    assert np.max(np.abs(f_late.augmented_state() - f_on.augmented_state())) <= 1e-6
    assert np.max(np.abs(f_late.covariance(full=True) - f_on.covariance(full=True))) <= 1e-6
    assert f_on.counters["velocity_applied"] == sum(r.accepted for r in r_on)
    te = vels[-1].t_end_ns
    bad = [
        (VelocityMeasurement(te - cfg.window_ns, te, np.array([math.nan, 0.0, 0.0]), cov), "non_finite"),
        (VelocityMeasurement(te - cfg.window_ns, te, np.array([1.0, 0.0, 0.0]), -cov), "invalid"),
        (VelocityMeasurement(te - cfg.window_ns, te, np.array([1.0, 0.0]), cov), "invalid"),
        (VelocityMeasurement(te - cfg.window_ns + 1, te, np.array([1.0, 0.0, 0.0]), cov), "misaligned"),
    ]
    for m, reason in bad:
        assert f_on.on_velocity(m).reason == reason
    c = f_on.counters
    counts = (c["velocity_rejected_non_finite"], c["velocity_rejected_invalid"], c["velocity_misaligned"])
    assert counts == (1, 2, 1)
    f_cnn = InsEkf(EkfConfig())
    f_cnn.initialize(T0_NS, np.zeros(3), np.zeros(3), [1.0, 0.0, 0.0, 0.0])
    assert f_cnn.on_velocity(vels[0]).reason == "speed_mode_cnn"
    assert f_cnn.counters["velocity_ignored_mode"] == 1
    with pytest.raises(ConfigError, match="needs a VelocityMeasurement"):
        f_cnn.on_velocity(SpeedMeasurement(0, 1, 1.0, 1.0))  # type: ignore[arg-type]


def test_speed_timing_rules() -> None:
    cfg = EkfConfig()
    t, g, a = _walk_inputs(800, 13)
    f = InsEkf(cfg)
    f.initialize(T0_NS, np.zeros(3), [0.5, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0])
    f.on_imu_batch(t[:400], g[:400], a[:400])  # t = T0 + 4.0 s
    hop, win = cfg.clone_interval_ns, cfg.window_ns
    now = f.t_ns
    future = SpeedMeasurement(now + 2 * hop - win, now + 2 * hop, 0.8, 0.01)
    res = f.on_speed(future)
    assert res.pending
    assert not res.accepted
    assert f.counters["speed_held"] == 1
    before = f.counters["speed_applied"]
    f.on_imu_batch(t[400:500], g[400:500], a[400:500])
    assert f.counters["speed_applied"] == before + 1  # applied when the IMU reached t_end
    assert (
        f.on_speed(SpeedMeasurement(now - win + 5 * PERIOD_NS, now + 5 * PERIOD_NS, 0.8, 0.01)).reason
        == "misaligned"
    )
    assert f.on_speed(SpeedMeasurement(now - 3 * hop, now, 0.8, 0.01)).reason == "misaligned"  # wrong length
    f.on_imu_batch(t[500:], g[500:], a[500:])
    old = f.t_ns - 4 * 10**9
    old -= old % hop
    assert f.on_speed(SpeedMeasurement(old - win, old, 0.8, 0.01)).reason == "too_late"
    c = f.counters
    assert c["speed_misaligned"] == 2
    assert c["speed_too_late"] == 1
    # window starting before the filter existed: no clone there
    start = T0_NS + hop
    assert f.on_speed(SpeedMeasurement(start - win, start, 0.8, 0.01)).reason in ("too_late", "no_clone")


def test_near_zero_displacement_is_skipped_and_counted() -> None:
    cfg = EkfConfig(zupt_enabled=False)
    f = InsEkf(cfg)
    f.initialize(T0_NS, np.zeros(3), np.zeros(3), [1.0, 0.0, 0.0, 0.0])
    n = 300
    t = T0_NS + (1 + np.arange(n, dtype=np.int64)) * PERIOD_NS
    f.on_imu_batch(t, np.zeros((n, 3)), np.tile(G, (n, 1)))
    te = f.t_ns
    res = f.on_speed(SpeedMeasurement(te - cfg.window_ns, te, 0.5, 0.01))
    assert not res.accepted
    assert res.reason == "near_zero_displacement"
    assert f.counters["speed_near_zero"] == 1
    assert np.all(np.isfinite(f.augmented_state()))
    assert np.all(np.isfinite(f.covariance(full=True)))


def test_non_finite_inputs_are_rejected_and_counted() -> None:
    cfg = EkfConfig()
    t, g, a = _walk_inputs(600, 14)
    f = InsEkf(cfg)
    f.initialize(T0_NS, np.zeros(3), [0.5, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0])
    g = g.copy()
    a = a.copy()
    g[100, 1] = np.nan
    a[200, 2] = np.inf
    g[300, 0] = -np.inf
    used = f.on_imu_batch(t[:400], g[:400], a[:400])
    assert not used[100]
    assert not used[200]
    assert not used[300]
    assert used.sum() == 397
    assert not f.on_imu(int(t[400]), [np.nan, 0.0, 0.0], G)
    assert f.on_imu(int(t[400]), g[400], a[400])
    assert not f.on_imu(int(t[400]), g[400], a[400])  # dt = 0
    assert not f.on_imu(int(t[399]), g[400], a[400])  # dt < 0
    te = f.t_ns // cfg.clone_interval_ns * cfg.clone_interval_ns
    for bad in (
        SpeedMeasurement(te - cfg.window_ns, te, np.nan, 0.01),
        SpeedMeasurement(te - cfg.window_ns, te, 1.0, np.inf),
        SpeedMeasurement(te - cfg.window_ns, te, 1.0, 0.01, np.nan, 0.01),
        SpeedMeasurement(te - cfg.window_ns, te, 1.0, 0.01, None, None, 0.1, np.nan),
    ):
        assert f.on_speed(bad).reason == "non_finite"
    assert f.on_position_fix(f.t_ns, [np.nan, 0.0, 0.0], np.eye(3)).reason == "non_finite"
    assert f.on_position_fix(f.t_ns, [0.0, 0.0, 0.0], np.full((3, 3), np.inf)).reason == "non_finite"
    assert f.on_position_fix(f.t_ns, [0.0, 0.0, 0.0], -np.eye(3)).reason == "covariance_not_positive_definite"
    c = f.counters
    assert c["rejected_non_finite"] == 4
    assert c["rejected_dt_nonpositive"] == 2
    assert c["speed_rejected_non_finite"] == 4
    assert c["fix_rejected_non_finite"] == 2
    assert c["fix_rejected_invalid"] == 1
    assert np.all(np.isfinite(f.augmented_state()))
    assert np.all(np.isfinite(f.covariance(full=True)))
    est = f.estimate()
    assert np.all(np.isfinite(est.pose_covariance))
    assert np.all(np.isfinite(est.twist_covariance))


def test_gap_is_bridged_not_integrated() -> None:
    cfg = EkfConfig(zupt_enabled=False)
    t, g, a = _walk_inputs(400, 15)
    f = InsEkf(cfg)
    f.initialize(T0_NS, np.zeros(3), [0.5, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0])
    f.on_imu_batch(t[:200], g[:200], a[:200])
    x_before = f.nominal_state()
    P_before = f.covariance()
    t_after = int(t[199]) + 700_000_000  # 0.7 s gap > max_dt_s
    assert f.on_imu(t_after, g[200], a[200])
    assert f.counters["gaps"] == 1
    assert np.array_equal(f.nominal_state()[:6], x_before[:6])  # nothing integrated across it
    grown = np.diag(f.covariance()) - np.diag(P_before)
    assert np.all(grown[0:9] > 0.0)
    assert grown[3] >= cfg.gap_velocity_sigma_mps**2 * 0.999


def test_estimate_covariances_rep103() -> None:
    cfg = EkfConfig()
    f = InsEkf(cfg)
    q = quat_from_euler_rpy(0.1, 0.2, 0.7)
    f.initialize(T0_NS, [1.0, 2.0, 3.0], [1.0, 0.5, 0.0], q)
    f.on_imu(T0_NS + PERIOD_NS, [0.0, 0.0, 0.3], quat_to_rotmat(q).T @ G)
    est = f.estimate()
    P = f.covariance()
    idx = [0, 1, 2, 6, 7, 8]
    assert np.array_equal(est.pose_covariance, P[np.ix_(idx, idx)])
    R = quat_to_rotmat(est.orientation_wxyz)
    assert np.allclose(est.velocity_body_mps, R.T @ est.velocity_nav_mps)
    assert np.allclose(est.angular_rate_body_rad_s, [0.0, 0.0, 0.3] - f.nominal_state()[13:16])
    for cov in (est.pose_covariance, est.twist_covariance):
        assert cov.shape == (6, 6)
        assert np.allclose(cov, cov.T)
        assert np.min(np.linalg.eigvalsh(cov)) > 0.0
    # twist covariance: numeric Jacobian of (v_body, w_body) w.r.t. the core error
    x = f.nominal_state()
    w_meas = np.array([0.0, 0.0, 0.3])

    def twist(xp: np.ndarray) -> np.ndarray:
        return np.concatenate([quat_to_rotmat(xp[6:10]).T @ xp[3:6], w_meas - xp[13:16]])

    J = _numeric_jacobian(twist, x, 15, 1e-6)
    white = cfg.gyro_noise_density_rad_s_rthz**2 * cfg.rate_hz
    expected = J @ P @ J.T + np.diag([0, 0, 0, white, white, white])
    assert np.allclose(est.twist_covariance, expected, rtol=1e-6, atol=1e-14)


def test_still_initialisation_from_first_still_interval() -> None:
    cfg = EkfConfig(initial_yaw_rad=0.4)
    rng = np.random.default_rng(16)
    q_true = quat_from_euler_rpy(0.2, -0.3, 1.1)
    bias = np.array([0.003, -0.002, 0.001])
    n = 150
    t = T0_NS + np.arange(n, dtype=np.int64) * PERIOD_NS
    f_b = quat_to_rotmat(q_true).T @ G
    g = bias + rng.normal(size=(n, 3)) * cfg.gyro_noise_density_rad_s_rthz * math.sqrt(100.0)
    a = f_b + rng.normal(size=(n, 3)) * 0.01
    f = InsEkf(cfg)
    n_init = round(cfg.init_still_window_s * cfg.rate_hz)
    used = f.on_imu_batch(t[: n_init - 1], g[: n_init - 1], a[: n_init - 1])
    assert used.all()
    assert not f.initialized
    assert f.on_imu(int(t[n_init - 1]), g[n_init - 1], a[n_init - 1])
    assert f.initialized
    assert f.t_ns == int(t[n_init - 1])
    assert f.counters["imu_before_init"] == n_init
    rpy = np.array([math.atan2(f_b[1], f_b[2]), math.atan2(-f_b[0], math.hypot(f_b[1], f_b[2]))])
    est_rpy = quat_to_euler_rpy(f.nominal_state()[6:10])
    assert np.allclose(est_rpy[:2], rpy, atol=2e-3)
    assert est_rpy[2] == pytest.approx(0.4, abs=1e-12)
    assert np.allclose(f.nominal_state()[13:16], bias, atol=5e-4)  # table-still: the mean is trusted
    assert np.all(f.nominal_state()[0:6] == 0.0)
    f.on_imu_batch(t[n_init:], g[n_init:], a[n_init:])
    assert f.counters["zupts"] == n - n_init  # the detector window was seeded with the still samples


def test_still_initialisation_distrusts_a_shaking_gyro() -> None:
    """In a hand the gyro mean is real rotation, not bias: it is shrunk towards the prior."""
    cfg = EkfConfig()
    n = 100
    t = T0_NS + np.arange(n, dtype=np.int64) * PERIOD_NS
    s = np.arange(n) * 0.01
    g = np.stack([0.08 * np.sin(2 * np.pi * 0.7 * s + 0.5)] * 3, axis=1)
    f = InsEkf(cfg)
    f.on_imu_batch(t, g, np.tile(G, (n, 1)))
    assert f.initialized
    assert np.max(np.abs(f.nominal_state()[13:16])) < 0.1 * np.max(np.abs(g.mean(axis=0)))
    assert np.all(np.diag(f.covariance())[12:15] > 0.5 * cfg.initial_gyro_bias_sigma_rad_s**2)


def test_reset_and_record_requires_flag() -> None:
    f = InsEkf()
    f.initialize(T0_NS, np.zeros(3), np.zeros(3), [1.0, 0.0, 0.0, 0.0])
    f.on_imu(T0_NS + PERIOD_NS, [0.0, 0.0, 0.0], G)
    f.reset()
    assert not f.initialized
    assert f.counters["resets"] == 1
    assert f.counters["imu_in"] == 0
    with pytest.raises(ConfigError):
        f.estimate()
    with pytest.raises(ConfigError):
        _ = f.record


def test_speed_modes() -> None:
    t, g, a = _walk_inputs(1200, 17)
    results = {}
    for mode in SpeedMode:
        cfg = EkfConfig(speed_mode=mode)
        f = InsEkf(cfg)
        f.initialize(T0_NS, np.zeros(3), [0.5, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0])
        f.on_imu_batch(t, g, a)
        te = f.t_ns // cfg.clone_interval_ns * cfg.clone_interval_ns
        results[mode] = (f.on_speed(SpeedMeasurement(te - cfg.window_ns, te, 0.8, 0.01)), f.counters)
    assert results[SpeedMode.CNN][0].accepted
    for mode in (SpeedMode.CONSTANT, SpeedMode.NONE):
        assert results[mode][0].reason == f"speed_mode_{mode.value}"
        assert results[mode][1]["speed_ignored_mode"] == 1
    assert results[SpeedMode.CONSTANT][1]["constant_speed_applied"] >= 15
    assert results[SpeedMode.NONE][1]["constant_speed_applied"] == 0
    assert results[SpeedMode.CNN][1]["constant_speed_applied"] == 0


# --------------------------------------------------------------------------------------------------
# Configuration and helpers


def test_chi2_quantile_known_values() -> None:
    assert chi2_quantile(0.95, 1) == pytest.approx(3.841458820694124, rel=1e-10)
    assert chi2_quantile(0.95, 3) == pytest.approx(7.814727903251178, rel=1e-10)
    # references from mpmath (regularised incomplete gamma, 30 digits)
    assert chi2_quantile(0.9999, 3) == pytest.approx(21.1075134661604439, rel=1e-11)
    assert chi2_quantile(0.99, 10) == pytest.approx(23.209251158954356, rel=1e-10)
    assert chi2_quantile(0.025, 216) == pytest.approx(177.188986617567400, rel=1e-11)
    assert chi2_quantile(0.975, 216) == pytest.approx(258.597094561808701, rel=1e-11)
    assert chi2_quantile(1.0, 2) == math.inf


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("speed_mode", "fast"),
        ("window_s", 2.005),
        ("clone_interval_s", 0.7),
        ("gravity_mps2", 1.0),
        ("gating_probability", 0.0),
        ("zupt_sigma_mps", -1.0),
        ("accel_noise_density_mps2_rthz", math.nan),
        ("max_pending", 0),
        ("zupt_enabled", 1),
        ("velocity_sigma_min_mps", 1e3),
        ("max_dt_s", 0.001),
    ],
)
def test_config_validation(field: str, value: Any) -> None:
    changes: dict[str, Any] = {field: value}
    with pytest.raises(ConfigError, match=field):
        dataclasses.replace(EkfConfig(), **changes)


def test_config_accepts_mode_strings_and_layout() -> None:
    cfg = EkfConfig(speed_mode="constant")  # type: ignore[arg-type]  # strings come from YAML / ROS
    assert cfg.speed_mode is SpeedMode.CONSTANT
    assert cfg.max_clones == 11
    assert cfg.window_ns == 2_000_000_000
    assert cfg.clone_interval_ns == 500_000_000
    with pytest.raises(ConfigError):
        InsEkf().initialize(T0_NS, [0, 0], [0, 0, 0], [1, 0, 0, 0])


def _corrupted_velocity_run(recovery_count: int, delay_ns: int) -> tuple[InsEkf, list[MeasurementResult]]:
    """Truth: 1 m/s along x, level, no rotation (IMU reads gravity only). The filter starts at 1.6 m/s
    with a 3 cm/s velocity sigma and an exact, noise-free attitude and bias model, so every true speed
    (1 m/s, sigma 0.1) is outside its gate (NIS ~33 > 15.1) and stays there without recovery. Every
    run gets the same speeds, delivered ``delay_ns`` late."""
    cfg = EkfConfig(
        zupt_enabled=False,
        gate_recovery_count=recovery_count,
        gyro_noise_density_rad_s_rthz=0.0,
        gyro_bias_rw_rad_s2_rthz=0.0,
        accel_bias_rw_mps2_s_rthz=0.0,
    )
    f = InsEkf(cfg)
    p0 = np.diag([1e-4] * 3 + [1e-3] * 3 + [1e-12] * 3 + [1e-12] * 3 + [1e-14] * 3)
    f.initialize(T0_NS, np.zeros(3), [1.6, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0], covariance=p0)
    n = 2400
    t = T0_NS + (1 + np.arange(n, dtype=np.int64)) * PERIOD_NS
    g = np.zeros((n, 3))
    a = np.tile(G, (n, 1))
    speeds = [m for m in _speeds_for(t, cfg) if m.t_end_ns + 1_300_000_000 <= t[-1]]  # any delay used
    queue = [(m.t_end_ns + delay_ns, SpeedMeasurement(m.t_start_ns, m.t_end_ns, 1.0, 0.01)) for m in speeds]
    results: list[MeasurementResult] = []
    q = 0
    for i in range(0, n, 25):
        f.on_imu_batch(t[i : i + 25], g[i : i + 25], a[i : i + 25])
        while q < len(queue) and queue[q][0] <= f.t_ns:
            results.append(f.on_speed(queue[q][1]))
            q += 1
    return f, results


def test_gate_recovery_pulls_a_corrupted_velocity_back() -> None:
    f_off, r_off = _corrupted_velocity_run(0, 0)
    assert len(r_off) > 30
    assert all(r.reason == "rejected_gate" for r in r_off)  # classic gate-induced divergence
    assert f_off.counters["speed_gate_recoveries"] == 0
    assert abs(f_off.nominal_state()[3] - 1.6) < 1e-3  # never corrected

    f_on, r_on = _corrupted_velocity_run(4, 0)
    gate = chi2_quantile(f_on.config.gating_probability, 1)
    forced = [k for k, r in enumerate(r_on) if r.accepted and r.nis > gate]
    assert forced[:3] == [4, 9, 14]  # every fifth speed after four rejections is forced in
    assert all(not r_on[k].accepted for k in range(forced[-1]) if k not in forced)
    assert f_on.counters["speed_gate_recoveries"] == len(forced)
    assert 3 <= len(forced) <= 8
    nis_forced = [r_on[k].nis for k in forced]
    assert all(b < a for a, b in itertools.pairwise(nis_forced))
    assert all(r.accepted for r in r_on[forced[-1] :])  # then back inside the gate for good
    assert abs(f_on.nominal_state()[3] - 1.0) < 0.25  # 0.18 at 24 s, converging (off: 0.6)

    # the rejection run is filter state: late delivery (rollback + replay) gives the on-time result
    f_late, r_late = _corrupted_velocity_run(4, 1_300_000_000)
    assert f_late.counters["rollbacks"] > 10
    assert [r.reason for r in r_late] == [r.reason for r in r_on]
    assert np.max(np.abs(f_late.augmented_state() - f_on.augmented_state())) <= 1e-6
    assert np.max(np.abs(f_late.covariance(full=True) - f_on.covariance(full=True))) <= 1e-6
    timeline = list(COUNTER_NAMES)
    assert {k: f_on.counters[k] for k in timeline} == {k: f_late.counters[k] for k in timeline}


@pytest.mark.parametrize("bad", [-1, 1.5, True, "4"])
def test_gate_recovery_count_is_validated(bad: object) -> None:
    with pytest.raises(ConfigError, match="gate_recovery_count"):
        EkfConfig(gate_recovery_count=bad)  # type: ignore[arg-type]


def test_a_constant_argument_does_not_compile_a_second_copy_of_the_callee() -> None:
    """``kernel_math.jit``'s dispatchers type calls from other kernels with unliteraled arguments, so a
    kernel passing a constant (``KIND_CONSTANT``, a component count) to another shares the compiled
    copy a Python caller uses instead of compiling a ``Literal``-typed second one (that doubled a fresh
    install's first compile). Built here without numba's cache, so both versions always compile."""
    from numba import njit
    from numba.core import types
    from numba.core.registry import CPUDispatcher

    from deep_speed_ins.ekf import kernels

    def scale(x: float, k: int) -> float:
        return x * k

    plain_callee: Any = njit(scale)  # numba's default typing
    callee = kernel_math.unliteraled(njit(scale))

    def calls(callee: Any) -> Any:
        return njit(lambda x: callee(x, 3) + callee(x, 4))

    assert calls(plain_callee)(2.0) == calls(callee)(2.0) == 14.0
    assert callee(2.0, 5) == 10.0
    assert any(
        isinstance(a, types.Literal) for sig in plain_callee.signatures for a in sig
    )  # numba's default
    assert [str(sig) for sig in callee.signatures] == ["(float64, int64)"]
    every = [
        d
        for module in (kernel_math, kernels, update_kernels)
        for d in vars(module).values()
        if isinstance(d, CPUDispatcher)
    ]
    assert len(every) >= 40
    assert all("get_call_template" in vars(d) for d in every)  # every kernel is built by jit
