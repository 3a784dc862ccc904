"""The filter keeps what speeds cannot observe unobserved (observability-constrained EKF).

A rotation of the whole navigation solution about the vertical changes no IMU sample, window speed or
ZUPT, so a filter fed only those must not gain yaw information (``ekf_kernels.nullspace_init``,
``_oc_transition``). These tests check the kernel's nullspace against its analytic form, that the
constraint changes nothing when no measurement moves the estimate, and the outcome that matters: the
yaw NEES against the simulator's truth, with the constraint (the default) and without it.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from deep_speed_ins.ekf.config import EkfConfig, SpeedMode
from deep_speed_ins.ekf.filter import InsEkf
from deep_speed_ins.ekf.layout import ErrorState
from deep_speed_ins.ekf.records import SpeedMeasurement
from deep_speed_ins.evaluation.consistency import StudyConfig, run_study
from deep_speed_ins.geometry import quat_conj, quat_log, quat_mul, quat_to_euler_rpy
from deep_speed_ins.sim.simulator import ImuNoiseConfig, SimConfig, SimRecording, simulate


@pytest.fixture(scope="module")
def walk() -> SimRecording:
    noise = dataclasses.replace(ImuNoiseConfig(), stamp_jitter_s=0.0, dropout_probability=0.0)
    return simulate("walk_turns", 60.0, seed=11, config=SimConfig(noise=noise))


def _analytic_nullspace(f: InsEkf) -> np.ndarray:
    """``N`` at the filter's current estimate, over the core and every clone (the reference)."""
    x = f.augmented_state()
    k = (x.shape[0] - 16) // 3
    n = np.zeros(15 + 3 * k)
    n[0:2] = [-x[1], x[0]]
    n[3:5] = [-x[4], x[3]]
    n[8] = 1.0
    for j in range(k):
        c = x[16 + 3 * j : 19 + 3 * j]
        n[15 + 3 * j : 17 + 3 * j] = [-c[1], c[0]]
    return n


def _yaw_nees(observability_constrained: bool) -> list[float]:
    """Time-mean yaw NEES of five 120 s walks with turns, exact window speeds (sigma 0.1), the
    product's still initialisation (:mod:`deep_speed_ins.evaluation.consistency`)."""
    cfg = StudyConfig(
        scenarios=("walk_turns",),
        seeds=tuple(range(5)),
        speeds=("exact",),
        ekf=EkfConfig(observability_constrained=observability_constrained),
        workers=1,
    )
    return [r.nees_yaw for r in run_study(cfg)]


def test_observability_constraint_makes_the_yaw_covariance_honest() -> None:
    """Plain EKF (the default): mean yaw NEES 422 over these walks (measured; 1 is consistent), because
    speeds seem to observe yaw. Constrained (``observability_constrained``, opt-in: docs/FILTER.md says
    why it is not the default): 35. It must stay far below the plain filter's and within a bound that a
    regression to the plain behaviour breaks."""
    constrained = _yaw_nees(True)
    plain = _yaw_nees(False)
    print("yaw NEES constrained", [round(x, 1) for x in constrained], "plain", [round(x, 1) for x in plain])
    assert float(np.mean(constrained)) < 0.25 * float(np.mean(plain))
    assert float(np.mean(constrained)) < 60.0
    assert float(np.median(constrained)) < 45.0


@pytest.mark.xfail(
    strict=True,
    raises=AssertionError,
    reason="known (docs/FILTER.md): the constrained filter is still overconfident in yaw on some walks "
    "(yaw NEES 38-83 on three of these five); a consistent one averages 1",
)
def test_yaw_nees_is_consistent() -> None:
    assert max(_yaw_nees(True)) < 5.0


def test_the_kernel_nullspace_is_the_analytic_one_at_the_prior(walk: SimRecording) -> None:
    """The stored ``N`` (:meth:`InsEkf.yaw_nullspace`) is the analytic nullspace of the state the last
    propagation produced; after pure propagation (no update) the estimate is that state."""
    cfg = EkfConfig(speed_mode=SpeedMode.NONE, zupt_enabled=False, observability_constrained=True)
    f = InsEkf(cfg)
    t, g, a = walk.imu_t_ns, walk.gyro_rad_s, walk.accel_mps2
    f.initialize(int(t[0]), walk.position_m[0], walk.velocity_mps[0], walk.orientation_wxyz[0])
    f.on_imu_batch(t[1:777], g[1:777], a[1:777])
    stored = f.yaw_nullspace()
    assert stored.shape == (ErrorState.SIZE + 3 * f.clone_times_ns().shape[0],)
    np.testing.assert_allclose(stored, _analytic_nullspace(f), rtol=0, atol=1e-9)


def test_without_updates_the_constraint_changes_nothing(walk: SimRecording) -> None:
    """With no measurement the estimate never jumps, so ``F N_old = N_new`` and the constrained
    transition is the plain one: the covariances agree to round-off."""
    cfgs = [
        EkfConfig(speed_mode=SpeedMode.NONE, zupt_enabled=False, observability_constrained=oc)
        for oc in (True, False)
    ]
    out = []
    for cfg in cfgs:
        f = InsEkf(cfg)
        t, g, a = walk.imu_t_ns, walk.gyro_rad_s, walk.accel_mps2
        f.initialize(int(t[0]), walk.position_m[0], walk.velocity_mps[0], walk.orientation_wxyz[0])
        f.on_imu_batch(t[1:3000], g[1:3000], a[1:3000])
        out.append(f.covariance(full=True))
    scale = float(np.max(np.abs(out[1])))
    np.testing.assert_allclose(out[0], out[1], rtol=0, atol=1e-9 * scale)


def _noiseless_turns_heading(observability_constrained: bool) -> tuple[float, float, float]:
    """The easiest case (the set-up of test_ekf_sim's turn test): noiseless IMU, heading from the truth,
    true window speeds + N(0, 0.1^2). Final yaw error (rad), horizontal error (m), walked distance (m)."""
    rec = simulate("walk_turns", 60.0, seed=41, config=SimConfig(noise=ImuNoiseConfig.noiseless()))
    yaw0 = float(quat_to_euler_rpy(rec.orientation_wxyz[100])[2])
    cfg = EkfConfig(initial_yaw_rad=yaw0, observability_constrained=observability_constrained)
    f = InsEkf(cfg)
    t = rec.imu_t_ns
    hop, win = cfg.clone_interval_ns, cfg.window_ns
    rng = np.random.default_rng(4)
    i = 0
    for te in range((int(t[0]) // hop + 1) * hop, int(t[-1]) + 1, hop):
        j = int(np.searchsorted(t, te, side="right"))
        f.on_imu_batch(t[i:j], rec.gyro_rad_s[i:j], rec.accel_mps2[i:j])
        i = j
        if f.initialized and te - win >= t[0]:
            s = float(rec.window_speed_mps(te, cfg.window_s)[0]) + rng.normal() * 0.1
            f.on_speed(SpeedMeasurement(te - win, te, max(s, 0.0), 0.01))
    kt = int(np.searchsorted(rec.truth_t_ns, f.t_ns))
    x = f.nominal_state()
    yaw_err = float(quat_log(quat_mul(rec.orientation_wxyz[kt], quat_conj(x[6:10])))[2])
    return yaw_err, float(np.linalg.norm(x[0:2] - rec.position_m[kt, :2])), rec.walked_distance_m()


def test_the_constraint_keeps_the_heading_in_the_easiest_case() -> None:
    """Measured: yaw error 0.018 rad and 3.5 m of 65 m with the constraint; without it the speed updates
    turn the heading by 0.385 rad (7.3 m) while the gyro alone would keep it within 0.03 rad."""
    yaw_err, horizontal_m, walked_m = _noiseless_turns_heading(True)
    assert abs(yaw_err) < 0.05
    assert horizontal_m < 0.08 * walked_m


@pytest.mark.xfail(
    strict=True,
    raises=AssertionError,
    reason="known (docs/FILTER.md): the default, unconstrained filter's speed updates turn the heading "
    "by 0.385 rad on this noiseless walk; the constraint that fixes it is opt-in",
)
def test_the_default_filter_keeps_the_heading_in_the_easiest_case() -> None:
    yaw_err, _, _ = _noiseless_turns_heading(False)
    assert abs(yaw_err) < 0.05
