"""Smoothing of a recorded IMU pass with window speeds, ZUPTs and position fixes: the fix-point experiment.

:func:`reconstruct_path` runs the forward :class:`~deep_speed_ins.ekf.filter.InsEkf` (its states are the
``filtered_*`` fields and the starting point), then smooths with one of two methods:

``batch`` (default): the maximum a-posteriori trajectory of the filter's measurement model, a
nonlinear least-squares problem solved by Levenberg-Marquardt over a factor graph (gtsam 4.3,
imported lazily). Nodes (pose, velocity, IMU bias) sit at every clone instant (absolute-time multiples
of ``clone_interval_s``), at the first and last sample, at the sample of every applied position fix,
on both sides of every input gap and at the first and last sample of every run of still samples.
Factors:

* between consecutive nodes, a ``CombinedImuFactor``: the preintegrated midpoint samples (the mean of
  two consecutive samples, as the filter's mechanization) with the filter's noise densities and bias
  random walks, gravity ``[0, 0, -gravity_mps2]`` (ENU); across a gap, the filter's gap model (state
  kept, covariance grown by ``gap_*_sigma``) instead;
* a prior on the first node: the filter's initial state and 15x15 covariance (its error convention);
* each window speed on the two position nodes of its window, the filter's model exactly
  (:meth:`InsEkf.on_speed`): ``|dp| / W``, or ``[|dp_xy|, |dp_z|] / W`` with both parts,
  ``[|dp|, part] / W`` with one; variances floored at ``speed_variance_min_mps2``; a component whose
  displacement in the forward pass is shorter than ``speed_min_displacement_m`` is left out, as the
  filter does; a speed below ``zupt_speed_threshold_mps`` adds the filter's speed-ZUPT on the end node;
  mode ``constant``: the filter's constant window speed at every clone instant that is not still;
* every position fix the forward filter applied, as a prior on the position of its node;
* ZUPTs: the still detector's decision at each sample is taken from the forward pass; each still
  sample's ``v = 0`` (sigma ``zupt_sigma_mps``) is applied to the nearest node of its still run, i.e.
  ``m`` still samples give that node a velocity prior of sigma ``zupt_sigma_mps / sqrt(m)``.

Exact: every measurement is modelled as in the filter, at the filter's instants, and the problem is
relinearised until convergence (the filter linearises each speed once, about a displacement whose
transverse uncertainty may be comparable to its length). Approximations that remain: a ZUPT acts on
the nearest node's velocity (within a still run, at most a quarter hop away, where the velocity
barely changes), the preintegration integrates the sample means piecewise-constantly (the filter adds
a second-order coning term: 9 mm apart after 9 s of dead reckoning), the filter's variance floors
and ceilings are not modelled and its chi-square gates are replaced by a robust loss (below;
position fixes the filter rejected are left out), the near-zero rule is decided once on the
filter's track, and the preintegrated IMU increments are corrected for bias changes to first order.

Solving. Levenberg-Marquardt (:func:`_optimize`, QR elimination) from two starts, keeping the lower
cost: the filter run without speeds, and the filter itself. With tight speeds the filter can end up
in another basin (real advio-20 with ground-truth speeds, without the robust loss: 1.22 m path RMSE
from the filter's states, 0.28 m from the first start; on the simulator both starts always agreed).
Relinearising is what matters: one Gauss-Newton step from the filter's states, which is what a
linear smoother about the filter's estimates (such as an RTS over the clone-augmented state) can do
at best, gave 0.19 / 0.48 / 0.38 / 0.23 m on the simulated walk / walk_turns / stairs / swing (exact
speeds, seed 0) and 3.07 m on advio-20 with the CNN speeds, against 0.057 / 0.063 / 0.093 / 0.057 m
and 0.32 m converged; the augmented state (15 + 3 x 11 clones) would also need 18 kB per step
(0.7 GB for 400 s) that the filter does not record.

Robust loss. The filter gates speeds and ZUPTs; the smoother puts a Huber loss (``robust_k``,
default :data:`HUBER_K`, on the whitened residual) on them instead, so that a measurement the fixes
contradict loses weight smoothly: the still detector calls most escalator rides still, and the CNN
predicts standing there. Measured over the 19 ADVIO sequences (shipped model, path RMSE pooled
none / constant / CNN): plain least squares 0.83 / 0.80 / 0.80 m, Huber on the speeds only
0.83 / 0.80 / 0.71 m, on speeds and ZUPTs 0.62 / 0.58 / 0.46 m; on the simulator (18 runs) it
changes the mean by at most 1 mm.

Between nodes, every sample's state is the strapdown prediction from the smoothed node (and its bias)
through the samples, corrected towards the next node: the position and velocity mismatch there is
spread by the cubic Hermite basis (the mean of an integrated random walk pinned at both ends), the
attitude mismatch linearly, the biases are interpolated linearly. ``covariance`` is the marginal
covariance of the smoothed node states in the filter's error convention ``[dp, dv, dtheta, dba, dbg]``
(navigation-frame attitude error), interpolated linearly between nodes. Measured on the simulated
swing walk (exact speeds): the samples between nodes are as accurate as the nodes (0.057 m RMSE);
without the correction 0.058 m, a cubic Hermite through the node positions and velocities 0.080 m,
linear interpolation 0.173 m.

Cost: a 400 s recording (40k samples) with a speed every hop takes about 4 s on one core (both
forward passes about half of it), about 360 MB.

``rts`` (kept for comparison): the error-state Rauch-Tung-Striebel recursion of :func:`rts_smooth` over
the 15-dim core of the filter's record::

    C_k   = P_k|k F_k+1^T P_k+1|k^-1
    x_k|N = x_k|k ⊞ C_k (x_k+1|N ⊟ x_k+1|k)
    P_k|N = P_k|k + C_k (P_k+1|N - P_k+1|k) C_k^T

It treats the core as Markov, ignoring the clone cross-covariances, so the information of the speed
updates (which couple the present to past positions) is carried backwards wrongly: the tighter the
speeds, the worse (real advio-20: 4.4 m path RMSE with ground-truth speeds, 0.56 m with the constant
pseudo-speed; the batch smoother: 0.23 m and 0.32 m, 0.28 m with the CNN speeds).

:func:`reconstruct_path` reproduces the fix-point experiment of Cortés et al. (MLSP 2018): speeds and
position fixes (ground truth every 17 s in the paper), then the smoother.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from deep_speed_ins.ekf.config import EkfConfig, SpeedMode
from deep_speed_ins.ekf.filter import InsEkf
from deep_speed_ins.ekf.layout import boxminus, boxplus
from deep_speed_ins.ekf.records import ForwardRecord, SpeedMeasurement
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

__all__ = ["SmoothedTrajectory", "reconstruct_path", "rts_smooth"]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

_INTEGRATION_VARIANCE = 1e-10  # m^2/s: gtsam's (continuous) integration uncertainty, negligible
_BIAS_RW_VARIANCE_MIN = 1e-16  # a zero bias random walk would make gtsam's bias noise singular
_MAX_ITERATIONS = 20  # per start; converging starts took 4-9 (simulator, advio-20)
_RELATIVE_ERROR_TOL = 1e-6  # stop when an iteration lowers the error by less than this fraction
_LAMBDA_INITIAL = 1e-6
_LAMBDA_MAX = 1e10
HUBER_K = 1.345  # the default robust_k: Huber's 95 %-efficiency threshold


@dataclass(frozen=True, eq=False)
class SmoothedTrajectory:
    """Smoothed (and, for comparison, filtered) states at every recorded step.

    t_ns (n,); position_m, velocity_mps, accel_bias_mps2, gyro_bias_rad_s (n, 3); orientation_wxyz
    (n, 4); covariance (n, 15, 15) of the error ``[dp, dv, dtheta, dba, dbg]`` (method ``batch``: the
    nodes' marginal covariances interpolated linearly between nodes; ``rts``: the smoothed core
    covariance); filtered_position_m, filtered_velocity_mps (n, 3) and filtered_orientation_wxyz
    (n, 4) from the forward pass.
    """

    t_ns: IntArray
    position_m: FloatArray
    velocity_mps: FloatArray
    orientation_wxyz: FloatArray
    accel_bias_mps2: FloatArray
    gyro_bias_rad_s: FloatArray
    covariance: FloatArray
    filtered_position_m: FloatArray
    filtered_velocity_mps: FloatArray
    filtered_orientation_wxyz: FloatArray


def rts_smooth(record: ForwardRecord) -> SmoothedTrajectory:
    """Approximate error-state RTS smoothing of the 15-dim core over ``record`` (module docstring).

    Raises:
        ConfigError: for an empty record.
    """
    n = len(record)
    if n == 0:
        raise ConfigError("rts_smooth: the record is empty (was the filter initialised?)")
    x_post = record.x_post
    x_prior = record.x_prior
    xs = np.empty_like(x_post)
    ps = np.empty((n, 15, 15))
    xs[-1] = x_post[-1]
    ps[-1] = record.posterior_covariance(n - 1)
    for k in range(n - 2, -1, -1):
        p_post = record.posterior_covariance(k)
        p_prior = record.prior_covariance(k + 1)
        F = record.transition(k + 1)
        # C = P_post F^T P_prior^-1, from P_prior C^T = F P_post (P_prior symmetric positive definite)
        C = np.linalg.solve(p_prior, F @ p_post).T
        dx = boxminus(xs[k + 1], x_prior[k + 1])
        xs[k] = boxplus(x_post[k], C @ dx)
        pk = p_post + C @ (ps[k + 1] - p_prior) @ C.T
        ps[k] = 0.5 * (pk + pk.T)
    return SmoothedTrajectory(
        t_ns=record.t_ns,
        position_m=xs[:, 0:3].copy(),
        velocity_mps=xs[:, 3:6].copy(),
        orientation_wxyz=xs[:, 6:10].copy(),
        accel_bias_mps2=xs[:, 10:13].copy(),
        gyro_bias_rad_s=xs[:, 13:16].copy(),
        covariance=ps,
        filtered_position_m=x_post[:, 0:3].copy(),
        filtered_velocity_mps=x_post[:, 3:6].copy(),
        filtered_orientation_wxyz=x_post[:, 6:10].copy(),
    )


# --------------------------------------------------------------------------------------------------
# Forward pass


@dataclass(frozen=True, eq=False)
class _ForwardPass:
    """What the smoother needs from the forward filter, one row per record step (n rows).

    record: the filter's record; imu (n, 6) the raw ``[gyro, accel]`` sample of each step (step 0:
    the sample the filter started at); still (n,) the still detector's decision at each step;
    fixes: (step, position (3,), covariance (3, 3)) of every fix the filter applied; speeds: the
    speeds handed to the filter (mode ``cnn``).
    """

    record: ForwardRecord
    imu: FloatArray
    still: BoolArray
    fixes: list[tuple[int, FloatArray, FloatArray]]
    speeds: list[SpeedMeasurement]


def _forward_pass(  # noqa: PLR0917 - the arguments of reconstruct_path
    t: IntArray,
    g: FloatArray,
    a: FloatArray,
    speeds: Sequence[SpeedMeasurement],
    ft: IntArray,
    fp: FloatArray,
    cfg: EkfConfig,
    fix_cov: FloatArray,
    initial: tuple[FloatArray, FloatArray, FloatArray, ArrayLike | None] | None,
) -> _ForwardPass:
    """Sample by sample (the still decisions are read after each), each speed and fix applied right
    after the first sample at or after its time (speeds: ``t_end``), as the filter would on time."""
    filt = InsEkf(cfg, record=True)
    n = t.shape[0]
    rows: list[int] = []
    still: list[bool] = []
    start = 0
    if initial is not None:
        p0, v0, q0, cov0 = initial
        filt.initialize(int(t[0]), p0, v0, q0, covariance=cov0)
        rows.append(0)
        still.append(False)
        start = 1
    events: list[tuple[int, int, int]] = [(m.t_end_ns, 1, i) for i, m in enumerate(speeds)]
    events += [(int(tf), 0, i) for i, tf in enumerate(ft)]
    events.sort()
    ev_t = np.array([e[0] for e in events], dtype=np.int64)
    # the sample after which each event is applied (events past the last sample stay pending)
    after = np.maximum(np.searchsorted(t, ev_t, side="left"), start - 1) if events else ev_t
    fixes: list[tuple[int, FloatArray, FloatArray]] = []
    q = 0

    def apply_events(i: int) -> None:
        nonlocal q
        while q < len(events) and after[q] <= i:
            _, kind, idx = events[q]
            q += 1
            if not filt.initialized:
                continue
            if kind == 1:
                filt.on_speed(speeds[idx])
            elif filt.on_position_fix(int(ft[idx]), fp[idx], fix_cov).accepted:
                fixes.append((len(rows) - 1, fp[idx].copy(), fix_cov))

    if start == 1:
        apply_events(0)
    for i in range(start, n):
        was_initialized = filt.initialized
        used = filt.on_imu(int(t[i]), g[i], a[i])
        if (used and was_initialized) or (filt.initialized and not was_initialized):
            rows.append(i)
            still.append(filt.is_still)
        apply_events(i)
    record = filt.record
    if len(record) != len(rows):  # the filter's bookkeeping and ours must agree
        raise AssertionError(f"forward pass: {len(record)} record steps for {len(rows)} used samples")
    idx = np.array(rows, dtype=np.int64)
    imu = np.concatenate([g[idx], a[idx]], axis=1)
    used_speeds = list(speeds) if cfg.speed_mode == SpeedMode.CNN else []
    return _ForwardPass(record, imu, np.array(still, dtype=np.bool_), fixes, used_speeds)


# --------------------------------------------------------------------------------------------------
# Batch smoother (gtsam)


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

    return gtsam.Pose3(gtsam.Rot3(quat_to_rotmat(x[6:10])), x[0:3])


def _ekf_jacobian(rot: FloatArray) -> FloatArray:
    """``J`` (15, 15): the filter's error ``[dp, dv, dtheta, dba, dbg]`` from gtsam's tangent
    ``[omega_body, nu_body, dv, dba, dbg]`` of (Pose3, velocity, bias) at attitude ``rot`` (3, 3)."""
    J = np.eye(15)
    J[0:9, 0:9] = 0.0
    J[0:3, 3:6] = rot
    J[3:6, 6:9] = np.eye(3)
    J[6:9, 0:3] = rot
    return J


def _speed_factor(  # noqa: PLR0917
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


def _prior_factor(keys: tuple[int, int, int], x0: FloatArray, P0: FloatArray) -> Any:
    """The filter's initial state ``x0`` (16,) with covariance ``P0`` (15, 15) in its error convention."""
    gtsam = _gtsam()

    r0 = quat_to_rotmat(x0[6:10])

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
        return np.concatenate([pose.translation() - x0[0:3], vel - x0[3:6], e_rot, bias - x0[10:16]])

    return gtsam.CustomFactor(gtsam.noiseModel.Gaussian.Covariance(P0), list(keys), error)


def _gap_factor(keys_a: tuple[int, int], keys_b: tuple[int, int], dt_s: float, cfg: EkfConfig) -> Any:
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


def _valid_speed(m: SpeedMeasurement) -> bool:
    values = [m.speed_mps, m.variance_mps2]
    values += [
        v
        for v in (m.horizontal_mps, m.horizontal_variance_mps2, m.vertical_mps, m.vertical_variance_mps2)
        if v is not None
    ]
    return all(math.isfinite(v) for v in values) and min(values) >= 0.0 and m.variance_mps2 > 0.0


def _node_rows(fw: _ForwardPass, cfg: EkfConfig) -> IntArray:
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
        values.insert(V(j), x[3:6].copy())
        values.insert(B(j), gtsam.imuBias.ConstantBias(x[10:13], x[13:16]))
    return values


def _add_motion_factors(graph: Any, fw: _ForwardPass, cfg: EkfConfig, nodes: IntArray) -> None:
    """The initial prior and, between consecutive nodes, the preintegrated IMU (or the gap model)."""
    gtsam = _gtsam()
    X, V, B = _symbols()
    rec = fw.record
    t = rec.t_ns
    x_post = rec.x_post
    graph.add(_prior_factor((X(0), V(0), B(0)), rec.x_prior[0], rec.prior_covariance(0)))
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
            graph.add(_gap_factor((X(j), V(j)), (X(j + 1), V(j + 1)), float(dt[a]), cfg))
            rw = np.array([rw_a, rw_a, rw_a, rw_g, rw_g, rw_g]) * dt[a]
            noise = gtsam.noiseModel.Diagonal.Variances(rw)
            graph.add(gtsam.BetweenFactorConstantBias(B(j), B(j + 1), gtsam.imuBias.ConstantBias(), noise))
            continue
        bias = gtsam.imuBias.ConstantBias(x_post[a, 10:13], x_post[a, 13:16])
        pim = gtsam.PreintegratedCombinedMeasurements(params, bias)
        for r in range(a, b):
            pim.integrateMeasurement(mid[r, 3:6], mid[r, 0:3], float(dt[r]))
        graph.add(gtsam.CombinedImuFactor(X(j), V(j), X(j + 1), V(j + 1), B(j), B(j + 1), pim))


def _add_speed_factors(
    graph: Any,
    fw: _ForwardPass,
    cfg: EkfConfig,
    nodes: IntArray,
    robust_k: float | None,
) -> None:
    """Window speeds (mode ``cnn``: the given ones, with their speed-ZUPTs; ``constant``: the
    filter's constant speed at every clone instant that is not still)."""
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
        graph.add(_speed_factor(X(js), X(je), masks[keep], z[keep], noise, win))

    speed_zupt = _robust(gtsam.noiseModel.Isotropic.Sigma(3, cfg.speed_zupt_sigma_mps), robust_k)
    for m in fw.speeds:
        if not _valid_speed(m) or m.t_end_ns - m.t_start_ns != cfg.window_ns:
            continue
        js, je = node_of_time.get(m.t_start_ns), node_of_time.get(m.t_end_ns)
        if je is None:
            continue
        if cfg.zupt_enabled and m.speed_mps < cfg.zupt_speed_threshold_mps:
            graph.add(gtsam.PriorFactorVector(V(je), np.zeros(3), speed_zupt))
        if js is not None:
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
    graph: Any, fw: _ForwardPass, cfg: EkfConfig, nodes: IntArray, robust_k: float | None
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
        out[j, 0:3] = pose.translation()
        out[j, 3:6] = result.atVector(V(j))
        out[j, 10:16] = result.atConstantBias(B(j)).vector()
    out[:, 6:10] = quat_from_rotmat(rots)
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
        J = _ekf_jacobian(quat_to_rotmat(states[j, 6:10]))
        P = J @ C @ J.T
        out[j] = 0.5 * (P + P.T)
    return out


def _interpolate(
    nodes: IntArray, states: FloatArray, t: IntArray, imu: FloatArray, gravity_mps2: float
) -> FloatArray:
    """States ``[p, v, q, ba, bg]`` (n, 16) at every step: from each node, the filter's midpoint
    mechanization (:func:`deep_speed_ins.ekf.filter.propagate_nominal`) with the node's bias through the
    samples up to the next node, corrected to meet it (module docstring)."""
    n = t.shape[0]
    out = np.empty((n, 16))
    out[nodes] = states
    a, b = nodes[:-1], nodes[1:]
    length = b - a
    if length.max(initial=0) <= 1:
        return out
    p = states[:-1, 0:3].copy()
    v = states[:-1, 3:6].copy()
    q = states[:-1, 6:10].copy()
    ba = states[:-1, 10:13]
    bg = states[:-1, 13:16]
    g = np.array([0.0, 0.0, -gravity_mps2])
    pred = np.empty((n, 10))  # p, v, q predicted from the node before (rows that are not nodes)
    end_pred = np.empty((a.shape[0], 10))
    for s in range(1, int(length.max()) + 1):
        act = np.flatnonzero(length >= s)
        r = a[act] + s
        dt = ((t[r] - t[r - 1]) * 1e-9)[:, None]
        w0 = imu[r - 1, 0:3] - bg[act]
        w1 = imu[r, 0:3] - bg[act]
        wm = 0.5 * (w0 + w1)
        fm = 0.5 * (imu[r - 1, 3:6] + imu[r, 3:6]) - ba[act]
        phi_h = 0.5 * dt * wm + np.cross(w0, wm) * dt * dt / 48.0
        phi_1 = dt * wm + np.cross(w0, w1) * dt * dt / 12.0
        qa = q[act]
        acc = np.einsum("nij,nj->ni", quat_to_rotmat(quat_mul(qa, quat_exp(phi_h))), fm) + g
        p[act] += v[act] * dt + 0.5 * dt * dt * acc
        v[act] += acc * dt
        q[act] = quat_normalize(quat_mul(qa, quat_exp(phi_1)))
        row = np.concatenate([p[act], v[act], q[act]], axis=1)
        inner = s < length[act]
        pred[r[inner]] = row[inner]
        end_pred[act[~inner]] = row[~inner]
    # mismatch at the next node, spread back over the interval
    dp = states[1:, 0:3] - end_pred[:, 0:3]
    dv = states[1:, 3:6] - end_pred[:, 3:6]
    dth = quat_log(quat_mul(states[1:, 6:10], quat_conj(end_pred[:, 6:10])))
    interior = np.setdiff1d(np.arange(n), nodes)
    j = np.searchsorted(nodes, interior) - 1
    span = ((t[b[j]] - t[a[j]]) * 1e-9)[:, None]
    tau = ((t[interior] - t[a[j]]) * 1e-9)[:, None] / span
    h01 = tau * tau * (3.0 - 2.0 * tau)
    h11 = tau * tau * (tau - 1.0)
    d01 = 6.0 * tau * (1.0 - tau) / span
    d11 = tau * (3.0 * tau - 2.0)
    out[interior, 0:3] = pred[interior, 0:3] + h01 * dp[j] + span * h11 * dv[j]
    out[interior, 3:6] = pred[interior, 3:6] + d01 * dp[j] + d11 * dv[j]
    out[interior, 6:10] = quat_normalize(quat_mul(quat_exp(tau * dth[j]), pred[interior, 6:10]))
    out[interior, 10:16] = (1.0 - tau) * states[j, 10:16] + tau * states[j + 1, 10:16]
    return out


def _batch_smooth(
    fw: _ForwardPass, cfg: EkfConfig, robust_k: float | None, starts: Sequence[FloatArray]
) -> SmoothedTrajectory:
    """The batch smoother over ``fw``, optimised from each of ``starts`` (forward posteriors (n, 16));
    the solution of lowest cost is kept."""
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
    states = _node_states(result, nodes.shape[0])
    xs = _interpolate(nodes, states, t, fw.imu, cfg.gravity_mps2)
    node_cov = _node_covariances(graph, result, states)
    cov = np.empty((t.shape[0], 15, 15))
    cov[nodes] = node_cov
    for j in range(nodes.shape[0] - 1):  # linear between nodes, interval by interval (memory)
        a, b = int(nodes[j]), int(nodes[j + 1])
        tau = ((t[a + 1 : b] - t[a]) / float(t[b] - t[a]))[:, None, None]
        cov[a + 1 : b] = (1.0 - tau) * node_cov[j] + tau * node_cov[j + 1]
    x_post = rec.x_post
    return SmoothedTrajectory(
        t_ns=t,
        position_m=xs[:, 0:3].copy(),
        velocity_mps=xs[:, 3:6].copy(),
        orientation_wxyz=xs[:, 6:10].copy(),
        accel_bias_mps2=xs[:, 10:13].copy(),
        gyro_bias_rad_s=xs[:, 13:16].copy(),
        covariance=cov,
        filtered_position_m=x_post[:, 0:3].copy(),
        filtered_velocity_mps=x_post[:, 3:6].copy(),
        filtered_orientation_wxyz=x_post[:, 6:10].copy(),
    )


def reconstruct_path(  # noqa: PLR0917 - data arrays, then the configuration
    t_ns: ArrayLike,
    gyro_rad_s: ArrayLike,
    accel_mps2: ArrayLike,
    speeds: Sequence[SpeedMeasurement],
    fix_t_ns: ArrayLike,
    fix_position_m: ArrayLike,
    config: EkfConfig | None = None,
    *,
    fix_sigma_m: float = 0.1,
    gate_fixes: bool = False,
    initial_position_m: ArrayLike | None = None,
    initial_velocity_mps: ArrayLike | None = None,
    initial_orientation_wxyz: ArrayLike | None = None,
    initial_covariance: ArrayLike | None = None,
    method: Literal["batch", "rts"] = "batch",
    robust_k: float | None = HUBER_K,
) -> SmoothedTrajectory:
    """Forward pass (IMU, speeds, position fixes) plus smoothing: the fix-point experiment.

    Args:
        t_ns: (n,) grid IMU stamps; gyro_rad_s, accel_mps2: (n, 3).
        speeds: window speeds, each applied when the IMU reaches its ``t_end_ns`` (on time).
        fix_t_ns: (m,) fix times; fix_position_m: (m, 3) navigation-frame positions, each applied with
            covariance ``fix_sigma_m^2 I`` after the first IMU sample at or after its time.
        config: filter configuration (default :class:`EkfConfig`).
        fix_sigma_m: standard deviation of each fix; gate_fixes: whether the fixes are Mahalanobis-gated
            (off by default: in the experiment they are ground truth, to be trusted); the smoother uses
            the fixes the filter applied.
        initial_position_m, initial_velocity_mps, initial_orientation_wxyz, initial_covariance (15, 15):
            with ``initial_orientation_wxyz`` the filter starts at ``t_ns[0]`` from that pose (position
            default: the first fix if it is at ``t_ns[0]``, else the origin; velocity default zero).
            Without it, the filter initialises from the first still interval, in its own frame
            (``config.initial_yaw_rad``, origin at the start): the fixes must then be in that frame.
        method: ``batch`` (the exact smoother) or ``rts`` (the approximate core RTS); module docstring.
        robust_k: method ``batch``: Huber threshold (whitened residual norm) on the measurements the
            filter gates: speeds, speed-ZUPTs and ZUPTs (default :data:`HUBER_K`); None for plain
            least squares.

    Returns:
        The smoothed trajectory, one row per used IMU sample (with ``initial_orientation_wxyz`` the
        first row is ``t_ns[0]``; otherwise the first row is the sample the filter started at).

    Raises:
        ConfigError: for inconsistent or too short inputs, or a filter that never initialised.
    """
    t = np.asarray(t_ns, dtype=np.int64)
    g = np.asarray(gyro_rad_s, dtype=np.float64)
    a = np.asarray(accel_mps2, dtype=np.float64)
    ft = np.asarray(fix_t_ns, dtype=np.int64).reshape(-1)
    fp = np.asarray(fix_position_m, dtype=np.float64).reshape(-1, 3)
    if ft.shape[0] != fp.shape[0]:
        raise ConfigError(f"fix_t_ns ({ft.shape[0]}) and fix_position_m ({fp.shape[0]}) differ in length")
    if t.ndim != 1 or t.shape[0] < 2:
        raise ConfigError("reconstruct_path needs at least 2 IMU samples")
    if g.shape != (t.shape[0], 3) or a.shape != (t.shape[0], 3):
        raise ConfigError(f"gyro and accel must have shape ({t.shape[0]}, 3), got {g.shape} and {a.shape}")
    if not (np.isfinite(fix_sigma_m) and fix_sigma_m > 0.0):
        raise ConfigError(f"fix_sigma_m must be positive, got {fix_sigma_m!r}")
    if method not in ("batch", "rts"):
        raise ConfigError(f"method must be batch or rts, got {method!r}")
    if robust_k is not None and not (math.isfinite(robust_k) and robust_k > 0.0):
        raise ConfigError(f"robust_k must be positive or None, got {robust_k!r}")
    cfg = replace(config if config is not None else EkfConfig(), gate_fix=gate_fixes)
    initial = None
    if initial_orientation_wxyz is not None:
        if initial_position_m is not None:
            p0 = np.asarray(initial_position_m, dtype=np.float64)
        elif ft.shape[0] > 0 and ft[0] == t[0]:
            p0 = fp[0]
        else:
            p0 = np.zeros(3)
        v0 = (
            np.zeros(3)
            if initial_velocity_mps is None
            else np.asarray(initial_velocity_mps, dtype=np.float64)
        )
        initial = (p0, v0, np.asarray(initial_orientation_wxyz, dtype=np.float64), initial_covariance)
    fix_cov = np.eye(3) * fix_sigma_m**2
    fw = _forward_pass(t, g, a, speeds, ft, fp, cfg, fix_cov, initial)
    if len(fw.record) == 0:
        raise ConfigError("reconstruct_path: the filter never initialised (no still interval?)")
    if method == "rts":
        return rts_smooth(fw.record)
    starts = []
    if cfg.speed_mode != SpeedMode.NONE:
        # Another start first: the filter without speeds. With tight speeds the filter can end up far
        # from the optimum (its one-shot linearisations, known overconfidence), in another basin
        # (real advio-20, ground-truth speeds: 1.2 m path RMSE from it, 0.28 m from this start).
        plain = _forward_pass(t, g, a, [], ft, fp, replace(cfg, speed_mode=SpeedMode.NONE), fix_cov, initial)
        if np.array_equal(plain.record.t_ns, fw.record.t_ns):
            starts.append(plain.record.x_post)
        del plain
    starts.append(fw.record.x_post)
    return _batch_smooth(fw, cfg, robust_k, starts)
