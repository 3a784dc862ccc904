"""Offline bag replay: the nodes' pipelines driven from a bag, writing /speed and /odometry to a bag."""
