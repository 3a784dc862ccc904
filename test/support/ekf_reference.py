"""Plain-numpy reference of the EKF's model, for the tests: the numba kernels
(:mod:`deep_speed_ins.ekf.kernels`, :mod:`deep_speed_ins.ekf.update_kernels`) implement exactly these.

Propagation of the nominal state and its exact Jacobian, the discrete process noise and the
measurement models with their Jacobians; :func:`~deep_speed_ins.ekf.layout.boxplus` /
:func:`~deep_speed_ins.ekf.layout.boxminus` are the package's (the smoother uses them).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from deep_speed_ins.ekf.config import EkfConfig
from deep_speed_ins.ekf.layout import CORE_DIM, NOMINAL_DIM
from deep_speed_ins.errors import ConfigError
from deep_speed_ins.geometry import quat_exp, quat_mul, quat_normalize, quat_to_rotmat, skew

__all__ = [
    "position_measurement",
    "process_noise",
    "propagate_nominal",
    "propagation_jacobian",
    "right_jacobian",
    "speed_measurement",
    "zupt_measurement",
]

FloatArray = NDArray[np.float64]


def right_jacobian(phi: ArrayLike) -> FloatArray:
    """SO(3) right Jacobian ``(3, 3)``: ``exp(phi + d) ≈ exp(phi) exp(Jr(phi) d)``."""
    p = np.asarray(phi, dtype=np.float64)
    t2 = float(p @ p)
    t = math.sqrt(t2)
    if t < 1e-3:
        a = 0.5 - t2 / 24.0
        b = 1.0 / 6.0 - t2 / 120.0
    else:
        a = (1.0 - math.cos(t)) / t2
        b = (t - math.sin(t)) / (t2 * t)
    k = skew(p)
    return np.asarray(np.eye(3) - a * k + b * (k @ k), dtype=np.float64)


def propagate_nominal(  # noqa: PLR0917 - state, two (gyro, accel) samples, dt: as the kernel
    x: ArrayLike,
    gyro0_rad_s: ArrayLike,
    accel0_mps2: ArrayLike,
    gyro1_rad_s: ArrayLike,
    accel1_mps2: ArrayLike,
    dt_s: float,
    gravity_mps2: float = 9.81,
) -> FloatArray:
    """One nominal step of the core ``(16,)`` between two samples (3,); biases stay constant.

    The midpoint mechanization of :func:`~support.strapdown.strapdown_step` on the
    bias-corrected samples ``w0, w1, f0, f1``, plus the coning term of a linearly changing rate::

        phi_h = wm dt/2 + (w0 x wm) dt^2/48      phi_1 = wm dt + (w0 x w1) dt^2/12
        a = R(q ⊗ exp(phi_h)) fm + g_n,   v1 = v + a dt,   p1 = p + v dt + a dt^2/2,   q1 = q ⊗ exp(phi_1)

    The numba kernel implements exactly this (tested).
    """
    xa = np.asarray(x, dtype=np.float64)
    w0 = np.asarray(gyro0_rad_s, dtype=np.float64) - xa[13:16]
    w1 = np.asarray(gyro1_rad_s, dtype=np.float64) - xa[13:16]
    wm = 0.5 * (w0 + w1)
    fm = (
        0.5 * (np.asarray(accel0_mps2, dtype=np.float64) + np.asarray(accel1_mps2, dtype=np.float64))
        - xa[10:13]
    )
    q = xa[6:10]
    phi_h = 0.5 * dt_s * wm + np.cross(w0, wm) * dt_s * dt_s / 48.0
    phi_1 = dt_s * wm + np.cross(w0, w1) * dt_s * dt_s / 12.0
    a = quat_to_rotmat(quat_mul(q, quat_exp(phi_h))) @ fm + np.array([0.0, 0.0, -gravity_mps2])
    out = xa[:NOMINAL_DIM].copy()
    out[0:3] = xa[0:3] + xa[3:6] * dt_s + 0.5 * dt_s * dt_s * a
    out[3:6] = xa[3:6] + a * dt_s
    out[6:10] = quat_normalize(quat_mul(q, quat_exp(phi_1)))
    return out


def propagation_jacobian(  # noqa: PLR0917 - same arguments as propagate_nominal
    x: ArrayLike,
    gyro0_rad_s: ArrayLike,
    accel0_mps2: ArrayLike,
    gyro1_rad_s: ArrayLike,
    accel1_mps2: ArrayLike,
    dt_s: float,
) -> FloatArray:
    """Exact error-state Jacobian ``F`` (15, 15) of :func:`propagate_nominal`.

    With ``w0``, ``w1`` the bias-corrected gyro samples, ``wm`` their mean, ``f`` the bias-corrected mean
    specific force, the rotation vectors ``phi_h = wm dt/2 + (w0 x wm) dt^2/48`` and
    ``phi_1 = wm dt + (w0 x w1) dt^2/12``, ``Rh = R(q ⊗ exp(phi_h))``, ``R1 = R(q ⊗ exp(phi_1))`` and
    ``fn = Rh f``:

    * a navigation-frame attitude error rotates ``fn``: ``dv/dtheta = -[fn]x dt``; it passes unchanged;
    * ``dv/dba = -Rh dt``;
    * a gyro-bias error changes ``phi`` by ``D dbg`` (``D_h = -dt/2 I + [wm - w0]x dt^2/48``,
      ``D_1 = -dt I - [w0 - w1]x dt^2/12``), i.e. the attitude by ``R Jr(phi) D dbg`` (right Jacobian of
      SO(3)), so ``dv/dbg = -[fn]x Rh Jr(phi_h) D_h dt`` and ``dtheta1/dbg = R1 Jr(phi_1) D_1``;
    * position rows are ``dt/2`` times the velocity rows, plus ``dt`` for the velocity.
    """
    xa = np.asarray(x, dtype=np.float64)
    w0 = np.asarray(gyro0_rad_s, dtype=np.float64) - xa[13:16]
    w1 = np.asarray(gyro1_rad_s, dtype=np.float64) - xa[13:16]
    wm = 0.5 * (w0 + w1)
    f = (
        0.5 * (np.asarray(accel0_mps2, dtype=np.float64) + np.asarray(accel1_mps2, dtype=np.float64))
        - xa[10:13]
    )
    q = xa[6:10]
    dt = dt_s
    phi_h = 0.5 * dt * wm + np.cross(w0, wm) * dt * dt / 48.0
    phi_1 = dt * wm + np.cross(w0, w1) * dt * dt / 12.0
    rh = quat_to_rotmat(quat_mul(q, quat_exp(phi_h)))
    r1 = quat_to_rotmat(quat_normalize(quat_mul(q, quat_exp(phi_1))))
    d_h = -0.5 * dt * np.eye(3) + skew(wm - w0) * dt * dt / 48.0
    d_1 = -dt * np.eye(3) - skew(w0 - w1) * dt * dt / 12.0
    fn = rh @ f
    sk = skew(fn)
    dvdbg = -dt * sk @ rh @ right_jacobian(phi_h) @ d_h
    F = np.eye(CORE_DIM)
    F[0:3, 3:6] = dt * np.eye(3)
    F[0:3, 6:9] = -0.5 * dt * dt * sk
    F[0:3, 9:12] = -0.5 * dt * dt * rh
    F[0:3, 12:15] = 0.5 * dt * dvdbg
    F[3:6, 6:9] = -dt * sk
    F[3:6, 9:12] = -dt * rh
    F[3:6, 12:15] = dvdbg
    F[6:9, 12:15] = r1 @ right_jacobian(phi_1) @ d_1
    return F


def process_noise(dt_s: float, config: EkfConfig) -> FloatArray:
    """Discrete process noise ``Q`` (15, 15) of one step of ``dt_s`` (white accelerometer noise drives
    velocity and, integrated, position; gyro noise the attitude; the biases random-walk)."""
    va = config.accel_noise_density_mps2_rthz**2
    q = np.zeros((CORE_DIM, CORE_DIM))
    eye = np.eye(3)
    q[0:3, 0:3] = va * dt_s**3 / 3.0 * eye
    q[0:3, 3:6] = q[3:6, 0:3] = va * dt_s**2 / 2.0 * eye
    q[3:6, 3:6] = va * dt_s * eye
    q[6:9, 6:9] = config.gyro_noise_density_rad_s_rthz**2 * dt_s * eye
    q[9:12, 9:12] = config.accel_bias_rw_mps2_s_rthz**2 * dt_s * eye
    q[12:15, 12:15] = config.gyro_bias_rw_rad_s2_rthz**2 * dt_s * eye
    return q


def speed_measurement(
    x: ArrayLike, start_clone: int, end_clone: int, window_s: float, component: str = "total"
) -> tuple[float, FloatArray]:
    """Window speed of the clone displacement and its Jacobian ``(15 + 3k,)``.

    ``component``: ``total`` ``|d| / W``, ``horizontal`` ``|d_xy| / W`` or ``vertical`` ``|d_z| / W``
    with ``d = c[end_clone] - c[start_clone]`` (clone indices into the state, oldest first).
    """
    xa = np.asarray(x, dtype=np.float64)
    k = (xa.shape[0] - NOMINAL_DIM) // 3
    d = (
        xa[NOMINAL_DIM + 3 * end_clone : NOMINAL_DIM + 3 * end_clone + 3]
        - xa[NOMINAL_DIM + 3 * start_clone : NOMINAL_DIM + 3 * start_clone + 3]
    )
    mask = {
        "total": np.array([1.0, 1.0, 1.0]),
        "horizontal": np.array([1.0, 1.0, 0.0]),
        "vertical": np.array([0.0, 0.0, 1.0]),
    }
    if component not in mask:
        raise ConfigError(f"component must be total, horizontal or vertical, got {component!r}")
    dm = d * mask[component]
    rho = float(np.linalg.norm(dm))
    H = np.zeros(CORE_DIM + 3 * k)
    g = dm / (rho * window_s)
    H[CORE_DIM + 3 * end_clone : CORE_DIM + 3 * end_clone + 3] = g
    H[CORE_DIM + 3 * start_clone : CORE_DIM + 3 * start_clone + 3] = -g
    return rho / window_s, H


def velocity_measurement(
    x: ArrayLike, start_clone: int, end_clone: int, window_s: float
) -> tuple[FloatArray, FloatArray]:
    """Window mean velocity in the body frame, ``R_nb^T (c[end] - c[start]) / W`` (3,), and its
    Jacobian ``(3, 15 + 3k)``: ``R^T [d]x / W`` on the attitude error (``q_true = exp(dtheta) ⊗ q``),
    ``-R^T / W`` and ``R^T / W`` on the two clones."""
    xa = np.asarray(x, dtype=np.float64)
    k = (xa.shape[0] - NOMINAL_DIM) // 3
    d = (
        xa[NOMINAL_DIM + 3 * end_clone : NOMINAL_DIM + 3 * end_clone + 3]
        - xa[NOMINAL_DIM + 3 * start_clone : NOMINAL_DIM + 3 * start_clone + 3]
    )
    rt = quat_to_rotmat(xa[6:10]).T
    H = np.zeros((3, CORE_DIM + 3 * k))
    H[:, 6:9] = rt @ skew(d) / window_s
    H[:, CORE_DIM + 3 * start_clone : CORE_DIM + 3 * start_clone + 3] = -rt / window_s
    H[:, CORE_DIM + 3 * end_clone : CORE_DIM + 3 * end_clone + 3] = rt / window_s
    return rt @ d / window_s, H


def zupt_measurement(x: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """``h(x) = v`` (3,) and its Jacobian (3, 15 + 3k)."""
    xa = np.asarray(x, dtype=np.float64)
    H = np.zeros((3, xa.shape[0] - 1))
    H[:, 3:6] = np.eye(3)
    return xa[3:6].copy(), H


def position_measurement(x: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """``h(x) = p`` (3,) and its Jacobian (3, 15 + 3k)."""
    xa = np.asarray(x, dtype=np.float64)
    H = np.zeros((3, xa.shape[0] - 1))
    H[:, 0:3] = np.eye(3)
    return xa[0:3].copy(), H
