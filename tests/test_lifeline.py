"""A rig process does not outlive its launcher, and ends within its deadline after a stop
signal, however its clean-up goes (`rollservo_msgs_util.ros.lifeline`)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

from rollservo_msgs_util.ros.lifeline import EXIT_DEADLINE_S, LAUNCHER_PID_ENV

# minutes in C holding the GIL, never at a point where Python runs a signal handler
HANG_HOLDING_THE_GIL = "sum(range(10**12))"


def _run(script: str, timeout_s: float = 30.0) -> tuple[subprocess.CompletedProcess, float]:
    t0 = time.monotonic()
    proc = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(script)],
        capture_output=True,
        text=True,
        timeout=timeout_s,
    )
    return proc, time.monotonic() - t0


STOPPED = """
import os, signal, time
from rollservo_msgs_util.ros.lifeline import StopFlag
flag = StopFlag()
flag.spinning = True  # as in a node's spin loop
os.kill(os.getpid(), signal.SIGTERM)
assert flag.stop
"""
"""The start of a script: a process with a node's stop flag takes SIGTERM."""


def test_a_clean_up_that_hangs_holding_the_gil_is_ended_with_its_stacks_after_a_stop():
    script = STOPPED + HANG_HOLDING_THE_GIL
    proc, elapsed = _run(script)
    assert proc.returncode == 1, proc.stderr
    assert "Timeout" in proc.stderr, proc.stderr
    hang_line = script.splitlines().index(HANG_HOLDING_THE_GIL) + 1
    assert f'"<string>", line {hang_line}' in proc.stderr, proc.stderr
    assert EXIT_DEADLINE_S - 0.1 <= elapsed < EXIT_DEADLINE_S + 10.0


def test_a_second_stop_signal_does_not_postpone_the_deadline():
    proc, elapsed = _run(
        STOPPED
        + f"time.sleep({EXIT_DEADLINE_S} - 0.5)\n"
        + "os.kill(os.getpid(), signal.SIGINT)\n"
        + HANG_HOLDING_THE_GIL
    )
    assert proc.returncode == 1, proc.stderr
    # one deadline from the first signal (about 3.2 s), not from the second (5.7 s)
    assert elapsed < EXIT_DEADLINE_S + 1.25, elapsed


def test_without_a_stop_signal_nothing_is_armed():
    proc, _ = _run(
        f"""
        import time
        from rollservo_msgs_util.ros.lifeline import StopFlag
        flag = StopFlag()
        time.sleep({EXIT_DEADLINE_S} + 0.5)
        print("ran to the end")
        """
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout == "ran to the end\n"


def test_the_alarm_ends_a_hang_the_stack_dump_does_not_reach():
    proc, elapsed = _run(
        """
        import faulthandler, time
        from rollservo_msgs_util.ros.lifeline import exit_by_deadline
        exit_by_deadline(0.5)
        faulthandler.cancel_dump_traceback_later()  # as after the interpreter's finalization
        time.sleep(30)
        """
    )
    assert proc.returncode == -signal.SIGALRM, proc.stderr
    assert elapsed < 10.0, elapsed


def _running(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat[stat.rindex(")") + 2] != "Z"


def test_a_node_busy_holding_the_gil_dies_with_its_killed_launcher():
    """A node's stop handler cannot run while its main thread is stuck in native code
    holding the GIL: SIGTERM from the lifeline would be taken and never acted on (once in
    CI a lockstep controller took its lifeline's SIGTERM and kept its main thread busy
    for 50 min; where it was stuck was not caught)."""
    child = textwrap.dedent(
        f"""
        import signal
        from rollservo_msgs_util.ros.lifeline import StopFlag, die_with_launcher
        StopFlag().spinning = True
        assert die_with_launcher(signal.SIGKILL)
        print("tied", flush=True)
        {HANG_HOLDING_THE_GIL}
        """
    )
    launcher = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import os, subprocess, sys\n"
            f"env = {{**os.environ, {LAUNCHER_PID_ENV!r}: str(os.getpid())}}\n"
            "proc = subprocess.Popen([sys.executable, '-c', sys.argv[1]], env=env)\n"
            "print(proc.pid, flush=True)\n"
            "proc.wait()\n",
            child,
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    node = None
    try:
        node = int(launcher.stdout.readline())
        assert launcher.stdout.readline() == "tied\n"  # the child's stdout is inherited
        assert _running(node)
        os.kill(launcher.pid, signal.SIGKILL)
        launcher.wait(timeout=10)
        t0 = time.monotonic()
        while _running(node) and time.monotonic() < t0 + 10.0:
            time.sleep(0.01)
        assert not _running(node)
    finally:
        launcher.kill()
        if node is not None and _running(node):
            os.kill(node, signal.SIGKILL)
