"""ament_python package definition (also installable with plain pip)."""

from __future__ import annotations

from glob import glob

from setuptools import find_packages, setup

PACKAGE = "deep_speed_ins"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*"]),
    package_data={PACKAGE: ["py.typed"]},
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/launch", glob("launch/*_launch.py")),
        (f"share/{PACKAGE}/config", glob("config/*.yaml")),
        (f"share/{PACKAGE}/models", glob("models/*")),
    ],
    # ROS 2 (rclpy and the message packages) is deliberately absent: it comes from the system
    # Jazzy install, or on the pip path from requirements/ros.txt.
    install_requires=[
        "numpy>=1.26",
        "PyYAML>=6",
        "rosbags>=0.10",
        "safetensors>=0.4",
        "threadpoolctl>=3.1",
        "torch>=2.2",
        "numba>=0.60",
        "matplotlib>=3.7",
        "tqdm>=4.60",
        "gtsam>=4.3",  # the batch smoother (evaluation); not imported by the nodes
    ],
    zip_safe=True,
    maintainer="deep_speed_ins maintainers",
    maintainer_email="maintainers@deep-speed-ins.invalid",
    description="CNN speed-constrained strapdown inertial odometry for handheld IMUs (ROS 2 Jazzy).",
    license="Apache-2.0",
    python_requires=">=3.10",
    entry_points={
        "console_scripts": [
            "speed_node = deep_speed_ins.nodes.speed_node:main",
            "ekf_node = deep_speed_ins.nodes.ekf_node:main",
            "deep-speed-ins = deep_speed_ins.cli:main",
        ],
    },
)
