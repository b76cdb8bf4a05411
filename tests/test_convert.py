"""The JointState bytes the nodes publish and parse without rclpy's conversions."""

from __future__ import annotations

import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from rosbags.typesys import Stores, get_typestore
from sensor_msgs.msg import JointState

from rollservo_msgs_util.ros.convert import (
    NamedValuesMessage,
    joint_state_cdr,
    joint_state_from_cdr,
)

CASES = [
    ("", ("cylinder", "servo_valve")),
    ("9f2c61d0a4b84e1e", ("servo_valve",)),
    ("", ("x_d_m", "r1_m", "r2_m_s", "r3_m_s2", "r4_m_s3")),
    ("ab", ()),
]
TYPE = "sensor_msgs/msg/JointState"


def _message(stamp_ns: int, frame_id: str, names, position) -> JointState:
    msg = JointState()
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 10**9)
    msg.header.frame_id = frame_id
    msg.name = list(names)
    msg.position = [float(v) for v in position]
    return msg


@pytest.mark.parametrize("frame_id, names", CASES)
def test_the_bytes_are_a_cdr_serialisation_of_the_message(frame_id, names):
    position = np.random.default_rng(3).normal(size=len(names))
    stamp = 1_797_472_651_406_000_000
    data, at = joint_state_cdr(stamp, frame_id, names, position)
    msg = _message(stamp, frame_id, names, position)
    assert deserialize_message(data, JointState) == msg
    # rosbags' serialiser, padding zeroed as Fast DDS sends it (rclpy's leaves garbage in
    # the padding); also byte-equal to every message of a rig bag
    store = get_typestore(Stores.ROS2_JAZZY)
    assert data == bytes(store.serialize_cdr(store.deserialize_cdr(data, TYPE), TYPE))
    if len(names):
        assert np.frombuffer(data, np.float64, len(names), at).tolist() == position.tolist()


@pytest.mark.parametrize("frame_id, names", CASES)
def test_parsing_gives_the_stamp_frame_id_and_values_of_a_serialised_message(frame_id, names):
    position = np.linspace(-1.0, 1.0, len(names))
    msg = _message(5_000_001_000, frame_id, names, position)
    assert joint_state_from_cdr(serialize_message(msg)) == (
        5_000_001_000,
        frame_id,
        tuple(position),
    )


def test_a_filled_message_equals_one_serialised_whole():
    out = NamedValuesMessage(("a", "bb"), "tok")
    assert (
        out.fill(7_000_000_123, (0.5, -2.0))
        == joint_state_cdr(7_000_000_123, "tok", ("a", "bb"), (0.5, -2.0))[0]
    )
    assert out.data == out.fill(7_000_000_123, (0.5, -2.0))


def test_truncated_or_foreign_bytes_are_a_value_error_never_another_exception():
    data = joint_state_cdr(1, "tok", ("servo_valve",), (0.25,))[0]
    garbage = [data[:n] for n in range(len(data))]
    garbage += [b"\x00\x00\x00\x00" + data[4:]]  # big endian: not what rmw writes here
    garbage += [data[:12] + b"\xff\xff\xff\x7f" + data[16:]]  # a frame_id past the end
    garbage += [data[:12] + b"\x00\x00\x00\x00" + data[16:]]  # a string without its NUL
    garbage += [data[:12] + b"\x05\x00\x00\x00\xff\xfe\xfd\xfc" + data[20:]]  # not UTF-8
    for blob in garbage:
        with pytest.raises(ValueError):
            joint_state_from_cdr(blob)
