"""The pipelines every entry point shares (nodes, replay, evaluation): IMU to speeds, IMU and speeds to
odometry."""
