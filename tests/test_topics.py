"""`topics.reaches_node`: a setpoint publisher waits for the controller, not for the first
reader that matches (the recorder reads the setpoint too)."""

from __future__ import annotations

import time

import pytest
import rclpy
from rclpy.context import Context
from std_msgs.msg import Float64

from rollservo_msgs_util.ros import topics

pytestmark = pytest.mark.ros  # starts ROS processes (tests/conftest.py)


def _participant(domain: int, name: str):
    context = Context()
    rclpy.init(context=context, domain_id=domain)
    return context, rclpy.create_node(name, context=context)


def _wait(predicate, timeout_s: float = 10.0) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.01)
    return False


def test_a_publisher_matched_to_the_recorder_alone_does_not_reach_the_controller(domain_id):
    made = [
        _participant(domain_id, name)
        for name in ("outside_client", "rollservo_bag_recorder", topics.CONTROLLER_NODE)
    ]
    (_, client), (_, recorder), (_, controller) = made
    try:
        pub = client.create_publisher(Float64, topics.SETPOINT, topics.SETPOINT_QOS)
        recorder.create_subscription(Float64, topics.SETPOINT, lambda _: None, topics.SETPOINT_QOS)
        assert _wait(lambda: pub.get_subscription_count() == 1)
        assert not topics.reaches_node(client, pub, topics.SETPOINT, topics.CONTROLLER_NODE)
        controller.create_subscription(
            Float64, topics.SETPOINT, lambda _: None, topics.SETPOINT_QOS
        )
        assert _wait(
            lambda: topics.reaches_node(client, pub, topics.SETPOINT, topics.CONTROLLER_NODE)
        )
        assert pub.get_subscription_count() == 2
    finally:
        for context, node in made:
            node.destroy_node()
            context.try_shutdown()
