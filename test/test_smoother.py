"""RTS smoother over the recorded forward pass, and the fix-point experiment."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from deep_speed_ins.ekf import EkfConfig, ForwardRecord, InsEkf, SpeedMeasurement, SpeedMode
from deep_speed_ins.errors import ConfigError
from deep_speed_ins.simulator import ImuNoiseConfig, SimConfig, SimRecording, simulate
from deep_speed_ins.smoother import reconstruct_path, rts_smooth

FIX_EVERY_S = 17.0


@pytest.fixture(scope="module")
def walk() -> SimRecording:
    noise = dataclasses.replace(ImuNoiseConfig(), stamp_jitter_s=0.0, dropout_probability=0.0)
    return simulate("walk_turns", 60.0, seed=3, config=SimConfig(noise=noise))


def _speeds(rec: SimRecording, cfg: EkfConfig, seed: int) -> list[SpeedMeasurement]:
    rng = np.random.default_rng(seed)
    t = rec.imu_t_ns
    ends = np.arange(int(t[0]) + cfg.window_ns, int(t[-1]), cfg.clone_interval_ns)
    speed = np.maximum(rec.window_speed_mps(ends, cfg.window_s) + 0.1 * rng.normal(size=ends.shape[0]), 0.0)
    return [
        SpeedMeasurement(int(te) - cfg.window_ns, int(te), float(s), 0.01)
        for te, s in zip(ends, speed, strict=True)
    ]


def _errors(rec: SimRecording, traj_t: np.ndarray, pos: np.ndarray) -> np.ndarray:
    k = np.searchsorted(rec.truth_t_ns, traj_t)
    return np.asarray(np.linalg.norm(pos - rec.position_m[k], axis=1))


KNOWN_OVERCONFIDENCE = (
    "known filter inconsistency (docs: README status): with the real-like gait the speed update, "
    "linearised about a displacement whose sideways and vertical uncertainty is comparable to its "
    "length, makes the filter overconfident (velocity NEES 5-18 over 10 seeds); on this walk its "
    "position sigma is 0.64 m at a fix 11.7 m off, so the smoothed path misses one fix by 0.51 m"
)


@pytest.mark.parametrize(
    "mode", ["none", pytest.param("cnn", marks=pytest.mark.xfail(strict=True, reason=KNOWN_OVERCONFIDENCE))]
)
def test_fix_point_experiment_smoother_beats_filter(walk: SimRecording, mode: str) -> None:
    """Ground-truth fixes every 17 s (Cortés et al. 2018), forward pass, RTS smoother."""
    cfg = EkfConfig(speed_mode=SpeedMode(mode))
    t = walk.imu_t_ns
    fix_idx = np.arange(0, t.shape[0], round(FIX_EVERY_S * walk.imu_rate_hz))
    tr = reconstruct_path(
        t,
        walk.gyro_rad_s,
        walk.accel_mps2,
        _speeds(walk, cfg, 0),
        t[fix_idx],
        walk.position_m[walk.imu_truth_index[fix_idx]],
        cfg,
        fix_sigma_m=0.05,
        initial_orientation_wxyz=walk.orientation_wxyz[0],
        initial_velocity_mps=walk.velocity_mps[0],
    )
    assert tr.t_ns.shape[0] == t.shape[0]
    assert np.array_equal(tr.t_ns, t)
    e_f = _errors(walk, tr.t_ns, tr.filtered_position_m)
    e_s = _errors(walk, tr.t_ns, tr.position_m)
    rmse_f, rmse_s = float(np.sqrt(np.mean(e_f**2))), float(np.sqrt(np.mean(e_s**2)))
    print(
        f"{mode}: filtered RMSE {rmse_f:.2f} m (max {e_f.max():.2f}), "
        f"smoothed {rmse_s:.2f} m (max {e_s.max():.2f})"
    )
    assert rmse_s < 0.6 * rmse_f
    assert np.all(e_s[fix_idx] < 0.3)
    assert e_s[-1] == pytest.approx(e_f[-1], abs=1e-12)  # the last step is the filter's
    tr_f = np.array([np.trace(c[:3, :3]) for c in tr.covariance])
    assert np.all(tr_f > 0.0)
    if mode == "none":
        assert rmse_s < 0.25 * rmse_f
        assert rmse_s < 1.5


def test_smoothed_covariance_never_exceeds_filtered(walk: SimRecording) -> None:
    cfg = EkfConfig(speed_mode=SpeedMode.NONE)
    f = InsEkf(cfg, record=True)
    n = 2500
    f.initialize(int(walk.imu_t_ns[0]), walk.position_m[0], walk.velocity_mps[0], walk.orientation_wxyz[0])
    t = walk.imu_t_ns[1:n]
    f.on_imu_batch(t, walk.gyro_rad_s[1:n], walk.accel_mps2[1:n])
    f.on_position_fix(int(t[-1]), walk.position_m[n - 1], np.eye(3) * 0.01)
    rec = f.record
    assert len(rec) == n
    assert np.array_equal(rec.x_post[-1], f.nominal_state())
    assert np.allclose(rec.posterior_covariance(n - 1), f.covariance(), atol=1e-15)
    sm = rts_smooth(rec)
    for k in range(0, n, 97):
        d = rec.posterior_covariance(k) - sm.covariance[k]
        assert np.min(np.linalg.eigvalsh(0.5 * (d + d.T))) >= -1e-9 * np.trace(rec.posterior_covariance(k))
    # the fix at the end pulls the whole past towards the truth
    e_f = _errors(walk, sm.t_ns, sm.filtered_position_m)
    e_s = _errors(walk, sm.t_ns, sm.position_m)
    assert e_s[n // 2] < e_f[n // 2]


def test_record_survives_rollbacks(walk: SimRecording) -> None:
    """Late speeds (rollback + replay) leave the same record as speeds applied on time."""
    cfg = EkfConfig()
    t = walk.imu_t_ns[:1500]
    g, a = walk.gyro_rad_s[:1500], walk.accel_mps2[:1500]
    speeds = [m for m in _speeds(walk, cfg, 1) if m.t_end_ns + 700_000_000 <= t[-1]]

    def run(delay_ns: int) -> ForwardRecord:
        f = InsEkf(cfg, record=True)
        f.initialize(int(t[0]), walk.position_m[0], walk.velocity_mps[0], walk.orientation_wxyz[0])
        q = 0
        for i in range(1, t.shape[0]):
            f.on_imu(int(t[i]), g[i], a[i])
            while q < len(speeds) and speeds[q].t_end_ns + delay_ns <= t[i]:
                f.on_speed(speeds[q])
                q += 1
        return f.record

    on_time, late = run(0), run(700_000_000)
    assert len(on_time) == len(late) == t.shape[0]
    assert np.array_equal(on_time.x_post, late.x_post)
    assert np.array_equal(on_time.x_prior, late.x_prior)
    for k in (0, 700, 1499):
        assert np.array_equal(on_time.posterior_covariance(k), late.posterior_covariance(k))
        assert np.array_equal(on_time.transition(k), late.transition(k))


def test_empty_record_is_rejected() -> None:
    with pytest.raises(ConfigError):
        rts_smooth(ForwardRecord())
