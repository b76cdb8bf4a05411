"""The rig's bag recorder process (``python -m rollservo_msgs_util record``):
start, READY, catch-up with the publishers' counts, finish and its result.

`RecorderProcess` is one recorder run; `rollservo_msgs_util.rig.rig.Rig` holds one
(``rig.recorder``) and calls it.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rollservo_msgs_util.rig.children import end_child, spawn_child, stop_child, tell_child
from rollservo_msgs_util.ros import topics


RECORDER_READY_TIMEOUT_S = 30.0
"""How long the recorder gets to print READY."""
RECORDER_QUEUE_DEPTH = 10000
"""Recorder subscription depth: 10 s per 1 kHz topic, so a recorder starved for a while on
a busy host (its Python executor falls behind while DDS keeps receiving) loses nothing."""
RECORDER_FLUSH_INTERVAL_S = 0.1
"""Recorder flush period: a kill -9 loses at most this plus the recorder's backlog."""
RECORDER_FILE_DURATION_S = 600.0
"""The rig's bags are split into MCAP files of this many seconds: the writer keeps an index
entry per flushed chunk until its file is finished (measured: +27 MB an hour unsplit)."""
RECORDER_CATCH_UP_S = 30.0
"""After the nodes stop: longest wait for the recorder to write what it has queued."""


class RecordingError(RuntimeError):
    """The bag recorder failed (could not start, or exited during the run)."""


@dataclass
class RecorderResult:
    """Outcome of the rig's bag recorder.

    Attributes
    ----------
    bag : Path
        The bag directory asked for.
    ok : bool
        True if the recorder printed READY, exited 0 and reported status ok.
    error : str or None
        The recorder's ``error:`` line (or what went wrong starting it).
    message_count : int
        Messages in the bag (recorder summary; 0 if unknown).
    topics : dict
        ``{topic: {"type", "message_count"}}`` from the recorder summary.
    returncode : int or None
        Exit code of the recorder process.
    """

    bag: Path
    ok: bool
    error: str | None
    message_count: int = 0
    topics: dict = field(default_factory=dict)
    returncode: int | None = None


class RecorderProcess:
    """The bag recorder of a rig: one ``python -m rollservo_msgs_util record`` process
    recording every topic of the domain into `record_dir`.

    Parameters
    ----------
    record_dir : Path
        The (new) bag directory.
    domain_id : int
        ROS_DOMAIN_ID it records.
    env : mapping
        Its environment (the rig's: ROS_DOMAIN_ID, lifeline, command token); the recorder
        runs on UDPv4 only unless `env` sets ``FASTDDS_BUILTIN_TRANSPORTS``.
    log_path : Path
        Its stderr, appended (its ``error:`` lines are read from there).
    summary_path : Path
        Where it writes its summary JSON at exit.
    rt_priority : int
        SCHED_FIFO priority of its event thread (0: the normal scheduler).
    use_sim_time : bool
        Log times from /clock (lockstep rig).
    foxglove_port : int, optional
        Relay every recorded topic live to a Foxglove WebSocket server on this localhost
        port (0: any free port, see `foxglove_url`).
    stop_timeout_s : float
        How long it gets to exit after SIGINT before it is killed.
    ready_timeout_s : float
        How long it gets to print READY (`check_ready`).
    catch_up_s : float
        Longest wait in `finish` for it to write what it has queued.
    cases : bool
        One process for many bags (``record --cases``, a persistent lockstep rig): each
        case's bag is opened by `begin_case` and closed by `finish`; `close` ends the
        process. `record_dir` and `summary_path` are then the current case's.

    Attributes
    ----------
    proc : subprocess.Popen or None
        The process, once `start` ran.
    result : RecorderResult or None
        Its outcome, once `finish` ran.
    """

    def __init__(
        self,
        record_dir: Path,
        *,
        domain_id: int,
        env: Mapping[str, str],
        log_path: Path,
        summary_path: Path,
        rt_priority: int = 0,
        use_sim_time: bool = False,
        foxglove_port: int | None = None,
        stop_timeout_s: float,
        ready_timeout_s: float = RECORDER_READY_TIMEOUT_S,
        catch_up_s: float = RECORDER_CATCH_UP_S,
        cases: bool = False,
    ) -> None:
        self.cases = bool(cases)
        self.record_dir = Path(record_dir)
        self.domain_id = int(domain_id)
        self.env = env
        self.log_path = Path(log_path)
        self.summary_path = Path(summary_path)
        self.rt_priority = int(rt_priority)
        self.use_sim_time = bool(use_sim_time)
        self.foxglove_port = foxglove_port
        self.stop_timeout_s = float(stop_timeout_s)
        self.ready_timeout_s = float(ready_timeout_s)
        self.catch_up_s = float(catch_up_s)
        self.proc: subprocess.Popen | None = None
        self.result: RecorderResult | None = None
        self._lines: list[str] = []
        self._ready = threading.Event()  # READY printed, or the process exited
        self._saved = threading.Event()  # SAVED printed (a case's bag closed), or exited
        self._failure: str | None = None

    def command(self) -> list[str]:
        """argv of the recorder process."""
        argv = [
            sys.executable,
            "-m",
            "rollservo_msgs_util",
            "record",
            *(
                ["--cases"]
                if self.cases
                else ["--output", str(self.record_dir), "--summary-json", str(self.summary_path)]
            ),
            "--domain-id",
            str(self.domain_id),
            "--queue-depth",
            str(RECORDER_QUEUE_DEPTH),
            "--flush-interval",
            str(RECORDER_FLUSH_INTERVAL_S),
            "--max-file-duration",
            str(RECORDER_FILE_DURATION_S),
            "--rt-priority",
            str(self.rt_priority),
        ]
        if self.use_sim_time:
            argv.append("--use-sim-time")
        if self.foxglove_port is not None:
            argv += ["--foxglove-port", str(self.foxglove_port)]
        return argv

    def start(self) -> None:
        """Start the process (returns at once; `wait_ready`, then `check_ready`)."""
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        # UDPv4 only: Fast DDS's shared-memory port health check declares a reader that
        # has not taken from its port for 1 s (a recorder stopped by SIGSTOP, starved on a
        # busy host) dead, and every writer re-creates the port; measured, a writer then
        # kept sending into the old port for the rest of the run (a 2.5 s stop: 0 of 6000
        # plant messages in the bag, 2 of 6 trials). Over UDP a frozen reader only drops
        # datagrams, which reliable repairs. The loop's own traffic stays on shared memory.
        env = {
            **self.env,
            "FASTDDS_BUILTIN_TRANSPORTS": self.env.get(
                "FASTDDS_BUILTIN_TRANSPORTS", topics.UDP_ONLY_TRANSPORTS
            ),
        }
        with open(self.log_path, "ab") as log:  # the child keeps its own descriptor
            proc = spawn_child(
                self.command(),
                env=env,
                stdin=subprocess.PIPE if self.cases else None,
                stdout=subprocess.PIPE,
                stderr=log,
            )
        self.proc = proc
        stdout = proc.stdout
        assert stdout is not None  # stdout=PIPE

        def read() -> None:
            for line in stdout:
                text = line.decode(errors="replace").strip()
                self._lines.append(text)
                if text.startswith("READY"):
                    self._ready.set()
                elif text.startswith("SAVED"):
                    self._saved.set()
            self._ready.set()  # EOF: exited (READY or not)
            self._saved.set()

        threading.Thread(target=read, name="recorder-stdout", daemon=True).start()

    def begin_case(self, record_dir: Path, summary_path: Path) -> None:
        """With `cases`: open the next case's bag (then `wait_ready`, `check_ready`)."""
        assert self.cases and self.proc is not None and self.proc.stdin is not None
        self.record_dir, self.summary_path = Path(record_dir), Path(summary_path)
        self.result, self._failure = None, None
        self._lines.clear()
        self._ready.clear()
        self._saved.clear()
        tell_child(self.proc, f"bag {self.record_dir} {self.summary_path}")

    def close(self) -> int | None:
        """With `cases`: end the process (the open bag is closed first); its exit code."""
        if self.proc is None:
            return None
        if self.proc.stdin is None:
            return self.stop()
        return end_child(self.proc, self.stop_timeout_s)

    def wait_ready(self, timeout_s: float) -> bool:
        """Wait up to `timeout_s` for READY or the recorder's exit; True once either."""
        return self._ready.wait(timeout_s)

    @property
    def foxglove_url(self) -> str | None:
        """``ws://localhost:<port>`` of the live view, once the recorder serves it."""
        for line in self._lines:
            words = line.split()
            if words[:1] == ["READY"] and "FOXGLOVE" in words:
                return f"ws://localhost:{words[words.index('FOXGLOVE') + 1]}"
        return None

    def check_ready(self) -> None:
        """RecordingError if the recorder failed or never printed READY (after
        `wait_ready`); it is then finished (`result`)."""
        proc = self.proc
        assert proc is not None, "check_ready before start"
        if not any(x.startswith("READY") for x in self._lines) or proc.poll() is not None:
            if proc.poll() is None:
                self._failure = f"no READY from the recorder within {self.ready_timeout_s:g} s"
            self.finish({})  # before READY nothing is published: nothing to wait for
            assert self.result is not None  # set by finish (proc started)
            raise RecordingError(self.result.error)

    def error(self) -> str | None:
        """The recorder's last ``error:`` line, or what went wrong starting it."""
        try:
            lines = (
                self.log_path.read_text(errors="replace").splitlines()
                if self.proc is not None
                else []
            )
        except OSError:
            lines = []
        errors = [x for x in lines if x.startswith("error:")]
        return errors[-1] if errors else self._failure

    def alive(self) -> bool:
        """True while the process runs."""
        return self.proc is not None and self.proc.poll() is None

    def stop(self, sig: int = signal.SIGINT) -> int | None:
        """Stop the process (killed after `stop_timeout_s`); its exit code."""
        return stop_child(self.proc, sig, self.stop_timeout_s)

    def _recorded_counts(self) -> dict[str, int]:
        """Per-topic counts the recorder has flushed (its ``metadata.yaml``)."""
        from rollservo_msgs_util.bag.metadata import METADATA_FILE, load_metadata_yaml

        try:
            info = load_metadata_yaml(self.record_dir / METADATA_FILE)
        except Exception:  # noqa: BLE001 - absent or being replaced: nothing known yet
            return {}
        entries = (info or {}).get("topics_with_message_count") or []
        return {e["topic_metadata"]["name"]: int(e["message_count"]) for e in entries}

    def _wait_caught_up(self, targets: Mapping[str, int]) -> None:
        """Until the bag holds `targets` messages per topic, or no progress for 2 s.

        The recorder's executor can run seconds behind DDS on a loaded host (the messages
        wait in its deep subscription queues); stopping it then would cut the bag short.
        """
        deadline = time.monotonic() + self.catch_up_s
        last, last_change = None, time.monotonic()
        while time.monotonic() < deadline and self.alive():
            counts = self._recorded_counts()
            if all(counts.get(n, 0) >= t for n, t in targets.items()):
                return
            if counts != last:
                last, last_change = counts, time.monotonic()
            elif time.monotonic() - last_change > 2.0:
                return
            time.sleep(0.1)

    def finish(self, published: Mapping[str, int]) -> None:
        """Once the bag holds the `published` count of each topic (or `catch_up_s`
        passed, or it stopped making progress), stop the recorder and set `result`.
        Nothing if it was never started or is finished already."""
        if self.proc is None or self.result is not None:
            return
        self._wait_caught_up(published)
        if self.cases:  # its bag closes, the process stays for the next case
            tell_child(self.proc, "end")
            if any(x.startswith("READY") for x in self._lines):  # a bag to close
                self._saved.wait(self.stop_timeout_s + self.catch_up_s)
            code = 0 if self.alive() else self.proc.returncode
        else:
            code = self.stop()
        summary: dict[str, Any] = {}
        try:
            summary = json.loads(self.summary_path.read_text())
        except (OSError, ValueError):
            pass
        error = self.error() or summary.get("error")
        ok = code == 0 and summary.get("status") == "ok" and error is None
        if not ok and error is None:
            error = f"recorder exited with code {code}"
        self.result = RecorderResult(
            bag=self.record_dir,
            ok=ok,
            error=error,
            message_count=int(summary.get("message_count", 0) or 0),
            topics=dict(summary.get("topics", {}) or {}),
            returncode=code,
        )
