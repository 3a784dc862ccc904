"""The pipelines every entry point shares (nodes, replay, evaluation), no rclpy, no torch:
:mod:`~deep_speed_ins.pipeline.speed` (IMU to speeds), :mod:`~deep_speed_ins.pipeline.odometry` (IMU and
speeds to odometry), their IMU input (:mod:`~deep_speed_ins.pipeline.input`) and the configuration they
derive (:mod:`~deep_speed_ins.pipeline.config`)."""
