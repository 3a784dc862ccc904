"""The DDS floor of node_bench's odometry latency: a node that does nothing but relay (not a test).

``python -m deep_speed_ins.benchmarks.dds_relay`` subscribes to ``imu`` (``sensor_msgs/Imu``) and, in
the callback, publishes a ``nav_msgs/Odometry`` on ``odom`` carrying the IMU message's header stamp:
the same two DDS hops, rclpy executor (a ``SingleThreadedExecutor``, as the nodes spin), message
conversions and publish as ``ekf_node``'s path from an IMU message to its odometry, without the
filter. :mod:`deep_speed_ins.benchmarks.node_bench` times it with the same probe before it starts the
nodes (``dds_floor_odom_latency_*``), so the odometry latency can be read against what two rclpy hops
cost on the machine at hand. Stops on SIGINT / SIGTERM.
"""

from __future__ import annotations

from typing import Any

__all__ = ["main"]


def main() -> None:
    import rclpy  # noqa: PLC0415  (importing this module must not need ROS)
    from nav_msgs.msg import Odometry  # noqa: PLC0415
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor  # noqa: PLC0415
    from rclpy.utilities import try_shutdown  # noqa: PLC0415
    from sensor_msgs.msg import Imu  # noqa: PLC0415

    rclpy.init()
    node = rclpy.create_node("dds_relay")
    publisher = node.create_publisher(Odometry, "odom", 1000)

    def relay(msg: Any) -> None:
        out = Odometry()
        out.header.stamp = msg.header.stamp
        out.header.frame_id = "odom"
        out.child_frame_id = "base_link"
        publisher.publish(out)

    node.create_subscription(Imu, "imu", relay, 1000)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    try:
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        executor.shutdown(timeout_sec=1.0)
        node.destroy_node()  # type: ignore[no-untyped-call]
        try_shutdown()


if __name__ == "__main__":
    main()
