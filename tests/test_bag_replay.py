"""Replay CLI: timing, payload bytes, topic selection, /clock, QoS choice.

The replay runs as a CLI subprocess with ``--wait-for-subscribers``; the subscriber is
an rclpy node in this process on the test's own domain id, timestamps are the rmw
receive times of a raw subscription.
"""

from __future__ import annotations

import struct
import subprocess
import sys
from pathlib import Path

import pytest
from rclpy.qos import DurabilityPolicy, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Float64

from rollservo_msgs_util.bag import QosProfile as BagQos
from rollservo_msgs_util.bag import Rosbag2McapWriter
from rollservo_msgs_util.bag.replay import publisher_qos
from ros_helpers import RawSubscriber

pytestmark = pytest.mark.ros  # starts ROS processes (tests/conftest.py)

T0 = 1_700_000_000_000_000_000  # ns
N = 1500
PERIOD_NS = 1_000_000  # 1 kHz
CLOCK_TICKS = (N - 1) * PERIOD_NS // 10_000_000 + 1
"""/clock ticks of a replay at rate 1 (100 Hz of wall time) by the time its last message is
due: 150."""


def payload(i: int) -> bytes:
    return b"\x00\x01\x00\x00" + struct.pack("<d", i * 0.001)


@pytest.fixture
def bag(tmp_path) -> Path:
    """/a at 1 kHz for 1.5 s, /b every 10th tick."""
    with Rosbag2McapWriter(tmp_path / "bag") as writer:
        writer.add_topic("/a", "std_msgs/msg/Float64", [BagQos(history="unknown", depth=0)])
        writer.add_topic("/b", "std_msgs/msg/Float64", [BagQos(history="unknown", depth=0)])
        for i in range(N):
            writer.write("/a", payload(i), log_time_ns=T0 + i * PERIOD_NS)
            if i % 10 == 0:
                writer.write("/b", payload(-i), log_time_ns=T0 + i * PERIOD_NS + 1)
    return tmp_path / "bag"


class Subscriber(RawSubscriber):
    """Raw reliable subscriptions of the replay tests (5000 deep)."""

    def __init__(self, domain: int, topics: dict[str, type]) -> None:
        super().__init__(domain, topics, depth=5000, name="bag_test_subscriber")


@pytest.fixture
def subscriber_factory():
    made: list[Subscriber] = []

    def make(domain: int, topics: dict[str, type]) -> Subscriber:
        made.append(Subscriber(domain, topics))
        return made[-1]

    yield make
    for sub in made:
        sub.close()


def replay(bag: Path, domain: int, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [
            sys.executable,
            "-m",
            "rollservo_msgs_util",
            "replay",
            str(bag),
            "--domain-id",
            str(domain),
            "--wait-for-subscribers",
            *extra,
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )


@pytest.mark.realtime
@pytest.mark.parametrize("rate", [1.0, 2.0])
def test_replay_keeps_recorded_rate_and_bytes(bag, domain_id, subscriber_factory, rate):
    sub = subscriber_factory(domain_id, {"/a": Float64})
    proc = replay(bag, domain_id, "--rate", str(rate), "--topics", "/a")
    assert proc.returncode == 0, proc.stderr
    sub.wait_count("/a", N)
    data = [d for d, _ in sub.got["/a"]]
    assert data == [payload(i) for i in range(N)]
    times = [t for _, t in sub.got["/a"]]
    measured_hz = (N - 1) / ((times[-1] - times[0]) / 1e9)
    assert measured_hz == pytest.approx(rate * 1e9 / PERIOD_NS, rel=0.1)


def test_topics_option_replays_only_selected(bag, domain_id, subscriber_factory):
    sub = subscriber_factory(domain_id, {"/b": Float64, "/a": Float64})
    proc = replay(bag, domain_id, "--rate", "4", "--topics", "/b")
    assert proc.returncode == 0, proc.stderr
    sub.wait_count("/b", N // 10)
    assert [d for d, _ in sub.got["/b"]] == [payload(-i) for i in range(0, N, 10)]
    assert sub.got["/a"] == []
    assert proc.stdout.strip() == f"REPLAYED {N // 10} messages from {bag}"


def replayed_clock_ns(bag: Path, domain: int, subscriber_factory) -> list[int]:
    """/clock stamps (ns) of a replay of /a with ``--clock``: each tick carries the bag
    time at which it went out."""
    sub = subscriber_factory(domain, {"/a": Float64, "/clock": Clock})
    proc = replay(bag, domain, "--clock", "--topics", "/a")
    assert proc.returncode == 0, proc.stderr
    sub.wait_count("/a", N)
    sub.wait_count("/clock", CLOCK_TICKS)
    from rclpy.serialization import deserialize_message

    clocks = [deserialize_message(d, Clock).clock for d, _ in sub.got["/clock"]]
    return [c.sec * 10**9 + c.nanosec for c in clocks]


def test_clock_follows_bag_time(bag, domain_id, subscriber_factory):
    stamps = replayed_clock_ns(bag, domain_id, subscriber_factory)
    assert stamps == sorted(stamps) and T0 <= stamps[0]
    assert len(stamps) >= CLOCK_TICKS  # every tick until the last message is due


@pytest.mark.realtime
def test_clock_ticks_at_100_hz_within_the_bags_time(bag, domain_id, subscriber_factory):
    """Both need the replay on time: a tick the host held back past the last message's
    time carries that later time, and a late replay ticks longer. Measured here: 150
    ticks, the last at 1.490 s of bag time."""
    stamps = replayed_clock_ns(bag, domain_id, subscriber_factory)
    assert stamps[-1] <= T0 + N * PERIOD_NS
    assert len(stamps) == pytest.approx(100 * N * PERIOD_NS / 1e9, rel=0.2)


def test_missing_topic_is_one_line_error(bag, domain_id):
    proc = replay(bag, domain_id, "--topics", "/nope")
    assert proc.returncode == 2
    assert (
        proc.stderr.startswith("error: topic '/nope' is not in bag")
        and proc.stderr.count("\n") == 1
    )


def test_publisher_qos_uses_agreeing_offers():
    offer = BagQos(
        history="unknown", depth=0, reliability="best_effort", durability="transient_local"
    )
    qos = publisher_qos([offer, offer], queue_depth=7)
    assert (qos.reliability, qos.durability, qos.depth) == (
        ReliabilityPolicy.BEST_EFFORT,
        DurabilityPolicy.TRANSIENT_LOCAL,
        7,
    )


def test_publisher_qos_falls_back_to_default_when_offers_differ():
    qos = publisher_qos([BagQos(reliability="best_effort"), BagQos()], queue_depth=7)
    assert (qos.reliability, qos.durability) == (
        ReliabilityPolicy.RELIABLE,
        DurabilityPolicy.VOLATILE,
    )


def test_loop_repeats_until_sigint(bag, domain_id, subscriber_factory):
    import signal

    sub = subscriber_factory(domain_id, {"/b": Float64})
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "rollservo_msgs_util",
            "replay",
            str(bag),
            "--domain-id",
            str(domain_id),
            "--wait-for-subscribers",
            "--topics",
            "/b",
            "--rate",
            "10",
            "--loop",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        sub.wait_count("/b", 3 * N // 10, timeout=30)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == 0 and "Traceback" not in err, err
    one_pass = [payload(-i) for i in range(0, N, 10)]
    assert [d for d, _ in sub.got["/b"][: 3 * N // 10]] == 3 * one_pass
    assert int(out.split()[1]) >= 3 * N // 10
