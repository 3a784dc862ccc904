"""deep_speed_ins: CNN speed-constrained strapdown inertial odometry for handheld IMUs (ROS 2 Jazzy).

The core (IMU stream, simulator, EKF, smoother, speed model, metrics) is plain numpy (torch only trains
the speed network) and never imports rclpy; the nodes and the bag tools are thin shells over it.
"""

from __future__ import annotations

__all__ = ["__version__"]

__version__ = "0.1.0"
