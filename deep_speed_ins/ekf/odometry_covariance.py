"""Odometry covariances of filter states: the body velocity, the pose covariance (position and attitude
block) and the twist covariance, for one estimate or a batch of rows; a numba kernel, as a live
``ekf_node`` computes it for every IMU sample. Kept apart from :mod:`deep_speed_ins.ekf.records` so the
records (which ``speed_node`` imports for :class:`~deep_speed_ins.ekf.records.SpeedMeasurement`) do not
pull in numba."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from deep_speed_ins.ekf.kernel_math import jit, rotmat
from deep_speed_ins.ekf.layout import CORE_DIM, ErrorState, Nominal
from deep_speed_ins.ekf.records import OdometryEstimate

__all__ = ["estimate_from_state", "odometry_covariances"]

FloatArray = NDArray[np.float64]


def estimate_from_state(
    t_ns: int,
    nominal: FloatArray,
    covariance: FloatArray,
    angular_rate_body_rad_s: FloatArray,
    gyro_white_variance_rad2_s2: float,
) -> OdometryEstimate:
    """The :class:`~deep_speed_ins.ekf.records.OdometryEstimate` of a nominal state (16,) with core
    covariance (15, 15) (:func:`odometry_covariances`)."""
    velocity_body, pose_cov, twist_cov = odometry_covariances(
        nominal[None], covariance[None], gyro_white_variance_rad2_s2
    )
    return OdometryEstimate(
        t_ns=t_ns,
        position_m=nominal[Nominal.POSITION].copy(),
        orientation_wxyz=nominal[Nominal.ORIENTATION].copy(),
        velocity_nav_mps=nominal[Nominal.VELOCITY].copy(),
        velocity_body_mps=velocity_body[0],
        angular_rate_body_rad_s=angular_rate_body_rad_s,
        pose_covariance=pose_cov[0],
        twist_covariance=twist_cov[0],
    )


def odometry_covariances(
    nominal: FloatArray, covariance: FloatArray, gyro_white_variance_rad2_s2: float
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Body velocity (n, 3), pose covariance (n, 6, 6) and twist covariance (n, 6, 6) of ``n`` nominal
    states (n, 16) with core covariances (n, 15, 15): what :class:`OdometryEstimate` carries beside the
    state. The pose covariance is the position and attitude block, the twist's ``J P J^T`` with ``J``
    the Jacobian of ``(R^T v, w_meas - bg)`` plus the gyro's per-sample white-noise variance on the
    rate. The one implementation (a numba kernel: a live node computes it for one row per IMU sample):
    :func:`estimate_from_state` (n = 1, the filter's ``estimate``) and the odometry pipeline's
    rows (a batch at once). A readable numpy copy is ``test/support/odometry_reference.py``."""
    n = nominal.shape[0]
    velocity_body = np.empty((n, 3))
    pose_cov = np.empty((n, 6, 6))
    twist_cov = np.empty((n, 6, 6))
    _odometry_covariances_into(
        np.ascontiguousarray(nominal, dtype=np.float64),
        np.ascontiguousarray(covariance, dtype=np.float64),
        float(gyro_white_variance_rad2_s2),
        velocity_body,
        pose_cov,
        twist_cov,
    )
    return velocity_body, pose_cov, twist_cov


_POSE_INDEX = np.array(ErrorState.POSE, dtype=np.int64)
_E_VEL = ErrorState.VELOCITY.start
_E_ATT = ErrorState.ATTITUDE.start
_E_BG = ErrorState.GYRO_BIAS.start
_X_VEL = Nominal.VELOCITY.start
_X_QUAT = Nominal.ORIENTATION.start


@jit
def _odometry_covariances_into(  # noqa: PLR0917 - inputs, then the three outputs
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
