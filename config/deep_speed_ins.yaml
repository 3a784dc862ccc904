# Parameters shared by speed_node and ekf_node. Both nodes read the window length, rate and hop
# from here, so they agree on every window boundary; speed_node refuses a model whose window or
# rate differs.
/**:
  ros__parameters:
    rate_hz: 100.0
    window_s: 2.0
    hop_s: 0.5
    max_gap_s: 0.1
    # The IMU input, the same for both nodes.
    input_mode: imu                 # imu: sensor_msgs/Imu on 'imu'; split: 'accel' + 'gyro' topics
    accel_msg_type: accel_stamped   # split 'accel': accel_stamped | vector3_stamped
    gyro_msg_type: twist_stamped    # split 'gyro': twist_stamped | vector3_stamped
    accel_units: mps2               # mps2 | g (the nodes say which one the data looks like)
    gyro_units: rad_s               # rad_s (REP 103) | deg_s
    device_to_body_rpy_rad: [0.0, 0.0, 0.0]  # fixed device-to-body rotation (roll, pitch, yaw)
    imu_queue_depth: 2000           # IMU subscription depth (20 s at 100 Hz); overflow is counted in imu_missing
    # Sensor clip levels: a reading with a component at or beyond one is dropped like a missing
    # sample and counted (rejected_saturated). Defaults just below +-16 g and +-2000 deg/s.
    accel_saturation_mps2: 156.0
    gyro_saturation_rad_s: 34.8
