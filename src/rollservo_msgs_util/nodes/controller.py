"""ROS 2 shell of the controllers: the controller half of `rollservo_sim.loop`, one
control step per position sample (event driven).

On every sample (stamp t0 + t_k, measured y_k) the node runs `ControllerLoop.answer` —
the offline simulator's step: it aims at the scenario reference where the command acts,
driven by the sample index k the stamp names (t0 from the plant's latched
/rollservo/plant_info; never the wall clock), or at the user setpoint
from the setpoint topic through its safety envelope (`rollservo_controller.setpoint`:
window, rate limit, speed ramp); `applied` is the command the plant reports it applied over
the period that ended at t_k. It publishes the valve command with the sample's stamp and
the run's command token in ``header.frame_id``, the reference (x_d(t_k), TD outputs) and
the ESO estimates, stamped the same. Samples that never came are predicted across
(`ControllerLoop.coast`): their reference and estimate are published, no command answers
them. A controller that finds several samples waiting (it was stalled: a freeze, a host
without real-time priority) takes them all, steps through the older ones with the commands
the plant reports it applied, answers only the newest and re-engages bumplessly
(`ControllerLoop.catch_up`; counted as ``caught_up_samples``): an answer to an old sample
would act with the error it had then. With ``scenario.command_packet_periods`` H > 0 every
command carries the controller's prediction of its next H commands (packetized predictive
control, `ControllerLoop.packet`: position[1..H], names ``servo_valve_predicted_m``), which
the plant plays out while the answers after it are late. Sample 0 starts a run: the
controller restarts at the scenario's start position, as the plant does. Until it knows t0
(real time: the plant publishes it 50 ms before tick 0; lockstep: 0) a sample names no
index and is rejected.

``/rollservo/run_info`` (latched JSON, `rollservo_msgs_util.ros.run_info.run_info`) carries the
run metadata a report of a bag needs (scenario, controller, timing, reference, the model
terms the controller knows, t0 as ``stamp_origin_ns``); it is republished when t0 is
announced and on every accepted live change, with the stamp of the first sample the new
configuration controls.

Every gain and scenario value is a ROS parameter (same dotted names as ``config/``);
``ros2 param set`` is validated by the core and, when accepted, rebuilds the controller
bumplessly: the new one starts from the last measured position with u = 0 and its TD
re-converges to the reference, so the position never jumps. ``controller`` switches to any
of `rollservo_controller.controllers.available_controllers` the same way (plugins too).
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.node import Node

from rollservo_controller.controllers import (
    CONTROLLERS,
    DEFAULT_CONTROLLER,
    PLUGIN_CONTROLLERS,
    available_controllers,
)
from rollservo_controller.plugins import PluginError
from rollservo_controller.setpoint import SetpointEnvelope
from rollservo_sim.loop import ControllerLoop, run_metadata, sample_time
from rollservo_core.errors import ParameterError
from rollservo_msgs_util.ros import topics
from rollservo_msgs_util.ros.convert import (
    NamedValuesMessage,
    float64_from_cdr,
    joint_state_from_cdr,
)
from rollservo_msgs_util.ros.diagnostics import ERROR, OK, WARN, LoopStats, Samples, array, status
from rollservo_msgs_util.ros.lifeline import command_token
from rollservo_msgs_util.ros.realtime import LoopRealtime
from rollservo_msgs_util.nodes.node_main import wait_acknowledged
from rollservo_msgs_util.nodes.first_calls import FirstCallReport
from rollservo_msgs_util.ros.run_info import read_plant_info, run_info
from rollservo_msgs_util.ros.ros_params import (
    PLANT_SECTIONS,
    SCENARIO_SECTIONS,
    SectionParameters,
    controller_sections,
    packaged_plugin_sections,
    rejection,
    scenario_from,
)


LOCKSTEP_ACK_TIMEOUT_S = 5.0
"""Lockstep: longest wait for acknowledgements before going on with an error line (the
plant fails the run if its own readers stall)."""
PEER_SILENCE_S = 1.0
"""No position sample for this long after the first: /diagnostics ERROR (plant gone)."""
DIAGNOSTICS_PERIOD_S = 1.0
"""Period of the node's /diagnostics once samples come (wall time, s)."""
SLOW_PLUGIN_STEPS = 50
"""Steps in a row longer than the control period after which a plugin fails a real-time
run (50 ms of a 1 ms loop: not a scheduling hiccup)."""


class ControllerNode(Node):
    """Node ``rollservo_controller``: see the module docstring."""

    def __init__(self, cli_args: list[str] | None = None) -> None:
        super().__init__(topics.CONTROLLER_NODE, cli_args=cli_args)
        self._declare_parameters()
        self.scenario = scenario_from(self.sections.values, "ros parameters")
        self._horizon = self.scenario.run.command_packet_periods  # fixed: the message's size
        self._warm_up()
        self._build_controller(0.0)
        self._set_up_state()
        self._create_publishers()
        self._create_subscriptions()
        self._create_timers()
        self.get_logger().info(
            f"ready: controller {self.controller_name}, "
            f"T = {self.period_s} s, reference {self.scenario.reference.kind}"
        )

    # -- set-up -------------------------------------------------------------------------
    def _declare_parameters(self) -> None:
        """The scenario, plant and controller sections (live) and the node's own
        parameters; invalid values raise `ParameterError` naming the parameter."""
        # plant.*: the nominal model of the model-assisted controllers (the scenario's plant)
        # scenario.*: timing, reference, the sensor's delay and the faults (as the plant's)
        sections = {**SCENARIO_SECTIONS, **PLANT_SECTIONS, **controller_sections()}
        self.sections = SectionParameters(self, sections, initial=packaged_plugin_sections())
        self.declare_parameter(
            "controller",
            DEFAULT_CONTROLLER,
            ParameterDescriptor(
                description=f"control law: {', '.join(available_controllers())} "
                "(live switch, bumpless)"
            ),
        )
        self.declare_parameter(
            "resync_gap_s",
            0.02,
            ParameterDescriptor(
                description="a sample gap longer than this (or time going back) resets the "
                "controller at the measured position; a shorter one is predicted "
                "across [s]. Default: the plant's command timeout, after which "
                "the valve was de-energised, so the controller's own commands no "
                "longer tell what the plant did (measured over a 50 ms link "
                "outage: predicting across left a 0.69 mm error)"
            ),
        )
        self.declare_parameter(
            "lockstep",
            False,
            ParameterDescriptor(
                description="true: the rig runs in simulated time; every "
                f"{topics.LOCKSTEP_ACK_INTERVAL} samples wait until the reliable "
                "readers acknowledged the published ones",
                read_only=True,
            ),
        )
        self.lockstep = bool(self.get_parameter("lockstep").value)
        name = self.get_parameter("controller").value
        if name not in available_controllers():
            raise ParameterError(
                "controller", f"must be one of {', '.join(available_controllers())}, got {name!r}"
            )
        self.controller_name = name
        self._gap_ns = int(self.get_parameter("resync_gap_s").value * 1e9)
        self._pending: dict | None = None
        self.realtime: LoopRealtime | None = None  # set by node_main: rt_demotions on /diagnostics
        self.add_on_set_parameters_callback(self._check_params)
        self.add_post_set_parameters_callback(self._apply_params)

    def _set_up_state(self) -> None:
        """Where the run stands (t0, last sample), the run token, counters, messages."""
        self._last_stamp_ns: int | None = None
        self.stamp_origin_ns: int | None = 0 if self.lockstep else None  # t0 of the run
        self.samples_before_origin = 0
        self._last_rx_ns = 0
        self._token = command_token()  # frame_id of the valve commands: the plant checks it
        self._peer_gone_logged = False
        self._flood_logged_s = -math.inf
        self._last_y = 0.0
        self.samples = 0
        self.rejected_samples = 0
        self.rejected_parameters = 0
        self.missed_samples = 0
        self.repeated_answers = 0
        self.caught_up_samples = 0
        self.catch_ups = 0
        self.frozen_samples = 0
        self._last_answer: bytes | None = None  # the newest command sent (a repeat's answer)
        self._slow_steps = 0  # a plugin's steps in a row longer than the period
        self.injected_missed_samples = 0
        self.resyncs = 0
        self.switches = 0
        self.published_estimates = 0
        self.published_references = 0
        self._msg_command = NamedValuesMessage(topics.command_names(self._horizon), self._token)
        self._msg_reference = NamedValuesMessage(topics.REFERENCE_FIELDS)
        self._msg_estimate = NamedValuesMessage(topics.ESTIMATE_FIELDS)
        self.stats = LoopStats(self.period_s)
        self.compute = Samples()

    def _create_publishers(self) -> None:
        """The data and /diagnostics publishers, and the latched run info (published
        now, revision 0)."""
        self.pub_command = topics.publisher(self, topics.COMMAND, topics.DATA_PUB_QOS)
        self.pub_reference = topics.publisher(self, topics.REFERENCE, topics.DATA_PUB_QOS)
        self.pub_estimate = topics.publisher(self, topics.ESTIMATE, topics.DATA_PUB_QOS)
        self.pub_diag = topics.publisher(self, topics.DIAGNOSTICS, topics.DIAGNOSTICS_QOS)
        self.pub_run_info = topics.publisher(self, topics.RUN_INFO, topics.LATCHED_QOS)
        self._run_info_revision = 0
        self._publish_run_info(0)

    def _create_subscriptions(self) -> None:
        self.sub_position = topics.subscription(
            self,
            topics.POSITION,
            self._on_sample,
            topics.LOCKSTEP_SAMPLE_SUB_QOS if self.lockstep else topics.SAMPLE_SUB_QOS,
            raw=True,
        )
        # raw: a setpoint flood costs the loop's thread a byte read per message, no
        # deserialisation (the rate limit rejects most of them anyway)
        self.sub_setpoint = topics.subscription(
            self, topics.SETPOINT, self._on_setpoint, topics.SETPOINT_QOS, raw=True
        )
        self.sub_plant_info = topics.subscription(
            self, topics.PLANT_INFO, self._on_plant_info, topics.LATCHED_QOS
        )

    def _create_timers(self) -> None:
        self.first_calls = FirstCallReport(self.get_logger())  # after every warm-up
        self._diagnostics_ticks = 0
        self.diag_timer = self.create_timer(
            DIAGNOSTICS_PERIOD_S / 10, self._on_diagnostics_timer, clock=topics.wall_clock()
        )

    def _on_diagnostics_timer(self) -> None:
        """/diagnostics every `DIAGNOSTICS_PERIOD_S`; ten times as often until the first
        sample, so that a launcher waiting for the matches sees them within 0.1 s."""
        self._diagnostics_ticks += 1
        if self.samples == 0 or self._diagnostics_ticks % 10 == 0:
            self._publish_diagnostics()

    def _warm_up(self) -> None:
        """Every built-in controller's kernels loaded before announcing readiness (a live
        switch takes any of them), each path a run can take (`ControllerLoop.warm_up`);
        and the controller of the run, which may be a plugin (Python: nothing to compile)."""
        for name in dict.fromkeys((*CONTROLLERS, self.controller_name)):
            ControllerLoop(self.scenario, name).warm_up()

    def _build_controller(self, position_m: float) -> None:
        run = self.scenario.run
        self.period_s = run.control_period_s
        self.period_ns = int(round(self.period_s * 1e9))
        self.loop = ControllerLoop(self.scenario, self.controller_name)
        self.loop.reset(position_m)
        self.ctrl = self.loop.ctrl
        plant = self.scenario.plant
        envelope = SetpointEnvelope(
            self.scenario.controllers.setpoint, (plant.end_stop_min_m, plant.end_stop_max_m)
        )
        old = getattr(self, "envelope", None)
        if old is not None:  # a rebuild keeps the counts; a target outside the new window
            envelope.accepted, envelope.rejected = old.accepted, old.rejected  # is dropped
            if (
                old.target is not None
                and envelope.window_m[0] <= old.target <= envelope.window_m[1]
            ):
                envelope.target = old.target
        self.envelope = envelope

    # -- parameters ---------------------------------------------------------------------
    def _check_params(self, params) -> SetParametersResult:
        try:
            values = self.sections.candidate(params)
            name = self.controller_name
            gap = None
            for p in params:
                if p.name == "controller":
                    if p.value not in available_controllers():
                        raise ParameterError(
                            "controller",
                            f"must be one of {', '.join(available_controllers())}, "
                            f"got {p.value!r}",
                        )
                    name = p.value
                elif p.name == "scenario.command_packet_periods":
                    raise ParameterError(
                        p.name, "fixed for the run (the length of every valve command message)"
                    )
                elif p.name == "resync_gap_s":
                    if not isinstance(p.value, float) or not p.value > 0.0:
                        raise ParameterError(
                            "resync_gap_s", f"must be a float > 0, got {p.value!r}"
                        )
                    gap = p.value
                elif not self.sections.owns(p.name) and p.name != "use_sim_time":
                    raise ParameterError(p.name, "not a parameter of this node")
            ControllerLoop(scenario_from(values, "ros parameters"), name)  # validates
        except ValueError as exc:
            self.rejected_parameters += 1
            return rejection(exc)
        self._pending = {
            "values": values,
            "name": name,
            "gap": gap,
            "rebuild": any(
                not p.name.startswith("scenario.reference.") and p.name != "resync_gap_s"
                for p in params
            ),
        }
        return SetParametersResult(successful=True)

    def _apply_params(self, params) -> None:
        pending, self._pending = self._pending, None
        if pending is None:
            return
        self.sections.values = pending["values"]
        self.scenario = scenario_from(pending["values"], "ros parameters")
        self.loop.scenario = self.scenario  # a new reference (a rebuild replaces the loop)
        if pending["gap"] is not None:
            self._gap_ns = int(pending["gap"] * 1e9)
        if pending["rebuild"]:
            old = self.controller_name
            self.controller_name = pending["name"]
            self._build_controller(self._last_y)  # bumpless: start where the cylinder is
            self.switches += 1
            self.get_logger().info(
                f"controller {old} -> {self.controller_name} (rebuilt at y = {self._last_y:.6g} m)"
            )
        self._run_info_revision += 1
        last = self._last_stamp_ns
        self._publish_run_info(
            (self.stamp_origin_ns or 0) if last is None else last + self.period_ns
        )

    def _publish_run_info(self, valid_from_stamp_ns: int) -> None:
        import json

        doc = run_info(
            run_metadata(self.scenario, self.controller_name),
            known_model=getattr(self.ctrl, "known_model", (0.0, 0.0, 0.0, 0.0)),
            command_token=self._token,
            valid_from_stamp_ns=valid_from_stamp_ns,
            stamp_origin_ns=self.stamp_origin_ns,
            revision=self._run_info_revision,
        )
        msg = topics.TYPES[topics.RUN_INFO]()
        msg.data = json.dumps(doc)
        self.pub_run_info.publish(msg)

    def _on_plant_info(self, msg) -> None:
        """t0 of the plant's run: the stamp of sample 0 (announced before tick 0)."""
        origin = read_plant_info(self.get_logger(), msg.data, self.period_s)
        if origin is not None and origin != self.stamp_origin_ns:
            self.stamp_origin_ns = origin
            self._last_stamp_ns = None
            self._run_info_revision += 1
            self._publish_run_info(origin)

    # -- loop ---------------------------------------------------------------------------
    def _aim(self, k: int) -> float:
        """What the answer to sample k aims at: the user setpoint through its envelope, or
        the scenario reference where the command acts (`ControllerLoop.aim`)."""
        t_s = sample_time(k, self.period_s)
        if self.envelope.target is not None:
            return self.envelope.step(self.ctrl.reference[0][0], t_s)
        self.envelope.step(0.0, t_s)
        return self.loop.aim(k)

    def _on_setpoint(self, data: bytes) -> None:
        value = float64_from_cdr(data)
        envelope = self.envelope
        now = time.monotonic()
        reason = envelope.offer(value, now)
        if reason == "too_frequent":  # a flood: one line per second at most, with the count
            if now - self._flood_logged_s >= 1.0:  # (rclpy's throttled log costs ~0.1 ms)
                self._flood_logged_s = now
                self.get_logger().warning(
                    f"setpoint {value!r} m rejected: more than "
                    f"{envelope.params.max_rate_hz:g} setpoints/s "
                    f"({envelope.rejected[reason]} so far)"
                )
            return
        log = self.get_logger()
        if reason is not None:
            lo, hi = envelope.window_m
            log.error(
                f"setpoint {value!r} m rejected ({reason.replace('_', ' ')}): the "
                f"accepted window is [{lo:g}, {hi:g}] m (controllers.setpoint.*)"
            )
        elif math.isnan(value):
            log.info("setpoint released: back to the scenario reference")
        else:
            log.info(
                f"setpoint {value:g} m accepted (ramped at {envelope.params.max_speed_m_s:g} m/s)"
            )

    def _on_sample(self, data: bytes) -> None:
        rx = self._last_rx_ns = time.monotonic_ns()
        self.stats.tick(rx)
        handled = max(self._handle_samples(data, rx), 1)
        self._check_plugin_pace((time.monotonic_ns() - rx) // handled, handled)

    def _handle_samples(self, data: bytes, rx: int) -> int:
        """Answer `data` and every sample waiting behind it (a backlog: caught up);
        returns how many samples were handled."""
        waiting = [] if self.lockstep else self._take_waiting()
        if not waiting:
            self._on_one_sample(data, rx)
            return 1
        samples = [s for s in (self._parse(d) for d in [data, *waiting]) if s is not None]
        samples.sort(key=lambda s: s[0])
        consecutive = all(b[1] - a[1] == 1 for a, b in zip(samples, samples[1:]))
        last = self._last_stamp_ns
        if (
            len(samples) < 2
            or not consecutive
            or samples[0][1] == 0
            or last is None
            or samples[0][0] <= last
        ):  # a run starts, or not one stretch: one by one
            for stamp, k, position in samples:
                self._answer(stamp, k, position, rx)
            return len(samples)
        self._close_gap(samples[0][0], samples[0][1], samples[0][2][0])
        backlog = [
            (k, position[0], self._applied(position), self._aim(k)) for _, k, position in samples
        ]
        u = self.loop.catch_up(backlog, self._publish_logs)
        self.caught_up_samples += len(samples) - 1
        self.catch_ups += 1
        stamp, k, position = samples[-1]
        self._last_stamp_ns = stamp
        self._last_y = position[0]
        self._publish_answer(stamp, k, backlog[-1][3], u, rx)
        return len(samples)

    def _take_waiting(self) -> list[bytes]:
        """Every sample that has arrived but not been handed to a callback yet."""
        waiting = []
        handle = self.sub_position.handle
        with handle:
            while (taken := handle.take_message(self.sub_position.msg_type, True)) is not None:
                waiting.append(taken[0])
        return waiting

    def _parse(self, data: bytes) -> tuple[int, int, tuple[float, ...]] | None:
        """(stamp, k, position) of a valid sample, else None (counted)."""
        try:
            stamp, _, position = joint_state_from_cdr(data)
        except ValueError:
            self.rejected_samples += 1
            return None
        if self.stamp_origin_ns is None:  # t0 not announced yet: no sample index
            self.samples_before_origin += 1
            return None
        k = topics.sample_index(stamp, self.stamp_origin_ns, self.period_ns)
        if k is None or not position or not math.isfinite(position[0]):
            self.rejected_samples += 1
            return None
        return stamp, k, position

    @staticmethod
    def _applied(position) -> float | None:
        """The valve feedback of a sample: the command applied over the last period."""
        applied = position[1] if len(position) > 1 else math.nan
        return applied if math.isfinite(applied) else None

    def _on_one_sample(self, data: bytes, rx: int) -> None:
        sample = self._parse(data)
        if sample is not None:
            self._answer(*sample, rx)

    def _close_gap(self, stamp: int, k: int, y: float) -> None:
        """Before sample k: restart at a run's start, resync after a long gap or time
        going back, or predict across the samples that never came."""
        last = self._last_stamp_ns
        if k == 0:  # a run starts: at rest at the start position, as the plant
            self.loop.reset()
            self.resyncs += 1
        elif last is None or stamp <= last or stamp - last > self._gap_ns:
            self.loop.reset(y)
            self.resyncs += 1
        else:  # samples that never came: predict across them
            for j in range(k - (stamp - last) // self.period_ns + 1, k):
                aim = self._aim(j)
                self.loop.coast(aim)
                self._publish_logs(j, aim)
                self.missed_samples += 1

    def _answer(self, stamp: int, k: int, position, rx: int) -> None:
        y = position[0]
        if stamp == self._last_stamp_ns and self._last_answer is not None:  # a lockstep
            self.pub_command.publish(self._last_answer)  # plant sent a sample again:
            self.repeated_answers += 1  # the same answer
            return
        if not self.loop.frozen:  # (a freeze fault's samples are consecutive)
            self._close_gap(stamp, k, y)
        self._last_stamp_ns = stamp
        self._last_y = y
        aim = self._aim(k)
        caught_up = bool(self.loop.frozen)
        u = self.loop.answer(k, y, self._applied(position), aim, self._publish_logs)
        if u is None:
            if self.loop.frozen:  # a freeze fault holds it: logged at the catch-up
                self.frozen_samples += 1
                return
            self._publish_logs(k, aim)  # a sample the timing faults take away
            self.missed_samples += 1
            self.injected_missed_samples += 1
            return
        if caught_up:
            self.catch_ups += 1
        self._publish_answer(stamp, k, aim, u, rx)

    def _check_plugin_pace(self, step_ns: int, steps: int) -> None:
        """A plugin whose steps take longer than the control period (`step_ns`: the time
        per sample of the last callback, which handled `steps` samples),
        `SLOW_PLUGIN_STEPS` in a row, cannot run in real time: the run fails with a
        `PluginError` naming it (lockstep waits for it)."""
        if self.lockstep or not isinstance(self.loop.ctrl, PLUGIN_CONTROLLERS):
            return
        self._slow_steps = self._slow_steps + steps if step_ns > self.period_ns else 0
        if self._slow_steps >= SLOW_PLUGIN_STEPS:
            raise PluginError(
                f"controller plugin {self.loop.name!r} takes {step_ns * 1e-6:.1f} ms per "
                f"step, more than the {self.period_s * 1e3:g} ms control period "
                f"({SLOW_PLUGIN_STEPS} steps in a row): too slow for the real-time rig "
                "(--offline and --lockstep run it at its own pace)"
            )

    def _publish_answer(self, stamp: int, k: int, aim: float, u, rx: int) -> None:
        packet = self.loop.packet(k, aim if self.envelope.target is not None else None)
        values = (float(u[0]),) if packet is None else (float(u[0]), *packet[:, 0])
        self._last_answer = self._msg_command.fill(stamp, values)
        self.pub_command.publish(self._last_answer)
        self.compute.add(time.monotonic_ns() - rx)
        self._publish_logs(k, aim)
        self.samples += 1
        if self.lockstep and self.samples % topics.LOCKSTEP_ACK_INTERVAL == 0:
            slow = wait_acknowledged(
                (self.pub_command, self.pub_reference, self.pub_estimate), LOCKSTEP_ACK_TIMEOUT_S
            )
            if slow is not None:
                self.get_logger().error(
                    f"lockstep: the reliable readers of {slow} did not "
                    f"acknowledge within {LOCKSTEP_ACK_TIMEOUT_S:g} s"
                )

    def _publish_logs(self, k: int, aim: float) -> None:
        """Reference (x_d(t_k) and the TD outputs) and estimate of sample k."""
        # only samples `_parse` indexed get here, and it needs t0 (never unset once known)
        assert self.stamp_origin_ns is not None
        stamp = topics.sample_stamp_ns(self.stamp_origin_ns, k, self.period_ns)
        x_d = aim if self.envelope.target is not None else self.loop.reference(k)
        ref = self.ctrl.reference[0]
        self.pub_reference.publish(
            self._msg_reference.fill(stamp, (x_d, ref[0], ref[1], ref[2], ref[3]))
        )
        self.published_references += 1
        z = self.ctrl.estimate
        if z is not None:
            self.pub_estimate.publish(self._msg_estimate.fill(stamp, z[0]))
            self.published_estimates += 1

    # -- diagnostics --------------------------------------------------------------------
    def _publish_diagnostics(self, final: bool = False) -> None:
        now = time.monotonic_ns()
        values: dict[str, Any] = self.stats.window(now)  # + strings, ints and bools
        values.update(self.compute.window("sample_to_command_us", 1e-3))
        values.update(
            {
                "controller": self.controller_name,
                "samples": self.samples,
                "setpoint_m": (
                    self.envelope.target if self.envelope.target is not None else "scenario"
                ),
                "rejected_samples": self.rejected_samples,
                "samples_before_origin": self.samples_before_origin,
                "stamp_origin_ns": (
                    self.stamp_origin_ns if self.stamp_origin_ns is not None else "not announced"
                ),
                "accepted_setpoints": self.envelope.accepted,
                "rejected_setpoints": sum(self.envelope.rejected.values()),
                **{f"rejected_setpoints_{k}": v for k, v in self.envelope.rejected.items()},
                "rejected_parameters": self.rejected_parameters,
                "rejected_measurements_core": int(np.sum(self.ctrl.rejected_measurements)),
                "missed_samples": self.missed_samples,
                "resyncs": self.resyncs,
                "injected_missed_samples": self.injected_missed_samples,
                "repeated_answers": self.repeated_answers,
                "catch_ups": self.catch_ups,
                "caught_up_samples": self.caught_up_samples,
                "frozen_samples": self.frozen_samples,
                "rebuilds": self.switches,
                "published_command": self.samples,
                "published_reference": self.published_references,
                "published_estimate": self.published_estimates,
                "rt_demotions": self.realtime.demotions if self.realtime else 0,
                "final": final,
                "position_writers_matched": self.sub_position.get_publisher_count(),
                "command_readers_matched": self.pub_command.get_subscription_count(),
                "reference_readers_matched": self.pub_reference.get_subscription_count(),
                "estimate_readers_matched": self.pub_estimate.get_subscription_count(),
            }
        )
        values.update(self.first_calls.values())
        silent_s = (now - self._last_rx_ns) * 1e-9
        if self._last_stamp_ns is None:
            level, text = WARN, "waiting for position samples"
        elif silent_s > PEER_SILENCE_S:
            level, text = (
                ERROR,
                (
                    f"no position sample for {silent_s:.1f} s: the plant stopped "
                    f"or is gone ({values['position_writers_matched']} writers "
                    f"matched); idle"
                ),
            )
        else:
            level, text = OK, "running"
        if level == ERROR and not self._peer_gone_logged:
            self.get_logger().error(text)
        self._peer_gone_logged = level == ERROR
        msg = array(
            self.get_clock().now().to_msg(),
            [
                status(
                    f"{topics.CONTROLLER_NODE}: loop", topics.CONTROLLER_NODE, level, text, values
                )
            ],
        )
        self.pub_diag.publish(msg)

    def on_shutdown(self) -> None:
        # final counters, then let reliable readers (launcher, recorder) receive the last
        # samples first (bounded)
        self._publish_diagnostics(final=True)
        wait_acknowledged((self.pub_command, self.pub_reference, self.pub_estimate, self.pub_diag))
