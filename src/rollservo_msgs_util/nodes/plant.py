"""ROS 2 shell of the servo-cylinder plant: the plant half of `rollservo_sim.loop`.

Tick k (simulated time t_k = k T, T = ``scenario.control_period_s``):

1. `PlantLoop.advance` (tick 0 only resets): integrate [t_(k-1), t_k] with the valve command
   that answers sample k-1-d (d = ``scenario.command_delay_periods``) — the offline
   simulator's loop, a servo amplifier's rules: if it has not arrived (a stale command)
   the newest is held; an answer older than ``scenario.max_command_age_periods`` is
   refused; while answers are late the newest answer's packet (its predicted next
   commands) is played out; past ``scenario.command_timeout_periods`` without a fresh one
   the valve is de-energised (`rollservo_sim.loop.PlantLoop`);
2. publish the measured position y(t_k) with the command it applied over [t_(k-1), t_k]
   (what a servo valve's spool feedback reports), and the analysis truth, both stamped
   t0 + t_k on the ROS clock (`topics.sample_stamp_ns`).

Before tick 0 of every run the plant publishes the stamp origin t0 and T, latched, on
/rollservo/plant_info: in real time t0 is the wall time (ROS clock) tick 0 is due at,
`START_LEAD_NS` ahead and on the T grid, so the controller has it before sample 0; in
lockstep t0 = 0 (simulated time).

**Lockstep** (``lockstep:=true``, ``run_rig.py --lockstep``): tick k runs as soon as the
answer to sample k-1 has arrived — simulated time runs as fast as the loop allows and the
run is the offline simulator's, bit for bit. ``/clock`` carries t_k (published right after
sample k) for nodes with ``use_sim_time``. A sample not answered within
`LOCKSTEP_RESEND_NS` is sent again (a repeat in the bag, counted as ``resent_samples``;
the controller answers a repeat with the answer it gave); the run is complete once the
last sample is answered. An answer that does not come within
``lockstep_answer_timeout_s`` (wall time) is an error: the node logs it, reports ERROR on
/diagnostics and exits with code 1. There is no wall-clock watchdog, catch-up or lateness
in lockstep.

**Real time** (default): simulated time advances exactly T per tick and stays on the wall
clock: tick k is due at
t_0 + k T (t_0 = wall time of tick 0; `next_deadline_ns`, which the spin loop of
`rollservo_msgs_util.nodes.node_main` sleeps until). Every tick that is due runs: after a stall
(the host froze this loop, or both nodes) the missed ticks are caught up *paced by the
controller* — a tick that is already overdue runs as soon as the command it applies
(the answer to sample k-1-d) has arrived, or `CATCH_UP_WAIT` periods after the previous
tick if it does not come. So the caught-up periods see the same commands they would have
seen on time (no stale commands, no false fail-safe), at about half a round trip per period
with a one-period command delay; each is counted late when it runs more than one period
after its time. A stall longer than `MAX_CATCH_UP_TICKS` periods is not caught up: the
schedule is re-based (a clock slip, counted; simulated time then stays behind wall time by
``sim_time_behind_s``). With ``run_duration_s`` > 0 the plant stops after that much
simulated time and reports ``complete`` on /diagnostics.

/diagnostics carries the counters a launcher needs to judge the run (published messages,
late ticks, stale commands, fail-safe events, clock slips, real-time watchdog demotions);
they are published once more, final, when the node shuts down.

If no valid command arrived for ``command_timeout_s`` of the time the plant itself was
running (a stall of this loop — the whole host frozen, say — is not counted against the
controller) the valve is de-energised (u = 0, spool at null), a fault is raised on
/diagnostics at once, and it clears when commands return.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from rclpy.node import Node
from rcl_interfaces.msg import SetParametersResult

from rollservo_msgs_util.ros import topics
from rollservo_msgs_util.ros.convert import NamedValuesMessage, joint_state_from_cdr, stamp_from_ns
from rollservo_msgs_util.ros.diagnostics import ERROR, OK, WARN, LoopStats, Samples, array, status
from rollservo_msgs_util.ros.lifeline import command_token
from rollservo_msgs_util.ros.realtime import LoopRealtime
from rollservo_msgs_util.nodes.node_main import wait_acknowledged
from rollservo_msgs_util.nodes.first_calls import FirstCallReport
from rollservo_msgs_util.ros.run_info import plant_info
from rollservo_msgs_util.ros.ros_params import (
    PLANT_SECTIONS,
    SCENARIO_SECTIONS,
    SectionParameters,
    rejection,
    scenario_from,
)
from rollservo_core.params import spec
from rollservo_sim.loop import PlantLoop
from rollservo_plant.model import ServoCylinder

_RING = 4096  # publish wall times kept for round-trip measurement (4 s at 1 kHz)
_TRUTH_PUBLISHED = tuple(
    ServoCylinder.TRUTH_ROWS.index(name)
    for name in (
        "position_m",
        "velocity_m_s",
        "acceleration_m_s2",
        "jerk_m_s3",
        "load_pressure_pa",
        "disturbance_m_s3",
        "command",
    )
)
"""Truth rows in `topics.TRUTH_FIELDS` order (then the loop's ``command_age``)."""
MAX_CATCH_UP_TICKS = 250
"""Longest stall (periods) made up by catching up the missed ticks."""
LOCKSTEP_RESEND_NS = 250_000_000
"""Lockstep: a sample not answered after this long (wall time) is sent again."""
CATCH_UP_WAIT = 0.5
"""While catching up, longest wait (periods) for a tick's command before it runs stale."""
START_LEAD_NS = 50_000_000
"""Real time: tick 0 is due this long after the run starts, so /rollservo/plant_info (t0)
reaches the controller before sample 0."""


@dataclass(frozen=True)
class PlantNodeParams:
    """The plant node's own ROS parameters (the scenario's are the ``scenario.*`` and
    ``plant.*`` sections): not in ``config/``, set with ``-p`` or by the launcher.
    Declared and validated by `SectionParameters` with the scenario's, under these plain
    names; those in `FIXED_PARAMETERS` are read-only."""

    command_timeout_s: float = spec(
        0.020,
        "s",
        low=0.0,
        low_open=True,
        high=10.0,
        high_open=True,
        doc="valve de-energised (fail-safe fault raised) when no valid command arrived "
        "for this long of wall time; until then the newest command is held",
    )
    running: bool = spec(
        True, doc="false: idle; setting true starts (or restarts) the run at t = 0"
    )
    start_min_position_subscribers: int = spec(
        1,
        "1",
        low=0,
        doc="setting running:=true is refused until the position topic "
        "has this many matched readers and the command topic a "
        "matched writer",
    )
    start_min_truth_subscribers: int = spec(
        0,
        "1",
        low=0,
        doc="setting running:=true is also refused until the truth topic "
        "has this many matched readers (a recorder that must see "
        "tick 0)",
    )
    timing_dump: str = spec(
        "", doc="if set, write tick periods and round trips (npz) here at exit"
    )
    run_duration_s: float = spec(
        0.0,
        "s",
        low=0.0,
        doc="> 0: stop after this much simulated time and report "
        "complete on /diagnostics; 0: run until stopped",
    )
    lockstep: bool = spec(
        False,
        doc="true: tick k runs when the answer to sample k-1 is "
        "here (simulated time as fast as the loop allows, "
        "/clock published); false: real time",
    )
    lockstep_answer_timeout_s: float = spec(
        10.0,
        "s",
        low=0.0,
        low_open=True,
        doc="lockstep: longest wait (wall time) for the answer to a sample before the run fails",
    )


NODE_SECTIONS: dict[str, type] = {"": PlantNodeParams}
"""The plant node's own parameters as a `SectionParameters` section (no prefix)."""
FIXED_PARAMETERS = ("run_duration_s", "lockstep", "lockstep_answer_timeout_s")
"""`PlantNodeParams` fields fixed for the run (declared read-only)."""


class PlantNode(Node):
    """Node ``rollservo_plant``: see the module docstring."""

    def __init__(self, cli_args: list[str] | None = None) -> None:
        super().__init__(topics.PLANT_NODE, cli_args=cli_args)
        self._declare_parameters()
        self._set_up_loop()
        self._set_up_state()
        self._create_publishers()
        self._create_subscriptions()
        self._create_timers()
        run = self.scenario.run
        self.get_logger().info(
            f"ready: {'lockstep' if self.lockstep else 'real time'}, "
            f"scenario {run.name!r}, model {run.plant_model}, T = {self.period_s} s, "
            f"{run.plant_substeps} sub-steps, core tick {self._tick_cost * 1e6:.0f} us, "
            f"{'running' if self._running else 'idle until running:=true'}"
        )

    # -- set-up -------------------------------------------------------------------------
    @property
    def params(self) -> PlantNodeParams:
        """The node's own parameters, as last accepted."""
        return self.node_params.values[""]

    def _declare_parameters(self) -> None:
        """The scenario (read-only sections) and the node's own `PlantNodeParams`;
        invalid values raise `ParameterError` naming the parameter."""
        self.sections = SectionParameters(
            self, {**SCENARIO_SECTIONS, **PLANT_SECTIONS}, read_only=True
        )
        self.scenario = scenario_from(self.sections.values, "ros parameters")
        self.node_params = SectionParameters(self, NODE_SECTIONS, read_only=FIXED_PARAMETERS)
        params = self.params
        self.lockstep = params.lockstep
        self._answer_timeout_ns = int(params.lockstep_answer_timeout_s * 1e9)
        self.failure: str | None = None  # set when the run fails; the node then exits 1
        self._timeout_ns = int(params.command_timeout_s * 1e9)
        self._running = params.running
        self._dump = params.timing_dump
        self._pending: dict | None = None  # accepted by _check_params, for _apply_params
        self.realtime: LoopRealtime | None = None  # set by node_main: rt_demotions on /diagnostics
        self.add_on_set_parameters_callback(self._check_params)
        self.add_post_set_parameters_callback(self._apply_params)

    def _set_up_loop(self) -> None:
        """The core loop (its kernels warmed up), the period and the run's length."""
        self.period_s = self.scenario.run.control_period_s
        self.period_ns = int(round(self.period_s * 1e9))
        self.loop = PlantLoop(self.scenario)
        self._catch_up_wait_ns = int(CATCH_UP_WAIT * self.period_ns)
        self._tick_cost = self.loop.warm_up()
        self.run_ticks = int(round(self.params.run_duration_s / self.period_s))
        self._msg_position = NamedValuesMessage((topics.POSITION_JOINT, topics.VALVE_JOINT))
        self._msg_truth = NamedValuesMessage(topics.TRUTH_FIELDS)

    def _set_up_state(self) -> None:
        """Timing statistics, the run's state (`_reset_run`), the run token, counters."""
        self.stats = LoopStats(self.period_s, keep_all=bool(self._dump))
        self.rtt = Samples(keep_all=bool(self._dump))
        self.cmd_age = Samples()
        self._pub_wall = np.zeros(_RING, dtype=np.int64)
        self._reset_run()
        self._token = command_token()
        self.rejected_commands = 0
        self.rejected_packets = 0
        self.foreign_commands = 0
        self.resent_samples = 0
        self.fail_safe_events = 0
        self.fail_safe = False
        self._fault_latency_ms = math.nan
        self._diagnostics_due = False
        self._foreign_reported = 0

    def _create_publishers(self) -> None:
        self.pub_position = topics.publisher(self, topics.POSITION, topics.DATA_PUB_QOS)
        self.pub_truth = topics.publisher(self, topics.TRUTH, topics.DATA_PUB_QOS)
        self.pub_diag = topics.publisher(self, topics.DIAGNOSTICS, topics.DIAGNOSTICS_QOS)
        self.pub_plant_info = topics.publisher(self, topics.PLANT_INFO, topics.LATCHED_QOS)
        self.pub_clock = (
            topics.publisher(self, topics.CLOCK, topics.CLOCK_QOS) if self.lockstep else None
        )
        self._msg_clock = topics.TYPES[topics.CLOCK]()

    def _create_subscriptions(self) -> None:
        self.sub_command = topics.subscription(
            self,
            topics.COMMAND,
            self._on_command,
            topics.LOCKSTEP_CONTROL_SUB_QOS if self.lockstep else topics.CONTROL_SUB_QOS,
            raw=True,
        )

    def _create_timers(self) -> None:
        self.first_calls = FirstCallReport(self.get_logger())  # after every warm-up
        self.diag_timer = self.create_timer(
            1.0, self._on_diagnostics_timer, clock=topics.wall_clock()
        )

    def _reset_run(self) -> None:
        self.k = 0
        self.complete = False
        self._origin_ns: int | None = None  # monotonic time tick 0 is due; None: not chosen
        self.stamp_origin_ns = 0  # t0: ROS-clock stamp of sample 0
        self.wall_behind_ns = 0  # clock slips, total
        self.late_ticks = 0
        self.clock_slips = 0
        self.max_lateness_ns = 0
        self._last_lateness_ns = 0
        self._stall_ns = 0
        self._last_tick_ns = 0
        self._first_tick_ns: int | None = None
        self._last_publish_ns = 0
        self.loop.reset()
        self._cmd_rx_ns: int | None = None
        self._start_ns = time.monotonic_ns()

    # -- parameters ---------------------------------------------------------------------
    def _check_params(self, params) -> SetParametersResult:
        """Validate a `ros2 param set` of the node's own parameters (`PlantNodeParams`;
        the scenario's are read-only); ``running:=true`` waits for the matched
        endpoints."""
        try:
            values = self.node_params.candidate(params)
        except ValueError as exc:
            return rejection(exc)
        for p in params:
            if p.name == "running" and p.value and not self._running:
                reason = self._not_matched()
                if reason is not None:
                    return SetParametersResult(successful=False, reason=reason)
        self._pending = values
        return SetParametersResult(successful=True)

    def _not_matched(self) -> str | None:
        """Why a run cannot start yet (too few matched endpoints), or None."""
        need = self.params.start_min_position_subscribers
        need_truth = self.params.start_min_truth_subscribers
        readers = self.pub_position.get_subscription_count()
        truth = self.pub_truth.get_subscription_count()
        writers = self.sub_command.get_publisher_count()
        if readers < need or truth < need_truth or writers < 1:
            return (
                f"not matched yet: {readers}/{need} position readers, "
                f"{truth}/{need_truth} truth readers, {writers}/1 command writers"
            )
        return None

    def _apply_params(self, params) -> None:
        pending, self._pending = self._pending, None
        if pending is None:
            return
        self.node_params.values = pending
        for p in params:
            if p.name == "command_timeout_s":
                self._timeout_ns = int(self.params.command_timeout_s * 1e9)
            elif p.name == "running":
                if self.params.running and not self._running:
                    self._reset_run()
                self._running = self.params.running

    # -- loop ---------------------------------------------------------------------------
    def _on_command(self, data: bytes, rx: int | None = None) -> None:
        """Deliver a valid command (a serialised JointState) to the loop by the sample it
        answers; `rx`: arrival, monotonic ns.

        Only a command of the paired controller (the run's token in frame_id) that answers
        a published sample with a valve value in [-1, 1] is kept and refreshes the
        watchdog; anything else is counted and dropped."""
        try:
            stamp, frame_id, position = joint_state_from_cdr(data)
        except ValueError:
            self.rejected_commands += 1
            return
        if frame_id != self._token:
            self.foreign_commands += 1
            return
        rx = time.monotonic_ns() if rx is None else rx
        u = position[0] if position else math.nan
        j = topics.sample_index(stamp, self.stamp_origin_ns, self.period_ns)
        packet = position[1:]
        if packet and not all(math.isfinite(v) and abs(v) <= 1.0 for v in packet):
            self.rejected_packets += 1  # the command itself may still be good
            packet = ()
        if not (math.isfinite(u) and abs(u) <= 1.0 and j is not None and j < self.k):
            self.rejected_commands += 1
            return
        refused = self.loop.refused_old_commands
        if not self.loop.deliver(j, u, np.array(packet) if packet else None):
            # too old (counted by the loop as refused_old_commands), else not a sample
            # that is answered
            self.rejected_commands += self.loop.refused_old_commands == refused
            return
        if self.k - j < _RING:
            self.rtt.add(rx - self._pub_wall[j % _RING])
        self._cmd_rx_ns = rx

    def next_deadline_ns(self) -> int | None:
        """Monotonic time tick k is due (`rollservo_msgs_util.nodes.node_main` waits for it)."""
        if not self._running:
            return None
        k = self.k
        if k == 0:
            if self._origin_ns is None:
                self._choose_origin()
            return self._origin_ns
        if self.lockstep:  # as soon as sample k-1 is answered (or none will come)
            last = k - 1
            if self.loop.has_answer(last) or not self.loop.expects_answer(last):
                return 0
            return min(
                self._pub_wall[last % _RING] + self._answer_timeout_ns,
                self._last_publish_ns + LOCKSTEP_RESEND_NS,
            )
        assert self._origin_ns is not None  # chosen for tick 0 (k > 0 here)
        due = self._origin_ns + k * self.period_ns
        if self.loop.next_command_ready():
            return due
        return max(due, self._last_tick_ns + self._catch_up_wait_ns)  # overdue: pace

    def _take_commands(self) -> None:
        """Take every command that has arrived but not been delivered by the executor yet,
        with its arrival time: after a stall of this thread, commands waiting in the queue
        must count as received (no false fail-safe), and the newest must be used."""
        offset = time.monotonic_ns() - time.time_ns()  # rmw stamps use the system clock
        handle = self.sub_command.handle
        with handle:
            while (taken := handle.take_message(self.sub_command.msg_type, True)) is not None:
                msg, info = taken
                received = info.get("received_timestamp")
                self._on_command(msg, received + offset if received else None)

    def _on_diagnostics_timer(self) -> None:
        if self._running:
            self._diagnostics_due = True  # published after the next tick, in its slack
        else:
            self._publish_diagnostics()

    def on_deadline(self, now: int) -> None:
        """Run tick k, due (or overdue and paced) at `now` (monotonic ns)."""
        self._take_commands()
        if self.lockstep:
            self._lockstep_tick(now)
        else:
            self._realtime_tick(now)
        if self._diagnostics_due:
            self._diagnostics_due = False
            self._publish_diagnostics()

    def _lockstep_tick(self, now: int) -> None:
        k = self.k
        if k > 0:
            last = k - 1
            waiting = self.loop.expects_answer(last) and not self.loop.has_answer(last)
            if waiting and now < self._pub_wall[last % _RING] + self._answer_timeout_ns:
                # no answer yet: send the sample again (the controller answers a repeat
                # with the answer it gave, or answers it now if the first never came)
                self._last_publish_ns = now
                self.pub_position.publish(self._msg_position.data)
                self.resent_samples += 1
                return
            if waiting:
                self._fail(
                    f"lockstep: no answer to sample {last} (t = "
                    f"{last * self.period_s:.3f} s) within "
                    f"{self._answer_timeout_ns * 1e-9:g} s: the controller stalled, "
                    f"or is gone ({self.sub_command.get_publisher_count()} command "
                    f"writers matched)"
                )
                return
            if k == self.run_ticks:  # the last sample is answered: its command is recorded
                self._complete()
                return
            self.loop.advance()
        if k and k % topics.LOCKSTEP_ACK_INTERVAL == 0:
            # /clock has a publisher in lockstep only (always here)
            slow = wait_acknowledged(
                [p for p in (self.pub_position, self.pub_truth, self.pub_clock) if p is not None],
                self._answer_timeout_ns * 1e-9,
            )
            if slow is not None:
                self._fail(
                    f"lockstep: the reliable readers of {slow} did not acknowledge "
                    f"the samples before {k} within "
                    f"{self._answer_timeout_ns * 1e-9:g} s: a stalled or dead "
                    f"controller, recorder or echo "
                    f"({self.sub_command.get_publisher_count()} command writers "
                    f"matched)"
                )
                return
        self._last_tick_ns = now
        self._publish_sample()

    def _realtime_tick(self, now: int) -> None:
        assert self._origin_ns is not None  # chosen by next_deadline_ns for tick 0
        self.stats.tick(now)
        due = (now - self._origin_ns) // self.period_ns + 1  # ticks due by now
        behind = due - self.k
        # how long this loop itself was held up: the watchdog does not count that time
        # against the controller (a stall of the whole host froze both)
        self._stall_ns = max(0, (behind - 1) * self.period_ns)
        if behind > MAX_CATCH_UP_TICKS:  # too long a stall to make up: re-base the schedule
            slip = (behind - 1) * self.period_ns
            self._origin_ns += slip
            self.wall_behind_ns += slip
            self.clock_slips += 1
        self._last_tick_ns = now
        k = self.k
        if k > 0:
            lateness = now - (self._origin_ns + k * self.period_ns)
            self._last_lateness_ns = lateness
            self.max_lateness_ns = max(self.max_lateness_ns, lateness)
            if lateness > self.period_ns:
                self.late_ticks += 1
            self.loop.advance(de_energised=self._watchdog(now))
        self._publish_sample()

    def _choose_origin(self) -> None:
        """Fix t0 (and when tick 0 is due) and announce it on /rollservo/plant_info."""
        mono = time.monotonic_ns()
        if self.lockstep:  # simulated time from 0, on /clock
            self.stamp_origin_ns, self._origin_ns = 0, 0
        else:
            now = self.get_clock().now().nanoseconds
            t0 = -(-(now + START_LEAD_NS) // self.period_ns) * self.period_ns
            self.stamp_origin_ns, self._origin_ns = t0, mono + (t0 - now)
            self._start_ns = self._origin_ns  # the command watchdog's grace starts at tick 0
        self.pub_plant_info.publish(
            topics.TYPES[topics.PLANT_INFO](data=plant_info(self.stamp_origin_ns, self.period_s))
        )

    def _fail(self, reason: str) -> None:
        """End the run with an error: logged, ERROR on /diagnostics, the node exits 1."""
        self.failure = reason
        self._running = False
        self.get_logger().error(reason)
        self._publish_diagnostics()

    def _publish_sample(self) -> None:
        """Publish y(t_k) (with the command applied over [t_(k-1), t_k]), then the truth
        and in lockstep /clock = t_k (while the controller computes its answer)."""
        k = self.k
        t_ns = topics.sample_stamp_ns(self.stamp_origin_ns, k, self.period_ns)
        truth, y = self.loop.measure()
        values = (*(float(truth[i, 0]) for i in _TRUTH_PUBLISHED), float(self.loop.command_age))
        self._pub_wall[k % _RING] = self._last_publish_ns = time.monotonic_ns()
        if self._first_tick_ns is None:
            self._first_tick_ns = self._last_publish_ns
        self.pub_position.publish(self._msg_position.fill(t_ns, (float(y[0]), values[6])))
        self.pub_truth.publish(self._msg_truth.fill(t_ns, values))
        if self.pub_clock is not None:
            self._msg_clock.clock = stamp_from_ns(t_ns)
            self.pub_clock.publish(self._msg_clock)
        self.k = k + 1
        if self.k == self.run_ticks and not self.lockstep:  # lockstep: once it is answered
            self._complete()

    def _complete(self) -> None:
        self.complete = True
        self._running = False
        self.get_logger().info(
            f"run complete: {self.k} ticks ({self.k * self.period_s:g} s simulated)"
        )
        self._publish_diagnostics()

    def _watchdog(self, now: int) -> bool:
        """True if the valve must be de-energised: no valid command for the timeout."""
        rx = self._cmd_rx_ns
        age = math.inf if rx is None else now - rx
        if rx is not None:
            self.cmd_age.add(age)
        timed_out = (
            age > self._timeout_ns + self._stall_ns and now - self._start_ns > self._timeout_ns
        )
        if timed_out:
            if not self.fail_safe:
                self.fail_safe = True
                self.fail_safe_events += 1
                self._fault_latency_ms = age * 1e-6 if rx is not None else math.nan
                self._publish_diagnostics()
            return True
        if self.fail_safe and rx is not None and age <= self._timeout_ns:
            self.fail_safe = False
            self._publish_diagnostics()
        return False

    # -- diagnostics --------------------------------------------------------------------
    def _publish_diagnostics(self, final: bool = False) -> None:
        now = time.monotonic_ns()
        values = self.stats.window(now)
        values.update(self.cmd_age.window("command_age_us", 1e-3))
        values.update(self.rtt.window("round_trip_us", 1e-3))
        rx = self._cmd_rx_ns
        values.update(
            {
                "tick": self.k,
                "sim_time_s": self.k * self.period_s,
                "stamp_origin_ns": self.stamp_origin_ns,
                "run_wall_time_s": (
                    (self._last_publish_ns - self._first_tick_ns) * 1e-9
                    if self._first_tick_ns is not None
                    else 0.0
                ),
                "running": self._running,
                "complete": self.complete,
                "run_ticks": self.run_ticks,
                "published_position": self.k + self.resent_samples,
                "published_truth": self.k,
                "late_ticks": self.late_ticks,
                "clock_slips": self.clock_slips,
                "sim_time_behind_s": (self.wall_behind_ns + self._last_lateness_ns) * 1e-9,
                "max_tick_lateness_ms": self.max_lateness_ns * 1e-6,
                "rt_demotions": self.realtime.demotions if self.realtime else 0,
                "command_age_now_ms": (now - rx) * 1e-6 if rx is not None else math.inf,
                "command_timeout_ms": self._timeout_ns * 1e-6,
                "rejected_commands": self.rejected_commands,
                "foreign_commands": self.foreign_commands,
                "command_writers": self.sub_command.get_publisher_count(),
                "stale_commands": self.loop.stale_commands,
                "lockstep": self.lockstep,
                "refused_old_commands": self.loop.refused_old_commands,
                "timed_out_periods": self.loop.timed_out_periods,
                "packet_commands": self.loop.packet_commands,
                "rejected_packets": self.rejected_packets,
                "injected_late_commands": self.loop.injected_late_commands,
                "resent_samples": self.resent_samples,
                "fail_safe": self.fail_safe,
                "fail_safe_events": self.fail_safe_events,
                "fail_safe_detect_age_ms": self._fault_latency_ms,
                "core_tick_us": self._tick_cost * 1e6,
                "final": final,
            }
        )
        values.update(self.first_calls.values())
        intruders = self.foreign_commands - self._foreign_reported
        self._foreign_reported = self.foreign_commands
        if self.failure:
            level, text = ERROR, self.failure
        elif self.fail_safe:
            level, text = ERROR, "valve commands timed out: valve de-energised (spool at null)"
        elif intruders or values["command_writers"] > 1:
            writers = ", ".join(
                sorted(
                    f"{i.node_namespace.rstrip('/')}/{i.node_name}"
                    for i in self.get_publishers_info_by_topic(topics.COMMAND)
                )
            )
            level, text = (
                ERROR,
                (
                    f"{intruders} valve command(s) without this run's token "
                    f"rejected since the last report; command writers: "
                    f"{writers}"
                ),
            )
        elif self.complete:
            level, text = OK, "complete"
        elif not self._running:
            level, text = WARN, "idle (running = false)"
        else:
            level, text = OK, "running"
        msg = array(
            self.get_clock().now().to_msg(),
            [status(f"{topics.PLANT_NODE}: loop", topics.PLANT_NODE, level, text, values)],
        )
        self.pub_diag.publish(msg)

    def on_shutdown(self) -> None:
        # final counters, then let reliable readers (launcher, recorder) receive the last
        # samples before the writers go away (bounded; best-effort readers are not waited for)
        self._publish_diagnostics(final=True)
        wait_acknowledged((self.pub_position, self.pub_truth, self.pub_diag))
        if self._dump:
            np.savez(
                self._dump,
                periods_ns=self.stats.all_periods_ns(),
                round_trip_ns=self.rtt.all_values(),
                late_ticks=self.late_ticks,
                ticks=self.k,
                stale_commands=self.loop.stale_commands,
            )
