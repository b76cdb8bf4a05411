"""Shared ``main()`` plumbing of the rig nodes: executor choice and the Jazzy shutdown dance."""

from __future__ import annotations

import argparse
import signal
import sys
from collections.abc import Callable, Sequence

import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions
from rclpy.utilities import remove_ros_args

EXECUTORS = ("events", "single")
DEFAULT_EXECUTOR = "events"
"""EventsExecutor: measured lower loop latency, jitter and CPU than SingleThreadedExecutor on
this rig (see RIG_README_SECTION.md and bench/rig_timing.py). Its ``spin()`` busy-loops at
100 % CPU in the rclpy 7.1.x wheel used here and does not return on shutdown, so the nodes
drive it with ``spin_once(timeout)`` in `spin_until_stopped`, which idles at < 1 % CPU."""

SPIN_TIMEOUT_S = 0.05
"""Longest wait inside one ``spin_once``; bounds the reaction to SIGINT/SIGTERM."""


class _StopFlag:
    """SIGINT/SIGTERM set this flag; the spin loop ends within `SPIN_TIMEOUT_S`."""

    def __init__(self) -> None:
        self.stop = False
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self._handler)

    def _handler(self, signum, frame) -> None:  # noqa: ARG002 - signal API
        self.stop = True


def spin_until_stopped(executor, flag: _StopFlag) -> None:
    while not flag.stop and rclpy.ok():
        executor.spin_once(timeout_sec=SPIN_TIMEOUT_S)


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
    parser.add_argument("--rt-priority", type=int, default=0,
                        help="SCHED_FIFO priority 1..99 for the whole process (needs "
                             "CAP_SYS_NICE); 0 keeps the default scheduler")
    return parser.parse_args(argv)


def set_realtime(priority: int, prog: str) -> None:
    """SCHED_FIFO for this process before rclpy starts its threads (they inherit it)."""
    if priority <= 0:
        return
    try:
        import os
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError) as exc:
        print(f"{prog}: real-time priority {priority} not available ({exc}); "
              "running with the default scheduler", file=sys.stderr)


def run_node(prog: str, factory: Callable[[], Node], args: Sequence[str] | None) -> int:
    """Init rclpy, spin the node from `factory` until SIGINT/SIGTERM, clean up; exit code."""
    options = parse_node_args(prog, args)
    set_realtime(options.rt_priority, prog)
    # rclpy's own handlers raise KeyboardInterrupt at arbitrary points (even inside the
    # clean-up); a flag checked between spin_once calls gives an orderly stop instead.
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    flag = _StopFlag()
    node = None
    executor = None
    code = 0
    try:
        node = factory()
        executor = make_executor(options.executor)
        executor.add_node(node)
        spin_until_stopped(executor, flag)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except ValueError as exc:  # configuration errors (ParameterError, ConfigError)
        print(f"{prog}: {exc}", file=sys.stderr)
        code = 2
    finally:
        if node is not None:
            try:
                node.on_shutdown()
            except Exception as exc:  # noqa: BLE001 - never hide the exit behind cleanup
                print(f"{prog}: shutdown hook failed: {exc}", file=sys.stderr)
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # a second Ctrl-C must not break clean-up
        if executor is not None:
            executor.shutdown()
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return code
