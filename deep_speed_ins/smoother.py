"""Rauch-Tung-Striebel smoother over a stored forward pass of :class:`~deep_speed_ins.ekf.InsEkf`.

``InsEkf(config, record=True)`` stores, per used IMU sample, the nominal core prior and posterior, the
core covariances and the transition ``F``; :func:`rts_smooth` runs the error-state RTS recursion
backwards over them::

    C_k   = P_k|k F_k+1^T P_k+1|k^-1
    x_k|N = x_k|k ⊞ C_k (x_k+1|N ⊟ x_k+1|k)
    P_k|N = P_k|k + C_k (P_k+1|N - P_k+1|k) C_k^T

**Approximation.** The filter's state is augmented with position clones, and the speed updates
couple the present to past positions; the exact smoother would run over the augmented state with its
changing dimension. This one smooths the 15-dim core alone, with the filter's core blocks: it treats the
core as Markov, i.e. it ignores the clone cross-covariances when it carries information backwards
(the filtered posteriors it starts from do include every update). Position fixes and ZUPTs act on the
core directly and are smoothed exactly (up to linearisation).

:func:`reconstruct_path` reproduces the fix-point experiment of Cortés et al. (MLSP 2018): a forward
pass with speeds and position fixes (ground truth every 17 s in the paper), then the smoother.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray

from deep_speed_ins.ekf import EkfConfig, ForwardRecord, InsEkf, SpeedMeasurement, boxminus, boxplus
from deep_speed_ins.errors import ConfigError

__all__ = ["SmoothedTrajectory", "reconstruct_path", "rts_smooth"]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


@dataclass(frozen=True, eq=False)
class SmoothedTrajectory:
    """Smoothed (and, for comparison, filtered) states at every recorded step.

    t_ns (n,); position_m, velocity_mps, accel_bias_mps2, gyro_bias_rad_s (n, 3); orientation_wxyz
    (n, 4); covariance (n, 15, 15) smoothed core covariance; filtered_position_m, filtered_velocity_mps
    (n, 3) and filtered_orientation_wxyz (n, 4) from the forward pass.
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
    """Error-state RTS smoothing of the 15-dim core over ``record`` (see the module docstring).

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
) -> SmoothedTrajectory:
    """Forward pass (IMU, speeds, position fixes) plus RTS smoothing: the fix-point experiment.

    Args:
        t_ns: (n,) grid IMU stamps; gyro_rad_s, accel_mps2: (n, 3).
        speeds: window speeds, each applied when the IMU reaches its ``t_end_ns`` (on time).
        fix_t_ns: (m,) fix times; fix_position_m: (m, 3) navigation-frame positions, each applied with
            covariance ``fix_sigma_m^2 I`` after the first IMU sample at or after its time.
        config: filter configuration (default :class:`EkfConfig`).
        fix_sigma_m: standard deviation of each fix; gate_fixes: whether the fixes are Mahalanobis-gated
            (off by default: in the experiment they are ground truth, to be trusted).
        initial_position_m, initial_velocity_mps, initial_orientation_wxyz, initial_covariance (15, 15):
            with ``initial_orientation_wxyz`` the filter starts at ``t_ns[0]`` from that pose (position
            default: the first fix if it is at ``t_ns[0]``, else the origin; velocity default zero).
            Without it, the filter initialises from the first still interval, in its own frame
            (``config.initial_yaw_rad``, origin at the start): the fixes must then be in that frame.

    Returns:
        The smoothed trajectory, one row per used IMU sample (plus the initial state).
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
    if not (np.isfinite(fix_sigma_m) and fix_sigma_m > 0.0):
        raise ConfigError(f"fix_sigma_m must be positive, got {fix_sigma_m!r}")
    cfg = config if config is not None else EkfConfig()
    filt = InsEkf(replace(cfg, gate_fix=gate_fixes), record=True)
    start = 0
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
        filt.initialize(int(t[0]), p0, v0, initial_orientation_wxyz, covariance=initial_covariance)
        start = 1
    cov = np.eye(3) * fix_sigma_m**2
    events: list[tuple[int, int, int]] = [(m.t_end_ns, 1, i) for i, m in enumerate(speeds)]
    events += [(int(tf), 0, i) for i, tf in enumerate(ft)]
    events.sort()
    i = start
    for t_event, kind, idx in events:
        j = int(np.searchsorted(t, t_event, side="left"))
        j = min(max(j + 1, i), t.shape[0])
        if j > i:
            filt.on_imu_batch(t[i:j], g[i:j], a[i:j])
            i = j
        if not filt.initialized:
            continue
        if kind == 1:
            filt.on_speed(speeds[idx])
        else:
            filt.on_position_fix(int(ft[idx]), fp[idx], cov)
    if i < t.shape[0]:
        filt.on_imu_batch(t[i:], g[i:], a[i:])
    return rts_smooth(filt.record)
