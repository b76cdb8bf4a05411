"""The rig's bag recorder process (``python -m rollservo_msgs_util record``):
start, READY, catch-up with the publishers' counts, finish and its result.
"""

from __future__ import annotations

import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rollservo_msgs_util import topics
from rollservo_msgs_util.health import PUBLISHED_KEYS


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
    """The bag recorder of a `rollservo_msgs_util.rig.Rig`, mixed into it.

    Uses the rig's ``procs``, ``_spawn``, ``stop_process``, ``monitor``,
    ``record_dir``, ``log_dir``, ``_tmp``, ``domain_id``, ``rt_priority``,
    ``lockstep``, ``foxglove_port`` and its recorder state (``recorder_result``,
    ``_recorder_lines``, ``_recorder_ready``, ``_recorder_failure``), all set
    in ``Rig.__init__``.
    """

    # -- recorder -----------------------------------------------------------------------
    def _start_recorder(self) -> None:
        log = (self.log_dir / "recorder.log") if self.log_dir else self._tmp / "recorder.log"
        log.parent.mkdir(parents=True, exist_ok=True)
        self._recorder_log = log
        argv = [sys.executable, "-m", "rollservo_msgs_util", "record", "--output",
                str(self.record_dir), "--domain-id", str(self.domain_id),
                "--summary-json", str(self._tmp / "summary.json"),
                "--queue-depth", str(RECORDER_QUEUE_DEPTH),
                "--flush-interval", str(RECORDER_FLUSH_INTERVAL_S),
                "--max-file-duration", str(RECORDER_FILE_DURATION_S),
                "--rt-priority", str(max(self.rt_priority - 1, 0))]  # below the loop
        if self.lockstep:
            argv.append("--use-sim-time")
        if self.foxglove_port is not None:
            argv += ["--foxglove-port", str(self.foxglove_port)]
        # UDPv4 only: Fast DDS's shared-memory port health check declares a reader that
        # has not taken from its port for 1 s (a recorder stopped by SIGSTOP, starved on a
        # busy host) dead, and every writer re-creates the port; measured, a writer then
        # kept sending into the old port for the rest of the run (a 2.5 s stop: 0 of 6000
        # plant messages in the bag, 2 of 6 trials). Over UDP a frozen reader only drops
        # datagrams, which reliable repairs. The loop's own traffic stays on shared memory.
        env = {**self.env, "FASTDDS_BUILTIN_TRANSPORTS": self.env.get(
            "FASTDDS_BUILTIN_TRANSPORTS", topics.UDP_ONLY_TRANSPORTS)}
        proc = self._spawn("recorder", argv, stdout_pipe=True, stderr_path=log, env=env)

        def read() -> None:
            for line in proc.stdout:
                text = line.decode(errors="replace").strip()
                self._recorder_lines.append(text)
                if text.startswith("READY"):
                    self._recorder_ready.set()
            self._recorder_ready.set()  # EOF: exited (READY or not)
        threading.Thread(target=read, name="recorder-stdout", daemon=True).start()

    @property
    def foxglove_url(self) -> str | None:
        """``ws://localhost:<port>`` of the live view, once the recorder serves it."""
        for line in self._recorder_lines:
            words = line.split()
            if words[:1] == ["READY"] and "FOXGLOVE" in words:
                return f"ws://localhost:{words[words.index('FOXGLOVE') + 1]}"
        return None

    def _check_recorder_ready(self) -> None:
        """RecordingError if the recorder failed or never printed READY (`start` waited)."""
        proc = self.procs["recorder"]
        if not any(x.startswith("READY") for x in self._recorder_lines) or \
                proc.poll() is not None:
            if proc.poll() is None:
                self._recorder_failure = (f"no READY from the recorder within "
                                          f"{RECORDER_READY_TIMEOUT_S:g} s")
            self._finish_recorder()
            raise RecordingError(self.recorder_result.error)

    def _recorder_error(self) -> str | None:
        try:
            lines = self._recorder_log.read_text(errors="replace").splitlines()
        except (OSError, AttributeError):
            lines = []
        errors = [x for x in lines if x.startswith("error:")]
        return errors[-1] if errors else self._recorder_failure

    def recorder_alive(self) -> bool:
        proc = self.procs.get("recorder")
        return proc is not None and proc.poll() is None

    def _recorded_counts(self) -> dict[str, int]:
        """Per-topic counts the recorder has flushed (its ``metadata.yaml``)."""
        from rollservo_msgs_util.bag.metadata import METADATA_FILE, load_metadata_yaml
        try:
            info = load_metadata_yaml(self.record_dir / METADATA_FILE)
        except Exception:  # noqa: BLE001 - absent or being replaced: nothing known yet
            return {}
        entries = (info or {}).get("topics_with_message_count") or []
        return {e["topic_metadata"]["name"]: int(e["message_count"]) for e in entries}

    def published_counts(self) -> dict[str, int]:
        """Messages each rig topic's publisher reported, final if the node has stopped."""
        out = {}
        for topic, (node, key) in PUBLISHED_KEYS.items():
            values = (self.monitor.final.get(node) or self.monitor.values(node)
                      if self.monitor else {})
            out[topic] = int(float(values.get(key, 0)))
        return out

    def _wait_recorder_caught_up(self) -> None:
        """Until the bag holds what the publishers published, or no progress for 2 s.

        The recorder's executor can run seconds behind DDS on a loaded host (the messages
        wait in its deep subscription queues); stopping it then would cut the bag short.
        """
        targets = self.published_counts()
        deadline = time.monotonic() + RECORDER_CATCH_UP_S
        last, last_change = None, time.monotonic()
        while time.monotonic() < deadline and self.recorder_alive():
            counts = self._recorded_counts()
            if all(counts.get(n, 0) >= t for n, t in targets.items()):
                return
            if counts != last:
                last, last_change = counts, time.monotonic()
            elif time.monotonic() - last_change > 2.0:
                return
            time.sleep(0.1)

    def _finish_recorder(self) -> None:
        import json
        proc = self.procs.get("recorder")
        if proc is None or self.recorder_result is not None:
            return
        self._wait_recorder_caught_up()
        code = self.stop_process("recorder")
        summary: dict[str, Any] = {}
        try:
            summary = json.loads((self._tmp / "summary.json").read_text())
        except (OSError, ValueError):
            pass
        error = self._recorder_error() or summary.get("error")
        ok = code == 0 and summary.get("status") == "ok" and error is None
        if not ok and error is None:
            error = f"recorder exited with code {code}"
        self.recorder_result = RecorderResult(
            bag=self.record_dir, ok=ok, error=error,
            message_count=int(summary.get("message_count", 0) or 0),
            topics=dict(summary.get("topics", {}) or {}), returncode=code)
