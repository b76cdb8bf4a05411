"""Replay a bag: republish its serialized messages with the recorded timing and QoS.

Each message is published at ``t0 + (log_time - first_log_time) / rate`` on the monotonic
clock; the bytes are passed to ``Publisher.publish`` unchanged (rclpy publishes ``bytes``
as a serialized message). The publisher QoS is the recorded offer if all recorded
publishers of the topic agreed on reliability, durability, deadline and liveliness
(rosbag2's rule), else rclpy's default (reliable, volatile); history is always
KEEP_LAST(``queue_depth``), since DDS does not report the original history. With
``clock=True``, ``/clock`` (rosgraph_msgs/Clock) carries the bag time every
``1 / clock_hz`` s, and a recorded ``/clock`` topic is not replayed.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterable

import rclpy
from rclpy.context import Context
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.publisher import Publisher
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    LivelinessPolicy,
    QoSProfile,
    ReliabilityPolicy,
)
from rclpy.signals import SignalHandlerOptions
from rosgraph_msgs.msg import Clock

from rollservo_msgs_util.bag.errors import BagError
from rollservo_msgs_util.bag.msgdefs import get_message_class
from rollservo_msgs_util.bag.qos import INFINITE_NS
from rollservo_msgs_util.bag.qos import QosProfile as BagQos
from rollservo_msgs_util.bag.reader import BagReader

NODE_NAME = "rollservo_bag_player"
_POLICY_ENUMS: dict[
    str, type[ReliabilityPolicy] | type[DurabilityPolicy] | type[LivelinessPolicy]
] = {
    "reliability": ReliabilityPolicy,
    "durability": DurabilityPolicy,
    "liveliness": LivelinessPolicy,
}


def _policy(kind: str, name: str):
    enum = _POLICY_ENUMS[kind]
    try:
        value = enum[name.upper()]
    except KeyError:
        return enum.SYSTEM_DEFAULT
    return enum.SYSTEM_DEFAULT if value.name in ("UNKNOWN", "BEST_AVAILABLE") else value


def _duration(ns: int) -> Duration:
    return Duration(nanoseconds=0) if ns >= INFINITE_NS else Duration(nanoseconds=ns)


def publisher_qos(offers: Iterable[BagQos], queue_depth: int) -> QoSProfile:
    """Return the QoS to replay a topic with, from its recorded offers.

    Parameters
    ----------
    offers : iterable of bag QosProfile
        Offered profiles recorded for the topic.
    queue_depth : int
        KEEP_LAST depth in messages.
    """
    offers = list(offers)
    keys = {
        (o.reliability, o.durability, o.deadline_ns, o.liveliness, o.liveliness_lease_duration_ns)
        for o in offers
    }
    if len(keys) != 1:
        return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=queue_depth)
    o = offers[0]
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=queue_depth,
        reliability=_policy("reliability", o.reliability),
        durability=_policy("durability", o.durability),
        deadline=_duration(o.deadline_ns),
        lifespan=_duration(o.lifespan_ns),
        liveliness=_policy("liveliness", o.liveliness),
        liveliness_lease_duration=_duration(o.liveliness_lease_duration_ns),
    )


class Player:
    """Replay a bag into a ROS domain.

    Parameters
    ----------
    bag : str or Path
        Bag directory or ``.mcap`` file.
    rate : float
        Playback speed factor (2.0 = twice as fast); must be > 0.
    loop : bool
        Start over at the end until stopped.
    topics : iterable of str, optional
        Only these topics; each must be in the bag.
    clock : bool
        Publish ``/clock`` from bag time.
    clock_hz : float
        ``/clock`` rate in Hz (wall time).
    domain_id : int, optional
        ROS domain id; default ``ROS_DOMAIN_ID`` (or 0).
    wait_for_subscribers : bool
        Before the first message, wait until every replayed topic (and ``/clock``) has a
        subscriber.
    queue_depth : int
        Publisher KEEP_LAST depth in messages.

    Raises
    ------
    BagError
        If the bag cannot be read, a topic is not in it, or a type is not installed.
    """

    def __init__(
        self,
        bag: str | os.PathLike[str],
        *,
        rate: float = 1.0,
        loop: bool = False,
        topics: Iterable[str] | None = None,
        clock: bool = False,
        clock_hz: float = 100.0,
        domain_id: int | None = None,
        wait_for_subscribers: bool = False,
        queue_depth: int = 1000,
    ) -> None:
        if not rate > 0:
            raise BagError(f"--rate must be > 0, got {rate}")
        if clock and not clock_hz > 0:
            raise BagError(f"clock rate must be > 0 Hz, got {clock_hz}")
        self.reader = BagReader(bag)
        selected = list(self.reader.topics) if topics is None else list(topics)
        missing = [t for t in selected if t not in self.reader.topics]
        if missing:
            raise BagError(
                f"topic {missing[0]!r} is not in bag {self.reader.path} "
                f"(topics: {', '.join(sorted(self.reader.topics)) or 'none'})"
            )
        if clock:
            selected = [t for t in selected if t != "/clock"]
        self.topics = selected
        self._classes = {t: get_message_class(self.reader.topics[t].type) for t in selected}
        self._rate = rate
        self._loop = loop
        self._clock_period_s = 1.0 / clock_hz if clock else None
        self._domain_id = domain_id
        self._wait = wait_for_subscribers
        self._queue_depth = queue_depth
        self._stop = False
        self.published: dict[str, int] = {t: 0 for t in selected}

    def request_stop(self) -> None:
        """Ask :meth:`run` to return after the current message. Safe in a signal handler."""
        self._stop = True

    def run(self, on_ready: Callable[[], None] | None = None) -> None:
        """Replay until the end of the bag (or :meth:`request_stop` when looping).

        Parameters
        ----------
        on_ready : callable, optional
            Called when the publishers exist (and, if waiting, are matched).
        """
        context = Context()
        rclpy.init(
            args=[],
            context=context,
            domain_id=self._domain_id,
            signal_handler_options=SignalHandlerOptions.NO,
        )
        node = Node(NODE_NAME, context=context, start_parameter_services=False)
        try:
            publishers = {
                t: node.create_publisher(
                    self._classes[t],
                    t,
                    publisher_qos(self.reader.topics[t].offered_qos_profiles, self._queue_depth),
                )
                for t in self.topics
            }
            clock_pub = None
            if self._clock_period_s is not None:
                clock_pub = node.create_publisher(Clock, "/clock", QoSProfile(depth=1))
            if self._wait:
                waited = list(publishers.values()) + ([clock_pub] if clock_pub else [])
                while not self._stop and any(p.get_subscription_count() == 0 for p in waited):
                    time.sleep(0.01)
            if on_ready is not None:
                on_ready()
            while not self._stop:
                self._play_once(publishers, clock_pub)
                if not self._loop:
                    break
            for pub in publishers.values():
                pub.wait_for_all_acked(Duration(seconds=2))
        finally:
            node.destroy_node()
            context.try_shutdown()

    def _play_once(self, publishers: dict[str, Publisher], clock_pub: Publisher | None) -> None:
        first_ns = None
        start = time.monotonic()
        next_clock = start
        for message in self.reader.messages(self.topics):
            if first_ns is None:
                first_ns = message.log_time_ns
            due = start + (message.log_time_ns - first_ns) / 1e9 / self._rate
            while True:
                now = time.monotonic()
                if clock_pub is not None and now >= next_clock:
                    self._publish_clock(clock_pub, first_ns + (now - start) * self._rate * 1e9)
                    assert self._clock_period_s is not None  # clock_pub exists only with it
                    next_clock += self._clock_period_s
                    continue
                if now >= due or self._stop:
                    break
                wake = due if clock_pub is None else min(due, next_clock)
                time.sleep(max(0.0, wake - now))
            if self._stop:
                return
            publishers[message.topic].publish(message.data)
            self.published[message.topic] += 1

    @staticmethod
    def _publish_clock(clock_pub: Publisher, bag_time_ns: float) -> None:
        sec, nsec = divmod(int(bag_time_ns), 10**9)
        msg = Clock()
        msg.clock.sec = sec
        msg.clock.nanosec = nsec
        clock_pub.publish(msg)
