# ekf_node: the strapdown error-state EKF (window, rate and input are in deep_speed_ins.yaml).
# Every EkfConfig field is a parameter (see `ros2 param describe /ekf_node <name>`); the usual ones:
ekf_node:
  ros__parameters:
    speed_mode: cnn               # cnn (speed topic) | constant (pseudo-speed) | none (pure INS)
    constant_speed_mps: 0.75      # pseudo-speed of speed_mode constant and of the cnn fallback
    constant_speed_sigma_mps: 0.5
    speed_timeout_s: 2.0          # cnn: no speed for this long (IMU time) -> constant fallback
    odom_frame_id: odom
    base_frame_id: base_link
    publish_rate_hz: 0.0          # 0: one odom per IMU grid sample
    publish_tf: false             # odom -> base_link on /tf (needs tf2_ros)
    initial_yaw_rad: 0.0
