"""Odometry covariances of filter states: the body velocity, the pose covariance (position and attitude
block) and the twist covariance, for one estimate or a batch of rows; a kernel
(:mod:`deep_speed_ins.ekf.odometry_covariance_kernel`), as a live ``ekf_node`` computes it for every
IMU sample. Kept apart from :mod:`deep_speed_ins.ekf.records` so the records (which ``speed_node``
imports for :class:`~deep_speed_ins.ekf.records.SpeedMeasurement`) do not pull in the kernels."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from deep_speed_ins.ekf.compiled import odometry_covariances_into
from deep_speed_ins.ekf.layout import Nominal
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
    odometry_covariances_into(
        np.ascontiguousarray(nominal, dtype=np.float64),
        np.ascontiguousarray(covariance, dtype=np.float64),
        float(gyro_white_variance_rad2_s2),
        velocity_body,
        pose_cov,
        twist_cov,
    )
    return velocity_body, pose_cov, twist_cov
