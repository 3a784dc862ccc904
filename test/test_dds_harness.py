"""The loopback-only DDS harness: a real Imu publisher and subscriber in two processes.

Proves that (a) the test process sits in a private network namespace with only ``lo`` and
LOCALHOST discovery on a per-run domain, and (b) DDS works there across processes.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import pytest
from conftest import network_interfaces

PUBLISHER = textwrap.dedent(
    """
    import sys, time
    import rclpy
    from rclpy.node import Node
    from sensor_msgs.msg import Imu
    rclpy.init()
    node = Node("harness_publisher")
    pub = node.create_publisher(Imu, "harness_imu", 10)
    deadline = time.monotonic() + 20.0
    k = 0
    while time.monotonic() < deadline and pub.get_subscription_count() == 0:
        rclpy.spin_once(node, timeout_sec=0.05)
    for k in range(50):
        msg = Imu()
        msg.header.stamp.sec = 1000 + k
        msg.header.frame_id = "imu_link"
        msg.linear_acceleration.z = 9.81
        msg.angular_velocity.x = 0.001 * k
        pub.publish(msg)
        rclpy.spin_once(node, timeout_sec=0.02)
    time.sleep(1.0)
    node.destroy_node()
    rclpy.try_shutdown()
    """
)

SUBSCRIBER = textwrap.dedent(
    """
    import sys, time
    import rclpy
    from rclpy.node import Node
    from sensor_msgs.msg import Imu
    rclpy.init()
    node = Node("harness_subscriber")
    stamps = []
    node.create_subscription(Imu, "harness_imu", lambda m: stamps.append(
        (m.header.stamp.sec, m.header.frame_id, m.linear_acceleration.z)), 10)
    deadline = time.monotonic() + 25.0
    while time.monotonic() < deadline and len(stamps) < 50:
        rclpy.spin_once(node, timeout_sec=0.05)
    for s in stamps:
        print(*s)
    node.destroy_node()
    rclpy.try_shutdown()
    """
)


def test_namespace_is_loopback_only() -> None:
    """Runs everywhere: tells whether DDS isolation is in effect (the dds tests depend on it)."""
    if os.environ.get("DEEP_SPEED_INS_NETNS") != "1":
        pytest.skip("not inside scripts/loopback_ns.sh")
    assert network_interfaces() == ["lo"]
    assert os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
    assert 1 <= int(os.environ["ROS_DOMAIN_ID"]) <= 100


@pytest.mark.dds
def test_imu_round_trip_between_two_processes() -> None:
    sub = subprocess.Popen(
        [sys.executable, "-c", SUBSCRIBER], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    pub = subprocess.Popen([sys.executable, "-c", PUBLISHER], stderr=subprocess.PIPE, text=True)
    try:
        out, err = sub.communicate(timeout=40)
        pub.wait(timeout=30)
    finally:
        for proc in (sub, pub):
            if proc.poll() is None:
                proc.kill()
    assert sub.returncode == 0, err
    assert pub.returncode == 0
    rows = [line.split() for line in out.splitlines() if line.strip()]
    assert len(rows) == 50
    assert [int(r[0]) for r in rows] == list(range(1000, 1050))
    assert all(r[1] == "imu_link" and abs(float(r[2]) - 9.81) < 1e-12 for r in rows)
