"""The batch smoother (and the old core RTS) over the forward pass, and the fix-point experiment."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from typing import Any

import gtsam
import numpy as np
import pytest
from support.ekf_reference import propagate_nominal

from deep_speed_ins.ekf import smoother_graph
from deep_speed_ins.ekf.config import EkfConfig, SpeedMode
from deep_speed_ins.ekf.filter import InsEkf
from deep_speed_ins.ekf.kernels import propagate_between_nodes
from deep_speed_ins.ekf.records import ForwardRecord, SpeedMeasurement
from deep_speed_ins.ekf.smoother import SmoothedTrajectory, rts_smooth
from deep_speed_ins.errors import ConfigError
from deep_speed_ins.evaluation.fix_point import reconstruct_path
from deep_speed_ins.geometry import quat_exp, quat_from_rotmat, quat_to_rotmat
from deep_speed_ins.sim.simulator import MODE_STANDING, ImuNoiseConfig, SimConfig, SimRecording, simulate

FIX_EVERY_S = 17.0


@pytest.fixture(scope="module")
def walk() -> SimRecording:
    noise = dataclasses.replace(ImuNoiseConfig(), stamp_jitter_s=0.0, dropout_probability=0.0)
    return simulate("walk_turns", 60.0, seed=3, config=SimConfig(noise=noise))


def _exact_noise_sim(scenario: str, duration_s: float, seed: int) -> SimRecording:
    noise = dataclasses.replace(ImuNoiseConfig(), stamp_jitter_s=0.0, dropout_probability=0.0)
    return simulate(scenario, duration_s, seed=seed, config=SimConfig(noise=noise))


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


@pytest.mark.parametrize("mode", ["none", "cnn"])
def test_fix_point_experiment_smoother_beats_filter(walk: SimRecording, mode: str) -> None:
    """Ground-truth fixes every 17 s (Cortés et al. 2018), forward pass, batch smoother.

    Mode ``cnn`` was a strict xfail with the core-only RTS smoother (the filter is overconfident on
    this walk, position sigma 0.64 m at a fix 11.7 m off, and the RTS missed a fix by 0.51 m); the
    batch smoother relinearises and meets every fix (smoothed RMSE 0.33 m, filtered 7.8 m).
    """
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
    assert np.all(e_s[fix_idx] < 0.15)  # 3 sigma of the fixes
    # the last step has no future data: the smoother is about as good as the filter there (better
    # when the filter's one-shot linearisations went wrong: it relinearises)
    assert e_s[-1] < e_f[-1] + 0.5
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


# --------------------------------------------------------------------------------------------------
# The batch smoother


def _exact_speeds(rec: SimRecording, cfg: EkfConfig, sigma_mps: float = 0.1) -> list[SpeedMeasurement]:
    """Exact window speeds with horizontal and vertical parts, every hop."""
    hop = cfg.clone_interval_ns
    first = -(-int(rec.imu_t_ns[0]) // hop) * hop
    ends = np.arange(first + cfg.window_ns, int(rec.imu_t_ns[-1]) + 1, hop)
    total, horizontal, vertical = rec.window_speed_parts_mps(ends, cfg.window_s)
    v = sigma_mps**2
    return [
        SpeedMeasurement(int(te) - cfg.window_ns, int(te), float(s), v, float(h), v, float(z), v)
        for te, s, h, z in zip(ends, total, horizontal, vertical, strict=True)
    ]


def _fix_point(
    rec: SimRecording, cfg: EkfConfig, speeds: list[SpeedMeasurement], **kwargs: Any
) -> tuple[SmoothedTrajectory, np.ndarray]:
    """The fix-point experiment from the true initial state; returns the path and the fix samples."""
    t = rec.imu_t_ns
    fix_idx = np.arange(0, t.shape[0], round(FIX_EVERY_S * rec.imu_rate_hz))
    tr = reconstruct_path(
        t,
        rec.gyro_rad_s,
        rec.accel_mps2,
        speeds,
        t[fix_idx],
        rec.position_m[rec.imu_truth_index[fix_idx]],
        cfg,
        fix_sigma_m=0.1,
        initial_position_m=rec.position_m[rec.imu_truth_index[0]],
        initial_orientation_wxyz=rec.orientation_wxyz[rec.imu_truth_index[0]],
        initial_velocity_mps=rec.velocity_mps[rec.imu_truth_index[0]],
        **kwargs,
    )
    return tr, fix_idx


def _rmse(rec: SimRecording, tr: SmoothedTrajectory) -> float:
    return float(np.sqrt(np.mean(_errors(rec, tr.t_ns, tr.position_m) ** 2)))


@pytest.mark.parametrize("scenario", ["walk_turns", "stairs"])
def test_exact_speeds_give_the_best_smoothed_path(scenario: str) -> None:
    """With exact window speeds (sigma 0.1 m/s, with parts) the smoothed path beats the constant
    pseudo-speed and no speed, and the old core RTS with the same speeds.

    Measured (120 s, seed 0, RMSE over the whole path): walk_turns none 0.15, constant 0.19, exact
    0.053 m (old RTS with exact speeds 0.50 m); stairs 0.26, 0.20, 0.093 m (old RTS 0.32 m).
    """
    rec = _exact_noise_sim(scenario, 120.0, 0)
    exact_cfg = EkfConfig(speed_mode=SpeedMode.CNN)
    speeds = _exact_speeds(rec, exact_cfg)
    tr, fix_idx = _fix_point(rec, exact_cfg, speeds)
    exact = _rmse(rec, tr)
    none = _rmse(rec, _fix_point(rec, EkfConfig(speed_mode=SpeedMode.NONE), [])[0])
    constant = _rmse(rec, _fix_point(rec, EkfConfig(speed_mode=SpeedMode.CONSTANT), [])[0])
    old = _rmse(rec, _fix_point(rec, exact_cfg, speeds, method="rts")[0])
    print(f"{scenario}: none {none:.3f}, constant {constant:.3f}, exact {exact:.3f}, old RTS {old:.3f} m")
    assert exact < 0.6 * min(none, constant)
    assert exact < 0.5 * old
    assert exact < 0.15
    assert np.all(_errors(rec, tr.t_ns[fix_idx], tr.position_m[fix_idx]) < 0.1)  # fixes honoured


def test_robust_loss_discounts_wrong_speeds() -> None:
    """A tenth of the windows claim standing while walking (as the CNN does on escalators): the
    Huber loss keeps the path near the clean one (measured 0.12 m, clean 0.083 m), plain least
    squares does not (0.61 m)."""
    rec = _exact_noise_sim("walk_turns", 60.0, 0)
    cfg = EkfConfig(speed_mode=SpeedMode.CNN)
    speeds = _exact_speeds(rec, cfg)
    bad = np.random.default_rng(0).choice(len(speeds), size=len(speeds) // 10, replace=False)
    for i in bad:
        speeds[i] = dataclasses.replace(speeds[i], speed_mps=0.0, horizontal_mps=0.0, vertical_mps=0.0)
    robust = _rmse(rec, _fix_point(rec, cfg, speeds)[0])
    plain = _rmse(rec, _fix_point(rec, cfg, speeds, robust_k=None)[0])
    assert robust < 0.2
    assert robust < 0.4 * plain


def test_batch_output_grid_shapes_and_covariance(walk: SimRecording) -> None:
    cfg = EkfConfig()
    tr, _ = _fix_point(walk, cfg, _speeds(walk, cfg, 0))
    n = walk.imu_t_ns.shape[0]
    assert np.array_equal(tr.t_ns, walk.imu_t_ns)
    for name, shape in (
        ("position_m", (n, 3)),
        ("velocity_mps", (n, 3)),
        ("orientation_wxyz", (n, 4)),
        ("accel_bias_mps2", (n, 3)),
        ("gyro_bias_rad_s", (n, 3)),
        ("covariance", (n, 15, 15)),
        ("filtered_position_m", (n, 3)),
        ("filtered_velocity_mps", (n, 3)),
        ("filtered_orientation_wxyz", (n, 4)),
    ):
        value = getattr(tr, name)
        assert value.shape == shape, name
        assert np.all(np.isfinite(value)), name
    np.testing.assert_allclose(np.linalg.norm(tr.orientation_wxyz, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(tr.covariance, np.transpose(tr.covariance, (0, 2, 1)), atol=1e-12)
    assert np.min(np.linalg.eigvalsh(tr.covariance[::50])) > 0.0
    # the filtered fields are the forward filter's (the same pass as the old RTS's)
    rts, _ = _fix_point(walk, cfg, _speeds(walk, cfg, 0), method="rts")
    assert np.array_equal(tr.filtered_position_m, rts.filtered_position_m)
    assert np.array_equal(tr.filtered_orientation_wxyz, rts.filtered_orientation_wxyz)
    # the position is known best at a fix and worst between fixes
    sigma = np.sqrt(np.trace(tr.covariance[:, :3, :3], axis1=1, axis2=2))
    k = round(FIX_EVERY_S * walk.imu_rate_hz)
    assert sigma[k] < 0.1 * np.sqrt(3.0) < sigma[k + k // 2]


def test_zupts_hold_the_velocity_at_stops() -> None:
    rec = _exact_noise_sim("walk_stops", 60.0, 1)
    tr, _ = _fix_point(rec, EkfConfig(speed_mode=SpeedMode.NONE), [])
    k = np.searchsorted(rec.truth_t_ns, tr.t_ns)
    standing = rec.mode[k] == MODE_STANDING
    assert standing.sum() > 1000
    v = np.linalg.norm(tr.velocity_mps[standing] - rec.velocity_mps[k][standing], axis=1)
    print(f"velocity error while standing: RMS {np.sqrt(np.mean(v**2)):.4f} m/s, max {v.max():.3f}")
    assert float(np.sqrt(np.mean(v**2))) < 0.03


def test_gap_in_the_imu_is_bridged(walk: SimRecording) -> None:
    keep = np.ones(walk.imu_t_ns.shape[0], dtype=bool)
    keep[2500:2540] = False  # 0.4 s without samples: a gap for the filter (max_dt_s 0.1)
    t = walk.imu_t_ns[keep]
    fix_idx = np.arange(0, t.shape[0], 1700)
    truth = walk.position_m[walk.imu_truth_index[keep]]
    tr = reconstruct_path(
        t,
        walk.gyro_rad_s[keep],
        walk.accel_mps2[keep],
        [],
        t[fix_idx],
        truth[fix_idx],
        EkfConfig(speed_mode=SpeedMode.NONE),
        initial_orientation_wxyz=walk.orientation_wxyz[0],
        initial_velocity_mps=walk.velocity_mps[0],
    )
    assert np.array_equal(tr.t_ns, t)
    e = np.linalg.norm(tr.position_m - truth, axis=1)
    assert np.all(e[fix_idx] < 0.3)
    assert e[2490:2510].max() < 1.0


def test_still_initialisation_starts_at_the_still_interval(walk: SimRecording) -> None:
    """Without an initial pose the filter starts after its first still interval, at the origin."""
    cfg = EkfConfig(speed_mode=SpeedMode.NONE)
    t = walk.imu_t_ns[:3000]
    tr = reconstruct_path(t, walk.gyro_rad_s[:3000], walk.accel_mps2[:3000], [], [], np.zeros((0, 3)), cfg)
    start = round(cfg.init_still_window_s * cfg.rate_hz) - 1
    assert np.array_equal(tr.t_ns, t[start:])
    assert np.linalg.norm(tr.position_m[0]) < 0.05


def test_interpolation_between_nodes_follows_the_imu() -> None:
    """From exact node states every 0.5 s, the noiseless IMU in between gives the truth (mm)."""
    rec = simulate("swing", 20.0, seed=2, config=SimConfig(noise=ImuNoiseConfig.noiseless()))
    k = rec.imu_truth_index
    states = np.concatenate(
        [
            rec.position_m[k],
            rec.velocity_mps[k],
            rec.orientation_wxyz[k],
            rec.accel_bias_mps2[k],
            rec.gyro_bias_rad_s[k],
        ],
        axis=1,
    )
    t = rec.imu_t_ns
    nodes = np.flatnonzero(t % 500_000_000 == 0)
    nodes = np.unique(np.concatenate([[0], nodes, [t.shape[0] - 1]]))
    imu = np.concatenate([rec.gyro_rad_s, rec.accel_mps2], axis=1)
    out = smoother_graph.interpolate_between_nodes(nodes, states[nodes], t, imu, rec.gravity_mps2)
    assert np.max(np.linalg.norm(out[:, 0:3] - states[:, 0:3], axis=1)) < 2e-3
    assert np.max(np.linalg.norm(out[:, 3:6] - states[:, 3:6], axis=1)) < 2e-2
    np.testing.assert_array_equal(out[nodes], states[nodes])


def _reference_chain(x: np.ndarray, t: np.ndarray, imu: np.ndarray, gravity: float) -> np.ndarray:
    """States (len(t), 16) from ``x`` at ``t[0]`` by :func:`support.ekf_reference.propagate_nominal`."""
    out = np.empty((t.shape[0], 16))
    out[0] = x
    for r in range(1, t.shape[0]):
        dt = (t[r] - t[r - 1]) * 1e-9
        out[r] = propagate_nominal(
            out[r - 1], imu[r - 1, 0:3], imu[r - 1, 3:6], imu[r, 0:3], imu[r, 3:6], dt, gravity
        )
    return out


def test_between_node_propagation_is_the_reference_mechanization() -> None:
    """From each node with its own state and biases, the smoother's states up to the next node are the
    filter's mechanization (:func:`support.ekf_reference.propagate_nominal`) to 1e-12; with the nodes
    on one such chain nothing is corrected and the smoother's output is the chain."""
    rng = np.random.default_rng(7)
    n = 400
    t = np.cumsum(rng.integers(9_000_000, 11_000_000, size=n)).astype(np.int64)
    imu = np.concatenate([rng.normal(size=(n, 3)) * 2.0, rng.normal(size=(n, 3)) * 3.0 + [0, 0, 9.8]], axis=1)
    nodes = np.unique(np.concatenate([[0, 1, 2, n - 1], rng.choice(np.arange(3, n - 1), 12, replace=False)]))
    gravity = 9.806

    def random_state() -> np.ndarray:
        q = quat_exp(rng.normal(size=3))
        return np.concatenate([rng.normal(size=6), q, 0.1 * rng.normal(size=3), 0.01 * rng.normal(size=3)])

    states = np.stack([random_state() for _ in nodes])
    pred, end = propagate_between_nodes(nodes, states, t, imu, gravity)
    for j in range(nodes.shape[0] - 1):
        a, b = int(nodes[j]), int(nodes[j + 1])
        ref = _reference_chain(states[j], t[a : b + 1], imu[a : b + 1], gravity)
        np.testing.assert_allclose(pred[a + 1 : b], ref[1:-1, :10], rtol=0.0, atol=1e-12)
        np.testing.assert_allclose(end[j], ref[-1, :10], rtol=0.0, atol=1e-12)
    chain = _reference_chain(random_state(), t, imu, gravity)
    out = smoother_graph.interpolate_between_nodes(nodes, chain[nodes], t, imu, gravity)
    np.testing.assert_allclose(out, chain, rtol=0.0, atol=1e-12)
    np.testing.assert_array_equal(out[nodes], chain[nodes])


def _numeric_jacobians(factor: Any, values: Any, kinds: dict[int, str]) -> list[np.ndarray]:
    """Central differences of the whitened error over each key's tangent (Pose3 ``[w, nu]``,
    vectors and biases additive)."""

    def perturbed(key: int, delta: np.ndarray) -> Any:
        out = gtsam.Values(values)
        kind = kinds[key]
        if kind == "pose":
            out.update(key, values.atPose3(key).retract(delta))
        elif kind == "vector":
            out.update(key, values.atVector(key) + delta)
        else:
            bias = values.atConstantBias(key).vector() + delta
            out.update(key, gtsam.imuBias.ConstantBias(bias[:3], bias[3:]))
        return out

    jac = []
    for key in factor.keys():  # noqa: SIM118 - a gtsam factor, not a dict
        dim = {"pose": 6, "vector": 3, "bias": 6}[kinds[key]]
        cols = []
        for i in range(dim):
            d = np.zeros(dim)
            d[i] = 1e-6
            hi = factor.whitenedError(perturbed(key, d))
            lo = factor.whitenedError(perturbed(key, -d))
            cols.append((hi - lo) / 2e-6)
        jac.append(np.stack(cols, axis=1))
    return jac


def _random_pose(rng: np.random.Generator) -> Any:
    q = rng.normal(size=4)
    return gtsam.Pose3(gtsam.Rot3(quat_to_rotmat(q / np.linalg.norm(q))), rng.normal(size=3))


@pytest.mark.parametrize("which", ["speed", "prior", "gap"])
def test_factor_jacobians_match_numeric(which: str) -> None:
    rng = np.random.default_rng(4)
    x = [int(gtsam.symbol("x", i)) for i in range(2)]
    v = [int(gtsam.symbol("v", i)) for i in range(2)]
    b = int(gtsam.symbol("b", 0))
    values = gtsam.Values()
    for i in range(2):
        values.insert(x[i], _random_pose(rng))
        values.insert(v[i], rng.normal(size=3))
    values.insert(b, gtsam.imuBias.ConstantBias(0.1 * rng.normal(size=3), 0.01 * rng.normal(size=3)))
    kinds = {x[0]: "pose", x[1]: "pose", v[0]: "vector", v[1]: "vector", b: "bias"}
    if which == "speed":
        masks = np.array([[1.0, 1.0, 0.0], [0.0, 0.0, 1.0]])  # horizontal and vertical parts
        noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([0.1, 0.2]))
        factor = smoother_graph.speed_factor(x[0], x[1], masks, np.array([0.9, 0.2]), noise, 2.0)
    elif which == "prior":  # near the state, where the first-order Jl^-1 of the attitude residual holds
        rot = values.atPose3(x[0]).rotation().matrix() @ quat_to_rotmat(
            quat_exp(np.array([0.01, -0.02, 0.015]))
        )
        x0 = np.concatenate(
            [
                values.atPose3(x[0]).translation() + 0.1,
                values.atVector(v[0]) - 0.1,
                quat_from_rotmat(rot),
                values.atConstantBias(b).vector() + 0.01,
            ]
        )
        factor = smoother_graph.prior_factor(
            (x[0], v[0], b), x0, np.diag(rng.uniform(0.01, 0.1, size=15) ** 2)
        )
    else:  # two poses near each other, likewise
        values.update(x[1], values.atPose3(x[0]).retract(np.array([0.01, 0.02, -0.01, 0.2, 0.1, 0.0])))
        factor = smoother_graph.gap_factor((x[0], v[0]), (x[1], v[1]), 0.3, EkfConfig())
    analytic = factor.linearize(values)
    A, _ = analytic.jacobian()
    numeric = np.concatenate(_numeric_jacobians(factor, values, kinds), axis=1)
    tol = 1e-5 if which == "speed" else 2e-2 * np.max(np.abs(numeric))
    np.testing.assert_allclose(A, numeric, atol=tol)


def test_importing_the_smoother_does_not_import_gtsam() -> None:
    code = (
        "import sys\n"
        "import deep_speed_ins.ekf.smoother, deep_speed_ins.evaluation.run\n"
        "import deep_speed_ins.pipeline.odometry, deep_speed_ins.pipeline.speed\n"
        "assert 'gtsam' not in sys.modules\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_bad_inputs_are_rejected(walk: SimRecording) -> None:
    t, g, a = walk.imu_t_ns[:300], walk.gyro_rad_s[:300], walk.accel_mps2[:300]
    q0 = walk.orientation_wxyz[0]
    with pytest.raises(ConfigError, match="differ in length"):
        reconstruct_path(t, g, a, [], t[:2], np.zeros((3, 3)), initial_orientation_wxyz=q0)
    with pytest.raises(ConfigError, match="at least 2"):
        reconstruct_path(t[:1], g[:1], a[:1], [], [], np.zeros((0, 3)), initial_orientation_wxyz=q0)
    with pytest.raises(ConfigError, match="shape"):
        reconstruct_path(t, g[:-1], a, [], [], np.zeros((0, 3)), initial_orientation_wxyz=q0)
    for sigma in (0.0, -1.0, float("nan")):
        with pytest.raises(ConfigError, match="fix_sigma_m"):
            reconstruct_path(
                t, g, a, [], [], np.zeros((0, 3)), fix_sigma_m=sigma, initial_orientation_wxyz=q0
            )
    with pytest.raises(ConfigError, match="method"):
        reconstruct_path(t, g, a, [], [], np.zeros((0, 3)), method="ukf", initial_orientation_wxyz=q0)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="robust_k"):
        reconstruct_path(t, g, a, [], [], np.zeros((0, 3)), robust_k=0.0, initial_orientation_wxyz=q0)
    moving = slice(500, 800)  # walking: no still interval to initialise from
    with pytest.raises(ConfigError, match="never initialised"):
        reconstruct_path(
            walk.imu_t_ns[moving], walk.gyro_rad_s[moving], walk.accel_mps2[moving], [], [], np.zeros((0, 3))
        )
