"""Numba kernels of the error-state EKF; :mod:`deep_speed_ins.ekf.filter` is the public interface.

The whole filter state lives in two flat buffers so that a snapshot is two ``copy()`` calls and a
kernel call unboxes few arguments:

* ``fs`` (float64): the nominal core ``x`` (16: position, velocity, ``q_nb`` wxyz, accelerometer bias,
  gyroscope bias), the cloned positions (3 per clone, oldest first), the covariance ``P`` stored
  ``(nmax, nmax)`` row-major with the active ``n = 15 + 3 * n_clones`` block top-left, the previous IMU
  sample, the still-detector ring buffer, NIS statistics and the scratch the forward-pass recorder reads.
* ``ist`` (int64): state time, clone count, detector ring state, clone times and the timeline counters.

``arr`` (int64) holds the arrival counters and the input-log write position: those are never rolled
back. ``pf``/``pi`` hold the configuration and the buffer layout (built by ``ekf.py``).

Error state (15 + 3 clones): ``[dp, dv, dtheta, dba, dbg, dc_0, ...]`` with the attitude error a
rotation about the navigation axes, ``q_true = exp(dtheta) ⊗ q``. The quaternion helpers here are
scalar re-implementations of :mod:`deep_speed_ins.geometry` (numba cannot call the numpy versions);
the tests check them against geometry.py.

Nominal propagation is the midpoint step of :func:`support.strapdown.strapdown_step` with the
bias-corrected means of two consecutive samples; ``F`` is its exact Jacobian (tested against finite
differences through boxplus).
"""

# numba kernels take positional parameters only (no keyword-only arguments in nopython mode)
# ruff: noqa: PLR0917

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, TypeVar, cast

import numpy as np
from numba import njit
from numpy.typing import NDArray

__all__ = [
    "AC_COUNT",
    "AC_DT_NONPOSITIVE",
    "AC_IMU_IN",
    "AC_LOG_SEQ",
    "AC_NON_FINITE",
    "FLAG_CLONE",
    "FLAG_GAP",
    "FLAG_USED",
    "FLAG_ZUPT",
    "IST_HAVE_PREV",
    "IST_NCLONE",
    "IST_SIZE",
    "IST_SPEED_GATE_RUN",
    "IST_STILL",
    "IST_STILL_COUNT",
    "IST_STILL_IDX",
    "IST_T",
    "KIND_CONSTANT",
    "KIND_FIX",
    "KIND_NAMES",
    "KIND_SPEED",
    "KIND_SPEED_ZUPT",
    "KIND_ZUPT",
    "MODE_CNN",
    "MODE_CONSTANT",
    "MODE_NONE",
    "PF_CEIL",
    "PF_CONST_SPEED",
    "PF_CONST_VAR",
    "PF_FLOOR",
    "PF_G",
    "PF_GAP_ATT_RATE_VAR",
    "PF_GAP_VEL_VAR",
    "PF_GATE",
    "PF_MIN_DISP",
    "PF_SIZE",
    "PF_STILL_ACC_STD",
    "PF_STILL_GYRO",
    "PF_VAR_A",
    "PF_VAR_BA",
    "PF_VAR_BG",
    "PF_VAR_G",
    "PF_WINDOW_S",
    "PF_ZUPT_VAR",
    "PI_CLONE_NS",
    "PI_GATE_FIX",
    "PI_GATE_RECOVERY",
    "PI_GATE_ZUPT",
    "PI_KEEP_NS",
    "PI_KMAX",
    "PI_LOG_CAP",
    "PI_MAX_DT_NS",
    "PI_MODE",
    "PI_NMAX",
    "PI_NSTILL",
    "PI_OFF_C",
    "PI_OFF_CT",
    "PI_OFF_P",
    "PI_OFF_PREV",
    "PI_OFF_SCR",
    "PI_OFF_STATS",
    "PI_OFF_STILL",
    "PI_OFF_TC",
    "PI_PERIOD_NS",
    "PI_RECORD",
    "PI_SIZE",
    "PI_WINDOW_NS",
    "PI_ZUPT",
    "SCR_F",
    "SCR_P_POST",
    "SCR_P_PRIOR",
    "SCR_SIZE",
    "SCR_X_POST",
    "SCR_X_PRIOR",
    "SPEED_APPLIED",
    "SPEED_GATED",
    "SPEED_ILL",
    "SPEED_NEAR_ZERO",
    "SPEED_NO_CLONE",
    "STATS_SIZE",
    "TC_CEIL",
    "TC_CLONES",
    "TC_CONST_APPLIED",
    "TC_CONST_GATED",
    "TC_CONST_NEAR_ZERO",
    "TC_COUNT",
    "TC_FIX_APPLIED",
    "TC_FIX_GATED",
    "TC_FLOOR",
    "TC_GAPS",
    "TC_NAMES",
    "TC_OFF_GRID",
    "TC_SPEED_APPLIED",
    "TC_SPEED_GATED",
    "TC_SPEED_NEAR_ZERO",
    "TC_SPEED_NO_CLONE",
    "TC_SPEED_RECOVERIES",
    "TC_SPEED_ZUPTS",
    "TC_SPEED_ZUPT_GATED",
    "TC_STEPS",
    "TC_STILL_SAMPLES",
    "TC_UPDATE_ILL",
    "TC_ZUPTS",
    "TC_ZUPT_GATED",
    "add_clone",
    "cov_view",
    "fix_update",
    "imu_one",
    "imu_run",
    "imu_run_states",
    "speed_update",
    "update_sparse",
    "zupt_update",
]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
_Fn = TypeVar("_Fn", bound=Callable[..., Any])


def _jit(fn: _Fn) -> _Fn:
    """``numba.njit(cache=True)`` keeping the Python signature for mypy."""
    return cast(_Fn, njit(cache=True)(fn))


# ---- integer parameters / layout (pi) ----
PI_KMAX = 0
PI_NMAX = 1
PI_NSTILL = 2
PI_OFF_C = 3
PI_OFF_P = 4
PI_OFF_PREV = 5
PI_OFF_STILL = 6
PI_OFF_STATS = 7
PI_OFF_SCR = 8
PI_CLONE_NS = 9
PI_KEEP_NS = 10
PI_WINDOW_NS = 11
PI_MAX_DT_NS = 12
PI_MODE = 13
PI_ZUPT = 14
PI_PERIOD_NS = 15
PI_RECORD = 16
PI_LOG_CAP = 17
PI_OFF_CT = 18
PI_OFF_TC = 19
PI_GATE_ZUPT = 20
PI_GATE_FIX = 21
PI_GATE_RECOVERY = 22  # consecutive gated CNN speeds before the next one is forced in (0: never)
PI_OFF_N = 23  # offset of the yaw direction of the unobservable subspace (NMAX doubles)
PI_OC = 24  # 1: observability-constrained transition and speed Jacobians (_oc_transition, speed_update)
PI_SIZE = 25

MODE_CNN = 0
MODE_CONSTANT = 1
MODE_NONE = 2

# ---- float parameters (pf) ----
PF_G = 0
PF_VAR_G = 1  # gyro white-noise PSD (rad/s)^2/Hz
PF_VAR_A = 2  # accelerometer white-noise PSD (m/s^2)^2/Hz
PF_VAR_BG = 3  # gyro bias random-walk PSD (rad/s^2)^2/Hz
PF_VAR_BA = 4  # accelerometer bias random-walk PSD (m/s^3)^2/Hz
PF_ZUPT_VAR = 5
PF_STILL_ACC_STD = 6
PF_STILL_GYRO = 7
PF_CONST_SPEED = 8
PF_CONST_VAR = 9
PF_WINDOW_S = 10
PF_MIN_DISP = 11
PF_GAP_VEL_VAR = 12
PF_GAP_ATT_RATE_VAR = 13
PF_FLOOR = 14  # 5 entries: variance floors of the position, velocity, attitude, ba, bg blocks
PF_CEIL = 19  # 5 entries: variance ceilings
PF_GATE = 24  # PF_GATE + m: chi-square gate for an m-dimensional innovation, m = 1..6
PF_DIV_SPEED = 31  # divergence: speed estimate above this (m/s)
PF_DIV_BA = 32  # divergence: an accelerometer-bias component above this (m/s^2)
PF_DIV_BG = 33  # divergence: a gyro-bias component above this (rad/s)
PF_INIT_VAR_BA = 34  # variance an accelerometer-bias component is reset to
PF_INIT_VAR_BG = 35  # variance a gyro-bias component is reset to
PF_ZUPT_VETO = 36  # a vertical window speed whose 2-sigma lower bound exceeds this (m/s) vetoes still ZUPTs
PF_SIZE = 37

# ---- int state (ist) ----
IST_T = 0
IST_NCLONE = 1
IST_HAVE_PREV = 2
IST_STILL_COUNT = 3
IST_STILL_IDX = 4
IST_STILL = 5
IST_SPEED_GATE_RUN = 6  # consecutive CNN speed updates rejected by the gate (rolled back with the state)
IST_ZUPT_VETO_UNTIL = 7  # still-detector ZUPTs are skipped up to this time: a speed said "moving"
IST_SIZE = 8
# clone times at pi[PI_OFF_CT] (kmax entries), timeline counters at pi[PI_OFF_TC] (TC_COUNT entries)

# ---- timeline counters (restored by a rollback, re-counted by the replay) ----
TC_NAMES: tuple[str, ...] = (
    "steps",
    "gaps",
    "zupts",
    "zupt_rejected_gate",
    "still_samples",
    "clones",
    "constant_speed_applied",
    "constant_speed_rejected_gate",
    "constant_speed_near_zero",
    "speed_applied",
    "speed_rejected_gate",
    "speed_near_zero",
    "speed_no_clone",
    "speed_zupts",
    "speed_zupt_rejected_gate",
    "fix_applied",
    "fix_rejected_gate",
    "imu_off_grid",
    "variance_floor_hits",
    "variance_ceiling_hits",
    "update_ill_conditioned",
    "speed_gate_recoveries",
    "divergence_resets",
    "zupt_vetoed_by_speed",
)
TC_STEPS = 0
TC_GAPS = 1
TC_ZUPTS = 2
TC_ZUPT_GATED = 3
TC_STILL_SAMPLES = 4
TC_CLONES = 5
TC_CONST_APPLIED = 6
TC_CONST_GATED = 7
TC_CONST_NEAR_ZERO = 8
TC_SPEED_APPLIED = 9
TC_SPEED_GATED = 10
TC_SPEED_NEAR_ZERO = 11
TC_SPEED_NO_CLONE = 12
TC_SPEED_ZUPTS = 13
TC_SPEED_ZUPT_GATED = 14
TC_FIX_APPLIED = 15
TC_FIX_GATED = 16
TC_OFF_GRID = 17
TC_FLOOR = 18
TC_CEIL = 19
TC_UPDATE_ILL = 20
TC_SPEED_RECOVERIES = 21
TC_DIVERGENCE_RESETS = 22
TC_ZUPT_VETOED = 23
TC_COUNT = 24

# ---- arrival counters (arr; never rolled back) ----
AC_IMU_IN = 0
AC_NON_FINITE = 1
AC_DT_NONPOSITIVE = 2
AC_LOG_SEQ = 3  # sequence number of the next logged (accepted) IMU sample
AC_COUNT = 4

# ---- NIS statistics (fs at pi[PI_OFF_STATS]): per kind [last, sum, count]; then the last of any ----
KIND_NAMES: tuple[str, ...] = ("zupt", "speed", "fix", "constant_speed", "speed_zupt")
KIND_ZUPT = 0
KIND_SPEED = 1
KIND_FIX = 2
KIND_CONSTANT = 3
KIND_SPEED_ZUPT = 4
STATS_SIZE = 3 * 5 + 1

# ---- recorder scratch (fs at pi[PI_OFF_SCR]) ----
SCR_X_PRIOR = 0
SCR_P_PRIOR = 16
SCR_F = 16 + 225
SCR_X_POST = 16 + 450
SCR_P_POST = 32 + 450
SCR_SIZE = 32 + 675

# ---- step status flags ----
FLAG_USED = 1
FLAG_GAP = 2
FLAG_CLONE = 4
FLAG_ZUPT = 8

# ---- speed-update results ----
SPEED_APPLIED = 1
SPEED_GATED = 0
SPEED_NO_CLONE = -1
SPEED_NEAR_ZERO = -2
SPEED_ILL = -3

_SMALL_ANGLE_RAD = 1e-8
_JR_SERIES_RAD = 1e-3


# --------------------------------------------------------------------------------------------------
# Small helpers


@_jit
def cov_view(fs: FloatArray, pi: IntArray) -> FloatArray:
    """The covariance storage ``(nmax, nmax)`` (a view into ``fs``)."""
    nmax = pi[PI_NMAX]
    off = pi[PI_OFF_P]
    return fs[off : off + nmax * nmax].reshape((nmax, nmax))


@_jit
def _qmul(
    aw: float, ax: float, ay: float, az: float, bw: float, bx: float, by: float, bz: float
) -> tuple[float, float, float, float]:
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


@_jit
def _qexp(px: float, py: float, pz: float) -> tuple[float, float, float, float]:
    angle = math.sqrt(px * px + py * py + pz * pz)
    half = 0.5 * angle
    k = 0.5 - angle * angle / 48.0 if angle < _SMALL_ANGLE_RAD else math.sin(half) / angle
    return math.cos(half), k * px, k * py, k * pz


@_jit
def _qnormalize(w: float, x: float, y: float, z: float) -> tuple[float, float, float, float]:
    norm = math.sqrt(w * w + x * x + y * y + z * z)
    s = 1.0 / norm
    if w < 0.0:
        s = -s
    return w * s, x * s, y * s, z * s


@_jit
def _rotmat(w: float, x: float, y: float, z: float, out: FloatArray) -> None:
    out[0, 0] = 1 - 2 * (y * y + z * z)
    out[0, 1] = 2 * (x * y - w * z)
    out[0, 2] = 2 * (x * z + w * y)
    out[1, 0] = 2 * (x * y + w * z)
    out[1, 1] = 1 - 2 * (x * x + z * z)
    out[1, 2] = 2 * (y * z - w * x)
    out[2, 0] = 2 * (x * z - w * y)
    out[2, 1] = 2 * (y * z + w * x)
    out[2, 2] = 1 - 2 * (x * x + y * y)


@_jit
def _right_jacobian(px: float, py: float, pz: float, out: FloatArray) -> None:
    """Right Jacobian of SO(3): ``exp(phi + d) ~ exp(phi) exp(Jr(phi) d)``."""
    _right_jacobian_into(px, py, pz, out, np.empty((3, 3)))


@_jit
def _right_jacobian_into(px: float, py: float, pz: float, out: FloatArray, k: FloatArray) -> None:
    """:func:`_right_jacobian` with the scratch ``k`` (3, 3) given (no allocation)."""
    t2 = px * px + py * py + pz * pz
    t = math.sqrt(t2)
    if t < _JR_SERIES_RAD:
        a = 0.5 - t2 / 24.0
        b = 1.0 / 6.0 - t2 / 120.0
    else:
        a = (1.0 - math.cos(t)) / t2
        b = (t - math.sin(t)) / (t2 * t)
    # K = [phi]x, K^2 = phi phi^T - t2 I
    k[0, 0] = 0.0
    k[0, 1] = -pz
    k[0, 2] = py
    k[1, 0] = pz
    k[1, 1] = 0.0
    k[1, 2] = -px
    k[2, 0] = -py
    k[2, 1] = px
    k[2, 2] = 0.0
    p = (px, py, pz)
    for i in range(3):
        for j in range(3):
            k2 = p[i] * p[j] - (t2 if i == j else 0.0)
            out[i, j] = (1.0 if i == j else 0.0) - a * k[i, j] + b * k2


@_jit
def _mm3_into(a: FloatArray, b: FloatArray, out: FloatArray) -> None:
    """``out = a @ b`` for (3, 3) matrices (``out`` must not alias ``a`` or ``b``)."""
    for i in range(3):
        for j in range(3):
            out[i, j] = a[i, 0] * b[0, j] + a[i, 1] * b[1, j] + a[i, 2] * b[2, j]


@_jit
def _scaled_into(m: FloatArray, c: float, out: FloatArray) -> None:
    """``out = c * m`` for a (3, 3) matrix."""
    for i in range(3):
        for j in range(3):
            out[i, j] = c * m[i, j]


@_jit
def _mm3(a: FloatArray, b: FloatArray) -> FloatArray:
    """``a @ b`` for (3, 3) matrices (numba's ``@`` needs SciPy's BLAS)."""
    out = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            out[i, j] = a[i, 0] * b[0, j] + a[i, 1] * b[1, j] + a[i, 2] * b[2, j]
    return out


@_jit
def _scaled(m: FloatArray, c: float) -> FloatArray:
    """``c * m`` for a (3, 3) matrix (a loop: cheaper to compile than an array expression)."""
    out = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            out[i, j] = c * m[i, j]
    return out


@_jit
def _skew_into(v: FloatArray, out: FloatArray) -> None:
    """``out = [v]x`` (3, 3)."""
    out[0, 0] = 0.0
    out[0, 1] = -v[2]
    out[0, 2] = v[1]
    out[1, 0] = v[2]
    out[1, 1] = 0.0
    out[1, 2] = -v[0]
    out[2, 0] = -v[1]
    out[2, 1] = v[0]
    out[2, 2] = 0.0


@_jit
def _skew_mul(v: FloatArray, m: FloatArray, out: FloatArray) -> None:
    """``out = [v]x @ m`` for ``m`` (3, 3)."""
    for j in range(3):
        out[0, j] = -v[2] * m[1, j] + v[1] * m[2, j]
        out[1, j] = v[2] * m[0, j] - v[0] * m[2, j]
        out[2, j] = -v[1] * m[0, j] + v[0] * m[1, j]


@_jit
def _enforce_bounds(fs: FloatArray, ist: IntArray, pf: FloatArray, pi: IntArray) -> None:
    """Symmetrise the active covariance and clamp the core variances to their floors and ceilings.

    A ceiling scales row and column ``i`` by ``sqrt(ceil / P_ii)`` (a congruence, so ``P`` stays
    positive semi-definite); a floor raises ``P_ii`` (adding a positive diagonal term).
    """
    P = cov_view(fs, pi)
    n = 15 + 3 * ist[IST_NCLONE]
    for i in range(n):
        for j in range(i + 1, n):
            s = 0.5 * (P[i, j] + P[j, i])
            P[i, j] = s
            P[j, i] = s
    _clamp_core(P, n, ist, pf, pi)


@_jit
def _clamp_core(P: FloatArray, n: int, ist: IntArray, pf: FloatArray, pi: IntArray) -> None:
    """Keep the core variances between their floors and ceilings (see :func:`_enforce_bounds`)."""
    tc = pi[PI_OFF_TC]
    for i in range(15):
        blk = i // 3
        ceil = pf[PF_CEIL + blk]
        if P[i, i] > ceil:
            s = math.sqrt(ceil / P[i, i])
            for j in range(n):
                P[i, j] *= s
                P[j, i] *= s
            P[i, i] = ceil
            ist[tc + TC_CEIL] += 1
        floor = pf[PF_FLOOR + blk]
        if P[i, i] < floor:
            P[i, i] = floor
            ist[tc + TC_FLOOR] += 1


@_jit
def _inject(fs: FloatArray, ist: IntArray, pi: IntArray, dx: FloatArray) -> None:
    """``x <- x ⊞ dx`` for the core and the clones; the quaternion is renormalised."""
    for i in range(6):
        fs[i] += dx[i]
    dw, dxq, dyq, dzq = _qexp(dx[6], dx[7], dx[8])
    w, x, y, z = _qmul(dw, dxq, dyq, dzq, fs[6], fs[7], fs[8], fs[9])
    fs[6], fs[7], fs[8], fs[9] = _qnormalize(w, x, y, z)
    for i in range(6):
        fs[10 + i] += dx[9 + i]
    off_c = pi[PI_OFF_C]
    for i in range(3 * ist[IST_NCLONE]):
        fs[off_c + i] += dx[15 + i]


@_jit
def _stat(fs: FloatArray, pi: IntArray, kind: int, nis: float) -> None:
    off = pi[PI_OFF_STATS] + 3 * kind
    fs[off] = nis
    fs[off + 1] += nis
    fs[off + 2] += 1.0
    fs[pi[PI_OFF_STATS] + STATS_SIZE - 1] = nis


@_jit
def _cholesky_solve(S: FloatArray, m: int, b: FloatArray, L: FloatArray) -> bool:
    """Factor ``S`` (m, m) into ``L`` and overwrite ``b`` (m,) with ``S^-1 b``; False if not SPD."""
    for i in range(m):
        for j in range(i + 1):
            s = S[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            if i == j:
                if not s > 0.0:
                    return False
                L[i, i] = math.sqrt(s)
            else:
                L[i, j] = s / L[j, j]
    _chol_apply(L, m, b)
    return True


@_jit
def _chol_apply(L: FloatArray, m: int, b: FloatArray) -> None:
    """Overwrite ``b`` with ``(L L^T)^-1 b``."""
    for i in range(m):
        s = b[i]
        for k in range(i):
            s -= L[i, k] * b[k]
        b[i] = s / L[i, i]
    for i in range(m - 1, -1, -1):
        s = b[i]
        for k in range(i + 1, m):
            s -= L[k, i] * b[k]
        b[i] = s / L[i, i]


# --------------------------------------------------------------------------------------------------
# Measurement update


@_jit
def update_sparse(
    fs: FloatArray,
    ist: IntArray,
    pf: FloatArray,
    pi: IntArray,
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
    P = cov_view(fs, pi)
    n = 15 + 3 * ist[IST_NCLONE]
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
    if not _cholesky_solve(S, m, w, L):
        ist[pi[PI_OFF_TC] + TC_UPDATE_ILL] += 1
        out[0] = math.inf
        return -3
    nis = 0.0
    for a in range(m):
        nis += r[a] * w[a]
    out[0] = nis
    if not nis <= gate:
        return 0
    _stat(fs, pi, kind, nis)
    # K = U S^-1 (rows solved one by one), dx = K r
    K = np.empty((n, m))
    row = np.empty(m)
    dx = np.empty(n)
    for i in range(n):
        for a in range(m):
            row[a] = U[i, a]
        _chol_apply(L, m, row)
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
    _inject(fs, ist, pi, dx)
    _enforce_bounds(fs, ist, pf, pi)
    return 1


@_jit
def nullspace_init(fs: FloatArray, ist: IntArray, pi: IntArray) -> None:
    """Set the yaw direction ``N`` (15 + 3k,) of the unobservable subspace at the current estimate.

    A rotation of the whole navigation solution by ``dpsi`` about the vertical (positions, velocity,
    attitude and clones alike; the biases live in the body frame) changes no IMU sample, speed or ZUPT.
    In error-state terms it is ``dpsi N`` with ``N = [e_z x p, e_z x v, e_z, 0, 0, e_z x c_1, ...]``;
    from here on :func:`_propagate` carries ``N`` with the same ``F`` as the covariance, so that the
    linearised system keeps it unobservable (see :func:`_oc_transition`)."""
    off = pi[PI_OFF_N]
    for i in range(pi[PI_NMAX]):
        fs[off + i] = 0.0
    fs[off + 0] = -fs[1]
    fs[off + 1] = fs[0]
    fs[off + 3] = -fs[4]
    fs[off + 4] = fs[3]
    fs[off + 8] = 1.0
    off_c = pi[PI_OFF_C]
    for j in range(ist[IST_NCLONE]):
        fs[off + 15 + 3 * j] = -fs[off_c + 3 * j + 1]
        fs[off + 15 + 3 * j + 1] = fs[off_c + 3 * j]


@_jit
def _oc_project(
    fs: FloatArray, ist: IntArray, pi: IntArray, cols: IntArray, Hs: FloatArray, m: int
) -> FloatArray:
    """Observability-constrained speed Jacobian (Hesch et al. 2014): the dense ``H`` (m, n) of the sparse
    ``Hs`` on ``cols`` without its component along the yaw direction of the nullspace,
    ``H - (H N~) N~^T / |N~|^2``. ``N~`` is the stored ``N`` (this sample's prior) made orthogonal to the
    three translations (core position and every clone shifted alike; ``H`` is blind to them already), so
    the projection is well conditioned wherever the origin is. A speed Jacobian at the prior satisfies
    ``H N = 0`` already; the iterated update's Jacobians, evaluated at iterates, do not."""
    n = 15 + 3 * ist[IST_NCLONE]
    nc = ist[IST_NCLONE]
    off_n = pi[PI_OFF_N]
    w = np.empty(n)
    for i in range(n):
        w[i] = fs[off_n + i]
    for a in range(3):
        mean = w[a]
        for j in range(nc):
            mean += w[15 + 3 * j + a]
        mean /= 1.0 + nc
        w[a] -= mean
        for j in range(nc):
            w[15 + 3 * j + a] -= mean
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


@_jit
def _update_oc(
    fs: FloatArray,
    ist: IntArray,
    pf: FloatArray,
    pi: IntArray,
    cols: IntArray,
    Hs: FloatArray,
    r: FloatArray,
    R: FloatArray,
    m: int,
    gate: float,
    kind: int,
    out: FloatArray,
) -> int:
    """:func:`update_sparse`, with the Jacobian projected by :func:`_oc_project` when ``PI_OC`` is set."""
    if pi[PI_OC] == 0:
        return update_sparse(fs, ist, pf, pi, cols, Hs, r, R, m, gate, kind, out)
    H = _oc_project(fs, ist, pi, cols, Hs, m)
    return update_sparse(fs, ist, pf, pi, np.arange(H.shape[1]), H, r, R, m, gate, kind, out)


@_jit
def zupt_update(
    fs: FloatArray, ist: IntArray, pf: FloatArray, pi: IntArray, var: float, kind: int, gated: bool
) -> int:
    """Zero-velocity update ``v = 0`` with variance ``var`` per axis; result as :func:`update_sparse`."""
    cols = np.array([3, 4, 5], dtype=np.int64)
    Hs = np.eye(3)
    r = np.empty(3)
    for i in range(3):
        r[i] = -fs[3 + i]
    R = np.zeros((3, 3))
    for i in range(3):
        R[i, i] = var
    gate = pf[PF_GATE + 3] if gated else math.inf
    out = np.empty(1)
    return update_sparse(fs, ist, pf, pi, cols, Hs, r, R, 3, gate, kind, out)


@_jit
def fix_update(
    fs: FloatArray, ist: IntArray, pf: FloatArray, pi: IntArray, z: FloatArray, R: FloatArray, out: FloatArray
) -> int:
    """Position fix ``p = z`` (3,) with covariance ``R`` (3, 3); ``out`` (4,) gets NIS, innovation."""
    cols = np.array([0, 1, 2], dtype=np.int64)
    Hs = np.eye(3)
    r = np.empty(3)
    for i in range(3):
        r[i] = z[i] - fs[i]
        out[1 + i] = r[i]
    gate = pf[PF_GATE + 3] if pi[PI_GATE_FIX] != 0 else math.inf
    res = update_sparse(fs, ist, pf, pi, cols, Hs, r, R, 3, gate, KIND_FIX, out)
    tc = pi[PI_OFF_TC]
    if res == 1:
        ist[tc + TC_FIX_APPLIED] += 1
    elif res == 0:
        ist[tc + TC_FIX_GATED] += 1
    return res


@_jit
def _find_clone(ist: IntArray, pi: IntArray, t_ns: int) -> int:
    off = pi[PI_OFF_CT]
    for j in range(ist[IST_NCLONE]):
        if ist[off + j] == t_ns:
            return j
    return -1


@_jit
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


@_jit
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
        if not _cholesky_solve(S, m, w, L):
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


@_jit
def speed_update(
    fs: FloatArray,
    ist: IntArray,
    pf: FloatArray,
    pi: IntArray,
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
    ``PF_MIN_DISP`` is skipped (no division by ~0). ``out`` (>= 4,) gets the NIS, the dimension and
    the innovations. Returns one of the ``SPEED_*`` codes.

    Gate recovery (``KIND_SPEED`` only): after ``PI_GATE_RECOVERY`` consecutive gated speeds the next
    one is applied ungated, with ``P`` as it is, and counted in ``TC_SPEED_RECOVERIES``; any applied
    speed resets the run (``IST_SPEED_GATE_RUN``), which lives in ``ist`` so a rollback restores it.
    """
    tc = pi[PI_OFF_TC]
    if kind == KIND_SPEED:  # an accelerometer cannot tell a ride at constant velocity from standing
        if use[2] != 0 and z[2] - 2.0 * math.sqrt(var[2]) > pf[PF_ZUPT_VETO]:
            ist[IST_ZUPT_VETO_UNTIL] = t_end_ns + pi[PI_CLONE_NS]
        else:
            ist[IST_ZUPT_VETO_UNTIL] = 0
    js = _find_clone(ist, pi, t_start_ns)
    je = _find_clone(ist, pi, t_end_ns)
    const = kind == KIND_CONSTANT
    out[0] = math.nan
    out[1] = 0.0
    if js < 0 or je < 0:
        if not const:
            ist[tc + TC_SPEED_NO_CLONE] += 1
        return SPEED_NO_CLONE
    off_c = pi[PI_OFF_C]
    d = np.empty(3)
    for i in range(3):
        d[i] = fs[off_c + 3 * je + i] - fs[off_c + 3 * js + i]
    win = pf[PF_WINDOW_S]
    min_disp = pf[PF_MIN_DISP]
    Hs = np.zeros((3, 6))
    r = np.zeros(3)
    R = np.zeros((3, 3))
    cols = np.empty(6, dtype=np.int64)
    for i in range(3):
        cols[i] = 15 + 3 * js + i
        cols[3 + i] = 15 + 3 * je + i
    m, near = _speed_rows(d, z, var, use, win, min_disp, Hs, r, R)
    if near:
        ist[tc + (TC_CONST_NEAR_ZERO if const else TC_SPEED_NEAR_ZERO)] += 1
    if m == 0:
        return SPEED_NEAR_ZERO
    gate = pf[PF_GATE + m]
    recover = kind == KIND_SPEED and 0 < pi[PI_GATE_RECOVERY] <= ist[IST_SPEED_GATE_RUN]
    if recover:
        gate = math.inf
    Hi = np.zeros((3, 6))
    ri = np.zeros(3)
    nis_prior = np.empty(1)
    relin = _speed_iterate(
        cov_view(fs, pi), cols, d, z, var, use, win, min_disp, Hs, r, R, m, gate, Hi, ri, nis_prior
    )
    if relin > 0:  # gated on the prior innovation already; NIS and statistics stay the prior's
        res = _update_oc(fs, ist, pf, pi, cols, Hi, ri, R, m, math.inf, kind, out)
        if res == 1:
            st = pi[PI_OFF_STATS]
            fs[st + 3 * kind + 1] += nis_prior[0] - out[0]
            fs[st + 3 * kind] = nis_prior[0]
            fs[st + STATS_SIZE - 1] = nis_prior[0]
            out[0] = nis_prior[0]
    else:
        res = _update_oc(fs, ist, pf, pi, cols, Hs, r, R, m, gate, kind, out)
    return _speed_result(ist, pf, pi, kind, const, recover, res, m, r, out)


@_jit
def _speed_result(
    ist: IntArray,
    pf: FloatArray,
    pi: IntArray,
    kind: int,
    const: bool,
    recover: bool,
    res: int,
    m: int,
    r: FloatArray,
    out: FloatArray,
) -> int:
    """Count a speed update's outcome ``res`` (:func:`update_sparse`), fill ``out`` and return its code."""
    tc = pi[PI_OFF_TC]
    out[1] = m
    for a in range(m):
        out[2 + a] = r[a]
    if res == 1:
        ist[tc + (TC_CONST_APPLIED if const else TC_SPEED_APPLIED)] += 1
        if kind == KIND_SPEED:
            ist[IST_SPEED_GATE_RUN] = 0
            if recover and not out[0] <= pf[PF_GATE + m]:  # it would have been gated
                ist[tc + TC_SPEED_RECOVERIES] += 1
        return SPEED_APPLIED
    if res == 0:
        ist[tc + (TC_CONST_GATED if const else TC_SPEED_GATED)] += 1
        if kind == KIND_SPEED:
            ist[IST_SPEED_GATE_RUN] += 1
        return SPEED_GATED
    return SPEED_ILL


# --------------------------------------------------------------------------------------------------
# Propagation


@_jit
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


@_jit
def work_buffer(pi: IntArray) -> FloatArray:
    """The scratch :func:`_propagate` needs for this layout (one per kernel call, reused per sample)."""
    return np.empty(WK_BASE + 18 * pi[PI_NMAX] + 1)


@_jit
def _oc_prepare(fs: FloatArray, ist: IntArray, pi: IntArray, P: FloatArray, n: int, wk: FloatArray) -> None:
    """Before ``P`` is propagated: ``z = P w`` and ``w^T P w`` into the work buffer, with ``w`` the yaw
    axis of the attitude error (see :func:`_oc_transition`)."""
    nmax = pi[PI_NMAX]
    base = WK_BASE + 15 * nmax
    z = wk[base : base + nmax]
    for i in range(n):
        z[i] = P[i, 8]
    wk[base + 3 * nmax] = P[8, 8]


@_jit
def _oc_transition(
    fs: FloatArray,
    ist: IntArray,
    pi: IntArray,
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
    nmax = pi[PI_NMAX]
    base = WK_BASE + 15 * nmax
    off_n = pi[PI_OFF_N]
    z = wk[base : base + nmax]
    y = wk[base + nmax : base + 2 * nmax]
    u = wk[base + 2 * nmax : base + 3 * nmax]
    s = wk[base + 3 * nmax]
    src = np.empty((15, 2))
    dst = np.empty((15, 2))
    for i in range(15):
        src[i, 0] = fs[off_n + i]
        src[i, 1] = z[i]
    _left_mul_f(dt, fvt, fva, fvg, ftg, src, 2, dst)
    for i in range(15):
        u[i] = dst[i, 0]
        y[i] = dst[i, 1]
    for i in range(15, n):
        u[i] = fs[off_n + i]
        y[i] = z[i]
    nullspace_init(fs, ist, pi)
    for i in range(n):
        u[i] -= fs[off_n + i]
    if record:  # the recorded core transition is F' = F - u w^T (rows 9..14 of u are zero)
        scr = pi[PI_OFF_SCR] + SCR_F
        for i in range(9):
            fs[scr + 15 * i + 8] -= u[i]
    for i in range(n):
        for j in range(n):
            P[i, j] += -u[i] * y[j] - y[i] * u[j] + s * u[i] * u[j]


@_jit
def _m3(wk: FloatArray, k: int) -> FloatArray:
    """The ``k``-th (3, 3) matrix of the work buffer."""
    return wk[27 + 9 * k : 36 + 9 * k].reshape((3, 3))


@_jit
def _propagate(
    fs: FloatArray,
    ist: IntArray,
    pf: FloatArray,
    pi: IntArray,
    w0: FloatArray,
    w1: FloatArray,
    f0: FloatArray,
    f1: FloatArray,
    dt: float,
    record: bool,
    wk: FloatArray,
) -> None:
    """Nominal midpoint step and ``P <- F P F^T + Q`` (clone blocks: ``F P_xc``; ``P_cc`` unchanged).

    ``wk`` (:func:`work_buffer`) holds every temporary, so a step allocates nothing.
    """
    a0 = wk[0:3]
    a1 = wk[3:6]
    wm = wk[6:9]
    f = wk[9:12]
    for i in range(3):
        a0[i] = w0[i] - fs[13 + i]
        a1[i] = w1[i] - fs[13 + i]
        wm[i] = 0.5 * (a0[i] + a1[i])
        f[i] = 0.5 * (f0[i] + f1[i]) - fs[10 + i]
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
    qw, qx, qy, qz = fs[6], fs[7], fs[8], fs[9]
    hw, hx, hy, hz = _qexp(ph[0], ph[1], ph[2])
    mw, mx, my, mz = _qmul(qw, qx, qy, qz, hw, hx, hy, hz)
    ew, ex, ey, ez = _qexp(p1[0], p1[1], p1[2])
    nw, nx, ny, nz = _qmul(qw, qx, qy, qz, ew, ex, ey, ez)
    nw, nx, ny, nz = _qnormalize(nw, nx, ny, nz)
    rh = _m3(wk, 0)
    _rotmat(mw, mx, my, mz, rh)
    r1 = _m3(wk, 1)
    _rotmat(nw, nx, ny, nz, r1)
    fn = wk[18:21]
    for i in range(3):
        fn[i] = rh[i, 0] * f[0] + rh[i, 1] * f[1] + rh[i, 2] * f[2]
    acc0 = fn[0]
    acc1 = fn[1]
    acc2 = fn[2] - pf[PF_G]
    half_dt2 = 0.5 * dt * dt
    vx, vy, vz = fs[3], fs[4], fs[5]
    fs[0] += vx * dt + half_dt2 * acc0
    fs[1] += vy * dt + half_dt2 * acc1
    fs[2] += vz * dt + half_dt2 * acc2
    fs[3] = vx + acc0 * dt
    fs[4] = vy + acc1 * dt
    fs[5] = vz + acc2 * dt
    fs[6], fs[7], fs[8], fs[9] = nw, nx, ny, nz

    # Jacobian blocks (derivation in ekf.propagation_jacobian). d(phi)/d(bg):
    # half step -dt/2 I + [wm - a0]x dt^2/48, full step -dt I - [a0 - a1]x dt^2/12.
    dh = _m3(wk, 2)
    d1 = _m3(wk, 3)
    u = wk[21:24]
    e = wk[24:27]
    for i in range(3):
        u[i] = c48 * (wm[i] - a0[i])
        e[i] = -c12 * (a0[i] - a1[i])
    _skew_into(u, dh)
    _skew_into(e, d1)
    for i in range(3):
        dh[i, i] -= 0.5 * dt
        d1[i, i] -= dt
    kk = _m3(wk, 15)
    jr_h = _m3(wk, 4)
    _right_jacobian_into(ph[0], ph[1], ph[2], jr_h, kk)
    jr_1 = _m3(wk, 5)
    _right_jacobian_into(p1[0], p1[1], p1[2], jr_1, kk)
    tmp = _m3(wk, 6)
    rjd_h = _m3(wk, 7)
    _mm3_into(rh, jr_h, tmp)
    _mm3_into(tmp, dh, rjd_h)  # d(theta_half)/d(bg)
    dfn = _m3(wk, 8)
    _skew_mul(fn, rjd_h, dfn)  # -d(fn)/d(bg)
    sk = _m3(wk, 9)
    _skew_into(fn, sk)  # [fn]x
    fvt = _m3(wk, 10)
    _scaled_into(sk, -dt, fvt)
    fva = _m3(wk, 11)
    _scaled_into(rh, -dt, fva)
    fvg = _m3(wk, 12)
    _scaled_into(dfn, -dt, fvg)
    ftg = _m3(wk, 14)
    _mm3_into(r1, jr_1, tmp)
    _mm3_into(tmp, d1, ftg)

    P = cov_view(fs, pi)
    n = 15 + 3 * ist[IST_NCLONE]
    if pi[PI_OC] != 0:
        _oc_prepare(fs, ist, pi, P, n, wk)
    M = wk[WK_BASE : WK_BASE + 15 * n].reshape((15, n))
    _left_mul_f(dt, fvt, fva, fvg, ftg, P, n, M)  # F P[:15, :n]
    T = wk[171:396].reshape((15, 15))
    for i in range(15):
        for j in range(15):
            T[i, j] = M[j, i]  # (F P_xx)^T = P_xx F^T
    C = wk[396:621].reshape((15, 15))
    _left_mul_f(dt, fvt, fva, fvg, ftg, T, 15, C)  # F P_xx F^T
    for i in range(15):
        for j in range(15):
            P[i, j] = 0.5 * (C[i, j] + C[j, i])
        for j in range(15, n):
            P[i, j] = M[i, j]
            P[j, i] = M[i, j]
    var_a = pf[PF_VAR_A]
    qpp = var_a * dt * dt * dt / 3.0
    qpv = var_a * dt * dt / 2.0
    qvv = var_a * dt
    qtt = pf[PF_VAR_G] * dt
    qaa = pf[PF_VAR_BA] * dt
    qgg = pf[PF_VAR_BG] * dt
    for i in range(3):
        P[i, i] += qpp
        P[i, 3 + i] += qpv
        P[3 + i, i] += qpv
        P[3 + i, 3 + i] += qvv
        P[6 + i, 6 + i] += qtt
        P[9 + i, 9 + i] += qaa
        P[12 + i, 12 + i] += qgg
    if record:
        scr = pi[PI_OFF_SCR] + SCR_F
        for i in range(225):
            fs[scr + i] = 0.0
        for i in range(15):
            fs[scr + 16 * i] = 1.0
        for i in range(3):
            fs[scr + 15 * i + 3 + i] = dt
            for k in range(3):
                fs[scr + 15 * i + 6 + k] = 0.5 * dt * fvt[i, k]
                fs[scr + 15 * i + 9 + k] = 0.5 * dt * fva[i, k]
                fs[scr + 15 * i + 12 + k] = 0.5 * dt * fvg[i, k]
                fs[scr + 15 * (3 + i) + 6 + k] = fvt[i, k]
                fs[scr + 15 * (3 + i) + 9 + k] = fva[i, k]
                fs[scr + 15 * (3 + i) + 12 + k] = fvg[i, k]
                fs[scr + 15 * (6 + i) + 12 + k] = ftg[i, k]
    if pi[PI_OC] != 0:
        _oc_transition(fs, ist, pi, P, n, dt, fvt, fva, fvg, ftg, wk, record)


@_jit
def _gap(fs: FloatArray, ist: IntArray, pf: FloatArray, pi: IntArray, dt: float, record: bool) -> None:
    """An input gap: nothing is integrated; the covariance grows by the configured gap uncertainty."""
    P = cov_view(fs, pi)
    gv = pf[PF_GAP_VEL_VAR]
    ga = pf[PF_GAP_ATT_RATE_VAR] * dt * dt
    for i in range(3):
        P[i, i] += gv * dt * dt
        P[3 + i, 3 + i] += gv
        P[6 + i, 6 + i] += ga
        P[9 + i, 9 + i] += pf[PF_VAR_BA] * dt
        P[12 + i, 12 + i] += pf[PF_VAR_BG] * dt
    ist[IST_STILL_COUNT] = 0
    ist[IST_STILL_IDX] = 0
    if record:
        scr = pi[PI_OFF_SCR] + SCR_F
        for i in range(225):
            fs[scr + i] = 0.0
        for i in range(15):
            fs[scr + 16 * i] = 1.0


@_jit
def _still_push(
    fs: FloatArray, ist: IntArray, pf: FloatArray, pi: IntArray, w: FloatArray, f: FloatArray
) -> bool:
    """Add a sample to the detector window; still when the window is full, the accelerometer's
    ``sqrt(total variance + |newer-half mean - older-half mean|^2)`` (per-axis variances summed) is
    at most ``PF_STILL_ACC_STD`` and every bias-corrected gyro norm is at most ``PF_STILL_GYRO``.

    The decision is for the newest sample, at the end of the window. A smooth start of walking is an
    acceleration trend, which the spread alone reaches late (with it, the fitted simulator's starts
    were called still for up to ~0.6 s, at up to 0.85 m/s); the trend shifts the half means at once."""
    ns = pi[PI_NSTILL]
    off = pi[PI_OFF_STILL]
    idx = ist[IST_STILL_IDX]
    base = off + 6 * idx
    for i in range(3):
        fs[base + i] = w[i]
        fs[base + 3 + i] = f[i]
    ist[IST_STILL_IDX] = (idx + 1) % ns
    if ist[IST_STILL_COUNT] < ns:
        ist[IST_STILL_COUNT] += 1
    if ist[IST_STILL_COUNT] < ns:
        return False
    thr_g2 = pf[PF_STILL_GYRO] * pf[PF_STILL_GYRO]
    m0 = m1 = m2 = 0.0
    for k in range(ns):
        b = off + 6 * k
        g2 = 0.0
        for i in range(3):
            e = fs[b + i] - fs[13 + i]
            g2 += e * e
        m0 += fs[b + 3]
        m1 += fs[b + 4]
        m2 += fs[b + 5]
        if g2 > thr_g2:
            return False
    m0 /= ns
    m1 /= ns
    m2 /= ns
    var = 0.0
    for k in range(ns):
        b = off + 6 * k + 3
        e0 = fs[b] - m0
        e1 = fs[b + 1] - m1
        e2 = fs[b + 2] - m2
        var += e0 * e0
        var += e1 * e1
        var += e2 * e2
    var /= ns
    nh = ns // 2
    h0 = h1 = h2 = 0.0
    for j in range(nh):
        b = off + 6 * ((idx - j + ns) % ns) + 3
        h0 += fs[b]
        h1 += fs[b + 1]
        h2 += fs[b + 2]
    h0 = 2.0 * (h0 / nh - m0)  # newer-half mean minus older-half mean (even ns)
    h1 = 2.0 * (h1 / nh - m1)
    h2 = 2.0 * (h2 / nh - m2)
    var += h0 * h0 + h1 * h1 + h2 * h2
    return bool(var <= pf[PF_STILL_ACC_STD] * pf[PF_STILL_ACC_STD])


@_jit
def _diverged(fs: FloatArray, ist: IntArray, pf: FloatArray, pi: IntArray) -> bool:
    """Whether the estimate has left what a handheld device can do: a non-finite state or core
    variance, a speed above ``PF_DIV_SPEED``, or a bias component beyond ``PF_DIV_BA`` / ``PF_DIV_BG``."""
    P = cov_view(fs, pi)
    for i in range(16):
        if not math.isfinite(fs[i]):
            return True
    for i in range(15):
        if not math.isfinite(P[i, i]):
            return True
    if fs[3] * fs[3] + fs[4] * fs[4] + fs[5] * fs[5] > pf[PF_DIV_SPEED] * pf[PF_DIV_SPEED]:
        return True
    for i in range(3):  # noqa: SIM110 - numba compiles no generator expressions
        if abs(fs[10 + i]) > pf[PF_DIV_BA] or abs(fs[13 + i]) > pf[PF_DIV_BG]:
            return True
    return False


@_jit
def _divergence_reset(fs: FloatArray, ist: IntArray, pf: FloatArray, pi: IntArray) -> None:
    """Start the kinematics over where the filter has diverged (:func:`_diverged`), keeping position,
    attitude and clones: velocity 0 with the gap's velocity variance, biases 0 with their initial
    variances, their cross-covariances dropped. A non-finite attitude or position is replaced too
    (identity attitude, origin) with large variances. Counted in ``TC_DIVERGENCE_RESETS``."""
    P = cov_view(fs, pi)
    n = 15 + 3 * ist[IST_NCLONE]
    bad_pose = False
    for i in range(10):
        if not math.isfinite(fs[i]):
            bad_pose = True
    for i in range(15):
        if not math.isfinite(P[i, i]):
            bad_pose = True
    if bad_pose:
        for i in range(n):
            for j in range(n):
                P[i, j] = 0.0
        for i in range(3):
            fs[i] = 0.0
            P[i, i] = pf[PF_CEIL]
            P[6 + i, 6 + i] = pf[PF_CEIL + 2]
        fs[6], fs[7], fs[8], fs[9] = 1.0, 0.0, 0.0, 0.0
        off_c = pi[PI_OFF_C]
        for j in range(ist[IST_NCLONE]):
            for i in range(3):
                fs[off_c + 3 * j + i] = 0.0
                P[15 + 3 * j + i, 15 + 3 * j + i] = pf[PF_CEIL]
    for i in range(3, 6):
        fs[i] = 0.0
    for i in range(10, 16):
        fs[i] = 0.0
    for i in range(3, 15):
        if 6 <= i < 9:
            continue
        for j in range(n):
            P[i, j] = 0.0
            P[j, i] = 0.0
    for i in range(3):
        P[3 + i, 3 + i] = pf[PF_GAP_VEL_VAR]
        P[9 + i, 9 + i] = pf[PF_INIT_VAR_BA]
        P[12 + i, 12 + i] = pf[PF_INIT_VAR_BG]
    ist[IST_SPEED_GATE_RUN] = 0
    ist[pi[PI_OFF_TC] + TC_DIVERGENCE_RESETS] += 1
    nullspace_init(fs, ist, pi)


@_jit
def add_clone(fs: FloatArray, ist: IntArray, pi: IntArray, t_ns: int) -> None:
    """Drop clones older than ``t_ns - PI_KEEP_NS``, then clone the position at ``t_ns`` (newest last)."""
    P = cov_view(fs, pi)
    nc = ist[IST_NCLONE]
    off_ct = pi[PI_OFF_CT]
    off_c = pi[PI_OFF_C]
    oldest = t_ns - pi[PI_KEEP_NS]
    drop = 0
    while drop < nc and ist[off_ct + drop] < oldest:
        drop += 1
    if nc - drop >= pi[PI_KMAX]:
        drop = nc - pi[PI_KMAX] + 1
    if drop > 0:
        keep = nc - drop
        n_new = 15 + 3 * keep
        for i in range(n_new):
            oi = i if i < 15 else i + 3 * drop
            for j in range(n_new):
                oj = j if j < 15 else j + 3 * drop
                P[i, j] = P[oi, oj]
        off_n = pi[PI_OFF_N]
        for j in range(keep):
            ist[off_ct + j] = ist[off_ct + j + drop]
            for i in range(3):
                fs[off_c + 3 * j + i] = fs[off_c + 3 * (j + drop) + i]
                fs[off_n + 15 + 3 * j + i] = fs[off_n + 15 + 3 * (j + drop) + i]
        nc = keep
    n = 15 + 3 * nc
    i0 = n
    off_n = pi[PI_OFF_N]
    for i in range(3):
        fs[off_c + 3 * nc + i] = fs[i]
        fs[off_n + n + i] = fs[off_n + i]
    for i in range(3):
        for j in range(n):
            P[i0 + i, j] = P[i, j]
            P[j, i0 + i] = P[j, i]
        for j in range(3):
            P[i0 + i, i0 + j] = P[i, j]
    ist[off_ct + nc] = t_ns
    ist[IST_NCLONE] = nc + 1
    ist[pi[PI_OFF_TC] + TC_CLONES] += 1


@_jit
def _save_core(fs: FloatArray, pi: IntArray, x_off: int, p_off: int) -> None:
    P = cov_view(fs, pi)
    base = pi[PI_OFF_SCR]
    for i in range(16):
        fs[base + x_off + i] = fs[i]
    for i in range(15):
        for j in range(15):
            fs[base + p_off + 15 * i + j] = P[i, j]


@_jit
def _step(
    fs: FloatArray,
    ist: IntArray,
    pf: FloatArray,
    pi: IntArray,
    t_ns: int,
    w: FloatArray,
    f: FloatArray,
    wk: FloatArray,
) -> int:
    """One valid sample (finite, later than the state time): propagate or bridge a gap, detect
    stillness and apply a ZUPT, clone at clone instants (and the constant speed in that mode)."""
    tc = pi[PI_OFF_TC]
    record = pi[PI_RECORD] != 0
    if t_ns % pi[PI_PERIOD_NS] != 0:
        ist[tc + TC_OFF_GRID] += 1
    if record:
        _save_core(fs, pi, SCR_X_POST, SCR_P_POST)
    dt_ns = t_ns - ist[IST_T]
    dt = dt_ns * 1e-9
    off_prev = pi[PI_OFF_PREV]
    if dt_ns > pi[PI_MAX_DT_NS]:
        _gap(fs, ist, pf, pi, dt, record)
        ist[tc + TC_GAPS] += 1
        status = FLAG_USED | FLAG_GAP
    else:
        if ist[IST_HAVE_PREV] != 0:
            w0 = fs[off_prev : off_prev + 3]  # read before the sample is stored there below
            f0 = fs[off_prev + 3 : off_prev + 6]
        else:
            w0 = w
            f0 = f
        _propagate(fs, ist, pf, pi, w0, w, f0, f, dt, record, wk)
        ist[tc + TC_STEPS] += 1
        status = FLAG_USED
    # both leave P exactly symmetric; only the variance bounds remain to apply
    _clamp_core(cov_view(fs, pi), 15 + 3 * ist[IST_NCLONE], ist, pf, pi)
    if record:
        _save_core(fs, pi, SCR_X_PRIOR, SCR_P_PRIOR)
    for i in range(3):
        fs[off_prev + i] = w[i]
        fs[off_prev + 3 + i] = f[i]
    ist[IST_HAVE_PREV] = 1
    ist[IST_T] = t_ns
    still = _still_push(fs, ist, pf, pi, w, f)
    ist[IST_STILL] = 1 if still else 0
    if still:
        ist[tc + TC_STILL_SAMPLES] += 1
        if pi[PI_ZUPT] != 0 and t_ns <= ist[IST_ZUPT_VETO_UNTIL]:
            ist[tc + TC_ZUPT_VETOED] += 1
        elif pi[PI_ZUPT] != 0:
            res = zupt_update(fs, ist, pf, pi, pf[PF_ZUPT_VAR], KIND_ZUPT, pi[PI_GATE_ZUPT] != 0)
            if res == 1:
                ist[tc + TC_ZUPTS] += 1
                status |= FLAG_ZUPT
                if pi[PI_OC] != 0:
                    nullspace_init(fs, ist, pi)  # see _oc_transition: a ZUPT's jump is not constrained
            elif res == 0:
                ist[tc + TC_ZUPT_GATED] += 1
    if t_ns % pi[PI_CLONE_NS] == 0:
        if pi[PI_MODE] != MODE_NONE and _diverged(fs, ist, pf, pi):  # mode none: the pure INS
            _divergence_reset(fs, ist, pf, pi)
        add_clone(fs, ist, pi, t_ns)
        status |= FLAG_CLONE
        if pi[PI_MODE] == MODE_CONSTANT and not still:
            z = np.full(3, pf[PF_CONST_SPEED])
            var = np.full(3, pf[PF_CONST_VAR])
            use = np.zeros(3, dtype=np.int64)
            use[0] = 1
            out = np.empty(5)
            speed_update(fs, ist, pf, pi, t_ns - pi[PI_WINDOW_NS], t_ns, z, var, use, KIND_CONSTANT, out)
    return status


@_jit
def _entry(
    fs: FloatArray,
    ist: IntArray,
    arr: IntArray,
    pf: FloatArray,
    pi: IntArray,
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
        arr[AC_IMU_IN] += 1
    ok = True
    for i in range(3):
        if not (math.isfinite(w[i]) and math.isfinite(f[i])):
            ok = False
    if not ok:
        if live:
            arr[AC_NON_FINITE] += 1
        return -1
    if t_ns <= ist[IST_T]:
        if live:
            arr[AC_DT_NONPOSITIVE] += 1
        return -2
    status = _step(fs, ist, pf, pi, t_ns, w, f, wk)
    if live:
        cap = pi[PI_LOG_CAP]
        k = arr[AC_LOG_SEQ] % cap
        log_t[k] = t_ns
        for i in range(3):
            log_u[k, i] = w[i]
            log_u[k, 3 + i] = f[i]
        arr[AC_LOG_SEQ] += 1
    return status


@_jit
def imu_one(
    fs: FloatArray,
    ist: IntArray,
    arr: IntArray,
    pf: FloatArray,
    pi: IntArray,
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
    return _entry(fs, ist, arr, pf, pi, t_ns, w, f, log_t, log_u, True, work_buffer(pi))


@_jit
def imu_run(
    fs: FloatArray,
    ist: IntArray,
    arr: IntArray,
    pf: FloatArray,
    pi: IntArray,
    t_ns: IntArray,
    u: FloatArray,
    start: int,
    stop_t_ns: int,
    status: IntArray,
    log_t: IntArray,
    log_u: FloatArray,
    live: bool,
) -> int:
    """Samples ``start..`` of ``t_ns`` (n,), ``u`` (n, 6) ``[gyro, accel]``; ``status`` (n,) receives
    each status. Stops after a clone instant or a used sample at or after ``stop_t_ns`` so that the
    caller can take a snapshot or apply held measurements; returns the index of the next sample."""
    return imu_run_states(
        fs,
        ist,
        arr,
        pf,
        pi,
        t_ns,
        u,
        start,
        stop_t_ns,
        status,
        log_t,
        log_u,
        live,
        np.zeros((0, 16)),
        np.zeros((0, 15, 15)),
    )


@_jit
def imu_run_states(
    fs: FloatArray,
    ist: IntArray,
    arr: IntArray,
    pf: FloatArray,
    pi: IntArray,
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
    P = cov_view(fs, pi)
    i = start
    w = np.empty(3)
    f = np.empty(3)
    wk = work_buffer(pi)
    while i < n:
        for k in range(3):
            w[k] = u[i, k]
            f[k] = u[i, 3 + k]
        st = _entry(fs, ist, arr, pf, pi, t_ns[i], w, f, log_t, log_u, live, wk)
        status[i] = st
        if save and st > 0:
            for k in range(16):
                out_x[i, k] = fs[k]
            for r in range(15):
                for c in range(15):
                    out_p[i, r, c] = P[r, c]
        i += 1
        if st > 0 and ((st & FLAG_CLONE) != 0 or t_ns[i - 1] >= stop_t_ns):
            break
    return i
