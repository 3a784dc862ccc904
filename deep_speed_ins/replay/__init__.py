"""Offline bag replay: the nodes' pipelines driven from a bag, writing /speed and /odometry to a bag
(:mod:`~deep_speed_ins.replay.bag_replay`; options, topics and summary in their own modules)."""
