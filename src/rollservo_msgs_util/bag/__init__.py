"""rosbag2-compatible (ROS 2 Jazzy, MCAP storage) bag recording, reading and replay.

:class:`Rosbag2McapWriter`, :class:`BagReader` and the QoS/metadata helpers are pure
Python; :mod:`.recorder` and :mod:`.replay` need rclpy and are imported explicitly.
"""

from rollservo_msgs_util.bag.errors import BagError, BagTruncatedWarning
from rollservo_msgs_util.bag.qos import QosProfile
from rollservo_msgs_util.bag.reader import BagMessage, BagReader, TopicInfo, deserialize
from rollservo_msgs_util.bag.writer import Rosbag2McapWriter

__all__ = [
    "BagError",
    "BagMessage",
    "BagReader",
    "BagTruncatedWarning",
    "QosProfile",
    "Rosbag2McapWriter",
    "TopicInfo",
    "deserialize",
]
