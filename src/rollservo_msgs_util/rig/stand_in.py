"""The controller's stand-in of an external run (``rollservo-rig --controller external``):
``python -m rollservo_msgs_util.rig.stand_in``, started by the launcher where it would
start our controller, as it starts the recorder.

It sends no command. It does what the rig needs from the controller's side, so the bag,
the report, the metrics and the exit code of an external run are those of a run of ours:

* ``/rollservo/run_info`` (latched): `rollservo_msgs_util.rig.external.external_run_info`,
  revision 0 at start, republished with ``stamp_origin_ns`` once the plant announced t0
  on ``/rollservo/plant_info`` (as our controller node does);
* ``/rollservo/reference``: for every position sample k, x_d(t_k) of the scenario and its
  derivatives (`rollservo_msgs_util.rig.external.reference_values`), stamped as the sample:
  the report judges the outside node's tracking against it;
* ``/diagnostics`` with ``hardware_id`` ``rollservo_controller`` (the counters the launcher
  and the report read there): the valve commands it saw carrying the run's token —
  ``samples`` and ``published_command`` (distinct samples answered), ``missed_samples``
  (samples before the newest answered one that no answer came for), ``repeated_answers``,
  ``foreign_commands_seen`` — and ``published_reference``; ``published_estimate`` is 0
  (no observer), and the endpoints it has matched (position writers, command writers,
  reference readers), which the launcher waits for.

It reads both 1 kHz topics reliably (deep queues), so its counts are the rig's view of the
outside node; it is not in the loop, so it runs on the normal scheduler, and takes what has
arrived every `DRAIN_PERIOD_S` (readers of a second node, ``..._reader``, that no executor
dispatches): a callback per message cost it a third of a core, which the outside node
needs on a small host. So its references reach the bag in bursts, up to that late.
"""

from __future__ import annotations

import argparse
import json
import signal
import struct
import sys
import time
from collections.abc import Sequence
from typing import Any

import rclpy
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.signals import SignalHandlerOptions

from rollservo_msgs_util import DEFAULT_EXECUTOR, EXECUTORS
from rollservo_msgs_util.rig.external import (
    EXTERNAL_CONTROLLER,
    STAND_IN_MODULE,
    STAND_IN_NODE,
    STAND_IN_READER,
    external_run_info,
    reference_values,
)
from rollservo_msgs_util.ros import topics
from rollservo_msgs_util.ros.convert import NamedValuesMessage
from rollservo_msgs_util.ros.diagnostics import ERROR, OK, WARN, array, status
from rollservo_msgs_util.ros.lifeline import StopFlag, command_token, die_with_launcher
from rollservo_msgs_util.ros.run_info import read_plant_info
from rollservo_sim.loop import sample_time
from rollservo_sim.scenario import Scenario, load_scenario

_STAMP = struct.Struct("<iI")
_U32 = struct.Struct("<I")
RING = 4096
"""Samples remembered (by index) to tell a repeated message from a new one."""
ACK_TIMEOUT_S = 5.0
"""Lockstep, every `topics.LOCKSTEP_ACK_INTERVAL` references: longest wait for the reliable
readers (the recorder) to acknowledge them, so the writer's history never overwrites one
they have not got, as the nodes do (the stand-in is not in the loop: waiting costs the loop
nothing). Not in real time: readers acknowledge when a heartbeat asks, every 3 s there,
and the wait held the stand-in up for that long."""
SHUTDOWN_ACK_S = 0.5
"""At shutdown: longest wait for the readers of the last messages."""
SILENCE_S = 1.0
"""Position samples coming but no answer for this long: /diagnostics ERROR."""
SPIN_TIMEOUT_S = 0.05
DRAIN_PERIOD_S = 0.01
"""The stand-in takes the samples and commands that have arrived this often."""


class StandInNode(Node):
    """Node ``rollservo_controller_stand_in``: see the module docstring."""

    def __init__(
        self, scenario: Scenario, *, duration_s: float | None, lockstep: bool = False
    ) -> None:
        super().__init__(
            STAND_IN_NODE,
            parameter_overrides=[Parameter("use_sim_time", value=True)] if lockstep else [],
        )
        self.scenario = scenario
        self.duration_s = duration_s
        self.lockstep = lockstep
        self.period_s = scenario.run.control_period_s
        self.period_ns = int(round(self.period_s * 1e9))
        self.stamp_origin_ns: int | None = 0 if lockstep else None
        self._token = command_token()
        self._revision = 0
        token = self._token.encode() + b"\0"
        self._frame_cdr = _U32.pack(len(token)) + token  # frame_id as CDR holds it
        self._positions = [-1] * RING  # sample index per slot
        self._answers = [-1] * RING
        self._newest_answer = -1
        self.samples = self.missed_samples = self.repeated_answers = 0
        self.position_samples = self.repeated_samples = self.samples_before_origin = 0
        self.published_references = self.foreign_commands = self.unindexed_commands = 0
        self._last_answer_rx = self._last_sample_rx = 0
        self._matched: tuple[int, int, int] | None = None
        self._msg_reference = NamedValuesMessage(topics.REFERENCE_FIELDS)
        reference_values(scenario.reference, 0.0)  # its compiled kernel loaded before the run
        self._create_endpoints()
        self._publish_run_info(0)
        self.get_logger().info(
            f"ready: stand-in of an external controller, scenario {scenario.name!r}, "
            f"T = {self.period_s} s"
        )

    def _create_endpoints(self) -> None:
        # the 1 kHz readers on a node no executor spins: `_drain` takes what has arrived
        self._reader = Node(
            STAND_IN_READER,
            context=self.context,
            start_parameter_services=False,
            enable_rosout=False,
        )
        self.pub_reference = topics.publisher(self, topics.REFERENCE, topics.DATA_PUB_QOS)
        self.pub_run_info = topics.publisher(self, topics.RUN_INFO, topics.LATCHED_QOS)
        self.pub_diag = topics.publisher(self, topics.DIAGNOSTICS, topics.DIAGNOSTICS_QOS)
        self.sub_position = topics.subscription(
            self._reader, topics.POSITION, self._on_sample, topics.RECORD_SUB_QOS, raw=True
        )
        self.sub_command = topics.subscription(
            self._reader, topics.COMMAND, self._on_command, topics.RECORD_SUB_QOS, raw=True
        )
        self.sub_plant_info = topics.subscription(
            self, topics.PLANT_INFO, self._on_plant_info, topics.LATCHED_QOS
        )
        clock = topics.wall_clock()
        self.create_timer(DRAIN_PERIOD_S, self._drain, clock=clock)
        self.create_timer(1.0, self._publish_diagnostics, clock=clock)
        self.create_timer(0.1, self._on_match_timer, clock=clock)

    # -- run info -----------------------------------------------------------------------
    def _publish_run_info(self, valid_from_stamp_ns: int) -> None:
        doc = external_run_info(
            self.scenario,
            duration_s=self.duration_s,
            command_token=self._token,
            stamp_origin_ns=self.stamp_origin_ns,
            valid_from_stamp_ns=valid_from_stamp_ns,
            revision=self._revision,
        )
        self.pub_run_info.publish(topics.TYPES[topics.RUN_INFO](data=json.dumps(doc)))

    def _on_plant_info(self, msg) -> None:
        origin = read_plant_info(self.get_logger(), msg.data, self.period_s)
        if origin is not None and origin != self.stamp_origin_ns:
            self.stamp_origin_ns = origin
            self._revision += 1
            self._publish_run_info(origin)
            self._positions = [-1] * RING
            self._answers = [-1] * RING
            self._newest_answer = -1

    # -- 1 kHz --------------------------------------------------------------------------
    def _drain(self) -> None:
        """Handle every command and sample that has arrived (commands first: an answer is
        counted before the sample after it)."""
        for sub, handler in (
            (self.sub_command, self._on_command),
            (self.sub_position, self._on_sample),
        ):
            handle, kind = sub.handle, sub.msg_type
            with handle:
                while (taken := handle.take_message(kind, True)) is not None:
                    handler(taken[0])

    def _index(self, data: bytes) -> int | None:
        """The sample a JointState's stamp names, or None (not a little-endian message,
        t0 not announced yet, off the grid). Only the stamp is read: the stand-in reads
        two 1 kHz topics in Python."""
        origin = self.stamp_origin_ns
        if origin is None or len(data) < 16 or data[:2] != b"\x00\x01":
            return None
        sec, nanosec = _STAMP.unpack_from(data, 4)
        k, rest = divmod(sec * 1_000_000_000 + nanosec - origin, self.period_ns)
        return k if k >= 0 and rest == 0 else None

    def _on_sample(self, data: bytes) -> None:
        self._last_sample_rx = time.monotonic_ns()
        k = self._index(data)
        if k is None:
            self.samples_before_origin += 1
            return
        slot = k % RING
        if self._positions[slot] == k:  # a lockstep plant sent it again
            self.repeated_samples += 1
            return
        self._positions[slot] = k
        self.position_samples += 1
        values = reference_values(self.scenario.reference, sample_time(k, self.period_s))
        stamp = topics.sample_stamp_ns(self.stamp_origin_ns or 0, k, self.period_ns)
        self.pub_reference.publish(self._msg_reference.fill(stamp, values))
        self.published_references += 1
        if self.lockstep and self.published_references % topics.LOCKSTEP_ACK_INTERVAL == 0:
            if not self.pub_reference.wait_for_all_acked(
                Duration(nanoseconds=int(ACK_TIMEOUT_S * 1e9))
            ):
                self.get_logger().error(
                    f"the reliable readers of {topics.REFERENCE} did not acknowledge "
                    f"within {ACK_TIMEOUT_S:g} s"
                )

    def _on_command(self, data: bytes) -> None:
        k = self._index(data)
        if k is None:
            self.unindexed_commands += 1
            return
        if data[12 : 12 + len(self._frame_cdr)] != self._frame_cdr:  # length, text, NUL
            self.foreign_commands += 1
            return
        self._last_answer_rx = time.monotonic_ns()
        newest = self._newest_answer
        if newest - k >= RING:  # too old to tell (the plant refuses it anyway)
            return
        slot = k % RING
        if self._answers[slot] == k:
            self.repeated_answers += 1
            return
        self._answers[slot] = k
        self.samples += 1
        if k > newest:
            self.missed_samples += k - newest - 1
            self._newest_answer = k
        else:  # a late answer to a sample counted as missed
            self.missed_samples -= 1

    # -- diagnostics --------------------------------------------------------------------
    def _matched_now(self) -> tuple[int, int, int]:
        return (
            self.sub_position.get_publisher_count(),
            self.sub_command.get_publisher_count(),
            self.pub_reference.get_subscription_count(),
        )

    def _on_match_timer(self) -> None:
        """Publish at once when the matched endpoints change (the launcher waits for
        them), not only at 1 Hz."""
        matched = self._matched_now()
        if matched != self._matched:
            self._publish_diagnostics()

    def _publish_diagnostics(self, final: bool = False) -> None:
        matched = self._matched = self._matched_now()
        values: dict[str, Any] = {
            "controller": EXTERNAL_CONTROLLER,
            "stand_in": STAND_IN_NODE,
            "samples": self.samples,
            "published_command": self.samples,
            "missed_samples": self.missed_samples,
            "repeated_answers": self.repeated_answers,
            "foreign_commands_seen": self.foreign_commands,
            "unindexed_commands": self.unindexed_commands,
            "injected_missed_samples": 0,
            "resyncs": 0,
            "rt_demotions": 0,
            "kernel_first_calls": 0,
            "position_samples": self.position_samples,
            "repeated_samples": self.repeated_samples,
            "samples_before_origin": self.samples_before_origin,
            "stamp_origin_ns": (
                self.stamp_origin_ns if self.stamp_origin_ns is not None else "not announced"
            ),
            "published_reference": self.published_references,
            "published_estimate": 0,
            "position_writers_matched": matched[0],
            "command_writers_matched": matched[1],
            "reference_readers_matched": matched[2],
            "final": final,
        }
        now = time.monotonic_ns()
        silent_s = (now - self._last_answer_rx) * 1e-9
        sampling = self._last_sample_rx and (now - self._last_sample_rx) * 1e-9 < SILENCE_S
        if not self.samples:
            level, text = WARN, "external controller: no answer seen yet"
        elif sampling and silent_s > SILENCE_S:
            level, text = (
                ERROR,
                f"external controller: no answer with the run's token for {silent_s:.1f} s "
                f"while samples come ({matched[1]} command writers matched)",
            )
        else:
            level, text = OK, "external controller: answering"
        msg = array(
            self.get_clock().now().to_msg(),
            [
                status(
                    f"{topics.CONTROLLER_NODE}: external controller, seen by {STAND_IN_NODE}",
                    topics.CONTROLLER_NODE,
                    level,
                    text,
                    values,
                )
            ],
        )
        self.pub_diag.publish(msg)

    def on_shutdown(self) -> None:
        """What is left to take, final counters, then let the reliable readers (launcher,
        recorder) get the last messages (bounded)."""
        self._drain()
        self._publish_diagnostics(final=True)
        deadline = time.monotonic() + SHUTDOWN_ACK_S
        for pub in (self.pub_reference, self.pub_diag):
            left = max(0.0, deadline - time.monotonic())
            pub.wait_for_all_acked(Duration(nanoseconds=int(left * 1e9)))

    def destroy_node(self) -> None:
        self._reader.destroy_node()
        super().destroy_node()


def _executor(kind: str):
    if kind == "events":
        from rclpy.experimental import EventsExecutor

        return EventsExecutor()
    from rclpy.executors import SingleThreadedExecutor

    return SingleThreadedExecutor()


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog=f"python -m {STAND_IN_MODULE}")
    parser.add_argument("--scenario", required=True, help="scenario name or YAML path")
    parser.add_argument("--duration", type=float, default=None, metavar="S")
    parser.add_argument("--lockstep", action="store_true")
    parser.add_argument("--executor", choices=EXECUTORS, default=DEFAULT_EXECUTOR)
    args = parser.parse_args(argv)
    die_with_launcher(signal.SIGKILL)  # nothing to save once the launcher is gone
    stop = StopFlag()
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    node = executor = None
    try:
        node = StandInNode(
            load_scenario(args.scenario), duration_s=args.duration, lockstep=args.lockstep
        )
        executor = _executor(args.executor)
        executor.add_node(node)
        stop.spinning = True
        while not stop.stop and rclpy.ok():
            executor.spin_once(timeout_sec=SPIN_TIMEOUT_S)
    except KeyboardInterrupt:
        pass
    except ValueError as exc:  # the scenario (ConfigError, ParameterError)
        print(f"{STAND_IN_NODE}: {exc}", file=sys.stderr)
        return 2
    finally:
        stop.spinning = True  # a second signal must not break the clean-up
        if node is not None:
            try:
                node.on_shutdown()
            except Exception as exc:  # noqa: BLE001 - never hide the exit behind cleanup
                print(f"{STAND_IN_NODE}: shutdown failed: {exc}", file=sys.stderr)
        if executor is not None:
            executor.shutdown()
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
