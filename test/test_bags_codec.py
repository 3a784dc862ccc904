"""The batch CDR codec (deep_speed_ins.bags.codec) pinned to rosbags' serialize_cdr / deserialize_cdr for
every message type it handles, both directions, its fast (uniform batch) and its message-by-message
paths; and the nodes' rclpy messages (deep_speed_ins.nodes.conversions) byte for byte the codec's."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from numpy.typing import NDArray
from test_replay_harness import zero_padding

from deep_speed_ins.bags import codec
from deep_speed_ins.bags.codec import (
    CODEC_MSGTYPES,
    decode_accel_batch,
    decode_fields_batch,
    decode_gyro_batch,
    decode_imu_batch,
    decode_odometry_batch,
    decode_pressure_batch,
    encode_imu_batch,
    encode_odometry_batch,
    encode_pressure_batch,
    encode_speed_batch,
    encode_vector_batch,
    fields_of_message,
)
from deep_speed_ins.bags.messages import (
    IMU_DOUBLES,
    MSGTYPE_ACCEL_STAMPED,
    MSGTYPE_FLUID_PRESSURE,
    MSGTYPE_IMU,
    MSGTYPE_ODOMETRY,
    MSGTYPE_SPEED,
    MSGTYPE_TWIST_STAMPED,
    MSGTYPE_VECTOR3_STAMPED,
    ODOM_DOUBLES,
    PRESSURE_DOUBLES,
    SPEED_DOUBLES,
    UNKNOWN_VARIANCE,
    VECTOR_DOUBLES,
    imu_message,
    odometry_message,
    speed_message,
    typestore,
)
from deep_speed_ins.errors import BagError
from deep_speed_ins.units import NS_PER_S

FloatArray = NDArray[np.float64]

VECTOR_TYPES = (MSGTYPE_ACCEL_STAMPED, MSGTYPE_VECTOR3_STAMPED, MSGTYPE_TWIST_STAMPED)
# Lengths 0..8 cover every alignment padding after the strings; 1000 a long one; non-ASCII too.
FRAME_IDS = ("", "a", "ab", "abc", "abcd", "abcde", "abcdef", "abcdefg", "abcdefgh", "x" * 1000, "phone/ä")
STAMPS = np.array([0, 1, NS_PER_S - 1, 1_700_000_000_123_456_789, (2**31 - 1) * NS_PER_S + NS_PER_S - 1])
SPECIALS = np.array([math.nan, math.inf, -math.inf, -0.0, 5e-324, 1.7976931348623157e308])


def _values(rng: np.random.Generator, n: int, width: int) -> FloatArray:
    """Random values with NaN, infinities, -0.0 and extremes mixed in."""
    out = rng.normal(size=(n, width))
    mask = rng.random((n, width)) < 0.15
    out[mask] = rng.choice(SPECIALS, size=int(mask.sum()))
    return out


def _same(a: Any, b: Any) -> bool:
    """Equal bit for bit (NaN equals NaN, -0.0 differs from 0.0)."""
    x, y = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    return x.shape == y.shape and x.tobytes() == y.tobytes()


def _xyz(v: Any) -> list[float]:
    return [v.x, v.y, v.z]


def _vector_message(msgtype: str, t_ns: int, values: FloatArray, frame_id: str) -> Any:
    """A split-IMU rosbags message built field by field, independently of the codec's layout."""
    ts = typestore().types
    sec, nanosec = divmod(int(t_ns), NS_PER_S)
    header = ts["std_msgs/msg/Header"](
        stamp=ts["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec), frame_id=frame_id
    )
    vec = ts["geometry_msgs/msg/Vector3"]
    if msgtype == MSGTYPE_VECTOR3_STAMPED:
        return ts[msgtype](header=header, vector=vec(*values[0:3]))
    if msgtype == MSGTYPE_ACCEL_STAMPED:
        inner = ts["geometry_msgs/msg/Accel"](linear=vec(*values[0:3]), angular=vec(*values[3:6]))
        return ts[msgtype](header=header, accel=inner)
    inner = ts["geometry_msgs/msg/Twist"](linear=vec(*values[0:3]), angular=vec(*values[3:6]))
    return ts[msgtype](header=header, twist=inner)


def _deserialize(raw: bytes, msgtype: str) -> Any:
    return typestore().deserialize_cdr(raw, msgtype)


def _serialized(msgs: list[Any], msgtype: str, *, little_endian: bool = True) -> list[bytes]:
    store = typestore()
    return [bytes(store.serialize_cdr(m, msgtype, little_endian=little_endian)) for m in msgs]


# --------------------------------------------------------------------------------------------------
# The layout: the codec's field counts are the type store's definitions.


@pytest.mark.parametrize("msgtype", CODEC_MSGTYPES)
def test_field_counts_are_the_message_definitions(msgtype: str) -> None:
    expected = {
        MSGTYPE_IMU: IMU_DOUBLES,
        MSGTYPE_ODOMETRY: ODOM_DOUBLES,
        MSGTYPE_SPEED: SPEED_DOUBLES,
        MSGTYPE_FLUID_PRESSURE: PRESSURE_DOUBLES,
    }
    expected.update(VECTOR_DOUBLES)
    msg = _deserialize(_one_zero_message(msgtype), msgtype)
    assert fields_of_message(msg, msgtype).shape == (expected[msgtype],)
    assert set(CODEC_MSGTYPES) == {
        MSGTYPE_IMU,
        MSGTYPE_ODOMETRY,
        MSGTYPE_SPEED,
        MSGTYPE_FLUID_PRESSURE,
        *VECTOR_TYPES,
    }


def _one_zero_message(msgtype: str) -> bytes:
    """One message of ``msgtype`` from the codec (all zeros)."""
    t = np.array([5], dtype=np.int64)
    z = np.zeros((1, 3))
    if msgtype == MSGTYPE_IMU:
        return bytes(encode_imu_batch(t, z, z)[0])
    if msgtype == MSGTYPE_ODOMETRY:
        return bytes(encode_odometry_batch(t, z, np.array([[1.0, 0, 0, 0]]), z, z)[0])
    if msgtype == MSGTYPE_SPEED:
        return bytes(encode_speed_batch(t, np.zeros(1), np.zeros(1))[0])
    if msgtype == MSGTYPE_FLUID_PRESSURE:
        return bytes(encode_pressure_batch(t, np.zeros(1))[0])
    return bytes(encode_vector_batch(msgtype, t, z)[0])


# --------------------------------------------------------------------------------------------------
# Encoding: the codec's bytes are rosbags' serialize_cdr of the same message.


@pytest.mark.parametrize("frame_id", FRAME_IDS)
def test_imu_encoding_is_rosbags_serialization(frame_id: str) -> None:
    rng = np.random.default_rng(1)
    n = STAMPS.shape[0]
    gyro, accel = _values(rng, n, 3), _values(rng, n, 3)
    gyro_var, accel_var = np.abs(rng.normal(size=(n, 3))), np.abs(rng.normal(size=3))
    raws = encode_imu_batch(
        STAMPS, gyro, accel, frame_id=frame_id, gyro_variance=gyro_var, accel_variance=accel_var
    )
    msgs = [
        imu_message(
            int(STAMPS[i]),
            gyro[i],
            accel[i],
            frame_id=frame_id,
            gyro_covariance=np.diag(gyro_var[i]),
            accel_covariance=np.diag(accel_var),
        )
        for i in range(n)
    ]
    assert [bytes(r) for r in raws] == _serialized(msgs, MSGTYPE_IMU)
    back = [_deserialize(bytes(r), MSGTYPE_IMU) for r in raws]
    assert all(_same(_xyz(m.angular_velocity), gyro[i]) for i, m in enumerate(back))
    assert all(_same(_xyz(m.linear_acceleration), accel[i]) for i, m in enumerate(back))
    assert all(_same(m.angular_velocity_covariance[[0, 4, 8]], gyro_var[i]) for i, m in enumerate(back))
    # No orientation: identity quaternion, orientation_covariance[0] = -1 (REP-145).
    assert all((m.orientation.w, m.orientation_covariance[0]) == (1.0, UNKNOWN_VARIANCE) for m in back)
    q = rng.normal(size=(n, 4))
    with_q = encode_imu_batch(STAMPS, gyro, accel, frame_id=frame_id, orientation_wxyz=q)
    msgs = [
        imu_message(int(STAMPS[i]), gyro[i], accel[i], frame_id=frame_id, orientation_wxyz=q[i])
        for i in range(n)
    ]
    assert [bytes(r) for r in with_q] == _serialized(msgs, MSGTYPE_IMU)
    o = _deserialize(bytes(with_q[0]), MSGTYPE_IMU).orientation
    assert _same([o.w, o.x, o.y, o.z], q[0])


@pytest.mark.parametrize(
    ("frame_id", "child"), [("odom", "base_link"), ("", ""), ("map", "x" * 1000), ("abc", "a")]
)
def test_odometry_encoding_is_rosbags_serialization(frame_id: str, child: str) -> None:
    rng = np.random.default_rng(2)
    n = STAMPS.shape[0]
    p, q, v, w = _values(rng, n, 3), _values(rng, n, 4), _values(rng, n, 3), _values(rng, n, 3)
    pose_cov, twist_cov = _values(rng, n, 36).reshape(n, 6, 6), _values(rng, 1, 36).reshape(6, 6)
    raws = encode_odometry_batch(
        STAMPS,
        p,
        q,
        v,
        w,
        pose_covariance=pose_cov,
        twist_covariance=twist_cov,
        frame_id=frame_id,
        child_frame_id=child,
    )
    msgs = [
        odometry_message(
            int(STAMPS[i]),
            p[i],
            q[i],
            v[i],
            w[i],
            pose_covariance=pose_cov[i],
            twist_covariance=twist_cov,
            frame_id=frame_id,
            child_frame_id=child,
        )
        for i in range(n)
    ]
    assert [bytes(r) for r in raws] == _serialized(msgs, MSGTYPE_ODOMETRY)
    for i, raw in enumerate(raws):
        m = _deserialize(bytes(raw), MSGTYPE_ODOMETRY)
        pose, twist = m.pose.pose, m.twist.twist
        assert (m.header.frame_id, m.child_frame_id) == (frame_id, child)
        assert _same(_xyz(pose.position), p[i])
        assert _same([pose.orientation.w, pose.orientation.x, pose.orientation.y, pose.orientation.z], q[i])
        assert _same(_xyz(twist.linear), v[i])
        assert _same(_xyz(twist.angular), w[i])
        assert _same(m.pose.covariance, pose_cov[i].reshape(36))  # row-major
        assert _same(m.twist.covariance, twist_cov.reshape(36))


@pytest.mark.parametrize("frame_id", FRAME_IDS)
def test_speed_encoding_is_rosbags_serialization(frame_id: str) -> None:
    rng = np.random.default_rng(3)
    n = STAMPS.shape[0]
    cols = _values(rng, 6, n)
    raws = encode_speed_batch(
        STAMPS,
        cols[0],
        cols[1],
        frame_id=frame_id,
        horizontal=(cols[2], cols[3]),
        vertical=(cols[4], cols[5]),
    )
    msgs = [
        speed_message(
            int(STAMPS[i]),
            cols[0, i],
            cols[1, i],
            frame_id=frame_id,
            horizontal=(cols[2, i], cols[3, i]),
            vertical=(cols[4, i], cols[5, i]),
        )
        for i in range(n)
    ]
    assert [bytes(r) for r in raws] == _serialized(msgs, MSGTYPE_SPEED)
    for i, raw in enumerate(raws):
        m = _deserialize(bytes(raw), MSGTYPE_SPEED)
        lin, cov = m.twist.twist.linear, m.twist.covariance
        assert _same([lin.x, lin.y, lin.z], cols[[0, 2, 4], i])
        assert _same(cov[[0, 7, 14]], cols[[1, 3, 5], i])
        others = np.delete(cov, [0, 7, 14])
        assert _same(others, np.zeros(33))
        assert _same(_xyz(m.twist.twist.angular), np.zeros(3))
    # A component not provided: NaN with variance -1.
    bare = encode_speed_batch(STAMPS[:1], np.array([1.0]), np.array([0.1]), frame_id=frame_id)
    assert (
        bytes(bare[0])
        == _serialized([speed_message(int(STAMPS[0]), 1.0, 0.1, frame_id=frame_id)], MSGTYPE_SPEED)[0]
    )
    m = _deserialize(bytes(bare[0]), MSGTYPE_SPEED)
    assert math.isnan(m.twist.twist.linear.y)
    assert math.isnan(m.twist.twist.linear.z)
    assert (m.twist.covariance[7], m.twist.covariance[14]) == (UNKNOWN_VARIANCE, UNKNOWN_VARIANCE)


@pytest.mark.parametrize("msgtype", VECTOR_TYPES)
@pytest.mark.parametrize("frame_id", FRAME_IDS)
def test_vector_encoding_is_rosbags_serialization(msgtype: str, frame_id: str) -> None:
    rng = np.random.default_rng(4)
    n = STAMPS.shape[0]
    vectors = _values(rng, n, 3)
    raws = encode_vector_batch(msgtype, STAMPS, vectors, frame_id=frame_id)
    # The vector sits in accel.linear, twist.angular or vector; the other half is zero.
    full = np.zeros((n, 6))
    full[:, 3:6] = vectors if msgtype == MSGTYPE_TWIST_STAMPED else 0.0
    full[:, 0:3] = 0.0 if msgtype == MSGTYPE_TWIST_STAMPED else vectors
    msgs = [_vector_message(msgtype, int(STAMPS[i]), full[i], frame_id) for i in range(n)]
    assert [bytes(r) for r in raws] == _serialized(msgs, msgtype)


def _pressure_message(t_ns: int, pressure_pa: float, variance: float, frame_id: str) -> Any:
    """A ``sensor_msgs/FluidPressure`` rosbags message built field by field."""
    ts = typestore().types
    sec, nanosec = divmod(int(t_ns), NS_PER_S)
    header = ts["std_msgs/msg/Header"](
        stamp=ts["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec), frame_id=frame_id
    )
    return ts[MSGTYPE_FLUID_PRESSURE](header=header, fluid_pressure=pressure_pa, variance=variance)


@pytest.mark.parametrize("frame_id", FRAME_IDS)
def test_pressure_encoding_is_rosbags_serialization(frame_id: str) -> None:
    rng = np.random.default_rng(9)
    pa = _values(rng, STAMPS.shape[0], 1)[:, 0]
    raws = encode_pressure_batch(STAMPS, pa, variance_pa2=0.25, frame_id=frame_id)
    msgs = [_pressure_message(int(t), float(p), 0.25, frame_id) for t, p in zip(STAMPS, pa, strict=True)]
    assert [bytes(r) for r in raws] == _serialized(msgs, MSGTYPE_FLUID_PRESSURE)
    with pytest.raises(BagError, match="pressures for"):
        encode_pressure_batch(STAMPS, pa[:-1])


def test_encoders_refuse_what_cdr_cannot_hold() -> None:
    z = np.zeros((1, 3))
    with pytest.raises(BagError, match="below 2"):
        encode_imu_batch(np.array([2**31 * NS_PER_S]), z, z)
    with pytest.raises(BagError, match="non-negative"):
        encode_vector_batch(MSGTYPE_VECTOR3_STAMPED, np.array([-1]), z)
    with pytest.raises(BagError, match="is not one of"):
        encode_vector_batch(MSGTYPE_IMU, np.array([1]), z)


# --------------------------------------------------------------------------------------------------
# Decoding: the codec reads what rosbags' serialize_cdr writes, fast and message by message alike.


def _messages(msgtype: str, rng: np.random.Generator, frame_ids: list[str]) -> list[Any]:
    """Random rosbags messages of ``msgtype`` (NaN and extremes included), one per frame id."""
    n = len(frame_ids)
    t = rng.integers(0, 2**31 * NS_PER_S, size=n)
    if msgtype == MSGTYPE_IMU:
        g, a, q = _values(rng, n, 3), _values(rng, n, 3), _values(rng, n, 4)
        cov = _values(rng, n, 9)
        return [
            imu_message(int(t[i]), g[i], a[i], frame_id=f, orientation_wxyz=q[i], gyro_covariance=cov[i])
            for i, f in enumerate(frame_ids)
        ]
    if msgtype == MSGTYPE_ODOMETRY:
        p, q, v, w, c = (_values(rng, n, k) for k in (3, 4, 3, 3, 36))
        return [
            odometry_message(
                int(t[i]), p[i], q[i], v[i], w[i], pose_covariance=c[i], frame_id=f, child_frame_id=f[::-1]
            )
            for i, f in enumerate(frame_ids)
        ]
    if msgtype == MSGTYPE_SPEED:
        s = _values(rng, n, 6)
        return [
            speed_message(int(t[i]), s[i, 0], s[i, 1], frame_id=f, horizontal=(s[i, 2], s[i, 3]))
            for i, f in enumerate(frame_ids)
        ]
    if msgtype == MSGTYPE_FLUID_PRESSURE:
        pv = _values(rng, n, 2)
        return [_pressure_message(int(t[i]), pv[i, 0], pv[i, 1], f) for i, f in enumerate(frame_ids)]
    values = _values(rng, n, 6)
    return [_vector_message(msgtype, int(t[i]), values[i], f) for i, f in enumerate(frame_ids)]


def _fast_path_takes(raws: list[bytes], msgtype: str) -> bool:
    """Whether the vectorised decode takes the batch (else rosbags decodes it message by message)."""
    strings, doubles = codec._STRINGS_AND_DOUBLES[msgtype]
    return codec._decode_uniform_rows(raws, strings, doubles) is not None


def _check_decoded(msgtype: str, msgs: list[Any], raws: list[bytes]) -> None:
    """Every decoder of ``msgtype`` gives what the rosbags messages hold, read field by field."""
    stamps = [m.header.stamp.sec * NS_PER_S + m.header.stamp.nanosec for m in msgs]
    fields = decode_fields_batch(raws, msgtype)
    assert fields.undecodable == 0
    assert fields.t_ns.tolist() == stamps
    assert fields.frame_id == msgs[0].header.frame_id
    assert _same(fields.values, [fields_of_message(m, msgtype) for m in msgs])
    if msgtype == MSGTYPE_IMU:
        imu = decode_imu_batch(raws)
        want = [_xyz(m.angular_velocity) + _xyz(m.linear_acceleration) for m in msgs]
        assert imu.t_ns.tolist() == stamps
        assert _same(imu.values, want)
    elif msgtype == MSGTYPE_ODOMETRY:
        t, p, q = decode_odometry_batch(raws)
        o = [m.pose.pose.orientation for m in msgs]
        assert t.tolist() == stamps
        assert _same(p, [_xyz(m.pose.pose.position) for m in msgs])
        assert _same(q, [[x.w, x.x, x.y, x.z] for x in o])
    elif msgtype == MSGTYPE_SPEED:
        values = fields.values
        assert _same(values[:, 0:3], [_xyz(m.twist.twist.linear) for m in msgs])
        assert _same(values[:, 6:], [m.twist.covariance for m in msgs])
    elif msgtype == MSGTYPE_FLUID_PRESSURE:
        pressure = decode_pressure_batch(raws)
        assert pressure.t_ns.tolist() == stamps
        assert _same(pressure.values, [[m.fluid_pressure] for m in msgs])
    else:
        if msgtype != MSGTYPE_TWIST_STAMPED:
            accel = decode_accel_batch(raws, msgtype)
            vec = [_xyz(m.vector if msgtype == MSGTYPE_VECTOR3_STAMPED else m.accel.linear) for m in msgs]
            assert accel.t_ns.tolist() == stamps
            assert _same(accel.values, vec)
        if msgtype != MSGTYPE_ACCEL_STAMPED:
            gyro = decode_gyro_batch(raws, msgtype)
            vec = [_xyz(m.vector if msgtype == MSGTYPE_VECTOR3_STAMPED else m.twist.angular) for m in msgs]
            assert gyro.t_ns.tolist() == stamps
            assert _same(gyro.values, vec)


@pytest.mark.parametrize("msgtype", CODEC_MSGTYPES)
def test_uniform_batches_decode_as_rosbags_reads_them(msgtype: str) -> None:
    rng = np.random.default_rng(5)
    for frame_id in FRAME_IDS:
        msgs = _messages(msgtype, rng, [frame_id] * 7)
        raws = _serialized(msgs, msgtype)
        assert _fast_path_takes(raws, msgtype)
        _check_decoded(msgtype, msgs, raws)
        matrix = np.frombuffer(b"".join(raws), dtype=np.uint8).reshape(len(raws), -1)
        assert _same(decode_fields_batch(matrix, msgtype).values, decode_fields_batch(raws, msgtype).values)


@pytest.mark.parametrize("msgtype", CODEC_MSGTYPES)
def test_mixed_and_big_endian_batches_decode_message_by_message(msgtype: str) -> None:
    """Varying frame ids (no common layout) and big-endian CDR take rosbags' path, with the same result."""
    rng = np.random.default_rng(6)
    msgs = _messages(msgtype, rng, list(FRAME_IDS))
    mixed = _serialized(msgs, msgtype)
    assert not _fast_path_takes(mixed, msgtype)
    _check_decoded(msgtype, msgs, mixed)
    same_frame = _messages(msgtype, rng, ["imu"] * 5)
    big_endian = _serialized(same_frame, msgtype, little_endian=False)
    assert not _fast_path_takes(big_endian, msgtype)
    _check_decoded(msgtype, same_frame, big_endian)


@pytest.mark.parametrize("msgtype", CODEC_MSGTYPES)
def test_malformed_messages_are_dropped_and_counted(msgtype: str) -> None:
    rng = np.random.default_rng(7)
    msgs = _messages(msgtype, rng, ["imu"] * 4)
    raws = _serialized(msgs, msgtype)
    damaged = [raws[0], raws[1][:-5], b"", raws[2], b"\x00\x01\x00\x00" + b"\xff" * 12, raws[3]]
    decoded = decode_fields_batch(damaged, msgtype)
    assert decoded.offered == 6
    assert decoded.undecodable == 3
    assert decoded.rows.tolist() == [0, 3, 5]
    assert _same(decoded.values, [fields_of_message(msgs[i], msgtype) for i in (0, 2, 3)])
    empty = decode_fields_batch([], msgtype)
    assert (empty.offered, empty.values.shape[0], empty.frame_id) == (0, 0, "")


def test_split_decoders_refuse_a_type_without_that_sensor() -> None:
    raws = [bytes(encode_vector_batch(MSGTYPE_TWIST_STAMPED, np.array([1]), np.zeros((1, 3)))[0])]
    with pytest.raises(BagError, match="cannot read a accelerometer"):
        decode_accel_batch(raws, MSGTYPE_TWIST_STAMPED)
    with pytest.raises(BagError, match="cannot read a gyroscope"):
        decode_gyro_batch(raws, MSGTYPE_ACCEL_STAMPED)


# --------------------------------------------------------------------------------------------------
# The nodes' messages (rclpy) are the codec's, byte for byte.


def test_odometry_of_ekf_node_is_byte_for_byte_the_codecs() -> None:
    from rclpy.serialization import serialize_message

    from deep_speed_ins.ekf.records import OdometryEstimate
    from deep_speed_ins.nodes.conversions import estimate_to_odometry

    rng = np.random.default_rng(8)
    a, b = rng.standard_normal((6, 6)), rng.standard_normal((6, 6))
    est = OdometryEstimate(
        t_ns=1_700_000_000_123_456_789,
        position_m=rng.normal(size=3),
        orientation_wxyz=rng.normal(size=4),
        velocity_nav_mps=rng.normal(size=3),
        velocity_body_mps=rng.normal(size=3),
        angular_rate_body_rad_s=rng.normal(size=3),
        pose_covariance=a @ a.T,
        twist_covariance=b @ b.T,
    )
    raw = encode_odometry_batch(
        np.array([est.t_ns]),
        est.position_m[None],
        est.orientation_wxyz[None],
        est.velocity_body_mps[None],
        est.angular_rate_body_rad_s[None],
        pose_covariance=est.pose_covariance,
        twist_covariance=est.twist_covariance,
        frame_id="odom",
        child_frame_id="base_link",
    )[0]
    assert zero_padding(serialize_message(estimate_to_odometry(est, "odom", "base_link")), 2) == bytes(raw)
