"""The common phone-bridge mistakes get a clear answer from the nodes (issue #15).

* an accelerometer in g with ``accel_units`` left at ``mps2``: both nodes' IMU-input diagnostics are
  ERROR with the parameter to set, ``ekf_node`` says why it does not initialise, ``speed_node`` publishes
  no speed from that input (WARN, counted) and each node logs the finding once;
* a split topic published with another message type: ERROR naming the type and the parameter;
* the ``Imu`` published on another topic: the WARN names the remap;
* every node logs one start-up line with input mode, topics, message types, units and rates.

Real node processes over loopback DDS (split topics at 100 Hz on the system clock), and the pure hint
functions without DDS.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
from geometry_msgs.msg import AccelStamped, TwistStamped, Vector3Stamped
from sensor_msgs.msg import Imu
from test_nodes_harness import (
    NodeProcess,
    RosTester,
    accel_msg,
    gyro_msg,
    imu_msg,
    node_command,
    wait_until,
)

from deep_speed_ins.nodes.imu_input import TopicExpectation, topic_type_hints, topics_elsewhere_hints

EKF_NODE = "deep_speed_ins.nodes.ekf_node"
SPEED_NODE = "deep_speed_ins.nodes.speed_node"
PERIOD_NS = 10_000_000
G = 9.80665
SPLIT = {"input_mode": "split", "diagnostics_period_s": 0.25}

ACCEL = TopicExpectation(
    "accel",
    "/accel",
    "geometry_msgs/msg/AccelStamped",
    "accel_msg_type",
    {
        "geometry_msgs/msg/AccelStamped": "accel_stamped",
        "geometry_msgs/msg/Vector3Stamped": "vector3_stamped",
    },
)
IMU = TopicExpectation("imu", "/imu", "sensor_msgs/msg/Imu", None, {})


def test_the_hints_name_the_type_and_the_setting() -> None:
    graph = [("/accel", ["geometry_msgs/msg/Vector3Stamped"]), ("/phone/imu", ["sensor_msgs/msg/Imu"])]
    expected = (
        "topic /accel carries geometry_msgs/msg/Vector3Stamped, not geometry_msgs/msg/AccelStamped: "
        "set accel_msg_type:=vector3_stamped"
    )
    assert topic_type_hints([ACCEL], graph) == [expected]
    odd = [("/accel", ["sensor_msgs/msg/Imu"])]
    assert "no setting reads that type" in topic_type_hints([ACCEL], odd)[0]
    assert topic_type_hints([ACCEL], [("/accel", ["geometry_msgs/msg/AccelStamped"])]) == []
    assert topic_type_hints([ACCEL, IMU], []) == []  # nothing published yet: no hint
    assert topics_elsewhere_hints([IMU], graph) == [
        "sensor_msgs/msg/Imu is published on /phone/imu: remap imu:=/phone/imu"
    ]
    assert topics_elsewhere_hints([IMU], [("/imu", ["sensor_msgs/msg/Imu"])]) == []


def _stream_still(
    pub_accel: object, pub_gyro: object, seconds: float, accel_scale: float, accel_type: object
) -> None:
    """Split still-standing IMU at 100 Hz on the system clock (accelerometer times ``accel_scale``)."""
    rng = np.random.default_rng(1)
    stamp = (time.time_ns() // PERIOD_NS + 1) * PERIOD_NS
    end = stamp + round(seconds * 1e9)
    while stamp < end:
        wait_ns = stamp - time.time_ns()
        if wait_ns > 0:
            time.sleep(wait_ns / 1e9)
        accel = (np.array([0.3, -0.2, G]) + rng.normal(0.0, 0.02, 3)) * accel_scale
        pub_accel.publish(accel_msg(stamp, accel.tolist(), accel_type))  # type: ignore[attr-defined]
        pub_gyro.publish(gyro_msg(stamp, rng.normal(0.0, 1e-3, 3).tolist(), TwistStamped))  # type: ignore[attr-defined]
        stamp += PERIOD_NS


@pytest.mark.dds
def test_an_accelerometer_in_g_is_named_by_both_nodes_and_gives_no_speed(tmp_path: Path) -> None:
    ekf = NodeProcess(node_command(EKF_NODE, {**SPLIT, "speed_mode": "cnn"}), tmp_path / "ekf.log")
    speed = NodeProcess(node_command(SPEED_NODE, SPLIT), tmp_path / "speed.log")
    tester = RosTester("units_tester")
    try:
        pub_accel = tester.publisher(AccelStamped, "/accel")
        pub_gyro = tester.publisher(TwistStamped, "/gyro")

        def ready() -> bool:
            subscribed = pub_accel.get_subscription_count() >= 2 and pub_gyro.get_subscription_count() >= 2
            return bool(subscribed) or not (ekf.running and speed.running)

        assert wait_until(ready, 90.0), ekf.log() + speed.log()
        _stream_still(pub_accel, pub_gyro, 5.0, 1.0 / G, AccelStamped)
        hint = "the input is in g; set accel_units:=g"
        for name in ("/ekf_node: IMU input", "/speed_node: IMU input"):
            status = tester.wait_status(name, lambda s: hint in s.message, 5.0)
            assert status is not None, [s.message for s in tester.statuses(name)[-3:]]
            assert status.level == 2
            assert 0.9 < status.number("accel_magnitude_mps2") < 1.1
            assert status.values["accel_units"] == "mps2"
        filt = tester.latest_status("/ekf_node: filter")
        assert filt is not None
        assert filt.level == 2
        assert filt.message.startswith("not initialised: accelerometer reads ~1.0")
        assert filt.values["initialized"] == "false"
        inference = tester.statuses("/speed_node: speed inference")
        assert any(s.level == 1 and "window(s) not used" in s.message for s in inference), [
            s.message for s in inference[-4:]
        ]
        last = inference[-1]
        assert last.number("speeds_published") == 0
        assert last.number("windows_refused_gravity") >= 4  # 5 s: windows end at 2, 2.5, ... s
    finally:
        tester.close()
        ekf.stop()
        speed.stop()
    for log, node in ((ekf.log(), "ekf"), (speed.log(), "speed")):
        assert log.count(hint) == 1, log  # logged once, not every period
        assert (
            "input split: /accel (geometry_msgs/msg/AccelStamped), /gyro (geometry_msgs/msg/TwistStamped); "
            in log
        ), node
        assert "accel_units mps2, gyro_units rad_s; grid 100 Hz, window 2 s every 0.5 s" in log, node
    assert "speed_mode cnn from /speed; odom odom -> base_link on /odom at every grid sample" in ekf.log()
    assert "model " in speed.log()


@pytest.mark.dds
def test_a_wrong_message_type_and_a_wrong_topic_name_are_named(tmp_path: Path) -> None:
    split = NodeProcess(
        node_command(EKF_NODE, {**SPLIT, "speed_mode": "none"}, name="ekf_split"), tmp_path / "split.log"
    )
    imu = NodeProcess(
        node_command(EKF_NODE, {"speed_mode": "none", "diagnostics_period_s": 0.25}, name="ekf_imu"),
        tmp_path / "imu.log",
    )
    tester = RosTester("types_tester")
    try:
        pub_accel = tester.publisher(Vector3Stamped, "/accel")  # the node expects AccelStamped
        pub_gyro = tester.publisher(TwistStamped, "/gyro")
        pub_imu = tester.publisher(Imu, "/phone/imu")  # the node listens on /imu
        assert wait_until(lambda: pub_gyro.get_subscription_count() >= 1 or not split.running, 90.0), (
            split.log()
        )
        assert wait_until(
            lambda: tester.latest_status("/ekf_imu: IMU input") is not None or not imu.running, 90.0
        )
        t0 = time.time_ns()
        pub_imu.publish(imu_msg(t0, (0.0, 0.0, 0.0), (0.0, 0.0, G)))
        _stream_still(pub_accel, pub_gyro, 1.5, 1.0, Vector3Stamped)
        wrong_type = (
            "topic /accel carries geometry_msgs/msg/Vector3Stamped, not geometry_msgs/msg/AccelStamped: "
            "set accel_msg_type:=vector3_stamped"
        )
        status = tester.wait_status("/ekf_split: IMU input", lambda s: wrong_type in s.message, 5.0)
        assert status is not None, [s.message for s in tester.statuses("/ekf_split: IMU input")[-3:]]
        assert status.level == 2
        remap = "sensor_msgs/msg/Imu is published on /phone/imu: remap imu:=/phone/imu"
        status = tester.wait_status("/ekf_imu: IMU input", lambda s: remap in s.message, 5.0)
        assert status is not None, [s.message for s in tester.statuses("/ekf_imu: IMU input")[-3:]]
        assert status.level == 1
        assert status.message.startswith("no IMU input yet on /imu; ")
    finally:
        tester.close()
        split.stop()
        imu.stop()
    assert split.log().count(wrong_type) == 1, split.log()
