"""Readable numpy reference of
:func:`deep_speed_ins.ekf.odometry_covariance.odometry_covariances` (the package's numba kernel): the
twist covariance ``J P J^T`` written as matrix products, for the tests only."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from deep_speed_ins.ekf.layout import CORE_DIM, ErrorState, Nominal
from deep_speed_ins.geometry import quat_to_rotmat

FloatArray = NDArray[np.float64]


def odometry_covariances_reference(
    nominal: FloatArray, covariance: FloatArray, gyro_white_variance_rad2_s2: float
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Body velocity (n, 3), pose covariance (n, 6, 6) and twist covariance (n, 6, 6) of ``n`` nominal
    states (n, 16) with core covariances (n, 15, 15): what :class:`OdometryEstimate` carries beside the
    state. The pose covariance is the position and attitude block, the twist's ``J P J^T`` with ``J``
    the Jacobian of ``(R^T v, w_meas - bg)`` plus the gyro's per-sample white-noise variance on the
    rate (the reference of the package's kernel, which the filter's ``estimate`` and the odometry
    pipeline's rows use)."""
    n = nominal.shape[0]
    v = nominal[:, Nominal.VELOCITY]
    rot = quat_to_rotmat(nominal[:, Nominal.ORIENTATION])
    rot_t = np.ascontiguousarray(np.transpose(rot, (0, 2, 1)))
    velocity_body = np.einsum("nij,nj->ni", rot_t, v)
    pose = np.array(ErrorState.POSE)
    pose_cov = np.ascontiguousarray(covariance[:, pose][:, :, pose])
    skew_v = np.zeros((n, 3, 3))
    skew_v[:, 0, 1], skew_v[:, 0, 2] = -v[:, 2], v[:, 1]
    skew_v[:, 1, 0], skew_v[:, 1, 2] = v[:, 2], -v[:, 0]
    skew_v[:, 2, 0], skew_v[:, 2, 1] = -v[:, 1], v[:, 0]
    jac = np.zeros((n, 6, CORE_DIM))
    jac[:, 0:3, ErrorState.VELOCITY] = rot_t
    jac[:, 0:3, ErrorState.ATTITUDE] = rot_t @ skew_v
    jac[:, 3:6, ErrorState.GYRO_BIAS] = -np.eye(3)
    twist_cov = jac @ covariance @ np.transpose(jac, (0, 2, 1))
    twist_cov[:, 3:6, 3:6] += np.eye(3) * gyro_white_variance_rad2_s2
    twist_cov = 0.5 * (twist_cov + np.transpose(twist_cov, (0, 2, 1)))
    return velocity_body, pose_cov, twist_cov
