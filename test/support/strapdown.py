"""Strapdown inertial mechanization: an exact (fourth-order) reference and a cheap second-order step.

Model (ENU navigation frame, conventions of :mod:`deep_speed_ins.geometry`)::

    dq/dt = 1/2 q ⊗ [0, omega_b]        dv/dt = R(q) f_b + g_n        dp/dt = v

with ``g_n = [0, 0, -g]`` and ``f_b`` the measured specific force (``[0, 0, +g]`` flat and still).

:func:`integrate_strapdown` is the reference used by the tests. Between samples the IMU signals are
represented by the cubic through the four nearest samples (Lagrange, valid for irregular stamps; the
end intervals use the first / last four samples). Because attitude does not depend on velocity or
position, the steps are:

1. per interval, the attitude increment ``dq_k`` from two RK4 half steps starting at identity
   (the gyro at the interval's start, quarter, middle, three-quarter and end points), all intervals at
   once; the attitude at every stamp is the prefix product ``q0 ⊗ dq_0 ⊗ ... ⊗ dq_k-1`` (an
   associative scan, ``log2 n`` vectorised passes);
2. the navigation-frame acceleration ``a = R(q) f + g_n`` at the stamps and the interval midpoints;
   velocity by Simpson's rule and position by the rule that is exact for quadratic ``a``, each a
   cumulative sum.

The result is fourth-order in the sample interval: on the simulator's walk with turns and a swinging
phone (100 Hz, 60 s) the position error is of the order of a millimetre or less, where first-order Euler
is metres off.

:func:`strapdown_step` is one second-order (midpoint) step for a filter's nominal propagation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from deep_speed_ins.errors import ConfigError
from deep_speed_ins.geometry import quat_exp, quat_identity, quat_mul, quat_normalize, quat_rotate

__all__ = ["StrapdownResult", "integrate_strapdown", "strapdown_step"]

FloatArray = NDArray[np.float64]

_NS_PER_S = 1e9
_STENCIL = 4


@dataclass(frozen=True, eq=False)
class StrapdownResult:
    """Navigation state at every input stamp.

    position_m (n, 3), velocity_mps (n, 3), orientation_wxyz (n, 4) (``q_nb``, scalar part >= 0).
    """

    position_m: FloatArray
    velocity_mps: FloatArray
    orientation_wxyz: FloatArray


def _as_float(name: str, value: ArrayLike, shape: tuple[int, ...]) -> FloatArray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != shape:
        raise ConfigError(f"{name} must have shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ConfigError(f"{name} must be finite")
    return arr


def _stencils(n: int) -> NDArray[np.int64]:
    """Indices ``(n - 1, s)`` of the samples whose interpolant covers each interval."""
    s = min(_STENCIL, n)
    first = np.clip(np.arange(n - 1) - (s // 2 - 1), 0, n - s)
    return np.asarray(first[:, None] + np.arange(s)[None, :], dtype=np.int64)


def _interpolate(t_s: FloatArray, y: FloatArray, stencil: NDArray[np.int64], x_s: FloatArray) -> FloatArray:
    """Lagrange interpolation of ``y`` ``(n, d)`` at ``x_s`` ``(k,)``, one stencil row per point."""
    nodes = t_s[stencil]  # (k, s)
    s = stencil.shape[1]
    out = np.zeros((x_s.shape[0], y.shape[1]))
    for j in range(s):
        w = np.ones(x_s.shape[0])
        for i in range(s):
            if i != j:
                w *= (x_s - nodes[:, i]) / (nodes[:, j] - nodes[:, i])
        out += w[:, None] * y[stencil[:, j]]
    return out


def _rate_quat(omega: FloatArray) -> FloatArray:
    """Pure quaternions ``[0, omega]`` ``(k, 4)``."""
    return np.concatenate([np.zeros((omega.shape[0], 1)), omega], axis=1)


def _rk4_attitude(w0: FloatArray, w_mid: FloatArray, w1: FloatArray, h_s: FloatArray) -> FloatArray:
    """One RK4 step of ``dq/dt = q ⊗ [0, w] / 2`` from identity, for every row: ``(k, 4)``."""
    q0 = np.tile(quat_identity(), (w0.shape[0], 1))
    hh = h_s[:, None]
    p0, pm, p1 = _rate_quat(w0), _rate_quat(w_mid), _rate_quat(w1)
    k1 = 0.5 * quat_mul(q0, p0)
    k2 = 0.5 * quat_mul(q0 + 0.5 * hh * k1, pm)
    k3 = 0.5 * quat_mul(q0 + 0.5 * hh * k2, pm)
    k4 = 0.5 * quat_mul(q0 + hh * k3, p1)
    return quat_normalize(q0 + hh / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4))


def _prefix_products(q0: FloatArray, dq: FloatArray) -> FloatArray:
    """``[q0, q0 ⊗ dq_0, q0 ⊗ dq_0 ⊗ dq_1, ...]`` ``(k + 1, 4)`` by a Hillis-Steele scan."""
    x = dq.copy()
    step = 1
    while step < x.shape[0]:
        nxt = x.copy()
        nxt[step:] = quat_mul(x[:-step], x[step:])
        x = nxt
        step *= 2
    out = np.empty((dq.shape[0] + 1, 4))
    out[0] = q0
    out[1:] = quat_mul(q0, x)
    return quat_normalize(out)


def integrate_strapdown(  # noqa: PLR0917  (the documented positional reference signature)
    t_ns: ArrayLike,
    gyro_rad_s: ArrayLike,
    accel_mps2: ArrayLike,
    position0_m: ArrayLike,
    velocity0_mps: ArrayLike,
    orientation0_wxyz: ArrayLike,
    gravity_mps2: float = 9.81,
) -> StrapdownResult:
    """Integrate body-frame gyro and specific force from an initial state; fourth order (module doc).

    Args:
        t_ns: (n,) strictly increasing integer-nanosecond stamps, n >= 2 (irregular spacing is fine).
        gyro_rad_s: (n, 3) body angular rate.
        accel_mps2: (n, 3) body specific force including gravity (REP-145 sign).
        position0_m, velocity0_mps: (3,) navigation-frame state at ``t_ns[0]``.
        orientation0_wxyz: (4,) ``q_nb`` at ``t_ns[0]`` (normalised here).
        gravity_mps2: magnitude of gravity.

    Returns:
        The state at every stamp; index 0 is the initial state.

    Raises:
        ConfigError: on wrong shapes, non-finite values or stamps that do not increase.
    """
    t = np.asarray(t_ns)
    if t.ndim != 1 or t.shape[0] < 2 or not np.issubdtype(t.dtype, np.integer):
        raise ConfigError(f"t_ns must be a 1-D integer array of at least 2 stamps, got {t.dtype} {t.shape}")
    n = t.shape[0]
    if np.any(np.diff(t) <= 0):
        raise ConfigError("t_ns must be strictly increasing")
    gyro = _as_float("gyro_rad_s", gyro_rad_s, (n, 3))
    accel = _as_float("accel_mps2", accel_mps2, (n, 3))
    p0 = _as_float("position0_m", position0_m, (3,))
    v0 = _as_float("velocity0_mps", velocity0_mps, (3,))
    q0 = quat_normalize(_as_float("orientation0_wxyz", orientation0_wxyz, (4,)))
    if not (np.isfinite(gravity_mps2) and gravity_mps2 > 0.0):
        raise ConfigError(f"gravity_mps2 must be positive, got {gravity_mps2!r}")

    t_s = (t - t[0]).astype(np.float64) / _NS_PER_S
    h = np.diff(t_s)
    stencil = _stencils(n)
    start = t_s[:-1]
    w_q1 = _interpolate(t_s, gyro, stencil, start + 0.25 * h)
    w_mid = _interpolate(t_s, gyro, stencil, start + 0.5 * h)
    w_q3 = _interpolate(t_s, gyro, stencil, start + 0.75 * h)
    f_mid = _interpolate(t_s, accel, stencil, start + 0.5 * h)

    half = 0.5 * h
    dq_first = _rk4_attitude(gyro[:-1], w_q1, w_mid, half)
    dq_second = _rk4_attitude(w_mid, w_q3, gyro[1:], half)
    q = _prefix_products(q0, quat_mul(dq_first, dq_second))
    q_mid = quat_mul(q[:-1], dq_first)

    g_n = np.array([0.0, 0.0, -gravity_mps2])
    a = quat_rotate(q, accel) + g_n
    a_mid = quat_rotate(q_mid, f_mid) + g_n
    hh = h[:, None]
    dv = hh / 6.0 * (a[:-1] + 4.0 * a_mid + a[1:])
    v = np.empty((n, 3))
    v[0] = v0
    v[1:] = v0 + np.cumsum(dv, axis=0)
    dp = hh * v[:-1] + hh**2 / 6.0 * (a[:-1] + 2.0 * a_mid)
    p = np.empty((n, 3))
    p[0] = p0
    p[1:] = p0 + np.cumsum(dp, axis=0)
    return StrapdownResult(position_m=p, velocity_mps=v, orientation_wxyz=q)


def strapdown_step(  # noqa: PLR0917  (positional, like the EKF kernel it mirrors)
    q: ArrayLike,
    v: ArrayLike,
    p: ArrayLike,
    gyro0: ArrayLike,
    gyro1: ArrayLike,
    accel0: ArrayLike,
    accel1: ArrayLike,
    dt_s: float,
    gravity: float = 9.81,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """One second-order (midpoint) strapdown step over ``dt_s`` between two IMU samples.

    The gyro and specific force are taken as linear in time over the step, i.e. their means ``w_m``,
    ``f_m`` act at the midpoint::

        q1  = q ⊗ exp(w_m dt)
        q_h = q ⊗ exp(w_m dt / 2)                  (attitude at the midpoint)
        a_m = R(q_h) f_m + g_n,   v1 = v + a_m dt,   p1 = p + v dt + a_m dt^2 / 2

    (``deep_speed_ins.ekf.kernels`` mirrors exactly these formulas and their Jacobian; change both or
    neither.)

    Accuracy: local error O(dt^3), global O(dt^2): halving dt divides the drift by about 4. It omits
    the coning term ``(w0 x w1) dt^2 / 12`` and the sculling of a rotating specific force. Measured
    against the exact trajectory on the simulator's noiseless 60 s walks at 100 Hz: 0.1-0.35 m of
    position drift with the phone held in front, 5-10 m with a swinging phone
    (:func:`integrate_strapdown`: below 4 mm on both). A phone-grade accelerometer bias of
    0.05 m/s^2 alone drifts 90 m in those 60 s, so in a filter the step's error is negligible.

    Args:
        q: (4,) ``q_nb``; v, p: (3,) navigation-frame velocity and position.
        gyro0, gyro1, accel0, accel1: (3,) body-frame samples at the start and the end of the step.
        dt_s: step length (s), positive.
        gravity: magnitude of gravity (m/s^2).

    Returns:
        ``(q1 (4,), v1 (3,), p1 (3,))``, ``q1`` normalised.
    """
    if not (np.isfinite(dt_s) and dt_s > 0.0):
        raise ConfigError(f"dt_s must be positive and finite, got {dt_s!r}")
    q_arr = np.asarray(q, dtype=np.float64)
    v_arr = np.asarray(v, dtype=np.float64)
    p_arr = np.asarray(p, dtype=np.float64)
    f_m = 0.5 * (np.asarray(accel0, dtype=np.float64) + np.asarray(accel1, dtype=np.float64))
    w_m = 0.5 * (np.asarray(gyro0, dtype=np.float64) + np.asarray(gyro1, dtype=np.float64))
    q_half = quat_mul(q_arr, quat_exp(0.5 * dt_s * w_m))
    q1 = quat_normalize(quat_mul(q_arr, quat_exp(dt_s * w_m)))
    a_m = quat_rotate(q_half, f_m) + np.array([0.0, 0.0, -gravity])
    v1 = v_arr + a_m * dt_s
    p1 = p_arr + v_arr * dt_s + 0.5 * dt_s * dt_s * a_m
    return q1, v1, p1
