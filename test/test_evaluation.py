"""Evaluation harness on simulated recordings and generated ADVIO-format fixture folders (fast)."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from deep_speed_ins.data.loaders import mode_intervals
from deep_speed_ins.ekf.records import SpeedMeasurement, VelocityMeasurement
from deep_speed_ins.errors import ConfigError, DataError
from deep_speed_ins.evaluation.config import EXTRA_PATH_MODES, PATH_MODES, EvalConfig
from deep_speed_ins.evaluation.experiments import (
    dead_reckoning,
    evaluate_recording,
    oracle_speeds,
    oracle_velocities,
    path_experiment,
)
from deep_speed_ins.evaluation.recordings import Recording, initial_state, recording_from_arrays
from deep_speed_ins.evaluation.run import run_evaluation
from deep_speed_ins.geometry import quat_to_euler_rpy
from deep_speed_ins.metrics import (
    absolute_trajectory_error_m,
    path_length_m,
    rotate_yaw,
    start_yaw_alignment_rad,
)
from deep_speed_ins.sim.simulator import MODE_NAMES, ImuNoiseConfig, SimConfig, SimRecording, simulate
from deep_speed_ins.speed.model_file import default_model_path, read_metadata
from deep_speed_ins.speed.training import TrainConfig

_NS = 1_000_000_000
SIM_START_NS = 100 * _NS


def _sim(scenario: str, duration_s: float, seed: int) -> SimRecording:
    noise = dataclasses.replace(ImuNoiseConfig(), stamp_jitter_s=0.0, dropout_probability=0.0)
    return simulate(
        scenario, duration_s, seed=seed, config=SimConfig(noise=noise, start_time_ns=SIM_START_NS)
    )


def write_advio_fixture(folder: Path, rec: SimRecording, *, orientation: bool = False) -> Path:
    """A simulated recording as an ADVIO sequence folder (y-up ground truth, separate IMU files).

    ``orientation``: the ground-truth files carry the simulator's body attitude (``q_nb``, navigation
    frame ENU while the positions are y-up, as ADVIO's ARKit attitude lives in another world than its
    positions), so the loaders fit a mounting and a world rotation and give velocity labels; else
    identity quaternions (no velocity labels)."""
    (folder / "iphone").mkdir(parents=True)
    (folder / "ground-truth").mkdir()
    t_s = rec.imu_t_ns / _NS
    np.savetxt(
        folder / "iphone" / "gyro.csv", np.column_stack([t_s, rec.gyro_rad_s]), delimiter=",", fmt="%.9f"
    )
    np.savetxt(
        folder / "iphone" / "accelerometer.csv",
        np.column_stack([t_s, rec.accel_mps2]),
        delimiter=",",
        fmt="%.9f",
    )
    p = rec.position_m
    y_up = np.column_stack([p[:, 0], p[:, 2], -p[:, 1]])  # ENU (x, y, z) -> y up (x, z, -y)
    q = rec.orientation_wxyz if orientation else np.tile([1.0, 0.0, 0.0, 0.0], (p.shape[0], 1))
    gt = np.column_stack([rec.truth_t_ns / _NS, y_up, q])
    sel = slice(None, None, 2)  # ARKit at 50 Hz here
    np.savetxt(folder / "iphone" / "arkit.csv", gt[sel], delimiter=",", fmt="%.9f")
    np.savetxt(folder / "ground-truth" / "pose.csv", gt, delimiter=",", fmt="%.9f")
    t0 = float(t_s[0])
    rows = ["start_s,end_s,mode"]
    for start, end, mode in mode_intervals(rec.truth_t_ns, rec.mode, MODE_NAMES):
        rows.append(f"{max(start - t0, 0.0):.3f},{end - t0:.3f},{mode}")
    (folder / "labels.csv").write_text("\n".join(rows) + "\n")
    return folder


def _recording(rec: SimRecording, config: EvalConfig, accel_mps2: np.ndarray | None = None) -> Recording:
    """``rec`` as an evaluation recording (``accel_mps2``: another accelerometer signal, same stamps)."""
    return recording_from_arrays(
        "sim",
        rec.imu_t_ns,
        rec.gyro_rad_s,
        rec.imu_t_ns,
        rec.accel_mps2 if accel_mps2 is None else accel_mps2,
        truth_t_ns=rec.truth_t_ns,
        truth_position_m=rec.position_m,
        config=config,
        labels=mode_intervals(rec.truth_t_ns, rec.mode, MODE_NAMES),
        merged=True,
        source="simulator",
        ground_truth="simulator",
    )


def _true_speeds(sim: SimRecording, rec: Recording) -> list[SpeedMeasurement]:
    ends = rec.window_end_ns
    speed = sim.window_speed_mps(ends, 2.0)
    return [
        SpeedMeasurement(int(t) - 2 * _NS, int(t), float(s), 0.05**2)
        for t, s in zip(ends, speed, strict=True)
    ]


# ------------------------------------------------------------------------------------------ metrics


def test_trajectory_metrics_recover_a_start_rotation() -> None:
    rng = np.random.default_rng(1)
    steps = rng.normal(size=(300, 3)) * [0.3, 0.3, 0.01] + [0.2, 0.05, 0.0]
    truth = np.cumsum(steps, axis=0) + np.array([5.0, -3.0, 1.0])
    est = rotate_yaw(truth, -0.4) + np.array([1.0, 2.0, 0.0])  # rotated about its start, then shifted
    assert path_length_m(truth) == pytest.approx(float(np.sum(np.linalg.norm(steps[1:], axis=1))))
    assert start_yaw_alignment_rad(est - est[0] + truth[0], truth, 10.0) == pytest.approx(0.4, abs=1e-9)
    assert absolute_trajectory_error_m(est, truth, align_yaw_distance_m=10.0) == pytest.approx(0.0, abs=1e-9)
    no_rot = absolute_trajectory_error_m(est, truth)
    assert no_rot > 1.0  # without the yaw alignment the rotation shows
    with pytest.raises(ValueError, match="shape"):
        absolute_trajectory_error_m(est[:5], truth)


def test_eval_config_is_validated() -> None:
    from deep_speed_ins.errors import ConfigError

    with pytest.raises(ConfigError, match="fix_interval_s"):
        EvalConfig(fix_interval_s=0.0)
    with pytest.raises(ConfigError, match="ground_truth"):
        EvalConfig(ground_truth="gps")
    with pytest.raises(ConfigError, match="max_path_s"):
        EvalConfig(max_path_s=-1.0)


# ------------------------------------------------------------------------------------- experiments


@pytest.fixture(scope="module")
def walk() -> tuple[SimRecording, Recording]:
    sim = _sim("walk_turns", 70.0, seed=5)
    return sim, _recording(sim, EvalConfig())


def test_true_speeds_beat_no_speed_in_the_fix_point_experiment(walk: tuple[SimRecording, Recording]) -> None:
    sim, rec = walk
    cfg = EvalConfig()
    speeds = _true_speeds(sim, rec)
    dr, init = dead_reckoning(rec, initial_state(rec, cfg), speeds, cfg, 2.0)
    assert init.still  # the scenario starts standing
    # roll/pitch from gravity and yaw from the first metres of travel match the simulator's device pose
    true_rpy = quat_to_euler_rpy(sim.orientation_wxyz[0])
    assert init.roll_rad == pytest.approx(true_rpy[0], abs=0.02)
    assert init.pitch_rad == pytest.approx(true_rpy[1], abs=0.02)
    assert abs(math.remainder(init.yaw_rad - true_rpy[2], math.tau)) < 0.05
    res = {m: path_experiment(rec, init, m, speeds, config=cfg, window_s=2.0) for m in PATH_MODES}
    print({m: round(r.rmse_m, 3) for m, r in res.items()}, "dead reckoning", dr.final_error_pct)
    assert res["cnn"].rmse_m < 0.5 * res["none"].rmse_m
    assert res["cnn"].rmse_m < 0.5
    assert res["cnn"].fix_t_ns.size == 5  # 0, 17, 34, 51, 68 s
    # with exact speeds the dead-reckoning error is heading drift from the simulated gyro bias (~9 %)
    assert dr.distance_m == pytest.approx(path_length_m(sim.position_m), rel=0.05)
    assert dr.final_error_pct < 15.0
    assert dr.ate_m < 6.0


def test_the_fixes_correct_a_start_yaw_that_is_tens_of_degrees_off(
    walk: tuple[SimRecording, Recording],
) -> None:
    """The start-yaw alignment of a speed-only dead-reckoning pass can be tens of degrees off the body's
    heading (median 49 deg on the shared recordings): the path experiment's loose yaw prior lets the
    fixes correct it, where the former 0.1 rad held the smoother near the wrong heading. Measured on this
    walk, 69 deg off: 4.3 cm path RMSE (4.3 cm from the aligned yaw), 9.4 cm with the 0.1 rad prior."""
    sim, rec = walk
    cfg = EvalConfig()
    speeds = _true_speeds(sim, rec)
    _, init = dead_reckoning(rec, initial_state(rec, cfg), speeds, cfg, 2.0)
    wrong = dataclasses.replace(init, yaw_rad=init.yaw_rad + 1.2)  # 69 deg off
    right = path_experiment(rec, init, "cnn", speeds, config=cfg, window_s=2.0)
    loose = path_experiment(rec, wrong, "cnn", speeds, config=cfg, window_s=2.0)
    tight = path_experiment(
        rec, wrong, "cnn", speeds, config=dataclasses.replace(cfg, initial_yaw_sigma_rad=0.1), window_s=2.0
    )
    print("path from the right yaw", right.rmse_m, "69 deg off, loose", loose.rmse_m, "tight", tight.rmse_m)
    assert loose.rmse_m < 1.2 * right.rmse_m + 0.01
    assert tight.rmse_m > 1.7 * loose.rmse_m


def test_a_start_yaw_half_a_turn_off_is_solved_again_from_the_solutions_yaw(
    walk: tuple[SimRecording, Recording], monkeypatch: pytest.MonkeyPatch
) -> None:
    """From a start yaw 149 deg off, both forward passes (with and without the speeds) start the
    smoother in another basin; the restart from the first solution's start yaw finds the right one.
    Measured on this walk with the true speeds: 4.4 cm with the restart, 3.07 m without."""
    import functools

    from deep_speed_ins.evaluation import fix_point

    sim, rec = walk
    cfg = EvalConfig()
    speeds = _true_speeds(sim, rec)
    _, init = dead_reckoning(rec, initial_state(rec, cfg), speeds, cfg, 2.0)
    wrong = dataclasses.replace(init, yaw_rad=init.yaw_rad + 2.6)
    restarted = path_experiment(rec, wrong, "cnn", speeds, config=cfg, window_s=2.0)
    monkeypatch.setattr(
        fix_point, "reconstruct_path", functools.partial(fix_point.reconstruct_path, restart_yaw_rad=None)
    )
    once = path_experiment(rec, wrong, "cnn", speeds, config=cfg, window_s=2.0)
    print("149 deg off: with the restart", restarted.rmse_m, "without", once.rmse_m)
    assert restarted.rmse_m < 0.1
    assert once.rmse_m > 1.0


def test_true_velocities_beat_true_speeds_in_dead_reckoning_and_the_fix_point_path(
    walk: tuple[SimRecording, Recording],
) -> None:
    """Mode velocity in the evaluation: the speeds carry the true body-frame window velocities (sigma 0.1
    m/s per axis); the dead reckoning and the fix-point path (the batch smoother's velocity factor) use
    them. Measured on this 70 s walk with turns: dead reckoning 2.9 % of distance against 5.3 % with the
    true speeds (sigma 0.05 m/s)."""
    sim, rec = walk
    cfg = EvalConfig()
    ends = rec.window_end_ns
    vel = sim.window_velocity_body_mps(ends, 2.0)
    speeds = [
        dataclasses.replace(
            m, velocity=VelocityMeasurement(m.t_start_ns, m.t_end_ns, vel[i], np.eye(3) * 0.01)
        )
        for i, m in enumerate(_true_speeds(sim, rec))
    ]
    init0 = initial_state(rec, cfg)
    dr_speed, init = dead_reckoning(rec, init0, speeds, cfg, 2.0)
    dr_vel, _ = dead_reckoning(rec, init0, speeds, cfg, 2.0, velocity=True)
    assert dr_vel.speeds_applied > 100
    assert dr_speed.speeds_applied > 100
    path_vel = path_experiment(rec, init, "velocity", speeds, config=cfg, window_s=2.0)
    path_cnn = path_experiment(rec, init, "cnn", speeds, config=cfg, window_s=2.0)
    path_none = path_experiment(rec, init, "none", speeds, config=cfg, window_s=2.0)
    print(
        "dead reckoning",
        dr_speed.final_error_pct,
        dr_vel.final_error_pct,
        "path",
        path_cnn.rmse_m,
        path_vel.rmse_m,
    )
    assert dr_vel.final_error_pct < 0.75 * dr_speed.final_error_pct
    assert dr_vel.ate_m < dr_speed.ate_m
    assert path_vel.failure is None
    # with fixes every 17 s both are a few cm (measured 4.6 cm velocity, 4.3 cm speeds at sigma 0.05)
    assert path_vel.rmse_m < 0.1
    assert path_vel.rmse_m < 0.5 * path_none.rmse_m
    assert path_vel.rmse_m < 1.5 * path_cnn.rmse_m


# ------------------------------------------------------------------------------------------- oracle


def test_oracle_speeds_are_exactly_the_labels() -> None:
    sim = _sim("walk_turns", 30.0, seed=5)
    rec = _recording(sim, EvalConfig())
    cfg = EvalConfig(oracle_sigma_mps=0.2)
    oracle = oracle_speeds(rec, cfg, 2.0)
    ends = np.array([m.t_end_ns for m in oracle], dtype=np.int64)
    # every window the stream emitted (the simulated truth is valid everywhere), in window order
    np.testing.assert_array_equal(ends, rec.window_end_ns)
    assert all(m.t_start_ns == m.t_end_ns - 2 * _NS for m in oracle)
    variances = {(m.variance_mps2, m.horizontal_variance_mps2, m.vertical_variance_mps2) for m in oracle}
    assert variances == {(0.2**2, 0.2**2, 0.2**2)}
    parts = {
        name: np.array([getattr(m, name) for m in oracle])
        for name in ("speed_mps", "horizontal_mps", "vertical_mps")
    }
    # the training labels (float32) of the labelled windows, bit for bit
    k = np.searchsorted(ends, rec.labelled.t_end_ns)
    assert k.size > 40
    for name, values in parts.items():
        np.testing.assert_array_equal(values[k].astype(np.float32), getattr(rec.labelled, name))
    # and the simulator's own window speeds
    for values, exact in zip(parts.values(), sim.window_speed_parts_mps(ends, 2.0), strict=True):
        np.testing.assert_allclose(values, exact, rtol=0.0, atol=1e-12)


def test_oracle_velocities_are_exactly_the_velocity_labels() -> None:
    """Mode oracle_velocity: every labelled window with a finite velocity label, the label itself
    (float32 -> float64 exactly), covariance sigma^2 I, the window's speed labels beside it; none for a
    recording without velocity labels."""
    sim = _sim("walk_turns", 30.0, seed=5)
    rec = _recording(sim, EvalConfig())
    assert rec.labelled.velocity_mps is None
    assert oracle_velocities(rec, EvalConfig(), 2.0) == []
    ends = rec.labelled.t_end_ns
    labels = sim.window_velocity_body_mps(ends, 2.0).astype(np.float32)
    labels[3] = np.nan  # a window the label fit did not cover
    rec = dataclasses.replace(rec, labelled=dataclasses.replace(rec.labelled, velocity_mps=labels))
    cfg = EvalConfig(oracle_sigma_mps=0.2)
    oracle = oracle_velocities(rec, cfg, 2.0)
    keep = np.ones(ends.size, dtype=bool)
    keep[3] = False
    assert ends.size > 40
    np.testing.assert_array_equal([m.t_end_ns for m in oracle], ends[keep])
    assert all(m.velocity is not None and m.velocity.t_start_ns == m.t_start_ns for m in oracle)
    v = np.array([m.velocity.velocity_body_mps for m in oracle if m.velocity is not None])
    np.testing.assert_array_equal(v, labels[keep].astype(np.float64))
    for m in oracle:
        assert m.velocity is not None
        np.testing.assert_array_equal(m.velocity.covariance_mps2, np.eye(3) * 0.2**2)
        assert m.variance_mps2 == 0.2**2
    np.testing.assert_array_equal(
        [m.speed_mps for m in oracle], rec.labelled.speed_mps[keep].astype(np.float64)
    )
    # against the simulator's exact window velocities (the labels' float32 rounding only)
    np.testing.assert_allclose(v, sim.window_velocity_body_mps(ends[keep], 2.0), rtol=0.0, atol=1e-6)


def test_oracle_skips_tracking_losses_and_refuses_a_recording_without_ground_truth() -> None:
    sim = _sim("walk_turns", 30.0, seed=5)
    jump_ns = SIM_START_NS + 15 * _NS
    position = sim.position_m.copy()
    position[sim.truth_t_ns > jump_ns] += [5.0, 0.0, 0.0]  # an ARKit-like tracking loss at 15 s
    cfg = EvalConfig()
    rec = recording_from_arrays(
        "jump",
        sim.imu_t_ns,
        sim.gyro_rad_s,
        sim.imu_t_ns,
        sim.accel_mps2,
        truth_t_ns=sim.truth_t_ns,
        truth_position_m=position,
        config=cfg,
        merged=True,
    )
    ends = np.array([m.t_end_ns for m in oracle_speeds(rec, cfg, 2.0)], dtype=np.int64)
    # no window with an end within jump_margin_s (1 s) of the jump: ends in [14 s, 18 s] are skipped
    margin = round(cfg.jump_margin_s * _NS)
    skipped = rec.window_end_ns[~np.isin(rec.window_end_ns, ends)]
    assert skipped.size == 9
    assert skipped.min() >= jump_ns - margin
    assert skipped.max() <= jump_ns + 2 * _NS + margin
    no_truth = dataclasses.replace(
        rec, truth_t_ns=np.zeros(0, dtype=np.int64), truth_position_m=np.zeros((0, 3))
    )
    with pytest.raises(DataError, match="no ground truth"):
        oracle_speeds(no_truth, cfg, 2.0)


def _check_keys(report: dict[str, Any]) -> None:
    assert set(report) >= {"model", "sequences", "pooled", "config", "report_version"}
    for seq in report["sequences"]:
        assert set(seq) >= {"name", "duration_s", "distance_m", "speed", "path_rmse_m", "dead_reckoning"}
        s = seq["speed"]
        for key in ("rmse_mps", "rmse_const_mps", "rmse_mean_mps", "coverage_1sigma", "coverage_2sigma"):
            assert math.isfinite(s[key]), key
        assert s["n_windows"] > 0
        assert s["by_mode"]
        assert all(math.isfinite(v) for v in s["by_mode"].values())
        assert all(math.isfinite(seq["path_rmse_m"][m]) for m in PATH_MODES)
        assert all(math.isfinite(seq["path_rmse_m"][m]) for m in EXTRA_PATH_MODES)
        for block in ("dead_reckoning", "dead_reckoning_no_gate", "dead_reckoning_oracle"):
            dr = seq[block]
            assert all(math.isfinite(dr[k]) for k in ("final_error_m", "final_error_pct", "ate_m"))
        for block in ("dead_reckoning", "dead_reckoning_oracle"):
            gate = seq[block]
            assert gate["speeds_applied"] + gate["speeds_rejected_gate"] <= gate["speeds_in"]
            assert gate["speeds_in"] > 0
        assert seq["n_oracle_speeds"] > 0
        assert 0.0 <= s["coverage_1sigma"] <= s["coverage_2sigma"] <= 1.0
    pooled = report["pooled"]
    for key in (
        "speed_rmse_mps",
        "speed_rmse_const_mps",
        "dead_reckoning_final_error_pct_median",
        "dead_reckoning_no_gate_final_error_pct_median",
        "dead_reckoning_oracle_final_error_pct_median",
        "dead_reckoning_speeds_rejected_share",
        "path_rmse_ratio_cnn_constant",
        "path_rmse_ratio_oracle_constant",
    ):
        assert math.isfinite(pooled[key]), key
    assert all(math.isfinite(pooled["path_rmse_m"][m]) for m in PATH_MODES + EXTRA_PATH_MODES)
    assert "oracle" in EXTRA_PATH_MODES


@pytest.fixture(scope="module")
def fixture_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("advio_fixture")
    for i, name in enumerate(("sim-a", "sim-b", "sim-c", "advio-02")):
        write_advio_fixture(root / name, _sim("walk_stops", 26.0, seed=10 + i))
    return root


def test_shipped_model_report_has_documented_keys_and_in_sample_flag(
    fixture_root: Path, tmp_path: Path
) -> None:
    cfg = EvalConfig(ground_truth="pose")
    report = run_evaluation(
        [fixture_root / "sim-a", fixture_root / "advio-02"], config=cfg, plots_dir=tmp_path / "plots"
    )
    json.dumps(report, allow_nan=False)  # strict JSON
    _check_keys(report)
    trained = read_metadata(default_model_path())["training"]["data"]["sequences"]
    flags = {s["name"]: s["in_sample"] for s in report["sequences"]}
    assert "advio-02" in trained
    assert flags == {"sim-a": False, "advio-02": True}
    assert report["model"]["source"] == "file"
    pngs = sorted(p.name for p in (tmp_path / "plots").glob("*.png"))
    per_sequence = [f"{kind}_{name}.png" for kind in ("speed", "paths") for name in ("sim-a", "advio-02")]
    assert pngs == sorted(["scatter_by_mode.png", "calibration.png", "error_histograms.png", *per_sequence])
    calibration = report["pooled"]["calibration"]
    assert len(calibration["observed"]["all"]) == len(calibration["levels"])
    assert all(0.0 <= c <= 1.0 for c in calibration["observed"]["all"])
    assert calibration["observed"]["all"] == sorted(calibration["observed"]["all"])  # nested intervals
    assert all((tmp_path / "plots" / p).stat().st_size < 200_000 for p in pngs)
    # the results page renders every pooled number of the report, and only figures that exist
    page = _render_module().render(report, "plots", set(pngs))
    assert f"{report['pooled']['speed_rmse_mps']:.3f}" in page
    assert f"{report['pooled']['path_rmse_m']['cnn']:.2f}" in page
    assert f"{report['pooled']['path_rmse_m']['oracle']:.2f}" in page
    assert f"{report['pooled']['path_rmse_ratio_oracle_constant']:.2f}" in page
    assert f"{report['pooled']['dead_reckoning_oracle_final_error_pct_median']:.1f} %" in page
    assert "bound any speed model can give this filter" in page
    assert "(plots/paths_sim-a.png)" in page
    assert "| advio-02 (in-sample) |" in page
    assert "Protocol: one model file" in page


def test_velocity_model_report_has_the_velocity_rows_and_renders_them(fixture_root: Path) -> None:
    """A model with the velocity head adds mode velocity: path, dead reckoning, pooled numbers and the
    results page's section; the rows of the other modes stay."""
    from deep_speed_ins.speed.model_file import default_velocity_model_path

    cfg = EvalConfig(ground_truth="pose", max_path_s=20.0)
    report = run_evaluation([fixture_root / "sim-a"], config=cfg, model_path=default_velocity_model_path())
    json.dumps(report, allow_nan=False)
    _check_keys(report)
    seq = report["sequences"][0]
    assert math.isfinite(seq["path_rmse_m"]["velocity"])
    dv = seq["dead_reckoning_velocity"]
    assert dv["speeds_in"] > 0
    assert dv["speeds_applied"] + dv["speeds_rejected_gate"] <= dv["speeds_in"]
    pooled = report["pooled"]
    for key in ("path_rmse_ratio_velocity_constant", "dead_reckoning_velocity_final_error_pct_median"):
        assert math.isfinite(pooled[key]), key
    page = _render_module().render_velocity(report)
    assert f"{pooled['path_rmse_m']['velocity']:.2f}" in page
    assert f"{pooled['dead_reckoning_velocity_final_error_pct_median']:.1f} %" in page
    assert "| sim-a |" in page


def test_a_folder_with_velocity_labels_reports_the_oracle_velocity(tmp_path: Path) -> None:
    """An ADVIO-format folder whose ground truth carries an attitude (the simulator's, in another world
    than the positions, as in ADVIO): the loaders fit the mounting and the world rotation and give
    velocity labels close to the simulator's exact window velocities; the evaluation adds mode
    oracle_velocity (path, dead reckoning, pooled numbers, the results page), which beats the constant
    pseudo-speed's path on this walk."""
    from deep_speed_ins.evaluation.recordings import load_recording

    sim = _sim("walk_turns", 40.0, seed=21)
    folder = write_advio_fixture(tmp_path / "sim-v", sim, orientation=True)
    cfg = EvalConfig(ground_truth="arkit", max_path_s=30.0)
    rec = load_recording(folder, cfg)
    labels = rec.labelled.velocity_mps
    assert labels is not None
    ok = np.isfinite(labels).all(axis=1)
    assert ok.sum() > 0.9 * ok.size
    exact = sim.window_velocity_body_mps(rec.labelled.t_end_ns[ok], 2.0)
    err = np.linalg.norm(labels[ok] - exact, axis=1)
    print("label error vs the simulator: median", np.median(err), "max", err.max())
    assert np.median(err) < 0.02
    report = run_evaluation([folder], config=cfg)
    json.dumps(report, allow_nan=False)
    seq = report["sequences"][0]
    assert seq["n_oracle_velocities"] == int(ok.sum())
    dov = seq["dead_reckoning_oracle_velocity"]
    assert dov["speeds_in"] > 0
    assert dov["speeds_applied"] + dov["speeds_rejected_gate"] <= dov["speeds_in"]
    assert math.isfinite(dov["final_error_pct"])
    path = seq["path_rmse_m"]
    print(
        "path oracle velocity",
        path["oracle_velocity"],
        "oracle",
        path["oracle"],
        "constant",
        path["constant"],
    )
    assert path["oracle_velocity"] < 0.5 * path["constant"]
    pooled = report["pooled"]
    for key in (
        "path_rmse_ratio_oracle_velocity_constant",
        "dead_reckoning_oracle_velocity_final_error_pct_median",
        "dead_reckoning_oracle_velocity_ate_m_median",
    ):
        assert math.isfinite(pooled[key]), key
    assert pooled["path_rmse_ratio_oracle_velocity_constant"] == pytest.approx(
        path["oracle_velocity"] / path["constant"], rel=1e-6
    )
    page = _render_module().render_velocity(report)
    assert f"{pooled['path_rmse_m']['oracle_velocity']:.2f}" in page
    assert f"{pooled['dead_reckoning_oracle_velocity_final_error_pct_median']:.1f} |" in page


def _render_module() -> Any:
    import importlib.util

    path = Path(__file__).resolve().parent.parent / "scripts" / "render_results.py"
    spec = importlib.util.spec_from_file_location("render_results", path)
    assert spec is not None
    assert spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_cross_validation_never_evaluates_a_sequence_with_its_own_model(
    fixture_root: Path, tmp_path: Path
) -> None:
    tiny = TrainConfig(epochs=1, batch_size=32, max_train_windows=64, progress=False, num_threads=1)
    cfg = EvalConfig(ground_truth="arkit", max_path_s=15.0)
    cache = tmp_path / "folds"
    kwargs: dict[str, Any] = {
        "config": cfg,
        "cross_validate": True,
        "folds": 2,
        "train_config": tiny,
        "fold_cache_dir": cache,
    }
    report = run_evaluation([fixture_root], **kwargs)
    _check_keys(report)
    folds = report["model"]["folds"]
    assert len(folds) == 2
    names = sorted(s["name"] for s in report["sequences"])
    assert sorted(n for f in folds for n in f["test_sequences"]) == names
    for seq in report["sequences"]:
        assert seq["in_sample"] is False
        assert seq["name"] not in seq["model_training_sequences"]
        meta = read_metadata(seq["model_path"])
        assert seq["name"] not in meta["training"]["data"]["sequences"]
        assert seq["name"] in meta["training"]["data"]["test_sequences"]
        # the mean baseline is the fold's training mean, not the sequence's own
        assert seq["speed"]["mean_baseline_source"] == "training"
    for f in folds:
        assert not set(f["test_sequences"]) & set(f["train_sequences"])
        assert f["cached"] is False
    mtimes = {p: p.stat().st_mtime_ns for p in cache.glob("*.safetensors")}
    assert len(mtimes) == 2
    again = run_evaluation([fixture_root / "sim-a", fixture_root / "sim-b", fixture_root / "sim-c"], **kwargs)
    # another pool: only the fold whose training sequences (and settings) were seen before is reused
    seen = {tuple(f["train_sequences"]) for f in folds}
    assert [f["cached"] for f in again["model"]["folds"]] == [
        tuple(f["train_sequences"]) in seen for f in again["model"]["folds"]
    ]
    assert any(f["cached"] for f in again["model"]["folds"])
    assert not all(f["cached"] for f in again["model"]["folds"])
    mtimes = {p: p.stat().st_mtime_ns for p in cache.glob("*.safetensors")}
    third = run_evaluation([fixture_root], **kwargs)
    assert all(f["cached"] is True for f in third["model"]["folds"])
    assert {p: p.stat().st_mtime_ns for p in mtimes} == mtimes
    assert [s["speed"]["rmse_mps"] for s in third["sequences"]] == [
        s["speed"]["rmse_mps"] for s in report["sequences"]
    ]


def test_cli_evaluates_a_simulated_bag(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from deep_speed_ins.cli import main
    from deep_speed_ins.sim.recording_bag import write_recording

    bag = tmp_path / "walk_bag"
    write_recording(bag, _sim("walk_stops", 30.0, seed=21), ground_truth_every=2)
    out = tmp_path / "report.json"
    args = ["evaluate", str(bag), "--json", str(out), "--fix-interval-s", "10", "--oracle-sigma", "0.2"]
    assert main([*args, "--quiet"]) == 0
    report = json.loads(out.read_text())
    _check_keys(report)
    assert report["config"]["oracle_sigma_mps"] == 0.2
    (seq,) = report["sequences"]
    # the bag's ground truth (every second sample) gives an oracle speed at every window
    assert seq["n_oracle_speeds"] == seq["n_speed_measurements"]
    assert seq["name"] == "walk_bag"
    assert seq["path"]["n_fixes"] == 4  # 0, 10, 20, 30 s
    assert seq["in_sample"] is False
    assert seq["speed"]["rmse_mps"] < seq["speed"]["rmse_const_mps"]
    # no ground truth, no evaluation (nor oracle): one clear line
    capsys.readouterr()
    assert main([*args, "--pose-topic", "/nope"]) == 2
    assert "no topic /nope" in capsys.readouterr().err


def test_cli_reports_a_missing_input_in_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from deep_speed_ins.cli import main

    assert main(["evaluate", str(tmp_path / "nope"), "--json", str(tmp_path / "r.json")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("deep-speed-ins: error:")
    assert "does not exist" in err
    assert "\n" not in err


def test_a_diverging_smoother_is_reported_not_fatal(
    walk: tuple[SimRecording, Recording], monkeypatch: pytest.MonkeyPatch
) -> None:
    """A real 44 s, 200 Hz walk once crashed ``evaluate`` with a traceback (``quat_normalize: cannot
    normalise a zero or non-finite quaternion`` from the smoother). That recording is not available
    here, so the smoother is made to fail the same way for one mode: the sequence is still evaluated,
    that mode has no path and says why (the report names it and leaves it out of the pools), and
    nothing is raised."""
    from deep_speed_ins.errors import ConfigError
    from deep_speed_ins.evaluation import fix_point

    sim, rec = walk
    cfg = EvalConfig()
    real = fix_point.reconstruct_path

    def diverging(*args: Any, **kwargs: Any) -> Any:
        if args[3]:  # the modes given speeds: constant has none, cnn has the true speeds
            raise ValueError("cannot normalise a zero or non-finite quaternion")
        return real(*args, **kwargs)

    monkeypatch.setattr(fix_point, "reconstruct_path", diverging)
    init = initial_state(rec, cfg)
    speeds = _true_speeds(sim, rec)
    failed = path_experiment(rec, init, "cnn", speeds, config=cfg, window_s=2.0)
    ok = path_experiment(rec, init, "none", speeds, config=cfg, window_s=2.0)
    assert failed.failure == "ValueError: cannot normalise a zero or non-finite quaternion"
    assert math.isnan(failed.rmse_m)
    assert failed.t_ns.size == 0
    assert failed.fix_t_ns.size == 5  # the fixes it would have had
    assert ok.failure is None
    assert math.isfinite(ok.rmse_m)
    # a configuration mistake is still raised, not reported as a divergence
    with pytest.raises(ConfigError, match="mode must be one of"):
        path_experiment(rec, init, "fast", speeds, config=cfg, window_s=2.0)


def test_evaluation_takes_its_cnn_speeds_from_the_speed_chain() -> None:
    """The CNN speeds of evaluate come from SpeedPipeline.predict, as speed_node's and replay's do: a
    window whose gravity is far off gets no speed there, so none here either (left out of the metrics
    and counted), and the other windows keep exactly the model's output."""
    from deep_speed_ins.pipeline.speed import WINDOW_GRAVITY_FRACTION
    from deep_speed_ins.speed.inference import SpeedEstimator

    sim = _sim("walk_turns", 40.0, seed=8)
    cfg = EvalConfig()
    model = SpeedEstimator.load(default_model_path())
    clean = _recording(sim, cfg)
    scaled_from = int(sim.imu_t_ns[0]) + 25 * _NS
    accel = sim.accel_mps2.copy()
    accel[sim.imu_t_ns >= scaled_from] *= 1.0 + 1.5 * WINDOW_GRAVITY_FRACTION
    bad = _recording(sim, cfg, accel)
    entry_clean, arrays_clean = evaluate_recording(clean, model, cfg, mean_baseline_mps=1.0)
    entry_bad, arrays_bad = evaluate_recording(bad, model, cfg, mean_baseline_mps=1.0)
    assert entry_clean["speed"]["windows_without_speed"] == 0
    labelled = clean.labelled.t_end_ns
    inside = int(np.count_nonzero(labelled - 2 * _NS >= scaled_from))  # windows wholly in the scaled part
    touched = int(np.count_nonzero(labelled > scaled_from))
    assert inside > 10
    assert inside <= entry_bad["speed"]["windows_without_speed"] <= touched
    kept = entry_bad["speed"]["n_windows"]
    assert kept + entry_bad["speed"]["windows_without_speed"] == entry_clean["speed"]["n_windows"]
    # windows before the scaled part: the same speeds, bit for bit
    n_before = int(np.count_nonzero(labelled < scaled_from))
    np.testing.assert_array_equal(arrays_bad["speed_pred"][:n_before], arrays_clean["speed_pred"][:n_before])


def test_the_cnn_variance_scale_reaches_the_filter_and_not_the_speed_metrics() -> None:
    """EvalConfig.cnn_variance_scale (evaluate --cnn-variance-scale): the filter and the smoother get the
    CNN speeds with their variances multiplied (dead reckoning and paths change), the speed metrics keep
    the model's variances (coverage unchanged), and the other modes' speeds are not touched."""
    from deep_speed_ins.evaluation.experiments import scale_speed_variances
    from deep_speed_ins.speed.inference import SpeedEstimator

    m = SpeedMeasurement(0, 2 * _NS, 1.0, 0.04, 0.9, 0.03, 0.2, None)
    (s,) = scale_speed_variances([m], 4.0)
    assert (s.speed_mps, s.variance_mps2, s.horizontal_variance_mps2) == (1.0, 0.04 * 4.0, 0.03 * 4.0)
    assert (s.vertical_mps, s.vertical_variance_mps2) == (0.2, None)
    assert s.velocity is None
    assert scale_speed_variances([m], 1.0) == [m]
    cov = np.array([[0.04, 0.01, 0.0], [0.01, 0.05, 0.0], [0.0, 0.0, 0.02]])
    v = VelocityMeasurement(0, 2 * _NS, np.array([0.9, 0.1, 0.2]), cov)
    (sv,) = scale_speed_variances([dataclasses.replace(m, velocity=v)], 4.0)
    assert sv.velocity is not None
    np.testing.assert_array_equal(sv.velocity.covariance_mps2, cov * 4.0)
    np.testing.assert_array_equal(sv.velocity.velocity_body_mps, v.velocity_body_mps)
    assert (sv.velocity.t_start_ns, sv.velocity.t_end_ns) == (0, 2 * _NS)

    sim = _sim("walk_turns", 40.0, seed=8)
    model = SpeedEstimator.load(default_model_path())
    rec = _recording(sim, EvalConfig())
    base, _ = evaluate_recording(rec, model, EvalConfig(), mean_baseline_mps=1.0)
    wide, _ = evaluate_recording(rec, model, EvalConfig(cnn_variance_scale=4.0), mean_baseline_mps=1.0)
    assert wide["speed"] == base["speed"]
    assert wide["dead_reckoning"]["final_error_m"] != base["dead_reckoning"]["final_error_m"]
    assert wide["path_rmse_m"]["cnn"] != base["path_rmse_m"]["cnn"]
    assert wide["dead_reckoning_oracle"] == base["dead_reckoning_oracle"]
    with pytest.raises(ConfigError, match="cnn_variance_scale"):
        EvalConfig(cnn_variance_scale=0.0)
