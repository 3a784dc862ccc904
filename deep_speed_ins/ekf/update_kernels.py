"""Measurement-update kernels of the EKF: the Joseph-form sparse update, ZUPT, position fix, window
speed (iterated), the observability-constrained Jacobian, and the variance bounds they enforce.

Buffers and their fields: :mod:`deep_speed_ins.ekf.layout`. Entry points for the filter:
:func:`zupt_update`, :func:`fix_update`, :func:`speed_update`, :func:`nullspace_init`.
"""

# numba kernels take positional parameters only (no keyword-only arguments in nopython mode)
# ruff: noqa: PLR0917

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from deep_speed_ins.ekf.kernel_math import (
    chol_apply,
    cholesky_solve,
    cov_view,
    jit,
    qexp,
    qmul,
    qnormalize,
    rotmat,
)
from deep_speed_ins.ekf.layout import (
    CORE_DIM,
    COUNTER_CEIL,
    COUNTER_CONST_APPLIED,
    COUNTER_CONST_GATED,
    COUNTER_CONST_NEAR_ZERO,
    COUNTER_FIX_APPLIED,
    COUNTER_FIX_GATED,
    COUNTER_FLOOR,
    COUNTER_SPEED_APPLIED,
    COUNTER_SPEED_GATED,
    COUNTER_SPEED_NEAR_ZERO,
    COUNTER_SPEED_NO_CLONE,
    COUNTER_SPEED_RECOVERIES,
    COUNTER_UPDATE_ILL,
    COUNTER_VELOCITY_APPLIED,
    COUNTER_VELOCITY_GATED,
    COUNTER_VELOCITY_NO_CLONE,
    E_ATT,
    E_POS,
    E_VEL,
    FPARAM_CEIL,
    FPARAM_FLOOR,
    FPARAM_GATE,
    FPARAM_MIN_DISP,
    FPARAM_WINDOW_S,
    FPARAM_ZUPT_VETO,
    IPARAM_CLONE_NS,
    IPARAM_GATE_FIX,
    IPARAM_GATE_RECOVERY,
    IPARAM_MAX_DIM,
    IPARAM_OBS_CONSTRAINED,
    IPARAM_OFF_CLONE_TIMES,
    IPARAM_OFF_CLONES,
    IPARAM_OFF_COUNTERS,
    IPARAM_OFF_NULLSPACE,
    IPARAM_OFF_STATS,
    ISTATE_N_CLONES,
    ISTATE_SPEED_GATE_RUN,
    ISTATE_ZUPT_VETO_UNTIL,
    KIND_CONSTANT,
    KIND_FIX,
    KIND_SPEED,
    KIND_VELOCITY,
    SPEED_APPLIED,
    SPEED_GATED,
    SPEED_ILL,
    SPEED_NEAR_ZERO,
    SPEED_NO_CLONE,
    STATS_SIZE,
    X_BA,
    X_POS,
    X_QUAT,
    X_VEL,
)

__all__ = [
    "clamp_core",
    "fix_update",
    "nullspace_init",
    "speed_update",
    "update_sparse",
    "velocity_update",
    "zupt_update",
]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


@jit
def _enforce_bounds(fstate: FloatArray, istate: IntArray, fparams: FloatArray, iparams: IntArray) -> None:
    """Symmetrise the active covariance and clamp the core variances to their floors and ceilings.

    A ceiling scales row and column ``i`` by ``sqrt(ceil / P_ii)`` (a congruence, so ``P`` stays
    positive semi-definite); a floor raises ``P_ii`` (adding a positive diagonal term).
    """
    P = cov_view(fstate, iparams)
    n = CORE_DIM + 3 * istate[ISTATE_N_CLONES]
    for i in range(n):
        for j in range(i + 1, n):
            s = 0.5 * (P[i, j] + P[j, i])
            P[i, j] = s
            P[j, i] = s
    clamp_core(P, n, istate, fparams, iparams)


@jit
def clamp_core(P: FloatArray, n: int, istate: IntArray, fparams: FloatArray, iparams: IntArray) -> None:
    """Keep the core variances between their floors and ceilings (see :func:`_enforce_bounds`)."""
    tc = iparams[IPARAM_OFF_COUNTERS]
    for i in range(CORE_DIM):
        blk = i // 3
        ceil = fparams[FPARAM_CEIL + blk]
        if P[i, i] > ceil:
            s = math.sqrt(ceil / P[i, i])
            for j in range(n):
                P[i, j] *= s
                P[j, i] *= s
            P[i, i] = ceil
            istate[tc + COUNTER_CEIL] += 1
        floor = fparams[FPARAM_FLOOR + blk]
        if P[i, i] < floor:
            P[i, i] = floor
            istate[tc + COUNTER_FLOOR] += 1


@jit
def _inject(fstate: FloatArray, istate: IntArray, iparams: IntArray, dx: FloatArray) -> None:
    """``x <- x ⊞ dx`` for the core and the clones; the quaternion is renormalised."""
    for i in range(6):
        fstate[i] += dx[i]
    dw, dxq, dyq, dzq = qexp(dx[6], dx[7], dx[8])
    w, x, y, z = qmul(
        dw, dxq, dyq, dzq, fstate[X_QUAT], fstate[X_QUAT + 1], fstate[X_QUAT + 2], fstate[X_QUAT + 3]
    )
    fstate[X_QUAT], fstate[X_QUAT + 1], fstate[X_QUAT + 2], fstate[X_QUAT + 3] = qnormalize(w, x, y, z)
    for i in range(6):
        fstate[X_BA + i] += dx[9 + i]
    off_c = iparams[IPARAM_OFF_CLONES]
    for i in range(3 * istate[ISTATE_N_CLONES]):
        fstate[off_c + i] += dx[CORE_DIM + i]


@jit
def _stat(fstate: FloatArray, iparams: IntArray, kind: int, nis: float) -> None:
    off = iparams[IPARAM_OFF_STATS] + 3 * kind
    fstate[off] = nis
    fstate[off + 1] += nis
    fstate[off + 2] += 1.0
    fstate[iparams[IPARAM_OFF_STATS] + STATS_SIZE - 1] = nis


# --------------------------------------------------------------------------------------------------
# Measurement update


@jit
def update_sparse(
    fstate: FloatArray,
    istate: IntArray,
    fparams: FloatArray,
    iparams: IntArray,
    cols: IntArray,
    Hs: FloatArray,
    r: FloatArray,
    R: FloatArray,
    m: int,
    gate: float,
    kind: int,
    out: FloatArray,
) -> int:
    """EKF update with a Jacobian that is non-zero only in columns ``cols`` (c,).

    Args:
        Hs: (>= m, c) the non-zero columns of ``H``; r: (>= m,) innovation ``z - h(x)``;
        R: (>= m, >= m) measurement covariance; m: innovation dimension (1..6); gate: chi-square
        threshold on the NIS (``inf`` disables); kind: index into ``KIND_NAMES`` for the statistics;
        out: (>= 1,) receives the NIS.

    Returns:
        1 applied, 0 rejected by the gate, -3 innovation covariance not positive definite.
    """
    P = cov_view(fstate, iparams)
    n = CORE_DIM + 3 * istate[ISTATE_N_CLONES]
    c = cols.shape[0]
    U = np.zeros((n, m))  # P H^T
    for i in range(n):
        for k in range(m):
            s = 0.0
            for jc in range(c):
                s += P[i, cols[jc]] * Hs[k, jc]
            U[i, k] = s
    S = np.empty((m, m))
    for a in range(m):
        for b in range(m):
            s = R[a, b]
            for jc in range(c):
                s += Hs[a, jc] * U[cols[jc], b]
            S[a, b] = s
    for a in range(m):
        for b in range(a + 1, m):
            s = 0.5 * (S[a, b] + S[b, a])
            S[a, b] = s
            S[b, a] = s
    L = np.zeros((m, m))
    w = np.empty(m)
    for a in range(m):
        w[a] = r[a]
    if not cholesky_solve(S, m, w, L):
        istate[iparams[IPARAM_OFF_COUNTERS] + COUNTER_UPDATE_ILL] += 1
        out[0] = math.inf
        return -3
    nis = 0.0
    for a in range(m):
        nis += r[a] * w[a]
    out[0] = nis
    if not nis <= gate:
        return 0
    _stat(fstate, iparams, kind, nis)
    # K = U S^-1 (rows solved one by one), dx = K r
    K = np.empty((n, m))
    row = np.empty(m)
    dx = np.empty(n)
    for i in range(n):
        for a in range(m):
            row[a] = U[i, a]
        chol_apply(L, m, row)
        s = 0.0
        for a in range(m):
            K[i, a] = row[a]
            s += row[a] * r[a]
        dx[i] = s
    # Joseph form (I-KH)P(I-KH)^T + KRK^T: stays PSD under round-off and gain error; (I-KH)P does not.
    A = np.empty((n, n))  # (I - KH) P = P - K U^T
    for i in range(n):
        for j in range(n):
            s = P[i, j]
            for a in range(m):
                s -= K[i, a] * U[j, a]
            A[i, j] = s
    AH = np.zeros((n, m))  # A H^T
    for i in range(n):
        for a in range(m):
            s = 0.0
            for jc in range(c):
                s += A[i, cols[jc]] * Hs[a, jc]
            AH[i, a] = s
    KR = np.zeros((n, m))
    for i in range(n):
        for a in range(m):
            s = 0.0
            for b in range(m):
                s += K[i, b] * R[b, a]
            KR[i, a] = s
    for i in range(n):
        for j in range(i, n):
            s = A[i, j]
            for a in range(m):
                s += (KR[i, a] - AH[i, a]) * K[j, a]
            P[i, j] = s
    for i in range(n):
        for j in range(i):
            P[i, j] = P[j, i]
    _inject(fstate, istate, iparams, dx)
    _enforce_bounds(fstate, istate, fparams, iparams)
    return 1


@jit
def nullspace_init(fstate: FloatArray, istate: IntArray, iparams: IntArray) -> None:
    """Set the yaw direction ``N`` (15 + 3k,) of the unobservable subspace at the current estimate.

    A rotation of the whole navigation solution by ``dpsi`` about the vertical (positions, velocity,
    attitude and clones alike; the biases live in the body frame) changes no IMU sample, speed or ZUPT.
    In error-state terms it is ``dpsi N`` with ``N = [e_z x p, e_z x v, e_z, 0, 0, e_z x c_1, ...]``;
    from here on :func:`_propagate` carries ``N`` with the same ``F`` as the covariance, so that the
    linearised system keeps it unobservable (see :func:`_oc_transition`)."""
    off = iparams[IPARAM_OFF_NULLSPACE]
    for i in range(iparams[IPARAM_MAX_DIM]):
        fstate[off + i] = 0.0
    fstate[off + 0] = -fstate[X_POS + 1]
    fstate[off + 1] = fstate[X_POS]
    fstate[off + 3] = -fstate[X_VEL + 1]
    fstate[off + 4] = fstate[X_VEL]
    fstate[off + 8] = 1.0
    off_c = iparams[IPARAM_OFF_CLONES]
    for j in range(istate[ISTATE_N_CLONES]):
        fstate[off + CORE_DIM + 3 * j] = -fstate[off_c + 3 * j + 1]
        fstate[off + CORE_DIM + 3 * j + 1] = fstate[off_c + 3 * j]


@jit
def _oc_project(
    fstate: FloatArray, istate: IntArray, iparams: IntArray, cols: IntArray, Hs: FloatArray, m: int
) -> FloatArray:
    """Observability-constrained speed Jacobian (Hesch et al. 2014): the dense ``H`` (m, n) of the sparse
    ``Hs`` on ``cols`` without its component along the yaw direction of the nullspace,
    ``H - (H N~) N~^T / |N~|^2``. ``N~`` is the stored ``N`` (this sample's prior) made orthogonal to the
    three translations (core position and every clone shifted alike; ``H`` is blind to them already), so
    the projection is well conditioned wherever the origin is. A speed Jacobian at the prior satisfies
    ``H N = 0`` already; the iterated update's Jacobians, evaluated at iterates, do not."""
    n = CORE_DIM + 3 * istate[ISTATE_N_CLONES]
    nc = istate[ISTATE_N_CLONES]
    off_n = iparams[IPARAM_OFF_NULLSPACE]
    w = np.empty(n)
    for i in range(n):
        w[i] = fstate[off_n + i]
    for a in range(3):
        mean = w[a]
        for j in range(nc):
            mean += w[CORE_DIM + 3 * j + a]
        mean /= 1.0 + nc
        w[a] -= mean
        for j in range(nc):
            w[CORE_DIM + 3 * j + a] -= mean
    nn = 0.0
    for i in range(n):
        nn += w[i] * w[i]
    H = np.zeros((m, n))
    for r in range(m):
        hw = 0.0
        for jc in range(cols.shape[0]):
            H[r, cols[jc]] += Hs[r, jc]
            hw += Hs[r, jc] * w[cols[jc]]
        for i in range(n):
            H[r, i] -= hw * w[i] / nn
    return H


@jit
def _update_oc(
    fstate: FloatArray,
    istate: IntArray,
    fparams: FloatArray,
    iparams: IntArray,
    cols: IntArray,
    Hs: FloatArray,
    r: FloatArray,
    R: FloatArray,
    m: int,
    gate: float,
    kind: int,
    out: FloatArray,
) -> int:
    """:func:`update_sparse`, with the Jacobian projected by :func:`_oc_project` when
    ``IPARAM_OBS_CONSTRAINED`` is set."""
    if iparams[IPARAM_OBS_CONSTRAINED] == 0:
        return update_sparse(fstate, istate, fparams, iparams, cols, Hs, r, R, m, gate, kind, out)
    H = _oc_project(fstate, istate, iparams, cols, Hs, m)
    return update_sparse(fstate, istate, fparams, iparams, np.arange(H.shape[1]), H, r, R, m, gate, kind, out)


@jit
def zupt_update(
    fstate: FloatArray,
    istate: IntArray,
    fparams: FloatArray,
    iparams: IntArray,
    var: float,
    kind: int,
    gated: bool,
) -> int:
    """Zero-velocity update ``v = 0`` with variance ``var`` per axis; result as :func:`update_sparse`."""
    cols = np.array([E_VEL, E_VEL + 1, E_VEL + 2], dtype=np.int64)
    Hs = np.eye(3)
    r = np.empty(3)
    for i in range(3):
        r[i] = -fstate[3 + i]
    R = np.zeros((3, 3))
    for i in range(3):
        R[i, i] = var
    gate = fparams[FPARAM_GATE + 3] if gated else math.inf
    out = np.empty(1)
    return update_sparse(fstate, istate, fparams, iparams, cols, Hs, r, R, 3, gate, kind, out)


@jit
def fix_update(
    fstate: FloatArray,
    istate: IntArray,
    fparams: FloatArray,
    iparams: IntArray,
    z: FloatArray,
    R: FloatArray,
    out: FloatArray,
) -> int:
    """Position fix ``p = z`` (3,) with covariance ``R`` (3, 3); ``out`` (4,) gets NIS, innovation."""
    cols = np.array([E_POS, E_POS + 1, E_POS + 2], dtype=np.int64)
    Hs = np.eye(3)
    r = np.empty(3)
    for i in range(3):
        r[i] = z[i] - fstate[i]
        out[1 + i] = r[i]
    gate = fparams[FPARAM_GATE + 3] if iparams[IPARAM_GATE_FIX] != 0 else math.inf
    res = update_sparse(fstate, istate, fparams, iparams, cols, Hs, r, R, 3, gate, KIND_FIX, out)
    tc = iparams[IPARAM_OFF_COUNTERS]
    if res == 1:
        istate[tc + COUNTER_FIX_APPLIED] += 1
    elif res == 0:
        istate[tc + COUNTER_FIX_GATED] += 1
    return res


@jit
def _find_clone(istate: IntArray, iparams: IntArray, t_ns: int) -> int:
    off = iparams[IPARAM_OFF_CLONE_TIMES]
    for j in range(istate[ISTATE_N_CLONES]):
        if istate[off + j] == t_ns:
            return j
    return -1


@jit
def _speed_rows(
    d: FloatArray,
    z: FloatArray,
    var: FloatArray,
    use: IntArray,
    win: float,
    min_disp: float,
    Hs: FloatArray,
    r: FloatArray,
    R: FloatArray,
) -> tuple[int, bool]:
    """Linearise the used speed components at the clone displacement ``d`` (3,): rows of ``Hs`` (3, 6)
    over ``[start clone, end clone]``, innovations ``r = z - h`` (3,), variances on ``R``'s diagonal.
    Returns the row count and whether a component was skipped as shorter than ``min_disp``."""
    m = 0
    near = False
    for comp in range(3):
        if use[comp] == 0:
            continue
        if comp == 0:
            rho = math.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
            lo, hi = 0, 3
        elif comp == 1:
            rho = math.sqrt(d[0] * d[0] + d[1] * d[1])
            lo, hi = 0, 2
        else:
            rho = abs(d[2])
            lo, hi = 2, 3
        if not rho >= min_disp:
            near = True
            continue
        for i in range(6):
            Hs[m, i] = 0.0
        for i in range(lo, hi):
            g = d[i] / (rho * win)
            Hs[m, i] = -g
            Hs[m, 3 + i] = g
        r[m] = z[comp] - rho / win
        R[m, m] = var[comp]
        m += 1
    return m, near


SPEED_MAX_RELINEARISATIONS = 10
SPEED_RELINEARISATION_TOL = 0.01  # of the measurement standard deviation


@jit
def _speed_iterate(
    P: FloatArray,
    cols: IntArray,
    d0: FloatArray,
    z: FloatArray,
    var: FloatArray,
    use: IntArray,
    win: float,
    min_disp: float,
    Hs: FloatArray,
    r: FloatArray,
    R: FloatArray,
    m: int,
    gate: float,
    Hi: FloatArray,
    ri: FloatArray,
    nis_prior: FloatArray,
) -> int:
    """Iterated (Gauss-Newton) linearisation point of a speed update (IEKF, Bell and Cathey 1993).

    The speed is the norm of the clone displacement. When the displacement's transverse uncertainty
    is not small against its length (a turn after a straight stretch, whose cross-track velocity the
    speeds cannot observe), the first-order step overshoots: the speed predicted at the updated state
    is far from the linear prediction. The iteration ``delta_{i+1} = K_i (z - h(x_i) + H_i delta_i)``
    relinearises at each iterate until the linear prediction of the next one agrees with ``h`` to
    ``SPEED_RELINEARISATION_TOL`` measurement standard deviations. Only the clone block ``P_cc`` of
    ``P`` enters, as ``h`` depends on the two clones only.

    ``Hs``, ``r`` (the first linearisation from :func:`_speed_rows`), ``R``, ``m``: as in
    :func:`speed_update`; ``gate``: the prior innovation's NIS (written to ``nis_prior`` (1,)) above
    it stops here. Returns the number of relinearisations (0: the plain EKF update is the answer);
    when > 0, ``Hi`` (3, 6) and ``ri`` (3,) are the Jacobian and innovation ``z - h(x_i) + H_i delta_i``
    that :func:`update_sparse` applies to give exactly the iterate.
    """
    Pcc = np.empty((6, 6))
    for a in range(6):
        for b in range(6):
            Pcc[a, b] = P[cols[a], cols[b]]
    Hc = np.zeros((3, 6))
    rc = np.zeros(3)
    for a in range(m):
        rc[a] = r[a]
        for j in range(6):
            Hc[a, j] = Hs[a, j]
    delta = np.zeros(6)
    Hn = np.zeros((3, 6))
    rn = np.zeros(3)
    Rn = np.zeros((3, 3))
    d = np.empty(3)
    S = np.empty((m, m))
    L = np.zeros((m, m))
    U = np.empty((6, m))
    w = np.empty(m)
    relin = 0
    nis_prior[0] = math.nan
    for it in range(SPEED_MAX_RELINEARISATIONS + 1):
        for j in range(6):
            for a in range(m):
                s = 0.0
                for k in range(6):
                    s += Pcc[j, k] * Hc[a, k]
                U[j, a] = s
        for a in range(m):
            for b in range(m):
                s = R[a, b]
                for k in range(6):
                    s += Hc[a, k] * U[k, b]
                S[a, b] = s
        for a in range(m):
            s = rc[a]
            for k in range(6):
                s += Hc[a, k] * delta[k]
            w[a] = s
        if not cholesky_solve(S, m, w, L):
            if it == 0:
                return 0
            break  # not reached for an SPD P; update_sparse reports it as ill-conditioned
        if it == 0:
            nis = 0.0
            for a in range(m):
                nis += r[a] * w[a]
            nis_prior[0] = nis
            if not nis <= gate:
                return 0
        if it == SPEED_MAX_RELINEARISATIONS:
            break
        step = np.empty(6)
        for j in range(6):
            s = 0.0
            for a in range(m):
                s += U[j, a] * w[a]
            step[j] = s
        for i in range(3):
            d[i] = d0[i] + step[3 + i] - step[i]
        m_new, near = _speed_rows(d, z, var, use, win, min_disp, Hn, rn, Rn)
        if near or m_new != m:
            break
        converged = True
        for a in range(m):
            lin = rc[a]
            for k in range(6):
                lin -= Hc[a, k] * (step[k] - delta[k])
            if abs(rn[a] - lin) > SPEED_RELINEARISATION_TOL * math.sqrt(R[a, a]):
                converged = False
        if converged:
            break
        for a in range(m):
            rc[a] = rn[a]
            for k in range(6):
                Hc[a, k] = Hn[a, k]
        for k in range(6):
            delta[k] = step[k]
        relin += 1
    for a in range(m):
        s = rc[a]
        for k in range(6):
            s += Hc[a, k] * delta[k]
        ri[a] = s
        for k in range(6):
            Hi[a, k] = Hc[a, k]
    return relin


@jit
def speed_update(
    fstate: FloatArray,
    istate: IntArray,
    fparams: FloatArray,
    iparams: IntArray,
    t_start_ns: int,
    t_end_ns: int,
    z: FloatArray,
    var: FloatArray,
    use: IntArray,
    kind: int,
    out: FloatArray,
) -> int:
    """Window-speed update from the clones at ``t_start_ns`` and ``t_end_ns``.

    Components (index): 0 ``|dp| / W``, 1 ``|dp_xy| / W``, 2 ``|dp_z| / W`` with ``dp`` the clone
    displacement and ``W`` the window length; ``z``, ``var`` (3,) measured values and variances,
    ``use`` (3,) which components to apply jointly. A component whose predicted displacement is below
    ``FPARAM_MIN_DISP`` is skipped (no division by ~0). ``out`` (>= 4,) gets the NIS, the dimension and
    the innovations. Returns one of the ``SPEED_*`` codes.

    Gate recovery (``KIND_SPEED`` only): after ``IPARAM_GATE_RECOVERY`` consecutive gated speeds the next
    one is applied ungated, with ``P`` as it is, and counted in ``COUNTER_SPEED_RECOVERIES``; any applied
    speed resets the run (``ISTATE_SPEED_GATE_RUN``), which lives in ``istate`` so a rollback restores it.
    """
    tc = iparams[IPARAM_OFF_COUNTERS]
    if kind == KIND_SPEED:  # an accelerometer cannot tell a ride at constant velocity from standing
        if use[2] != 0 and z[2] - 2.0 * math.sqrt(var[2]) > fparams[FPARAM_ZUPT_VETO]:
            istate[ISTATE_ZUPT_VETO_UNTIL] = t_end_ns + iparams[IPARAM_CLONE_NS]
        else:
            istate[ISTATE_ZUPT_VETO_UNTIL] = 0
    js = _find_clone(istate, iparams, t_start_ns)
    je = _find_clone(istate, iparams, t_end_ns)
    const = kind == KIND_CONSTANT
    out[0] = math.nan
    out[1] = 0.0
    if js < 0 or je < 0:
        if not const:
            istate[tc + COUNTER_SPEED_NO_CLONE] += 1
        return SPEED_NO_CLONE
    off_c = iparams[IPARAM_OFF_CLONES]
    d = np.empty(3)
    for i in range(3):
        d[i] = fstate[off_c + 3 * je + i] - fstate[off_c + 3 * js + i]
    win = fparams[FPARAM_WINDOW_S]
    min_disp = fparams[FPARAM_MIN_DISP]
    Hs = np.zeros((3, 6))
    r = np.zeros(3)
    R = np.zeros((3, 3))
    cols = np.empty(6, dtype=np.int64)
    for i in range(3):
        cols[i] = CORE_DIM + 3 * js + i
        cols[3 + i] = CORE_DIM + 3 * je + i
    m, near = _speed_rows(d, z, var, use, win, min_disp, Hs, r, R)
    if near:
        istate[tc + (COUNTER_CONST_NEAR_ZERO if const else COUNTER_SPEED_NEAR_ZERO)] += 1
    if m == 0:
        return SPEED_NEAR_ZERO
    gate = fparams[FPARAM_GATE + m]
    recover = kind == KIND_SPEED and 0 < iparams[IPARAM_GATE_RECOVERY] <= istate[ISTATE_SPEED_GATE_RUN]
    if recover:
        gate = math.inf
    Hi = np.zeros((3, 6))
    ri = np.zeros(3)
    nis_prior = np.empty(1)
    relin = _speed_iterate(
        cov_view(fstate, iparams), cols, d, z, var, use, win, min_disp, Hs, r, R, m, gate, Hi, ri, nis_prior
    )
    if relin > 0:  # gated on the prior innovation already; NIS and statistics stay the prior's
        res = _update_oc(fstate, istate, fparams, iparams, cols, Hi, ri, R, m, math.inf, kind, out)
        if res == 1:
            st = iparams[IPARAM_OFF_STATS]
            fstate[st + 3 * kind + 1] += nis_prior[0] - out[0]
            fstate[st + 3 * kind] = nis_prior[0]
            fstate[st + STATS_SIZE - 1] = nis_prior[0]
            out[0] = nis_prior[0]
    else:
        res = _update_oc(fstate, istate, fparams, iparams, cols, Hs, r, R, m, gate, kind, out)
    applied = COUNTER_CONST_APPLIED if const else COUNTER_SPEED_APPLIED
    gated = COUNTER_CONST_GATED if const else COUNTER_SPEED_GATED
    return _window_result(
        istate, fparams, iparams, applied, gated, kind == KIND_SPEED, recover, res, m, r, out
    )


@jit
def _window_result(
    istate: IntArray,
    fparams: FloatArray,
    iparams: IntArray,
    applied: int,
    gated: int,
    gate_run: bool,
    recover: bool,
    res: int,
    m: int,
    r: FloatArray,
    out: FloatArray,
) -> int:
    """Count a window update's outcome ``res`` (:func:`update_sparse`) in the counters ``applied`` /
    ``gated``, fill ``out`` and return its ``SPEED_*`` code; with ``gate_run`` (the CNN speeds and the
    velocities) also keep the run of gated updates and count a gate recovery."""
    tc = iparams[IPARAM_OFF_COUNTERS]
    out[1] = m
    for a in range(m):
        out[2 + a] = r[a]
    if res == 1:
        istate[tc + applied] += 1
        if gate_run:
            istate[ISTATE_SPEED_GATE_RUN] = 0
            if recover and not out[0] <= fparams[FPARAM_GATE + m]:  # it would have been gated
                istate[tc + COUNTER_SPEED_RECOVERIES] += 1
        return SPEED_APPLIED
    if res == 0:
        istate[tc + gated] += 1
        if gate_run:
            istate[ISTATE_SPEED_GATE_RUN] += 1
        return SPEED_GATED
    return SPEED_ILL


@jit
def velocity_update(
    fstate: FloatArray,
    istate: IntArray,
    fparams: FloatArray,
    iparams: IntArray,
    t_start_ns: int,
    t_end_ns: int,
    z: FloatArray,
    Rm: FloatArray,
    out: FloatArray,
) -> int:
    """Window-velocity update: ``z`` (3,) the window's mean velocity in the body frame at ``t_end_ns``,
    covariance ``Rm`` (3, 3), against ``h(x) = R_nb^T (c_e - c_s) / W`` with ``c_s``, ``c_e`` the clones
    at the window's ends and ``R_nb`` the attitude now (the filter is at ``t_end_ns`` when it applies it).

    With the attitude error ``q_true = exp(dtheta) ⊗ q``, ``h`` changes by ``R^T [d]x dtheta / W``
    (``d = c_e - c_s``): the Jacobian is ``[R^T [d]x / W, -R^T / W, R^T / W]`` on
    ``[dtheta, dc_s, dc_e]``. A rotation of the whole solution about the vertical leaves ``h`` unchanged
    (``H N = 0`` at the estimate), so yaw stays unobservable; the velocity ties the direction of travel to
    the body's heading, which a scalar speed cannot. Gated on 3 dof like the speeds and with their gate
    recovery; the vertical part of ``R_nb z`` vetoes the still ZUPTs as a vertical speed does.
    ``out`` (>= 5,) gets the NIS, the dimension and the innovation. Returns one of the ``SPEED_*`` codes.
    """
    tc = iparams[IPARAM_OFF_COUNTERS]
    C = np.empty((3, 3))
    rotmat(fstate[X_QUAT], fstate[X_QUAT + 1], fstate[X_QUAT + 2], fstate[X_QUAT + 3], C)
    vz = C[2, 0] * z[0] + C[2, 1] * z[1] + C[2, 2] * z[2]
    var_vz = 0.0
    for a in range(3):
        for b in range(3):
            var_vz += C[2, a] * Rm[a, b] * C[2, b]
    if abs(vz) - 2.0 * math.sqrt(max(var_vz, 0.0)) > fparams[FPARAM_ZUPT_VETO]:
        istate[ISTATE_ZUPT_VETO_UNTIL] = t_end_ns + iparams[IPARAM_CLONE_NS]
    else:
        istate[ISTATE_ZUPT_VETO_UNTIL] = 0
    out[0] = math.nan
    out[1] = 0.0
    js = _find_clone(istate, iparams, t_start_ns)
    je = _find_clone(istate, iparams, t_end_ns)
    if js < 0 or je < 0:
        istate[tc + COUNTER_VELOCITY_NO_CLONE] += 1
        return SPEED_NO_CLONE
    off_c = iparams[IPARAM_OFF_CLONES]
    win = fparams[FPARAM_WINDOW_S]
    d = np.empty(3)
    for i in range(3):
        d[i] = fstate[off_c + 3 * je + i] - fstate[off_c + 3 * js + i]
    # rows: R^T = C^T; [d]x dtheta = d x dtheta
    sk = np.zeros((3, 3))
    sk[0, 1], sk[0, 2] = -d[2], d[1]
    sk[1, 0], sk[1, 2] = d[2], -d[0]
    sk[2, 0], sk[2, 1] = -d[1], d[0]
    Hs = np.zeros((3, 9))
    r = np.empty(3)
    for a in range(3):
        h = 0.0
        for i in range(3):
            h += C[i, a] * d[i]
            s = 0.0
            for k in range(3):
                s += C[k, a] * sk[k, i]
            Hs[a, i] = s / win
            Hs[a, 3 + i] = -C[i, a] / win
            Hs[a, 6 + i] = C[i, a] / win
        r[a] = z[a] - h / win
    cols = np.empty(9, dtype=np.int64)
    for i in range(3):
        cols[i] = E_ATT + i
        cols[3 + i] = CORE_DIM + 3 * js + i
        cols[6 + i] = CORE_DIM + 3 * je + i
    R = np.empty((3, 3))
    for a in range(3):
        for b in range(3):
            R[a, b] = 0.5 * (Rm[a, b] + Rm[b, a])
    gate = fparams[FPARAM_GATE + 3]
    recover = 0 < iparams[IPARAM_GATE_RECOVERY] <= istate[ISTATE_SPEED_GATE_RUN]
    if recover:
        gate = math.inf
    res = _update_oc(fstate, istate, fparams, iparams, cols, Hs, r, R, 3, gate, KIND_VELOCITY, out)
    applied, gated = COUNTER_VELOCITY_APPLIED, COUNTER_VELOCITY_GATED
    return _window_result(istate, fparams, iparams, applied, gated, True, recover, res, 3, r, out)
