"""Device-frame window velocity labels: ``v_dev = R_nd(t_end)^T (p(t_end) - p(t_start)) / W``.

``R_nd`` rotates the device (IMU) frame at the window end into the navigation frame of the ground truth.
The ground-truth orientations of ADVIO ``iphone/arkit.csv`` are those of the *camera* frame, not the
IMU frame, so :func:`fit_mounting` estimates the fixed camera -> IMU rotation of each sequence by
aligning angular velocities: the body rates of the ARKit orientations (finite differences of
consecutive quaternions) against the gyro resampled at the same instants, in a least-squares
rotation fit (Kabsch / SVD), over a grid of time offsets (the best is kept). The residual RMS of the
aligned rates (rad/s) and the fraction of rate energy it leaves are reported so that a poor fit shows
as a number. ``q_nd = q_nc ⊗ q_cd`` then gives the device orientation at every ARKit instant.

The orientations are not always given in the positions' frame: in ADVIO ``arkit.csv`` the attitude's
world frame is rotated against the (y-up) position frame by a constant, sequence-specific rotation of
36-179 degrees (the rotated specific force ``R_nd f`` averaged over a second points 35-175 degrees away
from +y, steady within a sequence), while in the Aalto recordings the two agree to about 1 degree.
:func:`fit_world_rotation` therefore fits that rotation ``q_pw`` by aligning the positions' second
derivative plus gravity with the rotated specific force (both smoothed alike, Kabsch) and reports the
residual in m/s^2; the labels use ``q_pw ⊗ q_nd``.

Conventions as in :mod:`deep_speed_ins.geometry` (Hamilton, scalar first, ``q_nb`` maps body to
navigation). Times are integer nanoseconds.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from deep_speed_ins.errors import DataError
from deep_speed_ins.geometry import (
    quat_conj,
    quat_from_rotmat,
    quat_log,
    quat_mul,
    quat_normalize,
    quat_to_rotmat,
)
from deep_speed_ins.units import NS_PER_S

__all__ = [
    "MountingFit",
    "WorldFit",
    "body_rates_from_orientations",
    "device_orientations",
    "fit_mounting",
    "fit_world_rotation",
    "interpolate_orientations",
    "window_velocity_labels",
    "window_velocity_labels_covered",
]

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

_MAX_RATE_STEP_S = 0.05
"""Orientation pairs further apart than this are not differenced (tracking gaps)."""
_MIN_RATE_STEP_S = 0.005
"""Nor pairs closer than this (duplicated stamps would turn into huge rates)."""
_MIN_RATE_RAD_S = 0.05
"""Samples where both rates are below this carry no direction information and are left out."""


@dataclass(frozen=True)
class MountingFit:
    """The fixed rotation between the ground-truth orientation frame ``c`` and the device frame ``d``.

    ``q_cd`` ``(4,)`` maps device-frame vectors into the ``c`` frame (``w_c = R(q_cd) w_d``);
    ``time_offset_s``: added to the gyro stamps to match the ground truth's clock (the grid point of
    lowest residual); ``residual_rad_s``: RMS of ``w_c - R w_d`` over ``n_samples`` instants;
    ``relative_residual``: that residual's energy over the rate energy (0 = perfect, 1 = no fit).
    """

    q_cd: tuple[float, float, float, float]
    time_offset_s: float
    residual_rad_s: float
    relative_residual: float
    n_samples: int

    def as_dict(self) -> dict[str, Any]:
        return {
            "q_cd_wxyz": [round(v, 6) for v in self.q_cd],
            "time_offset_s": round(self.time_offset_s, 4),
            "residual_rad_s": round(self.residual_rad_s, 4),
            "relative_residual": round(self.relative_residual, 5),
            "n_samples": self.n_samples,
        }


def body_rates_from_orientations(t_ns: I64, q_nb: F64) -> tuple[I64, F64, NDArray[np.bool_]]:
    """Body-frame angular velocity between consecutive orientations ``q_nb`` ``(k, 4)`` at ``t_ns``.

    Returns mid-point instants ``(k-1,)``, rates ``(k-1, 3)`` rad/s (``log(q_k^* q_{k+1}) / dt``) and a
    mask ``(k-1,)`` of the pairs that are usable (``5 ms <= dt <= 50 ms``).
    """
    q = quat_normalize(q_nb)
    dq = quat_mul(quat_conj(q[:-1]), q[1:])
    dt = np.diff(t_ns).astype(np.float64) / NS_PER_S
    ok = (dt >= _MIN_RATE_STEP_S) & (dt <= _MAX_RATE_STEP_S)
    rates = quat_log(dq) / np.where(ok, dt, 1.0)[:, None]
    mid = t_ns[:-1] + np.diff(t_ns) // 2
    return mid, rates, ok


def _kabsch(a: F64, b: F64) -> F64:
    """Rotation ``R`` ``(3, 3)`` minimising ``sum |a_i - R b_i|^2`` for ``a``, ``b`` ``(n, 3)``."""
    h = b.T @ a
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T))
    r: F64 = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return r


def fit_mounting(
    gyro_t_ns: I64,
    gyro_rad_s: F64,
    truth_t_ns: I64,
    q_nc: F64,
    *,
    offsets_s: F64 | None = None,
) -> MountingFit:
    """Fit the fixed rotation ``q_cd`` with ``w_c = R(q_cd) w_d`` (see :class:`MountingFit`).

    ``gyro_t_ns`` ``(n,)``, ``gyro_rad_s`` ``(n, 3)``; ``truth_t_ns`` ``(k,)``, ``q_nc`` ``(k, 4)``.
    The gyro is box-averaged over each orientation pair's interval (so both sides measure the same mean
    rate) at every offset of ``offsets_s``. Orientation rows repeating the previous one (a tracker that
    did not update) are left out first (default: -0.6..+0.6 s in 10 ms steps, then 1 ms steps
    around the best; the ADVIO ARKit stamps lag the IMU's by about 0.3 s).
    """
    fresh = np.concatenate([[True], np.any(np.diff(q_nc, axis=0) != 0.0, axis=1)])
    truth_t_ns, q_nc = truth_t_ns[fresh], q_nc[fresh]
    if offsets_s is None:
        coarse = _fit_on_grid(gyro_t_ns, gyro_rad_s, truth_t_ns, q_nc, np.arange(-0.6, 0.6001, 0.01))
        return _fit_on_grid(
            gyro_t_ns, gyro_rad_s, truth_t_ns, q_nc, coarse.time_offset_s + np.arange(-0.01, 0.01001, 0.001)
        )
    return _fit_on_grid(gyro_t_ns, gyro_rad_s, truth_t_ns, q_nc, np.asarray(offsets_s, dtype=np.float64))


def _fit_on_grid(gyro_t_ns: I64, gyro_rad_s: F64, truth_t_ns: I64, q_nc: F64, grid: F64) -> MountingFit:
    _, w_c, ok = body_rates_from_orientations(truth_t_ns, q_nc)
    tg = (gyro_t_ns - gyro_t_ns[0]).astype(np.float64) / NS_PER_S
    # The gyro's running integral by the trapezoid rule (a rectangle rule would shift it half a sample).
    steps = 0.5 * (gyro_rad_s[1:] + gyro_rad_s[:-1]) * np.diff(tg)[:, None]
    cum = np.concatenate([np.zeros((1, 3)), np.cumsum(steps, axis=0)])  # (n, 3)
    t_a = (truth_t_ns[:-1] - gyro_t_ns[0]).astype(np.float64) / NS_PER_S
    t_b = (truth_t_ns[1:] - gyro_t_ns[0]).astype(np.float64) / NS_PER_S
    inside = ok & (t_a + grid.min() > tg[0]) & (t_b + grid.max() < tg[-1])
    best: tuple[float, F64, float, float, int] | None = None
    for off in grid:
        # Gyro stamps + off = truth clock, so the truth interval [a, b] is gyro [a - off, b - off].
        ia = np.stack([np.interp(t_a - off, tg, cum[:, k]) for k in range(3)], axis=1)
        ib = np.stack([np.interp(t_b - off, tg, cum[:, k]) for k in range(3)], axis=1)
        w_d = (ib - ia) / np.maximum(t_b - t_a, 1e-9)[:, None]
        rate = np.maximum(np.linalg.norm(w_c, axis=1), np.linalg.norm(w_d, axis=1))
        moving = rate > _MIN_RATE_RAD_S
        use = inside & moving
        if use.sum() < 50:
            continue
        r = _kabsch(w_c[use], w_d[use])
        res = w_c[use] - w_d[use] @ r.T
        sse = float(np.sum(res**2))
        if best is None or sse / use.sum() < best[0]:
            rel = sse / float(np.sum(w_c[use] ** 2))
            best = (sse / use.sum(), r, float(off), rel, int(use.sum()))
    if best is None:
        raise DataError("too few moving ground-truth orientation samples to fit the camera -> IMU rotation")
    mse, r, off, rel, n = best
    q = quat_from_rotmat(r)
    return MountingFit(
        q_cd=(float(q[0]), float(q[1]), float(q[2]), float(q[3])),
        time_offset_s=off,
        residual_rad_s=float(np.sqrt(mse)),
        relative_residual=rel,
        n_samples=n,
    )


@dataclass(frozen=True)
class WorldFit:
    """The constant rotation ``q_pw`` from the attitude's world frame into the positions' frame.

    ``residual_mps2``: RMS of ``p'' - g_p - R(q_pw) R_nd f`` per axis over ``n_samples`` instants (both
    sides smoothed over 0.21 s); ``angle_deg``: the rotation angle of ``q_pw``.
    """

    q_pw: tuple[float, float, float, float]
    residual_mps2: float
    angle_deg: float
    n_samples: int

    def as_dict(self) -> dict[str, Any]:
        return {
            "q_pw_wxyz": [round(v, 6) for v in self.q_pw],
            "world_residual_mps2": round(self.residual_mps2, 3),
            "world_angle_deg": round(self.angle_deg, 2),
            "world_n_samples": self.n_samples,
        }


_GRID_S = 0.01
_SMOOTH_SAMPLES = 21
_MAX_FIT_ACCEL_MPS2 = 5.0


def _box(x: F64) -> F64:
    kernel = np.ones(_SMOOTH_SAMPLES) / _SMOOTH_SAMPLES
    return np.stack([np.convolve(x[:, k], kernel, mode="same") for k in range(x.shape[1])], axis=1)


def fit_world_rotation(
    truth_t_ns: I64,
    position_m: F64,
    *,
    up_axis: int,
    orientation_t_ns: I64,
    q_nd: F64,
    accel_t_ns: I64,
    accel_mps2: F64,
    truth_offset_ns: int = 0,
    gravity_mps2: float = 9.81,
) -> WorldFit:
    """Fit ``q_pw`` with ``p'' + g up = R(q_pw) R(q_nd) f`` (see :class:`WorldFit`).

    ``truth_t_ns`` ``(k,)``, ``position_m`` ``(k, 3)`` (axis ``up_axis`` up); ``orientation_t_ns``
    ``(j,)``, ``q_nd`` ``(j, 4)`` on the same clock; ``accel_t_ns`` ``(n,)``, ``accel_mps2`` ``(n, 3)``
    on the IMU clock, ``truth_offset_ns`` added to it. Instants where the positions' acceleration
    exceeds 5 m/s^2 (tracking jumps) or the ground truth has a gap over 50 ms are left out.
    """
    lo = max(truth_t_ns[0], orientation_t_ns[0], accel_t_ns[0] + truth_offset_ns) + NS_PER_S
    hi = min(truth_t_ns[-1], orientation_t_ns[-1], accel_t_ns[-1] + truth_offset_ns) - NS_PER_S
    grid = np.arange(lo, hi, round(_GRID_S * NS_PER_S), dtype=np.int64)
    if grid.size < 10 * _SMOOTH_SAMPLES:
        raise DataError("too short a ground truth to fit the world rotation")
    rel = (grid - truth_t_ns[0]).astype(np.float64)
    tt = (truth_t_ns - truth_t_ns[0]).astype(np.float64)
    pos = np.stack([np.interp(rel, tt, position_m[:, k]) for k in range(3)], axis=1)
    acc = np.gradient(np.gradient(_box(pos), _GRID_S, axis=0), _GRID_S, axis=0)
    ta = (accel_t_ns + truth_offset_ns - truth_t_ns[0]).astype(np.float64)
    f = np.stack([np.interp(rel, ta, accel_mps2[:, k]) for k in range(3)], axis=1)
    r_nd = quat_to_rotmat(interpolate_orientations(grid, orientation_t_ns, q_nd))
    f_n = _box(np.einsum("nij,nj->ni", r_nd, f))
    up = np.zeros(3)
    up[up_axis] = gravity_mps2
    i = np.clip(np.searchsorted(truth_t_ns, grid), 1, truth_t_ns.size - 1)
    gap_ok = (truth_t_ns[i] - truth_t_ns[i - 1]) <= 0.05 * NS_PER_S
    use = gap_ok & (np.linalg.norm(acc, axis=1) < _MAX_FIT_ACCEL_MPS2)
    edge = _SMOOTH_SAMPLES * 3
    use[:edge] = False
    use[-edge:] = False
    if use.sum() < 100:
        raise DataError("too few clean ground-truth instants to fit the world rotation")
    target = acc[use] + up
    r = _kabsch(target, f_n[use])
    res = target - f_n[use] @ r.T
    q = quat_from_rotmat(r)
    return WorldFit(
        q_pw=(float(q[0]), float(q[1]), float(q[2]), float(q[3])),
        residual_mps2=float(np.sqrt(np.mean(res**2))),
        angle_deg=float(np.degrees(np.linalg.norm(quat_log(q)))),
        n_samples=int(use.sum()),
    )


def device_orientations(q_nc: F64, fit: MountingFit, world: WorldFit | None = None) -> F64:
    """``q_nd = q_pw ⊗ q_nc ⊗ q_cd`` ``(k, 4)``: the device orientation at every ground-truth instant
    (in the positions' frame when ``world`` is given)."""
    q = quat_mul(quat_normalize(q_nc), np.asarray(fit.q_cd)[None, :])
    if world is not None:
        q = quat_mul(np.asarray(world.q_pw)[None, :], q)
    return quat_normalize(q)


def interpolate_orientations(t_query_ns: I64, t_ns: I64, q: F64) -> F64:
    """Orientations ``(m, 4)`` at ``t_query_ns`` ``(m,)`` by slerp of ``q`` ``(k, 4)`` at ``t_ns``
    (clamped at the ends)."""
    qn = quat_normalize(q)
    i = np.clip(np.searchsorted(t_ns, t_query_ns, side="right") - 1, 0, t_ns.size - 2)
    span = np.maximum(t_ns[i + 1] - t_ns[i], 1).astype(np.float64)
    u = np.clip((t_query_ns - t_ns[i]).astype(np.float64) / span, 0.0, 1.0)
    q0, q1 = qn[i], qn[i + 1]
    q1 = np.where((np.sum(q0 * q1, axis=1) < 0)[:, None], -q1, q1)
    delta = quat_log(quat_mul(quat_conj(q0), q1))  # (m, 3)
    half = 0.5 * np.linalg.norm(delta * u[:, None], axis=1)
    axis = delta * u[:, None]
    sinc = np.where(half > 1e-12, np.sin(half) / np.where(half > 1e-12, 2.0 * half, 1.0), 0.5)
    step = np.concatenate([np.cos(half)[:, None], sinc[:, None] * axis], axis=1)
    return quat_normalize(quat_mul(q0, step))


def window_velocity_labels(
    t_end_ns: I64,
    window_s: float,
    *,
    truth_t_ns: I64,
    position_m: F64,
    orientation_t_ns: I64,
    q_nd: F64,
) -> F64:
    """Mean velocity of each window in the device frame at its end, ``(B, 3)`` m/s.

    ``v_dev = R(q_nd(t_end))^T (p(t_end) - p(t_end - window_s)) / window_s`` with positions linearly
    interpolated in ``truth_t_ns`` ``(k,)``, ``position_m`` ``(k, 3)`` and the orientation slerped in
    ``orientation_t_ns`` ``(j,)``, ``q_nd`` ``(j, 4)`` (device -> navigation).
    """
    t_start_ns = t_end_ns - round(window_s * NS_PER_S)
    tt = (truth_t_ns - truth_t_ns[0]).astype(np.float64)
    ts = (t_start_ns - truth_t_ns[0]).astype(np.float64)
    te = (t_end_ns - truth_t_ns[0]).astype(np.float64)
    dp = np.stack(
        [np.interp(te, tt, position_m[:, k]) - np.interp(ts, tt, position_m[:, k]) for k in range(3)], axis=1
    )
    r_nd = quat_to_rotmat(interpolate_orientations(t_end_ns, orientation_t_ns, q_nd))  # (B, 3, 3)
    out: F64 = np.einsum("bji,bj->bi", r_nd, dp) / window_s
    return out


def window_velocity_labels_covered(
    t_end_ns: I64,
    window_s: float,
    *,
    truth_t_ns: I64,
    position_m: F64,
    orientation_t_ns: I64,
    q_nd: F64,
    truth_offset_ns: int = 0,
) -> F64:
    """:func:`window_velocity_labels` of the windows ending at ``t_end_ns`` (IMU clock), taken at
    ``t_end_ns + truth_offset_ns`` on the ground truth's clock; NaN rows where the window is not inside
    both the positions' and the orientations' span."""
    shifted = t_end_ns + int(truth_offset_ns)
    v = window_velocity_labels(
        shifted,
        window_s,
        truth_t_ns=truth_t_ns,
        position_m=position_m,
        orientation_t_ns=orientation_t_ns,
        q_nd=q_nd,
    )
    first, last = max(truth_t_ns[0], orientation_t_ns[0]), min(truth_t_ns[-1], orientation_t_ns[-1])
    ok = (shifted - round(window_s * NS_PER_S) >= first) & (shifted <= last)
    v[~ok] = np.nan
    return v
