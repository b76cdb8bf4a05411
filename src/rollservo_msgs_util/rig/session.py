"""A persistent lockstep rig: one plant, one controller and one recorder process that run
many (scenario, controller) cases in sequence, a bag each (``run_rig.py --lockstep
--scenario a,b --controller all``).

A one-run rig pays for three interpreters, their imports and compiled kernels, a DDS
participant each and a domain check (about 5 s) before its first step. A session pays once:
its node processes serve cases (`rollservo_msgs_util.nodes.node_main.run_node`, the
`rollservo_msgs_util.ros.lifeline.CaseChannel` protocol on their stdin) and build each
case's node from the ROS arguments a one-run rig would have started them with; its
recorder closes a case's bag and opens the next (``record --cases``). Each case is a
`Rig` (``Rig(..., session=...)``): the same waits, checks, metrics and health as a one-run
rig, so its metrics equal its own offline run to the bit.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import IO, Any

from rollservo_controller.controllers import available_controllers
from rollservo_msgs_util import DEFAULT_EXECUTOR
from rollservo_msgs_util.rig.children import end_child, spawn_child, stop_child, tell_child
from rollservo_msgs_util.rig.monitor import LAUNCHER_NODE, RigMonitor
from rollservo_msgs_util.rig.health import (
    EXIT_DOMAIN_IN_USE,
    EXIT_RECORDING_FAILED,
    EXIT_UNTRUSTWORTHY,
)
from rollservo_msgs_util.rig.recorder_process import RecorderProcess, RecordingError
from rollservo_msgs_util.rig.rig import (
    DOMAIN_CHECK_WINDOW_S,
    STOP_TIMEOUT_S,
    DomainInUseError,
    Rig,
    StopRequest,
    rig_of,
    rig_env,
    run_case,
)
from rollservo_msgs_util.ros.lifeline import CASES_WORD, START_GATE_ENV, STATUS_FD_ENV
from rollservo_sim.metrics import format_table, write_metrics_json
from rollservo_sim.scenario import list_scenarios, load_scenario

NODE_PACKAGES = {"plant": "rollservo_plant", "controller": "rollservo_controller"}
CASE_END_TIMEOUT_S = STOP_TIMEOUT_S
"""Longest wait for a node to report the end of a case (then the session is broken)."""


class LockstepSession:
    """The processes of a persistent lockstep rig (`start`, then a `case` per run, `close`).

    Parameters
    ----------
    domain_id : int
        ROS_DOMAIN_ID of every process.
    executor : str
        rclpy executor of the nodes.
    log_dir : path, optional
        ``plant.log``, ``controller.log`` and ``recorder.log`` of the whole session.

    Attributes
    ----------
    procs : dict
        ``plant`` and ``controller`` processes.
    recorder : RecorderProcess
        The recorder process (``cases``); its ``result`` is the last case's.
    monitor : RigMonitor or None
        The launcher's node, once started.
    """

    def __init__(
        self,
        domain_id: int,
        *,
        executor: str = DEFAULT_EXECUTOR,
        log_dir: str | Path | None = None,
    ) -> None:
        self.domain_id = int(domain_id)
        self.executor = executor
        self._tmp = Path(tempfile.mkdtemp(prefix="rollservo-session-"))
        self.log_dir = Path(log_dir) if log_dir else self._tmp / "logs"
        self.env = rig_env(self.domain_id, lockstep=True)
        self.procs: dict[str, subprocess.Popen] = {}
        self.monitor: RigMonitor | None = None
        self.recorder = RecorderProcess(
            self._tmp / "no-case",
            domain_id=self.domain_id,
            env=self.env,
            log_path=self.log_dir / "recorder.log",
            summary_path=self._tmp / "no-case.json",
            use_sim_time=True,
            stop_timeout_s=STOP_TIMEOUT_S,
            cases=True,
        )
        self._logs: list[IO[bytes]] = []
        self._done: dict[str, queue.Queue[int | None]] = {}
        self._codes: dict[str, int | None] = {}  # the current case's, once it ended
        self.cases_run = 0

    # -- processes ----------------------------------------------------------------------
    def _spawn_node(self, name: str) -> None:
        """A node process that serves cases: held at its start gate until `start` passes."""
        self.log_dir.mkdir(parents=True, exist_ok=True)
        log = open(self.log_dir / f"{name}.log", "ab")  # noqa: SIM115 - closed in close
        self._logs.append(log)
        read_fd, write_fd = os.pipe()
        argv = [sys.executable, "-m", NODE_PACKAGES[name], "--executor", self.executor]
        try:
            proc = spawn_child(
                argv,
                env={**self.env, START_GATE_ENV: "1", STATUS_FD_ENV: str(write_fd)},
                stdin=subprocess.PIPE,
                stdout=log,
                stderr=subprocess.STDOUT,
                pass_fds=(write_fd,),
            )
        finally:
            os.close(write_fd)
        self.procs[name] = proc
        done: queue.Queue[int | None] = queue.Queue()
        self._done[name] = done
        threading.Thread(
            target=_read_status, args=(os.fdopen(read_fd, "r"), done), daemon=True
        ).start()

    def start(self) -> None:
        """Spawn the processes, check the domain, start the recorder, open the gates.
        Raises DomainInUseError or RecordingError (then nothing is left running)."""
        self.monitor = RigMonitor(self.domain_id)
        for name in NODE_PACKAGES:
            self._spawn_node(name)
        try:
            self.recorder.start()
            # every rig node seen now is another rig's: ours wait at their start gate
            window_end = time.monotonic() + DOMAIN_CHECK_WINDOW_S
            foreign: set[str] = set()
            while time.monotonic() < window_end and self.recorder.alive():
                counts = self.monitor.rig_nodes()
                foreign.update(n for n, c in counts.items() if c > (n == LAUNCHER_NODE))
                time.sleep(0.05)
            if foreign:
                raise DomainInUseError(
                    f"another rig is running on ROS_DOMAIN_ID={self.domain_id} (nodes "
                    f"{', '.join(sorted(foreign))}); choose another --domain-id"
                )
        except BaseException:
            self.close()
            raise
        for name in NODE_PACKAGES:
            tell_child(self.procs[name], CASES_WORD)

    # -- cases --------------------------------------------------------------------------
    def case(
        self,
        scenario: str,
        controller: str,
        *,
        duration_s: float | None = None,
        record_dir: str | Path | None = None,
        **rig_options: Any,
    ) -> Rig:
        """The `Rig` of one case (then ``start``, ``wait_ready``, ``run_for``, ``stop``,
        ``report``, ``close`` as for any rig)."""
        return Rig(
            scenario,
            controller,
            self.domain_id,
            executor=self.executor,
            log_dir=self.log_dir,
            record_dir=record_dir,
            duration_s=duration_s,
            lockstep=True,
            session=self,
            **rig_options,
        )

    def begin_case(self, rig: Rig) -> None:
        """Open the case's bag, then have each node process build the case's node with the
        ROS arguments a one-run rig would start it with. Raises RecordingError."""
        assert self.monitor is not None, "begin_case before start"
        for name, proc in self.procs.items():
            if proc.poll() is not None:
                raise RuntimeError(
                    f"{name} exited with code {proc.returncode}: the session cannot run more cases"
                )
        self._codes = {}
        self.monitor.forget()
        self.recorder.begin_case(rig.record_dir, rig._tmp / "summary.json")
        self.recorder.wait_ready(self.recorder.ready_timeout_s)
        self.recorder.check_ready()
        for name, argv in (
            ("plant", rig.plant_command()),
            ("controller", rig.controller_command()),
        ):
            tell_child(self.procs[name], "case " + json.dumps(argv[argv.index("--ros-args") :]))
        self.cases_run += 1

    def ended_early(self, name: str) -> int | None:
        """The exit code of the case's node if it ended by itself (a failure), else None."""
        if name not in self._codes:
            try:
                self._codes[name] = self._done[name].get_nowait()
            except queue.Empty:
                return None
        return self._codes[name]

    def end_case(self, name: str) -> int | None:
        """End the case's node `name` (its final diagnostics are published); the code a
        one-run node would have exited with (None: it did not answer, it is stopped)."""
        if name in self._codes:
            return self._codes[name]
        tell_child(self.procs[name], "end")
        try:
            code = self._done[name].get(timeout=CASE_END_TIMEOUT_S)
        except queue.Empty:
            code = None
        if code is None:  # gone or hung: the session cannot go on with it
            stop_child(self.procs[name], signal.SIGINT, STOP_TIMEOUT_S)
        self._codes[name] = code
        return code

    # -- end ----------------------------------------------------------------------------
    def close(self) -> None:
        """End the node processes (end of their stdin), the recorder and the monitor."""
        for proc in self.procs.values():
            end_child(proc, STOP_TIMEOUT_S)
        self.recorder.close()
        if self.monitor is not None:
            self.monitor.close()
            self.monitor = None
        for log in self._logs:
            log.close()
        self._logs.clear()
        shutil.rmtree(self._tmp, ignore_errors=True)

    def __enter__(self) -> LockstepSession:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _read_status(stream: IO[str], done: queue.Queue[int | None]) -> None:
    """A node's ``done <code>`` lines into `done`; None once its pipe closes (it exited)."""
    for line in stream:
        word, _, code = line.partition(" ")
        if word == "done":
            done.put(int(code))
    done.put(None)


def lockstep_cases(scenarios: str, controllers: str) -> list[tuple[str, str]]:
    """The (scenario, controller) cases of ``--scenario`` (a name or path, several
    separated by commas, or ``all``) and ``--controller`` (the same; ``all``: every
    available one), scenario by scenario."""
    names = list_scenarios() if scenarios == "all" else [s for s in scenarios.split(",") if s]
    laws = (
        available_controllers()
        if controllers == "all"
        else [c for c in controllers.split(",") if c]
    )
    return [(s, c) for s in names for c in laws]


def run_cases(args: argparse.Namespace, cases: list[tuple[str, str]]) -> int:
    """``run_rig.py --lockstep`` with several cases: one session runs them in sequence,
    each reported as a one-run rig reports it (a bag each under ``--bag-dir``), then the
    table of every case; ``--metrics-json`` gets the list. Exit code: the first case's
    that is not 0 (0 if all are; a stop request that leaves cases out is `EXIT_UNTRUSTWORTHY`,
    as for a run it cuts short), or the session's own failure to start."""
    for scenario, _ in cases:
        load_scenario(scenario)  # a bad name is a usage error before anything starts
    stop = StopRequest()
    rows: list[dict[str, Any]] = []
    first_failure = 0
    with (
        stop.installed(),
        LockstepSession(args.domain_id, executor=args.executor, log_dir=args.log_dir) as session,
    ):
        try:
            session.start()
        except DomainInUseError as exc:
            print(f"run_rig.py: {exc}", file=sys.stderr)
            return EXIT_DOMAIN_IN_USE
        except RecordingError as exc:
            print(f"run_rig.py: recording failed, rig not started: {exc}", file=sys.stderr)
            return EXIT_RECORDING_FAILED
        for scenario, controller in cases:
            if stop.is_set():
                print(f"run_rig.py: {stop.reason}: cases left out", file=sys.stderr)
                first_failure = first_failure or EXIT_UNTRUSTWORTHY  # as a cut-short run
                break
            rig, duration = rig_of(
                args, scenario_name=scenario, controller=controller, session=session
            )
            code, metrics = run_case(rig, args, duration, stop)
            first_failure = first_failure or code
            if metrics is not None:
                rows.append(metrics)
    if len(rows) > 1:
        print(f"{len(rows)} cases of {len(cases)}:")
        print(format_table(rows))
    if args.metrics_json:
        write_metrics_json(rows, args.metrics_json)
    return first_failure
