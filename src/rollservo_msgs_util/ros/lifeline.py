"""What a launcher hands its children: a lifeline (they never outlive it, Linux
parent-death signal) and the run's command token (only the paired controller's valve
commands are applied).

The launcher puts its pid in ``ROLLSERVO_LAUNCHER_PID`` of every child it starts; each child
calls `die_with_launcher` first thing. The kernel then signals the child when the
launcher ends for any reason — SIGKILL, a crash — however busy the child is: the recorder
gets SIGTERM and closes its bag; the plant and the controller get SIGKILL (nothing of
theirs is left to save once the launcher is gone, and no clean-up can hang). A node
started by hand (no variable set) is not tied to anything. A stop signal (`StopFlag`)
also arms a deadline for the process's exit (`exit_by_deadline`).

``ROLLSERVO_COMMAND_TOKEN`` (a random hex string per run, in the environment only, not on
the ROS graph) is written by the controller in ``header.frame_id`` of every valve command;
the plant applies only commands that carry it (`rollservo_msgs_util.nodes.plant`).
"""

from __future__ import annotations

import ctypes
import faulthandler
import json
import math
import os
import queue
import secrets
import signal
import sys
import threading

LAUNCHER_PID_ENV = "ROLLSERVO_LAUNCHER_PID"
COMMAND_TOKEN_ENV = "ROLLSERVO_COMMAND_TOKEN"
_PR_SET_PDEATHSIG = 1


def launcher_env(env: dict[str, str]) -> dict[str, str]:
    """`env` with this process named as the launcher of the children started with it, and
    a fresh command token (unless `env` has one: two hosts share theirs)."""
    return {COMMAND_TOKEN_ENV: secrets.token_hex(8), **env, LAUNCHER_PID_ENV: str(os.getpid())}


def command_token() -> str:
    """This run's command token; empty if none was given (any writer's commands apply)."""
    return os.environ.get(COMMAND_TOKEN_ENV, "")


START_GATE_ENV = "ROLLSERVO_START_GATE"
"""Set (to 1) by the launcher for a node it starts early: the node imports its code, then
waits on its stdin for the launcher's word before it joins the ROS graph
(`pass_start_gate`)."""
CASES_WORD = "cases"
"""The start-gate word of a node that serves cases (`CaseChannel`), not one run."""
STATUS_FD_ENV = "ROLLSERVO_STATUS_FD"
"""File descriptor (inherited) on which a case-serving node reports each case's end."""


def pass_start_gate() -> str | None:
    """With `START_GATE_ENV` set: block until the launcher writes its word on stdin and
    return it: ``go`` (run once), `CASES_WORD` (serve cases, `CaseChannel`), or None if it
    closes stdin instead (it will not start this rig: the node should exit). Without the
    variable (a node started by hand): ``go`` at once. The launcher spawns its nodes
    before its domain check so that their start-up (the interpreter and imports, about
    1 s) overlaps the check's discovery window."""
    if os.environ.pop(START_GATE_ENV, None) != "1":
        return "go"
    try:
        word = sys.stdin.readline().strip()
    except KeyboardInterrupt:
        word = ""
    return word if word in ("go", CASES_WORD) else None


class CaseChannel:
    """A case-serving node's side of its launcher's pipes: ``case <JSON list of ROS
    arguments>`` then ``end`` on stdin for each case (read by a thread, so a node can
    spin while waiting), ``done <exit code>`` back on `STATUS_FD_ENV` after it. End of
    stdin: no more cases."""

    def __init__(self) -> None:
        self._lines: queue.Queue[str | None] = queue.Queue()
        self._status = os.fdopen(int(os.environ[STATUS_FD_ENV]), "w", buffering=1)
        threading.Thread(target=self._read, name="case-channel", daemon=True).start()

    def _read(self) -> None:
        for line in sys.stdin:
            self._lines.put(line.strip())
        self._lines.put(None)

    def pending(self) -> bool:
        """True once the launcher has said something (``end`` of the case, or EOF)."""
        return not self._lines.empty()

    def next_case(self, timeout_s: float) -> list[str] | None:
        """The ROS arguments of the next case; None at the end of stdin. Raises
        `queue.Empty` after `timeout_s` without a line (so signals are seen)."""
        while True:
            line = self._lines.get(timeout=timeout_s)
            if line is None:
                return None
            word, _, rest = line.partition(" ")
            if word == "case":
                return [str(a) for a in json.loads(rest)]
            # an "end" with no case running: nothing to end

    def done(self, code: int) -> None:
        """Report that the case ended (the launcher ended it, or it failed: then at once),
        with the code a one-run node would have exited with."""
        try:
            self._status.write(f"done {code}\n")
        except OSError:  # the launcher is gone: the lifeline ends this process
            pass


def die_with_launcher(sig: int = signal.SIGTERM) -> bool:
    """Have `sig` sent to this process when its launcher exits; True if tied to one.

    If the launcher is already gone (it died between fork and here) `sig` is sent now.
    """
    launcher = os.environ.get(LAUNCHER_PID_ENV)
    if not launcher:
        return False
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(_PR_SET_PDEATHSIG, int(sig), 0, 0, 0) != 0:
        raise OSError(ctypes.get_errno(), "prctl(PR_SET_PDEATHSIG) failed")
    if os.getppid() != int(launcher):
        os.kill(os.getpid(), sig)
    return True


def exit_by_deadline(seconds: float) -> None:
    """Make sure this process ends within `seconds` (plus 2 s) from now, however its
    clean-up goes: at `seconds` `faulthandler` writes every thread's stack to stderr (the
    process's log) and exits with code 1, from a C thread that needs no GIL; SIGALRM
    (default action: terminate) backs it up for a hang after the interpreter's own
    finalization (native destructors of the middleware). Arming again restarts both."""
    faulthandler.dump_traceback_later(seconds, exit=True)
    signal.alarm(math.ceil(seconds) + 2)


STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
EXIT_DEADLINE_S = 3.0
"""A node still running this long after its first stop signal is ended by force, its
threads' stacks in its log (`exit_by_deadline`); an orderly stop takes 0.7-1.1 s."""


class StopFlag:
    """SIGINT/SIGTERM/SIGHUP set this flag (a node's spin loop checks it between waits);
    before the loop runs (``spinning`` False: start-up, parameters, numba kernels) a signal
    also interrupts at once. The first signal arms `exit_by_deadline` (`EXIT_DEADLINE_S`):
    a shutdown stuck in the middleware cannot keep the process past its launcher."""

    def __init__(self) -> None:
        self.stop = False
        self.spinning = False
        for sig in STOP_SIGNALS:
            signal.signal(sig, self._handler)

    def _handler(self, signum, frame) -> None:  # noqa: ARG002 - signal API
        if not self.stop:
            exit_by_deadline(EXIT_DEADLINE_S)
        self.stop = True
        if not self.spinning:
            raise KeyboardInterrupt
