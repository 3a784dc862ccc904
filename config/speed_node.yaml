# speed_node: the CNN speed estimator (window, rate and input are in deep_speed_ins.yaml).
speed_node:
  ros__parameters:
    model_path: ""            # empty: the shipped models/speed_cnn_default.safetensors
    num_threads: 1            # BLAS threads of the network's matrix products
    use_barometer: true       # with a model carrying a barometer correction: subscribe pressure (FluidPressure)
    max_pending_windows: 8    # inference backlog kept; older windows are dropped and counted
