"""Start speed_node and ekf_node on a system ROS 2 Jazzy install.

    ros2 launch deep_speed_ins deep_speed_ins_launch.py [imu_topic:=/phone/imu] [model_path:=FILE]
        [speed_mode:=cnn|constant|none] [use_sim_time:=true] [publish_tf:=true]

Both nodes read the shared config/deep_speed_ins.yaml (window, rate, hop, gap, input) and their own
config/<node>.yaml, then the launch arguments. On the pip path (no ros2 launch) use
``deep-speed-ins run`` instead.
"""

from __future__ import annotations

from launch.actions import DeclareLaunchArgument
from launch.launch_description import LaunchDescription
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node
from launch_ros.parameter_descriptions import ParameterValue
from launch_ros.substitutions import FindPackageShare

PACKAGE = "deep_speed_ins"


def generate_launch_description() -> LaunchDescription:
    config = PathJoinSubstitution([FindPackageShare(PACKAGE), "config"])
    shared = PathJoinSubstitution([config, "deep_speed_ins.yaml"])
    use_sim_time = ParameterValue(LaunchConfiguration("use_sim_time"), value_type=bool)
    remaps = [
        ("imu", LaunchConfiguration("imu_topic")),
        ("accel", LaunchConfiguration("accel_topic")),
        ("gyro", LaunchConfiguration("gyro_topic")),
    ]
    common = {"use_sim_time": use_sim_time}
    speed_node = Node(
        package=PACKAGE,
        executable="speed_node",
        name="speed_node",
        output="screen",
        parameters=[
            shared,
            PathJoinSubstitution([config, "speed_node.yaml"]),
            common,
            {"model_path": ParameterValue(LaunchConfiguration("model_path"), value_type=str)},
        ],
        remappings=remaps,
    )
    ekf_node = Node(
        package=PACKAGE,
        executable="ekf_node",
        name="ekf_node",
        output="screen",
        parameters=[
            shared,
            PathJoinSubstitution([config, "ekf_node.yaml"]),
            common,
            {"speed_mode": ParameterValue(LaunchConfiguration("speed_mode"), value_type=str)},
            {"publish_tf": ParameterValue(LaunchConfiguration("publish_tf"), value_type=bool)},
        ],
        remappings=remaps,
    )

    return LaunchDescription(
        [
            DeclareLaunchArgument("imu_topic", default_value="imu", description="sensor_msgs/Imu input"),
            DeclareLaunchArgument(
                "accel_topic", default_value="accel", description="split accelerometer input"
            ),
            DeclareLaunchArgument("gyro_topic", default_value="gyro", description="split gyroscope input"),
            DeclareLaunchArgument("model_path", default_value="", description="speed model; empty: shipped"),
            DeclareLaunchArgument("speed_mode", default_value="cnn", description="cnn | constant | none"),
            DeclareLaunchArgument("use_sim_time", default_value="false", description="use /clock"),
            DeclareLaunchArgument("publish_tf", default_value="false", description="odom -> base_link TF"),
            speed_node,
            ekf_node,
        ]
    )
