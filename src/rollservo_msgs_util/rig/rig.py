"""Process launcher of the ROS 2 rig: plant and controller as separate OS processes.

`run_rig(args)` is the body of ``run_rig.py`` without ``--offline`` (it takes the parsed
arguments of ``run_rig.py``); `Rig` is the same for tests and benchmarks.

Sequence: the launcher's own node (`RigMonitor`: /diagnostics, graph, parameters) comes up
and watches the graph for another rig on the domain while the bag recorder
(``python -m rollservo_msgs_util record``) starts; the launcher refuses to go on if it finds
one. Then the extra commands, plant and controller with ``ROS_DOMAIN_ID`` set; it waits until
every endpoint is matched (the controller reports the position writer, 2 command readers
(plant, recorder) and the recorder on reference and estimate; the plant accepts
``running:=true`` only when its position topic has the controller and the recorder as
readers, its truth topic the recorder, and its command topic a writer), so the bag holds
tick 0. The plant runs the scenario for its duration in simulated time and stops by itself
(or Ctrl-C / SIGTERM stops the run); then the nodes are stopped (each publishes its final
counters on /diagnostics), the recorder once the bag holds every published message, and the
metrics are computed from the bag by `rollservo_msgs_util.bag.report` — the same code as
``report`` on a recorded bag. Nothing the launcher holds grows with the run.

An external run (``--controller external``, `rollservo_msgs_util.rig.external`) starts the
stand-in (`rollservo_msgs_util.rig.stand_in`: run_info, reference, the controller's
counters) in place of our controller and waits, up to ``external_timeout_s`` once its own
nodes are ready, for an outside node that reads the position and writes valve commands;
the rest is the same.

`rollservo_msgs_util.rig.health.assess_run` judges the run from the final counters and the bag;
``run_rig.py`` exits non-zero with one line per reason when it cannot be trusted.

The launcher's monitor node is `rollservo_msgs_util.rig.monitor.RigMonitor`; the recorder
is a `rollservo_msgs_util.rig.recorder_process.RecorderProcess` the rig holds
(``rig.recorder``): it starts, watches and finishes it.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

from rollservo_core.config import CONFIG_DIR
from rollservo_core.timeseries import TimeSeries
from rollservo_msgs_util import DEFAULT_EXECUTOR
from rollservo_msgs_util.rig.children import end_child, spawn_child, stop_child, tell_child
from rollservo_msgs_util.rig.external import (
    DEFAULT_EXTERNAL_TIMEOUT_S,
    EXTERNAL_CONTROLLER,
    EXTERNAL_SETTLE_S,
    STAND_IN_MODULE,
    STAND_IN_NODE,
    STAND_IN_READER,
    NoExternalControllerError,
    missing_endpoints,
    token_problem,
)
from rollservo_msgs_util.rig.health import (
    EXIT_DOMAIN_IN_USE,
    EXIT_NODE_FAILED,
    EXIT_RECORDING_FAILED,
    EXIT_USAGE,
    PUBLISHED_KEYS,
    HealthLimits,
    assess_run,
    exit_code,
)
from rollservo_msgs_util.rig.monitor import LAUNCHER_NODE, RigMonitor
from rollservo_msgs_util.rig.recorder_process import RecorderProcess, RecordingError
from rollservo_msgs_util.ros import topics
from rollservo_msgs_util.ros.lifeline import START_GATE_ENV, launcher_env
from rollservo_msgs_util.ros.ros_params import params_files
from rollservo_sim.metrics import format_table, write_metrics_json
from rollservo_sim.scenario import load_scenario, resolve_scenario_path

if TYPE_CHECKING:  # imported where used: only reports need it
    from rollservo_msgs_util.bag.report import BagReport
    from rollservo_msgs_util.rig.session import LockstepSession


LOCKSTEP_DDS_PROFILE = CONFIG_DIR / "dds" / "lockstep_fastdds.xml"
"""Fast DDS profile of the lockstep processes (a 10 ms writer heartbeat)."""
DOMAIN_CHECK_WINDOW_S = 3.0
"""How long the graph is watched for another rig before this one starts its nodes (the
discovery bound measured here; node names arrive after their participants)."""
STOP_TIMEOUT_S = 10.0
"""How long a process gets to exit after SIGINT before it is killed."""
WALL_LIMIT_FACTOR, WALL_LIMIT_EXTRA_S = 1.5, 10.0
"""A run that has not completed after factor x duration + extra s of wall time is stopped
(and reported cut short)."""


def node_command(
    package: str,
    scenario: str | Path,
    *,
    executor: str = DEFAULT_EXECUTOR,
    params: dict[str, Any] | None = None,
    rt_priority: int = 0,
    plant_file: str | Path | None = None,
) -> list[str]:
    """argv that starts ``python -m <package>`` with the scenario's params files (the plant
    from `plant_file` instead of config/plant.yaml, if given)."""
    argv = [
        sys.executable,
        "-m",
        package,
        "--executor",
        executor,
        "--rt-priority",
        str(rt_priority),
        "--ros-args",
    ]
    for path in params_files(scenario, plant_file):
        argv += ["--params-file", str(path)]
    stem = resolve_scenario_path(scenario).stem
    for key, value in {"scenario.name": stem, **(params or {})}.items():
        text = str(value).lower() if isinstance(value, bool) else str(value)
        argv += ["-p", f"{key}:={text}"]
    return argv


def rig_env(domain_id: int, *, lockstep: bool) -> dict[str, str]:
    """The environment of a rig's processes: this one's, the domain, the lifeline and the
    command token; in lockstep the DDS profile and transports of `Rig`."""
    env = {**os.environ, "ROS_DOMAIN_ID": str(int(domain_id))}
    if lockstep:  # heartbeats that make the lockstep acknowledgement wait short
        env["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(LOCKSTEP_DDS_PROFILE)
        # no shared memory at all (see RecorderProcess: in lockstep the loop waits
        # for a stopped recorder, so its peers' ports matter too); lockstep does not
        # care about latency
        env.setdefault("FASTDDS_BUILTIN_TRANSPORTS", topics.UDP_ONLY_TRANSPORTS)
    return launcher_env(env)


class DomainInUseError(RuntimeError):
    """Another rig's nodes are on this ROS domain."""


READY_TIMEOUT_S = 180.0
"""Longest wait for the nodes to be ready. A first run after an install or an edit compiles
every kernel each node warms up before it announces readiness: the controller's five
controllers with their catch-up and packet kernels took 52 s of a core here, cached after."""


class Rig:
    """Plant + controller processes, the bag recorder (`recorder`), the launcher's monitor
    node (`monitor`).

    Parameters
    ----------
    scenario, controller : str
        Scenario name/path and controller type; ``external``: no controller of ours, an
        outside node controls (the stand-in runs instead; ``ROLLSERVO_COMMAND_TOKEN``
        must be set, else ValueError).
    domain_id : int
        ROS_DOMAIN_ID of every process.
    extra_commands : sequence of argv lists
        Started before the nodes and stopped after them. They get the same environment
        (ROS_DOMAIN_ID set).
    log_dir : path, optional
        Write each process's stdout/stderr to ``<log_dir>/<name>.log`` instead of
        inheriting the terminal.
    record_dir : path, optional
        The (new) bag directory every topic of the domain is recorded into. Without it the
        run is recorded into a temporary directory that `close` deletes: the metrics always
        come from a bag. The plant starts only once the recorder has matched every rig
        topic, so the bag holds tick 0.
    duration_s : float, optional
        Simulated run length: the plant stops by itself after it (``run_duration_s``) and
        the controller puts it into run_info. None: the scenario's duration for run_info,
        and the plant runs until stopped.
    lockstep : bool
        Simulated time (`rollservo_msgs_util.nodes.plant`: the plant waits for each answer,
        /clock, ``use_sim_time`` on every node and in the recorder); the run equals
        ``--offline``.
    foxglove_port : int, optional
        Relay every recorded topic live to a Foxglove WebSocket server on this localhost
        port (`rollservo_msgs_util.bag.foxglove_live`; 0: any free port, see
        ``recorder.foxglove_url``).
    external_timeout_s : float
        External run: how long `wait_ready` waits for the outside node once the rig's own
        nodes are ready (then `NoExternalControllerError`).
    session : LockstepSession, optional
        Run as one case of this persistent lockstep rig (`rollservo_msgs_util.rig.session`):
        its processes, monitor and recorder; `start` begins the case, `stop` ends it and
        `close` leaves them running.

    Attributes
    ----------
    recorder : RecorderProcess
        The bag recorder process (its outcome: ``recorder.result``).
    procs : dict
        The other processes by name: ``plant``, ``controller`` (external run:
        ``stand_in``), ``extra<i>``.
    """

    def __init__(
        self,
        scenario: str,
        controller: str,
        domain_id: int,
        *,
        executor: str = DEFAULT_EXECUTOR,
        rt_priority: int = 0,
        extra_commands: Sequence[Sequence[str]] = (),
        log_dir: str | Path | None = None,
        plant_params: dict[str, Any] | None = None,
        controller_params: dict[str, Any] | None = None,
        record_dir: str | Path | None = None,
        duration_s: float | None = None,
        lockstep: bool = False,
        foxglove_port: int | None = None,
        external_timeout_s: float = DEFAULT_EXTERNAL_TIMEOUT_S,
        session: LockstepSession | None = None,
        plant_file: str | Path | None = None,
    ) -> None:
        self.external = controller == EXTERNAL_CONTROLLER
        if session is not None and (self.external or not lockstep):
            raise ValueError("a lockstep session runs lockstep cases of our controllers")
        if self.external and (problem := token_problem(os.environ)):
            raise ValueError(problem)
        self.external_timeout_s = float(external_timeout_s)
        self.scenario_name = scenario
        self.plant_file = plant_file
        self.scenario = load_scenario(scenario, plant_file=plant_file)
        self.controller = controller
        self.domain_id = int(domain_id)
        self.executor = executor
        self.rt_priority = int(rt_priority)
        self.extra_commands = [list(c) for c in extra_commands]
        self.log_dir = Path(log_dir) if log_dir else None
        self.duration_s = duration_s
        self.lockstep = bool(lockstep)
        sim_time = {"use_sim_time": True, "lockstep": True} if lockstep else {}
        self.plant_params = {
            "running": False,
            # controller (or the outside node and the stand-in) and recorder
            "start_min_position_subscribers": 3 if self.external else 2,
            "start_min_truth_subscribers": 1,
            **sim_time,
            **(plant_params or {}),
        }
        if duration_s is not None:
            self.plant_params.setdefault("run_duration_s", float(duration_s))
        self.controller_params = {
            "controller": controller,
            **({"use_sim_time": True, "lockstep": True} if lockstep else {}),
            **(controller_params or {}),
        }
        self.started_at: float | None = None  # monotonic time the plant accepted running
        self.finished_at: float | None = None
        if duration_s is not None:
            self.controller_params.setdefault("scenario.duration_s", float(duration_s))
        self._tmp = Path(tempfile.mkdtemp(prefix="rollservo-rig-"))
        self.keep_bag = record_dir is not None
        self.record_dir = Path(record_dir).absolute() if record_dir else self._tmp / "bag"
        self._report: BagReport | None = None
        self.procs: dict[str, subprocess.Popen] = {}
        self.monitor: RigMonitor | None = None
        self._logs: list[IO[bytes]] = []  # the children's log files, closed in stop
        self.session = session
        if session is not None:  # its processes, monitor and recorder run this case
            self.env, self.procs, self.recorder = session.env, session.procs, session.recorder
            return
        # children get SIGTERM when this process ends, however it ends (lifeline)
        self.env = rig_env(self.domain_id, lockstep=self.lockstep)
        self.recorder = RecorderProcess(
            self.record_dir,
            domain_id=self.domain_id,
            env=self.env,
            log_path=(self.log_dir or self._tmp) / "recorder.log",
            summary_path=self._tmp / "summary.json",
            rt_priority=max(self.rt_priority - 1, 0),  # below the loop
            use_sim_time=self.lockstep,
            foxglove_port=foxglove_port,
            stop_timeout_s=STOP_TIMEOUT_S,
        )

    @property
    def period_s(self) -> float:
        return self.scenario.run.control_period_s

    # -- processes ----------------------------------------------------------------------
    def _spawn(self, name: str, argv: Sequence[str], *, gated: bool = False) -> subprocess.Popen:
        """Start process `name`; `gated`: held at its start gate until `_open_gates`."""
        out = None
        if self.log_dir is not None:
            self.log_dir.mkdir(parents=True, exist_ok=True)
            out = open(self.log_dir / f"{name}.log", "ab")  # noqa: SIM115 - closed in stop
            self._logs.append(out)
        proc = spawn_child(
            argv,
            env={**self.env, START_GATE_ENV: "1"} if gated else self.env,
            stdin=subprocess.PIPE if gated else None,
            stdout=out,
            stderr=subprocess.STDOUT if out else None,
        )
        self.procs[name] = proc
        return proc

    def _last_words(self, name: str) -> str | None:
        """The last line a process wrote to its log (with ``log_dir``; else its output
        went to the launcher's terminal), e.g. why it exited."""
        if self.log_dir is None:
            return None
        try:
            with open(self.log_dir / f"{name}.log", "rb") as log:
                log.seek(max(0, log.seek(0, os.SEEK_END) - 4096))
                lines = log.read().decode(errors="replace").splitlines()
        except OSError:
            return None
        said = [line.strip() for line in lines if line.strip()]
        return said[-1] if said else None

    def published_counts(self) -> dict[str, int]:
        """Messages each rig topic's publisher reported, final if the node has stopped."""
        out = {}
        for topic, (node, key) in PUBLISHED_KEYS.items():
            values = (
                self.monitor.final.get(node) or self.monitor.values(node) if self.monitor else {}
            )
            out[topic] = int(float(values.get(key, 0)))
        return out

    def plant_command(self) -> list[str]:
        return node_command(
            "rollservo_plant",
            self.scenario_name,
            executor=self.executor,
            params=self.plant_params,
            rt_priority=self.rt_priority,
            plant_file=self.plant_file,
        )

    @property
    def node_procs(self) -> tuple[str, str]:
        """Names in `procs` of the two rig nodes: plant and controller (or stand-in)."""
        return ("plant", "stand_in") if self.external else ("plant", "controller")

    def stand_in_command(self) -> list[str]:
        """argv of the stand-in of an external run (`rollservo_msgs_util.rig.stand_in`)."""
        duration = self.duration_s if self.duration_s is not None else self.scenario.run.duration_s
        return [
            sys.executable,
            "-m",
            STAND_IN_MODULE,
            "--scenario",
            str(self.scenario_name),
            "--duration",
            repr(float(duration)),
            "--executor",
            self.executor,
            *(["--lockstep"] if self.lockstep else []),
        ]

    def controller_command(self) -> list[str]:
        return node_command(
            "rollservo_controller",
            self.scenario_name,
            executor=self.executor,
            params=self.controller_params,
            rt_priority=self.rt_priority,
            plant_file=self.plant_file,
        )

    # -- start --------------------------------------------------------------------------
    def foreign_rig_nodes(self) -> list[str]:
        """Rig nodes in this domain's graph that are not this rig's."""
        assert self.monitor is not None  # from start
        counts = self.monitor.rig_nodes()
        ours = {LAUNCHER_NODE: 1}
        for proc_name, node in (
            ("plant", topics.PLANT_NODE),
            ("controller", topics.CONTROLLER_NODE),
            ("stand_in", STAND_IN_NODE),
        ):
            if proc_name in self.procs:  # a node that just exited may linger in the graph
                ours[node] = 1
        return sorted(n for n, c in counts.items() if c > ours.get(n, 0))

    def check_domain_free(self, seen: Sequence[str] = ()) -> None:
        """DomainInUseError if a node of another rig is in this domain's graph."""
        foreign = sorted(set(self.foreign_rig_nodes()) | set(seen))
        if foreign:
            raise DomainInUseError(
                f"another rig is running on ROS_DOMAIN_ID={self.domain_id} (nodes "
                f"{', '.join(foreign)}); choose another --domain-id"
            )

    def start(self) -> None:
        """Monitor, domain check, recorder, extra commands, then plant and controller.

        The plant and controller processes start first, held at their start gate
        (`rollservo_msgs_util.ros.lifeline.pass_start_gate`): their imports overlap the
        domain check, and they join the graph only once it passed. Raises
        DomainInUseError (nothing of this rig joined the graph) or RecordingError.
        A case of a session: its bag is opened and its nodes built (`LockstepSession`).
        """
        if self.session is not None:
            self.monitor = self.session.monitor
            self.session.begin_case(self)
            return
        self.monitor = RigMonitor(self.domain_id)
        self._spawn("plant", self.plant_command(), gated=True)
        if self.external:
            self._spawn("stand_in", self.stand_in_command(), gated=True)
        else:
            self._spawn("controller", self.controller_command(), gated=True)
        try:
            self._check_domain_and_recorder()
        except BaseException:
            self._open_gates(go=False)  # they exit without joining the graph
            raise
        for i, argv in enumerate(self.extra_commands):
            self._spawn(f"extra{i}", argv)
        self._open_gates(go=True)

    def _open_gates(self, *, go: bool) -> None:
        """Tell the nodes held at their start gate to start (`go`) or to exit. Refused,
        they are waited for, all within one `STOP_TIMEOUT_S`: one still importing would
        take a stop signal mid import and die with a traceback in its log."""
        gated = [proc for proc in self.procs.values() if proc.stdin is not None]
        for proc in gated:
            if go:
                tell_child(proc, "go")
            if proc.stdin is not None:  # after `go`; unread, the word to exit
                with contextlib.suppress(OSError):  # died meanwhile: `check_running` says
                    proc.stdin.close()
                proc.stdin = None
        if not go:
            deadline = time.monotonic() + STOP_TIMEOUT_S
            for proc in gated:
                end_child(proc, max(0.0, deadline - time.monotonic()))

    def _check_domain_and_recorder(self) -> None:
        self.recorder.start()
        # another rig's participants answer a new one within discovery: watch the graph for
        # a fixed window while the recorder starts (what is looked for may not exist)
        window_end = time.monotonic() + DOMAIN_CHECK_WINDOW_S
        ready_by = time.monotonic() + self.recorder.ready_timeout_s
        seen: set[str] = set()
        while time.monotonic() < window_end or (
            not self.recorder.wait_ready(0) and time.monotonic() < ready_by
        ):
            seen.update(self.foreign_rig_nodes())
            self.recorder.wait_ready(0.05)
        try:
            self.check_domain_free(sorted(seen))
        except DomainInUseError:
            self.recorder.stop()
            shutil.rmtree(self.record_dir, ignore_errors=True)
            raise
        self.recorder.check_ready()

    def start_controller(self) -> subprocess.Popen:
        """(Re)start only the controller process (fail-safe tests)."""
        return self._spawn("controller", self.controller_command())

    def stop_process(self, name: str, sig: int = signal.SIGINT) -> int | None:
        """Stop process `name` of `procs` (killed after `STOP_TIMEOUT_S`); its exit code."""
        return stop_child(self.procs.get(name), sig, STOP_TIMEOUT_S)

    def wait_ready(self, timeout_s: float = READY_TIMEOUT_S) -> None:
        """Wait for discovery and matching, then start the plant (sim time 0). External
        run: `NoExternalControllerError` if no outside node comes within
        `external_timeout_s` of the rig's own nodes being ready."""
        assert self.monitor is not None
        if self.external:
            self._wait_stand_in(timeout_s)
            self._wait_external()
            return
        deadline = time.monotonic() + timeout_s
        reason = "controller diagnostics not received yet"
        while time.monotonic() < deadline:
            self.check_running()
            values = self.monitor.values(topics.CONTROLLER_NODE)
            want = {
                "position_writers_matched": 1,
                "command_readers_matched": 2,
                "reference_readers_matched": 1,
                "estimate_readers_matched": 1,
            }
            short = [
                f"{k} {values.get(k, 0)}/{n}" for k, n in want.items() if int(values.get(k, 0)) < n
            ]
            if short:
                reason = "controller not matched yet: " + ", ".join(short)
            else:
                result = self.monitor.set_parameters(topics.PLANT_NODE, {"running": True})
                ok, reason = result[0]
                if ok:
                    self.started_at = time.monotonic()
                    return
            time.sleep(0.05)
        raise TimeoutError(f"rig not ready after {timeout_s} s: {reason}")

    def _wait_stand_in(self, timeout_s: float) -> None:
        """External run: until the plant is up and the stand-in has matched the position
        writer and the recorder on the reference."""
        assert self.monitor is not None
        deadline = time.monotonic() + timeout_s
        reason = "stand-in diagnostics not received yet"
        while time.monotonic() < deadline:
            self.check_running()
            values = self.monitor.values(topics.CONTROLLER_NODE)
            want = {"position_writers_matched": 1, "reference_readers_matched": 1}
            short = [
                f"{k} {values.get(k, 0)}/{n}" for k, n in want.items() if int(values.get(k, 0)) < n
            ]
            if not self.monitor.values(topics.PLANT_NODE):
                reason = "plant diagnostics not received yet"
            elif values and short:
                reason = "stand-in not matched yet: " + ", ".join(short)
            elif values:
                return
            time.sleep(0.05)
        raise TimeoutError(f"rig not ready after {timeout_s} s: {reason}")

    def external_missing(self) -> str | None:
        """What an external run still waits for (None: the outside node is there), from
        the ROS graph and the stand-in's matched command writers."""
        assert self.monitor is not None
        from rollservo_msgs_util.bag.recorder import NODE_NAME as RECORDER_NODE

        ours = {topics.PLANT_NODE, STAND_IN_NODE, STAND_IN_READER, RECORDER_NODE, LAUNCHER_NODE}
        readers = [
            n
            for n, _ in self.monitor.endpoints(topics.POSITION, publishers=False)
            if n not in ours
        ]
        writers = [
            (n, r)
            for n, r in self.monitor.endpoints(topics.COMMAND, publishers=True)
            if n not in ours
        ]
        recorder = any(
            n == RECORDER_NODE for n, _ in self.monitor.endpoints(topics.COMMAND, publishers=False)
        )
        matched = int(
            self.monitor.values(topics.CONTROLLER_NODE).get("command_writers_matched", 0)
        )
        return missing_endpoints(
            readers=readers,
            writers=[n for n, _ in writers],
            best_effort_writers=[n for n, r in writers if r != "reliable"],
            stand_in_matched=matched >= 1,
            recorder_subscribed=recorder,
        )

    def _wait_external(self) -> None:
        """External run: until an outside node reads the position and writes commands
        that the stand-in and the recorder read, for `EXTERNAL_SETTLE_S`, then start the
        plant (which also checks it has matched them); else NoExternalControllerError."""
        assert self.monitor is not None
        timeout_s = self.external_timeout_s
        print(
            f"rig waiting up to {timeout_s:g} s for an external controller on "
            f"ROS_DOMAIN_ID={self.domain_id}: a node that subscribes {topics.POSITION} "
            f"and publishes {topics.COMMAND} (docs/guide/external_controller.md)",
            file=sys.stderr,
            flush=True,
        )
        deadline = time.monotonic() + timeout_s
        seen_since: float | None = None
        while True:
            self.check_running()
            missing = self.external_missing()
            now = time.monotonic()
            if missing is not None:
                seen_since = None
            elif seen_since is None:
                seen_since = now
            elif now - seen_since >= EXTERNAL_SETTLE_S:
                ok, reason = self.monitor.set_parameters(topics.PLANT_NODE, {"running": True})[0]
                if ok:
                    self.started_at = time.monotonic()
                    return
                missing = f"the plant did not start: {reason}"
            if now > deadline and missing is not None:  # (seen: settle first)
                raise NoExternalControllerError(
                    f"no external controller: {missing} within "
                    f"{timeout_s:g} s (ROS_DOMAIN_ID={self.domain_id}; see "
                    f"docs/guide/external_controller.md)"
                )
            time.sleep(0.05)

    def check_running(self) -> None:
        """Raise if a node died, the recorder stopped, or another rig joined the domain."""
        for name in self.node_procs:
            proc = self.procs.get(name)
            ended = self.session.ended_early(name) if self.session is not None else None
            if ended is not None:
                said = self._last_words(name)
                raise RuntimeError(
                    f"{name} ended the case with code {ended}" + (f": {said}" if said else "")
                )
            if proc is not None and proc.poll() is not None:
                said = self._last_words(name)
                raise RuntimeError(
                    f"{name} exited early with code {proc.returncode}"
                    + (f": {said}" if said else "")
                )
        if not self.recorder.alive():
            raise RecordingError(self.recorder.error() or "the recorder exited")
        self.check_domain_free()

    # -- run ----------------------------------------------------------------------------
    def run_for(
        self, duration_s: float | None = None, stop: threading.Event | None = None
    ) -> str | None:
        """Until the plant has run `duration_s` of simulated time (default: its
        ``run_duration_s``, reported complete), `stop` is set or the wall-clock limit
        passes. Returns None, or what stopped the run early."""
        assert self.monitor is not None
        if duration_s is None:
            duration_s = (
                self.duration_s if self.duration_s is not None else self.scenario.run.duration_s
            )
        n = int(round(duration_s / self.period_s))
        # lockstep: no wall-clock bound (the plant fails a run whose answers stop coming)
        wall_limit = (
            math.inf
            if self.lockstep
            else time.monotonic() + WALL_LIMIT_FACTOR * duration_s + WALL_LIMIT_EXTRA_S
        )
        while True:
            values = self.monitor.values(topics.PLANT_NODE)
            # tick n - 1 published is not enough: its answer may still be on the way
            if values.get("complete") == "true" or int(values.get("tick", 0)) > n:
                self.finished_at = time.monotonic()
                return None
            if stop is not None and stop.is_set():
                return getattr(stop, "reason", "a stop request")
            if time.monotonic() > wall_limit:
                return (
                    f"the wall-clock limit ({WALL_LIMIT_FACTOR:g} x {duration_s:g} s + "
                    f"{WALL_LIMIT_EXTRA_S:g} s)"
                )
            self.check_running()
            time.sleep(0.1)

    def _wait_final_diagnostics(self, timeout_s: float = 3.0) -> None:
        assert self.monitor is not None  # stop calls it only with one
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and not all(
            n in self.monitor.final for n in (topics.PLANT_NODE, topics.CONTROLLER_NODE)
        ):
            time.sleep(0.02)

    def stop(self) -> dict[str, int | None]:
        """Stop the nodes (the plant first: a plant without a controller would go
        fail-safe), the extra commands, then the recorder once it holds what was
        published."""
        codes = {}
        for name in self.node_procs:
            if self.session is not None:
                codes[name] = self.session.end_case(name)
            else:
                codes[name] = self.stop_process(name)
        if self.monitor is not None:
            self._wait_final_diagnostics()
        for name in sorted(n for n in self.procs if n.startswith("extra")):
            codes[name] = self.stop_process(name)
        if self.monitor is not None:
            self.recorder.finish(self.published_counts())
        for f in self._logs:
            f.close()
        self._logs.clear()
        return codes

    def report(self, *, keep_series: bool = True):
        """`BagReport` of the finished run (stops the rig first if it still runs); with
        `keep_series` it holds the aligned samples (memory grows with the run: a long
        run's report is made without)."""
        from rollservo_msgs_util.bag.report import build_report

        if self._report is None or (keep_series and self._report.series is None):
            self.stop()
            self._report = build_report(
                self.record_dir, duration_s=self.duration_s, keep_series=keep_series
            )
        return self._report

    def timeseries(self, duration_s: float | None = None) -> tuple[TimeSeries, dict[str, int]]:
        """Aligned samples of the finished run from its bag, t < `duration_s`."""
        from rollservo_msgs_util.bag.report import build_report

        if duration_s is None or duration_s == self.duration_s:
            report = self.report()
        else:
            self.stop()
            report = build_report(self.record_dir, duration_s=duration_s, keep_series=True)
        return report.series, report.gaps

    def assess(
        self, *, stopped_by: str | None = None, limits: HealthLimits = HealthLimits()
    ) -> tuple[dict[str, Any], list[str]]:
        """`health.assess_run` of the stopped run: (health counts, problems)."""
        assert self.monitor is not None  # a started run's (kept until close)
        duration = self.duration_s if self.duration_s is not None else self.scenario.run.duration_s
        result = self.recorder.result
        bag = (
            None
            if result is None or not result.topics
            else {t: int(v.get("message_count", 0)) for t, v in result.topics.items()}
        )
        return assess_run(
            expected_ticks=int(round(duration / self.period_s)),
            plant=self.monitor.final.get(topics.PLANT_NODE, {}),
            controller=self.monitor.final.get(topics.CONTROLLER_NODE, {}),
            bag_counts=bag,
            stopped_by=stopped_by,
            limits=limits,
        )

    def close(self) -> None:
        if self.session is None:  # (a session's processes and monitor outlive its cases)
            for name in list(self.procs):
                self.stop_process(name)
        self.stop()
        if self.monitor is not None and self.session is None:
            self.monitor.close()
            self.monitor = None
        if not self.keep_bag:
            shutil.rmtree(self.record_dir, ignore_errors=True)
        shutil.rmtree(self._tmp, ignore_errors=True)

    def __enter__(self) -> Rig:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def bag_dir_for(root: str | Path, scenario_name: str, when: float | None = None) -> Path:
    """``<root>/<scenario>-<YYYYmmdd-HHMMSS>`` (``-2``, ``-3``, ... if that exists)."""
    stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(when))
    base = Path(root) / f"{Path(scenario_name).stem}-{stamp}"
    path, n = base, 1
    while path.exists():
        n += 1
        path = base.with_name(f"{base.name}-{n}")
    return path


class StopRequest(threading.Event):
    """Set by SIGINT/SIGTERM/SIGHUP (a closed terminal); remembers which signal."""

    reason = "a stop request"

    def handler(self, signum, _frame) -> None:
        self.reason = signal.Signals(signum).name
        self.set()

    @contextlib.contextmanager
    def installed(self) -> Iterator[None]:
        """This request as the handler of SIGINT, SIGTERM and SIGHUP, inside the block."""
        stop_signals = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
        previous = {s: signal.signal(s, self.handler) for s in stop_signals}
        try:
            yield
        finally:
            for s, h in previous.items():
                signal.signal(s, h)


def _start_and_run(rig: Rig, duration: float, stop: StopRequest) -> tuple[int | None, str | None]:
    """Start the rig and run it: (exit code if it must end now, what stopped it early)."""
    try:
        rig.start()
    except DomainInUseError as exc:
        print(f"run_rig.py: {exc}", file=sys.stderr)
        return EXIT_DOMAIN_IN_USE, None
    except RecordingError as exc:  # nothing ran: nothing lost
        print(
            f"run_rig.py: recording failed, bag {rig.record_dir} not written, rig not "
            f"started: {exc}",
            file=sys.stderr,
        )
        return EXIT_RECORDING_FAILED, None
    except RuntimeError as exc:  # a session whose node process is gone
        print(f"run_rig.py: {exc}", file=sys.stderr)
        return EXIT_NODE_FAILED, None
    started = False
    try:
        rig.wait_ready()
        print(
            f"rig ready on ROS_DOMAIN_ID={rig.domain_id}: scenario {rig.scenario.name}, "
            f"controller {rig.controller}, {duration} s"
            + (f", recording {rig.record_dir}" if rig.keep_bag else "")
            + (
                f", Foxglove live view on {rig.recorder.foxglove_url}"
                if rig.recorder.foxglove_url
                else ""
            ),
            file=sys.stderr,
        )
        started = True
        return None, rig.run_for(duration, stop)
    except DomainInUseError as exc:
        print(f"run_rig.py: {exc}: run stopped", file=sys.stderr)
        return EXIT_DOMAIN_IN_USE, None
    except RecordingError as exc:
        print(
            f"run_rig.py: recording failed, bag {rig.record_dir} incomplete: {exc}",
            file=sys.stderr,
        )
        return None, "the recorder failing"
    except (RuntimeError, TimeoutError) as exc:
        print(f"run_rig.py: {exc}", file=sys.stderr)
        if started and isinstance(exc, RuntimeError):  # a node died mid-run: stop the
            return None, str(exc)  # others, judge the bag, report what ran
        return EXIT_NODE_FAILED, None


def run_rig(args: argparse.Namespace, *, extra_commands: Sequence[Sequence[str]] = ()) -> int:
    """``run_rig.py`` without ``--offline`` (its parsed arguments); returns the exit code.

    `extra_commands` (argv lists) are started before the nodes and stopped after them.
    Every topic is recorded to ``bag_dir_for(args.bag_dir)`` (``--no-record``: to a
    temporary bag deleted at exit); the metrics are computed from the bag. Exit codes:
    see `rollservo_msgs_util.rig.health` (0 ok, 1 node failed or no data, 2 bad arguments,
    3 recording failed, 4 run not trustworthy, 5 another rig on the domain).
    """
    try:
        rig, duration = rig_of(args, extra_commands)
    except ValueError as exc:
        print(f"run_rig.py: {exc}", file=sys.stderr)
        return EXIT_USAGE
    stop = StopRequest()
    with stop.installed():
        code, metrics = run_case(rig, args, duration, stop)
    if args.metrics_json and metrics is not None:
        write_metrics_json(metrics, args.metrics_json)
    return code


def run_case(
    rig: Rig, args: argparse.Namespace, duration: float, stop: StopRequest
) -> tuple[int, dict[str, Any] | None]:
    """Start, run, stop, judge and report one rig (closed after): the exit code and the
    metrics (None: none could be computed)."""
    try:
        code, stopped_by = _start_and_run(rig, duration, stop)
        if code is not None:
            return code, None
        codes = rig.stop()
        report = build_report_or_none(rig)
        health, problems = rig.assess(
            stopped_by=stopped_by,
            limits=HealthLimits(max_loop_fault_fraction=args.max_loop_faults),
        )
        assert rig.monitor is not None  # started: kept until close
        plant_final = dict(rig.monitor.final.get(topics.PLANT_NODE, {}))
    finally:
        rig.close()
    return _report_run(rig, codes, report, health, problems, plant_final)


def rig_of(
    args: argparse.Namespace,
    extra_commands: Sequence[Sequence[str]] = (),
    *,
    scenario_name: str | None = None,
    controller: str | None = None,
    session: LockstepSession | None = None,
) -> tuple[Rig, float]:
    """The `Rig` of ``run_rig.py``'s arguments (or of one case: `scenario_name`,
    `controller`, a case of `session`) and the run's duration (s); ValueError if the
    scenario or the arguments are invalid."""
    scenario_name = scenario_name or args.scenario
    plant_file = getattr(args, "plant_file", None)
    scenario = load_scenario(scenario_name, plant_file=plant_file)
    record_dir = None
    if not getattr(args, "no_record", False):
        # a case of a session: its controller in the name too (bags of one scenario)
        name = scenario.name if session is None else f"{scenario.name}-{controller}"
        record_dir = bag_dir_for(getattr(args, "bag_dir", None) or "bags", name)
    duration = args.duration if args.duration is not None else scenario.run.duration_s
    lockstep = bool(getattr(args, "lockstep", False))
    rig = Rig(
        scenario_name,
        controller or args.controller,
        args.domain_id,
        executor=args.executor,
        rt_priority=0 if lockstep else args.rt_priority,
        extra_commands=extra_commands,
        log_dir=args.log_dir,
        record_dir=record_dir,
        duration_s=duration,
        lockstep=lockstep,
        foxglove_port=getattr(args, "foxglove", None),
        external_timeout_s=getattr(args, "external_timeout", None) or DEFAULT_EXTERNAL_TIMEOUT_S,
        session=session,
        plant_file=plant_file,
    )
    return rig, duration


def _report_run(
    rig: Rig,
    codes: dict[str, int | None],
    report,
    health: dict[str, Any],
    problems: list[str],
    plant_final: dict[str, Any],
) -> tuple[int, dict[str, Any] | None]:
    """Print the stopped run's metrics, health, problems and bag; returns the exit code
    and the metrics."""
    result = rig.recorder.result
    recording_ok = result is None or result.ok
    if result is not None and not result.ok:  # not recording_ok
        print(
            f"run_rig.py: recording failed, bag {result.bag} incomplete or missing: "
            f"{result.error}",
            file=sys.stderr,
        )
    if report is None:
        print("run_rig.py: no data in the bag: nothing to compute metrics from", file=sys.stderr)
        return (EXIT_NODE_FAILED if recording_ok else EXIT_RECORDING_FAILED), None
    metrics = {**report.metrics, "health": health, "problems": problems}
    if not rig.keep_bag:
        metrics.pop("bag", None)
    print(format_table([metrics]))
    _print_health(rig, health, codes, plant_final)
    for line in problems:
        print(f"run_rig.py: untrustworthy run: {line}", file=sys.stderr)
    if rig.keep_bag:
        complete = (
            result is not None
            and result.ok
            and not any(p.startswith("bag incomplete") for p in problems)
        )
        print(
            f"bag: {rig.record_dir} ({result.message_count if result else 0} messages"
            f"{'' if complete else ', INCOMPLETE'})"
        )
    return exit_code(recording_ok=recording_ok, node_codes=codes, problems=problems), metrics


def _print_health(
    rig: Rig, health: dict[str, Any], codes: dict[str, int | None], plant_final: dict[str, Any]
) -> None:
    """The run's health summary on stderr (and the lockstep speed)."""
    print(
        f"plant ticks {health['ticks']}/{health['expected_ticks']}, late ticks "
        f"{health['late_ticks']}, stale commands {health['stale_commands']}, controller "
        f"missed samples {health['controller_missed_samples']}, fail-safe events "
        f"{health['fail_safe_events']}, sim time behind "
        f"{health['sim_time_behind_s'] * 1e3:.2f} ms; exit codes {codes}",
        file=sys.stderr,
    )
    if rig.lockstep:
        wall = float(plant_final.get("run_wall_time_s", "nan"))
        sim = float(plant_final.get("sim_time_s", "nan"))
        print(
            f"lockstep: {sim:g} s simulated in {wall:.2f} s wall time "
            f"({sim / wall:.2f}x real time)",
            file=sys.stderr,
        )


def build_report_or_none(rig: Rig):
    """The run's `BagReport` (metrics and counts, not the samples), or None if the bag
    holds no aligned samples."""
    from rollservo_msgs_util.bag.errors import BagError

    try:
        return rig.report(keep_series=False)
    except BagError:
        return None
