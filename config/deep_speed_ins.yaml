# Parameters shared by speed_node and ekf_node. Both nodes read the window length, rate and hop
# from here, so they agree on every window boundary; speed_node refuses a model whose window or
# rate differs.
/**:
  ros__parameters:
    rate_hz: 100.0
    window_s: 2.0
    hop_s: 0.5
    max_gap_s: 0.1
