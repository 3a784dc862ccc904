"""Bags: message layouts shared with the nodes, the rosbag2 reader and writer, ROS 1 reading, salvage."""
