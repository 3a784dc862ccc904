"""ROS 2 messages <-> numpy arrays and core records; nothing else happens here.

Time is integer nanoseconds (``builtin_interfaces/Time`` is ``sec`` + ``nanosec``). Vectors are ``(3,)``
float64 arrays. The speed message is ``geometry_msgs/TwistWithCovarianceStamped``:

============================  ==========================================================================
field                         meaning
============================  ==========================================================================
``header.stamp``              end of the window, ``t_end_ns``
``header.frame_id``           the IMU frame (``frame_id`` of the IMU messages the window was built from)
``twist.linear.x``            speed ``|p(t_end) - p(t_start)| / window_s`` (m/s)
``twist.linear.y``            horizontal speed ``|dp_xy| / window_s`` (m/s), NaN when not provided
``twist.linear.z``            vertical speed ``|dp_z| / window_s`` (m/s), NaN when not provided
``twist.covariance[0]``       variance of ``linear.x`` (m^2/s^2)
``twist.covariance[7]``       variance of ``linear.y``, -1 when not provided
``twist.covariance[14]``      variance of ``linear.z``, -1 when not provided
everything else               0 (angular part unused)
============================  ==========================================================================

The window start is not in the message: both nodes read ``window_s`` from the same shared parameter
file, so ``t_start_ns = t_end_ns - window_ns``.

``nav_msgs/Odometry`` covariances are REP-103 ordered: pose ``(x, y, z, rot_x, rot_y, rot_z)`` in the
``odom`` frame (rotation errors about the fixed axes), twist ``(vx, vy, vz, wx, wy, wz)`` in the child
(body) frame; both are row-major 6x6.
"""

from __future__ import annotations

import math

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import (
    AccelStamped,
    TransformStamped,
    TwistStamped,
    TwistWithCovarianceStamped,
    Vector3,
    Vector3Stamped,
)
from nav_msgs.msg import Odometry
from numpy.typing import NDArray
from sensor_msgs.msg import Imu

from deep_speed_ins.ekf.filter import OdometryEstimate, SpeedMeasurement
from deep_speed_ins.imu.stream import ImuWindow
from deep_speed_ins.units import NS_PER_S

__all__ = [
    "UNKNOWN_VARIANCE",
    "accel_msg_to_arrays",
    "estimate_to_odometry",
    "estimate_to_transform",
    "gyro_msg_to_arrays",
    "imu_msg_to_arrays",
    "ns_to_stamp",
    "speed_measurement_to_msg",
    "speed_msg_to_measurement",
    "speed_to_msg",
    "stamp_to_ns",
    "vector3_to_array",
]

FloatArray = NDArray[np.float64]

UNKNOWN_VARIANCE = -1.0
"""Variance written for a speed component the model does not provide (its value is NaN)."""


def stamp_to_ns(stamp: Time) -> int:
    """``builtin_interfaces/Time`` -> integer nanoseconds."""
    return int(stamp.sec) * NS_PER_S + int(stamp.nanosec)


def ns_to_stamp(t_ns: int) -> Time:
    """Integer nanoseconds -> ``builtin_interfaces/Time`` (``nanosec`` in ``[0, 1e9)``)."""
    sec, nanosec = divmod(int(t_ns), NS_PER_S)
    return Time(sec=sec, nanosec=nanosec)


def vector3_to_array(v: Vector3) -> FloatArray:
    """``geometry_msgs/Vector3`` -> ``(3,)`` float64."""
    return np.array([v.x, v.y, v.z], dtype=np.float64)


def imu_msg_to_arrays(msg: Imu) -> tuple[int, FloatArray, FloatArray]:
    """``sensor_msgs/Imu`` -> ``(t_ns, gyro (3,) rad/s, accel (3,))`` from the header stamp.

    ``orientation`` is ignored (the filter estimates its own); the accelerometer is returned in
    whatever unit it was published in (the stream converts ``g``).
    """
    return (
        stamp_to_ns(msg.header.stamp),
        vector3_to_array(msg.angular_velocity),
        vector3_to_array(msg.linear_acceleration),
    )


def accel_msg_to_arrays(msg: AccelStamped | Vector3Stamped) -> tuple[int, FloatArray]:
    """Accelerometer of a split phone stream -> ``(t_ns, accel (3,))``.

    ``AccelStamped`` uses ``accel.linear``; ``Vector3Stamped`` uses ``vector``.
    """
    vec = msg.accel.linear if isinstance(msg, AccelStamped) else msg.vector
    return stamp_to_ns(msg.header.stamp), vector3_to_array(vec)


def gyro_msg_to_arrays(msg: TwistStamped | Vector3Stamped) -> tuple[int, FloatArray]:
    """Gyroscope of a split phone stream -> ``(t_ns, gyro (3,) rad/s)``.

    ``TwistStamped`` uses ``twist.angular``; ``Vector3Stamped`` uses ``vector``.
    """
    vec = msg.twist.angular if isinstance(msg, TwistStamped) else msg.vector
    return stamp_to_ns(msg.header.stamp), vector3_to_array(vec)


def _component(value: float | None, variance: float | None) -> tuple[float, float]:
    if value is None or variance is None:
        return math.nan, UNKNOWN_VARIANCE
    return float(value), float(variance)


def speed_to_msg(
    window: ImuWindow,
    speed_mps: float,
    variance_mps2: float,
    frame_id: str,
    *,
    horizontal: tuple[float, float] | None = None,
    vertical: tuple[float, float] | None = None,
) -> TwistWithCovarianceStamped:
    """The speed message of one window (mapping in the module docstring).

    ``horizontal`` and ``vertical`` are ``(value_mps, variance_mps2)`` or None when not provided.
    """
    msg = TwistWithCovarianceStamped()
    msg.header.stamp = ns_to_stamp(window.t_end_ns)
    msg.header.frame_id = frame_id
    h_val, h_var = _component(*(horizontal or (None, None)))
    v_val, v_var = _component(*(vertical or (None, None)))
    msg.twist.twist.linear.x = float(speed_mps)
    msg.twist.twist.linear.y = h_val
    msg.twist.twist.linear.z = v_val
    cov = np.zeros(36, dtype=np.float64)
    cov[0] = float(variance_mps2)
    cov[7] = h_var
    cov[14] = v_var
    msg.twist.covariance = cov
    return msg


def speed_measurement_to_msg(measurement: SpeedMeasurement, frame_id: str) -> TwistWithCovarianceStamped:
    """The speed message of a :class:`~deep_speed_ins.ekf.filter.SpeedMeasurement` (what the speed pipeline
    produces; ``header.stamp`` = its ``t_end_ns``), the layout of :func:`speed_to_msg`."""
    m = measurement
    msg = TwistWithCovarianceStamped()
    msg.header.stamp = ns_to_stamp(m.t_end_ns)
    msg.header.frame_id = frame_id
    h_val, h_var = _component(m.horizontal_mps, m.horizontal_variance_mps2)
    v_val, v_var = _component(m.vertical_mps, m.vertical_variance_mps2)
    msg.twist.twist.linear.x = float(m.speed_mps)
    msg.twist.twist.linear.y = h_val
    msg.twist.twist.linear.z = v_val
    cov = np.zeros(36, dtype=np.float64)
    cov[0] = float(m.variance_mps2)
    cov[7] = h_var
    cov[14] = v_var
    msg.twist.covariance = cov
    return msg


def _known(value: float, variance: float) -> bool:
    """False only for the "not provided" marker, value NaN with a negative variance (-1)."""
    return not (math.isnan(value) and variance < 0.0)


def speed_msg_to_measurement(msg: TwistWithCovarianceStamped, window_ns: int) -> SpeedMeasurement:
    """A speed message -> :class:`~deep_speed_ins.ekf.filter.SpeedMeasurement` for ``(t_end - window_ns,
    t_end]``.

    A component carrying the "not provided" marker (value NaN, variance negative: -1) is None in the
    measurement. Everything else, the total speed included, is passed through as is and validated by
    the filter, so a corrupted component (a NaN or Inf value or variance, a negative variance beside a
    value) rejects the whole measurement and is counted, never silently taken for "not provided".
    """
    t_end_ns = stamp_to_ns(msg.header.stamp)
    lin = msg.twist.twist.linear
    cov = msg.twist.covariance
    h_known = _known(lin.y, cov[7])
    v_known = _known(lin.z, cov[14])
    return SpeedMeasurement(
        t_start_ns=t_end_ns - int(window_ns),
        t_end_ns=t_end_ns,
        speed_mps=float(lin.x),
        variance_mps2=float(cov[0]),
        horizontal_mps=float(lin.y) if h_known else None,
        horizontal_variance_mps2=float(cov[7]) if h_known else None,
        vertical_mps=float(lin.z) if v_known else None,
        vertical_variance_mps2=float(cov[14]) if v_known else None,
    )


def estimate_to_odometry(estimate: OdometryEstimate, frame_id: str, child_frame_id: str) -> Odometry:
    """:class:`~deep_speed_ins.ekf.filter.OdometryEstimate` -> ``nav_msgs/Odometry`` (REP-103 covariances).

    Pose in ``frame_id`` (position, ``q_nb``), twist in ``child_frame_id`` (body velocity and rate).
    """
    msg = Odometry()
    msg.header.stamp = ns_to_stamp(estimate.t_ns)
    msg.header.frame_id = frame_id
    msg.child_frame_id = child_frame_id
    p = estimate.position_m
    q = estimate.orientation_wxyz
    pose = msg.pose.pose
    pose.position.x, pose.position.y, pose.position.z = float(p[0]), float(p[1]), float(p[2])
    pose.orientation.w, pose.orientation.x = float(q[0]), float(q[1])
    pose.orientation.y, pose.orientation.z = float(q[2]), float(q[3])
    v = estimate.velocity_body_mps
    w = estimate.angular_rate_body_rad_s
    twist = msg.twist.twist
    twist.linear.x, twist.linear.y, twist.linear.z = float(v[0]), float(v[1]), float(v[2])
    twist.angular.x, twist.angular.y, twist.angular.z = float(w[0]), float(w[1]), float(w[2])
    msg.pose.covariance = np.ascontiguousarray(estimate.pose_covariance, dtype=np.float64).reshape(36)
    msg.twist.covariance = np.ascontiguousarray(estimate.twist_covariance, dtype=np.float64).reshape(36)
    return msg


def estimate_to_transform(estimate: OdometryEstimate, frame_id: str, child_frame_id: str) -> TransformStamped:
    """The ``frame_id -> child_frame_id`` transform of an estimate (for tf2)."""
    msg = TransformStamped()
    msg.header.stamp = ns_to_stamp(estimate.t_ns)
    msg.header.frame_id = frame_id
    msg.child_frame_id = child_frame_id
    p = estimate.position_m
    q = estimate.orientation_wxyz
    tr = msg.transform
    tr.translation.x, tr.translation.y, tr.translation.z = float(p[0]), float(p[1]), float(p[2])
    tr.rotation.w, tr.rotation.x, tr.rotation.y, tr.rotation.z = (
        float(q[0]),
        float(q[1]),
        float(q[2]),
        float(q[3]),
    )
    return msg
