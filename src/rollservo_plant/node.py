"""ROS 2 shell of the servo-cylinder plant: a 1 kHz wall-clock timer around the core model.

Tick k (simulated time t_k = k T, T = ``scenario.control_period_s``):

1. take the valve command that answers sample k-1-d (d = ``scenario.command_delay_periods``)
   — exactly as the offline simulator applies u_(k-1-d) over [t_(k-1), t_k]; if it has not
   arrived, hold the newest earlier one (counted as a stale command);
2. integrate the core model over T with the scenario's sub-steps (tick 0 only resets);
3. publish the measured position y(t_k) and the analysis truth, both stamped t_k.

Simulated time advances exactly T per tick. When the wall clock gets more than one period
ahead of the schedule the tick is counted late and the schedule is re-based (simulated time
then runs behind wall time by ``wall_behind_s``; the physics stays correct).

If no valid command arrived for ``command_timeout_s`` the valve is de-energised (u = 0,
spool at null), a fault is raised on /diagnostics at once, and it clears when commands
return.
"""

from __future__ import annotations

import math
import time

import numpy as np
from rclpy.node import Node
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult

from rollservo_msgs_util import topics
from rollservo_msgs_util.convert import joint_state, ns_from_stamp, stamp_from_ns
from rollservo_msgs_util.diagnostics import ERROR, OK, WARN, LoopStats, Samples, array, status
from rollservo_msgs_util.ros_params import (PLANT_SECTIONS, SCENARIO_SECTIONS,
                                            SectionParameters, initial_position,
                                            scenario_from)
from rollservo_plant.model import ServoCylinder
from rollservo_plant.sensor import PositionSensor

_RING = 4096  # publish wall times kept for round-trip measurement (4 s at 1 kHz)
_CMD_RING = 16  # received commands kept by sample index (for the command delay)


class PlantNode(Node):
    """Node ``rollservo_plant``: see the module docstring."""

    def __init__(self) -> None:
        super().__init__(topics.PLANT_NODE)
        self.sections = SectionParameters(self, {**SCENARIO_SECTIONS, **PLANT_SECTIONS},
                                          read_only=True)
        self.scenario = scenario_from(self.sections.values, "ros parameters")
        self.declare_parameter("command_timeout_s", 0.010, ParameterDescriptor(
            description="valve de-energised when no valid command for this long [s]"))
        self.declare_parameter("running", True, ParameterDescriptor(
            description="false: idle; setting true starts (or restarts) the run at t = 0"))
        self.declare_parameter("start_min_position_subscribers", 1, ParameterDescriptor(
            description="setting running:=true is refused until the position topic has this "
                        "many matched readers and the command topic a matched writer"))
        self.declare_parameter("start_min_truth_subscribers", 0, ParameterDescriptor(
            description="setting running:=true is also refused until the truth topic has "
                        "this many matched readers (a recorder that must see tick 0)"))
        self.declare_parameter("timing_dump", "", ParameterDescriptor(
            description="if set, write tick periods and round trips (npz) here at exit"))
        self._timeout_ns = int(self.get_parameter("command_timeout_s").value * 1e9)
        self._running = bool(self.get_parameter("running").value)
        self._dump = str(self.get_parameter("timing_dump").value)
        self.add_on_set_parameters_callback(self._check_params)
        self.add_post_set_parameters_callback(self._apply_params)

        run = self.scenario.run
        self.period_s = run.control_period_s
        self.period_ns = int(round(self.period_s * 1e9))
        self.model = ServoCylinder(self.scenario.plant, self.scenario.load,
                                   variant=run.plant_model, substeps=run.plant_substeps)
        self.sensor = PositionSensor(self.scenario.sensor, run.seed)
        self._b0 = self.scenario.controllers.eso.input_gain_m_s3
        self._tick_cost = self._warm_up()

        self.stats = LoopStats(self.period_s, keep_all=bool(self._dump))
        self.rtt = Samples(keep_all=bool(self._dump))
        self.cmd_age = Samples()
        self._pub_wall = np.zeros(_RING, dtype=np.int64)
        self._reset_run()
        self.late_ticks = 0
        self.rejected_commands = 0
        self.stale_commands = 0
        self.fail_safe_events = 0
        self.fail_safe = False
        self._fault_latency_ms = math.nan

        self.pub_position = self.create_publisher(topics.TYPES[topics.POSITION],
                                                  topics.POSITION, topics.DATA_PUB_QOS)
        self.pub_truth = self.create_publisher(topics.TYPES[topics.TRUTH], topics.TRUTH,
                                               topics.DATA_PUB_QOS)
        self.pub_diag = self.create_publisher(topics.TYPES[topics.DIAGNOSTICS],
                                              topics.DIAGNOSTICS, topics.DIAGNOSTICS_QOS)
        self.sub_command = self.create_subscription(
            topics.TYPES[topics.COMMAND], topics.COMMAND, self._on_command,
            topics.CONTROL_SUB_QOS)
        self.timer = self.create_timer(self.period_s, self._tick)
        self.diag_timer = self.create_timer(1.0, self._publish_diagnostics)
        self.get_logger().info(
            f"ready: scenario {run.name!r}, model {run.plant_model}, T = {self.period_s} s, "
            f"{run.plant_substeps} sub-steps, core tick {self._tick_cost * 1e6:.0f} us, "
            f"{'running' if self._running else 'idle until running:=true'}")

    # -- set-up -------------------------------------------------------------------------
    def _warm_up(self) -> float:
        """Compile/load the numba kernels before announcing readiness; per-tick cost, s."""
        self.model.reset(0.0)
        self.model.step(0.0, self.period_s)
        self.model.truth()
        t0 = time.perf_counter()
        for _ in range(200):
            self.model.step(0.0, self.period_s)
            self.model.truth()
            self.sensor.measure(self.model.position_m)
        return (time.perf_counter() - t0) / 200

    def _reset_run(self) -> None:
        self.k = 0
        self._origin_ns = 0
        self.wall_behind_ns = 0
        x0 = initial_position(self.scenario.reference)
        self.model.reset(position_m=x0)
        self.sensor.reset()
        self._cmd_u = 0.0
        self._cmd_sample = -1
        self._cmd_by_sample: list[tuple[int, float]] = [(-1, 0.0)] * _CMD_RING
        self._cmd_rx_ns: int | None = None
        self._start_ns = time.monotonic_ns()

    def _check_params(self, params) -> SetParametersResult:
        for p in params:
            if p.name == "command_timeout_s" and not (
                    isinstance(p.value, float) and 0.0 < p.value < 10.0):
                return SetParametersResult(successful=False,
                                           reason="command_timeout_s must be in (0, 10) s")
            if p.name == "running" and not isinstance(p.value, bool):
                return SetParametersResult(successful=False, reason="running must be a bool")
            if p.name == "running" and p.value and not self._running:
                need = int(self.get_parameter("start_min_position_subscribers").value)
                need_truth = int(self.get_parameter("start_min_truth_subscribers").value)
                readers = self.pub_position.get_subscription_count()
                truth = self.pub_truth.get_subscription_count()
                writers = self.sub_command.get_publisher_count()
                if readers < need or truth < need_truth or writers < 1:
                    return SetParametersResult(successful=False, reason=(
                        f"not matched yet: {readers}/{need} position readers, "
                        f"{truth}/{need_truth} truth readers, {writers}/1 command writers"))
        return SetParametersResult(successful=True)

    def _apply_params(self, params) -> None:
        for p in params:
            if p.name == "command_timeout_s":
                self._timeout_ns = int(p.value * 1e9)
            elif p.name == "running":
                if p.value and not self._running:
                    self._reset_run()
                self._running = bool(p.value)

    # -- loop ---------------------------------------------------------------------------
    def _on_command(self, msg) -> None:
        rx = time.monotonic_ns()
        u = msg.position[0] if len(msg.position) else math.nan
        if not (math.isfinite(u) and abs(u) <= 1.0):
            self.rejected_commands += 1  # never refreshes the watchdog
            return
        stamp = ns_from_stamp(msg.header.stamp)
        j = stamp // self.period_ns
        if self._running and 0 <= j <= self.k and self.k - j < _RING:
            self.rtt.add(rx - self._pub_wall[j % _RING])
        self._cmd_by_sample[j % _CMD_RING] = (j, u)
        self._cmd_rx_ns = rx

    def _tick(self) -> None:
        if not self._running:
            return
        now = time.monotonic_ns()
        self.stats.tick(now)
        k = self.k
        if k == 0:
            self._origin_ns = now
        else:
            lag = now - (self._origin_ns + k * self.period_ns)
            if lag > self.period_ns:
                self.late_ticks += 1
                behind = (lag // self.period_ns) * self.period_ns
                self._origin_ns += behind
                self.wall_behind_ns += behind
            self.model.step(self._command(now, k), self.period_s)
        t_ns = k * self.period_ns
        truth = self.model.truth()
        y = float(self.sensor.measure(self.model.position_m)[0])
        stamp = stamp_from_ns(t_ns)
        pos = joint_state((topics.POSITION_JOINT,), (y,), 0)
        pos.header.stamp = stamp
        values = (truth.position_m[0], truth.velocity_m_s[0], truth.acceleration_m_s2[0],
                  truth.jerk_m_s3[0], truth.load_pressure_pa[0], truth.disturbance_m_s3[0],
                  truth.command[0])
        tr = joint_state(topics.TRUTH_FIELDS, values, 0, frame_id=str(k))
        tr.header.stamp = stamp
        self._pub_wall[k % _RING] = time.monotonic_ns()
        self.pub_position.publish(pos)
        self.pub_truth.publish(tr)
        self.k = k + 1

    def _command(self, now: int, k: int) -> float:
        """Command for the period ending at tick k (watchdog and bookkeeping)."""
        rx = self._cmd_rx_ns
        age = math.inf if rx is None else now - rx
        if rx is not None:
            self.cmd_age.add(age)
        timed_out = age > self._timeout_ns and now - self._start_ns > self._timeout_ns
        if timed_out:
            if not self.fail_safe:
                self.fail_safe = True
                self.fail_safe_events += 1
                self._fault_latency_ms = age * 1e-6 if rx is not None else math.nan
                self._publish_diagnostics()
            return 0.0
        if self.fail_safe and rx is not None and age <= self._timeout_ns:
            self.fail_safe = False
            self._publish_diagnostics()
        # the answer to sample k - 1 - d acts over [t_(k-1), t_k] (d = command delay);
        # if it is not here yet, the newest earlier answer is held (a stale command)
        wanted = k - 1 - self.scenario.run.command_delay_periods
        for j in range(wanted, max(self._cmd_sample, wanted - _CMD_RING + 1, -1), -1):
            sample, u = self._cmd_by_sample[j % _CMD_RING]
            if sample == j:
                self._cmd_u, self._cmd_sample = u, j
                break
        if self._cmd_sample != wanted and wanted >= 0:
            self.stale_commands += 1
        return self._cmd_u

    # -- diagnostics --------------------------------------------------------------------
    def _publish_diagnostics(self) -> None:
        now = time.monotonic_ns()
        values = self.stats.window(now)
        values.update(self.cmd_age.window("command_age_us", 1e-3))
        values.update(self.rtt.window("round_trip_us", 1e-3))
        rx = self._cmd_rx_ns
        values.update({
            "tick": self.k, "sim_time_s": self.k * self.period_s,
            "running": self._running, "late_ticks": self.late_ticks,
            "wall_behind_s": self.wall_behind_ns * 1e-9,
            "command_age_now_ms": (now - rx) * 1e-6 if rx is not None else math.inf,
            "command_timeout_ms": self._timeout_ns * 1e-6,
            "rejected_commands": self.rejected_commands,
            "stale_commands": self.stale_commands,
            "fail_safe": self.fail_safe, "fail_safe_events": self.fail_safe_events,
            "fail_safe_detect_age_ms": self._fault_latency_ms,
            "core_tick_us": self._tick_cost * 1e6,
        })
        if self.fail_safe:
            level, text = ERROR, "valve commands timed out: valve de-energised (spool at null)"
        elif not self._running:
            level, text = WARN, "idle (running = false)"
        else:
            level, text = OK, "running"
        msg = array(self.get_clock().now().to_msg(),
                    [status(f"{topics.PLANT_NODE}: loop", topics.PLANT_NODE, level, text,
                            values)])
        self.pub_diag.publish(msg)

    def on_shutdown(self) -> None:
        # let reliable readers (monitor, recorder) receive the last samples before the
        # writers go away (at most 2 s; best-effort readers are not waited for)
        from rclpy.duration import Duration
        for pub in (self.pub_position, self.pub_truth):
            pub.wait_for_all_acked(Duration(seconds=2))
        if self._dump:
            np.savez(self._dump, periods_ns=self.stats.all_periods_ns(),
                     round_trip_ns=self.rtt.all_values(), late_ticks=self.late_ticks,
                     ticks=self.k, stale_commands=self.stale_commands)
