"""The handheld-IMU simulator with exact ground truth, and the gait statistics it is fitted to."""
