"""Record every topic of a ROS domain into a rosbag2 MCAP bag.

Design (measured on this 2-core machine, see ``docs/guide/bags.md``, "Recorder behaviour"):

* Raw subscriptions (serialized bytes, never deserialised or re-serialised), taken from a
  bare rcl wait set (`Recorder._take_ready`): the rclpy executors' per-message Python
  bookkeeping was ~80 % of the recorder's CPU, and the EventsExecutor lost 20-40 % of a
  1 kHz raw stream.
* The ROS graph is polled every ``discovery_interval_s``; a topic is subscribed as soon as
  it has a publisher. The subscription requests ``reliable`` only if every publisher
  offers it, ``transient_local`` only if every publisher offers it (rosbag2's rule); if a
  later publisher needs a weaker QoS, the subscription is recreated with it.
* Every wake-up takes all that is queued on each ready topic (up to `_TAKE_BATCH`): a
  recorder that falls its queue depth behind stops acknowledging, and its reliable writers
  (1 s of history) then lose data for good (measured: 65 % of a run).
* ``log_time`` = rmw ``received_timestamp``, ``publish_time`` = rmw ``source_timestamp``
  (ns, system clock), both from the message info of the raw take. With ``use_sim_time``
  (rosbag2's ``--use-sim-time``; the lockstep rig) ``log_time`` is the newest ``/clock``
  time that arrived before the message, so the bag's time line is simulated time. Every
  wake-up takes every subscription and writes, in arrival order, what arrived before it
  and before the last message taken of a topic that hit `_TAKE_BATCH`; the rest waits for
  the next one (before, /clock was taken whole: a 0.5 s stall of the bag writes gave
  samples log times up to 209 ms late).
* On stop, messages already queued in the subscriptions are drained (until 50 ms pass
  without one, at most 0.5 s) before the bag is closed.
"""

from __future__ import annotations

import bisect
import functools
import os
import queue
import re
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import rclpy
from rclpy.context import Context
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions

from rollservo_msgs_util.bag.errors import BagError
from rollservo_msgs_util.bag.msgdefs import (
    get_message_class,
    message_definition,
    type_description_hash,
)
from rollservo_msgs_util.bag.qos import QosProfile
from rollservo_msgs_util.bag.writer import DEFAULT_FLUSH_INTERVAL_S, Rosbag2McapWriter
from rollservo_msgs_util.ros.realtime import LoopRealtime, lock_memory

if TYPE_CHECKING:
    from rollservo_msgs_util.bag.foxglove_live import FoxgloveRelay

NODE_NAME = "rollservo_bag_recorder"
_DRAIN_QUIET_S = 0.05
_DRAIN_MAX_S = 0.5
_TAKE_BATCH = 200
"""Messages taken from one ready subscription per wait (so every topic is served)."""


def qos_from_rclpy(qos: QoSProfile) -> QosProfile:
    """Convert an rclpy QoS profile (e.g. from the graph) to the bag representation."""
    return QosProfile(
        history=qos.history.name.lower(),
        depth=int(qos.depth),
        reliability=qos.reliability.name.lower(),
        durability=qos.durability.name.lower(),
        deadline_ns=qos.deadline.nanoseconds,
        lifespan_ns=qos.lifespan.nanoseconds,
        liveliness=qos.liveliness.name.lower(),
        liveliness_lease_duration_ns=qos.liveliness_lease_duration.nanoseconds,
        avoid_ros_namespace_conventions=bool(qos.avoid_ros_namespace_conventions),
    )


def request_for_offers(offers: list[QoSProfile], depth: int | None) -> QoSProfile:
    """Return the subscription QoS compatible with every offered profile.

    Parameters
    ----------
    offers : list of rclpy QoSProfile
        Profiles of the topic's publishers (non-empty).
    depth : int or None
        Subscription queue depth in messages (KEEP_LAST); None: KEEP_ALL (nothing a reliable
        writer still holds is dropped by this reader, however far behind it is).
    """
    reliable = all(o.reliability == ReliabilityPolicy.RELIABLE for o in offers)
    latched = all(o.durability == DurabilityPolicy.TRANSIENT_LOCAL for o in offers)
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST if depth is not None else HistoryPolicy.KEEP_ALL,
        depth=depth or 1,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
    )


def _clock_ns(data: bytes) -> int:
    """Time of a serialised rosgraph_msgs/Clock (CDR: int32 sec, uint32 nanosec), ns."""
    order = "<" if data[1] == 1 else ">"
    sec, nanosec = struct.unpack_from(order + "iI", data, 4)
    return sec * 1_000_000_000 + nanosec


@dataclass
class _Recorded:
    topic: str
    type_name: str
    msg_class: type
    qos: QoSProfile
    subscription: Any
    add_to: Callable[[Rosbag2McapWriter], None]  # its `add_topic` (into each new bag too)


class Recorder:
    """Record all topics of one ROS domain into a new bag directory.

    Parameters
    ----------
    output : str or Path
        Bag directory to create (must not exist or be empty).
    domain_id : int, optional
        ROS domain id; default ``ROS_DOMAIN_ID`` (or 0).
    exclude : str, optional
        Regular expression; topics it matches (``re.search``) are not recorded.
    compression : str
        Chunk compression, see :class:`Rosbag2McapWriter`.
    queue_depth : int
        Subscription KEEP_LAST depth in messages; large, so bursts are not dropped.
    discovery_interval_s : float
        Graph polling period in s.
    flush_interval_s : float
        Longest time in s that recorded messages stay in memory only.
    max_file_duration_s : float
        > 0: split the bag into files of this much log time (`Rosbag2McapWriter`).
    rt_priority : int
        > 0: SCHED_FIFO for the Fast DDS reception and event threads only
        (`rollservo_msgs_util.ros.realtime`), so that DDS keeps acknowledging every sample into
        the deep queues while the Python thread (normal scheduler) writes; with a
        writer's history of 1 s, a starved reception thread lost seconds of data.
    use_sim_time : bool
        Log times from /clock (lockstep) instead of the receive time.
    live : FoxgloveRelay, optional
        Also relay every recorded message, raw, to this Foxglove server
        (`rollservo_msgs_util.bag.foxglove_live`).

    Examples
    --------
    >>> rec = Recorder("out/run1", domain_id=42)                         # doctest: +SKIP
    >>> signal.signal(signal.SIGINT, lambda *_: rec.request_stop())      # doctest: +SKIP
    >>> rec.run(on_ready=lambda: print("ready"))                          # doctest: +SKIP
    """

    def __init__(
        self,
        output: str | os.PathLike[str] | None,
        *,
        domain_id: int | None = None,
        exclude: str | None = None,
        compression: str = "auto",
        queue_depth: int = 1000,
        discovery_interval_s: float = 0.5,
        flush_interval_s: float = DEFAULT_FLUSH_INTERVAL_S,
        max_file_duration_s: float = 0.0,
        rt_priority: int = 0,
        use_sim_time: bool = False,
        live: FoxgloveRelay | None = None,
    ) -> None:
        try:
            self._exclude = re.compile(exclude) if exclude else None
        except re.error as err:
            raise BagError(f"invalid --exclude regular expression {exclude!r}: {err}") from None
        self._new_writer = functools.partial(
            Rosbag2McapWriter,
            compression=compression,
            flush_interval_s=flush_interval_s,
            max_file_duration_s=max_file_duration_s,
        )
        self.writer: Rosbag2McapWriter | None = (
            None if output is None else self._new_writer(output)
        )
        self._bag_requests: queue.SimpleQueue[str | os.PathLike[str] | None] = queue.SimpleQueue()
        self.between_bags = 0  # messages that arrived while no bag was open (dropped)
        self._domain_id = domain_id
        self._discovery_interval_s = discovery_interval_s
        self._rt_priority = rt_priority
        self._use_sim_time = bool(use_sim_time)
        # simulated time (lockstep): the loop waits for the recorder's acknowledgements,
        # so a recorder that keeps everything it acknowledged makes the bag lossless
        self._depth = None if use_sim_time else queue_depth
        self._sim_time_ns = 0
        self._held: list[tuple[int, int, str, bytes]] = []  # taken, written next wake-up
        self._stop = False
        self._recorded: dict[str, _Recorded] = {}
        self._skipped: set[str] = set()
        self._node: Node | None = None
        self._live = live

    @property
    def bag_dir(self) -> Path:
        """The bag directory (absolute) being written."""
        return self._open_writer.bag_dir

    @property
    def _open_writer(self) -> Rosbag2McapWriter:
        assert self.writer is not None, "no bag open"
        return self.writer

    def request_bag(self, output: str | os.PathLike[str] | None) -> None:
        """Ask :meth:`run` to close the bag it writes (``on_closed``) and, unless `output`
        is None, open a new one there with every recorded topic (``on_ready``); the
        subscriptions stay. Thread-safe: a launcher runs many cases, a bag each, through
        one recorder."""
        self._bag_requests.put(output)

    def request_stop(self) -> None:
        """Ask :meth:`run` to drain, close the bag and return. Safe in a signal handler."""
        self._stop = True

    @property
    def stop_requested(self) -> bool:
        """True once :meth:`request_stop` was called."""
        return self._stop

    def run(
        self,
        on_ready: Callable[[], None] | None = None,
        on_closed: Callable[[], None] | None = None,
    ) -> None:
        """Record until :meth:`request_stop`; the bag is closed on return.

        Parameters
        ----------
        on_ready : callable, optional
            Called once the bag is open and the topics present now are subscribed (and
            after each bag `request_bag` opens).
        on_closed : callable, optional
            Called after a bag `request_bag` closed (:meth:`summary` is its summary).

        Raises
        ------
        BagError
            If the bag cannot be created or written (e.g. disk full).
        """
        context = Context()
        rclpy.init(
            args=[],
            context=context,
            domain_id=self._domain_id,
            signal_handler_options=SignalHandlerOptions.NO,
        )
        try:
            if self.writer is not None:
                self.writer.open()
            self._node = Node(NODE_NAME, context=context, start_parameter_services=False)
            self._context = context
            self._poll_graph()
            lock_memory(NODE_NAME)
            realtime = LoopRealtime(self._rt_priority, NODE_NAME)
            realtime.promote(set())
            if on_ready is not None and self.writer is not None:
                on_ready()
            next_poll = time.monotonic() + self._discovery_interval_s
            while not self._stop:
                self._take_ready(0.1)
                if self.writer is not None:
                    self.writer.flush_if_due()
                if time.monotonic() >= next_poll:
                    self._poll_graph()
                    next_poll = time.monotonic() + self._discovery_interval_s
                self._serve_bag_requests(on_ready, on_closed)
            self._serve_bag_requests(on_ready, on_closed)  # asked for with the stop
            self._drain()
            if self.writer is not None:
                self.writer.close()
            realtime.stop()
        finally:
            if self.writer is not None and self.writer.is_open:
                try:
                    self.writer.close()
                except BagError:
                    pass  # the error that got us here is the one to report
            if self._node is not None:
                self._node.destroy_node()
            context.try_shutdown()

    def summary(self) -> dict[str, Any]:
        """Bag path and per-topic message counts (JSON-serialisable) of the newest bag."""
        writer = self._open_writer
        counts = writer.message_counts
        types = writer.topic_types
        return {
            "bag": str(writer.bag_dir),
            "mcap": [str(path) for path in writer.mcap_paths],
            "message_count": writer.message_count,
            "topics": {
                name: {"type": types[name], "message_count": counts[name]} for name in counts
            },
        }

    # -- internals -------------------------------------------------------------------------

    def _serve_bag_requests(
        self, on_ready: Callable[[], None] | None, on_closed: Callable[[], None] | None
    ) -> None:
        """Close the bag and open the next one, as `request_bag` asked."""
        while not self._bag_requests.empty():
            output = self._bag_requests.get()
            if self.writer is not None and self.writer.is_open:
                self._drain()
                self.writer.close()
                if on_closed is not None:
                    on_closed()
            if output is None:
                continue
            self.writer = self._new_writer(output)
            self.writer.open()
            for r in self._recorded.values():
                r.add_to(self.writer)
            self._sim_time_ns = 0
            if on_ready is not None:
                on_ready()

    def _drain(self) -> None:
        deadline = time.monotonic() + _DRAIN_MAX_S
        while time.monotonic() < deadline:
            if not self._take_ready(_DRAIN_QUIET_S):
                break
        self._write(self._held)
        self._held = []

    def _take_ready(self, timeout_s: float) -> int:
        """Wait (at most `timeout_s`) until a subscription has data, then take what every
        ready one holds (up to `_TAKE_BATCH` each) into the bag; returns how many it wrote.

        With simulated time every subscription is taken and only what arrived before the
        wait returned, and before the last message taken of a topic that hit the cap, is
        written now, in arrival order; the rest waits for the next call. So each message
        follows every /clock that arrived before it, and precedes every one after it.

        A bare rcl wait set instead of an rclpy executor: the executor's per-message
        Python bookkeeping was ~80 % of the recorder's CPU (py-spy).
        """
        recorded = list(self._recorded.values())
        if not recorded:
            time.sleep(timeout_s)
            return 0
        context_handle = self._context.handle
        assert context_handle is not None  # set by rclpy.init in run()
        with context_handle:
            wait_set = _rclpy.WaitSet(len(recorded), 0, 0, 0, 0, 0, context_handle)
            wait_set.clear_entities()
            for r in recorded:
                wait_set.add_subscription(r.subscription.handle)
            wait_set.wait(int(timeout_s * 1e9))
            ready = set(wait_set.get_ready_entities("subscription"))
        complete_ns = time.time_ns()  # the receive time (system clock) known to be complete
        batch, self._held = self._held, []
        for r in recorded:
            handle = r.subscription.handle
            if handle.pointer not in ready and not self._use_sim_time:
                continue
            taken = 0
            with handle:
                while taken < _TAKE_BATCH:
                    message = handle.take_message(r.msg_class, True)
                    if message is None:
                        break
                    data, info = message
                    received = info.get("received_timestamp") or time.time_ns()
                    batch.append(
                        (received, info.get("source_timestamp") or received, r.topic, data)
                    )
                    taken += 1
            if taken == _TAKE_BATCH:
                complete_ns = min(complete_ns, batch[-1][0])
        if self._use_sim_time:
            batch.sort(key=lambda m: m[0])
            complete = bisect.bisect_right(batch, complete_ns, key=lambda m: m[0])
            batch, self._held = batch[:complete], batch[complete:]
        self._write(batch)
        return len(batch)

    def _write(self, batch: list[tuple[int, int, str, bytes]]) -> None:
        """Write `batch` (receive time, send time, topic, data), in order, into the bag."""
        if self.writer is None or not self.writer.is_open:
            self.between_bags += len(batch)
            return
        for received, sent, topic, data in batch:
            if self._use_sim_time:
                if topic == "/clock":
                    self._sim_time_ns = max(self._sim_time_ns, _clock_ns(data))
                received = self._sim_time_ns
            self.writer.write(topic, data, received, sent)
            if self._live is not None:
                self._live.log(topic, data, received)

    @property
    def _running_node(self) -> Node:
        """The node, created by `run` before the first graph poll (never reset to None)."""
        assert self._node is not None, "recorder not running"
        return self._node

    def _poll_graph(self) -> None:
        node = self._running_node
        for topic, types in node.get_topic_names_and_types():
            if topic in self._skipped:
                continue
            if self._exclude is not None and self._exclude.search(topic):
                self._skipped.add(topic)
                continue
            endpoints = node.get_publishers_info_by_topic(topic)
            if not endpoints:
                continue
            offers = [e.qos_profile for e in endpoints]
            recorded = self._recorded.get(topic)
            if recorded is None:
                self._start_topic(topic, types, endpoints)
            else:
                self._adapt_qos(topic, recorded, offers)

    def _start_topic(self, topic: str, types: list[str], endpoints: list[Any]) -> None:
        logger = self._running_node.get_logger()
        type_name = endpoints[0].topic_type or types[0]
        if len(set(types)) > 1:
            logger.warning(f"topic {topic} has several types {types}; recording {type_name}")
        try:
            msg_class = get_message_class(type_name)
            graph_hash = endpoints[0].topic_type_hash
            type_hash = (
                str(graph_hash) if graph_hash.version >= 0 else type_description_hash(type_name)
            )
            definition = message_definition(type_name)
        except BagError as err:
            logger.warning(f"not recording {topic}: {err}")
            self._skipped.add(topic)
            return
        offers = [e.qos_profile for e in endpoints]
        qos_offered = [qos_from_rclpy(q) for q in offers]

        def add_to(writer: Rosbag2McapWriter) -> None:
            writer.add_topic(
                topic,
                type_name,
                qos_offered,
                type_hash=type_hash,
                message_definition_text=definition,
            )

        if self.writer is not None and self.writer.is_open:
            add_to(self.writer)
        if self._live is not None:
            self._live.add_topic(topic, type_name, definition)
        qos = request_for_offers(offers, self._depth)
        self._recorded[topic] = _Recorded(
            topic, type_name, msg_class, qos, self._subscribe(topic, msg_class, qos), add_to
        )
        logger.info(
            f"recording {topic} [{type_name}] {qos.reliability.name.lower()}/"
            f"{qos.durability.name.lower()}"
        )

    def _adapt_qos(self, topic: str, recorded: _Recorded, offers: list[QoSProfile]) -> None:
        wanted = request_for_offers(offers, self._depth)
        weaker_reliability = (
            recorded.qos.reliability == ReliabilityPolicy.RELIABLE
            and wanted.reliability != ReliabilityPolicy.RELIABLE
        )
        weaker_durability = (
            recorded.qos.durability == DurabilityPolicy.TRANSIENT_LOCAL
            and wanted.durability != DurabilityPolicy.TRANSIENT_LOCAL
        )
        if not (weaker_reliability or weaker_durability):
            return
        qos = QoSProfile(
            history=wanted.history,
            depth=wanted.depth,
            reliability=wanted.reliability if weaker_reliability else recorded.qos.reliability,
            durability=wanted.durability if weaker_durability else recorded.qos.durability,
        )
        self._running_node.get_logger().warning(
            f"a new publisher on {topic} offers weaker QoS; resubscribing "
            f"{qos.reliability.name.lower()}/{qos.durability.name.lower()}"
        )
        self._running_node.destroy_subscription(recorded.subscription)
        recorded.qos = qos
        recorded.subscription = self._subscribe(topic, recorded.msg_class, qos)

    def _subscribe(self, topic: str, msg_class: type, qos: QoSProfile) -> Any:
        # taken by `_take_ready`, never by an executor: the callback is not called
        return self._running_node.create_subscription(
            msg_class, topic, lambda *_: None, qos, raw=True
        )
