"""Shared ``main()`` plumbing of the rig nodes: executor choice and the Jazzy shutdown dance."""

from __future__ import annotations

import argparse
import gc
import queue
import signal
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from typing import Protocol, cast

import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.publisher import Publisher
from rclpy.signals import SignalHandlerOptions
from rclpy.utilities import remove_ros_args

from rollservo_controller.plugins import PluginError
from rollservo_msgs_util import DEFAULT_EXECUTOR, EXECUTORS
from rollservo_msgs_util.ros.lifeline import (
    CASES_WORD,
    CaseChannel,
    StopFlag,
    die_with_launcher,
    pass_start_gate,
)
from rollservo_msgs_util.ros.realtime import LoopRealtime, lock_memory, thread_ids

SPIN_TIMEOUT_S = 0.05
"""Longest wait inside one ``spin_once``; bounds the reaction to SIGINT/SIGTERM."""
SHUTDOWN_ACK_BUDGET_S = 0.5
"""Longest wait at shutdown for reliable readers to acknowledge the last messages (all
publishers together): a node exits within 1 s of SIGINT/SIGTERM, whoever is still reading."""


class RigNodeHooks(Protocol):
    """What `run_node` uses of a rig node besides the `Node` API (duck-typed: the nodes
    subclass `Node` only; optional hooks ``failure`` and ``next_deadline_ns`` are looked up
    with ``getattr``)."""

    realtime: LoopRealtime | None

    def on_shutdown(self) -> None: ...


class DeadlineHooks(Protocol):
    """A node with a ``next_deadline_ns()`` also has ``on_deadline`` (`spin_until_stopped`)."""

    def next_deadline_ns(self) -> int | None: ...

    def on_deadline(self, now: int) -> None: ...


def wait_acknowledged(
    publishers: Iterable[Publisher], timeout_s: float = SHUTDOWN_ACK_BUDGET_S
) -> str | None:
    """Wait until the reliable readers of `publishers` acknowledged all they were sent,
    within one shared `timeout_s` (lockstep pacing; at shutdown, so the last samples reach
    the launcher and the recorder before the writers go away); None, or the topic whose
    readers did not."""
    from rclpy.duration import Duration

    deadline = time.monotonic() + timeout_s
    for pub in publishers:
        left = max(0.0, deadline - time.monotonic())
        if not pub.wait_for_all_acked(Duration(nanoseconds=int(left * 1e9))):
            return pub.topic_name
    return None


def spin_until_stopped(
    executor, flag: StopFlag, node: Node, until: Callable[[], bool] | None = None
) -> None:
    """Spin until a signal, until the node sets ``failure`` (a reason: the run failed) or
    until `until()` (the launcher ended a case);
    a node with ``next_deadline_ns()`` (monotonic ns or None) has ``on_deadline(now_ns)``
    called when it passes, from this same thread.

    The plant's 1 kHz tick is such a deadline, not an rclpy timer: the EventsExecutor's
    timer thread cost 8 % of a core at 1 kHz, and waking the loop thread from it added its
    own wake-up latency; here the loop thread sleeps in ``spin_once`` until exactly the
    deadline (or a message).
    """
    deadline_of = getattr(node, "next_deadline_ns", None)
    deadline_node = cast(DeadlineHooks, node)  # typing only: on_deadline when deadline_of
    while (
        not flag.stop
        and rclpy.ok()
        and not getattr(node, "failure", None)
        and not (until is not None and until())
    ):
        deadline = deadline_of() if deadline_of is not None else None
        if deadline is None:
            executor.spin_once(timeout_sec=SPIN_TIMEOUT_S)
            continue
        wait_ns = deadline - time.monotonic_ns()
        if wait_ns > 0:
            executor.spin_once(timeout_sec=min(SPIN_TIMEOUT_S, wait_ns * 1e-9))
        now = time.monotonic_ns()
        if now >= deadline:
            deadline_node.on_deadline(now)


def make_executor(kind: str):
    if kind == "events":
        from rclpy.experimental import EventsExecutor

        return EventsExecutor()
    if kind == "single":
        return SingleThreadedExecutor()
    raise ValueError(f"executor must be one of {', '.join(EXECUTORS)}, got {kind!r}")


def parse_node_args(prog: str, args: Sequence[str] | None) -> argparse.Namespace:
    """Non-ROS command-line options of a node (everything before ``--ros-args``)."""
    argv = remove_ros_args(list(sys.argv if args is None else args))[1:]
    parser = argparse.ArgumentParser(prog=prog)
    parser.add_argument("--executor", choices=EXECUTORS, default=DEFAULT_EXECUTOR)
    parser.add_argument(
        "--rt-priority",
        type=int,
        default=0,
        choices=range(0, 99),
        metavar="0..98",
        help="SCHED_FIFO priority of the loop threads only (the executor's; "
        "needs CAP_SYS_NICE; rollservo_msgs_util.ros.realtime); 0 keeps the "
        "normal scheduler",
    )
    return parser.parse_args(argv)


def run_node(
    prog: str, factory: Callable[[list[str] | None], Node], args: Sequence[str] | None
) -> int:
    """Init rclpy, spin the node from `factory` until SIGINT/SIGTERM, clean up; exit code.

    Started by a launcher for many cases (its start gate says
    `rollservo_msgs_util.ros.lifeline.CASES_WORD`), the process builds one node per case
    from the case's ROS arguments (``factory(cli_args)``) and runs it until the launcher
    ends the case: the interpreter, the imports, the compiled kernels and the DDS
    participant are paid for once.
    """
    options = parse_node_args(prog, args)
    # rclpy's own handlers raise KeyboardInterrupt at arbitrary points (even inside the
    # clean-up); a flag checked between spin_once calls gives an orderly stop instead.
    die_with_launcher(signal.SIGKILL)  # nothing to save once the launcher is gone
    word = pass_start_gate()
    if word is None:  # the launcher will not start this rig
        return 0
    rclpy.init(
        args=None if args is None else list(args), signal_handler_options=SignalHandlerOptions.NO
    )
    flag = StopFlag()
    try:
        if word == CASES_WORD:
            return _serve_cases(prog, factory, options, flag)
        return _run_one(prog, lambda: factory(None), options, flag)
    finally:
        rclpy.try_shutdown()


def _serve_cases(
    prog: str,
    factory: Callable[[list[str] | None], Node],
    options: argparse.Namespace,
    flag: StopFlag,
) -> int:
    """One node per case the launcher sends (`CaseChannel`), until it closes stdin."""
    channel = CaseChannel()
    while not flag.stop:
        try:
            cli_args = channel.next_case(SPIN_TIMEOUT_S)
        except queue.Empty:
            continue
        except KeyboardInterrupt:
            break
        if cli_args is None:
            break
        # the launcher's "end" (or EOF) ends the case; the next `next_case` skips it
        code = _run_one(prog, lambda: factory(cli_args), options, flag, until=channel.pending)
        channel.done(code)
    return 0


def _run_one(
    prog: str,
    make_node: Callable[[], Node],
    options: argparse.Namespace,
    flag: StopFlag,
    *,
    until: Callable[[], bool] | None = None,
) -> int:
    """Build a node, spin it until a signal, a failure or `until()`; its exit code."""
    node = None
    executor = None
    realtime = None
    code = 0
    flag.spinning = False
    try:
        node = make_node()
        before = thread_ids()
        executor = make_executor(options.executor)
        executor.add_node(node)
        executor.spin_once(timeout_sec=0.0)  # the executor's own threads exist from here
        # everything alive now (rclpy, numba, numpy, the node) lives until exit: keep it out
        # of the cyclic GC, whose full passes over it stalled the loop for 10-20 ms
        gc.freeze()
        lock_memory(prog)
        realtime = cast(RigNodeHooks, node).realtime = LoopRealtime(options.rt_priority, prog)
        realtime.promote_loop(before)
        flag.spinning = True
        if not flag.stop:
            spin_until_stopped(executor, flag, node, until)
        failure = getattr(node, "failure", None)
        if failure:
            print(f"{prog}: {failure}", file=sys.stderr, flush=True)
            code = 1
    except (KeyboardInterrupt, ExternalShutdownException):
        flag.stop = True
    except PluginError as exc:  # a controller plugin failed in a step: the run fails
        print(f"{prog}: {exc}", file=sys.stderr, flush=True)
        code = 1
    except ValueError as exc:  # configuration errors (ParameterError, ConfigError)
        print(f"{prog}: {exc}", file=sys.stderr, flush=True)
        code = 2
    finally:
        if realtime is not None:
            realtime.stop()
        if node is not None:
            try:
                cast(RigNodeHooks, node).on_shutdown()
            except Exception as exc:  # noqa: BLE001 - never hide the exit behind cleanup
                print(f"{prog}: shutdown hook failed: {exc}", file=sys.stderr)
        flag.spinning = True  # a second signal must not break the clean-up
        if executor is not None:
            executor.shutdown()
        if node is not None:
            node.destroy_node()
    return code
