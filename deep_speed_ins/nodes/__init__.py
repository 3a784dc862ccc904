"""ROS 2 shells over the core: ``speed_node`` (CNN speed) and ``ekf_node`` (strapdown EKF odometry).

Modules: :mod:`~deep_speed_ins.nodes.parameters` (ParameterDescriptors generated from the core's frozen
dataclass configs), :mod:`~deep_speed_ins.nodes.conversions` (messages <-> arrays and core records),
:mod:`~deep_speed_ins.nodes.imu_input` (IMU subscriptions feeding the stream core),
:mod:`~deep_speed_ins.nodes.diagnostics` (``/diagnostics`` helpers), and the two nodes. Nothing is
imported here, so ``import deep_speed_ins.nodes.ekf_node`` never loads torch.
"""

from __future__ import annotations

__all__: list[str] = []
