"""The launcher's child processes: each in its own session, stopped by a signal and killed
if it does not exit in time."""

from __future__ import annotations

import signal
import subprocess
from collections.abc import Mapping, Sequence
from typing import IO


def spawn_child(
    argv: Sequence[str],
    *,
    env: Mapping[str, str],
    stdout: int | IO | None = None,
    stderr: int | IO | None = None,
    stdin: int | IO | None = None,
    pass_fds: Sequence[int] = (),
) -> subprocess.Popen:
    """Start `argv` in its own session.

    Own session: a terminal Ctrl-C reaches only the launcher, which stops the children in
    order (nodes first, recorder last).
    """
    return subprocess.Popen(
        list(argv),
        env=env,
        stdin=stdin,
        stdout=stdout,
        stderr=stderr,
        pass_fds=tuple(pass_fds),
        start_new_session=True,
    )


def tell_child(proc: subprocess.Popen, line: str) -> None:
    """Write `line` to the stdin pipe of `proc`; nothing if it is gone (its exit is seen
    where the launcher polls it)."""
    assert proc.stdin is not None, "spawned without a stdin pipe"
    try:
        proc.stdin.write(f"{line}\n".encode())
        proc.stdin.flush()
    except OSError:
        pass


def end_child(proc: subprocess.Popen, timeout_s: float) -> int | None:
    """Close the stdin pipe of `proc` (its word to exit by itself), wait up to `timeout_s`,
    then `stop_child` it; its exit code."""
    if proc.stdin is not None:
        try:
            proc.stdin.close()
        except OSError:
            pass
        proc.stdin = None
    try:
        proc.wait(timeout_s)
    except subprocess.TimeoutExpired:
        pass
    return stop_child(proc, signal.SIGINT, timeout_s)


def stop_child(proc: subprocess.Popen | None, sig: int, timeout_s: float) -> int | None:
    """Send `sig` to `proc` if it still runs, kill it if it has not exited `timeout_s`
    later; its exit code (None: no process)."""
    if proc is None:
        return None
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode
