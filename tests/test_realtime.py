"""`rollservo_msgs_util.ros.realtime`: only the threads asked for are real-time, and the
watchdog takes real-time priority away from a thread that spins."""

from __future__ import annotations

import os
import threading
import time

import pytest

from rollservo_msgs_util.ros import realtime
from rollservo_msgs_util.ros.realtime import LoopRealtime, thread_stats


def _fifo_permitted() -> bool:
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
    except (OSError, AttributeError):
        return False
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    return True


needs_fifo = pytest.mark.skipif(
    not _fifo_permitted(), reason="SCHED_FIFO not permitted (needs root/CAP_SYS_NICE)"
)


def _policy(tid: int) -> int:
    return next(s.policy for s in thread_stats() if s.tid == tid)


def test_thread_stats_lists_this_thread_with_its_cpu_time_and_policy():
    me = threading.get_native_id()
    deadline = time.thread_time() + 0.05
    while time.thread_time() < deadline:
        pass
    stats = {s.tid: s for s in thread_stats()}
    assert stats[me].policy == os.SCHED_OTHER
    assert stats[me].cpu_s >= 0.04


@needs_fifo
def test_watchdog_demotes_a_spinning_real_time_thread(monkeypatch):
    monkeypatch.setattr(realtime, "SPIN_WINDOW_S", 1.0)
    monkeypatch.setattr(realtime, "WATCHDOG_INTERVAL_S", 0.1)
    started, stop = threading.Event(), threading.Event()
    tid = []

    def spin() -> None:
        tid.append(threading.get_native_id())
        started.set()
        end = time.monotonic() + 10.0  # bounded even if the watchdog failed
        while not stop.is_set() and time.monotonic() < end:
            pass

    spinner = threading.Thread(target=spin, daemon=True)
    spinner.start()
    started.wait()
    guard = LoopRealtime(1, "test")
    try:
        assert guard.promote({tid[0]})
        assert _policy(tid[0]) == os.SCHED_FIFO
        deadline = time.monotonic() + 8.0
        while guard.demotions == 0 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert guard.demotions == 1
        assert _policy(tid[0]) == os.SCHED_OTHER
    finally:
        stop.set()
        guard.stop()
        spinner.join()


@needs_fifo
def test_watchdog_leaves_a_real_time_thread_that_mostly_sleeps(monkeypatch):
    monkeypatch.setattr(realtime, "SPIN_WINDOW_S", 0.5)
    monkeypatch.setattr(realtime, "WATCHDOG_INTERVAL_S", 0.1)
    stop = threading.Event()
    tid = []

    def tick() -> None:  # 1 kHz, ~20 % busy: a loop thread
        tid.append(threading.get_native_id())
        while not stop.is_set():
            end = time.perf_counter() + 0.0002
            while time.perf_counter() < end:
                pass
            time.sleep(0.0008)

    worker = threading.Thread(target=tick, daemon=True)
    worker.start()
    while not tid:
        time.sleep(0.001)
    guard = LoopRealtime(1, "test")
    try:
        assert guard.promote({tid[0]})
        time.sleep(1.5)  # three watchdog windows
        assert guard.demotions == 0
        assert _policy(tid[0]) == os.SCHED_FIFO
    finally:
        stop.set()
        guard.stop()
        worker.join()


@needs_fifo
def test_a_thread_that_inherited_real_time_priority_is_put_back_at_once(monkeypatch):
    monkeypatch.setattr(realtime, "WATCHDOG_INTERVAL_S", 0.05)
    stop = threading.Event()
    tid = []

    def idle() -> None:
        tid.append(threading.get_native_id())
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))  # as if inherited
        stop.wait(10.0)

    guard = LoopRealtime(1, "test")
    try:
        assert guard.promote(set())
        worker = threading.Thread(target=idle, daemon=True)
        worker.start()
        deadline = time.monotonic() + 5.0
        while (not tid or _policy(tid[0]) != os.SCHED_OTHER) and time.monotonic() < deadline:
            time.sleep(0.02)
        assert _policy(tid[0]) == os.SCHED_OTHER
        assert guard.demotions == 0  # a warning, not a spinning thread
    finally:
        stop.set()
        guard.stop()
