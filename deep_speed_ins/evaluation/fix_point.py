"""The fix-point experiment of Cortés et al. (MLSP 2018) on one IMU pass: window speeds and position
fixes, the filter's forward pass through the odometry pipeline (:func:`~deep_speed_ins.evaluation.forward.
forward_pass`), then the smoother of :mod:`deep_speed_ins.ekf.smoother` (the model and its choices are
documented there).

Restart from the solution's start yaw. Levenberg-Marquardt starts from forward passes, and every
forward pass starts from the given yaw; when that yaw is far off (the evaluation's start alignment is
49 deg off the fixes' yaw by median on the shared recordings), both starts can lie in another basin.
So when the solution's start yaw differs from the given one by more than :data:`RESTART_YAW_RAD`, the
forward passes are run again from the solution's start yaw and the smoother is solved again from them,
over the same factor graph (the first forward pass's: same measurements, same prior); the solution of
lower cost is kept. Measured on swing-01 (constant pseudo-speed, the leave-sequences-out start yaw):
cost 694.7 -> 377.2, path RMSE 3.21 -> 1.04 m.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from deep_speed_ins.ekf.config import EkfConfig, SpeedMode
from deep_speed_ins.ekf.records import SpeedMeasurement
from deep_speed_ins.ekf.smoother import HUBER_K, SmoothedTrajectory, check_options, smooth
from deep_speed_ins.errors import ConfigError
from deep_speed_ins.evaluation.forward import forward_pass
from deep_speed_ins.geometry import quat_mul, quat_to_rotmat

__all__ = ["RESTART_YAW_RAD", "reconstruct_path"]

_Initial = tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], ArrayLike | None]

RESTART_YAW_RAD = 0.1
"""Solve again from the solution's start yaw when it moved more than this from the given start yaw."""


def _yaw_between_rad(q_a: ArrayLike, q_b: ArrayLike) -> float:
    """The rotation about the navigation frame's vertical that takes orientation ``q_b`` nearest to
    ``q_a`` (both ``q_nb`` wxyz)."""
    m = quat_to_rotmat(q_a) @ quat_to_rotmat(q_b).T
    return float(np.arctan2(m[1, 0] - m[0, 1], m[0, 0] + m[1, 1]))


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
    restart_yaw_rad: float | None = RESTART_YAW_RAD,
) -> SmoothedTrajectory:
    """Forward pass (IMU, speeds, position fixes) plus smoothing: the fix-point experiment.

    Args:
        t_ns: (n,) grid IMU stamps (multiples of the filter's period, strictly increasing; gaps are
            allowed); gyro_rad_s, accel_mps2: (n, 3).
        speeds: window speeds, each applied when the IMU reaches its ``t_end_ns`` (on time), one per
            window end.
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
        method, robust_k: the smoother (:func:`~deep_speed_ins.ekf.smoother.smooth`); method ``batch``
            also runs the filter without speeds, as a second start (the smoother's module docstring).
        restart_yaw_rad: method ``batch`` with ``initial_orientation_wxyz``: the restart threshold (module
            docstring); None: no restart.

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
    if np.any(np.diff(t) <= 0):
        raise ConfigError("reconstruct_path: t_ns must be strictly increasing")
    if g.shape != (t.shape[0], 3) or a.shape != (t.shape[0], 3):
        raise ConfigError(f"gyro and accel must have shape ({t.shape[0]}, 3), got {g.shape} and {a.shape}")
    if not (np.isfinite(fix_sigma_m) and fix_sigma_m > 0.0):
        raise ConfigError(f"fix_sigma_m must be positive, got {fix_sigma_m!r}")
    check_options(method, robust_k)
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
    fw = forward_pass(t, g, a, speeds, ft, fp, cfg, fix_cov, initial)
    if len(fw.record) == 0:
        raise ConfigError("reconstruct_path: the filter never initialised (no still interval?)")
    if method == "rts":
        return smooth(fw, cfg, method=method, robust_k=robust_k)
    plain_cfg = replace(cfg, speed_mode=SpeedMode.NONE)

    def plain_start(start: _Initial | None) -> list[NDArray[np.float64]]:
        # The filter without speeds, a second start: with tight speeds the filter can end up far from
        # the optimum (its one-shot linearisations, known overconfidence), in another basin (real
        # advio-20, ground-truth speeds: 1.2 m path RMSE from it, 0.28 m from this start).
        if cfg.speed_mode == SpeedMode.NONE:
            return []
        plain = forward_pass(t, g, a, [], ft, fp, plain_cfg, fix_cov, start)
        return [plain.record.x_post] if np.array_equal(plain.record.t_ns, fw.record.t_ns) else []

    traj = smooth(fw, cfg, method=method, robust_k=robust_k, other_starts=plain_start(initial))
    if initial is None or restart_yaw_rad is None:
        return traj
    dyaw = _yaw_between_rad(traj.orientation_wxyz[0], initial[2])
    if abs(dyaw) <= restart_yaw_rad:
        return traj
    q_z = np.array([np.cos(0.5 * dyaw), 0.0, 0.0, np.sin(0.5 * dyaw)])
    turned: _Initial = (initial[0], initial[1], quat_mul(q_z, initial[2]), initial[3])
    fw2 = forward_pass(t, g, a, speeds, ft, fp, cfg, fix_cov, turned)
    if not np.array_equal(fw2.record.t_ns, fw.record.t_ns):
        return traj
    # The same graph from the new starts only: the first solve already started from the filter's states.
    again = smooth(
        fw,
        cfg,
        method=method,
        robust_k=robust_k,
        other_starts=[*plain_start(turned), fw2.record.x_post],
        filter_start=False,
    )
    return again if again.cost < traj.cost else traj
