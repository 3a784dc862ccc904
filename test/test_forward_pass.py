"""The evaluation's forward filter (:mod:`deep_speed_ins.evaluation.forward`): the fix-point experiment's
forward pass runs through the odometry pipeline of replay and ``ekf_node`` and gives, bit for bit, what
the filter driven sample by sample under its ordering rule gives (``support.forward_reference``)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from support.forward_reference import reference_forward_pass

from deep_speed_ins.ekf.config import EkfConfig, SpeedMode
from deep_speed_ins.ekf.records import SpeedMeasurement
from deep_speed_ins.evaluation.forward import FIX, SPEED, TimedInput, forward_pass, input_order
from deep_speed_ins.sim.simulator import ImuNoiseConfig, SimConfig, SimRecording, simulate


@pytest.fixture(scope="module")
def stops() -> SimRecording:
    noise = dataclasses.replace(ImuNoiseConfig(), stamp_jitter_s=0.0, dropout_probability=0.0)
    return simulate("walk_stops", 25.0, seed=3, config=SimConfig(noise=noise))


def _speeds(rec: SimRecording, cfg: EkfConfig, t: np.ndarray) -> list[SpeedMeasurement]:
    rng = np.random.default_rng(0)
    ends = np.arange(int(t[0]) + cfg.window_ns, int(t[-1]) + 1, cfg.clone_interval_ns)
    s = np.maximum(rec.window_speed_mps(ends, cfg.window_s) + 0.1 * rng.normal(size=ends.shape[0]), 0.0)
    return [
        SpeedMeasurement(int(te) - cfg.window_ns, int(te), float(v), 0.01)
        for te, v in zip(ends, s, strict=True)
    ]


def test_input_order_is_time_then_fixes_then_given_order() -> None:
    m = [
        SpeedMeasurement(0, 20, 1.0, 0.1),
        SpeedMeasurement(-10, 10, 1.0, 0.1),
        SpeedMeasurement(0, 20, 2.0, 0.1),
    ]
    assert input_order(m, [20, 5]) == [
        TimedInput(5, FIX, 1),
        TimedInput(10, SPEED, 1),
        TimedInput(20, FIX, 0),
        TimedInput(20, SPEED, 0),
        TimedInput(20, SPEED, 2),
    ]


@pytest.mark.parametrize(
    ("mode", "initial", "gap", "off_grid_fixes"),
    [
        ("cnn", True, False, False),
        ("cnn", False, True, True),  # still initialisation (inputs before it dropped), a gap, late fixes
        ("constant", True, True, False),
        ("none", False, False, True),
    ],
)
def test_forward_pass_equals_the_filter_driven_on_time(
    stops: SimRecording, mode: str, initial: bool, gap: bool, off_grid_fixes: bool
) -> None:
    keep = np.ones(stops.imu_t_ns.shape[0], dtype=bool)
    if gap:
        keep[1200:1240] = False  # 0.4 s without samples; speeds end inside it
    t, g, a = stops.imu_t_ns[keep], stops.gyro_rad_s[keep], stops.accel_mps2[keep]
    truth = stops.position_m[stops.imu_truth_index[keep]]
    cfg = EkfConfig(speed_mode=SpeedMode(mode), gate_fix=False)
    fix_idx = np.arange(0, t.shape[0], 600)
    ft = t[fix_idx] + (3_000_000 if off_grid_fixes else 0)
    cov = np.eye(3) * 0.01
    k0 = stops.imu_truth_index[0]
    start = (
        (stops.position_m[k0], stops.velocity_mps[k0], stops.orientation_wxyz[k0], None) if initial else None
    )
    speeds = _speeds(stops, cfg, t)
    fw = forward_pass(t, g, a, speeds, ft, truth[fix_idx], cfg, cov, start)
    record, still, fix_steps = reference_forward_pass(t, g, a, speeds, ft, truth[fix_idx], cfg, cov, start)
    assert len(fw.record) == len(record) > 0
    assert np.array_equal(fw.record.t_ns, record.t_ns)
    assert np.array_equal(fw.record.x_prior, record.x_prior)
    assert np.array_equal(fw.record.x_post, record.x_post)
    for k in range(0, len(record), 37):
        assert np.array_equal(fw.record.posterior_covariance(k), record.posterior_covariance(k))
        assert np.array_equal(fw.record.prior_covariance(k), record.prior_covariance(k))
        assert np.array_equal(fw.record.transition(k), record.transition(k))
    assert np.array_equal(fw.still, still)
    assert still.any()
    assert [f[0] for f in fw.fixes] == fix_steps
    assert len(fix_steps) == fix_idx.shape[0] - (0 if initial else 1)
    rows = np.searchsorted(t, record.t_ns)
    assert np.array_equal(fw.imu, np.concatenate([g[rows], a[rows]], axis=1))
    assert len(fw.speeds) == (len(speeds) if mode == "cnn" else 0)
