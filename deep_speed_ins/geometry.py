"""Rotation and quaternion helpers shared by the simulator, the EKF and the data loaders.

Conventions (used everywhere in the package):

* Quaternions are Hamilton, scalar first: ``q = [w, x, y, z]``, unit norm.
* ``q_nb`` (or ``orientation_wxyz``) rotates a body-frame vector into the navigation frame:
  ``v_n = R(q_nb) @ v_b``.
* The navigation frame is local ENU (x east, y north, z up, REP-103); gravity is
  ``g_n = [0, 0, -g]``; an accelerometer measures specific force ``f_b = R^T (a_n - g_n)``, so a
  device lying flat and still reads ``[0, 0, +g]`` (REP-145).
* Rotation vectors (``phi``) are axis * angle in radians; ``exp``/``log`` map between them and
  quaternions / rotation matrices.

All functions accept a single item (``(4,)``, ``(3,)``, ``(3, 3)``) or a stack (``(n, 4)`` ...)
where noted, and never modify their inputs.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "quat_conj",
    "quat_exp",
    "quat_from_euler_rpy",
    "quat_from_rotmat",
    "quat_identity",
    "quat_log",
    "quat_mul",
    "quat_normalize",
    "quat_rotate",
    "quat_to_euler_rpy",
    "quat_to_rotmat",
    "roll_pitch_from_accel",
    "rotmat_exp",
    "rotmat_log",
    "skew",
]

FloatArray = NDArray[np.float64]

_SMALL_ANGLE_RAD = 1e-8


def quat_identity() -> FloatArray:
    """The identity rotation ``[1, 0, 0, 0]``."""
    return np.array([1.0, 0.0, 0.0, 0.0])


def quat_mul(p: ArrayLike, q: ArrayLike) -> FloatArray:
    """Hamilton product ``p ⊗ q`` for ``(4,)`` or ``(n, 4)`` inputs (broadcasting)."""
    p_arr = np.asarray(p, dtype=np.float64)
    q_arr = np.asarray(q, dtype=np.float64)
    pw, px, py, pz = np.moveaxis(p_arr, -1, 0)
    qw, qx, qy, qz = np.moveaxis(q_arr, -1, 0)
    return np.stack(
        [
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ],
        axis=-1,
    )


def quat_conj(q: ArrayLike) -> FloatArray:
    """Conjugate (the inverse of a unit quaternion), ``(4,)`` or ``(n, 4)``."""
    out = np.array(q, dtype=np.float64, copy=True)
    out[..., 1:] *= -1.0
    return out


def quat_normalize(q: ArrayLike) -> FloatArray:
    """Unit quaternion with non-negative scalar part, ``(4,)`` or ``(n, 4)``."""
    q_arr = np.asarray(q, dtype=np.float64)
    norm = np.linalg.norm(q_arr, axis=-1, keepdims=True)
    if np.any(norm <= 0.0) or not np.all(np.isfinite(norm)):
        raise ValueError("cannot normalise a zero or non-finite quaternion")
    out = q_arr / norm
    sign = np.where(out[..., :1] < 0.0, -1.0, 1.0)
    result: FloatArray = out * sign
    return result


def quat_exp(phi: ArrayLike) -> FloatArray:
    """Quaternion of rotation vector ``phi`` (rad), ``(3,)`` or ``(n, 3)`` -> ``(4,)``/``(n, 4)``."""
    phi_arr = np.asarray(phi, dtype=np.float64)
    angle = np.linalg.norm(phi_arr, axis=-1, keepdims=True)
    half = 0.5 * angle
    small = angle < _SMALL_ANGLE_RAD
    safe = np.where(small, 1.0, angle)
    # sin(a/2)/a, with its Taylor series near zero.
    k = np.where(small, 0.5 - angle**2 / 48.0, np.sin(half) / safe)
    return np.concatenate([np.cos(half), k * phi_arr], axis=-1)


def quat_log(q: ArrayLike) -> FloatArray:
    """Rotation vector (rad) of unit quaternion ``q``; the angle is in ``[0, pi]``."""
    q_arr = quat_normalize(q)
    w = q_arr[..., :1]
    v = q_arr[..., 1:]
    vn = np.linalg.norm(v, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(vn, w)
    small = vn < _SMALL_ANGLE_RAD
    k = np.where(small, 2.0 / np.where(small, w, 1.0), angle / np.where(small, 1.0, vn))
    return k * v


def quat_to_rotmat(q: ArrayLike) -> FloatArray:
    """Rotation matrix ``R(q)``, ``v_n = R @ v_b``; ``(4,)`` -> ``(3, 3)``, ``(n, 4)`` -> ``(n, 3, 3)``."""
    q_arr = np.asarray(q, dtype=np.float64)
    w, x, y, z = np.moveaxis(q_arr, -1, 0)
    r = np.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - w * z),
            2 * (x * z + w * y),
            2 * (x * y + w * z),
            1 - 2 * (x * x + z * z),
            2 * (y * z - w * x),
            2 * (x * z - w * y),
            2 * (y * z + w * x),
            1 - 2 * (x * x + y * y),
        ],
        axis=-1,
    )
    return r.reshape((*q_arr.shape[:-1], 3, 3))


def quat_from_rotmat(r: ArrayLike) -> FloatArray:
    """Unit quaternion (scalar part >= 0) of rotation matrix ``r`` ``(3, 3)`` or ``(n, 3, 3)``."""
    r_arr = np.asarray(r, dtype=np.float64)
    flat = r_arr.reshape(-1, 3, 3)
    out = np.empty((flat.shape[0], 4))
    for i, m in enumerate(flat):
        tr = m[0, 0] + m[1, 1] + m[2, 2]
        if tr > 0.0:
            s = 2.0 * np.sqrt(tr + 1.0)
            out[i] = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
        elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
            s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
            out[i] = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
        elif m[1, 1] > m[2, 2]:
            s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
            out[i] = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
        else:
            s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
            out[i] = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    out = quat_normalize(out)
    return out.reshape((*r_arr.shape[:-2], 4))


def quat_rotate(q: ArrayLike, v: ArrayLike) -> FloatArray:
    """``R(q) @ v`` for ``q`` ``(4,)``/``(n, 4)`` and ``v`` ``(3,)``/``(n, 3)``."""
    r = quat_to_rotmat(q)
    out: FloatArray = np.einsum("...ij,...j->...i", r, np.asarray(v, dtype=np.float64))
    return out


def skew(v: ArrayLike) -> FloatArray:
    """Cross-product matrix ``[v]x`` with ``[v]x @ u == cross(v, u)``; ``(3,)`` -> ``(3, 3)``."""
    x, y, z = np.asarray(v, dtype=np.float64)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def rotmat_exp(phi: ArrayLike) -> FloatArray:
    """Rotation matrix of rotation vector ``phi`` (Rodrigues), ``(3,)`` -> ``(3, 3)``."""
    return quat_to_rotmat(quat_exp(phi))


def rotmat_log(r: ArrayLike) -> FloatArray:
    """Rotation vector of rotation matrix ``r``, ``(3, 3)`` -> ``(3,)``."""
    return quat_log(quat_from_rotmat(r))


def quat_to_euler_rpy(q: ArrayLike) -> FloatArray:
    """Roll, pitch, yaw (rad; ZYX intrinsic, as in tf2) of ``q`` ``(4,)`` or ``(n, 4)``."""
    q_arr = np.asarray(q, dtype=np.float64)
    w, x, y, z = np.moveaxis(q_arr, -1, 0)
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.stack([roll, pitch, yaw], axis=-1)


def quat_from_euler_rpy(roll: float, pitch: float, yaw: float) -> FloatArray:
    """Quaternion of ZYX intrinsic roll, pitch, yaw (rad): ``Rz(yaw) Ry(pitch) Rx(roll)``."""
    cr, sr = np.cos(0.5 * roll), np.sin(0.5 * roll)
    cp, sp = np.cos(0.5 * pitch), np.sin(0.5 * pitch)
    cy, sy = np.cos(0.5 * yaw), np.sin(0.5 * yaw)
    return quat_normalize(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ]
    )


def roll_pitch_from_accel(accel_mps2: ArrayLike) -> tuple[float, float]:
    """Roll and pitch (rad) of a still device from its mean specific force ``(3,)`` (REP-145 sign)."""
    ax, ay, az = np.asarray(accel_mps2, dtype=np.float64)
    roll = float(np.arctan2(ay, az))
    pitch = float(np.arctan2(-ax, np.hypot(ay, az)))
    return roll, pitch
