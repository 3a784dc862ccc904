"""Message <-> array/record conversions and the diagnostics helpers (no DDS needed)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import AccelStamped, TwistStamped, Vector3Stamped
from hypothesis import given
from hypothesis import strategies as st
from sensor_msgs.msg import Imu

from deep_speed_ins.bags.messages import UNKNOWN_VARIANCE, stamp_to_ns
from deep_speed_ins.ekf.records import OdometryEstimate
from deep_speed_ins.geometry import quat_from_euler_rpy
from deep_speed_ins.imu.stream import ImuWindow
from deep_speed_ins.nodes.conversions import (
    accel_msg_to_arrays,
    estimate_to_odometry,
    estimate_to_transform,
    gyro_msg_to_arrays,
    imu_msg_to_arrays,
    ns_to_stamp,
    speed_msg_to_measurement,
    speed_to_msg,
)
from deep_speed_ins.nodes.diagnostics import (
    LEVEL_ERROR,
    LEVEL_OK,
    LEVEL_WARN,
    LatencyStats,
    RateMeter,
    StampAge,
    format_value,
    make_array,
    make_status,
    rate_shortfall,
    worst_level,
)

T_NS = 1_700_000_123_456_789_012
WINDOW_NS = 2_000_000_000


@given(st.integers(min_value=0, max_value=(2**31 - 1) * 1_000_000_000 + 999_999_999))
def test_stamp_round_trip_is_exact(t_ns: int) -> None:
    stamp = ns_to_stamp(t_ns)
    assert 0 <= stamp.nanosec < 1_000_000_000
    assert stamp_to_ns(stamp) == t_ns
    assert stamp_to_ns(Time(sec=stamp.sec, nanosec=stamp.nanosec)) == t_ns


def test_imu_message_to_arrays_uses_the_header_stamp() -> None:
    msg = Imu()
    msg.header.stamp = ns_to_stamp(T_NS)
    msg.angular_velocity.x, msg.angular_velocity.y, msg.angular_velocity.z = 0.1, -0.2, 0.3
    msg.linear_acceleration.x, msg.linear_acceleration.y, msg.linear_acceleration.z = 0.5, 0.0, 9.81
    t_ns, gyro, accel = imu_msg_to_arrays(msg)
    assert t_ns == T_NS
    np.testing.assert_array_equal(gyro, [0.1, -0.2, 0.3])
    np.testing.assert_array_equal(accel, [0.5, 0.0, 9.81])
    assert gyro.dtype == np.float64
    assert gyro.shape == (3,)


def test_split_messages_of_either_type() -> None:
    accel = AccelStamped()
    accel.header.stamp = ns_to_stamp(T_NS)
    accel.accel.linear.x, accel.accel.angular.x = 1.0, 99.0
    vec = Vector3Stamped()
    vec.header.stamp = ns_to_stamp(T_NS + 1)
    vec.vector.z = 2.0
    twist = TwistStamped()
    twist.header.stamp = ns_to_stamp(T_NS + 2)
    twist.twist.angular.y, twist.twist.linear.y = 3.0, 99.0
    assert accel_msg_to_arrays(accel)[0] == T_NS
    np.testing.assert_array_equal(accel_msg_to_arrays(accel)[1], [1.0, 0.0, 0.0])
    np.testing.assert_array_equal(accel_msg_to_arrays(vec)[1], [0.0, 0.0, 2.0])
    np.testing.assert_array_equal(gyro_msg_to_arrays(vec)[1], [0.0, 0.0, 2.0])
    t_ns, gyro = gyro_msg_to_arrays(twist)
    assert t_ns == T_NS + 2
    np.testing.assert_array_equal(gyro, [0.0, 3.0, 0.0])


def _window() -> ImuWindow:
    end = 1_700_000_010_000_000_000
    return ImuWindow(end - WINDOW_NS, end, np.zeros((200, 6), np.float32))


def test_speed_message_layout_with_components() -> None:
    msg = speed_to_msg(_window(), 1.25, 0.04, "phone_imu", horizontal=(1.2, 0.03), vertical=(0.1, 0.02))
    assert stamp_to_ns(msg.header.stamp) == _window().t_end_ns
    assert msg.header.frame_id == "phone_imu"
    lin = msg.twist.twist.linear
    assert (lin.x, lin.y, lin.z) == (1.25, 1.2, 0.1)
    cov = np.array(msg.twist.covariance)
    assert (cov[0], cov[7], cov[14]) == (0.04, 0.03, 0.02)
    assert np.count_nonzero(cov) == 3
    assert msg.twist.twist.angular.x == msg.twist.twist.angular.y == msg.twist.twist.angular.z == 0.0


def test_components_not_provided_are_nan_with_variance_minus_one() -> None:
    msg = speed_to_msg(_window(), 0.8, 0.05, "imu")
    lin = msg.twist.twist.linear
    assert lin.x == 0.8
    assert math.isnan(lin.y)
    assert math.isnan(lin.z)
    assert msg.twist.covariance[7] == msg.twist.covariance[14] == UNKNOWN_VARIANCE == -1.0


def test_speed_message_to_measurement_round_trip() -> None:
    full = speed_msg_to_measurement(
        speed_to_msg(_window(), 1.25, 0.04, "imu", horizontal=(1.2, 0.03), vertical=(0.1, 0.02)), WINDOW_NS
    )
    assert (full.t_start_ns, full.t_end_ns) == (_window().t_start_ns, _window().t_end_ns)
    assert (full.speed_mps, full.variance_mps2) == (1.25, 0.04)
    assert (full.horizontal_mps, full.horizontal_variance_mps2) == (1.2, 0.03)
    assert (full.vertical_mps, full.vertical_variance_mps2) == (0.1, 0.02)
    bare = speed_msg_to_measurement(speed_to_msg(_window(), 0.8, 0.05, "imu"), WINDOW_NS)
    assert bare.horizontal_mps is None
    assert bare.horizontal_variance_mps2 is None
    assert bare.vertical_mps is None
    assert bare.vertical_variance_mps2 is None
    bad = speed_to_msg(_window(), math.nan, 0.05, "imu")
    assert math.isnan(speed_msg_to_measurement(bad, WINDOW_NS).speed_mps)  # passed on; the filter counts it


def _estimate() -> OdometryEstimate:
    rng = np.random.default_rng(0)
    a = rng.standard_normal((6, 6))
    b = rng.standard_normal((6, 6))
    return OdometryEstimate(
        t_ns=T_NS,
        position_m=np.array([1.0, -2.0, 0.5]),
        orientation_wxyz=quat_from_euler_rpy(0.1, -0.2, 1.0),
        velocity_nav_mps=np.array([0.3, 0.2, 0.0]),
        velocity_body_mps=np.array([0.4, 0.0, -0.1]),
        angular_rate_body_rad_s=np.array([0.01, 0.02, -0.3]),
        pose_covariance=a @ a.T,
        twist_covariance=b @ b.T,
    )


def test_odometry_carries_the_estimate_and_its_rep103_covariances() -> None:
    est = _estimate()
    msg = estimate_to_odometry(est, "odom", "base_link")
    assert stamp_to_ns(msg.header.stamp) == T_NS
    assert (msg.header.frame_id, msg.child_frame_id) == ("odom", "base_link")
    p, q = msg.pose.pose.position, msg.pose.pose.orientation
    np.testing.assert_array_equal([p.x, p.y, p.z], est.position_m)
    np.testing.assert_array_equal([q.w, q.x, q.y, q.z], est.orientation_wxyz)
    v, w = msg.twist.twist.linear, msg.twist.twist.angular
    np.testing.assert_array_equal([v.x, v.y, v.z], est.velocity_body_mps)
    np.testing.assert_array_equal([w.x, w.y, w.z], est.angular_rate_body_rad_s)
    pose_cov = np.array(msg.pose.covariance)
    for i in range(6):
        for j in range(6):
            assert pose_cov[6 * i + j] == est.pose_covariance[i, j]  # row-major, (x y z rx ry rz)
    np.testing.assert_array_equal(np.array(msg.twist.covariance).reshape(6, 6), est.twist_covariance)
    tf = estimate_to_transform(est, "odom", "base_link")
    assert (tf.header.frame_id, tf.child_frame_id, tf.header.stamp) == ("odom", "base_link", msg.header.stamp)
    assert (tf.transform.translation.x, tf.transform.rotation.w) == (p.x, q.w)


def test_rate_meter_reports_the_rate_since_the_last_call() -> None:
    meter = RateMeter()
    assert meter.rate_hz(0, now_ns=0) == 0.0
    assert meter.rate_hz(100, now_ns=1_000_000_000) == pytest.approx(100.0)
    assert meter.rate_hz(150, now_ns=1_500_000_000) == pytest.approx(100.0)
    assert meter.rate_hz(150, now_ns=2_500_000_000) == 0.0
    assert meter.rate_hz(160, now_ns=2_500_000_000) == 0.0  # zero interval


def test_latency_stats_percentiles_over_the_kept_values() -> None:
    stats = LatencyStats(capacity=100)
    assert math.isnan(stats.percentile_ms(50.0))
    assert math.isnan(stats.max_ms())
    values = np.arange(250, dtype=np.float64)
    for v in values:
        stats.add(float(v))
    stats.add(math.nan)
    kept = values[-100:]
    assert stats.count == 250
    assert stats.percentile_ms(50.0) == pytest.approx(np.percentile(kept, 50.0))
    assert stats.percentile_ms(99.0) == pytest.approx(np.percentile(kept, 99.0))
    summary = stats.summary("lat")
    assert summary == {"lat_p50_ms": 199.5, "lat_p99_ms": pytest.approx(248.01), "lat_max_ms": 249.0}
    with pytest.raises(ValueError, match="capacity"):
        LatencyStats(capacity=0)


def test_status_and_array_building() -> None:
    status = make_status("/n: x", "imu", LEVEL_WARN, "msg", {"b": 2, "a": 0.123456, "c": True, "d": math.nan})
    assert isinstance(status, DiagnosticStatus)
    assert status.level == DiagnosticStatus.WARN
    assert [(kv.key, kv.value) for kv in status.values] == [
        ("a", "0.1235"),
        ("b", "2"),
        ("c", "true"),
        ("d", "nan"),
    ]
    array = make_array(ns_to_stamp(T_NS), [status])
    assert stamp_to_ns(array.header.stamp) == T_NS
    assert len(array.status) == 1
    assert (LEVEL_OK, LEVEL_WARN, LEVEL_ERROR) == (0, 1, 2)
    assert worst_level(LEVEL_OK, LEVEL_ERROR, LEVEL_WARN) == LEVEL_ERROR
    assert worst_level() == LEVEL_OK
    assert format_value(1_700_000_000_123_456_789) == "1700000000123456789"


def test_stamp_age_backlog_is_the_age_above_the_quickest_message() -> None:
    """A constant offset between the sender's clock and the node's cancels; queueing does not."""
    age = StampAge()
    assert age.backlog_ns is None
    offset = 3_600 * 1_000_000_000  # the sender's clock an hour behind the node's
    t0 = 1_700_000_000_000_000_000
    for k in range(100):  # taken in 1-3 ms after each stamp
        stamp = t0 + k * 10_000_000
        age.offer(stamp + offset + 1_000_000 + (k % 3) * 1_000_000, stamp)
    backlog = age.backlog_ns
    assert backlog is not None
    assert 0 <= backlog <= 2_000_000
    stamp = t0 + 100 * 10_000_000
    age.offer(stamp + offset + 1_000_000 + 400_000_000, stamp)  # now 0.4 s late: a backlog
    assert age.backlog_ns == 400_000_000
    assert age.ages.percentile_ms(50.0) > 3.6e6  # raw ages hold the offset (ms)
    age.restart()
    assert age.backlog_ns is None


def test_rate_shortfall_needs_a_known_expected_rate() -> None:
    assert rate_shortfall(50.0, 100.0)
    assert not rate_shortfall(85.0, 100.0)
    assert not rate_shortfall(50.0, math.nan)
    assert not rate_shortfall(math.nan, 100.0)
    assert not rate_shortfall(0.0, 0.0)
