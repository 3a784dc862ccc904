"""Strapdown error-state EKF with zero-velocity updates, clone-based window-speed updates and fixes.

State and frames (see :mod:`deep_speed_ins.geometry`): local ENU navigation frame (z up, gravity
``[0, 0, -g]``), accelerometer = specific force. The nominal state is position, velocity, ``q_nb``,
accelerometer bias and gyroscope bias (16 numbers); the error state has 15 dimensions
``[dp, dv, dtheta, dba, dbg]`` with ``boxplus``: ``p + dp``, ``v + dv``, ``exp(dtheta) ⊗ q`` (the attitude
error is a rotation about the *navigation* axes, so the pose covariance is directly REP-103's
"rotation about fixed X, Y, Z"), ``ba + dba``, ``bg + dbg``. Appended to it are the **stochastic
clones** of the position at every absolute-time multiple of ``clone_interval_s`` (3 each), kept while
they are at most ``window_s + max_speed_delay_s`` old.

Inputs, all fed the same way by the ROS node, the replay tool and the evaluation:

* :meth:`InsEkf.on_imu` / :meth:`InsEkf.on_imu_batch` / :meth:`InsEkf.on_imu_batch_states` (the batch
  that also returns every sample's state and covariance): samples on the absolute-time grid. Each step is
  the midpoint mechanization of :func:`support.strapdown.strapdown_step` on the means of two
  consecutive bias-corrected samples, with process noise from the IMU noise densities and bias random
  walks. ``dt <= 0`` is rejected and counted; ``dt > max_dt_s`` is a gap: nothing is integrated, the
  covariance is inflated, the gap is counted. The quaternion is normalised every step, ``P`` is
  symmetrised and its core variances are kept between floors and ceilings.
* A still detector over ``still_window_s`` (accelerometer spread and gyro norm) applies a ZUPT
  (``v = 0``) at every still sample.
* :meth:`InsEkf.on_speed`: the CNN label ``|p(t_end) - p(t_start)| / window_s`` is modelled exactly as
  ``h(x) = |c(t_end) - c(t_start)| / window_s`` of two clones; optional horizontal and vertical parts.
  A speed arrives late: the filter keeps a snapshot at every clone instant and a log of its inputs,
  rolls back to the snapshot at ``t_end``, applies the speed there and replays the logged inputs
  (IMU samples and other measurements, in order), which gives the same state as applying it on
  time. A speed below ``zupt_speed_threshold_mps`` also applies a ZUPT at ``t_end``.
* :meth:`InsEkf.on_position_fix`: a 3-D position fix (rolled back the same way when late).

Every measurement is Mahalanobis-gated against a chi-square quantile (``gating_probability``) and
applied in Joseph form; rejections are counted and the NIS is kept (:meth:`InsEkf.nis_summary`).

Ordering rule (it defines "the same as on time"): a measurement for time ``t`` is applied right after
the first IMU sample at or after ``t`` (speeds: the sample at ``t_end``), after the measurements already
applied at that sample. The heavy lifting is in :mod:`deep_speed_ins.ekf.kernels` (numba).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from deep_speed_ins.ekf import layout
from deep_speed_ins.ekf.compiled import (
    add_clone,
    fix_update,
    imu_one,
    imu_run,
    nullspace_init,
    speed_update,
    velocity_update,
    zupt_update,
)
from deep_speed_ins.ekf.config import EkfConfig, SpeedMode, as_float_array
from deep_speed_ins.ekf.layout import Nominal
from deep_speed_ins.ekf.odometry_covariance import estimate_from_state
from deep_speed_ins.ekf.records import (
    ForwardRecord,
    MeasurementResult,
    OdometryEstimate,
    SpeedMeasurement,
    VelocityMeasurement,
)
from deep_speed_ins.ekf.rollback import FixEvent, Measurement, RollbackLog, Snapshot, TimeQueue
from deep_speed_ins.ekf.still_init import StillInitializer, explicit_start
from deep_speed_ins.errors import ConfigError

__all__ = ["InsEkf"]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

_SPEED_REASONS = {
    layout.SPEED_APPLIED: "applied",
    layout.SPEED_GATED: "rejected_gate",
    layout.SPEED_NO_CLONE: "no_clone",
    layout.SPEED_NEAR_ZERO: "near_zero_displacement",
    layout.SPEED_ILL: "ill_conditioned",
}

_INT64_MIN = int(np.iinfo(np.int64).min)
_INT64_MAX = int(np.iinfo(np.int64).max)


class InsEkf:
    """The error-state EKF (module docstring); see :class:`EkfConfig` for every parameter.

    ``record=True`` stores the forward pass (:attr:`record`) for the smoothers; samples are then
    processed one by one (slower, same results).

    Speed measurements (``on_speed``, mode ``cnn``) are handled by time:

    * ``t_end`` later than the newest IMU sample: held (at most ``max_pending``) and applied when the
      IMU reaches ``t_end``;
    * ``t_end`` at the newest sample: applied now;
    * older: rolled back to the snapshot at ``t_end``, applied, inputs replayed; if ``t_end`` is more
      than ``max_speed_delay_s`` old or its snapshot is gone, rejected as too late (``speed_too_late``);
    * ends not on clone instants, or ``t_end - t_start`` not the window: rejected (``speed_misaligned``);
      no clone at an end (after a gap or just after initialisation): ``speed_no_clone``;
    * predicted displacement below ``speed_min_displacement_m`` in a component: that component is
      skipped and counted (``speed_near_zero``); the ZUPTs cover standing still.

    With both horizontal and vertical parts given, the update uses ``[|dp_xy|, |dp_z|] / W`` (the total
    is implied by them); with one part, ``[|dp|, part] / W``; with none, ``|dp| / W``.
    """

    def __init__(self, config: EkfConfig | None = None, *, record: bool = False) -> None:
        cfg = config if config is not None else EkfConfig()
        if not isinstance(cfg, EkfConfig):
            raise ConfigError(f"config must be an EkfConfig, got {type(cfg).__name__}")
        self._cfg = cfg
        self._record_enabled = bool(record)
        self._build_params()
        self._allocate()

    # ---- setup ----

    def _build_params(self) -> None:
        buffers = layout.build_buffers(self._cfg, self._record_enabled)
        self._iparams, self._fparams = buffers.iparams, buffers.fparams
        self._fstate_size, self._istate_size = buffers.fstate_size, buffers.istate_size

    def _allocate(self) -> None:
        cap = int(self._iparams[layout.IPARAM_LOG_CAP])
        self._fstate = np.zeros(self._fstate_size)
        self._istate = np.zeros(self._istate_size, dtype=np.int64)
        self._arrivals = np.zeros(layout.ARRIVAL_COUNT, dtype=np.int64)
        self._log_t = np.zeros(cap, dtype=np.int64)
        self._log_u = np.zeros((cap, 6))
        self._history = RollbackLog()
        self._pending: TimeQueue[Measurement] = TimeQueue()
        self._host_counts = dict.fromkeys(layout.HOST_COUNTER_NAMES, 0)
        self._initialized = False
        self._still_init = StillInitializer(self._cfg)
        self._record: ForwardRecord | None = ForwardRecord() if self._record_enabled else None
        self._record_seq0 = 0
        self._status1 = np.zeros(1, dtype=np.int64)
        self._out = np.zeros(8)

    # ---- properties ----

    @property
    def config(self) -> EkfConfig:
        """The configuration."""
        return self._cfg

    @property
    def initialized(self) -> bool:
        """Whether the filter has a state (from :meth:`initialize` or a still interval)."""
        return self._initialized

    @property
    def t_ns(self) -> int:
        """Time of the newest processed IMU sample (ns); 0 before initialisation."""
        return int(self._istate[layout.ISTATE_TIME_NS]) if self._initialized else 0

    @property
    def is_still(self) -> bool:
        """Whether the still detector fired at the newest sample."""
        return bool(self._istate[layout.ISTATE_STILL])

    @property
    def counters(self) -> dict[str, int]:
        """Every counter: arrivals (never rolled back) and the filter timeline (replayed exactly)."""
        tc = int(self._iparams[layout.IPARAM_OFF_COUNTERS])
        out = {
            "imu_in": int(self._arrivals[layout.ARRIVAL_IMU_IN]),
            "rejected_non_finite": int(self._arrivals[layout.ARRIVAL_NON_FINITE]),
            "rejected_dt_nonpositive": int(self._arrivals[layout.ARRIVAL_DT_NONPOSITIVE]),
        }
        for i, name in enumerate(layout.COUNTER_NAMES):
            out[name] = int(self._istate[tc + i])
        out.update(self._host_counts)
        return out

    @property
    def last_nis(self) -> float:
        """NIS of the last applied update of any kind (nan before the first)."""
        if not self._initialized:
            return math.nan
        cnt = self._stats()
        return float(cnt[-1]) if any(cnt[3 * k + 2] > 0 for k in range(len(layout.KIND_NAMES))) else math.nan

    def _stats(self) -> FloatArray:
        off = int(self._iparams[layout.IPARAM_OFF_STATS])
        return self._fstate[off : off + layout.STATS_SIZE]

    def nis_summary(self) -> dict[str, dict[str, float]]:
        """Per update kind (``zupt``, ``speed``, ``fix``, ``constant_speed``, ``speed_zupt``): count of
        applied updates, their mean NIS and the last NIS."""
        st = self._stats()
        out: dict[str, dict[str, float]] = {}
        for k, name in enumerate(layout.KIND_NAMES):
            cnt = float(st[3 * k + 2])
            out[name] = {
                "count": cnt,
                "mean_nis": float(st[3 * k + 1] / cnt) if cnt > 0 else math.nan,
                "last_nis": float(st[3 * k]) if cnt > 0 else math.nan,
            }
        return out

    @property
    def record(self) -> ForwardRecord:
        """The forward-pass record (``record=True``), posterior of the newest step filled in."""
        if self._record is None:
            raise ConfigError("this InsEkf was created without record=True")
        if self._initialized and len(self._record) > 0:
            self._record.set_posterior(
                len(self._record) - 1, self._fstate[: layout.NOMINAL_DIM].copy(), self._core_cov()
            )
        return self._record

    def _cov(self) -> FloatArray:
        nmax = int(self._iparams[layout.IPARAM_MAX_DIM])
        off = int(self._iparams[layout.IPARAM_OFF_COV])
        return self._fstate[off : off + nmax * nmax].reshape(nmax, nmax)

    def _core_cov(self) -> FloatArray:
        return np.array(self._cov()[: layout.CORE_DIM, : layout.CORE_DIM])

    def nominal_state(self) -> FloatArray:
        """Copy of the nominal core ``[p, v, q_wxyz, ba, bg]`` (16,)."""
        return self._fstate[: layout.NOMINAL_DIM].copy()

    def augmented_state(self) -> FloatArray:
        """Copy of the nominal core followed by the clone positions (16 + 3k,)."""
        k = int(self._istate[layout.ISTATE_N_CLONES])
        off = int(self._iparams[layout.IPARAM_OFF_CLONES])
        return np.concatenate([self._fstate[: layout.NOMINAL_DIM], self._fstate[off : off + 3 * k]])

    def covariance(self, full: bool = False) -> FloatArray:
        """Copy of the core covariance (15, 15), or with ``full`` the augmented one (15 + 3k, 15 + 3k)."""
        n = layout.CORE_DIM + 3 * int(self._istate[layout.ISTATE_N_CLONES]) if full else layout.CORE_DIM
        return np.array(self._cov()[:n, :n])

    def kernel_buffers(self) -> layout.KernelBuffers:
        """Copies of the kernels' state and configuration records (:mod:`deep_speed_ins.ekf.layout`), to
        time or test a kernel on this filter's state without touching it."""
        return layout.KernelBuffers(
            self._fstate.copy(), self._istate.copy(), self._fparams.copy(), self._iparams.copy()
        )

    def yaw_nullspace(self) -> FloatArray:
        """Copy of the yaw direction ``N`` (15 + 3k,) of the unobservable subspace the kernels carry
        (:func:`~deep_speed_ins.ekf.update_kernels.nullspace_init`)."""
        off = int(self._iparams[layout.IPARAM_OFF_NULLSPACE])
        n = layout.CORE_DIM + 3 * int(self._istate[layout.ISTATE_N_CLONES])
        return self._fstate[off : off + n].copy()

    def clone_times_ns(self) -> IntArray:
        """Times of the clones in the state (k,), oldest first."""
        off = int(self._iparams[layout.IPARAM_OFF_CLONE_TIMES])
        return self._istate[off : off + int(self._istate[layout.ISTATE_N_CLONES])].copy()

    # ---- initialisation ----

    def reset(self) -> None:
        """Forget everything (state, history, pending measurements, counters except ``resets``)."""
        resets = self._host_counts["resets"] + 1
        self._allocate()
        self._host_counts["resets"] = resets

    def initialize(  # noqa: PLR0917 - the positional signature the ROS node codes against
        self,
        t_ns: int,
        position_m: ArrayLike,
        velocity_mps: ArrayLike,
        orientation_wxyz: ArrayLike,
        accel_bias_mps2: ArrayLike | None = None,
        gyro_bias_rad_s: ArrayLike | None = None,
        covariance: ArrayLike | None = None,
    ) -> None:
        """Start from a given state at ``t_ns``; biases default to zero, ``covariance`` (15, 15) to
        :meth:`EkfConfig.initial_covariance`. Clears the history (clones, snapshots, pending)."""
        start = explicit_start(
            position_m,
            velocity_mps,
            orientation_wxyz,
            accel_bias_mps2,
            gyro_bias_rad_s,
            self._cfg.initial_covariance() if covariance is None else covariance,
        )
        p, v, q, ba, bg, P0 = start
        self._start(int(t_ns), p, v, q, ba, bg, P0, None)

    def _start(  # noqa: PLR0917
        self,
        t_ns: int,
        p: FloatArray,
        v: FloatArray,
        q: FloatArray,
        ba: FloatArray,
        bg: FloatArray,
        P0: FloatArray,
        samples: FloatArray | None,
    ) -> None:
        fstate, istate, iparams = self._fstate, self._istate, self._iparams
        fstate[:] = 0.0
        tc = int(iparams[layout.IPARAM_OFF_COUNTERS])
        counters = istate[tc : tc + layout.COUNTER_COUNT].copy()
        istate[:] = 0
        istate[tc : tc + layout.COUNTER_COUNT] = counters
        fstate[Nominal.POSITION], fstate[Nominal.VELOCITY], fstate[Nominal.ORIENTATION] = p, v, q
        fstate[Nominal.ACCEL_BIAS], fstate[Nominal.GYRO_BIAS] = ba, bg
        self._cov()[: layout.CORE_DIM, : layout.CORE_DIM] = P0
        istate[layout.ISTATE_TIME_NS] = t_ns
        if samples is not None:
            off_prev = int(iparams[layout.IPARAM_OFF_PREV])
            fstate[off_prev : off_prev + 6] = samples[-1]
            istate[layout.ISTATE_HAVE_PREV] = 1
            nstill = int(iparams[layout.IPARAM_STILL_LEN])
            tail = samples[-nstill:]
            off_s = int(iparams[layout.IPARAM_OFF_STILL])
            fstate[off_s : off_s + 6 * tail.shape[0]] = tail.ravel()
            istate[layout.ISTATE_STILL_COUNT] = tail.shape[0]
            istate[layout.ISTATE_STILL_IDX] = tail.shape[0] % nstill
        self._history.clear()
        self._pending.clear()
        self._initialized = True
        self._host_counts["initializations"] += 1
        seq = int(self._arrivals[layout.ARRIVAL_LOG_SEQ]) - 1
        nullspace_init(fstate, istate, iparams)
        if t_ns % self._cfg.clone_interval_ns == 0:
            add_clone(fstate, istate, iparams, t_ns)
        self._take_snapshot(t_ns, seq)
        if self._record is not None:
            self._record = ForwardRecord()
            self._record_seq0 = seq
            self._record.append_step(
                t_ns, fstate[: layout.NOMINAL_DIM].copy(), self._core_cov(), np.eye(layout.CORE_DIM)
            )

    def _pre_init(self, t_ns: int, gyro: ArrayLike, accel: ArrayLike) -> bool:
        """Collect the first still interval (:class:`~deep_speed_ins.ekf.still_init.StillInitializer`)."""
        self._arrivals[layout.ARRIVAL_IMU_IN] += 1
        g = np.asarray(gyro, dtype=np.float64).reshape(3)
        a = np.asarray(accel, dtype=np.float64).reshape(3)
        if not (np.all(np.isfinite(g)) and np.all(np.isfinite(a))):
            self._arrivals[layout.ARRIVAL_NON_FINITE] += 1
            return False
        if t_ns <= self._still_init.last_t_ns:
            self._arrivals[layout.ARRIVAL_DT_NONPOSITIVE] += 1
            return False
        self._host_counts["imu_before_init"] += 1
        start = self._still_init.push(t_ns, g, a)
        if start is not None:
            zero = np.zeros(3)
            q, bg, P0 = start.orientation_wxyz, start.gyro_bias_rad_s, start.covariance
            self._start(t_ns, zero, zero, q, zero, bg, P0, start.samples)
        return True

    # ---- IMU ----

    def on_imu(self, t_ns: int, gyro_rad_s: ArrayLike, accel_mps2: ArrayLike) -> bool:
        """One grid sample: gyro (3,) rad/s, specific force (3,) m/s^2. Returns whether it was used
        (before initialisation: collected for the still initialisation)."""
        t = int(t_ns)
        if not self._initialized:
            return self._pre_init(t, gyro_rad_s, accel_mps2)
        g = gyro_rad_s if isinstance(gyro_rad_s, np.ndarray) else np.asarray(gyro_rad_s, dtype=np.float64)
        a = accel_mps2 if isinstance(accel_mps2, np.ndarray) else np.asarray(accel_mps2, dtype=np.float64)
        if g.shape != (3,) or a.shape != (3,):
            raise ConfigError(f"gyro_rad_s and accel_mps2 must have shape (3,), got {g.shape} and {a.shape}")
        st = int(
            imu_one(
                self._fstate,
                self._istate,
                self._arrivals,
                self._fparams,
                self._iparams,
                t,
                float(g[0]),
                float(g[1]),
                float(g[2]),
                float(a[0]),
                float(a[1]),
                float(a[2]),
                self._log_t,
                self._log_u,
            )
        )
        if st > 0:
            self._after_sample(st, int(self._arrivals[layout.ARRIVAL_LOG_SEQ]) - 1, live=True)
        return st > 0

    def on_imu_batch(
        self, t_ns: ArrayLike, gyro_rad_s: ArrayLike, accel_mps2: ArrayLike
    ) -> NDArray[np.bool_]:
        """Samples ``t_ns`` (n,), gyro (n, 3), accel (n, 3): the same as ``n`` calls of :meth:`on_imu`
        (bit-identical state), much faster. Returns the per-sample ``used`` flags (n,)."""
        return self._imu_batch(t_ns, gyro_rad_s, accel_mps2, with_states=False)[0]

    def on_imu_batch_states(
        self, t_ns: IntArray, gyro_rad_s: FloatArray, accel_mps2: FloatArray
    ) -> tuple[NDArray[np.bool_], FloatArray, FloatArray]:
        """:meth:`on_imu_batch` that also returns, for every sample, what :meth:`nominal_state` (16,)
        and :meth:`covariance` (15, 15) would return right after the per-sample :meth:`on_imu` call:
        ``used`` (n,), ``states`` (n, 16) and ``covariances`` (n, 15, 15), the rows of samples not used
        or before initialisation left NaN. Bit-identical to n calls of :meth:`on_imu` (the odometry
        pipeline's batch path, :mod:`deep_speed_ins.pipeline.odometry`)."""
        used, states, covariances = self._imu_batch(t_ns, gyro_rad_s, accel_mps2, with_states=True)
        assert states is not None
        assert covariances is not None
        return used, states, covariances

    def _imu_batch(
        self, t_ns: ArrayLike, gyro_rad_s: ArrayLike, accel_mps2: ArrayLike, *, with_states: bool
    ) -> tuple[NDArray[np.bool_], FloatArray | None, FloatArray | None]:
        """Both batch entry points: validate, feed the samples before initialisation one by one, the
        rest through :meth:`_run`; per-sample states and covariances only ``with_states``."""
        t = np.asarray(t_ns)
        if t.ndim != 1 or not np.issubdtype(t.dtype, np.integer):
            raise ConfigError(f"t_ns must be a 1-D integer array, got {t.dtype} {t.shape}")
        n = t.shape[0]
        g = np.asarray(gyro_rad_s, dtype=np.float64)
        a = np.asarray(accel_mps2, dtype=np.float64)
        if g.shape != (n, 3) or a.shape != (n, 3):
            raise ConfigError(f"gyro and accel must have shape ({n}, 3), got {g.shape} and {a.shape}")
        t64 = np.ascontiguousarray(t, dtype=np.int64)
        u = np.empty((n, 6))
        u[:, :3] = g
        u[:, 3:] = a
        status = np.zeros(n, dtype=np.int64)
        core = layout.CORE_DIM
        # the kernel fills the rows of used samples; NaN below
        out_x = np.empty((n, layout.NOMINAL_DIM)) if with_states else None
        out_p = np.empty((n, core, core)) if with_states else None
        filled = np.zeros(n, dtype=np.bool_)
        i = 0
        while i < n and not self._initialized:
            status[i] = 1 if self._pre_init(int(t64[i]), u[i, :3], u[i, 3:]) else -1
            if self._initialized and out_x is not None and out_p is not None:
                out_x[i] = self._fstate[: layout.NOMINAL_DIM]
                out_p[i] = self._cov()[:core, :core]
                filled[i] = True
            i += 1
        if i < n:
            self._run_kernel(t64, u, i, status=status, live=True, seq_base=-1, out_x=out_x, out_p=out_p)
            filled[i:] = status[i:] > 0
        if out_x is not None and out_p is not None:
            out_x[~filled] = np.nan
            out_p[~filled] = np.nan
        return np.asarray(status > 0), out_x, out_p

    def _run_kernel(
        self,
        t: IntArray,
        u: FloatArray,
        start: int,
        *,
        status: IntArray,
        live: bool,
        seq_base: int,
        out_x: FloatArray | None = None,
        out_p: FloatArray | None = None,
    ) -> None:
        """Feed samples ``start..`` through the kernel, stopping where Python has work (snapshot,
        held measurements, recording). ``seq_base``: log sequence of sample 0 when replaying.
        ``out_x`` (n, 16) / ``out_p`` (n, 15, 15): per-sample states and core covariances, stored
        after Python's work on a stopping sample (see :meth:`on_imu_batch_states`)."""
        n = t.shape[0]
        save = out_x is not None and out_p is not None
        ox = out_x if out_x is not None else np.zeros((0, layout.NOMINAL_DIM))
        op = out_p if out_p is not None else np.zeros((0, layout.CORE_DIM, layout.CORE_DIM))
        i = start
        step_stop = self._record is not None
        while i < n:
            if step_stop:
                stop_t = _INT64_MIN
            elif live and self._pending:
                stop_t = self._pending.first_t_ns()
            else:
                stop_t = _INT64_MAX
            i_next = int(
                imu_run(
                    self._fstate,
                    self._istate,
                    self._arrivals,
                    self._fparams,
                    self._iparams,
                    t,
                    u,
                    i,
                    stop_t,
                    status,
                    self._log_t,
                    self._log_u,
                    live,
                    ox,
                    op,
                )
            )
            st = int(status[i_next - 1])
            if st > 0:
                seq = int(self._arrivals[layout.ARRIVAL_LOG_SEQ]) - 1 if live else seq_base + i_next - 1
                self._after_sample(st, seq, live)
                if save:
                    ox[i_next - 1] = self._fstate[: layout.NOMINAL_DIM]
                    op[i_next - 1] = self._cov()[: layout.CORE_DIM, : layout.CORE_DIM]
            i = i_next

    def _scratch(self, field: int) -> FloatArray:
        """Copy of a recorder-scratch field: a nominal core (16,) or a core matrix (15, 15)."""
        off = int(self._iparams[layout.IPARAM_OFF_SCRATCH]) + field
        if field in (layout.SCRATCH_X_PRIOR, layout.SCRATCH_X_POST):
            return self._fstate[off : off + layout.NOMINAL_DIM].copy()
        core = layout.CORE_DIM
        return self._fstate[off : off + core * core].reshape(core, core).copy()

    def _after_sample(self, st: int, seq: int, live: bool) -> None:
        if self._record is not None:
            k = seq - self._record_seq0
            self._record.truncate(k)
            self._record.set_posterior(
                k - 1, self._scratch(layout.SCRATCH_X_POST), self._scratch(layout.SCRATCH_P_POST)
            )
            self._record.append_step(
                int(self._istate[layout.ISTATE_TIME_NS]),
                self._scratch(layout.SCRATCH_X_PRIOR),
                self._scratch(layout.SCRATCH_P_PRIOR),
                self._scratch(layout.SCRATCH_F),
                still=bool(self._istate[layout.ISTATE_STILL]),
            )
        if st & layout.FLAG_CLONE:
            self._take_snapshot(int(self._istate[layout.ISTATE_TIME_NS]), seq)
        if live and self._pending:
            self._apply_due()

    # ---- history ----

    def _take_snapshot(self, t_ns: int, seq: int) -> None:
        oldest = t_ns - self._cfg.max_speed_delay_ns - self._cfg.clone_interval_ns
        newest_seq = int(self._arrivals[layout.ARRIVAL_LOG_SEQ]) - 1
        cap = int(self._iparams[layout.IPARAM_LOG_CAP])
        snapshot = Snapshot(seq, self._fstate.copy(), self._istate.copy())
        self._history.take(t_ns, snapshot, oldest, newest_seq - cap + 1)

    def _log_times(self, seq_from: int, seq_to: int) -> IntArray:
        cap = int(self._iparams[layout.IPARAM_LOG_CAP])
        idx = np.arange(seq_from, seq_to + 1) % cap
        return self._log_t[idx]

    def _replay_samples(self, seq_from: int, seq_to: int) -> None:
        """Re-run logged samples ``seq_from..seq_to`` (inclusive)."""
        if seq_to < seq_from:
            return
        cap = int(self._iparams[layout.IPARAM_LOG_CAP])
        idx = np.arange(seq_from, seq_to + 1) % cap
        t = np.ascontiguousarray(self._log_t[idx])
        u = np.ascontiguousarray(self._log_u[idx])
        status = np.zeros(t.shape[0], dtype=np.int64)
        self._run_kernel(t, u, 0, status=status, live=False, seq_base=seq_from)

    def _apply_event(self, event: Measurement) -> MeasurementResult:
        if isinstance(event, SpeedMeasurement):
            return self._speed_now(event)
        if isinstance(event, VelocityMeasurement):
            return self._velocity_now(event)
        return self._fix_now(event)

    def _insert_late(self, target_seq: int, event: Measurement) -> MeasurementResult:
        """Roll back to the newest snapshot at or before ``target_seq``, replay up to that sample and
        the measurements already applied there, apply ``event``, replay the rest."""
        snap = self._history.latest_at_or_before(target_seq)
        self._fstate[:] = snap.fstate
        self._istate[:] = snap.istate
        if self._record is not None:
            self._record.truncate(snap.seq - self._record_seq0 + 1)
        newest = int(self._arrivals[layout.ARRIVAL_LOG_SEQ]) - 1
        result = self._history.insert_and_replay(
            snap, target_seq, newest, event, apply=self._apply_event, replay_samples=self._replay_samples
        )
        replayed = newest - snap.seq
        self._host_counts["rollbacks"] += 1
        self._host_counts["replayed_samples"] += replayed
        return dataclasses.replace(result, replayed_samples=replayed)

    def _apply_and_log(self, event: Measurement) -> MeasurementResult:
        """Apply ``event`` at the newest sample and log it (a rollback replays it in order)."""
        result = self._apply_event(event)
        self._history.events.append((int(self._arrivals[layout.ARRIVAL_LOG_SEQ]) - 1, event))
        return result

    def _hold_until_due(self, t_apply_ns: int, event: Measurement, kind: str) -> MeasurementResult:
        """Hold a measurement for the future until the IMU reaches ``t_apply_ns``; it is applied inside
        that sample's step (:meth:`_apply_due`), before the caller sees the sample's state. The odometry
        pipeline holds speeds in a :class:`~deep_speed_ins.ekf.rollback.TimeQueue` of its own, so that
        the odometry of the sample at ``t_end`` is taken before the speed is applied."""
        if len(self._pending) >= self._cfg.max_pending:
            self._host_counts[f"{kind}_pending_overflow"] += 1
            return MeasurementResult(False, "pending_overflow")
        self._pending.push(t_apply_ns, event)
        self._host_counts[f"{kind}_held"] += 1
        return MeasurementResult(False, "held_until_imu_reaches_it", pending=True)

    def _apply_due(self) -> None:
        for event in self._pending.pop_due(int(self._istate[layout.ISTATE_TIME_NS])):
            self._apply_and_log(event)

    # ---- speed ----

    def _speed_now(self, m: SpeedMeasurement) -> MeasurementResult:
        cfg = self._cfg
        z, var, use = m.components(cfg.speed_variance_min_mps2)
        out = self._out
        res = int(
            speed_update(
                self._fstate,
                self._istate,
                self._fparams,
                self._iparams,
                m.t_start_ns,
                m.t_end_ns,
                z,
                var,
                use,
                layout.KIND_SPEED,
                out,
            )
        )
        self._speed_zupt(m.speed_mps)
        return self._window_result(res)

    def _window_result(self, res: int) -> MeasurementResult:
        """The result of a speed or velocity kernel call (code ``res``, NIS and innovation in ``_out``)."""
        out = self._out
        dof = int(out[1])
        return MeasurementResult(
            accepted=res == layout.SPEED_APPLIED,
            reason=_SPEED_REASONS[res],
            nis=float(out[0]),
            innovation=tuple(float(v) for v in out[2 : 2 + dof]),
            dof=dof,
            t_applied_ns=int(self._istate[layout.ISTATE_TIME_NS]),
        )

    def _speed_zupt(self, speed_mps: float) -> None:
        """A window speed below ``zupt_speed_threshold_mps`` also applies a ZUPT at ``t_end``."""
        cfg = self._cfg
        if not (cfg.zupt_enabled and speed_mps < cfg.zupt_speed_threshold_mps):
            return
        zres = int(
            zupt_update(
                self._fstate,
                self._istate,
                self._fparams,
                self._iparams,
                cfg.speed_zupt_sigma_mps**2,
                layout.KIND_SPEED_ZUPT,
                True,
            )
        )
        tc = int(self._iparams[layout.IPARAM_OFF_COUNTERS])
        if zres == 1:
            self._istate[tc + layout.COUNTER_SPEED_ZUPTS] += 1
        elif zres == 0:
            self._istate[tc + layout.COUNTER_SPEED_ZUPT_GATED] += 1

    def _velocity_now(self, m: VelocityMeasurement) -> MeasurementResult:
        out = self._out
        res = int(
            velocity_update(
                self._fstate,
                self._istate,
                self._fparams,
                self._iparams,
                m.t_start_ns,
                m.t_end_ns,
                m.velocity_body_mps,
                m.covariance_mps2,
                out,
            )
        )
        self._speed_zupt(m.speed_mps)
        return self._window_result(res)

    def on_speed(self, m: SpeedMeasurement) -> MeasurementResult:
        """A window speed (see the class docstring for timing, alignment and rejection rules); taken in
        speed modes ``cnn`` and ``velocity`` (there: a speed without a velocity, or the pipeline's
        fallback pseudo-speed)."""
        if not isinstance(m, SpeedMeasurement):
            raise ConfigError(f"on_speed needs a SpeedMeasurement, got {type(m).__name__}")
        return self._window_measurement(m, "speed", (SpeedMode.CNN, SpeedMode.VELOCITY))

    def on_velocity(self, m: VelocityMeasurement) -> MeasurementResult:
        """A window's mean velocity in the body frame at its end (speed mode ``velocity``); timing,
        alignment and rejection rules are those of :meth:`on_speed`."""
        if not isinstance(m, VelocityMeasurement):
            raise ConfigError(f"on_velocity needs a VelocityMeasurement, got {type(m).__name__}")
        return self._window_measurement(m, "velocity", (SpeedMode.VELOCITY,))

    def _window_measurement(
        self, m: SpeedMeasurement | VelocityMeasurement, kind: str, modes: tuple[SpeedMode, ...]
    ) -> MeasurementResult:
        """Validate, then apply now, hold, or roll back for, a window measurement ending at ``t_end``."""
        cfg = self._cfg
        self._host_counts[f"{kind}_in"] += 1
        invalid = m.invalid_reason()
        if invalid is not None:
            self._host_counts[f"{kind}_rejected_{invalid}"] += 1
            return MeasurementResult(False, invalid)
        if cfg.speed_mode not in modes:
            self._host_counts[f"{kind}_ignored_mode"] += 1
            return MeasurementResult(False, f"speed_mode_{cfg.speed_mode.value}")
        if not self._initialized:
            self._host_counts[f"{kind}_not_initialized"] += 1
            return MeasurementResult(False, "not_initialized")
        hop = cfg.clone_interval_ns
        if m.t_end_ns - m.t_start_ns != cfg.window_ns or m.t_end_ns % hop != 0 or m.t_start_ns % hop != 0:
            self._host_counts[f"{kind}_misaligned"] += 1
            return MeasurementResult(False, "misaligned")
        t_now = int(self._istate[layout.ISTATE_TIME_NS])
        if m.t_end_ns > t_now:
            return self._hold_until_due(m.t_end_ns, m, kind)
        if m.t_end_ns == t_now:
            return self._apply_and_log(m)
        snapshot = self._history.at_time(m.t_end_ns)
        if t_now - m.t_end_ns > cfg.max_speed_delay_ns or snapshot is None:
            self._host_counts[f"{kind}_too_late"] += 1
            return MeasurementResult(False, "too_late")
        return self._insert_late(snapshot.seq, m)

    # ---- position fix ----

    def _fix_now(self, e: FixEvent) -> MeasurementResult:
        out = self._out
        res = int(
            fix_update(
                self._fstate, self._istate, self._fparams, self._iparams, e.position_m, e.covariance_m2, out
            )
        )
        reason = {1: "applied", 0: "rejected_gate", -3: "ill_conditioned"}[res]
        return MeasurementResult(
            accepted=res == 1,
            reason=reason,
            nis=float(out[0]),
            innovation=tuple(float(v) for v in out[1:4]),
            dof=3,
            t_applied_ns=int(self._istate[layout.ISTATE_TIME_NS]),
        )

    def on_position_fix(
        self, t_ns: int, position_m: ArrayLike, covariance_m2: ArrayLike
    ) -> MeasurementResult:
        """A navigation-frame position (3,) with covariance (3, 3) at ``t_ns``; applied after the first
        IMU sample at or after ``t_ns`` (held when in the future, rolled back when in the past)."""
        self._host_counts["fix_in"] += 1
        z = as_float_array("position_m", position_m, (3,)).copy()
        R = as_float_array("covariance_m2", covariance_m2, (3, 3)).copy()
        if not (np.all(np.isfinite(z)) and np.all(np.isfinite(R))):
            self._host_counts["fix_rejected_non_finite"] += 1
            return MeasurementResult(False, "non_finite")
        R = 0.5 * (R + R.T)
        if np.min(np.linalg.eigvalsh(R)) <= 0.0:
            self._host_counts["fix_rejected_invalid"] += 1
            return MeasurementResult(False, "covariance_not_positive_definite")
        if not self._initialized:
            self._host_counts["fix_not_initialized"] += 1
            return MeasurementResult(False, "not_initialized")
        t = int(t_ns)
        event = FixEvent(t, z, np.ascontiguousarray(R))
        t_now = int(self._istate[layout.ISTATE_TIME_NS])
        if t > t_now:
            return self._hold_until_due(t, event, "fix")
        newest = int(self._arrivals[layout.ARRIVAL_LOG_SEQ]) - 1
        first = self._history.snapshots[0]
        first_t_ns = self._history.times_ns[0]
        if t_now - t > self._cfg.max_speed_delay_ns or t < first_t_ns:
            self._host_counts["fix_too_late"] += 1
            return MeasurementResult(False, "too_late")
        times = self._log_times(first.seq + 1, newest)
        k = int(np.searchsorted(times, t, side="left"))
        target = first.seq + 1 + k
        if t == first_t_ns:
            target = first.seq
        if target >= newest:
            return self._apply_and_log(event)
        return self._insert_late(target, event)

    # ---- output ----

    def estimate(self) -> OdometryEstimate:
        """Pose, body twist and their REP-103 covariances at the newest sample."""
        if not self._initialized:
            raise ConfigError("estimate() before the filter is initialised")
        x = self._fstate
        off_prev = int(self._iparams[layout.IPARAM_OFF_PREV])
        have_prev = self._istate[layout.ISTATE_HAVE_PREV]
        w_b = x[off_prev : off_prev + 3] - x[Nominal.GYRO_BIAS] if have_prev else np.zeros(3)
        return estimate_from_state(
            int(self._istate[layout.ISTATE_TIME_NS]),
            x[: layout.NOMINAL_DIM],
            self._core_cov(),
            np.asarray(w_b, dtype=np.float64),
            self._cfg.gyro_noise_density_rad_s_rthz**2 * self._cfg.rate_hz,
        )
