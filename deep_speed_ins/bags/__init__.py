"""Bags (rosbags, no rclpy), one concept per module:

* :mod:`~deep_speed_ins.bags.messages`: the message layouts (topics, types, fields, the "not provided"
  marker), shared with the nodes, and rosbags message builders;
* :mod:`~deep_speed_ins.bags.codec`: the batch CDR codec (arrays <-> serialised messages);
* :mod:`~deep_speed_ins.bags.storage`: storages, recognising a bag, what reading a damaged one raises;
* :mod:`~deep_speed_ins.bags.reader`: whole-topic reads into arrays and a bag's summary;
* :mod:`~deep_speed_ins.bags.stream`: chunked streaming reads (the replay's input path);
* :mod:`~deep_speed_ins.bags.salvage`: reading bags rosbags refuses to open;
* :mod:`~deep_speed_ins.bags.ros1`: ROS 1 bags, converted to ROS 2 on reading;
* :mod:`~deep_speed_ins.bags.writer`: writing rosbag2 bags.
"""
