"""Message <-> core conversions (stamps, named-value JointStates)."""

from __future__ import annotations

import math
import struct
from array import array
from collections.abc import Sequence

from builtin_interfaces.msg import Time
from sensor_msgs.msg import JointState

NS_PER_S = 1_000_000_000


def ns_from_stamp(stamp: Time) -> int:
    return stamp.sec * NS_PER_S + stamp.nanosec


def stamp_from_ns(ns: int) -> Time:
    sec, nanosec = divmod(int(ns), NS_PER_S)
    return Time(sec=sec, nanosec=nanosec)


class NamedValuesMessage:
    """One reusable named-value JointState per topic: names set once, then per publish
    only the stamp, the values and (optionally) ``header.frame_id``.

    rclpy serialises a message inside ``publish``, so reusing it is safe; the values go in
    as ``array('d')``, which the generated setter takes without a per-element check.
    """

    def __init__(self, names: Sequence[str], frame_id: str = "") -> None:
        self.msg = JointState()
        self.msg.name = list(names)
        self.msg.header.frame_id = frame_id

    def fill(self, stamp_ns: int, values: Sequence[float],
             frame_id: str | None = None) -> JointState:
        stamp = self.msg.header.stamp
        stamp.sec, stamp.nanosec = divmod(stamp_ns, NS_PER_S)
        if frame_id is not None:
            self.msg.header.frame_id = frame_id
        self.msg.position = array("d", values)
        return self.msg


def float64_from_cdr(data: bytes) -> float:
    """``std_msgs/Float64.data`` of a serialised message (CDR, either byte order); inf (a
    rejected value, never the NaN "release") if the message is too short to hold one."""
    if len(data) < 12:
        return math.inf
    return struct.unpack_from("<d" if data[1] == 1 else ">d", data, 4)[0]
