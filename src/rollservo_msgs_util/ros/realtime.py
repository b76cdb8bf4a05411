"""Real-time priority for the loop threads of a rig node, with a watchdog.

Why only some threads (measured on this 2-core host, docs/design/realtime_threads.md): with the
whole process at SCHED_FIFO, every Fast DDS thread inherited it; when a reader fell behind,
the writer's asynchronous send thread (``dds.asyn``) and the executor spun at real-time
priority, starved the readers they were waiting for, and locked the host up. So only the
threads on the control loop's path are promoted — the thread that spins the executor and
the threads the executor starts (the EventsExecutor's timer thread) and the Fast DDS
threads the loop waits on (`LOOP_DDS_THREAD`: reception, timed events) — and every other
thread (``dds.asyn``, the asynchronous sender, ``dds.shm.wdog``, Python's own) keeps the
normal scheduler.

`LoopRealtime.promote_loop()` is called by a node once it and its executor exist and have
spun once (so the threads they start lazily exist); the bag recorder promotes only its
Fast DDS reception and event threads (`LoopRealtime.promote`), so DDS never stops
acknowledging while its Python thread catches up. Its watchdog thread (SCHED_FIFO, one priority
above the loop, so a spinning loop cannot starve it) reads ``/proc/self/task/*/stat``
every `WATCHDOG_INTERVAL_S`:

* a real-time thread that used more than `SPIN_LIMIT` of a core over `SPIN_WINDOW_S` is
  spinning: it is put back on the normal scheduler, and one ``error:`` line names it;
* a real-time thread outside the promoted set (e.g. started later by the loop thread, which
  it inherited SCHED_FIFO from) is put back on the normal scheduler at once (a warning).

`demotions` counts the first kind; the nodes publish it on /diagnostics
(``rt_demotions``) and ``run_rig.py`` treats a run with demotions as untrustworthy.
"""

from __future__ import annotations

import os
import re
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass

WATCHDOG_INTERVAL_S = 0.5
SPIN_WINDOW_S = 2.0
SPIN_LIMIT = 0.9
"""Share of one core over `SPIN_WINDOW_S` above which a real-time thread counts as spinning
(the plant's loop thread uses about 0.4)."""

LOOP_DDS_THREAD = re.compile(r"dds\.((shm|udp)\.\d+|ev\.\d+)")
"""Fast DDS threads the loop waits on: reception (one per listening port: samples,
commands, acknowledgements) and timed events (heartbeats), which hold the writer's lock
that ``publish`` takes; at the normal priority a preempted one stalled the loop ~6 ms."""

_MCL_CURRENT, _MCL_FUTURE = 1, 2
_CLOCK_TICKS = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


@dataclass(frozen=True)
class ThreadStat:
    """One line of ``/proc/self/task/<tid>/stat``: name, CPU time (s), scheduling policy."""

    tid: int
    name: str
    cpu_s: float
    policy: int


def thread_ids() -> set[int]:
    """Thread ids of this process."""
    return {int(t) for t in os.listdir("/proc/self/task")}


def thread_stats() -> list[ThreadStat]:
    """`ThreadStat` of every thread of this process (threads that just exited are skipped)."""
    stats = []
    for tid in thread_ids():
        try:
            with open(f"/proc/self/task/{tid}/stat", encoding="ascii", errors="replace") as f:
                text = f.read()
        except OSError:
            continue
        name = text[text.index("(") + 1 : text.rindex(")")]
        fields = text[text.rindex(")") + 2 :].split()
        # fields[0] is field 3 (state): utime = 14, stime = 15, policy = 41
        cpu = (int(fields[11]) + int(fields[12])) / _CLOCK_TICKS
        stats.append(ThreadStat(tid, name, cpu, int(fields[38])))
    return stats


def lock_memory(prog: str) -> bool:
    """``mlockall(MCL_CURRENT | MCL_FUTURE)``: no page of this process is paged out.

    Without it, this VM's memory reclaim (``kdamond``, DAMON ``pageout``) dropped library
    code pages the loop uses now and then; the next use was a major page fault of several ms
    in a real-time thread. Returns False (and prints why) if not permitted.
    """
    import ctypes
    import ctypes.util

    libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
    if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) != 0:
        err = ctypes.get_errno()
        print(
            f"{prog}: warning: mlockall failed ({os.strerror(err)}); pages may be paged "
            "out under memory pressure",
            file=sys.stderr,
            flush=True,
        )
        return False
    return True


def fifo_refusal(priority: int) -> str | None:
    """Why SCHED_FIFO at `priority` is not granted to this process (None: it is), found by
    asking for it on a short-lived thread that gives it back at once."""
    result: list[str | None] = [None]

    def attempt() -> None:
        tid = threading.get_native_id()
        try:
            _set_fifo(tid, priority)
        except (OSError, AttributeError) as exc:
            result[0] = str(exc)
        else:
            _set_normal(tid)

    thread = threading.Thread(target=attempt, name="rt-probe")
    thread.start()
    thread.join()
    return result[0]


REALTIME_HELP = (
    "grant it with an rtprio limit (/etc/security/limits.d: '@realtime - rtprio "
    "98', then join the group and log in again; check 'ulimit -r'), "
    "CAP_SYS_NICE (setcap, or a container's --cap-add=SYS_NICE and --ulimit "
    "rtprio=98), or run as root; see docs/realtime.md"
)
"""What a user without real-time rights can do (printed by the launcher)."""


def _set_fifo(tid: int, priority: int) -> None:
    os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))


def _set_normal(tid: int) -> None:
    os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))


class LoopRealtime:
    """SCHED_FIFO for the loop threads of one process, and the watchdog described above.

    Parameters
    ----------
    priority : int
        SCHED_FIFO priority 1..98 of the loop threads; 0 disables everything.
    prog : str
        Name used in the printed lines.
    """

    def __init__(self, priority: int, prog: str) -> None:
        self.priority = int(priority)
        self.prog = prog
        self.promoted: set[int] = set()
        self.demotions = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def promote(self, threads: set[int]) -> bool:
        """Promote `threads` and this process's `LOOP_DDS_THREAD` threads; start the
        watchdog. Returns False (and prints why) if SCHED_FIFO is not permitted here."""
        if self.priority <= 0:
            return False
        wanted = set(threads) | {
            s.tid for s in thread_stats() if LOOP_DDS_THREAD.fullmatch(s.name)
        }
        try:
            for tid in sorted(wanted):
                _set_fifo(tid, self.priority)
        except (OSError, AttributeError) as exc:
            for tid in wanted:
                try:
                    _set_normal(tid)
                except OSError:
                    pass
            print(
                f"{self.prog}: real-time priority {self.priority} not available ({exc}); "
                "running with the normal scheduler",
                file=sys.stderr,
                flush=True,
            )
            return False
        self.promoted = wanted
        self._thread = threading.Thread(target=self._watch, name="rt-watchdog", daemon=True)
        self._thread.start()
        return True

    def promote_loop(self, threads_before_executor: set[int]) -> bool:
        """`promote` the calling thread (it spins the executor) and the threads started
        since `threads_before_executor` (`thread_ids()` taken before the executor was
        made) that are not Fast DDS's."""
        loop = threading.get_native_id()
        started = {
            s.tid
            for s in thread_stats()
            if s.tid not in threads_before_executor and not s.name.startswith("dds.")
        }
        return self.promote({loop} | started)

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)

    def _watch(self) -> None:
        me = threading.get_native_id()
        try:
            _set_fifo(me, min(self.priority + 1, 99))
        except OSError:
            pass
        history: dict[int, deque[tuple[float, float]]] = {}
        while not self._stop.wait(WATCHDOG_INTERVAL_S):
            now = time.monotonic()
            for st in thread_stats():
                if st.tid == me or st.policy not in (os.SCHED_FIFO, os.SCHED_RR):
                    history.pop(st.tid, None)
                    continue
                if st.tid not in self.promoted:
                    self._demote(st, "was not promoted (inherited real-time priority)")
                    continue
                h = history.setdefault(st.tid, deque())
                h.append((now, st.cpu_s))
                while len(h) > 1 and now - h[0][0] > SPIN_WINDOW_S:
                    h.popleft()
                span = now - h[0][0]
                if span >= SPIN_WINDOW_S - WATCHDOG_INTERVAL_S:
                    share = (st.cpu_s - h[0][1]) / span
                    if share > SPIN_LIMIT:
                        self.demotions += 1
                        self._demote(
                            st, f"used {share:.0%} of a core for {span:.1f} s", error=True
                        )
                        history.pop(st.tid, None)

    def _demote(self, st: ThreadStat, why: str, *, error: bool = False) -> None:
        try:
            _set_normal(st.tid)
        except OSError:
            return  # exited meanwhile
        self.promoted.discard(st.tid)
        kind = "error" if error else "warning"
        print(
            f"{self.prog}: {kind}: real-time watchdog: thread {st.name!r} (tid {st.tid}) "
            f"{why} at SCHED_FIFO {self.priority}: moved to the normal scheduler",
            file=sys.stderr,
            flush=True,
        )
