"""Helpers for tests that act as an outside ROS client in the test process."""

from __future__ import annotations

import threading
import time

import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import QoSProfile, ReliabilityPolicy


class RawSubscriber:
    """Raw reliable subscriptions collecting (bytes, rmw receive time ns) per topic."""

    def __init__(
        self,
        domain: int,
        topics: dict[str, type],
        *,
        depth: int = 10000,
        name: str = "test_raw_subscriber",
    ) -> None:
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain)
        self.node = rclpy.create_node(name, context=self.context)
        self.got: dict[str, list[tuple[bytes, int]]] = {t: [] for t in topics}
        qos = QoSProfile(depth=depth, reliability=ReliabilityPolicy.RELIABLE)
        for topic, cls in topics.items():
            self.node.create_subscription(
                cls,
                topic,
                lambda data, info, t=topic: self.got[t].append((data, info["received_timestamp"])),
                qos,
                raw=True,
            )
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._stop = False
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        while not self._stop:
            self.executor.spin_once(timeout_sec=0.05)

    def wait_count(self, topic: str, n: int, timeout: float = 10.0) -> None:
        """Wait until `n` messages of `topic` arrived or `timeout` s passed."""
        end = time.monotonic() + timeout
        while len(self.got[topic]) < n and time.monotonic() < end:
            time.sleep(0.01)

    def close(self) -> None:
        self._stop = True
        self._thread.join(5)
        self.node.destroy_node()
        self.context.try_shutdown()
