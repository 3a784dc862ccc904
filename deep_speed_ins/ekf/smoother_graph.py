"""The exact batch smoother of the fix-point experiment as a gtsam factor graph (gtsam imported on first
use): IMU preintegration between clone-instant nodes, speed factors on node pairs, fixes and ZUPTs,
Huber-robust; then the states between nodes by the filter's mechanisation, corrected to meet the next
node (:func:`interpolate_between_nodes`). The model and its choices: :mod:`deep_speed_ins.ekf.smoother`."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from deep_speed_ins.ekf.compiled import propagate_between_nodes
from deep_speed_ins.ekf.config import EkfConfig, SpeedMode
from deep_speed_ins.ekf.layout import Nominal
from deep_speed_ins.ekf.records import ForwardPass, SpeedMeasurement, VelocityMeasurement
from deep_speed_ins.errors import ConfigError
from deep_speed_ins.geometry import (
    quat_conj,
    quat_exp,
    quat_from_rotmat,
    quat_log,
    quat_mul,
    quat_normalize,
    quat_to_rotmat,
    skew,
)
from deep_speed_ins.units import NS_PER_S

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

_INTEGRATION_VARIANCE = 1e-10  # m^2/s: gtsam's (continuous) integration uncertainty, negligible
_BIAS_RW_VARIANCE_MIN = 1e-16  # a zero bias random walk would make gtsam's bias noise singular
_MAX_ITERATIONS = 20  # per start; converging starts took 4-9 (simulator, advio-20)
_RELATIVE_ERROR_TOL = 1e-6  # stop when an iteration lowers the error by less than this fraction
_LAMBDA_INITIAL = 1e-6
_LAMBDA_MAX = 1e10


def _gtsam() -> Any:
    """The gtsam module, imported on first use (heavy; only the batch smoother needs it)."""
    try:
        import gtsam  # noqa: PLC0415
    except ImportError as err:
        raise ConfigError(
            "the batch smoother needs gtsam (pip install gtsam==4.3.0, requirements/base.txt); "
            "method='rts' runs without it"
        ) from err
    return gtsam


def _symbols() -> tuple[Callable[[int], int], Callable[[int], int], Callable[[int], int]]:
    gtsam = _gtsam()

    return (
        lambda j: int(gtsam.symbol("x", j)),
        lambda j: int(gtsam.symbol("v", j)),
        lambda j: int(gtsam.symbol("b", j)),
    )


def _runs(mask: BoolArray) -> tuple[IntArray, IntArray]:
    """First and last index of every run of True in ``mask`` (n,)."""
    m = np.concatenate([[False], mask, [False]]).astype(np.int8)
    d = np.diff(m)
    return np.flatnonzero(d == 1).astype(np.int64), np.flatnonzero(d == -1).astype(np.int64) - 1


def _pose(x: FloatArray) -> Any:
    gtsam = _gtsam()

    return gtsam.Pose3(gtsam.Rot3(quat_to_rotmat(x[Nominal.ORIENTATION])), x[Nominal.POSITION])


def _ekf_jacobian(rot: FloatArray) -> FloatArray:
    """``J`` (15, 15): the filter's error ``[dp, dv, dtheta, dba, dbg]`` from gtsam's tangent
    ``[omega_body, nu_body, dv, dba, dbg]`` of (Pose3, velocity, bias) at attitude ``rot`` (3, 3)."""
    J = np.eye(15)
    J[0:9, 0:9] = 0.0
    J[0:3, 3:6] = rot
    J[3:6, 6:9] = np.eye(3)
    J[6:9, 0:3] = rot
    return J


def speed_factor(  # noqa: PLR0917
    key_start: int, key_end: int, masks: FloatArray, z: FloatArray, noise: Any, window_s: float
) -> Any:
    """``|mask_i * (p_end - p_start)| / W - z_i`` for every row of ``masks`` (m, 3)."""
    gtsam = _gtsam()

    m = masks.shape[0]
    zero = np.zeros((m, 3))

    def error(this: Any, values: Any, H: list[FloatArray] | None) -> FloatArray:
        ps, pe = values.atPose3(key_start), values.atPose3(key_end)
        dm = masks * (pe.translation() - ps.translation())
        rho = np.linalg.norm(dm, axis=1)
        if H is not None:
            G = dm / (np.maximum(rho, 1e-9)[:, None] * window_s)
            H[0] = np.hstack([zero, -G @ ps.rotation().matrix()])
            H[1] = np.hstack([zero, G @ pe.rotation().matrix()])
        return np.asarray(rho / window_s - z)

    return gtsam.CustomFactor(noise, [key_start, key_end], error)


def velocity_factor(key_start: int, key_end: int, z: FloatArray, noise: Any, window_s: float) -> Any:
    """``R_end^T (p_end - p_start) / W - z`` (3,): the window velocity in the body frame at the end
    (:func:`deep_speed_ins.ekf.update_kernels.velocity_update`), on gtsam's Pose3 tangent
    ``[omega_body, nu_body]``: ``R' = R Exp(omega)``, ``p' = p + R nu``."""
    gtsam = _gtsam()
    zero = np.zeros((3, 3))

    def error(this: Any, values: Any, H: list[FloatArray] | None) -> FloatArray:
        ps, pe = values.atPose3(key_start), values.atPose3(key_end)
        r_e = pe.rotation().matrix()
        hb = r_e.T @ (pe.translation() - ps.translation()) / window_s
        if H is not None:
            H[0] = np.hstack([zero, -r_e.T @ ps.rotation().matrix() / window_s])
            H[1] = np.hstack([skew(hb), np.eye(3) / window_s])
        return np.asarray(hb - z)

    return gtsam.CustomFactor(noise, [key_start, key_end], error)


def prior_factor(keys: tuple[int, int, int], x0: FloatArray, P0: FloatArray) -> Any:
    """The filter's initial state ``x0`` (16,) with covariance ``P0`` (15, 15) in its error convention."""
    gtsam = _gtsam()

    r0 = quat_to_rotmat(x0[Nominal.ORIENTATION])

    def error(this: Any, values: Any, H: list[FloatArray] | None) -> FloatArray:
        pose = values.atPose3(keys[0])
        vel = values.atVector(keys[1])
        bias = values.atConstantBias(keys[2]).vector()
        rot = pose.rotation().matrix()
        e_rot = gtsam.Rot3.Logmap(gtsam.Rot3(rot @ r0.T))
        if H is not None:
            jl_inv = np.eye(3) - 0.5 * skew(e_rot)  # first order of Jl^-1: e_rot = Log(Exp(R w) E)
            hx = np.zeros((15, 6))
            hx[0:3, 3:6] = rot
            hx[6:9, 0:3] = jl_inv @ rot
            hv = np.zeros((15, 3))
            hv[3:6] = np.eye(3)
            hb = np.zeros((15, 6))
            hb[9:15] = np.eye(6)
            H[0], H[1], H[2] = hx, hv, hb
        return np.concatenate(
            [
                pose.translation() - x0[Nominal.POSITION],
                vel - x0[Nominal.VELOCITY],
                e_rot,
                bias - x0[Nominal.BIASES],
            ]
        )

    return gtsam.CustomFactor(gtsam.noiseModel.Gaussian.Covariance(P0), list(keys), error)


def gap_factor(keys_a: tuple[int, int], keys_b: tuple[int, int], dt_s: float, cfg: EkfConfig) -> Any:
    """The filter's gap model: position, velocity and attitude kept, with the ``gap_*`` uncertainty."""
    gtsam = _gtsam()

    sig = np.concatenate(
        [
            np.full(3, cfg.gap_velocity_sigma_mps * dt_s),
            np.full(3, cfg.gap_velocity_sigma_mps),
            np.full(3, cfg.gap_attitude_rate_sigma_rad_s * dt_s),
        ]
    )

    def error(this: Any, values: Any, H: list[FloatArray] | None) -> FloatArray:
        pa, pb = values.atPose3(keys_a[0]), values.atPose3(keys_b[0])
        va, vb = values.atVector(keys_a[1]), values.atVector(keys_b[1])
        ra, rb = pa.rotation().matrix(), pb.rotation().matrix()
        e_rot = gtsam.Rot3.Logmap(gtsam.Rot3(rb @ ra.T))
        if H is not None:
            ha, hb = np.zeros((9, 6)), np.zeros((9, 6))
            ha[0:3, 3:6], hb[0:3, 3:6] = -ra, rb
            ha[6:9, 0:3], hb[6:9, 0:3] = -ra, rb
            hva, hvb = np.zeros((9, 3)), np.zeros((9, 3))
            hva[3:6], hvb[3:6] = -np.eye(3), np.eye(3)
            H[0], H[1], H[2], H[3] = ha, hva, hb, hvb
        return np.concatenate([pb.translation() - pa.translation(), vb - va, e_rot])

    keys = [keys_a[0], keys_a[1], keys_b[0], keys_b[1]]
    return gtsam.CustomFactor(gtsam.noiseModel.Diagonal.Sigmas(sig), keys, error)


def _speed_rows(m: SpeedMeasurement, cfg: EkfConfig) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Masks (k, 3), values (k,) and floored variances (k,) of the components the filter applies
    jointly (:meth:`InsEkf.on_speed`)."""
    vmin = cfg.speed_variance_min_mps2
    rows: list[tuple[tuple[float, float, float], float, float]] = []
    has_h = m.horizontal_mps is not None and m.horizontal_variance_mps2 is not None
    has_v = m.vertical_mps is not None and m.vertical_variance_mps2 is not None
    if not (has_h and has_v):
        rows.append(((1.0, 1.0, 1.0), m.speed_mps, max(m.variance_mps2, vmin)))
    if has_h:
        rows.append(((1.0, 1.0, 0.0), float(m.horizontal_mps), max(float(m.horizontal_variance_mps2), vmin)))  # type: ignore[arg-type]
    if has_v:
        rows.append(((0.0, 0.0, 1.0), float(m.vertical_mps), max(float(m.vertical_variance_mps2), vmin)))  # type: ignore[arg-type]
    return (
        np.array([r[0] for r in rows]),
        np.array([r[1] for r in rows]),
        np.array([r[2] for r in rows]),
    )


def _node_rows(fw: ForwardPass, cfg: EkfConfig) -> IntArray:
    """Steps that get a node (module docstring), sorted."""
    t = fw.record.t_ns
    n = t.shape[0]
    gap = np.flatnonzero(np.diff(t) > round(cfg.max_dt_s * NS_PER_S)) + 1
    fixes = np.array([f[0] for f in fw.fixes], dtype=np.int64)
    clones = np.flatnonzero(t % cfg.clone_interval_ns == 0)
    nodes = [np.array([0, n - 1]), clones, gap - 1, gap, fixes]
    if cfg.zupt_enabled:
        nodes.extend(_runs(fw.still))
    return np.unique(np.concatenate(nodes).astype(np.int64))


def _robust(noise: Any, k: float | None) -> Any:
    """``noise`` with a Huber loss of threshold ``k`` (whitened units), or itself for None."""
    if k is None:
        return noise
    gtsam = _gtsam()
    return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(k), noise)


def _initial_values(x_post: FloatArray, nodes: IntArray) -> Any:
    """A forward filter's posterior ``x_post`` (n, 16) at every node."""
    gtsam = _gtsam()
    X, V, B = _symbols()
    values = gtsam.Values()
    for j, r in enumerate(nodes):
        x = x_post[r]
        values.insert(X(j), _pose(x))
        values.insert(V(j), x[Nominal.VELOCITY].copy())
        values.insert(B(j), gtsam.imuBias.ConstantBias(x[Nominal.ACCEL_BIAS], x[Nominal.GYRO_BIAS]))
    return values


def _add_motion_factors(graph: Any, fw: ForwardPass, cfg: EkfConfig, nodes: IntArray) -> None:
    """The initial prior and, between consecutive nodes, the preintegrated IMU (or the gap model)."""
    gtsam = _gtsam()
    X, V, B = _symbols()
    rec = fw.record
    t = rec.t_ns
    x_post = rec.x_post
    graph.add(prior_factor((X(0), V(0), B(0)), rec.x_prior[0], rec.prior_covariance(0)))
    params = gtsam.PreintegrationCombinedParams.MakeSharedU(cfg.gravity_mps2)
    eye = np.eye(3)
    rw_a = max(cfg.accel_bias_rw_mps2_s_rthz**2, _BIAS_RW_VARIANCE_MIN)
    rw_g = max(cfg.gyro_bias_rw_rad_s2_rthz**2, _BIAS_RW_VARIANCE_MIN)
    params.setAccelerometerCovariance(eye * cfg.accel_noise_density_mps2_rthz**2)
    params.setGyroscopeCovariance(eye * cfg.gyro_noise_density_rad_s_rthz**2)
    params.setIntegrationCovariance(eye * _INTEGRATION_VARIANCE)
    params.setBiasAccCovariance(eye * rw_a)
    params.setBiasOmegaCovariance(eye * rw_g)
    max_dt_ns = round(cfg.max_dt_s * NS_PER_S)
    mid = 0.5 * (fw.imu[1:] + fw.imu[:-1])  # mid[r - 1]: the mean sample of step r
    dt = np.diff(t) * 1e-9
    for j in range(nodes.shape[0] - 1):
        a, b = int(nodes[j]), int(nodes[j + 1])
        if b == a + 1 and t[b] - t[a] > max_dt_ns:
            graph.add(gap_factor((X(j), V(j)), (X(j + 1), V(j + 1)), float(dt[a]), cfg))
            rw = np.array([rw_a, rw_a, rw_a, rw_g, rw_g, rw_g]) * dt[a]
            noise = gtsam.noiseModel.Diagonal.Variances(rw)
            graph.add(gtsam.BetweenFactorConstantBias(B(j), B(j + 1), gtsam.imuBias.ConstantBias(), noise))
            continue
        bias = gtsam.imuBias.ConstantBias(x_post[a, Nominal.ACCEL_BIAS], x_post[a, Nominal.GYRO_BIAS])
        pim = gtsam.PreintegratedCombinedMeasurements(params, bias)
        for r in range(a, b):
            pim.integrateMeasurement(mid[r, 3:6], mid[r, 0:3], float(dt[r]))
        graph.add(gtsam.CombinedImuFactor(X(j), V(j), X(j + 1), V(j + 1), B(j), B(j + 1), pim))


def _add_speed_factors(
    graph: Any,
    fw: ForwardPass,
    cfg: EkfConfig,
    nodes: IntArray,
    robust_k: float | None,
) -> None:
    """Window speeds (mode ``cnn``: the given ones, with their speed-ZUPTs; ``velocity``: the window
    velocities, with theirs; ``constant``: the filter's constant speed at every clone instant that is
    not still)."""
    gtsam = _gtsam()
    X, V, _ = _symbols()
    t = fw.record.t_ns
    x_post = fw.record.x_post
    node_of_time = {int(t[r]): j for j, r in enumerate(nodes) if t[r] % cfg.clone_interval_ns == 0}
    win = cfg.window_ns / NS_PER_S

    def add(js: int, je: int, masks: FloatArray, z: FloatArray, var: FloatArray) -> None:
        d = x_post[nodes[je], 0:3] - x_post[nodes[js], 0:3]
        keep = np.linalg.norm(masks * d, axis=1) >= cfg.speed_min_displacement_m  # the filter's rule
        if not keep.any():
            return
        noise = _robust(gtsam.noiseModel.Diagonal.Variances(var[keep]), robust_k)
        graph.add(speed_factor(X(js), X(je), masks[keep], z[keep], noise, win))

    speed_zupt = _robust(gtsam.noiseModel.Isotropic.Sigma(3, cfg.speed_zupt_sigma_mps), robust_k)
    velocity_mode = cfg.speed_mode == SpeedMode.VELOCITY
    for given in fw.speeds:
        m: SpeedMeasurement | VelocityMeasurement = given
        if velocity_mode and isinstance(given, SpeedMeasurement) and given.velocity is not None:
            m = given.velocity  # what the filter applied (OdometryPipeline.push_speed)
        if m.invalid_reason() is not None or m.t_end_ns - m.t_start_ns != cfg.window_ns:
            continue
        js, je = node_of_time.get(m.t_start_ns), node_of_time.get(m.t_end_ns)
        if je is None:
            continue
        if cfg.zupt_enabled and m.speed_mps < cfg.zupt_speed_threshold_mps:
            graph.add(gtsam.PriorFactorVector(V(je), np.zeros(3), speed_zupt))
        if js is None:
            continue
        if isinstance(m, VelocityMeasurement):
            noise = _robust(gtsam.noiseModel.Gaussian.Covariance(m.covariance_mps2), robust_k)
            graph.add(velocity_factor(X(js), X(je), m.velocity_body_mps, noise, win))
        else:
            add(js, je, *_speed_rows(m, cfg))
    if cfg.speed_mode == SpeedMode.CONSTANT:
        ones = np.ones((1, 3))
        z = np.array([cfg.constant_speed_mps])
        var = np.array([cfg.constant_speed_sigma_mps**2])
        for te, je in node_of_time.items():
            js = node_of_time.get(te - cfg.window_ns)
            if js is not None and not fw.still[nodes[je]]:
                add(js, je, ones, z, var)


def _add_fix_and_zupt_factors(
    graph: Any, fw: ForwardPass, cfg: EkfConfig, nodes: IntArray, robust_k: float | None
) -> None:
    """The applied position fixes on their nodes; each still sample's ZUPT on the nearest node (of
    its still run: the runs' first and last samples are nodes)."""
    gtsam = _gtsam()
    X, V, _ = _symbols()
    node_index = {int(r): j for j, r in enumerate(nodes)}
    for r, p, cov in fw.fixes:
        graph.add(gtsam.GPSFactor(X(node_index[r]), p, gtsam.noiseModel.Gaussian.Covariance(cov)))
    if not cfg.zupt_enabled:
        return
    still_rows = np.flatnonzero(fw.still)
    k = np.searchsorted(nodes, still_rows)  # nodes[k] >= row (the last row is a node)
    before = nodes[np.maximum(k - 1, 0)]
    nearest = np.where(nodes[k] - still_rows <= still_rows - before, k, k - 1)
    count = np.bincount(nearest, minlength=nodes.shape[0])
    for j in np.flatnonzero(count):
        sigma = cfg.zupt_sigma_mps / math.sqrt(float(count[j]))
        noise = gtsam.noiseModel.Isotropic.Sigma(3, sigma)
        graph.add(gtsam.PriorFactorVector(V(int(j)), np.zeros(3), _robust(noise, robust_k)))


def _optimize(graph: Any, values: Any, dims: Sequence[tuple[int, int]]) -> Any:
    """Levenberg-Marquardt from ``values``; ``dims``: (key, tangent dimension) of every variable.

    The loop is here rather than in ``gtsam.LevenbergMarquardtOptimizer`` because gtsam hands its
    own ``Values`` to the Python factors (the speeds, the prior) as a copy, once per factor and
    evaluation: 10x slower on a 400 s recording. Each step is the Gauss-Newton step (damping 0)
    while it lowers the error; a failed step is retried with damping ``lambda I``, ``lambda``
    growing tenfold from ``_LAMBDA_INITIAL``, and shrinking tenfold after each success.
    """
    error = graph.error(values)
    ordering = None
    lam = 0.0
    for _ in range(_MAX_ITERATIONS):
        linear = graph.linearize(values)
        while True:
            bayes_tree, ordering = _eliminate(_damped(linear, dims, lam), ordering)
            trial = values.retract(bayes_tree.optimize())
            trial_error = graph.error(trial)
            if trial_error <= error:
                break
            lam = _LAMBDA_INITIAL if lam == 0.0 else 10.0 * lam
            if lam > _LAMBDA_MAX:
                return values
        converged = error - trial_error <= _RELATIVE_ERROR_TOL * error
        values, error = trial, trial_error
        lam = 0.0 if lam <= _LAMBDA_INITIAL else 0.1 * lam
        if converged:
            break
    return values


def _eliminate(linear: Any, ordering: Any = None) -> tuple[Any, Any]:
    """QR elimination of a GaussianFactorGraph into a Bayes tree (COLAMD ordering, computed when
    None); returns the tree and the ordering.

    QR, not gtsam's default Cholesky: the information matrix squares the condition number, and a
    one-step IMU interval (a fix or the first sample right next to a clone instant) next to
    unobserved drift makes Cholesky fail where QR on the whitened Jacobians does not.
    """
    gtsam = _gtsam()
    if ordering is None:
        ordering = gtsam.Ordering.ColamdGaussianFactorGraph(linear)
    return linear.eliminateMultifrontal(ordering, gtsam.EliminateQR), ordering


def _damped(linear: Any, dims: Sequence[tuple[int, int]], lam: float) -> Any:
    """``linear`` (a GaussianFactorGraph) plus ``lam I`` on every variable (``lam`` 0: itself)."""
    if lam <= 0.0:
        return linear
    gtsam = _gtsam()
    system = linear.clone()
    unit = {dim: gtsam.noiseModel.Unit.Create(dim) for dim in {d for _, d in dims}}
    for key, dim in dims:
        system.add(gtsam.JacobianFactor(key, math.sqrt(lam) * np.eye(dim), np.zeros(dim), unit[dim]))
    return system


def _node_states(result: Any, count: int) -> FloatArray:
    """Nominal states ``[p, v, q_wxyz, ba, bg]`` (count, 16) of the optimised nodes."""
    X, V, B = _symbols()
    out = np.empty((count, 16))
    rots = np.empty((count, 3, 3))
    for j in range(count):
        pose = result.atPose3(X(j))
        rots[j] = pose.rotation().matrix()
        out[j, Nominal.POSITION] = pose.translation()
        out[j, Nominal.VELOCITY] = result.atVector(V(j))
        out[j, Nominal.BIASES] = result.atConstantBias(B(j)).vector()
    out[:, Nominal.ORIENTATION] = quat_from_rotmat(rots)
    return out


def _node_covariances(graph: Any, result: Any, states: FloatArray) -> FloatArray:
    """Marginal covariances (count, 15, 15) of the nodes at the optimum ``result``, in the filter's
    error convention."""
    X, V, B = _symbols()
    bayes_tree, _ = _eliminate(graph.linearize(result))
    count = states.shape[0]
    out = np.empty((count, 15, 15))
    for j in range(count):
        C = bayes_tree.jointMarginalCovariance([X(j), V(j), B(j)]).fullMatrix()  # in this key order
        J = _ekf_jacobian(quat_to_rotmat(states[j, Nominal.ORIENTATION]))
        P = J @ C @ J.T
        out[j] = 0.5 * (P + P.T)
    return out


def interpolate_between_nodes(
    nodes: IntArray, states: FloatArray, t: IntArray, imu: FloatArray, gravity_mps2: float
) -> FloatArray:
    """States ``[p, v, q, ba, bg]`` (n, 16) at every step: from each node, the filter's midpoint
    mechanization (:func:`deep_speed_ins.ekf.kernels.propagate_between_nodes`) with the node's bias
    through the samples up to the next node, corrected to meet it (module docstring)."""
    n = t.shape[0]
    out = np.empty((n, 16))
    out[nodes] = states
    a, b = nodes[:-1], nodes[1:]
    length = b - a
    if length.max(initial=0) <= 1:
        return out
    pred, end_pred = propagate_between_nodes(
        np.ascontiguousarray(nodes, dtype=np.int64),
        np.ascontiguousarray(states, dtype=np.float64),
        np.ascontiguousarray(t, dtype=np.int64),
        np.ascontiguousarray(imu, dtype=np.float64),
        float(gravity_mps2),
    )
    # mismatch at the next node, spread back over the interval
    dp = states[1:, Nominal.POSITION] - end_pred[:, Nominal.POSITION]
    dv = states[1:, Nominal.VELOCITY] - end_pred[:, Nominal.VELOCITY]
    dth = quat_log(quat_mul(states[1:, Nominal.ORIENTATION], quat_conj(end_pred[:, Nominal.ORIENTATION])))
    interior = np.setdiff1d(np.arange(n), nodes)
    j = np.searchsorted(nodes, interior) - 1
    span = ((t[b[j]] - t[a[j]]) * 1e-9)[:, None]
    tau = ((t[interior] - t[a[j]]) * 1e-9)[:, None] / span
    h01 = tau * tau * (3.0 - 2.0 * tau)
    h11 = tau * tau * (tau - 1.0)
    d01 = 6.0 * tau * (1.0 - tau) / span
    d11 = tau * (3.0 * tau - 2.0)
    out[interior, Nominal.POSITION] = pred[interior, Nominal.POSITION] + h01 * dp[j] + span * h11 * dv[j]
    out[interior, Nominal.VELOCITY] = pred[interior, Nominal.VELOCITY] + d01 * dp[j] + d11 * dv[j]
    out[interior, Nominal.ORIENTATION] = quat_normalize(
        quat_mul(quat_exp(tau * dth[j]), pred[interior, Nominal.ORIENTATION])
    )
    out[interior, Nominal.BIASES] = (1.0 - tau) * states[j, Nominal.BIASES] + tau * states[
        j + 1, Nominal.BIASES
    ]
    return out


def batch_smooth(
    fw: ForwardPass, cfg: EkfConfig, robust_k: float | None, starts: Sequence[FloatArray]
) -> tuple[FloatArray, FloatArray, float]:
    """The batch smoother over ``fw``, optimised from each of ``starts`` (forward posteriors (n, 16));
    the solution of lowest cost is kept: its states (n, 16), covariances (n, 15, 15) and cost (the
    graph's error)."""
    gtsam = _gtsam()
    rec = fw.record
    t = rec.t_ns
    nodes = _node_rows(fw, cfg)
    graph = gtsam.NonlinearFactorGraph()
    _add_motion_factors(graph, fw, cfg, nodes)
    _add_speed_factors(graph, fw, cfg, nodes, robust_k)
    _add_fix_and_zupt_factors(graph, fw, cfg, nodes, robust_k)
    X, V, B = _symbols()
    dims = [(key(j), dim) for j in range(nodes.shape[0]) for key, dim in ((X, 6), (V, 3), (B, 6))]
    results = [_optimize(graph, _initial_values(x, nodes), dims) for x in starts]
    result = min(results, key=graph.error)
    cost = float(graph.error(result))
    states = _node_states(result, nodes.shape[0])
    xs = interpolate_between_nodes(nodes, states, t, fw.imu, cfg.gravity_mps2)
    node_cov = _node_covariances(graph, result, states)
    cov = np.empty((t.shape[0], 15, 15))
    cov[nodes] = node_cov
    for j in range(nodes.shape[0] - 1):  # linear between nodes, interval by interval (memory)
        a, b = int(nodes[j]), int(nodes[j + 1])
        tau = ((t[a + 1 : b] - t[a]) / float(t[b] - t[a]))[:, None, None]
        cov[a + 1 : b] = (1.0 - tau) * node_cov[j] + tau * node_cov[j + 1]
    return xs, cov, cost
