"""IMU handling: the regular-grid stream (resampling, gaps, clock resets) and its feeding; no rclpy."""
