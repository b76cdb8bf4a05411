"""An outside reader like ``ros2 topic echo /rollservo/position`` in a terminal (the real
ros2cli is not installable here): reliable (as the publisher), depth 10, rclpy's default
executor, every message formatted as YAML and written to stdout, with a pause per message
for the terminal's rendering.

    python bench/echo_like.py --domain-id 5 --duration 30 > /dev/null
"""

from __future__ import annotations

import argparse
import sys
import time

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy

from rollservo_msgs_util.ros import topics


def to_yaml(msg, indent: str = "") -> str:
    lines = []
    for name in msg.get_fields_and_field_types():
        value = getattr(msg, name)
        if hasattr(value, "get_fields_and_field_types"):
            lines += [f"{indent}{name}:", to_yaml(value, indent + "  ")]
        elif isinstance(value, (list, tuple)) or hasattr(value, "tolist"):
            lines += [f"{indent}{name}:"] + [f"{indent}- {v}" for v in list(value)]
        else:
            lines.append(f"{indent}{name}: {value}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--domain-id", type=int, required=True)
    p.add_argument("--duration", type=float, required=True, help="wall seconds")
    p.add_argument("--topic", default=topics.POSITION)
    p.add_argument(
        "--render-s",
        type=float,
        default=0.002,
        help="pause per message (a terminal renders a few hundred a second)",
    )
    args = p.parse_args(argv)
    rclpy.init(domain_id=args.domain_id)
    node = Node("_ros2cli_echo_like")

    def show(msg) -> None:
        sys.stdout.write(to_yaml(msg) + "\n---\n")
        if args.render_s:
            time.sleep(args.render_s)

    node.create_subscription(
        topics.TYPES[args.topic],
        args.topic,
        show,
        QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE),
    )
    end = time.monotonic() + args.duration
    try:
        while time.monotonic() < end:
            rclpy.spin_once(node, timeout_sec=0.05)
    except (KeyboardInterrupt, ExternalShutdownException):
        return 0
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
