"""Training: rotation augmentation, folds, calibration metrics, a short run on simulated data."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from deep_speed_ins.data.datasets import WindowingConfig, WindowSet, concat_window_sets
from deep_speed_ins.data.loaders import load_simulation
from deep_speed_ins.errors import ConfigError
from deep_speed_ins.geometry import quat_from_euler_rpy, quat_to_rotmat
from deep_speed_ins.metrics import coverage, fit_variance_scale, regression_summary, rmse
from deep_speed_ins.sim.simulator import simulate
from deep_speed_ins.speed.cross_validation import (
    cross_validate,
    random_window_folds,
    sequence_folds,
    summarize,
    venue_folds,
)
from deep_speed_ins.speed.inference import SpeedEstimator
from deep_speed_ins.speed.training import (
    TrainConfig,
    augment_windows,
    compute_normalization,
    random_rotations,
    train_model,
)
from deep_speed_ins.speed.training_report import run_training

SMALL = {"width": 16, "depth": 3, "hidden": 16}
WIN = WindowingConfig(hop_s=0.2)


@pytest.fixture(scope="module")
def sim_data() -> WindowSet:
    sets = [
        load_simulation(simulate(scenario, 40.0, seed=seed), config=WIN)
        for seed, scenario in enumerate(("walk_stops", "walk", "still", "walk_stops", "walk_turns", "stairs"))
    ]
    return concat_window_sets(sets)


def test_rotating_the_device_frame_leaves_labels_unchanged_and_rotates_windows() -> None:
    rec = simulate("walk_stops", 20.0, seed=3)
    r = quat_to_rotmat(quat_from_euler_rpy(0.7, -1.1, 2.5))
    base = load_simulation(rec, config=WIN)
    from deep_speed_ins.data.datasets import windows_from_arrays

    rotated = windows_from_arrays(
        "rot",
        rec.imu_t_ns,
        rec.gyro_rad_s @ r.T,
        rec.imu_t_ns,
        rec.accel_mps2 @ r.T,
        truth_t_ns=rec.truth_t_ns,
        position_m=rec.position_m,
        config=WIN,
        merged=True,
    )
    assert len(base) == len(rotated) > 50
    np.testing.assert_array_equal(base.speed_mps, rotated.speed_mps)
    np.testing.assert_array_equal(base.horizontal_mps, rotated.horizontal_mps)
    np.testing.assert_allclose(
        rotated.windows[:, :, 0:3], base.windows[:, :, 0:3] @ r.T.astype(np.float32), atol=1e-4
    )
    np.testing.assert_allclose(
        rotated.windows[:, :, 3:6], base.windows[:, :, 3:6] @ r.T.astype(np.float32), atol=1e-4
    )


def test_augmentation_rotates_gyro_and_accel_together() -> None:
    rng = np.random.default_rng(0)
    x = rng.normal(0.0, 1.0, (64, 200, 6)).astype(np.float32)
    y = augment_windows(x, np.random.default_rng(1), rotate=True)
    assert y.shape == x.shape
    assert y.dtype == np.float32
    assert not np.allclose(x, y)
    # One rotation per window for both sensors: all norms and all gyro-accel dot products are kept.
    np.testing.assert_allclose(
        np.linalg.norm(y[:, :, :3], axis=2), np.linalg.norm(x[:, :, :3], axis=2), rtol=1e-4
    )
    np.testing.assert_allclose(
        np.linalg.norm(y[:, :, 3:], axis=2), np.linalg.norm(x[:, :, 3:], axis=2), rtol=1e-4
    )
    dots_x = np.einsum("bni,bmi->bnm", x[:, :20, :3], x[:, :20, 3:])
    dots_y = np.einsum("bni,bmi->bnm", y[:, :20, :3], y[:, :20, 3:])
    np.testing.assert_allclose(dots_y, dots_x, atol=1e-3)
    # Recover each window's rotation from the data and check it is proper and shared by the sensors.
    for b in range(3):
        r_g, *_ = np.linalg.lstsq(x[b, :, :3], y[b, :, :3], rcond=None)
        r_a, *_ = np.linalg.lstsq(x[b, :, 3:], y[b, :, 3:], rcond=None)
        np.testing.assert_allclose(r_g, r_a, atol=1e-4)
        assert np.linalg.det(r_g) == pytest.approx(1.0, abs=1e-4)
    # Bias and scale perturbations have the requested size.
    z = augment_windows(x, np.random.default_rng(2), rotate=False, accel_bias_std_mps2=0.1)
    bias = (z - x)[:, 0, 3:]
    assert np.std(bias) == pytest.approx(0.1, rel=0.2)
    np.testing.assert_array_equal(z[:, :, :3], x[:, :, :3])


def test_random_rotations_are_uniform() -> None:
    r = random_rotations(20000, np.random.default_rng(0))
    np.testing.assert_allclose(
        np.einsum("nij,nkj->nik", r, r), np.broadcast_to(np.eye(3), r.shape), atol=1e-9
    )
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-9)
    # E[R] = 0 under the Haar measure; E[tr R] = 0 too (angle density (1 - cos)/pi).
    np.testing.assert_allclose(r.mean(axis=0), 0.0, atol=0.02)


def test_folds() -> None:
    names = [f"advio-{i:02d}" for i in (1, 2, 3, 5, 6, 8, 9, 10, 11, 12, 13, 15, 16, 17, 18, 19, 20, 21, 22)]
    folds = sequence_folds(names, 5)
    assert sorted(n for f in folds for n in f) == sorted(names)
    assert all(3 <= len(f) <= 4 for f in folds)
    # Venues mix: every fold holds a mall sequence (01-10) and a non-mall one.
    for f in folds:
        numbers = [int(n[-2:]) for n in f]
        assert min(numbers) <= 10 < max(numbers)
    ids = random_window_folds(1003, 10, seed=4)
    counts = np.bincount(ids)
    assert counts.min() >= 100
    assert counts.max() <= 101
    assert not np.array_equal(ids, random_window_folds(1003, 10, seed=5))
    with pytest.raises(ConfigError):
        sequence_folds(names, 1)


def test_venue_folds_hold_out_one_place_each() -> None:
    from deep_speed_ins.data.datasets import venue_of

    names = [f"advio-{i:02d}" for i in (1, 2, 3, 5, 6, 8, 9, 10, 11, 12, 13, 15, 16, 17, 18, 19, 20, 21, 22)]
    names += ["static-01", "static-02", "swing-01"]
    assert [
        venue_of(n) for n in ("advio-01", "advio-10", "advio-11", "advio-13", "advio-19", "advio-20")
    ] == [
        "mall",
        "mall",
        "metro",
        "office",
        "office",
        "outdoor",
    ]
    assert venue_of("swing-01") == "aalto"
    assert venue_of("my-walk") == "my-walk"  # unknown place: its own venue
    folds = venue_folds(names)
    assert [len(f) for f in folds] == [3, 8, 2, 6, 3]  # aalto, mall, metro, office, outdoor
    assert sorted(n for f in folds for n in f) == sorted(names)
    for f in folds:
        assert len({venue_of(n) for n in f}) == 1
    with pytest.raises(ConfigError):
        venue_folds(["advio-01", "advio-02"])  # one venue only


def test_metrics_and_variance_calibration() -> None:
    rng = np.random.default_rng(0)
    n = 20000
    truth = rng.uniform(0.0, 2.0, n)
    sigma = rng.uniform(0.05, 0.3, n)
    pred = truth + sigma * rng.standard_normal(n)
    assert rmse(pred, truth) == pytest.approx(float(np.sqrt(np.mean(sigma**2))), rel=0.03)
    assert coverage(pred, truth, sigma**2, 1.0) == pytest.approx(0.683, abs=0.015)
    assert coverage(pred, truth, sigma**2, 2.0) == pytest.approx(0.954, abs=0.01)
    # Variances reported 4x too small: the fitted scale restores them.
    assert fit_variance_scale(pred, truth, sigma**2 / 4.0) == pytest.approx(4.0, rel=0.08)
    summary = regression_summary(pred, truth, sigma**2)
    assert set(summary) >= {"rmse", "mae", "bias", "coverage_1sigma", "coverage_2sigma", "nll"}
    with pytest.raises(ValueError, match="equal length"):
        rmse([1.0, 2.0], [1.0])


def test_normalization_from_windows(sim_data: WindowSet) -> None:
    norm = compute_normalization(sim_data.windows)
    assert norm.accel_norm_mean_mps2 == pytest.approx(9.81, abs=0.5)
    assert 0.0 < norm.gyro_scale_rad_s < 2.0


def test_short_training_on_simulated_data_lowers_the_loss(sim_data: WindowSet) -> None:
    is_val = sim_data.sequence == "sim-walk_stops-3"
    train, val = sim_data.subset(~is_val), sim_data.subset(is_val)
    cfg = TrainConfig(hyperparameters=SMALL, epochs=6, batch_size=64, learning_rate=3e-3, progress=False)
    res = train_model(train, val, cfg)
    assert len(res.train_loss) == 6
    assert res.train_loss[-1] < res.train_loss[0] - 0.3
    constant = rmse(np.full(len(val), float(train.speed_mps.mean())), val.speed_mps)
    assert res.val_rmse_mps[res.best_epoch - 1] < 0.7 * constant
    assert 0.01 < res.variance_scale < 100.0


def test_training_is_deterministic_by_seed(sim_data: WindowSet) -> None:
    small = sim_data.subset(np.arange(0, len(sim_data), 4))
    cfg = TrainConfig(hyperparameters=SMALL, epochs=1, batch_size=64, progress=False)
    a = train_model(small, None, cfg).model.state_dict()
    b = train_model(small, None, cfg).model.state_dict()
    c = train_model(small, None, replace(cfg, seed=1)).model.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not all(torch.equal(a[k], c[k]) for k in a)


def test_mode_oversampling_repeats_the_windows_of_those_modes_in_every_epoch(sim_data: WindowSet) -> None:
    """``mode_oversample`` repeats the windows of a mode in every epoch's index; a model trained with
    stairs repeated 4x differs from one trained without, training stays deterministic, and bad
    settings are refused (by TrainConfig, and by ``train`` for a mode the data does not have)."""
    from deep_speed_ins.speed.training import _epoch_index

    modes = np.array(["walking", "stairs", "standing", "stairs"])
    index = _epoch_index(modes, TrainConfig(mode_oversample={"stairs": 3}))
    assert index is not None
    assert sorted(index.tolist()) == [0, 1, 1, 1, 2, 3, 3, 3]
    assert _epoch_index(modes, TrainConfig()) is None
    assert _epoch_index(modes, TrainConfig(mode_oversample={"escalator": 4})) is None
    for bad in ({"stairs": 0}, {"stairs": 1.5}, {"stairs": True}):
        with pytest.raises(ConfigError, match="mode_oversample"):
            TrainConfig(mode_oversample=bad)  # type: ignore[arg-type]

    small = sim_data.subset(np.arange(0, len(sim_data), 4))
    n_stairs = int(np.count_nonzero(small.mode == "stairs"))
    assert n_stairs > 10
    cfg = TrainConfig(hyperparameters=SMALL, epochs=1, batch_size=64, progress=False)
    over = replace(cfg, mode_oversample={"stairs": 4})
    a = train_model(small, None, cfg).model.state_dict()
    b = train_model(small, None, over).model.state_dict()
    c = train_model(small, None, over).model.state_dict()
    assert not all(torch.equal(a[k], b[k]) for k in a)
    assert all(torch.equal(b[k], c[k]) for k in b)


def test_cross_validation_and_export(sim_data: WindowSet, tmp_path: Path) -> None:
    small = sim_data.subset(np.arange(0, len(sim_data), 2))
    cfg = TrainConfig(hyperparameters=SMALL, epochs=2, batch_size=64, patience=2, progress=False)
    cv = cross_validate(small, "lso", 3, cfg)
    assert np.all(np.isfinite(cv.predictions.speed_mps))
    assert cv.predictions.variance_mps2 is not None
    assert np.all(cv.predictions.variance_mps2 > 0)
    # Leave-sequences-out: no sequence is split between folds.
    for name in small.sequence_names():
        assert len(set(cv.fold[small.sequence == name].tolist())) == 1
    # Leave-one-venue-out: the six simulated sequences named as three venues, one fold each.
    names = dict(
        zip(
            small.sequence_names(),
            ("advio-01", "advio-02", "advio-11", "advio-12", "advio-20", "advio-21"),
            strict=True,
        )
    )
    venues = replace(small, sequence=np.array([names[s] for s in small.sequence.tolist()]))
    cv_venue = cross_validate(venues, "venue", 99, cfg)
    assert cv_venue.fold_sequences == [
        ["advio-01", "advio-02"],
        ["advio-11", "advio-12"],
        ["advio-20", "advio-21"],
    ]
    assert sorted(set(cv_venue.fold.tolist())) == [0, 1, 2]
    for k, held_out in enumerate(cv_venue.fold_sequences):
        np.testing.assert_array_equal(cv_venue.fold == k, np.isin(venues.sequence, held_out))
    assert np.all(np.isfinite(cv_venue.predictions.speed_mps))
    summary = summarize(small, cv)
    assert summary["pooled"]["baseline_constant_rmse"] == pytest.approx(
        rmse(np.full(len(small), 0.75), small.speed_mps)
    )
    assert set(summary["by_mode"]) <= {"standing", "walking", "stairs", "elevator"}
    out = tmp_path / "model.safetensors"
    results = run_training(
        small,
        out,
        cfg,
        windowing=WIN,
        report_dir=tmp_path / "rep",
        protocols=("lso", "random"),
        lso_folds=2,
        random_folds=2,
        paper_baseline=("lso",),
        paper_config=replace(cfg, architecture="paper", hyperparameters={}, epochs=1),
        command="test",
    )
    for name in (
        "metrics.json",
        "loss_curve.png",
        "scatter_lso.png",
        "scatter_random.png",
        "calibration_lso.png",
        "calibration_random.png",
    ):
        assert (tmp_path / "rep" / name).stat().st_size > 100
    metrics = json.loads((tmp_path / "rep" / "metrics.json").read_text())
    curve = metrics["cross_validation"]["lso"]["calibration"]["observed"]["all"]
    assert len(curve) == len(metrics["cross_validation"]["lso"]["calibration"]["levels"])
    assert set(metrics["cross_validation"]) == {"lso", "random"}
    assert "lso" in metrics["paper_baseline"]
    assert results["final"]["epochs"] >= 1
    est = SpeedEstimator.load(out, expected_window_s=2.0, expected_rate_hz=100.0)
    assert est.metadata["metrics"]["lso_speed_rmse_mps"] == pytest.approx(
        metrics["cross_validation"]["lso"]["pooled"]["speed"]["rmse"]
    )
    assert est.metadata["training"]["command"] == "test"
    pred = est.predict(small.windows[:5])
    assert pred.horizontal_mps is not None
    assert np.all(pred.variance_mps2 > 0)


def test_train_command_end_to_end(tmp_path: Path) -> None:
    from test_datasets import make_aalto, make_advio

    from deep_speed_ins.cli import main

    for i in (1, 2, 3):
        make_advio(tmp_path / "data" / f"advio-0{i}")
    make_aalto(tmp_path / "data" / "swing-09")
    out = tmp_path / "out" / "m.safetensors"
    argv = ["train", str(tmp_path / "data"), "--out", str(out), "--cv", "lso", "--lso-folds", "2"]
    argv += ["--paper-baseline", "none", "--epochs", "2", "--width", "8", "--hidden", "8", "--no-progress"]
    assert main(argv) == 0
    est = SpeedEstimator.load(out, expected_window_s=2.0, expected_rate_hz=100.0)
    meta = est.metadata
    assert meta["architecture"]["hyperparameters"]["width"] == 8
    assert meta["architecture"]["hyperparameters"]["kernel"] == 5
    assert meta["training"]["data"]["ground_truth"]["advio"].startswith("pose")
    assert sorted(meta["training"]["data"]["sequences"]) == ["advio-01", "advio-02", "advio-03", "swing-09"]
    assert meta["training"]["command"].startswith("deep-speed-ins train")
    assert (tmp_path / "out" / "metrics.json").is_file()
    (tmp_path / "empty").mkdir()
    assert main(["train", str(tmp_path / "empty"), "--out", str(out)]) == 2
    assert main(["train", str(tmp_path / "data"), "--out", str(out), "--cv", "bogus"]) == 2
    assert main(["train", str(tmp_path / "data"), "--out", str(out), "--oversample", "stairs=0"]) == 2
    assert main(["train", str(tmp_path / "data"), "--out", str(out), "--oversample", "stair=4"]) == 2
