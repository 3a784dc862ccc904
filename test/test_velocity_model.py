"""The velocity model: canonicalisation, labels, equivariance, model file, training, estimator."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from numpy.typing import NDArray

from deep_speed_ins.data.datasets import WindowingConfig, WindowSet, concat_window_sets
from deep_speed_ins.data.loaders import load_simulation
from deep_speed_ins.data.velocity_labels import (
    device_orientations,
    fit_mounting,
    fit_world_rotation,
    interpolate_orientations,
)
from deep_speed_ins.errors import DataError, ModelFileError
from deep_speed_ins.geometry import quat_conj, quat_exp, quat_log, quat_mul, quat_to_rotmat
from deep_speed_ins.sim.simulator import simulate
from deep_speed_ins.speed.architecture import VelocityNetConfig
from deep_speed_ins.speed.canonical import canonicalize, derotate, end_frame_rotations
from deep_speed_ins.speed.forward import NetworkOutputs
from deep_speed_ins.speed.inference import SpeedEstimator
from deep_speed_ins.speed.model_file import (
    VELOCITY_HEAD,
    default_model_path,
    default_velocity_model_path,
    read_metadata,
    save_model,
)
from deep_speed_ins.speed.network import VelocityNet, load_network
from deep_speed_ins.speed.predictions import predict
from deep_speed_ins.speed.training import TrainConfig, random_rotations, train_model
from deep_speed_ins.units import NS_PER_S

WIN = WindowingConfig(hop_s=0.5)
SMALL = {"width": 16, "depth": 3, "hidden": 16}


@pytest.fixture(scope="module")
def sim_data() -> WindowSet:
    sets = [
        load_simulation(simulate(scenario, 30.0, seed=seed), config=WIN)
        for seed, scenario in enumerate(("walk", "walk_turns", "walk_stops", "stairs"))
    ]
    return concat_window_sets(sets)


def _rotate_windows(x: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Every sample of window ``b`` rotated by ``r[b]`` ``(B, 3, 3)``."""
    out = x.copy()
    out[..., 0:3] = np.einsum("bij,bnj->bni", r, x[..., 0:3])
    out[..., 3:6] = np.einsum("bij,bnj->bni", r, x[..., 3:6])
    return out.astype(np.float32)


# ------------------------------------------------------------------------------ canonicalisation


def test_derotation_is_exact_for_a_rate_linear_in_time_about_a_fixed_axis() -> None:
    n, dt = 200, 0.01
    t = np.arange(n) * dt
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    rate = 0.7 + 1.3 * t  # rad/s, linear: the trapezoid increments are exact
    angle = 0.7 * t + 0.65 * t**2
    r_nb = quat_to_rotmat(quat_exp(angle[:, None] * axis))  # (n, 3, 3)
    f_nav = np.array([0.4, -0.2, 9.81])
    window = np.concatenate([rate[:, None] * axis, np.einsum("nji,j->ni", r_nb, f_nav)], axis=1)[None]
    m = end_frame_rotations(window[..., 0:3], dt)[0]
    closed_form = np.einsum("ji,njk->nik", r_nb[-1], r_nb)  # R_end^T R_k
    np.testing.assert_allclose(m, closed_form, atol=1e-12)
    # A constant navigation-frame force is constant once every sample is in the end frame.
    end = derotate(window, 1.0 / dt)[0]
    np.testing.assert_allclose(end[:, 3:6], np.tile(r_nb[-1].T @ f_nav, (n, 1)), atol=1e-11)
    np.testing.assert_allclose(end[-1], window[0, -1], atol=1e-12)


def test_canonical_frame_puts_the_mean_specific_force_on_plus_z() -> None:
    rng = np.random.default_rng(0)
    x = rng.normal(0.0, 0.5, (6, 200, 6)).astype(np.float32)
    x[..., 3:6] += np.array([[0, 0, 9.8], [0, 9.8, 0], [9.8, 0, 0], [0, 0, -9.8], [3, -4, 8], [0, 0, 0]])[
        :, None, :
    ]
    x[5, :, 3:6] = 0.0  # no force at all (a zero-padded window): identity-free but finite
    x_g, rot = canonicalize(x, 100.0)
    eye = np.eye(3)
    for b in range(6):
        np.testing.assert_allclose(rot[b] @ rot[b].T, eye, atol=1e-6)
        assert np.linalg.det(rot[b]) == pytest.approx(1.0, abs=1e-6)
    mean_g = x_g[:5, :, 3:6].mean(axis=1)
    np.testing.assert_allclose(mean_g[:, 0:2], 0.0, atol=1e-4)
    assert np.all(mean_g[:, 2] > 0)
    # R_dev_G maps the window in G back onto the de-rotated device-frame window.
    end = derotate(x, 100.0)
    back = np.einsum("bij,bnj->bni", rot, x_g[..., 3:6])
    np.testing.assert_allclose(back, end[..., 3:6], atol=1e-4)


# ----------------------------------------------------------------------------------------- labels


def test_velocity_labels_on_simulated_data_are_the_exact_device_frame_window_velocity() -> None:
    rec = simulate("walk_turns", 30.0, seed=4)
    ws = load_simulation(rec, config=WIN)
    assert ws.velocity_mps is not None
    assert not np.any(np.isnan(ws.velocity_mps))
    w_ns = WIN.window_ns
    for b in range(0, len(ws), 7):
        te = int(ws.t_end_ns[b])
        i_end = int(np.searchsorted(rec.truth_t_ns, te))
        i_start = int(np.searchsorted(rec.truth_t_ns, te - w_ns))
        assert rec.truth_t_ns[i_end] == te
        assert rec.truth_t_ns[i_start] == te - w_ns
        # The mean of the true velocity over the window (trapezoid), in the device frame at t_end.
        v = rec.velocity_mps[i_start : i_end + 1]
        dt = np.diff(rec.truth_t_ns[i_start : i_end + 1]) / NS_PER_S
        mean_nav = np.sum(0.5 * (v[1:] + v[:-1]) * dt[:, None], axis=0) / WIN.window_s
        r_nb = quat_to_rotmat(rec.orientation_wxyz[i_end])
        np.testing.assert_allclose(ws.velocity_mps[b], r_nb.T @ mean_nav, atol=2e-3)
    # The speed labels are its norm.
    np.testing.assert_allclose(np.linalg.norm(ws.velocity_mps, axis=1), ws.speed_mps, atol=1e-4)


def test_mounting_world_rotation_and_time_offset_are_recovered() -> None:
    rec = simulate("walk_turns", 40.0, seed=2)
    q_cd = quat_exp(np.array([0.1, -0.3, 1.5]))  # camera <- device, about 87 degrees
    q_pw = quat_exp(np.array([0.6, 0.2, -1.0]))  # positions' frame <- attitude's world frame
    offset_ns = 300_000_000  # the "camera" stamps lag the IMU by 0.3 s
    truth_t = rec.truth_t_ns[::2] + offset_ns  # 50 Hz orientations on the camera clock
    q_nd = rec.orientation_wxyz[::2]
    q_wc = quat_mul(quat_mul(quat_conj(q_pw)[None, :], q_nd), quat_conj(q_cd)[None, :])
    fit = fit_mounting(rec.imu_t_ns, rec.gyro_rad_s, truth_t, q_wc)
    err = quat_log(quat_mul(quat_conj(np.asarray(fit.q_cd)), q_cd))
    assert np.degrees(np.linalg.norm(err)) < 0.5
    assert fit.time_offset_s == pytest.approx(0.3, abs=0.0015)
    assert fit.relative_residual < 0.01
    q_wd = device_orientations(q_wc, fit)
    world = fit_world_rotation(
        truth_t,
        rec.position_m[::2],
        up_axis=2,
        orientation_t_ns=truth_t,
        q_nd=q_wd,
        accel_t_ns=rec.imu_t_ns,
        accel_mps2=rec.accel_mps2,
        truth_offset_ns=round(fit.time_offset_s * NS_PER_S),
    )
    err_w = quat_log(quat_mul(quat_conj(np.asarray(world.q_pw)), q_pw))
    assert np.degrees(np.linalg.norm(err_w)) < 1.0
    q_full = device_orientations(q_wc, fit, world)
    r_err = quat_log(quat_mul(quat_conj(q_full), q_nd))
    assert np.degrees(np.max(np.linalg.norm(r_err, axis=1))) < 1.2


def test_orientation_interpolation_is_a_slerp() -> None:
    t = np.array([0, 100], dtype=np.int64)
    q = np.stack([np.array([1.0, 0, 0, 0]), quat_exp(np.array([0.0, 0.0, 1.0]))])
    mid = interpolate_orientations(np.array([25, 100, 200]), t, q)
    np.testing.assert_allclose(quat_log(mid[0]), [0, 0, 0.25], atol=1e-12)
    np.testing.assert_allclose(quat_log(mid[2]), [0, 0, 1.0], atol=1e-12)  # clamped


# ----------------------------------------------------------------------------------- equivariance


class _EquivariantStub:
    """A velocity network whose canonical part is exactly yaw-equivariant: the velocity in G is the
    mean horizontal specific force (times 0.1) and its vertical part the mean gyro z; variances
    depend on norms only."""

    @property
    def config(self) -> VelocityNetConfig:
        return VelocityNetConfig()

    def __call__(self, windows: NDArray[np.float32]) -> NetworkOutputs:
        x_g = windows
        m = x_g.mean(axis=1)
        v = np.stack([0.1 * m[:, 3], 0.1 * m[:, 4], m[:, 2]], axis=1)
        h = np.linalg.norm(m[:, 3:5], axis=1)
        lv = np.stack([np.log(0.01 + h), np.log(0.02 + np.abs(m[:, 2]))], axis=1)
        zero = np.zeros_like(h)
        return NetworkOutputs(h, zero, h, zero, zero, zero, velocity_g_mps=v, velocity_logvar=lv)


def _stub_estimator() -> SpeedEstimator:
    meta: dict[str, Any] = {
        "architecture": {"name": "velocity"},
        "window_samples": 200,
        "window_s": 2.0,
        "rate_hz": 100.0,
        "velocity_variance_scale": [1.3, 0.7],
    }
    return SpeedEstimator(_EquivariantStub(), meta)


def test_device_frame_mapping_is_exactly_equivariant_for_any_rotation() -> None:
    """With a yaw-equivariant network in G, de-rotation, tilt and the mapping back make the whole
    estimator equivariant to every rotation of the device frame (the tilt's yaw drops out)."""
    rng = np.random.default_rng(1)
    x = rng.normal(0.0, 1.0, (12, 200, 6)).astype(np.float32)
    x[..., 3:6] += np.array([0.0, 6.0, 7.0], dtype=np.float32)
    r = random_rotations(12, rng)
    est = _stub_estimator()
    a = est.predict(x)
    b = est.predict(_rotate_windows(x, r))
    assert a.velocity_mps is not None
    assert a.velocity_covariance_mps2 is not None
    assert b.velocity_mps is not None
    assert b.velocity_covariance_mps2 is not None
    np.testing.assert_allclose(b.velocity_mps, np.einsum("bij,bj->bi", r, a.velocity_mps), atol=2e-5)
    rotated_cov = np.einsum("bij,bjk,blk->bil", r, a.velocity_covariance_mps2, r)
    np.testing.assert_allclose(b.velocity_covariance_mps2, rotated_cov, atol=2e-6)
    np.testing.assert_allclose(a.velocity_covariance_mps2, a.velocity_covariance_mps2.transpose(0, 2, 1))
    assert np.all(np.linalg.eigvalsh(a.velocity_covariance_mps2.astype(np.float64)) > 0)


def _angle_deg(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    cos = np.sum(u * v, axis=1) / (np.linalg.norm(u, axis=1) * np.linalg.norm(v, axis=1))
    return np.asarray(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))), dtype=np.float64)


# Measured on the shipped model (simulated walking windows, N = 200 with |v| > 0.3 m/s, one random
# rotation each): see models/README.md. The bound keeps a margin over it and stays far below what a
# model that ignores yaw gives (the check below: a median near 90 degrees).
SHIPPED_EQUIVARIANCE_MEDIAN_DEG = 12.0


def test_shipped_velocity_model_is_yaw_equivariant_within_tolerance() -> None:
    try:
        path = default_velocity_model_path()
    except ModelFileError:
        pytest.skip("no shipped velocity model")
    est = SpeedEstimator.load(path)
    scenarios = ("walk", "walk_turns")
    sets = [load_simulation(simulate(s, 60.0, seed=k), config=WIN) for k, s in enumerate(scenarios)]
    x = concat_window_sets(sets).windows
    rng = np.random.default_rng(7)
    r = random_rotations(x.shape[0], rng)
    a = est.predict(x)
    b = est.predict(_rotate_windows(x, r))
    assert a.velocity_mps is not None
    assert b.velocity_mps is not None
    moving = np.linalg.norm(a.velocity_mps, axis=1) > 0.3
    assert moving.sum() >= 100
    err = _angle_deg(b.velocity_mps[moving], np.einsum("bij,bj->bi", r, a.velocity_mps)[moving])
    assert np.median(err) < SHIPPED_EQUIVARIANCE_MEDIAN_DEG
    # The metric catches a model that is not equivariant: outputs not rotated along are far off.
    not_rotated = _angle_deg(b.velocity_mps[moving], a.velocity_mps[moving])
    assert np.median(not_rotated) > 45.0


# ------------------------------------------------------------------- model file, estimator, training


def test_default_speed_model_is_unaffected() -> None:
    est = SpeedEstimator.load(default_model_path())
    assert not est.provides_velocity
    assert est.architecture == "default"
    pred = est.predict(np.zeros((2, 200, 6), dtype=np.float32))
    assert pred.velocity_mps is None
    assert pred.velocity_covariance_mps2 is None
    assert "velocity_head" not in read_metadata(default_model_path())


def test_velocity_model_file_round_trip(tmp_path: Path) -> None:
    torch.manual_seed(0)
    model = VelocityNet(VelocityNetConfig(width=SMALL["width"], depth=SMALL["depth"], hidden=SMALL["hidden"]))
    path = tmp_path / "v.safetensors"
    meta = save_model(
        path,
        model,
        architecture="velocity",
        hyperparameters=model.config.hyperparameters(),
        window_s=2.0,
        rate_hz=100.0,
        normalization=model.config.normalization,
        storage_dtype="float32",
        extra_metadata={"variance_scale": 1.1, "velocity_variance_scale": [0.9, 1.2]},
    )
    assert meta["velocity_head"] == VELOCITY_HEAD
    assert "device frame at window end" in meta["velocity_head"]["frame"]
    loaded, _ = load_network(path)
    assert isinstance(loaded, VelocityNet)
    x = torch.randn(3, 200, 6)
    a, b = model.eval()(x), loaded(x)
    for field in ("speed_mps", "velocity_g_mps", "velocity_logvar", "rot_dev_g"):
        torch.testing.assert_close(getattr(a, field), getattr(b, field))
    est = SpeedEstimator.load(path)
    assert est.provides_velocity
    assert est.provides_components


def test_velocity_model_trained_briefly_runs_through_the_estimator(
    sim_data: WindowSet, tmp_path: Path
) -> None:
    is_val = sim_data.sequence == "sim-walk_stops-2"
    cfg = TrainConfig(
        architecture="velocity", hyperparameters=SMALL, epochs=2, batch_size=64, patience=2, progress=False
    )
    res = train_model(sim_data.subset(~is_val), sim_data.subset(is_val), cfg)
    assert res.velocity_variance_scales is not None
    assert all(0.01 <= s <= 100.0 for s in res.velocity_variance_scales)
    assert len(res.train_loss) == 2
    path = tmp_path / "trained.safetensors"
    save_model(
        path,
        res.model,
        architecture="velocity",
        hyperparameters=res.hyperparameters,
        window_s=2.0,
        rate_hz=100.0,
        normalization=res.normalization,
        extra_metadata=res.calibration_metadata(),
    )
    est = SpeedEstimator.load(path)
    x = sim_data.windows[:21]
    pred = est.predict(x)
    assert pred.velocity_mps is not None
    assert pred.velocity_covariance_mps2 is not None
    assert pred.velocity_mps.shape == (21, 3)
    assert pred.velocity_covariance_mps2.shape == (21, 3, 3)
    for arr in (pred.speed_mps, pred.variance_mps2, pred.velocity_mps, pred.velocity_covariance_mps2):
        assert np.all(np.isfinite(arr))
    assert pred.horizontal_mps is not None
    assert pred.vertical_variance_mps2 is not None
    assert np.all(np.linalg.eigvalsh(pred.velocity_covariance_mps2.astype(np.float64)) > 0)
    # Batch invariance: a window alone gives the same numbers as inside the batch.
    one = est.predict(x[5:6])
    assert one.velocity_mps is not None
    np.testing.assert_array_equal(one.velocity_mps[0], pred.velocity_mps[5])
    # The training-side predictions agree with the estimator (float16 storage aside).
    p = predict(res.model, x)
    assert p.velocity_g_mps is not None
    assert p.rot_dev_g is not None
    v_dev = np.einsum("bij,bj->bi", p.rot_dev_g, p.velocity_g_mps)
    np.testing.assert_allclose(pred.velocity_mps, v_dev, atol=5e-3)
    assert math.isfinite(float(np.mean(pred.speed_mps)))


def test_velocity_training_refuses_windows_without_velocity_labels(sim_data: WindowSet) -> None:
    unlabelled = replace(sim_data.subset(np.arange(20)), velocity_mps=None)
    cfg = TrainConfig(architecture="velocity", hyperparameters=SMALL, epochs=1, progress=False)
    with pytest.raises(DataError, match="velocity labels"):
        train_model(unlabelled, None, cfg)


def test_fold_models_of_the_velocity_architecture(sim_data: WindowSet, tmp_path: Path) -> None:
    from deep_speed_ins.evaluation.cross_validation import prepare_fold_models

    cfg = TrainConfig(
        architecture="velocity", hyperparameters=SMALL, epochs=1, batch_size=64, patience=1, progress=False
    )
    folds = prepare_fold_models(sim_data, 2, cfg, WIN, tmp_path / "folds", ground_truth="simulator")
    assert len(folds) == 2
    for fold in folds:
        est = SpeedEstimator.load(fold.path)
        assert est.provides_velocity
        assert len(est.metadata["velocity_variance_scale"]) == 2
