"""The EKF's state layout: one definition of every index, slice and packed-record field.

Two kinds of names:

* For Python callers (filter, smoother, pipeline, evaluation, tests): :class:`Nominal` (slices of the
  nominal state ``x`` (16,) ``[p, v, q_nb wxyz, ba, bg]``) and :class:`ErrorState` (slices of the error
  state ``dx`` (15 + 3k,) ``[dp, dv, dtheta, dba, dbg, dc_0, ...]``, the covariance's order), plus
  :func:`boxplus` / :func:`boxminus` between them.
* For the numba kernels (which need compile-time integer globals): the offsets those classes are built
  from (``X_*``, ``E_*``) and the fields of the kernels' packed records (prefix = record):

  ===================  =============  =====================================================
  record               prefix         holds
  ===================  =============  =====================================================
  ``iparams`` int64    ``IPARAM_``    integer configuration and the offsets of ``fstate``
  ``fparams`` float64  ``FPARAM_``    float configuration (variances, thresholds, gates)
  ``istate`` int64     ``ISTATE_``    integer state; clone times and ``COUNTER_*`` after it
  ``arrivals`` int64   ``ARRIVAL_``   arrival counters and the input-log position (never rolled back)
  ``fstate`` float64   (offsets)      nominal core, clones, ``P``, previous sample, still window,
                                      NIS statistics (``KIND_*``), recorder scratch (``SCRATCH_*``)
  ===================  =============  =====================================================

:func:`build_buffers` lays the records out for an :class:`~deep_speed_ins.ekf.config.EkfConfig`.

numba caches each kernel keyed on its own source file; the values here are compiled into the kernels.
After changing one, delete the kernel modules' numba cache files (``__pycache__/*.nbi``, ``*.nbc``) or
touch the kernel modules. The ahead-of-time build (:mod:`deep_speed_ins.ekf.compiled`) notices the
change itself (this file is in its source digest) and is rebuilt by ``make``.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Final, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from deep_speed_ins.ekf.gating import chi2_quantile
from deep_speed_ins.geometry import quat_exp, quat_log, quat_mul, quat_normalize
from deep_speed_ins.units import NS_PER_S

if TYPE_CHECKING:
    from deep_speed_ins.ekf.config import EkfConfig

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

# ---- nominal state x (16,): offsets ----
X_POS: Final = 0  # position (3,) m, navigation frame (ENU)
X_VEL: Final = 3  # velocity (3,) m/s, navigation frame
X_QUAT: Final = 6  # q_nb (4,) wxyz
X_BA: Final = 10  # accelerometer bias (3,) m/s^2
X_BG: Final = 13  # gyroscope bias (3,) rad/s
NOMINAL_DIM: Final = 16

# ---- error state dx (15 + 3k,): offsets (also the rows and columns of P) ----
E_POS: Final = 0
E_VEL: Final = 3
E_ATT: Final = 6  # rotation about the navigation axes: q_true = exp(dtheta) ⊗ q
E_BA: Final = 9
E_BG: Final = 12
CORE_DIM: Final = 15  # the core; clone j's position error follows at CORE_DIM + 3 j


class Nominal:
    """Slices of the nominal state ``x`` (16,) (and of its last axis in stacked states (n, 16))."""

    POSITION: Final = slice(X_POS, X_POS + 3)
    VELOCITY: Final = slice(X_VEL, X_VEL + 3)
    ORIENTATION: Final = slice(X_QUAT, X_QUAT + 4)
    ACCEL_BIAS: Final = slice(X_BA, X_BA + 3)
    GYRO_BIAS: Final = slice(X_BG, X_BG + 3)
    BIASES: Final = slice(X_BA, X_BG + 3)  # [ba, bg] (6,): gtsam's ConstantBias order
    KINEMATICS: Final = slice(X_POS, X_QUAT + 4)  # [p, v, q] (10,)
    SIZE: Final = NOMINAL_DIM


class ErrorState:
    """Slices of the error state ``dx`` (15 + 3k,), i.e. of the covariance's rows and columns."""

    POSITION: Final = slice(E_POS, E_POS + 3)
    VELOCITY: Final = slice(E_VEL, E_VEL + 3)
    ATTITUDE: Final = slice(E_ATT, E_ATT + 3)
    ACCEL_BIAS: Final = slice(E_BA, E_BA + 3)
    GYRO_BIAS: Final = slice(E_BG, E_BG + 3)
    BIASES: Final = slice(E_BA, E_BG + 3)
    KINEMATICS: Final = slice(E_POS, E_ATT + 3)  # [dp, dv, dtheta] (9,)
    POSE: Final = (E_POS, E_POS + 1, E_POS + 2, E_ATT, E_ATT + 1, E_ATT + 2)  # REP-103 x y z roll pitch yaw
    SIZE: Final = CORE_DIM

    @staticmethod
    def clone(j: int) -> slice:
        """The position error of clone ``j`` (oldest first)."""
        return slice(CORE_DIM + 3 * j, CORE_DIM + 3 * j + 3)


def boxplus(x: ArrayLike, dx: ArrayLike) -> FloatArray:
    """``x ⊞ dx`` for a nominal state ``(16 + 3k,)`` and an error ``(15 + 3k,)`` (k clones):
    ``p + dp``, ``v + dv``, ``exp(dtheta) ⊗ q``, ``ba + dba``, ``bg + dbg``, ``c_j + dc_j``."""
    x_arr = np.asarray(x, dtype=np.float64)
    d = np.asarray(dx, dtype=np.float64)
    out = np.empty_like(x_arr)
    out[:X_QUAT] = x_arr[:X_QUAT] + d[:E_ATT]
    out[Nominal.ORIENTATION] = quat_normalize(
        quat_mul(quat_exp(d[ErrorState.ATTITUDE]), x_arr[Nominal.ORIENTATION])
    )
    out[X_BA:] = x_arr[X_BA:] + d[E_BA:]
    return out


def boxminus(x1: ArrayLike, x2: ArrayLike) -> FloatArray:
    """``x1 ⊟ x2`` ``(15 + 3k,)``: the error that takes ``x2`` to ``x1``."""
    a = np.asarray(x1, dtype=np.float64)
    b = np.asarray(x2, dtype=np.float64)
    out = np.empty(a.shape[0] - 1)
    out[:E_ATT] = a[:X_QUAT] - b[:X_QUAT]
    qb = b[Nominal.ORIENTATION]
    q_rel = quat_mul(a[Nominal.ORIENTATION], np.array([qb[0], -qb[1], -qb[2], -qb[3]]))
    out[ErrorState.ATTITUDE] = quat_log(q_rel)
    out[E_BA:] = a[X_BA:] - b[X_BA:]
    return out


# ---- integer parameters / layout (iparams) ----
IPARAM_MAX_CLONES = 0
IPARAM_MAX_DIM = 1
IPARAM_STILL_LEN = 2
IPARAM_OFF_CLONES = 3
IPARAM_OFF_COV = 4
IPARAM_OFF_PREV = 5
IPARAM_OFF_STILL = 6
IPARAM_OFF_STATS = 7
IPARAM_OFF_SCRATCH = 8
IPARAM_CLONE_NS = 9
IPARAM_KEEP_NS = 10
IPARAM_WINDOW_NS = 11
IPARAM_MAX_DT_NS = 12
IPARAM_MODE = 13
IPARAM_ZUPT_ENABLED = 14
IPARAM_PERIOD_NS = 15
IPARAM_RECORD = 16
IPARAM_LOG_CAP = 17
IPARAM_OFF_CLONE_TIMES = 18
IPARAM_OFF_COUNTERS = 19
IPARAM_GATE_ZUPT = 20
IPARAM_GATE_FIX = 21
IPARAM_GATE_RECOVERY = 22  # consecutive gated CNN speeds before the next one is forced in (0: never)
IPARAM_OFF_NULLSPACE = 23  # offset of the yaw direction of the unobservable subspace (NMAX doubles)
IPARAM_OBS_CONSTRAINED = (
    24  # 1: observability-constrained transition and speed Jacobians (_oc_transition, speed_update)
)
IPARAM_SIZE = 25

MODE_CNN = 0
MODE_CONSTANT = 1
MODE_NONE = 2
MODE_VELOCITY = 3  # like MODE_CNN in the kernels: measurements come from outside

# ---- float parameters (fparams) ----
FPARAM_GRAVITY = 0
FPARAM_VAR_G = 1  # gyro white-noise PSD (rad/s)^2/Hz
FPARAM_VAR_A = 2  # accelerometer white-noise PSD (m/s^2)^2/Hz
FPARAM_VAR_BG = 3  # gyro bias random-walk PSD (rad/s^2)^2/Hz
FPARAM_VAR_BA = 4  # accelerometer bias random-walk PSD (m/s^3)^2/Hz
FPARAM_ZUPT_VAR = 5
FPARAM_STILL_ACC_STD = 6
FPARAM_STILL_GYRO = 7
FPARAM_CONST_SPEED = 8
FPARAM_CONST_VAR = 9
FPARAM_WINDOW_S = 10
FPARAM_MIN_DISP = 11
FPARAM_GAP_VEL_VAR = 12
FPARAM_GAP_ATT_RATE_VAR = 13
FPARAM_FLOOR = 14  # 5 entries: variance floors of the position, velocity, attitude, ba, bg blocks
FPARAM_CEIL = 19  # 5 entries: variance ceilings
FPARAM_GATE = 24  # FPARAM_GATE + m: chi-square gate for an m-dimensional innovation, m = 1..6
FPARAM_DIV_SPEED = 31  # divergence: speed estimate above this (m/s)
FPARAM_DIV_BA = 32  # divergence: an accelerometer-bias component above this (m/s^2)
FPARAM_DIV_BG = 33  # divergence: a gyro-bias component above this (rad/s)
FPARAM_INIT_VAR_BA = 34  # variance an accelerometer-bias component is reset to
FPARAM_INIT_VAR_BG = 35  # variance a gyro-bias component is reset to
FPARAM_ZUPT_VETO = (
    36  # a vertical window speed whose 2-sigma lower bound exceeds this (m/s) vetoes still ZUPTs
)
FPARAM_SIZE = 37

# ---- int state (istate) ----
ISTATE_TIME_NS = 0
ISTATE_N_CLONES = 1
ISTATE_HAVE_PREV = 2
ISTATE_STILL_COUNT = 3
ISTATE_STILL_IDX = 4
ISTATE_STILL = 5
ISTATE_SPEED_GATE_RUN = 6  # consecutive CNN speed updates rejected by the gate (rolled back with the state)
ISTATE_ZUPT_VETO_UNTIL = 7  # still-detector ZUPTs are skipped up to this time: a speed said "moving"
ISTATE_SIZE = 8
# clone times at iparams[IPARAM_OFF_CLONE_TIMES] (kmax entries),
# timeline counters at iparams[IPARAM_OFF_COUNTERS] (COUNTER_COUNT entries)

# ---- timeline counters (restored by a rollback, re-counted by the replay) ----
COUNTER_NAMES: tuple[str, ...] = (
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
    "velocity_applied",
    "velocity_rejected_gate",
    "velocity_no_clone",
)
COUNTER_STEPS = 0
COUNTER_GAPS = 1
COUNTER_ZUPTS = 2
COUNTER_ZUPT_GATED = 3
COUNTER_STILL_SAMPLES = 4
COUNTER_CLONES = 5
COUNTER_CONST_APPLIED = 6
COUNTER_CONST_GATED = 7
COUNTER_CONST_NEAR_ZERO = 8
COUNTER_SPEED_APPLIED = 9
COUNTER_SPEED_GATED = 10
COUNTER_SPEED_NEAR_ZERO = 11
COUNTER_SPEED_NO_CLONE = 12
COUNTER_SPEED_ZUPTS = 13
COUNTER_SPEED_ZUPT_GATED = 14
COUNTER_FIX_APPLIED = 15
COUNTER_FIX_GATED = 16
COUNTER_OFF_GRID = 17
COUNTER_FLOOR = 18
COUNTER_CEIL = 19
COUNTER_UPDATE_ILL = 20
COUNTER_SPEED_RECOVERIES = 21
COUNTER_DIVERGENCE_RESETS = 22
COUNTER_ZUPT_VETOED = 23
COUNTER_VELOCITY_APPLIED = 24
COUNTER_VELOCITY_GATED = 25
COUNTER_VELOCITY_NO_CLONE = 26
COUNTER_COUNT = 27

# ---- arrival counters (arrivals; never rolled back) ----
ARRIVAL_IMU_IN = 0
ARRIVAL_NON_FINITE = 1
ARRIVAL_DT_NONPOSITIVE = 2
ARRIVAL_LOG_SEQ = 3  # sequence number of the next logged (accepted) IMU sample
ARRIVAL_COUNT = 4

# ---- NIS statistics (fstate at iparams[IPARAM_OFF_STATS]) ----
# per kind [last, sum, count]; then the last of any kind
KIND_NAMES: tuple[str, ...] = ("zupt", "speed", "fix", "constant_speed", "speed_zupt", "velocity")
KIND_ZUPT = 0
KIND_SPEED = 1
KIND_FIX = 2
KIND_CONSTANT = 3
KIND_SPEED_ZUPT = 4
KIND_VELOCITY = 5
STATS_SIZE = 3 * len(KIND_NAMES) + 1

# ---- recorder scratch (fstate at iparams[IPARAM_OFF_SCRATCH]) ----
SCRATCH_X_PRIOR = 0  # nominal core after propagation (16,)
SCRATCH_P_PRIOR = NOMINAL_DIM  # core covariance after propagation (15, 15)
SCRATCH_F = NOMINAL_DIM + CORE_DIM * CORE_DIM  # the step's transition F (15, 15)
SCRATCH_X_POST = NOMINAL_DIM + 2 * CORE_DIM * CORE_DIM  # nominal core before the step (16,)
SCRATCH_P_POST = 2 * NOMINAL_DIM + 2 * CORE_DIM * CORE_DIM  # core covariance before the step (15, 15)
SCRATCH_SIZE = 2 * NOMINAL_DIM + 3 * CORE_DIM * CORE_DIM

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

# ---- step status flags, speed-update results, modes: see above; buffer construction ----


class Buffers(NamedTuple):
    """The kernels' configuration records and the sizes of the state records (:func:`build_buffers`)."""

    iparams: IntArray
    fparams: FloatArray
    fstate_size: int
    istate_size: int


def build_buffers(cfg: EkfConfig, record: bool) -> Buffers:
    """Lay out ``fstate`` / ``istate`` for ``cfg`` and fill ``iparams`` (IPARAM_SIZE,) / ``fparams``
    (FPARAM_SIZE,); ``record``: the kernels fill the forward-pass recorder's scratch."""
    kmax = cfg.max_clones
    nmax = CORE_DIM + 3 * kmax
    nstill = round(cfg.still_window_s * cfg.rate_hz)
    iparams = np.zeros(IPARAM_SIZE, dtype=np.int64)
    off = NOMINAL_DIM
    iparams[IPARAM_OFF_CLONES] = off
    off += 3 * kmax
    iparams[IPARAM_OFF_COV] = off
    off += nmax * nmax
    iparams[IPARAM_OFF_PREV] = off
    off += 6
    iparams[IPARAM_OFF_STILL] = off
    off += 6 * nstill
    iparams[IPARAM_OFF_STATS] = off
    off += STATS_SIZE
    iparams[IPARAM_OFF_SCRATCH] = off
    off += SCRATCH_SIZE
    iparams[IPARAM_OFF_NULLSPACE] = off
    off += nmax
    fstate_size = off
    iparams[IPARAM_MAX_CLONES] = kmax
    iparams[IPARAM_MAX_DIM] = nmax
    iparams[IPARAM_STILL_LEN] = nstill
    iparams[IPARAM_CLONE_NS] = cfg.clone_interval_ns
    iparams[IPARAM_KEEP_NS] = cfg.window_ns + cfg.max_speed_delay_ns
    iparams[IPARAM_WINDOW_NS] = cfg.window_ns
    iparams[IPARAM_MAX_DT_NS] = round(cfg.max_dt_s * NS_PER_S)
    iparams[IPARAM_MODE] = {
        "cnn": MODE_CNN,
        "constant": MODE_CONSTANT,
        "none": MODE_NONE,
        "velocity": MODE_VELOCITY,
    }[cfg.speed_mode.value]
    iparams[IPARAM_ZUPT_ENABLED] = int(cfg.zupt_enabled)
    iparams[IPARAM_PERIOD_NS] = cfg.period_ns
    iparams[IPARAM_RECORD] = int(record)
    samples_kept = (cfg.max_speed_delay_ns + 2 * cfg.clone_interval_ns) * cfg.rate_hz / NS_PER_S
    iparams[IPARAM_LOG_CAP] = 2 * math.ceil(samples_kept) + 64
    iparams[IPARAM_OFF_CLONE_TIMES] = ISTATE_SIZE
    iparams[IPARAM_OFF_COUNTERS] = ISTATE_SIZE + kmax
    iparams[IPARAM_GATE_ZUPT] = int(cfg.gate_zupt)
    iparams[IPARAM_GATE_FIX] = int(cfg.gate_fix)
    iparams[IPARAM_GATE_RECOVERY] = cfg.gate_recovery_count
    iparams[IPARAM_OBS_CONSTRAINED] = int(cfg.observability_constrained)
    istate_size = ISTATE_SIZE + kmax + COUNTER_COUNT
    fparams = np.zeros(FPARAM_SIZE)
    fparams[FPARAM_GRAVITY] = cfg.gravity_mps2
    fparams[FPARAM_VAR_G] = cfg.gyro_noise_density_rad_s_rthz**2
    fparams[FPARAM_VAR_A] = cfg.accel_noise_density_mps2_rthz**2
    fparams[FPARAM_VAR_BG] = cfg.gyro_bias_rw_rad_s2_rthz**2
    fparams[FPARAM_VAR_BA] = cfg.accel_bias_rw_mps2_s_rthz**2
    fparams[FPARAM_ZUPT_VAR] = cfg.zupt_sigma_mps**2
    fparams[FPARAM_STILL_ACC_STD] = cfg.still_accel_std_max_mps2
    fparams[FPARAM_STILL_GYRO] = cfg.still_gyro_norm_max_rad_s
    fparams[FPARAM_CONST_SPEED] = cfg.constant_speed_mps
    fparams[FPARAM_CONST_VAR] = cfg.constant_speed_sigma_mps**2
    fparams[FPARAM_WINDOW_S] = cfg.window_ns / NS_PER_S
    fparams[FPARAM_MIN_DISP] = cfg.speed_min_displacement_m
    fparams[FPARAM_GAP_VEL_VAR] = cfg.gap_velocity_sigma_mps**2
    fparams[FPARAM_GAP_ATT_RATE_VAR] = cfg.gap_attitude_rate_sigma_rad_s**2
    fparams[FPARAM_ZUPT_VETO] = cfg.zupt_veto_speed_mps
    fparams[FPARAM_DIV_SPEED] = cfg.divergence_speed_mps
    fparams[FPARAM_DIV_BA] = cfg.divergence_accel_bias_mps2
    fparams[FPARAM_DIV_BG] = cfg.divergence_gyro_bias_rad_s
    fparams[FPARAM_INIT_VAR_BA] = cfg.initial_accel_bias_sigma_mps2**2
    fparams[FPARAM_INIT_VAR_BG] = cfg.initial_gyro_bias_sigma_rad_s**2
    floors = (
        cfg.position_sigma_min_m,
        cfg.velocity_sigma_min_mps,
        cfg.attitude_sigma_min_rad,
        cfg.accel_bias_sigma_min_mps2,
        cfg.gyro_bias_sigma_min_rad_s,
    )
    ceilings = (
        cfg.position_sigma_max_m,
        cfg.velocity_sigma_max_mps,
        cfg.attitude_sigma_max_rad,
        cfg.accel_bias_sigma_max_mps2,
        cfg.gyro_bias_sigma_max_rad_s,
    )
    for i in range(5):
        fparams[FPARAM_FLOOR + i] = floors[i] ** 2
        fparams[FPARAM_CEIL + i] = ceilings[i] ** 2
    for m in range(1, 7):
        fparams[FPARAM_GATE + m] = chi2_quantile(cfg.gating_probability, m)
    return Buffers(iparams, fparams, fstate_size, istate_size)


HOST_COUNTER_NAMES: Final[tuple[str, ...]] = (
    "imu_before_init",
    "initializations",
    "resets",
    "speed_in",
    "speed_rejected_non_finite",
    "speed_rejected_invalid",
    "speed_ignored_mode",
    "speed_not_initialized",
    "speed_misaligned",
    "speed_held",
    "speed_pending_overflow",
    "speed_too_late",
    "velocity_in",
    "velocity_rejected_non_finite",
    "velocity_rejected_invalid",
    "velocity_ignored_mode",
    "velocity_not_initialized",
    "velocity_misaligned",
    "velocity_held",
    "velocity_pending_overflow",
    "velocity_too_late",
    "fix_in",
    "fix_rejected_non_finite",
    "fix_rejected_invalid",
    "fix_not_initialized",
    "fix_held",
    "fix_pending_overflow",
    "fix_too_late",
    "rollbacks",
    "replayed_samples",
)
"""Counters the filter keeps on the host side (Python), reported beside :data:`COUNTER_NAMES`."""


class KernelBuffers(NamedTuple):
    """The argument order of the measurement-update kernels (``zupt_update(*buffers, ...)``)."""

    fstate: FloatArray
    istate: IntArray
    fparams: FloatArray
    iparams: IntArray
