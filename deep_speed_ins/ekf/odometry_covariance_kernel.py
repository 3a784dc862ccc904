"""The numba kernel of :mod:`deep_speed_ins.ekf.odometry_covariance` (body velocity, pose and twist
covariances of filter states), kept in a kernel module so that the module Python calls imports no
numba when the kernels are compiled ahead of time (:mod:`deep_speed_ins.ekf.compiled`)."""

# numba kernels take positional parameters only (no keyword-only arguments in nopython mode)
# ruff: noqa: PLR0917

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from deep_speed_ins.ekf.kernel_math import jit, rotmat
from deep_speed_ins.ekf.layout import CORE_DIM, ErrorState, Nominal

__all__ = ["odometry_covariances_into"]

FloatArray = NDArray[np.float64]


_POSE_INDEX = np.array(ErrorState.POSE, dtype=np.int64)
_E_VEL = ErrorState.VELOCITY.start
_E_ATT = ErrorState.ATTITUDE.start
_E_BG = ErrorState.GYRO_BIAS.start
_X_VEL = Nominal.VELOCITY.start
_X_QUAT = Nominal.ORIENTATION.start


@jit
def odometry_covariances_into(
    nominal: FloatArray,
    covariance: FloatArray,
    white: float,
    velocity_body: FloatArray,
    pose_cov: FloatArray,
    twist_cov: FloatArray,
) -> None:
    """:func:`odometry_covariances` into preallocated outputs. ``J`` (6, 15) has three non-zero blocks:
    ``R^T`` on the velocity, ``R^T [v]x`` on the attitude and ``-I`` on the gyro bias."""
    rt = np.empty((3, 3))
    rot = np.empty((3, 3))
    jva = np.empty((3, 3))
    jp = np.empty((6, CORE_DIM))
    for k in range(nominal.shape[0]):
        x = nominal[k]
        P = covariance[k]
        rotmat(x[_X_QUAT], x[_X_QUAT + 1], x[_X_QUAT + 2], x[_X_QUAT + 3], rot)
        for i in range(3):
            for j in range(3):
                rt[i, j] = rot[j, i]
        v0, v1, v2 = x[_X_VEL], x[_X_VEL + 1], x[_X_VEL + 2]
        for i in range(3):
            velocity_body[k, i] = rt[i, 0] * v0 + rt[i, 1] * v1 + rt[i, 2] * v2
            # (R^T [v]x)[i, :]: [v]x = [[0, -v2, v1], [v2, 0, -v0], [-v1, v0, 0]]
            jva[i, 0] = rt[i, 1] * v2 - rt[i, 2] * v1
            jva[i, 1] = -rt[i, 0] * v2 + rt[i, 2] * v0
            jva[i, 2] = rt[i, 0] * v1 - rt[i, 1] * v0
        for a in range(6):
            for b in range(6):
                pose_cov[k, a, b] = P[_POSE_INDEX[a], _POSE_INDEX[b]]
        for c in range(CORE_DIM):  # jp = J P
            for i in range(3):
                s = 0.0
                for j in range(3):
                    s += rt[i, j] * P[_E_VEL + j, c] + jva[i, j] * P[_E_ATT + j, c]
                jp[i, c] = s
                jp[3 + i, c] = -P[_E_BG + i, c]
        for a in range(6):  # twist = jp J^T
            for i in range(3):
                s = 0.0
                for j in range(3):
                    s += jp[a, _E_VEL + j] * rt[i, j] + jp[a, _E_ATT + j] * jva[i, j]
                twist_cov[k, a, i] = s
                twist_cov[k, a, 3 + i] = -jp[a, _E_BG + i]
        for i in range(3):
            twist_cov[k, 3 + i, 3 + i] += white
        for a in range(6):
            for b in range(a + 1, 6):
                m = 0.5 * (twist_cov[k, a, b] + twist_cov[k, b, a])
                twist_cov[k, a, b] = m
                twist_cov[k, b, a] = m
