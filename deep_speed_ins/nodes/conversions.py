"""ROS 2 messages <-> numpy arrays and core records; nothing else happens here.

Time is integer nanoseconds (``builtin_interfaces/Time`` is ``sec`` + ``nanosec``). Vectors are ``(3,)``
float64 arrays. What each message holds (the speed message's fields, the "not provided" marker, the
odometry covariances' order) is defined once, in :mod:`deep_speed_ins.bags.messages`; this module fills
and reads rclpy messages through it, so the nodes publish exactly what the bag writer writes.
"""

from __future__ import annotations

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
from sensor_msgs.msg import FluidPressure, Imu

from deep_speed_ins.bags.messages import (
    ODOM_ANGULAR,
    ODOM_LINEAR,
    ODOM_ORIENTATION_XYZW,
    ODOM_POSE_COVARIANCE,
    ODOM_POSITION,
    ODOM_TWIST_COVARIANCE,
    SPEED_ANGULAR,
    SPEED_COVARIANCE,
    SPEED_DOUBLES,
    SPEED_LINEAR,
    component_provided,
    odometry_fields,
    speed_component,
    speed_fields,
    speed_parts,
    stamp_to_ns,
    velocity_covariances,
    velocity_fields,
)
from deep_speed_ins.ekf.records import OdometryEstimate, SpeedMeasurement, VelocityMeasurement
from deep_speed_ins.imu.stream import ImuWindow
from deep_speed_ins.units import NS_PER_S

__all__ = [
    "accel_msg_to_arrays",
    "estimate_to_odometry",
    "estimate_to_transform",
    "gyro_msg_to_arrays",
    "imu_msg_to_arrays",
    "ns_to_stamp",
    "pressure_msg_to_sample",
    "speed_measurement_to_msg",
    "speed_msg_to_measurement",
    "speed_to_msg",
    "vector3_to_array",
    "velocity_measurement_to_msg",
    "velocity_msg_to_measurement",
]

FloatArray = NDArray[np.float64]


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


def _speed_msg(
    t_end_ns: int,
    frame_id: str,
    *,
    speed_mps: float,
    variance_mps2: float,
    horizontal: tuple[float, float],
    vertical: tuple[float, float],
) -> TwistWithCovarianceStamped:
    """The speed message (:mod:`deep_speed_ins.bags.messages` layout); components ``(value, variance)``,
    the "not provided" marker included."""
    fields = speed_fields(
        "speed message",
        np.array([speed_mps], dtype=np.float64),
        np.array([variance_mps2], dtype=np.float64),
        1,
        horizontal=(np.array([horizontal[0]], dtype=np.float64), np.array([horizontal[1]], dtype=np.float64)),
        vertical=(np.array([vertical[0]], dtype=np.float64), np.array([vertical[1]], dtype=np.float64)),
    )[0]
    msg = TwistWithCovarianceStamped()
    msg.header.stamp = ns_to_stamp(t_end_ns)
    msg.header.frame_id = frame_id
    twist = msg.twist.twist
    twist.linear.x, twist.linear.y, twist.linear.z = fields[SPEED_LINEAR].tolist()
    twist.angular.x, twist.angular.y, twist.angular.z = fields[SPEED_ANGULAR].tolist()
    msg.twist.covariance = np.ascontiguousarray(fields[SPEED_COVARIANCE])
    return msg


def speed_to_msg(
    window: ImuWindow,
    speed_mps: float,
    variance_mps2: float,
    frame_id: str,
    *,
    horizontal: tuple[float, float] | None = None,
    vertical: tuple[float, float] | None = None,
) -> TwistWithCovarianceStamped:
    """The speed message of one window (:mod:`deep_speed_ins.bags.messages` layout).

    ``horizontal`` and ``vertical`` are ``(value_mps, variance_mps2)`` or None when not provided.
    """
    return _speed_msg(
        window.t_end_ns,
        frame_id,
        speed_mps=float(speed_mps),
        variance_mps2=float(variance_mps2),
        horizontal=speed_component(*(horizontal or (None, None))),
        vertical=speed_component(*(vertical or (None, None))),
    )


def speed_measurement_to_msg(measurement: SpeedMeasurement, frame_id: str) -> TwistWithCovarianceStamped:
    """The speed message of a :class:`~deep_speed_ins.ekf.filter.SpeedMeasurement` (what the speed pipeline
    produces; ``header.stamp`` = its ``t_end_ns``), the layout of :func:`speed_to_msg`."""
    m = measurement
    return _speed_msg(
        m.t_end_ns,
        frame_id,
        speed_mps=float(m.speed_mps),
        variance_mps2=float(m.variance_mps2),
        horizontal=speed_component(m.horizontal_mps, m.horizontal_variance_mps2),
        vertical=speed_component(m.vertical_mps, m.vertical_variance_mps2),
    )


def pressure_msg_to_sample(msg: FluidPressure) -> tuple[int, float]:
    """``sensor_msgs/FluidPressure`` -> ``(header stamp ns, fluid_pressure in Pa)`` (not validated here:
    the barometer track refuses and counts bad values)."""
    return stamp_to_ns(msg.header.stamp), float(msg.fluid_pressure)


def speed_msg_to_measurement(msg: TwistWithCovarianceStamped, window_ns: int) -> SpeedMeasurement:
    """A speed message -> :class:`~deep_speed_ins.ekf.filter.SpeedMeasurement` for ``(t_end - window_ns,
    t_end]``.

    A component carrying the "not provided" marker (value NaN, variance negative: -1) is None in the
    measurement. Everything else, the total speed included, is passed through as is and validated by
    the filter, so a corrupted component (a NaN or Inf value or variance, a negative variance beside a
    value) rejects the whole measurement and is counted, never silently taken for "not provided".
    """
    t_end_ns = stamp_to_ns(msg.header.stamp)
    twist = msg.twist.twist
    fields = np.empty(SPEED_DOUBLES)
    fields[SPEED_LINEAR] = (twist.linear.x, twist.linear.y, twist.linear.z)
    fields[SPEED_ANGULAR] = (twist.angular.x, twist.angular.y, twist.angular.z)
    fields[SPEED_COVARIANCE] = msg.twist.covariance
    parts = speed_parts(fields)
    h_known = component_provided(parts.horizontal_mps, parts.horizontal_variance_mps2)
    v_known = component_provided(parts.vertical_mps, parts.vertical_variance_mps2)
    return SpeedMeasurement(
        t_start_ns=t_end_ns - int(window_ns),
        t_end_ns=t_end_ns,
        speed_mps=parts.speed_mps,
        variance_mps2=parts.variance_mps2,
        horizontal_mps=parts.horizontal_mps if h_known else None,
        horizontal_variance_mps2=parts.horizontal_variance_mps2 if h_known else None,
        vertical_mps=parts.vertical_mps if v_known else None,
        vertical_variance_mps2=parts.vertical_variance_mps2 if v_known else None,
    )


def velocity_measurement_to_msg(
    measurement: VelocityMeasurement, frame_id: str
) -> TwistWithCovarianceStamped:
    """The velocity message of a :class:`~deep_speed_ins.ekf.records.VelocityMeasurement`
    (:mod:`deep_speed_ins.bags.messages` layout; ``header.stamp`` = its ``t_end_ns``)."""
    m = measurement
    fields = velocity_fields("velocity message", m.velocity_body_mps[None], m.covariance_mps2[None], 1)[0]
    msg = TwistWithCovarianceStamped()
    msg.header.stamp = ns_to_stamp(m.t_end_ns)
    msg.header.frame_id = frame_id
    twist = msg.twist.twist
    twist.linear.x, twist.linear.y, twist.linear.z = fields[SPEED_LINEAR].tolist()
    msg.twist.covariance = np.ascontiguousarray(fields[SPEED_COVARIANCE])
    return msg


def velocity_msg_to_measurement(msg: TwistWithCovarianceStamped, window_ns: int) -> VelocityMeasurement:
    """A velocity message -> :class:`~deep_speed_ins.ekf.records.VelocityMeasurement` for
    ``(t_end - window_ns, t_end]``; validated by the filter (a corrupted value or covariance rejects it
    and is counted)."""
    t_end_ns = stamp_to_ns(msg.header.stamp)
    fields = np.zeros(SPEED_DOUBLES)
    lin = msg.twist.twist.linear
    fields[SPEED_LINEAR] = (lin.x, lin.y, lin.z)
    fields[SPEED_COVARIANCE] = msg.twist.covariance
    return VelocityMeasurement(
        t_end_ns - int(window_ns), t_end_ns, fields[SPEED_LINEAR].copy(), velocity_covariances(fields)
    )


def estimate_to_odometry(
    estimate: OdometryEstimate, frame_id: str, child_frame_id: str, out: Odometry | None = None
) -> Odometry:
    """:class:`~deep_speed_ins.ekf.filter.OdometryEstimate` -> ``nav_msgs/Odometry`` (REP-103 covariances).

    Pose in ``frame_id`` (position, ``q_nb``), twist in ``child_frame_id`` (body velocity and rate).
    ``out``: a message to fill (every field is written) instead of a new one; ``ekf_node`` reuses one,
    as constructing an Odometry costs more than filling it and ``publish`` serialises at once.
    """
    e = estimate
    fields = odometry_fields(
        "estimate_to_odometry",
        e.position_m[None],
        e.orientation_wxyz[None],
        e.velocity_body_mps[None],
        e.angular_rate_body_rad_s[None],
        1,
        pose_covariance=e.pose_covariance,
        twist_covariance=e.twist_covariance,
    )[0]
    msg = Odometry() if out is None else out
    msg.header.stamp = ns_to_stamp(e.t_ns)
    msg.header.frame_id = frame_id
    msg.child_frame_id = child_frame_id
    pose, twist = msg.pose.pose, msg.twist.twist
    pose.position.x, pose.position.y, pose.position.z = fields[ODOM_POSITION].tolist()
    q = pose.orientation
    q.x, q.y, q.z, q.w = fields[ODOM_ORIENTATION_XYZW].tolist()
    twist.linear.x, twist.linear.y, twist.linear.z = fields[ODOM_LINEAR].tolist()
    twist.angular.x, twist.angular.y, twist.angular.z = fields[ODOM_ANGULAR].tolist()
    msg.pose.covariance = np.ascontiguousarray(fields[ODOM_POSE_COVARIANCE])
    msg.twist.covariance = np.ascontiguousarray(fields[ODOM_TWIST_COVARIANCE])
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
