"""Helpers for tests that act as an outside ROS client in the test process."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import QoSProfile, ReliabilityPolicy

from rollservo_msgs_util.ros.lifeline import COMMAND_TOKEN_ENV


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


ROOT = Path(__file__).resolve().parents[1]
RUN_TOKEN = "0123456789abcdef"
"""The command token of the rigs `run_rig` starts (`rollservo_msgs_util.ros.lifeline`)."""


def run_rig(
    tmp: Path, domain: int, *args: str, cwd: Path | None = None
) -> subprocess.CompletedProcess:
    """``run_rig.py --domain-id <domain> --log-dir <tmp>/logs <args>`` to its end (5 min at
    most), output captured, with `RUN_TOKEN` as its command token."""
    return subprocess.run(
        [
            sys.executable,
            str(ROOT / "run_rig.py"),
            "--domain-id",
            str(domain),
            "--log-dir",
            str(tmp / "logs"),
            *args,
        ],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=cwd,
        env={**os.environ, COMMAND_TOKEN_ENV: RUN_TOKEN},
    )
