"""Message <-> core conversions (stamps, named-value JointStates)."""

from __future__ import annotations

from collections.abc import Sequence

from builtin_interfaces.msg import Time
from sensor_msgs.msg import JointState

NS_PER_S = 1_000_000_000


def stamp_from_ns(ns: int) -> Time:
    """builtin_interfaces/Time from integer nanoseconds (simulated time)."""
    return Time(sec=ns // NS_PER_S, nanosec=ns % NS_PER_S)


def ns_from_stamp(stamp: Time) -> int:
    return stamp.sec * NS_PER_S + stamp.nanosec


def joint_state(names: Sequence[str], values: Sequence[float], stamp_ns: int,
                frame_id: str = "") -> JointState:
    """JointState whose ``position`` carries `values` (one per name)."""
    msg = JointState()
    msg.header.stamp = stamp_from_ns(stamp_ns)
    msg.header.frame_id = frame_id
    msg.name = list(names)
    msg.position = [float(v) for v in values]
    return msg


def named_values(msg: JointState) -> dict[str, float]:
    """{name: value} of a named-value JointState."""
    return dict(zip(msg.name, msg.position))
