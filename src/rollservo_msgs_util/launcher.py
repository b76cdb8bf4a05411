"""Process launcher of the ROS 2 rig: plant and controller as separate OS processes.

`run_rig(args)` is the body of ``run_rig.py`` without ``--offline`` (it takes the parsed
arguments of ``run_rig.py``); `Rig` is the same for tests and benchmarks.

Sequence: start the extra commands (e.g. the bag recorder), then plant and controller with
``ROS_DOMAIN_ID`` set; wait until every endpoint is matched (the in-process monitor's
readers see the writers, and the plant accepts ``running:=true`` only when its position
topic has the controller and the monitor as readers and its command topic a writer); run
the scenario for its duration in simulated time, or until Ctrl-C; stop the nodes, then the
extra commands; build a `TimeSeries` from what the nodes published (true position from the
truth topic, x_d from the reference topic, u from the command topic, aligned by sample
stamp) and print the same metrics as the offline runner.
"""

from __future__ import annotations

import argparse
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

import numpy as np

from rollservo_core.metrics import compute_metrics, format_table, write_metrics_json
from rollservo_core.scenario import load_scenario, resolve_scenario_path
from rollservo_core.timeseries import TimeSeries
from rollservo_msgs_util import topics
from rollservo_msgs_util.ros_params import params_files

STOP_TIMEOUT_S = 10.0
"""How long a process gets to exit after SIGINT before it is killed."""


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


@dataclass
class _Stream:
    """Raw (serialised) messages of one topic, appended by the monitor's callback."""

    raw: list = field(default_factory=list)
    rx_ns: list = field(default_factory=list)


class RigMonitor:
    """In-process rclpy node that collects the rig topics without deserialising them.

    Raw subscriptions keep the per-message cost to a list append, so one Python thread
    keeps up with 5 topics at 1 kHz (the counts are checked in the tests and printed).
    """

    TOPICS = (topics.POSITION, topics.TRUTH, topics.REFERENCE, topics.COMMAND,
              topics.ESTIMATE)

    def __init__(self, domain_id: int) -> None:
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
            if self.recording:
                raw.append(data)
                rx.append(time.monotonic_ns())
        return callback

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

    def decoded(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """(stamps ns, values (n, m)) of a JointState topic; values are ``position``."""
        from rclpy.serialization import deserialize_message
        kind = topics.TYPES[name]
        stamps, rows = [], []
        for data in self.streams[name].raw:
            msg = deserialize_message(data, kind)
            stamps.append(msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec)
            rows.append(tuple(msg.position))
        if not rows:
            return np.zeros(0, dtype=np.int64), np.zeros((0, 0))
        return np.asarray(stamps, dtype=np.int64), np.asarray(rows, dtype=float)


def build_timeseries(monitor: RigMonitor, *, scenario_name: str, controller: str,
                     settle_time_s: float, period_s: float, reference: Any,
                     b0: float) -> tuple[TimeSeries, dict[str, int]]:
    """Align truth, reference, command (and position, estimate) by stamp -> TimeSeries."""
    data = {name: monitor.decoded(name) for name in RigMonitor.TOPICS}
    required = (topics.TRUTH, topics.REFERENCE, topics.COMMAND, topics.POSITION)
    common = None
    for name in required:
        stamps = data[name][0]
        common = set(stamps.tolist()) if common is None else common & set(stamps.tolist())
    stamps = np.array(sorted(common or ()), dtype=np.int64)
    gaps = {"samples_aligned": int(len(stamps))}
    period_ns = int(round(period_s * 1e9))
    for name in required:  # samples absent within the span [0, last aligned stamp]
        seen = {s for s in data[name][0].tolist() if len(stamps) and s <= stamps[-1]}
        expected = int(stamps[-1] // period_ns + 1) if len(stamps) else 0
        gaps[f"missing_{name.rsplit('/', 1)[-1]}"] = max(0, expected - len(seen))

    def column(name: str, index: int) -> np.ndarray:
        st, vals = data[name]
        lookup = {s: i for i, s in enumerate(st.tolist())}
        return np.array([vals[lookup[s], index] for s in stamps.tolist()])

    tr = {f: i for i, f in enumerate(topics.TRUTH_FIELDS)}
    cols = {
        "x_d": column(topics.REFERENCE, 0), "x": column(topics.TRUTH, tr["true_position_m"]),
        "y": column(topics.POSITION, 0), "u": column(topics.COMMAND, 0),
        "p_l": column(topics.TRUTH, tr["load_pressure_pa"]),
    }
    for j in range(4):
        cols[f"r{j + 1}"] = column(topics.REFERENCE, j + 1)
    est_stamps = set(data[topics.ESTIMATE][0].tolist())
    if est_stamps and set(stamps.tolist()) <= est_stamps:
        for j in range(4):
            cols[f"z{j + 1}"] = column(topics.ESTIMATE, j)
        cols["f"] = column(topics.TRUTH, tr["jerk_m_s3"]) - b0 * column(
            topics.TRUTH, tr["applied_command"])
    meta = {"scenario": scenario_name, "controller": controller, "source": "ros2_rig",
            "settle_time_s": settle_time_s, "control_period_s": period_s,
            "reference_kind": reference.kind, "step_time_s": reference.step_time_s,
            "amplitude_m": abs(reference.amplitude_m)}
    return TimeSeries.from_mapping(stamps * 1e-9, cols, meta), gaps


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
    """

    def __init__(self, scenario: str, controller: str, domain_id: int, *,
                 executor: str = "events", rt_priority: int = 0,
                 extra_commands: Sequence[Sequence[str]] = (),
                 log_dir: str | Path | None = None,
                 plant_params: dict[str, Any] | None = None,
                 controller_params: dict[str, Any] | None = None) -> None:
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
        self.env = {**os.environ, "ROS_DOMAIN_ID": str(self.domain_id)}
        self.procs: dict[str, subprocess.Popen] = {}
        self.monitor: RigMonitor | None = None
        self._logs = []

    # -- processes ----------------------------------------------------------------------
    def _spawn(self, name: str, argv: Sequence[str]) -> subprocess.Popen:
        out = None
        if self.log_dir is not None:
            self.log_dir.mkdir(parents=True, exist_ok=True)
            out = open(self.log_dir / f"{name}.log", "ab")  # noqa: SIM115 - closed in stop
            self._logs.append(out)
        # own session: a terminal Ctrl-C reaches only the launcher, which stops the
        # children in order (nodes first, recorder last)
        proc = subprocess.Popen(list(argv), env=self.env, stdout=out,
                                stderr=subprocess.STDOUT if out else None,
                                start_new_session=True)
        self.procs[name] = proc
        return proc

    def plant_command(self) -> list[str]:
        return node_command("rollservo_plant", self.scenario_name, executor=self.executor,
                            params=self.plant_params, rt_priority=self.rt_priority)

    def controller_command(self) -> list[str]:
        return node_command("rollservo_controller", self.scenario_name,
                            executor=self.executor, params=self.controller_params,
                            rt_priority=self.rt_priority)

    def start(self) -> None:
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
            ctrl = self.monitor.diagnostics.get(topics.CONTROLLER_NODE)
            ctrl_matched = ctrl is not None and int(ctrl[2].get(
                "position_writers_matched", 0)) >= 1
            if not ctrl_matched:
                reason = "controller has not matched the position writer yet"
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
        self.record(False)

    def stop(self) -> dict[str, int | None]:
        codes = {}
        for name in ("plant", "controller"):
            codes[name] = self.stop_process(name)
        if self.monitor is not None:
            self.monitor.recording = False
        for name in sorted(n for n in self.procs if n.startswith("extra")):
            codes[name] = self.stop_process(name)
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
        assert self.monitor is not None
        sc = self.scenario
        ts, gaps = build_timeseries(
            self.monitor, scenario_name=sc.name, controller=self.controller,
            settle_time_s=sc.run.settle_time_s, period_s=sc.run.control_period_s,
            reference=sc.reference, b0=sc.controllers.eso.input_gain_m_s3)
        if duration_s is not None:
            keep = ts.t < duration_s - 0.5 * sc.run.control_period_s
            ts = TimeSeries(ts.t[keep], {k: v[keep] for k, v in ts.columns.items()}, ts.meta)
        return ts, gaps

    def __enter__(self) -> Rig:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def run_rig(args: argparse.Namespace, *,
            extra_commands: Sequence[Sequence[str]] = ()) -> int:
    """``run_rig.py`` without ``--offline`` (its parsed arguments); returns the exit code.

    `extra_commands` (argv lists) are started before the nodes and stopped after them.
    """
    stop = threading.Event()
    previous = {s: signal.signal(s, lambda *_: stop.set())
                for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        rig = Rig(args.scenario, args.controller, args.domain_id, executor=args.executor,
                  rt_priority=args.rt_priority, extra_commands=extra_commands, log_dir=args.log_dir)
    except ValueError as exc:
        print(f"run_rig.py: {exc}", file=sys.stderr)
        return 2
    duration = args.duration if args.duration is not None else rig.scenario.run.duration_s
    try:
        rig.start()
        rig.record(True)
        rig.wait_ready()
        print(f"rig ready on ROS_DOMAIN_ID={args.domain_id}: scenario {rig.scenario.name}, "
              f"controller {args.controller}, {duration} s", file=sys.stderr)
        rig.run_for(duration, stop)
        counts = rig.monitor.counts()
        codes = rig.stop()
        ts, gaps = rig.timeseries(duration)
        diag = dict(rig.monitor.diagnostics)
    except (RuntimeError, TimeoutError) as exc:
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
    print(f"monitor received {counts}; aligned {gaps}; plant late ticks "
          f"{plant.get('late_ticks', '?')}, stale commands {plant.get('stale_commands', '?')}; "
          f"exit codes {codes}", file=sys.stderr)
    if args.metrics_json:
        write_metrics_json(metrics, args.metrics_json)
    return 0 if all(c == 0 for c in codes.values()) else 1
