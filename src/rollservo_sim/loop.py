"""The closed loop of the rig, defined once for every clock.

Sample k is taken at t_k = k T. The loop is two halves that only exchange messages:

* `PlantLoop` — the cylinder model, the sensor and the command-delay buffer, behaving as
  a servo amplifier does: `measure` gives the truth and y_k at t_k, `deliver` takes the
  controller's answer to a sample (refused, and counted, if it would first act more than
  ``scenario.max_command_age_periods`` after its sample's time), `advance` integrates
  [t_k, t_(k+1)] with the answer to sample k - d (d = ``scenario.command_delay_periods``).
  If that has not arrived (a stale command) the newest that has is held (zero-order
  hold), or, if it came with a packet, the command it predicted for the period is played
  (then its last one held); once the held one answers a sample more than
  ``scenario.command_timeout_periods`` older than the one due, the valve is de-energised
  (u = 0); u = 0 before the first answer. ``scenario.stale_command_fit_periods`` >= 2
  extends the trend of the newest answers instead of holding (`extrapolated_command`: not
  hardware, off by default).
* `ControllerLoop` — the controller and its aim: `answer` runs
  ``Controller.step(y_k, x_d(t_k + d T + lead), applied)`` (it aims at the period its
  command acts in, plus the controller's ``reference_lead_s``; `applied` is the command
  the plant reports it applied over [t_(k-1), t_k]); a sample that never came is
  predicted across (`coast`); every answer can carry the controller's prediction of its
  next commands (`packet`); a controller that fell behind (a freeze) steps through its
  backlog with the commands the plant applied, answers only the newest sample and
  re-engages bumplessly (`catch_up`).

`rollservo_sim.simulator.simulate` connects the halves directly (offline, on a counter);
the plant and controller nodes each run one half and exchange y_k and u_k as ROS messages,
in lockstep (the plant waits for the answer to sample k before it integrates) or in real
time (a 1 kHz wall-clock tick; what has not arrived in time is held). The seeded timing
faults of ``scenario.timing`` (`rollservo_sim.faults`) act inside the halves, so every
clock sees the same ones.

Also here, for every consumer of a run: the start position, the run metadata a report
needs (`run_metadata`) and the residual the ESO's z4 estimates (`disturbance_residual`).
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Sequence
from typing import Any, overload

import numba
import numpy as np
from numba.core.dispatcher import Dispatcher

from rollservo_controller.controllers import Controller, coast, engage, make_controller, observe
from rollservo_controller.kernels import predict_batch
from rollservo_controller.reference import ReferenceParams, reference_position
from rollservo_core.batch import as_batch
from rollservo_sim.faults import TimingFaults
from rollservo_sim.scenario import Scenario
from rollservo_plant.loading import LoadSchedule
from rollservo_plant.model import ServoCylinder
from rollservo_plant.params import PlantParams
from rollservo_plant.sensor import PositionSensor

COMMAND_ROW = ServoCylinder.TRUTH_ROWS.index("command")
"""Row of the truth array with the command applied over the last period."""
EXPECT_APPLIED_AFTER = 2
"""Periods in a row the plant applied another command than this controller sent before
the controller takes the applied one as acting next (`ControllerLoop._sent_answer`): one
late answer is followed by one on time (taking it cost ntsmc 12 % of its max error on
timing_faults); a run of them is a stall or a latency burst."""
ANSWERS_KEPT = 256
"""Answers the plant keeps by sample index (an answer older than this is never applied)."""


def start_position(reference: ReferenceParams) -> float:
    """Where a run starts, m: at rest on the reference at t = 0 (a step: before it)."""
    x0 = reference.offset_m if reference.kind == "step" else reference_position(reference, 0.0)
    return float(x0) if math.isfinite(x0) else 0.0


@overload
def sample_time(k: int, period_s: float) -> float: ...
@overload
def sample_time(k: np.ndarray, period_s: float) -> np.ndarray: ...
def sample_time(k, period_s):
    """t_k = k T, s, of a sample index or an array of them (the one expression every half
    uses, so they agree to the bit)."""
    return k * period_s


def run_metadata(
    scenario: Scenario, controller: str, *, duration_s: float | None = None
) -> dict[str, Any]:
    """What a report of a run needs besides the samples (JSON-ready); `duration_s`
    overrides the scenario's."""
    ref, run, load = scenario.reference, scenario.run, scenario.load
    load_step = LoadSchedule(load, [scenario.plant.spring_stiffness_n_per_m]).has_step
    return {
        "scenario": scenario.name,
        "controller": controller,
        "control_period_s": float(run.control_period_s),
        "settle_time_s": float(run.settle_time_s),
        "duration_s": float(run.duration_s if duration_s is None else duration_s),
        "reference_kind": str(ref.kind),
        "step_time_s": float(ref.step_time_s),
        "amplitude_m": 0.0 if ref.kind == "constant" else abs(float(ref.amplitude_m)),
        "load_step_time_s": float(load.step_time_s) if load_step else None,
    }


def disturbance_residual(
    known_model: Sequence[float], *, jerk, command, position, velocity, acceleration
):
    """What z4 estimates: x''' - b0 u - a1 x - a2 x' - a3 x'' (u held since t_(k-1)),
    with (a1, a2, a3, b0) = ``known_model``, the terms the controller compensates itself."""
    a1, a2, a3, b0 = (np.asarray(v, dtype=float) for v in known_model)
    return jerk - b0 * command - a1 * position - a2 * velocity - a3 * acceleration


@numba.njit(cache=True)
def keep_answer(samples, arrivals, j, late):
    """Note in the answer ring that the answer to sample `j` is here and counts from
    sample j + `late`; returns its slot (where the caller keeps the command)."""
    slot = j % ANSWERS_KEPT
    samples[slot] = j
    arrivals[slot] = j + late
    return slot


@numba.njit(cache=True)
def answer_too_old(j, late, k, delay, max_age):
    """Whether the answer to sample `j`, arriving `late` periods after its time at plant
    sample `k`, would first act when its sample is more than `max_age` periods older than
    the one due (k - `delay` at the next period): a servo amplifier refuses it."""
    return max(k, j + late) - delay - j > max_age


@numba.njit(cache=True)
def reengages(held, horizon):
    """Whether a controller catching up after a freeze that held `held` samples re-engages
    (`engage_row`): only if the freeze outlasted the packet the plant played meanwhile
    (`horizon`: ``command_packet_periods``); `ControllerLoop.catch_up`."""
    return held > horizon


@numba.njit(cache=True)
def choose_command(wanted, held, samples, arrivals):
    """Which answer the plant holds over [t_k, t_(k+1)]: the newest in (held, wanted]
    that has arrived by now (ring slot j % ANSWERS_KEPT holds sample ``samples`` arriving
    at sample ``arrivals``: j plus its lateness). Returns (sample to hold, 1 if that is
    not the wanted one (a stale command), 1 if the wanted one is here but made late)."""
    stop = max(held, wanted - ANSWERS_KEPT, -1)
    chosen = held
    for j in range(wanted, stop, -1):
        slot = j % ANSWERS_KEPT
        if samples[slot] == j and arrivals[slot] <= wanted:
            chosen = j
            break
    if wanted < 0 or chosen == wanted:
        return chosen, 0, 0
    return chosen, 1, 1 if samples[wanted % ANSWERS_KEPT] == wanted else 0


@numba.njit(cache=True)
def extrapolated_command(values, samples, arrivals, held, wanted, fit):
    """The command over a stale period, whose answer (to sample `wanted`) has not arrived:
    the least-squares line through the answers to samples held - fit + 1 .. held that
    have arrived by now (`held`: the newest, `choose_command`), at sample
    min(wanted, held + fit), clipped to [-1, 1]. With fewer than two such answers, or
    `fit` < 2, the held answer itself (a bare valve's zero-order hold). A host stall that
    delays the commands then costs what the commands' own curvature does, not their
    slope (docs/design/timing_faults.md "Stale commands")."""
    u = values[held % ANSWERS_KEPT]
    if fit < 2:
        return u
    n, sx, sy, sxx, sxy = 0, 0.0, 0.0, 0.0, 0.0
    for j in range(max(held - fit + 1, 0), held + 1):
        slot = j % ANSWERS_KEPT
        if samples[slot] == j and arrivals[slot] <= wanted:
            x, v = float(j - held), values[slot]
            n += 1
            sx += x
            sy += v
            sxx += x * x
            sxy += x * v
    det = n * sxx - sx * sx
    if n < 2 or det <= 0.0:
        return u
    slope = (n * sxy - sx * sy) / det
    u = (sy - slope * sx) / n + slope * min(wanted - held, fit)
    return min(1.0, max(-1.0, u))


class PlantLoop:
    """Plant half of the loop: model, sensor, command-delay buffer, late-command faults.

    Parameters
    ----------
    scenario : Scenario
        Plant, load, sensor, timing and faults.
    plants : sequence of PlantParams, optional
        A batch of rigs with these parameters (default: one nominal rig).
    """

    def __init__(self, scenario: Scenario, plants: Sequence[PlantParams] | None = None) -> None:
        run = scenario.run
        self.scenario = scenario
        self.period_s = run.control_period_s
        self.delay = run.command_delay_periods
        self.fit = run.stale_command_fit_periods
        self.max_age = run.max_command_age_periods
        self.timeout = run.command_timeout_periods
        self.horizon = run.command_packet_periods
        params = list(plants) if plants is not None else [scenario.plant]
        self.batch = len(params)
        self.model = ServoCylinder(
            params, scenario.load, variant=run.plant_model, substeps=run.plant_substeps
        )
        self.sensor = PositionSensor(scenario.sensor, run.seed)
        self.faults = TimingFaults(scenario.timing, run.seed, self.period_s)
        self.reset()

    def reset(self) -> None:
        """Back to t = 0 at the start position, no answer received."""
        self.model.reset(position_m=start_position(self.scenario.reference))
        self.sensor.reset()
        self.k = 0
        self.held_sample = -1
        self.held_u = np.zeros(self.batch)
        self.applied_u = self.held_u
        self.command_age = 0
        self.stale_commands = 0
        self.refused_old_commands = 0
        self.timed_out_periods = 0
        self.packet_commands = 0
        self.injected_late_commands = 0
        self._samples = np.full(ANSWERS_KEPT, -1, dtype=np.int64)
        self._arrivals = np.zeros(ANSWERS_KEPT, dtype=np.int64)
        self._values = np.zeros((ANSWERS_KEPT, self.batch))
        self._packets = np.zeros((ANSWERS_KEPT, max(self.horizon, 1), self.batch))
        self._packet_lengths = np.zeros(ANSWERS_KEPT, dtype=np.int64)

    def warm_up(self) -> float:
        """Load or compile every kernel a run can call: an answer on time, none (a stale
        period: `extrapolated_command`), a late one, a de-energised valve. A real-time
        loop must not meet a first call (a compile took 1.5 s of a core in a 10-minute
        run here). Back at t = 0 after; returns the on-time tick's cost, s."""
        self.reset()
        self.measure()
        t0 = time.perf_counter()
        for k in range(200):
            self.deliver(k, 0.0)
            self.advance()
            self.measure()
        cost = (time.perf_counter() - t0) / 200
        for _ in range(3):  # no answer: stale periods
            self.advance()
            self.measure()
        self.deliver(self.k, 0.0, np.zeros((self.horizon, self.batch)))  # a packet,
        for _ in range(3):  # played out
            self.advance()
            self.measure()
        self.deliver(self.k - 1, 0.0)  # a late answer
        self.deliver(0, 0.0)  # one too old, refused
        self.advance(de_energised=True)
        self.measure()
        self.reset()
        return cost

    def measure(self, truth: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Sample k: the truth rows (`ServoCylinder.TRUTH_ROWS`, (8, N), written into
        `truth` if given) and the measured position y_k (N,), m."""
        truth = self.model.truth_array(truth)
        return truth, self.sensor.measure(self.model.position_m)

    def expects_answer(self, j: int) -> bool:
        """Whether an answer to sample `j` will come (not a sample the controller misses)."""
        return j >= 0 and not self.faults.missed(j) and not self.faults.frozen(j)

    def deliver(self, j: int, u: np.ndarray | float, packet: np.ndarray | None = None) -> bool:
        """Keep the controller's answer to sample `j` (0 <= j <= k), with its predicted
        next commands `packet` ((m, N) or (m,), m <= ``command_packet_periods`` kept;
        None: none); False if refused: not a sample answered, or too old
        (`answer_too_old`, counted)."""
        if not 0 <= j <= self.k or self.faults.missed(j) or self.faults.frozen(j):
            return False
        late = self.faults.late(j)
        if answer_too_old(j, late, self.k, self.delay, self.max_age):
            self.refused_old_commands += 1
            return False
        slot = keep_answer(self._samples, self._arrivals, j, late)
        self._values[slot] = as_batch(u, self.batch)
        length = 0
        if packet is not None:
            length = min(len(packet), self.horizon)
            for m in range(length):
                self._packets[slot, m] = as_batch(packet[m], self.batch)
        self._packet_lengths[slot] = length
        return True

    def has_answer(self, j: int) -> bool:
        """The answer to sample `j` is here (whether or not it counts as late)."""
        return self._samples[j % ANSWERS_KEPT] == j

    @property
    def wanted_sample(self) -> int:
        """The sample whose answer acts over [t_k, t_(k+1)]: k - d (negative: none yet)."""
        return self.k - self.delay

    def next_command_ready(self) -> bool:
        """`advance` would apply the wanted answer now (it is here, or none will come)."""
        j = self.wanted_sample
        return j < 0 or not self.expects_answer(j) or self.has_answer(j)

    def _choose(self) -> None:
        """Hold the answer `choose_command` picks; over a stale period play out its packet
        (the command it predicted for the wanted sample, or its last one; counted in
        ``packet_commands``) or, with the trend fit, extend the newest
        (`extrapolated_command`); u = 0 past the command timeout; count stale and
        made-late commands; ``command_age``: periods by which the held answer is older
        than the wanted one (0: on time)."""
        wanted = self.wanted_sample
        chosen, stale, late = choose_command(
            wanted, self.held_sample, self._samples, self._arrivals
        )
        self.command_age = wanted - chosen if wanted >= 0 else 0
        if chosen != self.held_sample:
            self.held_sample = chosen
            self.held_u = self._values[chosen % ANSWERS_KEPT].copy()
        self.applied_u = self.held_u
        slot = chosen % ANSWERS_KEPT
        if self.command_age > self.timeout:
            self.applied_u = np.zeros(self.batch)
            self.timed_out_periods += 1
        elif stale and chosen >= 0 and self.fit >= 2:
            self.applied_u = np.array(
                [
                    extrapolated_command(
                        self._values[:, i], self._samples, self._arrivals, chosen, wanted, self.fit
                    )
                    for i in range(self.batch)
                ]
            )
        elif stale and chosen >= 0 and self._packet_lengths[slot]:
            self.applied_u = self._packets[
                slot, min(wanted - chosen, self._packet_lengths[slot]) - 1
            ].copy()
            self.packet_commands += 1
        self.stale_commands += stale
        self.injected_late_commands += late or (stale and self.faults.frozen(wanted))

    def advance(self, *, de_energised: bool = False) -> np.ndarray:
        """Integrate [t_k, t_(k+1)] with the chosen command (u = 0 if `de_energised`: the
        fail-safe of the real-time plant) and move to sample k + 1; returns the command."""
        self._choose()
        u = np.zeros(self.batch) if de_energised else self.applied_u
        self.model.step(u, self.period_s)
        self.k += 1
        return u


class ControllerLoop:
    """Controller half of the loop: the controller, its aim, missed-sample faults.

    Parameters
    ----------
    scenario : Scenario
        Reference, timing, faults, gains and the nominal plant model.
    controller : str
        One of `rollservo_controller.controllers.available_controllers` (a plugin too).
    batch : int
        Rigs controlled at once (one controller state each).
    """

    def __init__(self, scenario: Scenario, controller: str, batch: int = 1) -> None:
        run = scenario.run
        self.scenario = scenario
        self.name = controller
        self.period_s = run.control_period_s
        self.delay = run.command_delay_periods
        self.ctrl: Controller = make_controller(
            controller,
            scenario.controllers,
            self.period_s,
            batch,
            plant=scenario.plant,
            loop_delay_samples=scenario.loop_delay_samples,
            command_delay_periods=run.command_delay_periods,
            sensor_error_std_m=scenario.sensor.error_std_m,
        )
        self.faults = TimingFaults(scenario.timing, run.seed, self.period_s)
        self.horizon = run.command_packet_periods
        self.reset()

    def reset(self, position_m: float | np.ndarray | None = None) -> None:
        """Restart the controller at rest at `position_m` (default: the start position)."""
        self.ctrl.reset(
            start_position(self.scenario.reference) if position_m is None else position_m
        )
        self._frozen: list[tuple] = []  # samples held by a freeze fault
        batch = self.ctrl.u.shape[0]
        self._sent = np.zeros((ANSWERS_KEPT, batch))  # answers sent, by sample
        self._sent_sample = np.full(ANSWERS_KEPT, -1, dtype=np.int64)
        self._mismatches = np.zeros(batch, dtype=np.int64)  # periods in a row

    def warm_up(self) -> None:
        """Load or compile every kernel a run can call: the reference and the aim, a step
        with and without the valve feedback, a coast across a missed sample, a resync at a
        measured position (see `PlantLoop.warm_up`). Back at the start position after."""
        self.reference(0)  # a step's start position does not call the reference kernel
        self.aim(0)
        for applied in (None, 0.0):
            self.ctrl.step(0.0, 1e-4, applied)
        self.coast(1e-4)
        self.packet(0)
        # a backlog longer than the packet: observed, then re-engaged
        self.catch_up([(j, 1e-4, 0.0, 1e-4) for j in range(1, self.horizon + 3)])
        self.reset(1e-4)
        self.ctrl.step(1e-4, 1e-4)
        self.reset()

    def reference(self, k: int) -> float:
        """x_d(t_k), m: what sample k is judged against."""
        return reference_position(self.scenario.reference, sample_time(k, self.period_s))

    def aim(self, k: int) -> float:
        """x_d(t_k + d T + lead), m: where the answer to sample k acts (the lead is the
        controller's `reference_lead_s`)."""
        t = sample_time(k, self.period_s) + self.delay * self.period_s
        return reference_position(self.scenario.reference, t + self.ctrl.reference_lead_s)

    def answer(
        self,
        k: int,
        y: np.ndarray | float,
        applied: np.ndarray | float | None,
        aim: float | None = None,
        observed=None,
    ) -> np.ndarray | None:
        """The command answering sample k (measured `y`, m; `applied`: the command the
        plant applied over [t_(k-1), t_k], or None if not known), aiming at `aim` (default
        `aim(k)`); None if sample k is one the controller misses (it coasts instead) or
        one a freeze fault holds (`frozen`: stepped through by the catch-up at the
        freeze's end, which calls `observed` for each, see `catch_up`)."""
        aim = self.aim(k) if aim is None else aim
        if self.faults.frozen(k):
            self._frozen.append((k, y, applied, aim))
            return None
        if self._frozen:
            backlog, self._frozen = self._frozen + [(k, y, applied, aim)], []
            return self.catch_up(backlog, observed)
        if self.faults.missed(k):
            self.coast(aim)
            return None
        return self._sent_answer(k, self.ctrl.step(y, aim, applied), applied)

    def _sent_answer(self, k: int, u: np.ndarray, applied) -> np.ndarray:
        """Note `u` as the answer sent to sample k. If the plant reports it applied over
        [t_(k-1), t_k] another command than this controller sent for that period (the
        answer to sample k - 1 - d: late, refused or never sent), the controller assumes
        the plant goes on applying that one (it holds, or plays a packet, until an answer
        reaches it in time) rather than the answer just sent: `u` is still what is sent,
        but the command the observer takes as acting next and the packet starts from is
        the applied one (`rollservo_sim.simulator._expect_applied`, the same rule)."""
        slot = k % ANSWERS_KEPT
        self._sent[slot] = u
        self._sent_sample[slot] = k
        j = k - 1 - self.delay
        if applied is not None and j >= 0:
            applied = as_batch(applied, u.shape[0])
            sent = self._sent[j % ANSWERS_KEPT]
            other = (
                (applied != sent)
                if self._sent_sample[j % ANSWERS_KEPT] == j
                else np.ones(u.shape[0], dtype=bool)
            )
            self._mismatches = np.where(other, self._mismatches + 1, 0)
            held = self._mismatches >= EXPECT_APPLIED_AFTER
            self.ctrl.u[held] = applied[held]
        return u

    @property
    def frozen(self) -> list[tuple]:
        """The samples (k, y, applied, aim) a freeze fault holds for the catch-up."""
        return self._frozen

    def catch_up(self, backlog: Sequence[tuple], observed=None) -> np.ndarray:
        """Answer the newest of `backlog` — (k, y, applied, aim) per sample, oldest first,
        consecutive — after stepping through the others without answering them: the
        TD and the observer take each sample with the command the plant applied, the
        command held after sample j is the one the plant reports it applied over the
        period that sample j's answer would have acted in (`observe_row`), and
        `observed(k, aim)` is called after each (to log it). Then, if the backlog outlasted
        the packet the plant played meanwhile (more than ``command_packet_periods``
        samples), the controller re-engages bumplessly (`engage_row`: the reference it
        tracks restarts at the estimated state and rejoins the real one smoothly); within
        the packet the plant followed the controller's own plan, and re-engaging would
        only drop the reference's lead over the position (a 1 ms freeze cost pid_ff
        0.82 um on no_load_sine that way). It answers the newest sample.
        An answer to an older sample would act at the plant after its time, with the
        error it had then: answering the whole backlog drove the valve to -1 and then +1
        after a 100 ms freeze on the rig (a 145 um overshoot from a 37 um error)."""
        n = len(backlog)
        for idx in range(n - 1):
            j, y, applied, aim = backlog[idx]
            if applied is None:
                self.ctrl.step(y, aim, None)
            else:
                nxt = backlog[min(idx + 1 + self.delay, n - 1)][2]
                batch = self.ctrl.u.shape[0]
                observe(
                    self.ctrl,
                    as_batch(y, batch),
                    as_batch(aim, batch),
                    as_batch(applied, batch),
                    as_batch(applied if nxt is None else nxt, batch),
                )
            if observed is not None:
                observed(j, aim)
        j, y, applied, aim = backlog[-1]
        if reengages(n - 1, self.horizon):
            engage(self.ctrl, as_batch(y, self.ctrl.u.shape[0]))
        return self._sent_answer(j, self.ctrl.step(y, aim, applied), applied)

    def packet(self, k: int, aim: float | None = None) -> np.ndarray | None:
        """The packet sent with the answer to sample k: (H, N) the commands the controller
        predicts it would send for samples k + 1 .. k + H if no measurement came
        (`predict_batch`: its observer's time update, the aims of those samples; `aim`
        instead, held, for a user setpoint), H = ``command_packet_periods``; None if 0.
        A controller without a model to predict with (``predicts`` false) sends its
        command H times: the plant then holds it. Call it right after `answer` (it
        leaves the controller as it was)."""
        if not self.horizon:
            return None
        if not self.ctrl.predicts:  # no model to predict with: its answer, held
            return np.repeat(self._sent[k % ANSWERS_KEPT][np.newaxis], self.horizon, axis=0)
        aims = np.array(
            [self.aim(k + m) if aim is None else aim for m in range(1, self.horizon + 1)]
        )
        out = np.empty((self.ctrl.u.shape[0], self.horizon))
        predict_batch(self.ctrl.kernel, aims, out)
        return out.T

    def coast(self, aim: float | np.ndarray) -> None:
        """Predict across a sample that never came (the plant holds the last command)."""
        coast(self.ctrl, aim)


class KernelFirstCalls:
    """Which numba kernels of the rollservo modules imported by now have been called with a
    new signature since this was made: each such call loads the kernel from the disk cache
    or compiles it (1.5 s of a core once in a 10-minute real-time run here). Made after
    `PlantLoop.warm_up` / `ControllerLoop.warm_up`, any name `since()` returns is a path
    the warm-up missed."""

    def __init__(self) -> None:
        self._kernels = {
            f"{obj.py_func.__module__}.{obj.py_func.__name__}": obj
            for module_name, module in list(sys.modules.items())
            if module_name.startswith("rollservo")
            for obj in list(vars(module).values())
            if isinstance(obj, Dispatcher)
        }  # named where defined, once
        self._signatures = self.signatures()

    def signatures(self) -> dict[str, int]:
        """Signatures each kernel has been called with so far."""
        return {name: len(kernel.overloads) for name, kernel in self._kernels.items()}

    def since(self) -> list[str]:
        """The kernels called with a signature not seen when this was made, by name."""
        return [name for name, n in self.signatures().items() if n > self._signatures[name]]
