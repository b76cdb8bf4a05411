"""`series.decode_joint_states` (compiled CDR decoder) gives what rclpy deserialises."""

from __future__ import annotations

import numpy as np
import pytest
from rclpy.serialization import serialize_message
from sensor_msgs.msg import JointState

from rollservo_msgs_util.bag.series import decode_joint_states, sample_loss


def _message(k: int, values, frame_id: str, names=("a", "bb", "ccc")) -> bytes:
    msg = JointState()
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(k * 1_000_000, 10**9)
    msg.header.frame_id = frame_id
    msg.name = list(names)
    msg.position = [float(v) for v in values]
    return serialize_message(msg)


@pytest.mark.parametrize("frame_id", ["", "7", "cylinder_frame"])
def test_stamps_values_and_frame_ids_equal_the_messages(frame_id):
    from rollservo_msgs_util.ros.run_info import frame_id_hash

    rng = np.random.default_rng(1)
    values = rng.normal(size=(50, 3)) * 1e-3
    raw = [_message(2000 + k, values[k], frame_id) for k in range(50)]
    data = decode_joint_states(raw)
    assert data.stamps_ns.tolist() == [(2000 + k) * 1_000_000 for k in range(50)]
    assert np.array_equal(data.values, values)  # bit for bit
    assert data.frame_hashes.tolist() == [frame_id_hash(frame_id)] * 50


def test_a_sample_no_message_carries_counts_as_lost_and_a_repeat_as_a_duplicate():
    raw = [_message(k, (0.0,), "", names=("x",)) for k in (0, 1, 2, 4, 4)]
    data = decode_joint_states(raw)
    assert sample_loss(len(data), len(np.unique(data.stamps_ns)), published=5) == {
        "received": 5,
        "published": 5,
        "lost": 1,
        "duplicates": 1,
    }


def test_without_the_publishers_count_the_span_of_the_stamps_shows_a_gap():
    assert sample_loss(3, 3, None, span=13 - 10 + 1) == {
        "received": 3,
        "published": 4,
        "lost": 1,
        "duplicates": 0,
    }


def test_stamps_count_from_the_origin_and_earlier_ones_are_dropped():
    origin = 1_765_000_000_123_000_000  # a wall-clock t0 (2025), on the 1 ms grid
    raw = [_message(0, (1.0,), "", names=("x",))]
    raw += [_message(origin // 1_000_000 + k, (float(k),), "", names=("x",)) for k in range(3)]
    data = decode_joint_states(raw).shifted(origin)
    assert data.stamps_ns.tolist() == [0, 1_000_000, 2_000_000]
    assert data.values[:, 0].tolist() == [0.0, 1.0, 2.0]


def test_messages_of_other_lengths_keep_the_first_ones_width():
    # a valve command with a packet beside another writer's bare command: the values the
    # first message has, nan where a message has fewer, the rest dropped
    raw = [
        _message(0, (1.0, 2.0), "0"),
        _message(1, (3.0,), "1"),
        _message(2, (4.0, 5.0, 6.0), "2"),
    ]
    values = decode_joint_states(raw).values
    np.testing.assert_array_equal(values, [[1.0, 2.0], [3.0, np.nan], [4.0, 5.0]])
    assert decode_joint_states(raw, width=1).values.tolist() == [[1.0], [3.0], [4.0]]


@pytest.mark.parametrize("value", [0.0004, -1.0, float("inf")])
def test_float64_from_cdr_reads_what_rclpy_serialised(value):
    from rclpy.serialization import serialize_message
    from std_msgs.msg import Float64

    from rollservo_msgs_util.ros.convert import float64_from_cdr

    assert float64_from_cdr(serialize_message(Float64(data=value))) == value
    assert float64_from_cdr(b"\x00\x01\x00\x00") == float("inf")  # truncated: rejected


def test_only_the_commands_carrying_the_runs_token_count_as_the_controllers():
    from rollservo_msgs_util.bag.series import paired_commands
    from rollservo_msgs_util.ros.run_info import frame_id_hash

    token = "9f2c61d0a4b84e1e8d0c7a55b3e1f4aa"
    ids = [token, "", "rogue", token, token[:-1], "7"]
    data = decode_joint_states([_message(k, [0.1, 0.2, 0.3], f) for k, f in enumerate(ids)])
    assert data.frame_hashes.tolist() == [frame_id_hash(f) for f in ids]
    info = {"command_frame_id_hash": frame_id_hash(token)}
    assert paired_commands(data, [info]).tolist() == [True, False, False, True, False, False]
    assert paired_commands(data, [{}]).all()  # a bag from before tokens: every command


def test_plant_info_reads_back_and_anything_else_is_a_value_error():
    from rollservo_msgs_util.ros.run_info import parse_plant_info, plant_info

    assert parse_plant_info(plant_info(1_797_472_651_000_000_000, 1e-3)) == (
        1_797_472_651_000_000_000,
        1e-3,
    )
    for text in (
        "",
        "[]",
        '{"stamp_origin_ns": 1}',
        '{"stamp_origin_ns": "x", "control_period_s": 0.001}',
    ):
        with pytest.raises(ValueError, match="not a plant info"):
            parse_plant_info(text)
