"""Window canonicalisation for the velocity network (numpy; the one implementation that training and
inference share: the network's ``forward`` calls it, and training calls it once per window set).

1. De-rotation: every sample ``k`` of a window is rotated into the device frame at the window end
   (sample ``N - 1``) with the window's own gyro, integrated backwards: ``M_{N-1} = I``,
   ``M_k = M_{k+1} exp(dt (w_k + w_{k+1}) / 2)^T`` (``M_k`` maps frame-``k`` vectors into the end frame;
   exact for a rate that is linear in time about a fixed axis). The cumulative product is a
   log-depth doubling scan over quaternions (8 batched products for ``N = 200``), not a loop over
   samples.
2. Tilt: the gravity-aligned frame ``G`` is the minimal rotation taking the mean de-rotated specific
   force to ``+z`` (a half turn about ``x`` when it points within 1e-6 of ``-z``, or when it is zero).
   Its yaw about ``+z`` is whatever that rotation leaves, i.e. a function of the device axes: a
   network that reads windows in ``G`` must be made yaw-equivariant (the velocity network is, by
   augmentation with random rotations about ``+z``).

:func:`canonicalize` returns the window in ``G`` and ``R_dev_G`` (``v_dev = R_dev_G v_G``).
Channels ``[gx gy gz ax ay az]`` (rad/s, m/s^2) as everywhere. Numpy rather than torch: a window
needs some hundred small array operations, and numpy's per-operation cost on the CPU is a fraction
of torch's (0.1 ms instead of 4 ms for a block of 16 windows); no gradient flows through it.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from deep_speed_ins.geometry import quat_to_rotmat

__all__ = ["canonicalize", "derotate", "end_frame_rotations", "tilt_rotation"]

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]
_SMALL_ANGLE2 = 1e-12


def _quat_mul(p: F64, q: F64) -> F64:
    """Hamilton products ``p ⊗ q`` of component-major quaternions ``(4, ...)`` (scalar first; each
    component contiguous, which is what makes the many small products cheap)."""
    pw, px, py, pz = p
    qw, qx, qy, qz = q
    return np.stack(
        [
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ]
    )


def _quat_exp(phi: F64) -> F64:
    """Component-major unit quaternions ``(4, ...)`` of rotation vectors ``phi`` ``(3, ...)``."""
    theta2 = phi[0] * phi[0] + phi[1] * phi[1] + phi[2] * phi[2]
    small = theta2 < _SMALL_ANGLE2
    theta = np.sqrt(np.where(small, 1.0, theta2))
    half_sinc = np.where(small, 0.5 - theta2 / 48.0, np.sin(0.5 * theta) / theta)
    w = np.where(small, 1.0 - theta2 / 8.0, np.cos(0.5 * theta))
    return np.stack([w, half_sinc * phi[0], half_sinc * phi[1], half_sinc * phi[2]])


def end_frame_rotations(gyro_rad_s: NDArray[np.floating], dt_s: float) -> F64:
    """``M`` ``(B, N, 3, 3)``: sample ``k``'s device frame into the end frame (module docstring).

    ``gyro_rad_s`` ``(B, N, 3)``. With quaternions: ``A_j = exp(-dt (w_j + w_{j+1}) / 2)``,
    ``M_k = A_{N-2} ⊗ ... ⊗ A_k`` (a suffix product, by doubling).
    """
    w = np.ascontiguousarray(np.moveaxis(np.asarray(gyro_rad_s, dtype=np.float64), -1, 0))  # (3, B, N)
    n = w.shape[2]
    prod = np.empty((4, w.shape[1], n))
    prod[:, :, : n - 1] = _quat_exp(-0.5 * dt_s * (w[:, :, :-1] + w[:, :, 1:]))
    prod[:, :, n - 1] = np.array([1.0, 0.0, 0.0, 0.0])[:, None]
    span = 1
    while span < n - 1:
        # prod[j] <- prod[j + span] ⊗ prod[j] for every j + span <= n - 2 (all at once).
        prod[:, :, : n - 1 - span] = _quat_mul(prod[:, :, span : n - 1], prod[:, :, : n - 1 - span])
        span *= 2
    prod /= np.sqrt(np.sum(prod * prod, axis=0))
    return quat_to_rotmat(np.moveaxis(prod, 0, -1))  # component-major (4, ...) -> (..., 3, 3)


def _apply(m: F64, v: F64) -> F64:
    """``m @ v`` for ``m`` ``(..., 3, 3)`` and ``v`` ``(..., 3)``."""
    out: F64 = np.einsum("...ij,...j->...i", m, v)
    return out


def derotate(windows: NDArray[np.floating], rate_hz: float) -> F64:
    """``windows`` ``(B, N, 6)`` with every sample expressed in the device frame at the window end."""
    x = np.asarray(windows, dtype=np.float64)
    m = end_frame_rotations(x[..., 0:3], 1.0 / rate_hz)
    out = np.empty_like(x)
    out[..., 0:3] = _apply(m, x[..., 0:3])
    out[..., 3:6] = _apply(m, x[..., 3:6])
    return out


def tilt_rotation(specific_force_mps2: NDArray[np.floating]) -> F64:
    """``R_G_dev`` ``(B, 3, 3)``: the minimal rotation taking ``f`` ``(B, 3)`` to ``+z`` (docstring)."""
    f = np.asarray(specific_force_mps2, dtype=np.float64)
    norm = np.linalg.norm(f, axis=-1, keepdims=True)
    u = f / np.maximum(norm, 1e-12)
    vx, vy = u[:, 1], -u[:, 0]  # u x z = (u_y, -u_x, 0)
    c = u[:, 2]
    flipped = (c < -1.0 + 1e-6) | (norm[:, 0] < 1e-9)
    k = 1.0 / np.where(flipped, 1.0, 1.0 + c)
    # I + [v]x + [v]x^2 / (1 + c) with v = (vx, vy, 0), written out.
    r = np.empty((f.shape[0], 3, 3))
    r[:, 0, 0] = 1.0 - vy * vy * k
    r[:, 0, 1] = vx * vy * k
    r[:, 0, 2] = vy
    r[:, 1, 0] = vx * vy * k
    r[:, 1, 1] = 1.0 - vx * vx * k
    r[:, 1, 2] = -vx
    r[:, 2, 0] = -vy
    r[:, 2, 1] = vx
    r[:, 2, 2] = 1.0 - (vx * vx + vy * vy) * k
    r[flipped] = np.diag([1.0, -1.0, -1.0])
    return r


def canonicalize(windows: NDArray[np.floating], rate_hz: float) -> tuple[F32, F32]:
    """``(windows_G (B, N, 6), R_dev_G (B, 3, 3))``, float32, of raw ``windows`` ``(B, N, 6)``."""
    end = derotate(windows, rate_hz)
    r_g_dev = tilt_rotation(end[..., 3:6].mean(axis=1))
    b, n, _ = end.shape
    g = np.einsum("bij,bnkj->bnki", r_g_dev, end.reshape(b, n, 2, 3)).reshape(b, n, 6)
    return g.astype(np.float32), np.ascontiguousarray(r_g_dev.transpose(0, 2, 1)).astype(np.float32)
