"""Process launcher of the ROS 2 rig: plant and controller as separate OS processes.

`run_rig(args)` is the body of ``run_rig.py`` without ``--offline`` (it takes the parsed
arguments of ``run_rig.py``); `Rig` is the same for tests and benchmarks.

Sequence: start the bag recorder (``python -m rollservo_msgs_util record``) and wait for its
``READY`` line, start the extra commands, then plant and controller with ``ROS_DOMAIN_ID``
set; wait until every endpoint is matched (the in-process monitor's readers see the
writers; the controller reports the position writer and, with a recorder, 3 command and
2 reference/estimate readers; the plant accepts ``running:=true`` only when its position
topic has the controller, the monitor and the recorder as readers, its truth topic the
monitor and the recorder, and its command topic a writer), so the recorder holds tick 0;
run the scenario for its duration in simulated time, or until Ctrl-C; stop the nodes, then
the extra commands, then the recorder; build a `TimeSeries` from what the nodes published
with `rollservo_msgs_util.series` (the same conversion the bag report uses) and print the
same metrics as the offline runner.

A recorder that fails (unwritable directory, disk full) never stops the rig: the run goes
on without it and its ``error:`` line is reported at the end.
"""

from __future__ import annotations

import argparse
import gc
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any


from rollservo_core.metrics import compute_metrics, format_table, write_metrics_json
from rollservo_core.scenario import load_scenario, resolve_scenario_path
from rollservo_core.timeseries import TimeSeries
from rollservo_msgs_util import topics
from rollservo_msgs_util.ros_params import params_files
from rollservo_msgs_util.series import TopicData, decode_joint_states, parse_run_info, \
    timeseries_from_topics

STOP_TIMEOUT_S = 10.0
"""How long a process gets to exit after SIGINT before it is killed."""
RECORDER_READY_TIMEOUT_S = 30.0
"""How long the recorder gets to print READY before the rig runs without it."""
RECORDER_QUEUE_DEPTH = 10000
"""Recorder subscription depth: 10 s per 1 kHz topic, so a recorder starved for a while on
a busy host (its Python executor falls behind while DDS keeps receiving) loses nothing."""
RECORDER_FLUSH_INTERVAL_S = 0.1
"""Recorder flush period: a kill -9 loses at most this plus the recorder's backlog."""
RECORDER_NICE = -20
"""Nice value of the recorder process (needs the permission to raise priority)."""
RECORDER_CATCH_UP_S = 30.0
"""After the nodes stop: longest wait for the recorder to write what it has queued."""


def node_command(package: str, scenario: str | Path, *, executor: str = "events",
                 params: dict[str, Any] | None = None, rt_priority: int = 0) -> list[str]:
    """argv that starts ``python -m <package>`` with the scenario's params files."""
    argv = [sys.executable, "-m", package, "--executor", executor,
            "--rt-priority", str(rt_priority), "--ros-args"]
    for path in params_files(scenario):
        argv += ["--params-file", str(path)]
    stem = resolve_scenario_path(scenario).stem
    for key, value in {"scenario.name": stem, **(params or {})}.items():
        text = str(value).lower() if isinstance(value, bool) else str(value)
        argv += ["-p", f"{key}:={text}"]
    return argv


def _fifo(priority: int):
    """preexec_fn: SCHED_FIFO `priority` for the child, normal scheduler if not permitted."""
    def apply() -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        except (OSError, AttributeError):
            pass
    return apply


@dataclass
class _Stream:
    """Raw (serialised) messages of one topic, appended by the monitor's callback."""

    raw: list = field(default_factory=list)
    rx_ns: list = field(default_factory=list)
    total: int = 0  # also counts messages received while not recording


class RigMonitor:
    """In-process rclpy node that collects the rig topics without deserialising them.

    Raw subscriptions keep the per-message cost to a list append, so one Python thread
    keeps up with 5 topics at 1 kHz (the counts are checked in the tests and printed).
    """

    TOPICS = (topics.POSITION, topics.TRUTH, topics.REFERENCE, topics.COMMAND,
              topics.ESTIMATE)

    def __init__(self, domain_id: int) -> None:
        # objects alive now never die during the run: keep them out of the cyclic GC, whose
        # full collections would otherwise rescan them while 5 kHz of messages arrive
        gc.freeze()
        import rclpy
        from rclpy.context import Context
        from rclpy.node import Node
        from rclpy.signals import SignalHandlerOptions

        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain_id,
                   signal_handler_options=SignalHandlerOptions.NO)
        self.node = Node("rollservo_rig_monitor", context=self.context)
        self.streams = {name: _Stream() for name in self.TOPICS}
        self.recording = False
        self.subs = {}
        for name in self.TOPICS:
            self.subs[name] = self.node.create_subscription(
                topics.TYPES[name], name, self._make_cb(self.streams[name]),
                topics.RECORD_SUB_QOS, raw=True)
        self.run_infos: list[dict[str, Any]] = []
        self.sub_run_info = self.node.create_subscription(
            topics.TYPES[topics.RUN_INFO], topics.RUN_INFO, self._on_run_info,
            topics.RUN_INFO_QOS)
        self.diagnostics: dict[str, Any] = {}
        self.sub_diag = self.node.create_subscription(
            topics.TYPES[topics.DIAGNOSTICS], topics.DIAGNOSTICS, self._on_diag,
            topics.DIAGNOSTICS_QOS)
        from rcl_interfaces.srv import SetParameters
        self._param_clients = {
            n: self.node.create_client(SetParameters, f"/{n}/set_parameters")
            for n in (topics.PLANT_NODE, topics.CONTROLLER_NODE)}
        self._stop = threading.Event()
        from rclpy.experimental import EventsExecutor
        self.executor = EventsExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._thread = threading.Thread(target=self._spin, name="rig-monitor", daemon=True)
        self._thread.start()

    def _make_cb(self, stream: _Stream):
        raw, rx = stream.raw, stream.rx_ns

        def callback(data: bytes) -> None:
            stream.total += 1
            if self.recording:
                raw.append(data)
                rx.append(time.monotonic_ns())
        return callback

    def _on_run_info(self, msg) -> None:
        try:
            doc = parse_run_info(msg.data)
        except ValueError:
            return
        if doc not in self.run_infos:
            self.run_infos.append(doc)

    def _on_diag(self, msg) -> None:
        from rollservo_msgs_util.diagnostics import status_values
        for st in msg.status:
            self.diagnostics[st.hardware_id] = (st.level, st.message, status_values(st))

    def _spin(self) -> None:
        while not self._stop.is_set() and self.context.ok():
            self.executor.spin_once(timeout_sec=0.05)

    # -- discovery and parameters -------------------------------------------------------
    def readers_matched(self, names: Sequence[str]) -> bool:
        return all(self.subs[n].get_publisher_count() >= 1 for n in names)

    def set_parameters(self, node_name: str, values: dict[str, Any],
                       timeout_s: float = 2.0) -> list[tuple[bool, str]]:
        """SetParameters service call; [(successful, reason)] per value."""
        from rcl_interfaces.srv import SetParameters
        from rclpy.parameter import Parameter
        client = self._param_clients[node_name]
        if not client.wait_for_service(timeout_sec=timeout_s):
            return [(False, "service not available")] * len(values)
        req = SetParameters.Request()
        req.parameters = [Parameter(k, value=v).to_parameter_msg() for k, v in values.items()]
        done = threading.Event()
        future = client.call_async(req)
        future.add_done_callback(lambda _f: done.set())
        if not done.wait(timeout_s):
            return [(False, "timeout")] * len(values)
        return [(r.successful, r.reason) for r in future.result().results]

    def close(self) -> None:
        import rclpy
        self._stop.set()
        self._thread.join(2.0)
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)

    # -- results ------------------------------------------------------------------------
    def counts(self) -> dict[str, int]:
        return {name: len(s.raw) for name, s in self.streams.items()}

    def topic_data(self, name: str) -> TopicData:
        """Decoded JointStates of a monitored topic (`rollservo_msgs_util.series`)."""
        return decode_joint_states(self.streams[name].raw)


def build_timeseries(monitor: RigMonitor, *, duration_s: float | None = None
                     ) -> tuple[TimeSeries, dict[str, int]]:
    """What the monitor received -> (TimeSeries, gaps), by `series.timeseries_from_topics`.

    Metadata and the controller's model terms come from the ``/rollservo/run_info``
    documents the monitor received, exactly as for a recorded bag.
    """
    data = {name: monitor.topic_data(name) for name in RigMonitor.TOPICS}
    return timeseries_from_topics(data, monitor.run_infos, source="ros2_rig",
                                  duration_s=duration_s)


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


class Rig:
    """Plant + controller processes, the monitor, and optional extra processes.

    Parameters
    ----------
    scenario, controller : str
        Scenario name/path and controller type.
    domain_id : int
        ROS_DOMAIN_ID of every process.
    extra_commands : sequence of argv lists
        Started before the nodes and stopped after them (e.g. the bag recorder). They get
        the same environment (ROS_DOMAIN_ID set).
    log_dir : path, optional
        Write each process's stdout/stderr to ``<log_dir>/<name>.log`` instead of
        inheriting the terminal.
    record_dir : path, optional
        Record every topic of the domain into this (new) bag directory with
        ``python -m rollservo_msgs_util record``; the plant starts only once the recorder
        has matched every rig topic. A failing recorder does not stop the rig
        (`recorder_result`).
    duration_s : float, optional
        Passed to the controller as ``scenario.duration_s`` (it goes into run_info).
    """

    def __init__(self, scenario: str, controller: str, domain_id: int, *,
                 executor: str = "events", rt_priority: int = 0,
                 extra_commands: Sequence[Sequence[str]] = (),
                 log_dir: str | Path | None = None,
                 plant_params: dict[str, Any] | None = None,
                 controller_params: dict[str, Any] | None = None,
                 record_dir: str | Path | None = None,
                 duration_s: float | None = None) -> None:
        self.scenario_name = scenario
        self.scenario = load_scenario(scenario)
        self.controller = controller
        self.domain_id = int(domain_id)
        self.executor = executor
        self.rt_priority = int(rt_priority)
        self.extra_commands = [list(c) for c in extra_commands]
        self.log_dir = Path(log_dir) if log_dir else None
        self.plant_params = {"running": False, "start_min_position_subscribers": 2,
                             **(plant_params or {})}
        self.controller_params = {"controller": controller, **(controller_params or {})}
        if duration_s is not None:
            self.controller_params.setdefault("scenario.duration_s", float(duration_s))
        self.record_dir = Path(record_dir).absolute() if record_dir else None
        self.recorder_readers = 0  # 1 while a recorder takes part in the start condition
        self.recorder_result: RecorderResult | None = None
        self._recorder_lines: list[str] = []
        self._recorder_ready = threading.Event()
        self._recorder_tmp: Path | None = None
        self.env = {**os.environ, "ROS_DOMAIN_ID": str(self.domain_id)}
        self.procs: dict[str, subprocess.Popen] = {}
        self.monitor: RigMonitor | None = None
        self._logs = []

    # -- processes ----------------------------------------------------------------------
    def _spawn(self, name: str, argv: Sequence[str], *, stdout_pipe: bool = False,
               stderr_path: Path | None = None, rt_priority: int = 0) -> subprocess.Popen:
        out = err = None
        if stderr_path is not None:
            err = open(stderr_path, "ab")  # noqa: SIM115 - closed in stop
            self._logs.append(err)
        if self.log_dir is not None and stderr_path is None:
            self.log_dir.mkdir(parents=True, exist_ok=True)
            out = open(self.log_dir / f"{name}.log", "ab")  # noqa: SIM115 - closed in stop
            self._logs.append(out)
        # own session: a terminal Ctrl-C reaches only the launcher, which stops the
        # children in order (nodes first, recorder last)
        proc = subprocess.Popen(list(argv), env=self.env,
                                stdout=subprocess.PIPE if stdout_pipe else out,
                                stderr=err if err else (subprocess.STDOUT if out else None),
                                start_new_session=True,
                                preexec_fn=_fifo(rt_priority) if rt_priority else None)
        self.procs[name] = proc
        return proc

    def plant_command(self) -> list[str]:
        return node_command("rollservo_plant", self.scenario_name, executor=self.executor,
                            params=self.plant_params, rt_priority=self.rt_priority)

    def controller_command(self) -> list[str]:
        return node_command("rollservo_controller", self.scenario_name,
                            executor=self.executor, params=self.controller_params,
                            rt_priority=self.rt_priority)

    # -- recorder -----------------------------------------------------------------------
    def _start_recorder(self) -> None:
        import tempfile
        self._recorder_tmp = Path(tempfile.mkdtemp(prefix="rollservo-recorder-"))
        log = (self.log_dir / "recorder.log") if self.log_dir else \
            self._recorder_tmp / "recorder.log"
        log.parent.mkdir(parents=True, exist_ok=True)
        self._recorder_log = log
        argv = [sys.executable, "-m", "rollservo_msgs_util", "record", "--output",
                str(self.record_dir), "--domain-id", str(self.domain_id),
                "--summary-json", str(self._recorder_tmp / "summary.json"),
                "--queue-depth", str(RECORDER_QUEUE_DEPTH),
                "--flush-interval", str(RECORDER_FLUSH_INTERVAL_S)]
        # normal scheduler on purpose: a SCHED_FIFO recorder starved the monitor for
        # seconds on this 2-core host; a higher nice priority than the monitor (whose reader
        # is 10 s deep) keeps the recorder's backlog, i.e. what a kill -9 loses, short
        proc = self._spawn("recorder", argv, stdout_pipe=True, stderr_path=log)
        try:
            os.setpriority(os.PRIO_PROCESS, proc.pid, RECORDER_NICE)
        except OSError:  # not permitted: stay at the launcher's priority
            pass

        def read() -> None:
            for line in proc.stdout:
                text = line.decode(errors="replace").strip()
                self._recorder_lines.append(text)
                if text.startswith("READY"):
                    self._recorder_ready.set()
            self._recorder_ready.set()  # EOF: exited (READY or not)
        threading.Thread(target=read, name="recorder-stdout", daemon=True).start()
        self._recorder_ready.wait(RECORDER_READY_TIMEOUT_S)
        if any(x.startswith("READY") for x in self._recorder_lines) and proc.poll() is None:
            self.recorder_readers = 1
        elif proc.poll() is None:
            self._recorder_failure = f"no READY from the recorder within " \
                                     f"{RECORDER_READY_TIMEOUT_S:g} s"

    def _recorder_error(self) -> str | None:
        failure = getattr(self, "_recorder_failure", None)
        try:
            lines = self._recorder_log.read_text(errors="replace").splitlines()
        except (OSError, AttributeError):
            lines = []
        errors = [x for x in lines if x.startswith("error:")]
        return errors[-1] if errors else failure

    def _recorder_lost(self) -> bool:
        """True (and the start condition relaxed) if the recorder has exited."""
        proc = self.procs.get("recorder")
        if self.recorder_readers and proc is not None and proc.poll() is not None:
            self.recorder_readers = 0
            self.plant_params.update(self._plant_start_params())
            return True
        return False

    def _plant_start_params(self) -> dict[str, int]:
        return {"start_min_position_subscribers": 2 + self.recorder_readers,
                "start_min_truth_subscribers": 1 + self.recorder_readers}

    def _recorded_counts(self) -> dict[str, int]:
        """Per-topic counts the recorder has flushed (its ``metadata.yaml``, every 0.5 s)."""
        from rollservo_msgs_util.bag.metadata import METADATA_FILE, load_metadata_yaml
        try:
            info = load_metadata_yaml(self.record_dir / METADATA_FILE)
        except Exception:  # noqa: BLE001 - absent or being replaced: nothing known yet
            return {}
        entries = (info or {}).get("topics_with_message_count") or []
        return {e["topic_metadata"]["name"]: int(e["message_count"]) for e in entries}

    def _wait_recorder_caught_up(self) -> None:
        """Wait until the bag holds what the monitor received, or no progress for 2 s.

        The recorder's executor can run seconds behind DDS on a loaded host (the messages
        wait in its deep subscription queues); stopping it then would cut the bag short.
        """
        proc = self.procs.get("recorder")
        if proc is None or self.monitor is None:
            return
        targets = {name: s.total for name, s in self.monitor.streams.items()}
        deadline = time.monotonic() + RECORDER_CATCH_UP_S
        last, last_change = None, time.monotonic()
        while time.monotonic() < deadline and proc.poll() is None:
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
            summary = json.loads((self._recorder_tmp / "summary.json").read_text())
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

    def start(self) -> None:
        if self.record_dir is not None:
            self._start_recorder()
        self.plant_params.update(self._plant_start_params())
        for i, argv in enumerate(self.extra_commands):
            self._spawn(f"extra{i}", argv)
        self.monitor = RigMonitor(self.domain_id)
        self._spawn("plant", self.plant_command())
        self._spawn("controller", self.controller_command())

    def start_controller(self) -> subprocess.Popen:
        """(Re)start only the controller process (fail-safe tests)."""
        return self._spawn("controller", self.controller_command())

    def stop_process(self, name: str, sig: int = signal.SIGINT) -> int | None:
        proc = self.procs.get(name)
        if proc is None:
            return None
        if proc.poll() is None:
            proc.send_signal(sig)
            try:
                proc.wait(STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        return proc.returncode

    def wait_ready(self, timeout_s: float = 60.0) -> None:
        """Wait for discovery and matching, then start the plant (sim time 0)."""
        assert self.monitor is not None
        deadline = time.monotonic() + timeout_s
        needed = [topics.POSITION, topics.TRUTH, topics.REFERENCE, topics.COMMAND]
        reason = "monitor readers not matched"
        while time.monotonic() < deadline:
            self._check_alive()
            if self._recorder_lost():  # run on without it (reported at the end)
                self.monitor.set_parameters(topics.PLANT_NODE, self._plant_start_params())
            ctrl = self.monitor.diagnostics.get(topics.CONTROLLER_NODE)
            values = ctrl[2] if ctrl is not None else {}
            rec = self.recorder_readers
            want = {"position_writers_matched": 1, "command_readers_matched": 2 + rec,
                    "reference_readers_matched": 1 + rec,
                    "estimate_readers_matched": 1 + rec}
            short = [f"{k} {values.get(k, 0)}/{n}" for k, n in want.items()
                     if int(values.get(k, 0)) < n]
            if short:
                reason = "controller not matched yet: " + ", ".join(short)
            elif self.monitor.readers_matched(needed):
                result = self.monitor.set_parameters(topics.PLANT_NODE, {"running": True})
                ok, reason = result[0]
                if ok:
                    return
            time.sleep(0.05)
        raise TimeoutError(f"rig not ready after {timeout_s} s: {reason}")

    def _check_alive(self) -> None:
        for name in ("plant", "controller"):
            proc = self.procs.get(name)
            if proc is not None and proc.poll() is not None:
                raise RuntimeError(f"{name} exited early with code {proc.returncode}")

    def record(self, on: bool = True) -> None:
        assert self.monitor is not None
        self.monitor.recording = on

    def run_for(self, duration_s: float, stop: threading.Event | None = None) -> None:
        """Until the truth topic reached `duration_s` of simulated time (or `stop`)."""
        assert self.monitor is not None
        n = int(round(duration_s / self.scenario.run.control_period_s))
        truth = self.monitor.streams[topics.TRUTH].raw
        wall_limit = time.monotonic() + 3.0 * duration_s + 10.0
        while len(truth) < n and time.monotonic() < wall_limit:
            if stop is not None and stop.is_set():
                break
            self._check_alive()
            time.sleep(0.02)

    def _wait_monitor_quiet(self, quiet_s: float = 0.3, timeout_s: float = 10.0) -> None:
        """Until the monitor received nothing for `quiet_s` (its executor may lag DDS)."""
        deadline = time.monotonic() + timeout_s
        last, since = None, time.monotonic()
        while time.monotonic() < deadline:
            totals = [s.total for s in self.monitor.streams.values()]
            if totals != last:
                last, since = totals, time.monotonic()
            elif time.monotonic() - since >= quiet_s:
                return
            time.sleep(0.05)

    def stop(self) -> dict[str, int | None]:
        codes = {}
        for name in ("plant", "controller"):
            codes[name] = self.stop_process(name)
        if self.monitor is not None:
            self._wait_monitor_quiet()
            self.monitor.recording = False
        for name in sorted(n for n in self.procs if n.startswith("extra")):
            codes[name] = self.stop_process(name)
        self._finish_recorder()
        for f in self._logs:
            f.close()
        self._logs.clear()
        return codes

    def close(self) -> None:
        self.stop()
        if self.monitor is not None:
            self.monitor.close()
            self.monitor = None

    def timeseries(self, duration_s: float | None = None) -> tuple[TimeSeries, dict[str, int]]:
        """What the monitor received, t < `duration_s` (default: the run_info duration)."""
        assert self.monitor is not None
        return build_timeseries(self.monitor, duration_s=duration_s)

    def __enter__(self) -> Rig:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


EXIT_RECORDING_FAILED = 3
"""run_rig.py exit code when the rig ran (metrics printed) but the bag recording failed."""


def bag_dir_for(root: str | Path, scenario_name: str, when: float | None = None) -> Path:
    """``<root>/<scenario>-<YYYYmmdd-HHMMSS>`` (``-2``, ``-3``, ... if that exists)."""
    stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(when))
    base = Path(root) / f"{Path(scenario_name).stem}-{stamp}"
    path, n = base, 1
    while path.exists():
        n += 1
        path = base.with_name(f"{base.name}-{n}")
    return path


def run_rig(args: argparse.Namespace, *,
            extra_commands: Sequence[Sequence[str]] = ()) -> int:
    """``run_rig.py`` without ``--offline`` (its parsed arguments); returns the exit code.

    `extra_commands` (argv lists) are started before the nodes and stopped after them.
    Unless ``args.no_record``, every topic is recorded to ``bag_dir_for(args.bag_dir)``.
    Exit codes: 0 ok; 1 a node failed or no data; 2 bad arguments;
    `EXIT_RECORDING_FAILED` the rig ran but the recording failed (error printed).
    """
    stop = threading.Event()
    previous = {s: signal.signal(s, lambda *_: stop.set())
                for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        scenario = load_scenario(args.scenario)
        record_dir = None
        if not getattr(args, "no_record", False):
            record_dir = bag_dir_for(getattr(args, "bag_dir", None) or "bags", scenario.name)
        rig = Rig(args.scenario, args.controller, args.domain_id, executor=args.executor,
                  rt_priority=args.rt_priority, extra_commands=extra_commands,
                  log_dir=args.log_dir, record_dir=record_dir, duration_s=args.duration)
    except ValueError as exc:
        for s, h in previous.items():
            signal.signal(s, h)
        print(f"run_rig.py: {exc}", file=sys.stderr)
        return 2
    duration = args.duration if args.duration is not None else rig.scenario.run.duration_s
    try:
        rig.start()
        if rig.record_dir is not None and not rig.recorder_readers:
            print(f"run_rig.py: warning: recorder did not start, running without a bag: "
                  f"{rig._recorder_error() or 'unknown reason'}", file=sys.stderr)
        rig.record(True)
        rig.wait_ready()
        print(f"rig ready on ROS_DOMAIN_ID={args.domain_id}: scenario {rig.scenario.name}, "
              f"controller {args.controller}, {duration} s"
              + (f", recording {rig.record_dir}" if rig.recorder_readers else ""),
              file=sys.stderr)
        rig.run_for(duration, stop)
        codes = rig.stop()
        counts = rig.monitor.counts()
        ts, gaps = rig.timeseries(duration)
        diag = dict(rig.monitor.diagnostics)
    except (RuntimeError, TimeoutError, ValueError) as exc:
        print(f"run_rig.py: {exc}", file=sys.stderr)
        rig.close()
        return 1
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
    rig.close()
    if len(ts) < 2:
        print("run_rig.py: no data collected", file=sys.stderr)
        return 1
    metrics = compute_metrics(ts)
    print(format_table([metrics]))
    plant = diag.get(topics.PLANT_NODE, (None, "", {}))[2]
    codes.pop("recorder", None)
    print(f"monitor received {counts}; aligned {gaps}; plant late ticks "
          f"{plant.get('late_ticks', '?')}, stale commands {plant.get('stale_commands', '?')}; "
          f"exit codes {codes}", file=sys.stderr)
    if args.metrics_json:
        write_metrics_json(metrics, args.metrics_json)
    code = 0 if all(c == 0 for c in codes.values()) else 1
    result = rig.recorder_result
    if result is not None:
        if result.ok:
            print(f"bag: {result.bag} ({result.message_count} messages)")
        else:
            print(f"run_rig.py: recording failed, bag {result.bag} incomplete or missing: "
                  f"{result.error}", file=sys.stderr)
            print(f"bag: none (recording failed: {result.error})")
            code = code or EXIT_RECORDING_FAILED
    return code
