"""Message layouts: the one home of what each message of the package holds, field by field. The nodes
(:mod:`deep_speed_ins.nodes.conversions`, rclpy messages), the CDR codec (:mod:`deep_speed_ins.bags.codec`)
and the rosbags message builders below all fill and read messages through it.

Topics and types (ROS 2 Jazzy):

* ``sensor_msgs/msg/Imu`` on ``/imu``: body-frame angular rate and specific force. Without an orientation
  the quaternion is identity and ``orientation_covariance[0]`` is :data:`UNKNOWN_VARIANCE` (REP-145); a
  covariance of all zeros means unknown.
* ``nav_msgs/msg/Odometry`` on ``/odom`` (the filter) and ``/ground_truth/odom`` (a simulation's truth):
  pose in ``frame_id``, twist in the body frame ``child_frame_id`` (REP-105); both covariances are
  row-major 6x6, REP-103 ordered: pose ``(x, y, z, rot_x, rot_y, rot_z)`` (rotation errors about the
  fixed axes), twist ``(vx, vy, vz, wx, wy, wz)``.
* ``geometry_msgs/msg/TwistWithCovarianceStamped`` on ``/speed``, the window speed ``speed_node``
  publishes:

  ============================  ========================================================================
  field                         meaning
  ============================  ========================================================================
  ``header.stamp``              end of the window, ``t_end_ns``
  ``header.frame_id``           the IMU frame (``frame_id`` of the IMU messages of the window)
  ``twist.linear.x``            speed ``|p(t_end) - p(t_start)| / window_s`` (m/s)
  ``twist.linear.y``            horizontal speed ``|dp_xy| / window_s`` (m/s), NaN when not provided
  ``twist.linear.z``            vertical speed ``|dp_z| / window_s`` (m/s), NaN when not provided
  ``twist.covariance[0]``       variance of ``linear.x`` (m^2/s^2)
  ``twist.covariance[7]``       variance of ``linear.y``, -1 (:data:`UNKNOWN_VARIANCE`) when not provided
  ``twist.covariance[14]``      variance of ``linear.z``, -1 when not provided
  everything else               0 (angular part unused)
  ============================  ========================================================================

  The window start is not in the message: both nodes read ``window_s`` from the same shared parameter
  file, so ``t_start_ns = t_end_ns - window_ns``. A component is "not provided" only with the exact
  marker (value NaN, variance negative); anything else is a measurement (:func:`component_provided`).
* ``geometry_msgs/msg/TwistWithCovarianceStamped`` on ``/velocity``, the window's mean velocity
  ``speed_node`` publishes when its model has the velocity head (a learned direction of motion):
  ``header`` as the speed message's; ``twist.linear`` the mean velocity ``R_nb(t_end)^T (p(t_end) -
  p(t_start)) / window_s`` in the IMU frame at the window end (m/s); ``twist.covariance`` its 3 x 3
  covariance in the linear block (rows and columns 0-2, m^2/s^2); the angular part and the rest 0.
* Split IMU streams: ``geometry_msgs/msg/AccelStamped`` (``accel.linear``), ``TwistStamped``
  (``twist.angular``) or ``Vector3Stamped`` (``vector``).

Fields: every message here is a header (stamp, ``frame_id``), maybe more strings, then only float64
fields. Its *fields* are those float64 values in definition order, which is also their CDR order (the
codec reads and writes them in one block); an Imu has :data:`IMU_DOUBLES` of them, an Odometry
:data:`ODOM_DOUBLES`. The slices below name them; the packers (:func:`imu_fields`, :func:`odometry_fields`,
:func:`speed_fields`, :func:`vector_fields`) make the ``(n, k)`` fields of ``n`` messages from arrays, and
:func:`odometry_parts` / :func:`speed_parts` split fields back into arrays. Quaternions are ``[w, x, y, z]``
in the package and ``x, y, z, w`` in the messages. Stamps are integer nanoseconds.
"""

from __future__ import annotations

import functools
import math
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from deep_speed_ins.errors import BagError
from deep_speed_ins.units import NS_PER_S

__all__ = [
    "ACCEL_FIELDS",
    "GYRO_FIELDS",
    "IMU_ANGULAR_VELOCITY",
    "IMU_ANGULAR_VELOCITY_COVARIANCE",
    "IMU_DOUBLES",
    "IMU_LINEAR_ACCELERATION",
    "IMU_LINEAR_ACCELERATION_COVARIANCE",
    "IMU_ORIENTATION_COVARIANCE",
    "IMU_ORIENTATION_XYZW",
    "MSGTYPE_ACCEL_STAMPED",
    "MSGTYPE_FLUID_PRESSURE",
    "MSGTYPE_IMU",
    "MSGTYPE_ODOMETRY",
    "MSGTYPE_SPEED",
    "MSGTYPE_TWIST_STAMPED",
    "MSGTYPE_VECTOR3_STAMPED",
    "ODOM_ANGULAR",
    "ODOM_DOUBLES",
    "ODOM_LINEAR",
    "ODOM_ORIENTATION_XYZW",
    "ODOM_POSE_COVARIANCE",
    "ODOM_POSITION",
    "ODOM_TWIST_COVARIANCE",
    "PRESSURE_DOUBLES",
    "SPEED_ANGULAR",
    "SPEED_COVARIANCE",
    "SPEED_COVARIANCE_ENTRIES",
    "SPEED_DOUBLES",
    "SPEED_LINEAR",
    "TOPIC_GROUND_TRUTH",
    "TOPIC_IMU",
    "TOPIC_ODOM",
    "TOPIC_PRESSURE",
    "TOPIC_SPEED",
    "TOPIC_VELOCITY",
    "UNKNOWN_VARIANCE",
    "VECTOR_DOUBLES",
    "VELOCITY_COVARIANCE_ENTRIES",
    "Message",
    "OdometryParts",
    "SpeedParts",
    "component_provided",
    "diagonal_covariances",
    "imu_fields",
    "imu_message",
    "odometry_fields",
    "odometry_message",
    "odometry_parts",
    "speed_component",
    "speed_fields",
    "speed_message",
    "speed_parts",
    "stamp_to_ns",
    "stamps_ns",
    "typestore",
    "vector_fields",
    "velocity_covariances",
    "velocity_fields",
]

TOPIC_IMU = "/imu"
TOPIC_GROUND_TRUTH = "/ground_truth/odom"
TOPIC_SPEED = "/speed"
TOPIC_VELOCITY = "/velocity"
TOPIC_ODOM = "/odom"
TOPIC_PRESSURE = "/pressure"

MSGTYPE_IMU = "sensor_msgs/msg/Imu"
MSGTYPE_ODOMETRY = "nav_msgs/msg/Odometry"
MSGTYPE_SPEED = "geometry_msgs/msg/TwistWithCovarianceStamped"
MSGTYPE_ACCEL_STAMPED = "geometry_msgs/msg/AccelStamped"
MSGTYPE_VECTOR3_STAMPED = "geometry_msgs/msg/Vector3Stamped"
MSGTYPE_TWIST_STAMPED = "geometry_msgs/msg/TwistStamped"
MSGTYPE_FLUID_PRESSURE = "sensor_msgs/msg/FluidPressure"

UNKNOWN_VARIANCE = -1.0
"""The "not provided" marker: the variance of a speed component the model does not provide (its value
is NaN), and ``orientation_covariance[0]`` of an Imu without an orientation (REP-145)."""

# sensor_msgs/msg/Imu after header.frame_id: 37 float64.
IMU_ORIENTATION_XYZW = slice(0, 4)
IMU_ORIENTATION_COVARIANCE = slice(4, 13)
IMU_ANGULAR_VELOCITY = slice(13, 16)
IMU_ANGULAR_VELOCITY_COVARIANCE = slice(16, 25)
IMU_LINEAR_ACCELERATION = slice(25, 28)
IMU_LINEAR_ACCELERATION_COVARIANCE = slice(28, 37)
IMU_DOUBLES = 37

# nav_msgs/msg/Odometry after header.frame_id and child_frame_id: 85 float64.
ODOM_POSITION = slice(0, 3)
ODOM_ORIENTATION_XYZW = slice(3, 7)
ODOM_POSE_COVARIANCE = slice(7, 43)
ODOM_LINEAR = slice(43, 46)
ODOM_ANGULAR = slice(46, 49)
ODOM_TWIST_COVARIANCE = slice(49, 85)
ODOM_DOUBLES = 85

# geometry_msgs/msg/TwistWithCovarianceStamped after header.frame_id: 42 float64.
SPEED_LINEAR = slice(0, 3)  # speed, horizontal, vertical
SPEED_ANGULAR = slice(3, 6)  # unused, 0
SPEED_COVARIANCE = slice(6, 42)
SPEED_COVARIANCE_ENTRIES = (0, 7, 14)
"""The ``twist.covariance`` entries holding the variances of ``linear.x`` (speed), ``.y``, ``.z``."""
SPEED_DOUBLES = 42
VELOCITY_COVARIANCE_ENTRIES = np.array([6 * r + c for r in range(3) for c in range(3)], dtype=np.int64)
"""The ``twist.covariance`` entries of the velocity message's 3 x 3 linear block, row-major (same
message type and fields as the speed message: ``SPEED_LINEAR``, ``SPEED_COVARIANCE``)."""

# sensor_msgs/msg/FluidPressure after header.frame_id: fluid_pressure (Pa), variance (Pa^2; 0 unknown).
PRESSURE_DOUBLES = 2

VECTOR_DOUBLES = {MSGTYPE_ACCEL_STAMPED: 6, MSGTYPE_VECTOR3_STAMPED: 3, MSGTYPE_TWIST_STAMPED: 6}
"""The float64 fields of the split-IMU types after header.frame_id."""
ACCEL_FIELDS = {MSGTYPE_ACCEL_STAMPED: slice(0, 3), MSGTYPE_VECTOR3_STAMPED: slice(0, 3)}
"""Where an accelerometer sample sits in the fields: ``accel.linear`` or ``vector``."""
GYRO_FIELDS = {MSGTYPE_TWIST_STAMPED: slice(3, 6), MSGTYPE_VECTOR3_STAMPED: slice(0, 3)}
"""Where a gyroscope sample sits in the fields: ``twist.angular`` or ``vector``."""

if TYPE_CHECKING:
    from rosbags.typesys.store import Typestore

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
Message = Any  # a rosbags message dataclass instance


@functools.cache
def typestore() -> Typestore:
    """The ROS 2 Jazzy type store (created once; rosbags is imported here, so the nodes, which use only
    the layouts, never load it)."""
    from rosbags.typesys import Stores, get_typestore  # noqa: PLC0415

    return get_typestore(Stores.ROS2_JAZZY)


# --------------------------------------------------------------------------------------------------
# Stamps and covariance packing.


def stamps_ns(where: str, t_ns: ArrayLike) -> IntArray:
    """``t_ns`` as a 1-D int64 array of non-negative nanoseconds; BagError naming ``where`` otherwise."""
    t = np.asarray(t_ns)
    if t.ndim != 1 or not (np.issubdtype(t.dtype, np.integer) or t.size == 0):
        raise BagError(f"{where}: t_ns must be a 1-D integer array of nanoseconds, got {t.dtype} {t.shape}")
    if t.size and t.min() < 0:
        raise BagError(f"{where}: t_ns must be non-negative")
    return np.asarray(t, dtype=np.int64)


def stamp_to_ns(stamp: Message) -> int:
    """A ``builtin_interfaces/Time`` (rosbags or rclpy) in integer nanoseconds."""
    return int(stamp.sec) * NS_PER_S + int(stamp.nanosec)


def _checked_rows(where: str, what: str, value: ArrayLike, n: int, width: int) -> FloatArray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (n, width):
        raise BagError(f"{where}: {what} must have shape ({n}, {width}), got {arr.shape}")
    return arr


def diagonal_covariances(where: str, variance: ArrayLike | None, n: int) -> FloatArray | None:
    """A variance per axis as a scalar, (3,) or (n, 3) -> (n, 9) row-major diagonal 3x3 covariances;
    None -> None (zeros: unknown)."""
    if variance is None:
        return None
    var = np.asarray(variance, dtype=np.float64)
    try:
        per_axis = np.broadcast_to(var, (n, 3))
    except ValueError as err:
        raise BagError(f"{where}: variance must be a scalar, (3,) or ({n}, 3), got {var.shape}") from err
    out = np.zeros((n, 9))
    out[:, [0, 4, 8]] = per_axis
    return out


def _full_covariances(where: str, cov: ArrayLike | None, n: int, size: int) -> FloatArray | None:
    """(size, size), (n, size, size) or (n, size**2) -> (n, size**2) row-major, or (1, size**2) for one
    matrix shared by all rows (it broadcasts on assignment); None -> None (zeros)."""
    if cov is None:
        return None
    arr = np.asarray(cov, dtype=np.float64)
    if arr.shape in {(size, size), (n, size, size), (n, size * size)}:
        return arr.reshape(-1, size * size)
    try:
        full = np.broadcast_to(arr, (n, size, size))
    except ValueError as err:
        raise BagError(
            f"{where}: covariance must be ({size}, {size}) or ({n}, {size}, {size}), got {arr.shape}"
        ) from err
    return np.asarray(full.reshape(n, size * size), dtype=np.float64)


# --------------------------------------------------------------------------------------------------
# Packers: arrays -> (n, k) fields.


def _put_quaternion(fields: FloatArray, part: slice, q_wxyz: FloatArray) -> None:
    """Quaternions (n, 4) ``[w, x, y, z]`` into the message order ``x, y, z, w`` of ``fields[:, part]``."""
    start = int(part.start)
    fields[:, start : start + 3] = q_wxyz[:, 1:4]
    fields[:, start + 3] = q_wxyz[:, 0]


def imu_fields(
    where: str,
    gyro_rad_s: ArrayLike,
    accel_mps2: ArrayLike,
    n: int,
    *,
    gyro_covariance: FloatArray | None = None,
    accel_covariance: FloatArray | None = None,
    orientation_wxyz: ArrayLike | None = None,
    orientation_covariance: FloatArray | None = None,
) -> FloatArray:
    """(n, 37) Imu fields: gyro/accel (n, 3), covariances (n, 9) or None (zeros, unknown). Without an
    orientation the quaternion is identity and ``orientation_covariance[0] = -1`` (no estimate)."""
    fields = np.zeros((n, IMU_DOUBLES))
    if orientation_wxyz is None:
        _put_quaternion(fields, IMU_ORIENTATION_XYZW, np.array([[1.0, 0.0, 0.0, 0.0]]))  # identity
        fields[:, IMU_ORIENTATION_COVARIANCE.start] = UNKNOWN_VARIANCE
    else:
        q = _checked_rows(where, "orientation_wxyz", orientation_wxyz, n, 4)
        _put_quaternion(fields, IMU_ORIENTATION_XYZW, q)
        if orientation_covariance is not None:
            fields[:, IMU_ORIENTATION_COVARIANCE] = orientation_covariance
    fields[:, IMU_ANGULAR_VELOCITY] = _checked_rows(where, "gyro_rad_s", gyro_rad_s, n, 3)
    fields[:, IMU_LINEAR_ACCELERATION] = _checked_rows(where, "accel_mps2", accel_mps2, n, 3)
    if gyro_covariance is not None:
        fields[:, IMU_ANGULAR_VELOCITY_COVARIANCE] = gyro_covariance
    if accel_covariance is not None:
        fields[:, IMU_LINEAR_ACCELERATION_COVARIANCE] = accel_covariance
    return fields


def odometry_fields(  # noqa: PLR0917  (the six arrays of an Odometry message)
    where: str,
    position_m: ArrayLike,
    orientation_wxyz: ArrayLike,
    velocity_body_mps: ArrayLike,
    angular_rate_body_rad_s: ArrayLike,
    n: int,
    *,
    pose_covariance: ArrayLike | None = None,
    twist_covariance: ArrayLike | None = None,
) -> FloatArray:
    """(n, 85) Odometry fields: position (n, 3), orientation (n, 4) ``[w, x, y, z]``, body twist (n, 3) +
    (n, 3); covariances (6, 6), (n, 6, 6) or (n, 36), None = zeros."""
    q = _checked_rows(where, "orientation_wxyz", orientation_wxyz, n, 4)
    fields = np.zeros((n, ODOM_DOUBLES))
    fields[:, ODOM_POSITION] = _checked_rows(where, "position_m", position_m, n, 3)
    _put_quaternion(fields, ODOM_ORIENTATION_XYZW, q)
    fields[:, ODOM_LINEAR] = _checked_rows(where, "velocity_body_mps", velocity_body_mps, n, 3)
    fields[:, ODOM_ANGULAR] = _checked_rows(where, "angular_rate", angular_rate_body_rad_s, n, 3)
    for cov, part in ((pose_covariance, ODOM_POSE_COVARIANCE), (twist_covariance, ODOM_TWIST_COVARIANCE)):
        full = _full_covariances(where, cov, n, 6)
        if full is not None:
            fields[:, part] = full
    return fields


def speed_component(value: float | None, variance: float | None) -> tuple[float, float]:
    """``(value, variance)`` of one speed component; the "not provided" marker ``(NaN, -1)`` when either
    is None."""
    if value is None or variance is None:
        return math.nan, UNKNOWN_VARIANCE
    return float(value), float(variance)


def component_provided(value: float, variance: float) -> bool:
    """False only for the "not provided" marker, value NaN with a negative variance (-1)."""
    return not (math.isnan(value) and variance < 0.0)


def _checked_component(
    where: str, value: tuple[ArrayLike, ArrayLike] | None, n: int
) -> tuple[FloatArray, FloatArray] | None:
    if value is None:
        return None
    if len(value) != 2:
        raise BagError(f"{where}: component must be (speed_mps, variance_mps2)")
    speed = np.asarray(value[0], dtype=np.float64)
    var = np.asarray(value[1], dtype=np.float64)
    if speed.shape != (n,) or var.shape != (n,):
        raise BagError(f"{where}: component speeds and variances must have shape ({n},)")
    return speed, var


def speed_fields(
    where: str,
    speed_mps: ArrayLike,
    variance_mps2: ArrayLike,
    n: int,
    *,
    horizontal: tuple[ArrayLike, ArrayLike] | None = None,
    vertical: tuple[ArrayLike, ArrayLike] | None = None,
) -> FloatArray:
    """(n, 42) speed fields (module docstring): speed, variance (n,); ``horizontal`` / ``vertical`` =
    ``(speed (n,), variance (n,))`` or None (NaN, variance -1); the angular part and every other
    covariance entry 0."""
    speed = np.asarray(speed_mps, dtype=np.float64)
    var = np.asarray(variance_mps2, dtype=np.float64)
    if speed.shape != (n,) or var.shape != (n,):
        raise BagError(f"{where}: speed_mps and variance_mps2 must have shape ({n},)")
    fields = np.zeros((n, SPEED_DOUBLES))
    linear = SPEED_LINEAR.start
    cov = SPEED_COVARIANCE.start
    fields[:, linear] = speed
    fields[:, cov + SPEED_COVARIANCE_ENTRIES[0]] = var
    for k, part in ((1, horizontal), (2, vertical)):
        comp = _checked_component(where, part, n)
        value, variance = comp if comp is not None else (math.nan, UNKNOWN_VARIANCE)
        fields[:, linear + k] = value
        fields[:, cov + SPEED_COVARIANCE_ENTRIES[k]] = variance
    return fields


def velocity_fields(where: str, velocity_mps: ArrayLike, covariance_mps2: ArrayLike, n: int) -> FloatArray:
    """(n, 42) velocity-message fields (module docstring): velocities (n, 3), covariances (n, 3, 3)."""
    v = _checked_rows(where, "velocity_mps", velocity_mps, n, 3)
    c = np.asarray(covariance_mps2, dtype=np.float64)
    if c.shape != (n, 3, 3):
        raise BagError(f"{where}: covariance_mps2 must have shape ({n}, 3, 3), got {c.shape}")
    fields = np.zeros((n, SPEED_DOUBLES))
    fields[:, SPEED_LINEAR] = v
    fields[:, SPEED_COVARIANCE.start + VELOCITY_COVARIANCE_ENTRIES] = c.reshape(n, 9)
    return fields


def velocity_covariances(fields: FloatArray) -> FloatArray:
    """(n, 42) velocity-message fields -> covariances (n, 3, 3); (42,) -> (3, 3)."""
    c = fields[..., SPEED_COVARIANCE.start + VELOCITY_COVARIANCE_ENTRIES]
    return np.asarray(c.reshape((*fields.shape[:-1], 3, 3)), dtype=np.float64)


def vector_fields(where: str, msgtype: str, vectors: ArrayLike, n: int) -> FloatArray:
    """Split-IMU fields: ``vectors`` (n, 3) in ``accel.linear`` (AccelStamped), ``twist.angular``
    (TwistStamped) or ``vector`` (Vector3Stamped); the other half of a message is zero."""
    if msgtype not in VECTOR_DOUBLES:
        raise BagError(f"{where}: {msgtype} is not one of {', '.join(sorted(VECTOR_DOUBLES))}")
    fields = np.zeros((n, VECTOR_DOUBLES[msgtype]))
    part = GYRO_FIELDS[msgtype] if msgtype == MSGTYPE_TWIST_STAMPED else ACCEL_FIELDS[msgtype]
    fields[:, part] = _checked_rows(where, "vectors", vectors, n, 3)
    return fields


# --------------------------------------------------------------------------------------------------
# Fields -> arrays.


class OdometryParts(NamedTuple):
    """Odometry fields split: position_m (n, 3), orientation_wxyz (n, 4), velocity_body_mps (n, 3),
    angular_rate_body_rad_s (n, 3), pose_covariance (n, 6, 6), twist_covariance (n, 6, 6)."""

    position_m: FloatArray
    orientation_wxyz: FloatArray
    velocity_body_mps: FloatArray
    angular_rate_body_rad_s: FloatArray
    pose_covariance: FloatArray
    twist_covariance: FloatArray


def odometry_parts(fields: FloatArray) -> OdometryParts:
    """(n, 85) Odometry fields -> contiguous arrays (quaternions reordered to ``[w, x, y, z]``)."""
    n = fields.shape[0]
    xyzw = fields[:, ODOM_ORIENTATION_XYZW]
    return OdometryParts(
        np.ascontiguousarray(fields[:, ODOM_POSITION]),
        np.ascontiguousarray(xyzw[:, [3, 0, 1, 2]]),
        np.ascontiguousarray(fields[:, ODOM_LINEAR]),
        np.ascontiguousarray(fields[:, ODOM_ANGULAR]),
        np.ascontiguousarray(fields[:, ODOM_POSE_COVARIANCE]).reshape(n, 6, 6),
        np.ascontiguousarray(fields[:, ODOM_TWIST_COVARIANCE]).reshape(n, 6, 6),
    )


class SpeedParts(NamedTuple):
    """Speed fields split, each (n,) (or a float for one message's (42,) fields); a component not
    provided is NaN with variance -1."""

    speed_mps: Any
    variance_mps2: Any
    horizontal_mps: Any
    horizontal_variance_mps2: Any
    vertical_mps: Any
    vertical_variance_mps2: Any


def speed_parts(fields: FloatArray) -> SpeedParts:
    """(n, 42) speed fields -> (n,) arrays (copies); (42,) fields of one message -> floats."""
    linear, cov = SPEED_LINEAR.start, SPEED_COVARIANCE.start

    def column(c: int) -> Any:
        value = fields[..., c]
        return float(value) if fields.ndim == 1 else value.copy()

    parts = []
    for k, entry in enumerate(SPEED_COVARIANCE_ENTRIES):
        parts += [column(linear + k), column(cov + entry)]
    return SpeedParts(*parts)


# --------------------------------------------------------------------------------------------------
# rosbags messages, built from the fields (one function per message type).


def _header(t_ns: int, frame_id: str) -> Message:
    if t_ns < 0:
        raise BagError(f"stamps must be non-negative nanoseconds, got {t_ns}")
    sec, nanosec = divmod(int(t_ns), NS_PER_S)
    types = typestore().types
    stamp = types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec)
    return types["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id)


def _vector3(name: str, values: FloatArray) -> Message:
    x, y, z = (float(v) for v in values)
    return typestore().types[name](x=x, y=y, z=z)


def _quaternion(xyzw: FloatArray) -> Message:
    x, y, z, w = (float(v) for v in xyzw)
    return typestore().types["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w)


def _covariance_row(cov: ArrayLike | None, size: int) -> FloatArray | None:
    """One message's (size, size) or (size**2,) covariance as a (1, size**2) row; None -> None."""
    if cov is None:
        return None
    arr = np.asarray(cov, dtype=np.float64).reshape(-1)
    if arr.shape != (size * size,):
        raise BagError(f"a {size}x{size} covariance must have {size * size} elements, got {arr.size}")
    return arr.reshape(1, size * size)


def imu_message(
    t_ns: int,
    gyro_rad_s: ArrayLike,
    accel_mps2: ArrayLike,
    *,
    frame_id: str = "imu_link",
    gyro_covariance: ArrayLike | None = None,
    accel_covariance: ArrayLike | None = None,
    orientation_wxyz: ArrayLike | None = None,
    orientation_covariance: ArrayLike | None = None,
) -> Message:
    """A ``sensor_msgs/msg/Imu``; vectors (3,), quaternion (4,) ``[w, x, y, z]``, covariances (3, 3) or (9,).

    Covariances default to zeros (unknown). Without an orientation the quaternion is identity and
    ``orientation_covariance[0] = -1`` (no orientation estimate, REP-145).
    """
    row = imu_fields(
        "imu_message",
        np.reshape(np.asarray(gyro_rad_s, dtype=np.float64), (1, -1)),
        np.reshape(np.asarray(accel_mps2, dtype=np.float64), (1, -1)),
        1,
        gyro_covariance=_covariance_row(gyro_covariance, 3),
        accel_covariance=_covariance_row(accel_covariance, 3),
        orientation_wxyz=None if orientation_wxyz is None else np.reshape(orientation_wxyz, (1, -1)),
        orientation_covariance=_covariance_row(orientation_covariance, 3),
    )[0]
    vector = "geometry_msgs/msg/Vector3"
    return typestore().types[MSGTYPE_IMU](
        header=_header(t_ns, frame_id),
        orientation=_quaternion(row[IMU_ORIENTATION_XYZW]),
        orientation_covariance=row[IMU_ORIENTATION_COVARIANCE].copy(),
        angular_velocity=_vector3(vector, row[IMU_ANGULAR_VELOCITY]),
        angular_velocity_covariance=row[IMU_ANGULAR_VELOCITY_COVARIANCE].copy(),
        linear_acceleration=_vector3(vector, row[IMU_LINEAR_ACCELERATION]),
        linear_acceleration_covariance=row[IMU_LINEAR_ACCELERATION_COVARIANCE].copy(),
    )


def odometry_message(
    t_ns: int,
    position_m: ArrayLike,
    orientation_wxyz: ArrayLike,
    velocity_body_mps: ArrayLike,
    angular_rate_body_rad_s: ArrayLike,
    *,
    pose_covariance: ArrayLike | None = None,
    twist_covariance: ArrayLike | None = None,
    frame_id: str = "odom",
    child_frame_id: str = "base_link",
) -> Message:
    """A ``nav_msgs/msg/Odometry``: position (3,), ``q`` (4,) in ``frame_id``; twist (3,) + (3,) in the
    body frame ``child_frame_id``; covariances (6, 6) or (36,), default zeros."""
    row = odometry_fields(
        "odometry_message",
        np.reshape(np.asarray(position_m, dtype=np.float64), (1, -1)),
        np.reshape(np.asarray(orientation_wxyz, dtype=np.float64), (1, -1)),
        np.reshape(np.asarray(velocity_body_mps, dtype=np.float64), (1, -1)),
        np.reshape(np.asarray(angular_rate_body_rad_s, dtype=np.float64), (1, -1)),
        1,
        pose_covariance=_covariance_row(pose_covariance, 6),
        twist_covariance=_covariance_row(twist_covariance, 6),
    )[0]
    ts = typestore().types
    pose = ts["geometry_msgs/msg/Pose"](
        position=_vector3("geometry_msgs/msg/Point", row[ODOM_POSITION]),
        orientation=_quaternion(row[ODOM_ORIENTATION_XYZW]),
    )
    twist = ts["geometry_msgs/msg/Twist"](
        linear=_vector3("geometry_msgs/msg/Vector3", row[ODOM_LINEAR]),
        angular=_vector3("geometry_msgs/msg/Vector3", row[ODOM_ANGULAR]),
    )
    return ts[MSGTYPE_ODOMETRY](
        header=_header(t_ns, frame_id),
        child_frame_id=child_frame_id,
        pose=ts["geometry_msgs/msg/PoseWithCovariance"](
            pose=pose, covariance=row[ODOM_POSE_COVARIANCE].copy()
        ),
        twist=ts["geometry_msgs/msg/TwistWithCovariance"](
            twist=twist, covariance=row[ODOM_TWIST_COVARIANCE].copy()
        ),
    )


def speed_message(
    t_ns: int,
    speed_mps: float,
    variance_mps2: float,
    *,
    frame_id: str = "imu_link",
    horizontal: tuple[float, float] | None = None,
    vertical: tuple[float, float] | None = None,
) -> Message:
    """A ``geometry_msgs/msg/TwistWithCovarianceStamped`` holding a window speed (module docstring), the
    layout ``speed_node`` publishes.

    ``horizontal`` / ``vertical`` are ``(speed_mps, variance_mps2)`` or None (NaN, variance -1).
    """

    def one(part: tuple[float, float] | None) -> tuple[FloatArray, FloatArray] | None:
        return None if part is None else (np.array([part[0]], np.float64), np.array([part[1]], np.float64))

    row = speed_fields(
        "speed_message",
        np.array([speed_mps], dtype=np.float64),
        np.array([variance_mps2], dtype=np.float64),
        1,
        horizontal=one(horizontal),
        vertical=one(vertical),
    )[0]
    ts = typestore().types
    twist = ts["geometry_msgs/msg/Twist"](
        linear=_vector3("geometry_msgs/msg/Vector3", row[SPEED_LINEAR]),
        angular=_vector3("geometry_msgs/msg/Vector3", row[SPEED_ANGULAR]),
    )
    return ts[MSGTYPE_SPEED](
        header=_header(t_ns, frame_id),
        twist=ts["geometry_msgs/msg/TwistWithCovariance"](
            twist=twist, covariance=row[SPEED_COVARIANCE].copy()
        ),
    )
