"""Numba kernels of the error-state EKF: IMU step and propagation; :mod:`deep_speed_ins.ekf.filter`
is the public interface.

The whole filter state lives in two flat buffers so that a snapshot is two ``copy()`` calls and a
kernel call unboxes few arguments (every field and offset: :mod:`deep_speed_ins.ekf.layout`):

* ``fstate`` (float64): the nominal core ``x`` (16: position, velocity, ``q_nb`` wxyz, accelerometer
  bias, gyroscope bias), the cloned positions (3 per clone, oldest first), the covariance ``P`` stored
  ``(nmax, nmax)`` row-major with the active ``n = 15 + 3 * n_clones`` block top-left, the previous IMU
  sample, the still-detector ring buffer, NIS statistics and the scratch the forward-pass recorder reads.
* ``istate`` (int64): state time, clone count, detector ring state, clone times and the timeline counters.

``arrivals`` (int64) holds the arrival counters and the input-log write position: those are never rolled
back. ``fparams``/``iparams`` hold the configuration and the buffer layout
(:func:`deep_speed_ins.ekf.layout.build_buffers`).

Error state (15 + 3 clones): ``[dp, dv, dtheta, dba, dbg, dc_0, ...]`` with the attitude error a
rotation about the navigation axes, ``q_true = exp(dtheta) ⊗ q``.

Nominal propagation (:func:`nominal_step`, run by :func:`_propagate` and, from each node of the batch
smoother, by :func:`propagate_between_nodes`) is the package's one midpoint mechanisation: the midpoint
step of the test reference ``support.strapdown.strapdown_step`` with the bias-corrected means of two
consecutive samples and a coning term; ``F`` is its exact Jacobian (tested against the numpy reference
``support.ekf_reference`` and finite differences through boxplus). The measurement updates are in
:mod:`deep_speed_ins.ekf.update_kernels`, the scalar helpers in :mod:`deep_speed_ins.ekf.kernel_math`.

Every IMU entry point (:func:`imu_one`, :func:`imu_run`) runs the same inner step :func:`_entry`.
"""

# numba kernels take positional parameters only (no keyword-only arguments in nopython mode)
# ruff: noqa: PLR0917

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from deep_speed_ins.ekf.kernel_math import (
    cov_view,
    jit,
    mm3_into,
    qexp,
    qmul,
    qnormalize,
    right_jacobian_into,
    rotmat,
    scaled_into,
    skew_into,
    skew_mul,
)
from deep_speed_ins.ekf.layout import (
    ARRIVAL_DT_NONPOSITIVE,
    ARRIVAL_IMU_IN,
    ARRIVAL_LOG_SEQ,
    ARRIVAL_NON_FINITE,
    CORE_DIM,
    COUNTER_CLONES,
    COUNTER_DIVERGENCE_RESETS,
    COUNTER_GAPS,
    COUNTER_OFF_GRID,
    COUNTER_STEPS,
    COUNTER_STILL_SAMPLES,
    COUNTER_ZUPT_GATED,
    COUNTER_ZUPT_VETOED,
    COUNTER_ZUPTS,
    E_ATT,
    E_BA,
    E_BG,
    E_VEL,
    FLAG_CLONE,
    FLAG_GAP,
    FLAG_USED,
    FLAG_ZUPT,
    FPARAM_CEIL,
    FPARAM_CONST_SPEED,
    FPARAM_CONST_VAR,
    FPARAM_DIV_BA,
    FPARAM_DIV_BG,
    FPARAM_DIV_SPEED,
    FPARAM_GAP_ATT_RATE_VAR,
    FPARAM_GAP_VEL_VAR,
    FPARAM_GRAVITY,
    FPARAM_INIT_VAR_BA,
    FPARAM_INIT_VAR_BG,
    FPARAM_STILL_ACC_STD,
    FPARAM_STILL_GYRO,
    FPARAM_VAR_A,
    FPARAM_VAR_BA,
    FPARAM_VAR_BG,
    FPARAM_VAR_G,
    FPARAM_ZUPT_VAR,
    IPARAM_CLONE_NS,
    IPARAM_GATE_ZUPT,
    IPARAM_KEEP_NS,
    IPARAM_LOG_CAP,
    IPARAM_MAX_CLONES,
    IPARAM_MAX_DIM,
    IPARAM_MAX_DT_NS,
    IPARAM_MODE,
    IPARAM_OBS_CONSTRAINED,
    IPARAM_OFF_CLONE_TIMES,
    IPARAM_OFF_CLONES,
    IPARAM_OFF_COUNTERS,
    IPARAM_OFF_NULLSPACE,
    IPARAM_OFF_PREV,
    IPARAM_OFF_SCRATCH,
    IPARAM_OFF_STILL,
    IPARAM_PERIOD_NS,
    IPARAM_RECORD,
    IPARAM_STILL_LEN,
    IPARAM_WINDOW_NS,
    IPARAM_ZUPT_ENABLED,
    ISTATE_HAVE_PREV,
    ISTATE_N_CLONES,
    ISTATE_SPEED_GATE_RUN,
    ISTATE_STILL,
    ISTATE_STILL_COUNT,
    ISTATE_STILL_IDX,
    ISTATE_TIME_NS,
    ISTATE_ZUPT_VETO_UNTIL,
    KIND_CONSTANT,
    KIND_ZUPT,
    MODE_CONSTANT,
    MODE_NONE,
    NOMINAL_DIM,
    SCRATCH_F,
    SCRATCH_P_POST,
    SCRATCH_P_PRIOR,
    SCRATCH_X_POST,
    SCRATCH_X_PRIOR,
    X_BA,
    X_BG,
    X_POS,
    X_QUAT,
    X_VEL,
)
from deep_speed_ins.ekf.update_kernels import (
    clamp_core,
    nullspace_init,
    speed_update,
    zupt_update,
)

__all__ = [
    "add_clone",
    "imu_one",
    "imu_run",
    "nominal_step",
    "propagate_between_nodes",
    "work_buffer",
]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

# --------------------------------------------------------------------------------------------------
# Propagation


@jit
def _left_mul_f(
    dt: float,
    fvt: FloatArray,
    fva: FloatArray,
    fvg: FloatArray,
    ftg: FloatArray,
    src: FloatArray,
    ncol: int,
    dst: FloatArray,
) -> None:
    """``dst[:15, :ncol] = F @ src[:15, :ncol]`` using the block structure of ``F``.

    The position rows of ``F`` are ``dt`` times the velocity rows' increment over two
    (``F_p* = dt/2 F_v*`` for the attitude and bias columns), so each column needs the velocity
    increment once: ``dp' = dp + dt dv + dt/2 (dv' - dv)``.
    """
    half_dt = 0.5 * dt
    for j in range(ncol):
        t0, t1, t2 = src[6, j], src[7, j], src[8, j]
        a0, a1, a2 = src[9, j], src[10, j], src[11, j]
        g0, g1, g2 = src[12, j], src[13, j], src[14, j]
        for i in range(3):
            inc = (
                fvt[i, 0] * t0
                + fvt[i, 1] * t1
                + fvt[i, 2] * t2
                + fva[i, 0] * a0
                + fva[i, 1] * a1
                + fva[i, 2] * a2
                + fvg[i, 0] * g0
                + fvg[i, 1] * g1
                + fvg[i, 2] * g2
            )
            sv = src[3 + i, j]
            dst[i, j] = src[i, j] + dt * sv + half_dt * inc
            dst[3 + i, j] = sv + inc
            dst[6 + i, j] = src[6 + i, j] + ftg[i, 0] * g0 + ftg[i, 1] * g1 + ftg[i, 2] * g2
        for i in range(9, 15):
            dst[i, j] = src[i, j]


WK_BASE = 27 + 16 * 9 + 2 * 225
"""Doubles of :func:`_propagate`'s work buffer before its ``(15, n)`` block: ``WK_BASE + 15 * nmax``."""


@jit
def work_buffer(iparams: IntArray) -> FloatArray:
    """The scratch :func:`_propagate` needs for this layout (one per kernel call, reused per sample)."""
    return np.empty(WK_BASE + 18 * iparams[IPARAM_MAX_DIM] + 1)


@jit
def _oc_prepare(
    fstate: FloatArray, istate: IntArray, iparams: IntArray, P: FloatArray, n: int, wk: FloatArray
) -> None:
    """Before ``P`` is propagated: ``z = P w`` and ``w^T P w`` into the work buffer, with ``w`` the yaw
    axis of the attitude error (see :func:`_oc_transition`)."""
    nmax = iparams[IPARAM_MAX_DIM]
    base = WK_BASE + 15 * nmax
    z = wk[base : base + nmax]
    for i in range(n):
        z[i] = P[i, 8]
    wk[base + 3 * nmax] = P[8, 8]


@jit
def _oc_transition(
    fstate: FloatArray,
    istate: IntArray,
    iparams: IntArray,
    P: FloatArray,
    n: int,
    dt: float,
    fvt: FloatArray,
    fva: FloatArray,
    fvg: FloatArray,
    ftg: FloatArray,
    wk: FloatArray,
    record: bool,
) -> None:
    """Observability-constrained transition (Hesch et al., IEEE T-RO 2014): ``F`` is changed as little
    as possible, ``F' = F - u w^T``, so that it maps the previous prior's nullspace ``N_old`` onto this
    prior's ``N_new`` (:func:`nullspace_init`, both analytic). Without an update in between
    ``F N_old = N_new`` holds exactly; after one, the estimate has jumped and the plain ``F`` would carry
    the covariance's unobservable direction to a place the measurements then observe (the EKF's
    spurious yaw information). ``P <- F' P F'^T = F P F^T - u y^T - y u^T + (w^T P w) u u^T`` with
    ``y = F P w`` (``P w`` from :func:`_oc_prepare`); ``N_new`` is stored for the updates of this sample
    and the next transition."""
    nmax = iparams[IPARAM_MAX_DIM]
    base = WK_BASE + 15 * nmax
    off_n = iparams[IPARAM_OFF_NULLSPACE]
    z = wk[base : base + nmax]
    y = wk[base + nmax : base + 2 * nmax]
    u = wk[base + 2 * nmax : base + 3 * nmax]
    s = wk[base + 3 * nmax]
    src = np.empty((15, 2))
    dst = np.empty((15, 2))
    for i in range(CORE_DIM):
        src[i, 0] = fstate[off_n + i]
        src[i, 1] = z[i]
    _left_mul_f(dt, fvt, fva, fvg, ftg, src, 2, dst)
    for i in range(CORE_DIM):
        u[i] = dst[i, 0]
        y[i] = dst[i, 1]
    for i in range(CORE_DIM, n):
        u[i] = fstate[off_n + i]
        y[i] = z[i]
    nullspace_init(fstate, istate, iparams)
    for i in range(n):
        u[i] -= fstate[off_n + i]
    if record:  # the recorded core transition is F' = F - u w^T (rows 9..14 of u are zero)
        scr = iparams[IPARAM_OFF_SCRATCH] + SCRATCH_F
        for i in range(9):
            fstate[scr + 15 * i + 8] -= u[i]
    for i in range(n):
        for j in range(n):
            P[i, j] += -u[i] * y[j] - y[i] * u[j] + s * u[i] * u[j]


@jit
def _m3(wk: FloatArray, k: int) -> FloatArray:
    """The ``k``-th (3, 3) matrix of the work buffer."""
    return wk[27 + 9 * k : 36 + 9 * k].reshape((3, 3))


@jit
def nominal_step(
    x: FloatArray,
    w0: FloatArray,
    w1: FloatArray,
    f0: FloatArray,
    f1: FloatArray,
    dt: float,
    gravity: float,
    wk: FloatArray,
    rh: FloatArray,
    r1: FloatArray,
) -> None:
    """The package's one midpoint mechanisation: position, velocity and ``q_nb`` of the nominal core
    ``x`` (``X_POS`` ... ``X_BG``: the filter's ``fstate`` or one ``(16,)`` state) over ``dt`` between the
    (gyro, accel) samples ``w0, f0`` and ``w1, f1`` with ``x``'s biases; the biases stay.

    Leaves in ``wk`` what the Jacobian of :func:`_propagate` reads: the bias-corrected rates ``a0``
    (0:3), ``a1`` (3:6), their mean ``wm`` (6:9), the mean specific force ``f`` (9:12), the half- and
    full-step rotation vectors ``ph`` (12:15), ``p1`` (15:18), the mid-step specific force in the
    navigation frame ``fn`` (18:21), and in ``rh`` and ``r1`` (3, 3) the mid-step attitude
    ``R(q ⊗ exp(ph))`` and the new one ``R(q_new)`` (views of ``wk``, :func:`_m3` 0 and 1, that the
    caller makes once).
    """
    a0 = wk[0:3]
    a1 = wk[3:6]
    wm = wk[6:9]
    f = wk[9:12]
    for i in range(3):
        a0[i] = w0[i] - x[X_BG + i]
        a1[i] = w1[i] - x[X_BG + i]
        wm[i] = 0.5 * (a0[i] + a1[i])
        f[i] = 0.5 * (f0[i] + f1[i]) - x[X_BA + i]
    # rotation vectors of the half and the full step, with the coning terms of a linear rate
    c12 = dt * dt / 12.0
    c48 = dt * dt / 48.0
    ph = wk[12:15]
    p1 = wk[15:18]
    ph[0] = 0.5 * dt * wm[0] + c48 * (a0[1] * wm[2] - a0[2] * wm[1])
    ph[1] = 0.5 * dt * wm[1] + c48 * (a0[2] * wm[0] - a0[0] * wm[2])
    ph[2] = 0.5 * dt * wm[2] + c48 * (a0[0] * wm[1] - a0[1] * wm[0])
    p1[0] = dt * wm[0] + c12 * (a0[1] * a1[2] - a0[2] * a1[1])
    p1[1] = dt * wm[1] + c12 * (a0[2] * a1[0] - a0[0] * a1[2])
    p1[2] = dt * wm[2] + c12 * (a0[0] * a1[1] - a0[1] * a1[0])
    qw, qx, qy, qz = x[X_QUAT], x[X_QUAT + 1], x[X_QUAT + 2], x[X_QUAT + 3]
    hw, hx, hy, hz = qexp(ph[0], ph[1], ph[2])
    mw, mx, my, mz = qmul(qw, qx, qy, qz, hw, hx, hy, hz)
    ew, ex, ey, ez = qexp(p1[0], p1[1], p1[2])
    nw, nx, ny, nz = qmul(qw, qx, qy, qz, ew, ex, ey, ez)
    nw, nx, ny, nz = qnormalize(nw, nx, ny, nz)
    rotmat(mw, mx, my, mz, rh)
    rotmat(nw, nx, ny, nz, r1)
    fn = wk[18:21]
    for i in range(3):
        fn[i] = rh[i, 0] * f[0] + rh[i, 1] * f[1] + rh[i, 2] * f[2]
    acc0 = fn[0]
    acc1 = fn[1]
    acc2 = fn[2] - gravity
    half_dt2 = 0.5 * dt * dt
    vx, vy, vz = x[X_VEL], x[X_VEL + 1], x[X_VEL + 2]
    x[X_POS] += vx * dt + half_dt2 * acc0
    x[X_POS + 1] += vy * dt + half_dt2 * acc1
    x[X_POS + 2] += vz * dt + half_dt2 * acc2
    x[X_VEL] = vx + acc0 * dt
    x[X_VEL + 1] = vy + acc1 * dt
    x[X_VEL + 2] = vz + acc2 * dt
    x[X_QUAT], x[X_QUAT + 1], x[X_QUAT + 2], x[X_QUAT + 3] = nw, nx, ny, nz


@jit
def propagate_between_nodes(
    nodes: IntArray, states: FloatArray, t_ns: IntArray, imu: FloatArray, gravity: float
) -> tuple[FloatArray, FloatArray]:
    """:func:`nominal_step` from each node ``j`` (``states[j]``, (m, 16)) with its biases through the
    samples ``imu`` (n, 6: gyro, accel) at ``t_ns`` (n,) up to node ``j + 1``.

    Returns ``[p, v, q]`` (n, 10) at the rows strictly between nodes (other rows unset) and (m - 1, 10)
    at each next node, as reached from the node before.
    """
    pred = np.empty((t_ns.shape[0], 10))
    end = np.empty((max(nodes.shape[0] - 1, 0), 10))
    wk = np.empty(54)
    rh = _m3(wk, 0)
    r1 = _m3(wk, 1)
    x = np.empty(NOMINAL_DIM)
    for j in range(nodes.shape[0] - 1):
        x[:] = states[j]
        a, b = nodes[j], nodes[j + 1]
        for r in range(a + 1, b + 1):
            dt = (t_ns[r] - t_ns[r - 1]) * 1e-9
            u0, u1 = imu[r - 1], imu[r]
            nominal_step(x, u0[0:3], u1[0:3], u0[3:6], u1[3:6], dt, gravity, wk, rh, r1)
            if r < b:
                pred[r] = x[:10]
        end[j] = x[:10]
    return pred, end


@jit
def _propagate(
    fstate: FloatArray,
    istate: IntArray,
    fparams: FloatArray,
    iparams: IntArray,
    w0: FloatArray,
    w1: FloatArray,
    f0: FloatArray,
    f1: FloatArray,
    dt: float,
    record: bool,
    wk: FloatArray,
) -> None:
    """Nominal midpoint step (:func:`nominal_step`) and ``P <- F P F^T + Q`` (clone blocks: ``F P_xc``;
    ``P_cc`` unchanged).

    ``wk`` (:func:`work_buffer`) holds every temporary, so a step allocates nothing.
    """
    rh = _m3(wk, 0)
    r1 = _m3(wk, 1)
    nominal_step(fstate, w0, w1, f0, f1, dt, fparams[FPARAM_GRAVITY], wk, rh, r1)
    a0 = wk[0:3]
    a1 = wk[3:6]
    wm = wk[6:9]
    ph = wk[12:15]
    p1 = wk[15:18]
    fn = wk[18:21]
    c12 = dt * dt / 12.0
    c48 = dt * dt / 48.0

    # Jacobian blocks (derivation in ekf.propagation_jacobian). d(phi)/d(bg):
    # half step -dt/2 I + [wm - a0]x dt^2/48, full step -dt I - [a0 - a1]x dt^2/12.
    dh = _m3(wk, 2)
    d1 = _m3(wk, 3)
    u = wk[21:24]
    e = wk[24:27]
    for i in range(3):
        u[i] = c48 * (wm[i] - a0[i])
        e[i] = -c12 * (a0[i] - a1[i])
    skew_into(u, dh)
    skew_into(e, d1)
    for i in range(3):
        dh[i, i] -= 0.5 * dt
        d1[i, i] -= dt
    kk = _m3(wk, 15)
    jr_h = _m3(wk, 4)
    right_jacobian_into(ph[0], ph[1], ph[2], jr_h, kk)
    jr_1 = _m3(wk, 5)
    right_jacobian_into(p1[0], p1[1], p1[2], jr_1, kk)
    tmp = _m3(wk, 6)
    rjd_h = _m3(wk, 7)
    mm3_into(rh, jr_h, tmp)
    mm3_into(tmp, dh, rjd_h)  # d(theta_half)/d(bg)
    dfn = _m3(wk, 8)
    skew_mul(fn, rjd_h, dfn)  # -d(fn)/d(bg)
    sk = _m3(wk, 9)
    skew_into(fn, sk)  # [fn]x
    fvt = _m3(wk, 10)
    scaled_into(sk, -dt, fvt)
    fva = _m3(wk, 11)
    scaled_into(rh, -dt, fva)
    fvg = _m3(wk, 12)
    scaled_into(dfn, -dt, fvg)
    ftg = _m3(wk, 14)
    mm3_into(r1, jr_1, tmp)
    mm3_into(tmp, d1, ftg)

    P = cov_view(fstate, iparams)
    n = CORE_DIM + 3 * istate[ISTATE_N_CLONES]
    if iparams[IPARAM_OBS_CONSTRAINED] != 0:
        _oc_prepare(fstate, istate, iparams, P, n, wk)
    M = wk[WK_BASE : WK_BASE + 15 * n].reshape((15, n))
    _left_mul_f(dt, fvt, fva, fvg, ftg, P, n, M)  # F P[:15, :n]
    T = wk[171:396].reshape((15, 15))
    for i in range(CORE_DIM):
        for j in range(15):
            T[i, j] = M[j, i]  # (F P_xx)^T = P_xx F^T
    C = wk[396:621].reshape((15, 15))
    _left_mul_f(dt, fvt, fva, fvg, ftg, T, 15, C)  # F P_xx F^T
    for i in range(CORE_DIM):
        for j in range(15):
            P[i, j] = 0.5 * (C[i, j] + C[j, i])
        for j in range(CORE_DIM, n):
            P[i, j] = M[i, j]
            P[j, i] = M[i, j]
    var_a = fparams[FPARAM_VAR_A]
    qpp = var_a * dt * dt * dt / 3.0
    qpv = var_a * dt * dt / 2.0
    qvv = var_a * dt
    qtt = fparams[FPARAM_VAR_G] * dt
    qaa = fparams[FPARAM_VAR_BA] * dt
    qgg = fparams[FPARAM_VAR_BG] * dt
    for i in range(3):
        P[i, i] += qpp
        P[i, 3 + i] += qpv
        P[3 + i, i] += qpv
        P[E_VEL + i, E_VEL + i] += qvv
        P[E_ATT + i, E_ATT + i] += qtt
        P[E_BA + i, E_BA + i] += qaa
        P[E_BG + i, E_BG + i] += qgg
    if record:
        scr = iparams[IPARAM_OFF_SCRATCH] + SCRATCH_F
        for i in range(225):
            fstate[scr + i] = 0.0
        for i in range(CORE_DIM):
            fstate[scr + 16 * i] = 1.0
        for i in range(3):
            fstate[scr + 15 * i + 3 + i] = dt
            for k in range(3):
                fstate[scr + 15 * i + 6 + k] = 0.5 * dt * fvt[i, k]
                fstate[scr + 15 * i + 9 + k] = 0.5 * dt * fva[i, k]
                fstate[scr + 15 * i + 12 + k] = 0.5 * dt * fvg[i, k]
                fstate[scr + 15 * (3 + i) + 6 + k] = fvt[i, k]
                fstate[scr + 15 * (3 + i) + 9 + k] = fva[i, k]
                fstate[scr + 15 * (3 + i) + 12 + k] = fvg[i, k]
                fstate[scr + 15 * (6 + i) + 12 + k] = ftg[i, k]
    if iparams[IPARAM_OBS_CONSTRAINED] != 0:
        _oc_transition(fstate, istate, iparams, P, n, dt, fvt, fva, fvg, ftg, wk, record)


@jit
def _gap(
    fstate: FloatArray, istate: IntArray, fparams: FloatArray, iparams: IntArray, dt: float, record: bool
) -> None:
    """An input gap: nothing is integrated; the covariance grows by the configured gap uncertainty."""
    P = cov_view(fstate, iparams)
    gv = fparams[FPARAM_GAP_VEL_VAR]
    ga = fparams[FPARAM_GAP_ATT_RATE_VAR] * dt * dt
    for i in range(3):
        P[i, i] += gv * dt * dt
        P[E_VEL + i, E_VEL + i] += gv
        P[E_ATT + i, E_ATT + i] += ga
        P[E_BA + i, E_BA + i] += fparams[FPARAM_VAR_BA] * dt
        P[E_BG + i, E_BG + i] += fparams[FPARAM_VAR_BG] * dt
    istate[ISTATE_STILL_COUNT] = 0
    istate[ISTATE_STILL_IDX] = 0
    if record:
        scr = iparams[IPARAM_OFF_SCRATCH] + SCRATCH_F
        for i in range(225):
            fstate[scr + i] = 0.0
        for i in range(CORE_DIM):
            fstate[scr + 16 * i] = 1.0


@jit
def _still_push(
    fstate: FloatArray, istate: IntArray, fparams: FloatArray, iparams: IntArray, w: FloatArray, f: FloatArray
) -> bool:
    """Add a sample to the detector window; still when the window is full, the accelerometer's
    ``sqrt(total variance + |newer-half mean - older-half mean|^2)`` (per-axis variances summed) is
    at most ``FPARAM_STILL_ACC_STD`` and every bias-corrected gyro norm is at most ``FPARAM_STILL_GYRO``.

    The decision is for the newest sample, at the end of the window. A smooth start of walking is an
    acceleration trend, which the spread alone reaches late (with it, the fitted simulator's starts
    were called still for up to ~0.6 s, at up to 0.85 m/s); the trend shifts the half means at once."""
    ns = iparams[IPARAM_STILL_LEN]
    off = iparams[IPARAM_OFF_STILL]
    idx = istate[ISTATE_STILL_IDX]
    base = off + 6 * idx
    for i in range(3):
        fstate[base + i] = w[i]
        fstate[base + 3 + i] = f[i]
    istate[ISTATE_STILL_IDX] = (idx + 1) % ns
    if istate[ISTATE_STILL_COUNT] < ns:
        istate[ISTATE_STILL_COUNT] += 1
    if istate[ISTATE_STILL_COUNT] < ns:
        return False
    thr_g2 = fparams[FPARAM_STILL_GYRO] * fparams[FPARAM_STILL_GYRO]
    m0 = m1 = m2 = 0.0
    for k in range(ns):
        b = off + 6 * k
        g2 = 0.0
        for i in range(3):
            e = fstate[b + i] - fstate[X_BG + i]
            g2 += e * e
        m0 += fstate[b + 3]
        m1 += fstate[b + 4]
        m2 += fstate[b + 5]
        if g2 > thr_g2:
            return False
    m0 /= ns
    m1 /= ns
    m2 /= ns
    var = 0.0
    for k in range(ns):
        b = off + 6 * k + 3
        e0 = fstate[b] - m0
        e1 = fstate[b + 1] - m1
        e2 = fstate[b + 2] - m2
        var += e0 * e0
        var += e1 * e1
        var += e2 * e2
    var /= ns
    nh = ns // 2
    h0 = h1 = h2 = 0.0
    for j in range(nh):
        b = off + 6 * ((idx - j + ns) % ns) + 3
        h0 += fstate[b]
        h1 += fstate[b + 1]
        h2 += fstate[b + 2]
    h0 = 2.0 * (h0 / nh - m0)  # newer-half mean minus older-half mean (even ns)
    h1 = 2.0 * (h1 / nh - m1)
    h2 = 2.0 * (h2 / nh - m2)
    var += h0 * h0 + h1 * h1 + h2 * h2
    return bool(var <= fparams[FPARAM_STILL_ACC_STD] * fparams[FPARAM_STILL_ACC_STD])


@jit
def _diverged(fstate: FloatArray, istate: IntArray, fparams: FloatArray, iparams: IntArray) -> bool:
    """Whether the estimate has left what a handheld device can do: a non-finite state or core
    variance, a speed above ``FPARAM_DIV_SPEED``, or a bias component beyond ``FPARAM_DIV_BA`` /
    ``FPARAM_DIV_BG``."""
    P = cov_view(fstate, iparams)
    for i in range(NOMINAL_DIM):
        if not math.isfinite(fstate[i]):
            return True
    for i in range(CORE_DIM):
        if not math.isfinite(P[i, i]):
            return True
    if (
        fstate[X_VEL] * fstate[X_VEL]
        + fstate[X_VEL + 1] * fstate[X_VEL + 1]
        + fstate[X_VEL + 2] * fstate[X_VEL + 2]
        > fparams[FPARAM_DIV_SPEED] * fparams[FPARAM_DIV_SPEED]
    ):
        return True
    for i in range(3):
        if abs(fstate[X_BA + i]) > fparams[FPARAM_DIV_BA] or abs(fstate[X_BG + i]) > fparams[FPARAM_DIV_BG]:
            return True
    return False


@jit
def _divergence_reset(fstate: FloatArray, istate: IntArray, fparams: FloatArray, iparams: IntArray) -> None:
    """Start the kinematics over where the filter has diverged (:func:`_diverged`), keeping position,
    attitude and clones: velocity 0 with the gap's velocity variance, biases 0 with their initial
    variances, their cross-covariances dropped. A non-finite attitude or position is replaced too
    (identity attitude, origin) with large variances. Counted in ``COUNTER_DIVERGENCE_RESETS``."""
    P = cov_view(fstate, iparams)
    n = CORE_DIM + 3 * istate[ISTATE_N_CLONES]
    bad_pose = False
    for i in range(10):
        if not math.isfinite(fstate[i]):
            bad_pose = True
    for i in range(CORE_DIM):
        if not math.isfinite(P[i, i]):
            bad_pose = True
    if bad_pose:
        for i in range(n):
            for j in range(n):
                P[i, j] = 0.0
        for i in range(3):
            fstate[i] = 0.0
            P[i, i] = fparams[FPARAM_CEIL]
            P[E_ATT + i, E_ATT + i] = fparams[FPARAM_CEIL + 2]
        fstate[X_QUAT], fstate[X_QUAT + 1], fstate[X_QUAT + 2], fstate[X_QUAT + 3] = 1.0, 0.0, 0.0, 0.0
        off_c = iparams[IPARAM_OFF_CLONES]
        for j in range(istate[ISTATE_N_CLONES]):
            for i in range(3):
                fstate[off_c + 3 * j + i] = 0.0
                P[CORE_DIM + 3 * j + i, CORE_DIM + 3 * j + i] = fparams[FPARAM_CEIL]
    for i in range(3, 6):
        fstate[i] = 0.0
    for i in range(10, 16):
        fstate[i] = 0.0
    for i in range(3, 15):
        if 6 <= i < 9:
            continue
        for j in range(n):
            P[i, j] = 0.0
            P[j, i] = 0.0
    for i in range(3):
        P[E_VEL + i, E_VEL + i] = fparams[FPARAM_GAP_VEL_VAR]
        P[E_BA + i, E_BA + i] = fparams[FPARAM_INIT_VAR_BA]
        P[E_BG + i, E_BG + i] = fparams[FPARAM_INIT_VAR_BG]
    istate[ISTATE_SPEED_GATE_RUN] = 0
    istate[iparams[IPARAM_OFF_COUNTERS] + COUNTER_DIVERGENCE_RESETS] += 1
    nullspace_init(fstate, istate, iparams)


@jit
def add_clone(fstate: FloatArray, istate: IntArray, iparams: IntArray, t_ns: int) -> None:
    """Drop clones older than ``t_ns - IPARAM_KEEP_NS``, then clone the position at ``t_ns`` (newest last)."""
    P = cov_view(fstate, iparams)
    nc = istate[ISTATE_N_CLONES]
    off_ct = iparams[IPARAM_OFF_CLONE_TIMES]
    off_c = iparams[IPARAM_OFF_CLONES]
    oldest = t_ns - iparams[IPARAM_KEEP_NS]
    drop = 0
    while drop < nc and istate[off_ct + drop] < oldest:
        drop += 1
    if nc - drop >= iparams[IPARAM_MAX_CLONES]:
        drop = nc - iparams[IPARAM_MAX_CLONES] + 1
    if drop > 0:
        keep = nc - drop
        n_new = CORE_DIM + 3 * keep
        for i in range(n_new):
            oi = i if i < CORE_DIM else i + 3 * drop
            for j in range(n_new):
                oj = j if j < CORE_DIM else j + 3 * drop
                P[i, j] = P[oi, oj]
        off_n = iparams[IPARAM_OFF_NULLSPACE]
        for j in range(keep):
            istate[off_ct + j] = istate[off_ct + j + drop]
            for i in range(3):
                fstate[off_c + 3 * j + i] = fstate[off_c + 3 * (j + drop) + i]
                fstate[off_n + CORE_DIM + 3 * j + i] = fstate[off_n + CORE_DIM + 3 * (j + drop) + i]
        nc = keep
    n = CORE_DIM + 3 * nc
    i0 = n
    off_n = iparams[IPARAM_OFF_NULLSPACE]
    for i in range(3):
        fstate[off_c + 3 * nc + i] = fstate[i]
        fstate[off_n + n + i] = fstate[off_n + i]
    for i in range(3):
        for j in range(n):
            P[i0 + i, j] = P[i, j]
            P[j, i0 + i] = P[j, i]
        for j in range(3):
            P[i0 + i, i0 + j] = P[i, j]
    istate[off_ct + nc] = t_ns
    istate[ISTATE_N_CLONES] = nc + 1
    istate[iparams[IPARAM_OFF_COUNTERS] + COUNTER_CLONES] += 1


@jit
def _save_core(fstate: FloatArray, iparams: IntArray, x_off: int, p_off: int) -> None:
    P = cov_view(fstate, iparams)
    base = iparams[IPARAM_OFF_SCRATCH]
    for i in range(NOMINAL_DIM):
        fstate[base + x_off + i] = fstate[i]
    for i in range(CORE_DIM):
        for j in range(15):
            fstate[base + p_off + 15 * i + j] = P[i, j]


@jit
def _step(
    fstate: FloatArray,
    istate: IntArray,
    fparams: FloatArray,
    iparams: IntArray,
    t_ns: int,
    w: FloatArray,
    f: FloatArray,
    wk: FloatArray,
) -> int:
    """One valid sample (finite, later than the state time): propagate or bridge a gap, detect
    stillness and apply a ZUPT, clone at clone instants (and the constant speed in that mode)."""
    tc = iparams[IPARAM_OFF_COUNTERS]
    record = iparams[IPARAM_RECORD] != 0
    if t_ns % iparams[IPARAM_PERIOD_NS] != 0:
        istate[tc + COUNTER_OFF_GRID] += 1
    if record:
        _save_core(fstate, iparams, SCRATCH_X_POST, SCRATCH_P_POST)
    dt_ns = t_ns - istate[ISTATE_TIME_NS]
    dt = dt_ns * 1e-9
    off_prev = iparams[IPARAM_OFF_PREV]
    if dt_ns > iparams[IPARAM_MAX_DT_NS]:
        _gap(fstate, istate, fparams, iparams, dt, record)
        istate[tc + COUNTER_GAPS] += 1
        status = FLAG_USED | FLAG_GAP
    else:
        if istate[ISTATE_HAVE_PREV] != 0:
            w0 = fstate[off_prev : off_prev + 3]  # read before the sample is stored there below
            f0 = fstate[off_prev + 3 : off_prev + 6]
        else:
            w0 = w
            f0 = f
        _propagate(fstate, istate, fparams, iparams, w0, w, f0, f, dt, record, wk)
        istate[tc + COUNTER_STEPS] += 1
        status = FLAG_USED
    # both leave P exactly symmetric; only the variance bounds remain to apply
    clamp_core(cov_view(fstate, iparams), CORE_DIM + 3 * istate[ISTATE_N_CLONES], istate, fparams, iparams)
    if record:
        _save_core(fstate, iparams, SCRATCH_X_PRIOR, SCRATCH_P_PRIOR)
    for i in range(3):
        fstate[off_prev + i] = w[i]
        fstate[off_prev + 3 + i] = f[i]
    istate[ISTATE_HAVE_PREV] = 1
    istate[ISTATE_TIME_NS] = t_ns
    still = _still_push(fstate, istate, fparams, iparams, w, f)
    istate[ISTATE_STILL] = 1 if still else 0
    if still:
        istate[tc + COUNTER_STILL_SAMPLES] += 1
        if iparams[IPARAM_ZUPT_ENABLED] != 0 and t_ns <= istate[ISTATE_ZUPT_VETO_UNTIL]:
            istate[tc + COUNTER_ZUPT_VETOED] += 1
        elif iparams[IPARAM_ZUPT_ENABLED] != 0:
            res = zupt_update(
                fstate,
                istate,
                fparams,
                iparams,
                fparams[FPARAM_ZUPT_VAR],
                KIND_ZUPT,
                iparams[IPARAM_GATE_ZUPT] != 0,
            )
            if res == 1:
                istate[tc + COUNTER_ZUPTS] += 1
                status |= FLAG_ZUPT
                if iparams[IPARAM_OBS_CONSTRAINED] != 0:
                    nullspace_init(
                        fstate, istate, iparams
                    )  # see _oc_transition: a ZUPT's jump is not constrained
            elif res == 0:
                istate[tc + COUNTER_ZUPT_GATED] += 1
    if t_ns % iparams[IPARAM_CLONE_NS] == 0:
        if iparams[IPARAM_MODE] != MODE_NONE and _diverged(
            fstate, istate, fparams, iparams
        ):  # mode none: the pure INS
            _divergence_reset(fstate, istate, fparams, iparams)
        add_clone(fstate, istate, iparams, t_ns)
        status |= FLAG_CLONE
        if iparams[IPARAM_MODE] == MODE_CONSTANT and not still:
            z = np.full(3, fparams[FPARAM_CONST_SPEED])
            var = np.full(3, fparams[FPARAM_CONST_VAR])
            use = np.zeros(3, dtype=np.int64)
            use[0] = 1
            out = np.empty(5)
            speed_update(
                fstate,
                istate,
                fparams,
                iparams,
                t_ns - iparams[IPARAM_WINDOW_NS],
                t_ns,
                z,
                var,
                use,
                KIND_CONSTANT,
                out,
            )
    return status


@jit
def _entry(
    fstate: FloatArray,
    istate: IntArray,
    arrivals: IntArray,
    fparams: FloatArray,
    iparams: IntArray,
    t_ns: int,
    w: FloatArray,
    f: FloatArray,
    log_t: IntArray,
    log_u: FloatArray,
    live: bool,
    wk: FloatArray,
) -> int:
    """Validate one sample, run :func:`_step`, and (live) count it and append it to the input log.

    Returns the step status (> 0), -1 for a non-finite sample, -2 for ``dt <= 0``.
    """
    if live:
        arrivals[ARRIVAL_IMU_IN] += 1
    ok = True
    for i in range(3):
        if not (math.isfinite(w[i]) and math.isfinite(f[i])):
            ok = False
    if not ok:
        if live:
            arrivals[ARRIVAL_NON_FINITE] += 1
        return -1
    if t_ns <= istate[ISTATE_TIME_NS]:
        if live:
            arrivals[ARRIVAL_DT_NONPOSITIVE] += 1
        return -2
    status = _step(fstate, istate, fparams, iparams, t_ns, w, f, wk)
    if live:
        cap = iparams[IPARAM_LOG_CAP]
        k = arrivals[ARRIVAL_LOG_SEQ] % cap
        log_t[k] = t_ns
        for i in range(3):
            log_u[k, i] = w[i]
            log_u[k, 3 + i] = f[i]
        arrivals[ARRIVAL_LOG_SEQ] += 1
    return status


@jit
def imu_one(
    fstate: FloatArray,
    istate: IntArray,
    arrivals: IntArray,
    fparams: FloatArray,
    iparams: IntArray,
    t_ns: int,
    gx: float,
    gy: float,
    gz: float,
    ax: float,
    ay: float,
    az: float,
    log_t: IntArray,
    log_u: FloatArray,
) -> int:
    """One live sample given as scalars (the per-sample path); returns the :func:`_entry` status."""
    w = np.empty(3)
    f = np.empty(3)
    w[0], w[1], w[2] = gx, gy, gz
    f[0], f[1], f[2] = ax, ay, az
    return _entry(
        fstate, istate, arrivals, fparams, iparams, t_ns, w, f, log_t, log_u, True, work_buffer(iparams)
    )


@jit
def imu_run(
    fstate: FloatArray,
    istate: IntArray,
    arrivals: IntArray,
    fparams: FloatArray,
    iparams: IntArray,
    t_ns: IntArray,
    u: FloatArray,
    start: int,
    stop_t_ns: int,
    status: IntArray,
    log_t: IntArray,
    log_u: FloatArray,
    live: bool,
    out_x: FloatArray,
    out_p: FloatArray,
) -> int:
    """:func:`imu_run` that also stores, when ``out_x`` (n, 16) and ``out_p`` (n, 15, 15) have ``n``
    rows (0 rows: nothing stored), the nominal core state and the core covariance after each used
    sample (status > 0) at its row: what :meth:`InsEkf.nominal_state` / ``covariance`` return after
    the per-sample call, so a caller needs no Python per sample."""
    n = t_ns.shape[0]
    save = out_x.shape[0] == n and out_p.shape[0] == n
    P = cov_view(fstate, iparams)
    i = start
    w = np.empty(3)
    f = np.empty(3)
    wk = work_buffer(iparams)
    while i < n:
        for k in range(3):
            w[k] = u[i, k]
            f[k] = u[i, 3 + k]
        st = _entry(fstate, istate, arrivals, fparams, iparams, t_ns[i], w, f, log_t, log_u, live, wk)
        status[i] = st
        if save and st > 0:
            for k in range(16):
                out_x[i, k] = fstate[k]
            for r in range(15):
                for c in range(15):
                    out_p[i, r, c] = P[r, c]
        i += 1
        if st > 0 and ((st & FLAG_CLONE) != 0 or t_ns[i - 1] >= stop_t_ns):
            break
    return i
