"""The barometer's vertical speed (:mod:`deep_speed_ins.barometer`) and the speed correction
(:mod:`deep_speed_ins.speed.barometer_correction`).

Plain numbers, no ROS: a climb sampled like a phone's barometer (about 1 Hz, its pressure 1 s late), the
standard atmosphere checked at a known point, refusals counted, and the correction fitted on data made
with known coefficients."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from deep_speed_ins.barometer import DEFAULT_LAG_S, BarometerTrack, altitude_m
from deep_speed_ins.ekf.records import SpeedMeasurement
from deep_speed_ins.errors import ConfigError, DataError
from deep_speed_ins.speed.barometer_correction import BarometerCorrection

S = 1_000_000_000
P0 = 101_325.0
MINUS_0_2 = BarometerCorrection(
    (-0.2, 1.0, 0, 0, 0, 0, 0, 0), 0.1, 0.01, 0.01, 0.001, 100, 0.5, DEFAULT_LAG_S
)
"""A correction that takes 0.2 m/s off the horizontal speed of every window climbing 0.1 m/s or more."""


def _grid(sim: Any, pressure: tuple[np.ndarray, np.ndarray] | None = None) -> Any:
    """A simulated recording as the evaluation's :class:`Recording` (default ``EvalConfig``)."""
    from deep_speed_ins.evaluation.recordings import recording_from_arrays

    return recording_from_arrays(
        "sim",
        sim.imu_t_ns,
        sim.gyro_rad_s,
        sim.imu_t_ns,
        sim.accel_mps2,
        truth_t_ns=sim.truth_t_ns,
        truth_position_m=sim.position_m,
        merged=True,
        pressure=pressure,
    )


def _pressure_at(h_m: np.ndarray) -> np.ndarray:
    """The inverse of the standard atmosphere's altitude (the reference test value)."""
    return P0 * (1.0 - h_m / 44_330.0) ** 5.255


def test_the_standard_atmosphere_at_known_points() -> None:
    assert float(altitude_m(P0, P0)) == 0.0
    # ISA: 89 875 Pa at 1000 m (tables give 89 874.6); about -12 Pa per metre at sea level.
    assert float(altitude_m(89_874.6, P0)) == pytest.approx(1000.0, abs=1.0)
    assert float(altitude_m(P0 - 12.0, P0)) == pytest.approx(1.0, abs=0.02)
    h = np.array([-50.0, 0.0, 3.0, 250.0])
    np.testing.assert_allclose(altitude_m(_pressure_at(h), P0), h, atol=1e-6)


def _climb_track(rate_mps: float, lag_s: float, read_lag_s: float, period_s: float = 1.1) -> BarometerTrack:
    """A walk up at ``rate_mps`` from t = 10 s to 40 s, flat before and after, as a barometer whose
    readings are ``lag_s`` late reports it, in a track that reads them ``read_lag_s`` later."""
    track = BarometerTrack(lag_s=read_lag_s, keep_s=120.0)
    for t in np.arange(0.0, 60.0, period_s):
        true_t = t - lag_s  # the reading at t describes the altitude at t - lag
        h = rate_mps * float(np.clip(true_t - 10.0, 0.0, 30.0))
        assert track.push(round(t * S), float(_pressure_at(np.array([h]))[0]))
    return track


def test_the_vertical_speed_of_a_climb_read_with_the_lag() -> None:
    track = _climb_track(0.25, lag_s=1.0, read_lag_s=1.0)
    # Windows wholly inside the climb see its rate, up to the interpolation of the 1.1 s samples.
    for t_end in (13.2, 20.3, 38.7):
        vz = track.vertical_speed_mps(round((t_end - 2.0) * S), round(t_end * S))
        assert vz == pytest.approx(0.25, abs=0.01)
    flat = track.vertical_speed_mps(round(3.0 * S), round(5.0 * S))
    assert flat == pytest.approx(0.0, abs=1e-9)
    # The first climbing window (10-12 s): read 1 s on, the held readings (stamped 11.0 and 13.2 s)
    # describe 10.0 and 12.2 s and give the climb; read without the lag, those stamped 9.9 and 11.0 s
    # still describe the flat before it.
    at_once = _climb_track(0.25, lag_s=1.0, read_lag_s=0.0)
    assert track.vertical_speed_mps(round(10.0 * S), round(12.0 * S)) == pytest.approx(0.25, abs=0.01)
    assert at_once.vertical_speed_mps(round(10.0 * S), round(12.0 * S)) == pytest.approx(0.0, abs=1e-9)


def test_windows_the_samples_do_not_cover_get_no_speed() -> None:
    track = _climb_track(0.25, lag_s=1.0, read_lag_s=1.0)
    assert track.vertical_speed_mps(round(-2.0 * S), round(0.5 * S)) is None  # before the first sample
    assert track.vertical_speed_mps(round(62.0 * S), round(64.0 * S)) is None  # the last is 5.6 s old then
    gappy = BarometerTrack(lag_s=0.0, max_gap_s=3.0)
    for t in (0.0, 1.0, 2.0, 8.0, 9.0):
        gappy.push(round(t * S), P0)
    assert gappy.vertical_speed_mps(round(4.0 * S), round(6.0 * S)) is None  # 2 -> 8 s is a gap: 4 s old
    assert gappy.vertical_speed_mps(round(0.0 * S), round(2.0 * S)) == 0.0
    with pytest.raises(DataError, match="must end after it starts"):
        gappy.vertical_speed_mps(S, S)


def test_bad_samples_are_refused_and_counted() -> None:
    track = BarometerTrack(keep_s=10.0)
    assert track.push(0, P0)
    assert not track.push(S, math.nan)
    assert not track.push(2 * S, 1013.25)  # hPa given as Pa
    assert not track.push(3 * S, 101.325)  # kPa given as Pa
    assert not track.push(0, P0)  # a duplicate stamp
    assert not track.push(-S, P0)  # out of order
    assert track.counters == {
        "accepted": 1,
        "rejected_non_finite": 1,
        "rejected_out_of_range": 2,
        "rejected_out_of_order": 2,
    }
    for k in range(1, 40):
        track.push(k * S, P0)
    assert len(track._t) == 11  # the last keep_s = 10 s (both ends)


def _measurement(h: float, v: float) -> SpeedMeasurement:
    return SpeedMeasurement(0, 2 * S, math.hypot(h, v), 0.01, h, 0.01, v, 0.0025)


def test_the_correction_recovers_its_regression_and_leaves_level_windows_alone() -> None:
    rng = np.random.default_rng(3)
    n = 4000
    h_cnn = rng.uniform(0.3, 1.4, n)
    v_cnn = rng.uniform(0.0, 0.1, n)
    vz = rng.choice([-1.0, 1.0], n) * rng.uniform(0.0, 0.5, n)
    climb = np.abs(vz)
    true_w = np.array([0.05, 0.9, 0.2, -0.3, 0.4, -0.6, 0.5, 0.2])
    x = np.stack(
        [
            np.ones(n),
            h_cnn,
            v_cnn,
            climb,
            climb**2,
            h_cnn * climb,
            np.minimum(climb, 0.1),
            np.maximum(climb - 0.1, 0) * h_cnn,
        ],
        axis=1,
    )
    y_h = x @ true_w + rng.normal(0.0, 0.05, n)
    y_v = np.abs(climb + rng.normal(0.0, 0.03, n))
    truth = np.stack([np.hypot(y_h, y_v), y_h, y_v], axis=1)
    pred = np.stack([np.hypot(h_cnn, v_cnn), h_cnn, v_cnn], axis=1)
    vz_with_gaps = vz.copy()
    vz_with_gaps[:100] = np.nan  # windows without a barometer are left out of the fit
    corr = BarometerCorrection.fit(pred, vz_with_gaps, truth, gate_mps=0.1)
    used = np.isfinite(vz_with_gaps) & (climb >= 0.1)
    assert corr.n_fitted == int(used.sum())
    # The regressors are nearly collinear, so the function is compared, not each coefficient.
    fitted = x[used] @ np.array(corr.coefficients)
    assert float(np.sqrt(np.mean((fitted - x[used] @ true_w) ** 2))) < 0.005
    assert corr.horizontal_variance_mps2 == pytest.approx(0.05**2, rel=0.1)
    assert corr.vertical_variance_mps2 == pytest.approx(0.03**2, rel=0.15)
    # A climbing window: its vertical speed is the barometer's, the total their norm, variances no smaller.
    m = _measurement(1.1, 0.03)
    out = corr.apply(m, 0.25)
    expected_h = float(
        np.array([1, 1.1, 0.03, 0.25, 0.0625, 0.275, 0.1, 0.165]) @ np.array(corr.coefficients)
    )
    assert out.horizontal_mps == pytest.approx(expected_h)
    assert out.vertical_mps == 0.25
    assert out.speed_mps == pytest.approx(math.hypot(expected_h, 0.25))
    assert out.variance_mps2 >= m.variance_mps2
    assert out.horizontal_variance_mps2 is not None
    assert out.horizontal_variance_mps2 >= 0.01
    assert out.invalid_reason() is None
    # Level windows, windows without a barometer and windows without parts stay the same object.
    assert corr.apply(m, 0.05) is m
    assert corr.apply(m, None) is m
    bare = SpeedMeasurement(0, 2 * S, 1.0, 0.01)
    assert corr.apply(bare, 0.3) is bare


def test_the_correction_survives_its_metadata_and_refuses_a_tampered_one() -> None:
    corr = BarometerCorrection((0.1,) * 8, 0.1, 0.02, 0.03, 0.004, 500, 0.6, 1.0)
    assert BarometerCorrection.from_dict(corr.as_dict()) == corr
    bad = corr.as_dict() | {"coefficients": [0.1] * 7}
    with pytest.raises(ConfigError, match="8 finite coefficients"):
        BarometerCorrection.from_dict(bad)
    with pytest.raises(ConfigError, match="finite and > 0"):
        BarometerCorrection.from_dict(corr.as_dict() | {"gate_mps": float("nan")})
    with pytest.raises(ConfigError, match="malformed"):
        BarometerCorrection.from_dict(corr.as_dict() | {"n_fitted": "many"})
    with pytest.raises(ConfigError, match="needs the keys"):
        BarometerCorrection.from_dict({"coefficients": [0.0] * 8})
    with pytest.raises(DataError, match="climb at least"):
        BarometerCorrection.fit(np.ones((50, 3)), np.full(50, 0.3), np.ones((50, 3)))


def test_an_advio_folder_with_a_barometer_gives_every_window_its_climb(tmp_path: Path) -> None:
    from test_evaluation import write_advio_fixture

    from deep_speed_ins.data.loaders import load_advio_sequence
    from deep_speed_ins.sim.simulator import simulate

    rec = simulate("stairs", 40.0, seed=0)
    plain = write_advio_fixture(tmp_path / "plain", rec)
    assert load_advio_sequence(plain, ground_truth="arkit").barometer_vertical_mps is None
    folder = write_advio_fixture(tmp_path / "baro", rec)
    # A phone barometer: about 1 Hz, 0.1 Pa steps (ADVIO's layout: t, kPa, m), read with the package's lag.
    t_s = np.arange(rec.truth_t_ns[0] / S + 1.0, rec.truth_t_ns[-1] / S, 1.1)
    z = np.interp(t_s - DEFAULT_LAG_S, rec.truth_t_ns / S, rec.position_m[:, 2])
    pa = np.round(_pressure_at(z), 1)
    np.savetxt(
        folder / "iphone" / "barometer.csv", np.column_stack([t_s, pa / 1000.0, z]), delimiter=",", fmt="%.6f"
    )
    ws = load_advio_sequence(folder, ground_truth="arkit")
    vz = ws.barometer_vertical_mps
    assert vz is not None
    assert vz.shape == (len(ws),)
    covered = np.isfinite(vz)
    assert covered.mean() > 0.9  # all but the first windows, before the barometer's first reading
    err = np.abs(np.abs(vz[covered]) - ws.vertical_mps[covered])
    # 0.1 Pa steps, and the held readings' slope trails the window by up to a reading interval.
    assert float(np.sqrt(np.mean(err**2))) < 0.05
    assert float(np.max(ws.vertical_mps)) > 0.15  # the walk climbs
    both = ws.subset(np.arange(len(ws)) % 2 == 0)
    assert both.barometer_vertical_mps is not None
    np.testing.assert_array_equal(both.barometer_vertical_mps, vz[::2])


def test_train_fits_the_correction_out_of_fold_and_the_model_file_carries_it(tmp_path: Path) -> None:
    from deep_speed_ins.data.datasets import WindowingConfig, concat_window_sets
    from deep_speed_ins.data.loaders import load_simulation
    from deep_speed_ins.sim.simulator import simulate
    from deep_speed_ins.speed.inference import SpeedEstimator
    from deep_speed_ins.speed.training import TrainConfig
    from deep_speed_ins.speed.training_report import run_training

    win = WindowingConfig(hop_s=0.2)
    sets = [
        load_simulation(simulate(sc, 40.0, seed=k), config=win)
        for k, sc in enumerate(("stairs", "walk", "stairs", "elevator"))
    ]
    data = concat_window_sets(sets)
    rng = np.random.default_rng(0)
    # A barometer that sees the true climb to 0.03 m/s; one sequence has none.
    vz = (data.vertical_mps + rng.normal(0.0, 0.03, len(data))).astype(np.float32)
    vz[data.sequence == data.sequence_names()[1]] = np.nan
    data = replace_barometer(data, vz)
    cfg = TrainConfig(
        hyperparameters={"width": 16, "depth": 3, "hidden": 16}, epochs=2, batch_size=64, progress=False
    )
    out = tmp_path / "m.safetensors"
    results = run_training(
        data,
        out,
        cfg,
        windowing=win,
        report_dir=tmp_path / "rep",
        protocols=("lso",),
        lso_folds=2,
        paper_baseline=(),
        paper_config=cfg,
        command="test",
    )
    report = results["barometer_correction"]
    assert report["lso_windows_with_barometer"] == int(np.isfinite(vz).sum())
    assert set(report["lso_by_mode"]) >= {"stairs", "elevator"}
    for key in ("lso_rmse_before_mps", "lso_rmse_after_mps"):
        assert math.isfinite(report[key])
    meta = SpeedEstimator.load(out).metadata
    corr = BarometerCorrection.from_dict(meta["barometer_correction"])
    assert corr.n_fitted == report["n_fitted"]
    assert corr.n_fitted == int((np.abs(np.nan_to_num(vz)) >= corr.gate_mps).sum())


def replace_barometer(data: Any, vz: np.ndarray) -> Any:
    import dataclasses

    return dataclasses.replace(data, barometer_vertical_mps=vz)


def test_the_out_of_fold_report_of_the_correction() -> None:
    """``_barometer_correction`` on predictions made to order: on the climbing windows the network
    says 0.45 m/s too much horizontally and no vertical speed (the stairs' error), elsewhere it is right
    to 0.05 m/s; each fold's correction is fitted on the other fold only."""
    from deep_speed_ins.data.datasets import WindowSet
    from deep_speed_ins.speed.cross_validation import CvResult
    from deep_speed_ins.speed.predictions import Predictions
    from deep_speed_ins.speed.training import TrainConfig
    from deep_speed_ins.speed.training_report import _barometer_correction

    rng = np.random.default_rng(5)
    n = 2000
    climbing = rng.random(n) < 0.4
    y_v = np.where(climbing, rng.uniform(0.15, 0.35, n), rng.uniform(0.0, 0.03, n))
    y_h = np.where(climbing, rng.uniform(0.45, 0.75, n), rng.uniform(0.6, 1.5, n))
    y_s = np.hypot(y_h, y_v)
    h = y_h + np.where(climbing, 0.45, 0.0) + rng.normal(0.0, 0.05, n)
    v = np.where(climbing, 0.03, y_v)
    s = np.hypot(h, v)
    var = np.full(n, 0.01)
    data = WindowSet(
        windows=np.zeros((n, 200, 6), np.float32),
        speed_mps=y_s.astype(np.float32),
        horizontal_mps=y_h.astype(np.float32),
        vertical_mps=y_v.astype(np.float32),
        t_end_ns=np.arange(n, dtype=np.int64),
        sequence=np.where(np.arange(n) < n // 2, "a", "b"),
        mode=np.where(climbing, "stairs", "walking"),
        window_s=2.0,
        rate_hz=100.0,
        barometer_vertical_mps=(y_v + rng.normal(0.0, 0.03, n)).astype(np.float32),
    )
    fold = (np.arange(n) >= n // 2).astype(np.int64)
    cv = CvResult(
        "lso", "default", Predictions(s, var, h, var, v, var), fold, np.zeros(n), [1, 1], [1.0, 1.0], 0.0
    )
    out = _barometer_correction(data, cv, TrainConfig(), None)
    assert out is not None
    corr, report = out
    stairs = report["lso_by_mode"]["stairs"]
    assert stairs["rmse_before_mps"] > 0.4
    assert stairs["rmse_after_mps"] < 0.1  # what is left: the 0.05 m/s noise and the barometer's 0.03
    walking = report["lso_by_mode"]["walking"]
    # Level windows are left alone, except the few whose barometer noise passes the gate (here about
    # 1 %): those are corrected like stairs. A known cost (on ADVIO walking 0.126 -> 0.135 m/s).
    assert walking["rmse_after_mps"] < walking["rmse_before_mps"] + 0.02
    assert data.barometer_vertical_mps is not None
    assert corr.n_fitted == int((np.abs(data.barometer_vertical_mps) >= 0.1).sum())
    # Without a barometer or without parts there is nothing to fit.
    import dataclasses

    assert (
        _barometer_correction(dataclasses.replace(data, barometer_vertical_mps=None), cv, TrainConfig(), None)
        is None
    )
    bare = dataclasses.replace(cv, predictions=Predictions(s, var, None, None, None, None))
    assert _barometer_correction(data, bare, TrainConfig(), None) is None


def test_the_speed_chain_corrects_the_windows_the_barometer_shows_climbing() -> None:
    from test_replay_harness import OraclePredictor

    from deep_speed_ins.imu.config import ImuStreamConfig
    from deep_speed_ins.pipeline.speed import SpeedPipeline
    from deep_speed_ins.sim.simulator import simulate

    rec = simulate("stairs", 40.0, seed=1)
    # A correction that takes 0.2 m/s off the horizontal speed of every climbing window.
    corr = MINUS_0_2
    plain = SpeedPipeline(ImuStreamConfig(), OraclePredictor(rec))
    chain = SpeedPipeline(ImuStreamConfig(), OraclePredictor(rec), barometer_correction=corr)
    t_b = np.arange(rec.truth_t_ns[0], rec.truth_t_ns[0] + 30 * S, S)  # the barometer stops after 30 s
    z = np.interp(t_b, rec.truth_t_ns, rec.position_m[:, 2])
    for t, p in zip(t_b.tolist(), _pressure_at(z).tolist(), strict=True):
        assert chain.push_pressure(t, p)
        plain.push_pressure(t, p)
    assert not chain.push_pressure(int(t_b[-1]), P0)  # a repeated stamp
    assert not chain.push_pressure(int(t_b[-1]) + S, 1013.25)  # hPa
    for pipe in (plain, chain):
        pipe.push_imu_batch(rec.imu_t_ns, rec.gyro_rad_s, rec.accel_mps2)
    ref, out = plain.process(), chain.process()
    assert [m.t_end_ns for m in ref] == [m.t_end_ns for m in out]
    counters = chain.counters
    assert counters["pressure_in"] == len(t_b)
    assert counters["pressure_rejected"] == 2
    track = BarometerTrack(lag_s=DEFAULT_LAG_S)
    for t, p in zip(t_b.tolist(), _pressure_at(z).tolist(), strict=True):
        track.push(t, p)
    corrected = 0
    for r, m in zip(ref, out, strict=True):
        vz = track.vertical_speed_mps(r.t_start_ns, r.t_end_ns)
        if vz is None or abs(vz) < 0.1:
            assert m == r  # level, or not covered by the barometer (after 30 s): as the network gave it
            continue
        corrected += 1
        assert r.horizontal_mps is not None
        assert m.horizontal_mps is not None
        assert m.horizontal_mps == pytest.approx(max(r.horizontal_mps - 0.2, 0.0))
        assert m.vertical_mps == pytest.approx(abs(vz))
        assert m.speed_mps == pytest.approx(math.hypot(m.horizontal_mps, abs(vz)))
    assert corrected == counters["speeds_barometer_corrected"]
    assert corrected > 20  # the stairs of the first 30 s
    assert plain.counters["speeds_barometer_corrected"] == 0


def test_the_simulated_barometer_reads_the_true_climb() -> None:
    from deep_speed_ins.sim.simulator import simulate

    rec = simulate("stairs", 40.0, seed=4)
    t, pa = rec.barometer()
    assert t[0] == rec.truth_t_ns[0] + 3_000_000  # off the IMU grid
    np.testing.assert_array_equal(np.diff(t), S)
    np.testing.assert_array_equal(pa, np.round(pa, 1))  # 0.1 Pa steps
    _, pa2 = rec.barometer()
    np.testing.assert_array_equal(pa, pa2)  # the recording's seed decides the noise
    track = BarometerTrack(keep_s=120.0)
    for ti, p in zip(t.tolist(), pa.tolist(), strict=True):
        assert track.push(ti, p)
    ends = np.arange(int(t[0]) + 3 * S, int(t[-1]), S // 2, dtype=np.int64)
    _, _, vertical = rec.window_speed_parts_mps(ends, 2.0)
    vz = np.array([track.vertical_speed_mps(int(e) - 2 * S, int(e)) for e in ends], dtype=np.float64)
    # 0.5 Pa noise over 2 s is about 0.03 m/s; linear interpolation of 1 Hz readings adds a little.
    assert float(np.sqrt(np.mean((np.abs(vz) - vertical) ** 2))) < 0.05
    assert float(np.max(vertical)) > 0.15
    with pytest.raises(ConfigError, match="rate_hz > 0"):
        rec.barometer(rate_hz=0.0)


def test_the_evaluation_corrects_the_speeds_as_the_live_chain_does() -> None:
    """``evaluate`` (the whole recording's pressure at once) gives every window the speed the live chain
    gives it with pressure and IMU interleaved as a bridge sends them: the same correction, the same
    causal reading of the barometer."""
    from test_replay_harness import OraclePredictor

    from deep_speed_ins.evaluation.config import EvalConfig
    from deep_speed_ins.evaluation.experiments import _cnn_measurements
    from deep_speed_ins.imu.config import ImuStreamConfig
    from deep_speed_ins.pipeline.speed import SpeedPipeline
    from deep_speed_ins.sim.simulator import simulate

    sim = simulate("stairs", 40.0, seed=3)
    t_p, pa = sim.barometer()
    corr = MINUS_0_2
    cfg = EvalConfig()
    rec = _grid(sim, (t_p, pa))
    assert rec.labelled.barometer_vertical_mps is not None
    offline, counts = _cnn_measurements(rec, OraclePredictor(sim), cfg, corr)
    plain, _ = _cnn_measurements(rec, OraclePredictor(sim), cfg, None)
    live_chain = SpeedPipeline(
        ImuStreamConfig(hop_s=cfg.hop_s), OraclePredictor(sim), barometer_correction=corr
    )
    live = []
    j = 0
    for start in range(0, sim.imu_t_ns.size, 10):  # 0.1 s of IMU at a time, the pressure due before it
        stop = min(start + 10, sim.imu_t_ns.size)
        while j < t_p.size and t_p[j] <= sim.imu_t_ns[stop - 1]:
            live_chain.push_pressure(int(t_p[j]), float(pa[j]))
            j += 1
        live_chain.push_imu_batch(
            sim.imu_t_ns[start:stop], sim.gyro_rad_s[start:stop], sim.accel_mps2[start:stop]
        )
        live += live_chain.process()
    assert [m.t_end_ns for m in offline] == [m.t_end_ns for m in live]
    assert offline == live
    assert counts["speeds_barometer_corrected"] == live_chain.counters["speeds_barometer_corrected"]
    assert counts["speeds_barometer_corrected"] > 15  # the simulated stairs
    assert counts["windows_with_barometer"] >= len(offline) - 2
    changed = sum(a != b for a, b in zip(offline, plain, strict=True))
    assert changed == counts["speeds_barometer_corrected"]


def test_each_folds_correction_is_fitted_on_the_other_folds_only(tmp_path: Path) -> None:
    """``evaluate --cross-validate``: the correction used on a fold's sequences never saw them."""
    from test_nodes_speed import save_small_model

    from deep_speed_ins.data.datasets import WindowingConfig, concat_window_sets
    from deep_speed_ins.data.loaders import load_simulation
    from deep_speed_ins.evaluation.cross_validation import FoldModel
    from deep_speed_ins.evaluation.run import fold_barometer_corrections
    from deep_speed_ins.sim.simulator import simulate
    from deep_speed_ins.speed.inference import SpeedEstimator

    win = WindowingConfig(hop_s=0.2)
    sets = []
    for k in range(4):
        sim = simulate("stairs", 40.0, seed=20 + k)
        sets.append(load_simulation(sim, config=win, name=f"s{k}", pressure=sim.barometer()))
    data = concat_window_sets(sets)
    assert data.barometer_vertical_mps is not None
    model = save_small_model(tmp_path / "m.safetensors")
    folds = [
        FoldModel(0, ("s0", "s1"), ("s2", "s3"), (), model, "a", True, 0.0, 1.0),
        FoldModel(1, ("s2", "s3"), ("s0", "s1"), (), model, "b", True, 0.0, 1.0),
    ]
    out = fold_barometer_corrections(data, folds)
    p = SpeedEstimator.load(model).predict(data.windows)
    assert p.horizontal_mps is not None
    assert p.vertical_mps is not None
    pred = np.stack([p.speed_mps, p.horizontal_mps, p.vertical_mps], axis=1).astype(np.float64)
    truth = np.stack([data.speed_mps, data.horizontal_mps, data.vertical_mps], axis=1).astype(np.float64)
    vz = data.barometer_vertical_mps.astype(np.float64)
    for fm in folds:
        others = ~np.isin(data.sequence, fm.test_sequences)
        want = BarometerCorrection.fit(pred[others], vz[others], truth[others])
        got = out[fm.index]
        assert got is not None
        assert got.coefficients == pytest.approx(want.coefficients, rel=1e-4, abs=1e-6)
        assert got.n_fitted == want.n_fitted
    assert out[0] is not None
    assert out[1] is not None
    assert out[0].coefficients != pytest.approx(out[1].coefficients)


def _model_with_correction(path: Path, correction: BarometerCorrection) -> Path:
    import torch

    from deep_speed_ins.speed.architecture import DefaultSpeedNetConfig
    from deep_speed_ins.speed.model_file import save_model
    from deep_speed_ins.speed.network import DefaultSpeedNet

    torch.manual_seed(0)
    cfg = DefaultSpeedNetConfig(window_samples=200, width=8, depth=2, hidden=8)
    save_model(
        path,
        DefaultSpeedNet(cfg),
        architecture="default",
        hyperparameters=cfg.hyperparameters(),
        window_s=2.0,
        rate_hz=100.0,
        storage_dtype="float32",
        extra_metadata={"barometer_correction": correction.as_dict()},
    )
    return path


def test_replay_reads_the_bags_pressure_as_speed_node_does(tmp_path: Path) -> None:
    """A bag with ``/pressure`` (``simulate --barometer``) replays with the model's correction: the
    speeds are the offline chain's with the same pressure, ``--no-barometer`` gives the network's own,
    and ``evaluate`` on the bag reads the same pressure."""
    from deep_speed_ins.bags.reader import read_pressure, read_speed
    from deep_speed_ins.evaluation.recordings import load_recording
    from deep_speed_ins.imu.config import ImuStreamConfig
    from deep_speed_ins.pipeline.speed import SpeedPipeline
    from deep_speed_ins.replay.bag_replay import replay_bag
    from deep_speed_ins.replay.options import ReplayOptions
    from deep_speed_ins.sim.recording_bag import write_recording
    from deep_speed_ins.sim.simulator import simulate
    from deep_speed_ins.speed.inference import SpeedEstimator

    corr = MINUS_0_2
    model = _model_with_correction(tmp_path / "m.safetensors", corr)
    sim = simulate("stairs", 30.0, seed=5)
    bag = tmp_path / "walk"
    write_recording(bag, sim, barometer=True)
    t_p, pa = sim.barometer()
    got = read_pressure(bag)
    assert got is not None
    assert got[0].tolist() == t_p.tolist()
    assert np.array_equal(got[1], pa)

    estimator = SpeedEstimator.load(model)
    offline = SpeedPipeline(ImuStreamConfig(), estimator, barometer_correction=corr)
    for t, p in zip(t_p.tolist(), pa.tolist(), strict=True):
        offline.push_pressure(t, p)
    offline.push_imu_batch(sim.imu_t_ns, sim.gyro_rad_s, sim.accel_mps2)
    expected = offline.process()
    assert offline.counters["speeds_barometer_corrected"] > 10

    summary = replay_bag(bag, tmp_path / "out", ReplayOptions(model_path=model))
    speeds = read_speed(tmp_path / "out")
    assert speeds.t_ns.tolist() == [m.t_end_ns for m in expected]
    assert speeds.speed_mps.tolist() == [m.speed_mps for m in expected]
    assert summary.counters["speed_pipeline_pressure_in"] == t_p.size
    assert (
        summary.counters["speed_pipeline_speeds_barometer_corrected"]
        == offline.counters["speeds_barometer_corrected"]
    )
    assert "Barometer:" in summary.format()

    plain = replay_bag(bag, tmp_path / "plain", ReplayOptions(model_path=model, use_barometer=False))
    uncorrected = read_speed(tmp_path / "plain")
    assert plain.counters["speed_pipeline_speeds_barometer_corrected"] == 0
    changed = int(np.count_nonzero(uncorrected.speed_mps != speeds.speed_mps))
    assert changed == offline.counters["speeds_barometer_corrected"]

    rec = load_recording(bag)
    assert rec.pressure is not None
    assert rec.pressure[0].tolist() == t_p.tolist()


def test_the_consistency_study_gives_its_cnn_speeds_the_simulated_barometer(tmp_path: Path) -> None:
    """The simulator study runs the chain a phone with a barometer runs: the model's correction on the
    windows the simulated barometer shows climbing, nothing when there is no pressure."""
    from deep_speed_ins.evaluation.consistency import _cnn_speeds
    from deep_speed_ins.evaluation.experiments import barometer_corrected
    from deep_speed_ins.sim.simulator import simulate

    corr = MINUS_0_2
    model = str(_model_with_correction(tmp_path / "m.safetensors", corr))
    sim = simulate("stairs", 30.0, seed=6)
    grid = _grid(sim)
    plain = _cnn_speeds(grid.window_data, grid.window_end_ns, model)
    with_baro = _cnn_speeds(grid.window_data, grid.window_end_ns, model, pressure=sim.barometer())
    want, counts = barometer_corrected(plain, sim.barometer(), corr, 2 * S)
    assert with_baro == want
    assert counts["speeds_barometer_corrected"] > 10
    assert sum(a != b for a, b in zip(plain, with_baro, strict=True)) == counts["speeds_barometer_corrected"]
