"""What a launcher hands its children: a lifeline (they never outlive it, Linux
parent-death signal) and the run's command token (only the paired controller's valve
commands are applied).

The launcher puts its pid in ``ROLLSERVO_LAUNCHER_PID`` of every child it starts; each child
calls `die_with_launcher` first thing. The kernel then sends the child SIGTERM when the
launcher ends for any reason — SIGKILL, a closed terminal, a crash — and the child stops as
it does on a user's SIGTERM (the recorder closes its bag first). A node started by hand
(no variable set) is not tied to anything.

``ROLLSERVO_COMMAND_TOKEN`` (a random hex string per run, in the environment only, not on
the ROS graph) is written by the controller in ``header.frame_id`` of every valve command;
the plant applies only commands that carry it (`rollservo_msgs_util.nodes.plant`).
"""

from __future__ import annotations

import ctypes
import os
import secrets
import signal
import sys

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
waits for ``go`` on its stdin before it joins the ROS graph (`pass_start_gate`)."""


def pass_start_gate() -> bool:
    """With `START_GATE_ENV` set: block until the launcher writes ``go`` on stdin; False
    if it closes stdin instead (it will not start this rig: the node should exit). The
    launcher spawns its nodes before its domain check so that their start-up (the
    interpreter and imports, about 1 s) overlaps the check's discovery window."""
    if os.environ.pop(START_GATE_ENV, None) != "1":
        return True
    try:
        go = sys.stdin.readline().strip() == "go"
    except KeyboardInterrupt:
        go = False
    if not go:  # exiting: the launcher's SIGINT may follow at once, mid interpreter exit
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    return go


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
