"""Gait statistics: known synthetic signals are recovered; simulated stairs differ from walking as real
ones do; the committed simulator defaults stay within the real inter-quartile ranges (shared data)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import shared_data_dir
from numpy.typing import NDArray

from deep_speed_ins.errors import ConfigError
from deep_speed_ins.geometry import rotmat_exp
from deep_speed_ins.sim.gait_stats import (
    STATISTIC_NAMES,
    Quartiles,
    frame_windows,
    mode_statistics,
    pure_window_mask,
    window_statistics,
)
from deep_speed_ins.sim.simulator import ImuNoiseConfig, SimConfig, simulate

RATE_HZ = 100.0
N = 200
G = 9.81


def _window(
    step_hz: float,
    vertical_amp: float,
    *,
    harmonic_amp: float = 0.0,
    horizontal_amp: float = 0.0,
    horizontal_hz: float = 1.0,
    rotation: NDArray[np.float64] | None = None,
    gyro: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> NDArray[np.float64]:
    """One (N, 6) window: vertical ``A cos + A2 cos(2x)`` at ``step_hz``, horizontal sinusoid on x."""
    t = np.arange(1, N + 1) / RATE_HZ
    phase = 2.0 * math.pi * step_hz * t
    f_nav = np.zeros((N, 3))
    f_nav[:, 2] = G + vertical_amp * np.cos(phase) + harmonic_amp * np.cos(2.0 * phase)
    f_nav[:, 0] = horizontal_amp * np.sin(2.0 * math.pi * horizontal_hz * t)
    r = np.eye(3) if rotation is None else rotation
    out = np.zeros((N, 6))
    out[:, :3] = np.asarray(gyro) @ r
    out[:, 3:] = f_nav @ r  # body = R^T nav for each row
    return out


def _random_rotation(seed: int) -> NDArray[np.float64]:
    rng = np.random.default_rng(seed)
    return np.asarray(rotmat_exp(rng.normal(size=3)), dtype=np.float64)


@pytest.mark.parametrize("step_hz", [1.55, 1.8, 2.05, 2.4])
def test_step_frequency_is_recovered(step_hz: float) -> None:
    w = _window(step_hz, 1.2, harmonic_amp=0.2, rotation=_random_rotation(1))[None]
    stats = window_statistics(w, RATE_HZ)
    assert stats.step_frequency_hz[0] == pytest.approx(step_hz, abs=0.02)


def test_amplitudes_percentiles_and_gyro_of_a_sinusoid() -> None:
    amp = 1.3
    w = _window(2.0, amp, gyro=(0.3, -0.4, 0.0))[None]  # 4 whole cycles in the window
    s = window_statistics(w, RATE_HZ)
    assert s.accel_norm_rms_mps2[0] == pytest.approx(amp / math.sqrt(2.0), rel=0.01)
    assert s.vertical_accel_rms_mps2[0] == pytest.approx(amp / math.sqrt(2.0), rel=0.01)
    assert s.accel_norm_p95_mps2[0] == pytest.approx(amp * math.sin(0.45 * math.pi), rel=0.02)
    assert s.accel_norm_p05_mps2[0] == pytest.approx(-amp * math.sin(0.45 * math.pi), rel=0.02)
    assert s.horizontal_accel_rms_mps2[0] == pytest.approx(0.0, abs=1e-9)
    assert s.gyro_rms_rad_s[0] == pytest.approx(0.5, rel=1e-9)
    assert s.harmonic_ratio[0] < 0.02
    assert 0.9 < s.step_power_fraction[0] < 0.95  # a pure tone; the Hann main lobe is wider than the band
    noisy = w.copy()
    noisy[0, :, 5] += np.random.default_rng(0).normal(0.0, 1.0, N)
    assert window_statistics(noisy, RATE_HZ).step_power_fraction[0] < s.step_power_fraction[0] - 0.05
    assert math.isnan(s.horizontal_speed_mps[0])


def test_harmonic_ratio_and_impact_skew() -> None:
    w = _window(2.0, 1.0, harmonic_amp=0.3)[None]
    s = window_statistics(w, RATE_HZ)
    assert s.harmonic_ratio[0] == pytest.approx(0.3, abs=0.02)
    # In-phase second harmonic: sharp positive peaks, flat troughs.
    assert s.accel_norm_p95_mps2[0] > 1.1
    assert s.accel_norm_p05_mps2[0] > -0.8


def test_vertical_and_horizontal_split_is_invariant_to_the_holding() -> None:
    vert, horiz = 1.0, 0.8
    base = window_statistics(_window(1.5, vert, harmonic_amp=0.1, horizontal_amp=horiz)[None], RATE_HZ)
    assert base.vertical_accel_rms_mps2[0] == pytest.approx(math.hypot(vert, 0.1) / math.sqrt(2.0), rel=0.01)
    assert base.horizontal_accel_rms_mps2[0] == pytest.approx(horiz / math.sqrt(2.0), rel=0.01)
    assert base.vertical_horizontal_ratio[0] == pytest.approx(
        base.vertical_accel_rms_mps2[0] / base.horizontal_accel_rms_mps2[0], rel=1e-12
    )
    rotated = np.stack(
        [
            _window(1.5, vert, harmonic_amp=0.1, horizontal_amp=horiz, rotation=_random_rotation(s))
            for s in range(5)
        ]
    )
    s = window_statistics(rotated, RATE_HZ)
    for name in STATISTIC_NAMES:
        a, b = getattr(s, name), getattr(base, name)
        np.testing.assert_allclose(a, np.full(5, b[0]), rtol=1e-9, atol=1e-9, err_msg=name)


def test_mode_statistics_quartiles_and_frames() -> None:
    rng = np.random.default_rng(3)
    amps = rng.uniform(0.5, 1.5, 40)
    windows = np.stack([_window(1.8, a) for a in amps])
    modes = np.array(["walking"] * 30 + ["stairs"] * 10)
    h = np.linspace(0.0, 1.0, 40)
    s = window_statistics(windows, RATE_HZ, h, 0.1 * h)
    per_mode = mode_statistics(s, modes, only=["walking", "stairs", "elevator"])
    walk = per_mode["walking"]
    assert walk.n_windows == 30
    q = walk.horizontal_speed_mps
    np.testing.assert_allclose([q.q25, q.median, q.q75], np.percentile(h[:30], [25, 50, 75]))
    assert walk.get("accel_norm_rms_mps2").median == pytest.approx(
        np.median(amps[:30]) / math.sqrt(2), rel=0.01
    )
    assert per_mode["elevator"].n_windows == 0
    assert math.isnan(per_mode["elevator"].step_frequency_hz.median)
    assert set(walk.as_dict()) == {"mode", "n_windows", *STATISTIC_NAMES}
    assert Quartiles(1.0, 0.5, 2.0).contains(1.9)
    assert not Quartiles(1.0, 0.5, 2.0).contains(2.1)
    # A stream with modes 0 (250 samples) then 1 (300): only single-mode windows are cut.
    stream = np.concatenate([_window(1.8, 1.0)] * 3)[:550]
    mode = np.array([0] * 250 + [1] * 300)
    w, ends, labels = frame_windows(stream[:, :3], stream[:, 3:], mode, 200, 50)
    assert w.shape[1:] == (200, 6)
    for e, lab in zip(ends, labels, strict=True):
        assert np.all(mode[e - 199 : e + 1] == lab)
    assert ends.tolist() == [199, 249, 449, 499, 549]


def test_pure_window_mask_needs_the_same_mode_at_start_middle_and_end() -> None:
    t = np.arange(10, dtype=np.int64) * 500_000_000 + 2_000_000_000  # hop 0.5 s, window 2 s
    seq = np.array(["a"] * 10)
    mode = np.array(["walking"] * 6 + ["stairs"] * 4)
    pure = pure_window_mask(t, seq, mode, 2_000_000_000)
    # Neighbours 2 hops either side must exist and match.
    assert pure.tolist() == [False, False, True, True, False, False, False, False, False, False]
    with pytest.raises(ConfigError):
        pure_window_mask(t, seq, mode, 3)


def test_bad_input_is_refused_with_one_line() -> None:
    with pytest.raises(ConfigError, match="windows must be"):
        window_statistics(np.zeros((2, 200, 5)), RATE_HZ)
    w = np.zeros((1, 200, 6))
    w[0, 3, 4] = np.nan
    with pytest.raises(ConfigError, match="non-finite"):
        window_statistics(w, RATE_HZ)
    with pytest.raises(ConfigError, match="rate_hz"):
        window_statistics(np.zeros((1, 200, 6)), 5.0)
    with pytest.raises(ConfigError, match="horizontal_speed_mps"):
        window_statistics(np.zeros((2, 200, 6)), RATE_HZ, np.zeros(3))


def test_simulated_stairs_differ_from_walking_as_real_ones_do() -> None:
    from deep_speed_ins.commands.fit_simulator import measure_simulated

    sim = measure_simulated(SimConfig())
    walk, stairs = sim["walking"], sim["stairs"]
    assert walk.n_windows > 100
    assert stairs.n_windows > 50
    # Real (docs/SIMULATOR.md): stairs are slower horizontally, climb, and move the phone more
    # vertically and less horizontally, with more harmonic (impact) content, at a similar cadence.
    assert stairs.horizontal_speed_mps.median < 0.7 * walk.horizontal_speed_mps.median
    assert stairs.vertical_speed_mps.median > 0.15 > walk.vertical_speed_mps.median
    assert stairs.accel_norm_rms_mps2.median > walk.accel_norm_rms_mps2.median
    assert stairs.vertical_horizontal_ratio.median > walk.vertical_horizontal_ratio.median
    assert stairs.harmonic_ratio.median > walk.harmonic_ratio.median
    assert stairs.horizontal_accel_rms_mps2.median < walk.horizontal_accel_rms_mps2.median
    assert abs(stairs.step_frequency_hz.median - walk.step_frequency_hz.median) < 0.15


def test_noiseless_and_noisy_simulated_walks_give_the_configured_cadence() -> None:
    cfg = SimConfig()
    for noise in (ImuNoiseConfig(), ImuNoiseConfig.noiseless()):
        rec = simulate("walk", 30.0, seed=4, config=SimConfig(noise=noise))
        w, _, _ = frame_windows(
            rec.gyro_rad_s[:2900], rec.accel_mps2[:2900], rec.mode[rec.imu_truth_index][:2900], 200, 50
        )
        s = window_statistics(w[-20:], rec.imu_rate_hz)
        assert np.median(s.step_frequency_hz) == pytest.approx(cfg.step_hz, abs=0.02)


CHECKED_STATISTICS = (
    "step_frequency_hz",
    "accel_norm_rms_mps2",
    "accel_norm_p05_mps2",
    "accel_norm_p95_mps2",
    "gyro_rms_rad_s",
    "vertical_accel_rms_mps2",
    "horizontal_accel_rms_mps2",
    "vertical_horizontal_ratio",
    "harmonic_ratio",
    "horizontal_speed_mps",
    "vertical_speed_mps",
)


@pytest.mark.shared_data
def test_committed_simulator_defaults_stay_within_the_real_iqrs() -> None:
    from deep_speed_ins.commands.fit_simulator import FIT_MODES, measure_real, measure_simulated

    real, _, _ = measure_real(shared_data_dir())
    sim = measure_simulated(SimConfig())
    outside = []
    for mode in FIT_MODES:
        assert real[mode].n_windows > 200
        for name in CHECKED_STATISTICS:
            r, s = real[mode].get(name), sim[mode].get(name).median
            if not r.contains(s):
                outside.append(f"{mode}.{name}: sim {s:.3f} not in real [{r.q25:.3f}, {r.q75:.3f}]")
    assert not outside, "; ".join(outside)


def test_fit_tools_nelder_mead_cadence_line_and_command() -> None:
    from deep_speed_ins.cli import build_parser, main
    from deep_speed_ins.commands.fit_simulator import fit_cadence, nelder_mead

    target = np.array([0.3, 0.7, 0.55])
    x, value, evals = nelder_mead(
        lambda z: float(np.sum((z - target) ** 2 * [1.0, 4.0, 9.0])),
        np.array([0.5, 0.5, 0.5]),
        max_evals=400,
        tol=1e-12,
    )
    np.testing.assert_allclose(x, target, atol=1e-3)
    assert value < 1e-5
    assert evals <= 400
    rng = np.random.default_rng(5)
    v = rng.uniform(0.7, 1.5, 500)
    intercept, slope = fit_cadence(v, 1.1 + 0.6 * v + rng.normal(0.0, 0.02, 500))
    assert intercept == pytest.approx(1.1, abs=0.03)
    assert slope == pytest.approx(0.6, abs=0.03)
    args = build_parser().parse_args(["fit-simulator", "--data", "/nonexistent"])
    assert args.command == "fit-simulator"
    assert main(["fit-simulator", "--data", "/nonexistent/data"]) == 2
