"""Offline closed loop without middleware: the two halves of `rollservo_sim.loop`
connected directly, compiled as one loop per controller kind.

Per sample k and rig, in this order (the loop the ROS nodes run over topics, where
`PlantLoop` and `ControllerLoop` call the same kernels one sample at a time):

1. `PlantLoop.measure`: the truth (`truth_rig`) and y_k (`sense_row`);
2. `ControllerLoop.answer`: the controller's row kernel on (y_k, aim_k, applied), or
   `coast_row` on a sample the controller misses, or nothing on a sample a freeze holds;
   at the first sample after a freeze, `ControllerLoop.catch_up` (`observe_row` through
   the held samples, `engage_row`, the row kernel); the answer is delivered at once
   (it arrives ``late[k]`` periods later; refused if `answer_too_old`);
3. `PlantLoop.advance`: `choose_command` (held over a stale period, or
   `extrapolated_command`; u = 0 past the command timeout), `accept_command`,
   `integrate_rigs` (the plants of all rigs at once, vectorised).

Everything that does not depend on the loop's state — the reference, the aim, the sensor
noise, the timing faults, the load forces at every RK4 stage — is computed per block of
`BLOCK` periods before the block runs; the rigs of a batch are independent and run side
by side through each block.
"""

from __future__ import annotations

import os
import re
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import NamedTuple

import numba
import numpy as np

from rollservo_controller.kernels import (
    coast_row,
    controller_row,
    engage_row,
    observe_row,
    PREDICT_SCRATCH,
    predict_row,
    reference_row,
)
from rollservo_controller.plugins import KernelPluginController, PluginError, check_commands
from rollservo_controller.reference import reference_at, reference_data
from rollservo_core.timeseries import TimeSeries
from rollservo_plant.loading import after_step
from rollservo_plant.model import (
    ServoCylinder,
    accept_command,
    integrate_rigs,
    stage_forces,
    truth_rig,
)
from rollservo_plant.params import PlantParams
from rollservo_plant.sensor import sense_row
from rollservo_sim.loop import (
    ANSWERS_KEPT,
    COMMAND_ROW,
    EXPECT_APPLIED_AFTER,
    ControllerLoop,
    PlantLoop,
    answer_too_old,
    choose_command,
    disturbance_residual,
    extrapolated_command,
    keep_answer,
    reengages,
    run_metadata,
    sample_time,
)
from rollservo_sim.scenario import Scenario

BLOCK = 4096
"""Periods prepared and run per call of the compiled loop."""
RIG_GROUP = 16
"""Rigs run side by side through a block: enough for `integrate_rigs`'s SIMD lanes, few
enough that the log rows they write every period stay in the caches and the TLB."""


class RigState(NamedTuple):
    """The plant half of every rig between blocks (arrays (N, ...), updated in place)."""

    variant: int
    coeffs: np.ndarray
    state: np.ndarray
    command: np.ndarray
    rejected_commands: np.ndarray
    spring_before: np.ndarray
    spring_after: np.ndarray
    spring: np.ndarray
    """(N,) the spring stiffness of the period running, N/m."""
    quantisation: float
    sensor_delay: np.ndarray
    """(D, N) the transducer's delay ring."""
    answer_samples: np.ndarray
    """(N, ANSWERS_KEPT) sample index of the answer in each ring slot (-1: none)."""
    answer_arrivals: np.ndarray
    answer_values: np.ndarray
    held_sample: np.ndarray
    held_u: np.ndarray
    stale_commands: np.ndarray
    refused_commands: np.ndarray
    timed_out_periods: np.ndarray
    freeze_start: np.ndarray
    """(N,) first sample of the freeze in progress (-1: none)."""
    answer_packets: np.ndarray
    """(N, ANSWERS_KEPT, H) the packet of the answer in each ring slot."""
    packet_lengths: np.ndarray
    """(N, ANSWERS_KEPT) its length (0: none computed: never needed)."""
    packet_commands: np.ndarray
    sent: np.ndarray
    """(N, ANSWERS_KEPT) the controller's answers by sample (`ControllerLoop._sent_answer`)."""
    sent_sample: np.ndarray
    mismatches: np.ndarray
    horizon: int
    predicts: bool
    """The controller's packets carry its prediction (else its command, held)."""
    command_delay: int
    stale_fit: int
    max_age: int
    timeout: int
    period: float
    substeps: int


class BlockInputs(NamedTuple):
    """What periods k0 .. k0 + n - 1 need that the loop's state does not change."""

    k0: int
    aim: np.ndarray
    late: np.ndarray
    missed: np.ndarray
    frozen: np.ndarray
    needs_packet: np.ndarray
    """A later answer within the packet horizon may be missing: compute this packet."""
    spring_after: np.ndarray
    noise: np.ndarray
    """(N, n) sensor noise, m."""
    force: np.ndarray
    """(n, substeps, 3) external force at each RK4 stage, N (stage 0: at t_k)."""
    force_rate: np.ndarray


class RunLog(NamedTuple):
    """Where the samples go: the run's (N, ..., n) arrays, rig-major so each rig writes
    its own contiguous rows, indexed by sample (a catch-up after a freeze reads and
    writes samples of earlier blocks)."""

    truth: np.ndarray
    y: np.ndarray
    u: np.ndarray
    reference: np.ndarray
    estimate: np.ndarray
    aim: np.ndarray
    """(n + H,) the aim of every sample (and of H more, for the packets), m."""


@numba.njit(cache=True)
def _aims(period, reference, aim_offset, aim):
    """The aim of every sample k: x_d(t_k + d T + lead) (`ControllerLoop.aim`)."""
    kind, offset, amplitude, omega, ref_step, lines = reference
    for k in range(aim.shape[0]):
        aim[k] = reference_at(
            kind,
            offset,
            amplitude,
            omega,
            ref_step,
            lines,
            k * period + aim_offset[0] + aim_offset[1],
        )


@numba.njit(cache=True)
def _prepare(
    t0,
    n,
    period,
    substeps,
    step_time,
    force_before,
    force_after,
    amps,
    omegas,
    phases,
    reference,
    k0,
    x_d,
    spring_after,
    force,
    force_rate,
):
    """Plant time t_k (accumulated as `ServoCylinder.step` does), x_d(t_k) and the stage
    forces of n periods from t0; returns the time after them."""
    kind, offset, amplitude, omega, ref_step, lines = reference
    h = period / substeps
    t = t0
    for j in range(n):
        tk = (k0 + j) * period
        x_d[j] = reference_at(kind, offset, amplitude, omega, ref_step, lines, tk)
        spring_after[j] = after_step(t, step_time, False, True)
        stage_forces(
            t,
            h,
            substeps,
            after_step(t, step_time, force_before, force_after),
            amps,
            omegas,
            phases,
            force[j],
            force_rate[j],
        )
        t += period
    return t


@numba.njit(cache=True, inline="always")
def _log_truth(out, i, k, truth):
    """Rig `i`'s `truth_rig` tuple into ``out[i, :, k]`` (stores unrolled: no view)."""
    out[i, 0, k], out[i, 1, k], out[i, 2, k], out[i, 3, k] = truth[0], truth[1], truth[2], truth[3]
    out[i, 4, k], out[i, 5, k], out[i, 6, k], out[i, 7, k] = truth[4], truth[5], truth[6], truth[7]


@numba.njit(cache=True, inline="always")
def _log_controller(ctrl, log, i, k, has_estimate):
    r = reference_row(ctrl, i, log.aim[k])
    log.reference[i, 0, k], log.reference[i, 1, k] = r[0], r[1]
    log.reference[i, 2, k], log.reference[i, 3, k] = r[2], r[3]
    if has_estimate:
        for q in range(4):
            log.estimate[i, q, k] = ctrl.estimate[i, q]


@numba.njit(cache=True, inline="always")
def _catch_up(ctrl, rigs, log, i, k, y, aim, has_estimate):
    """`ControllerLoop.catch_up` of rig `i` at sample k, the first after a freeze: the
    held samples from ``freeze_start`` through ``observe_row``, then `engage_row` if they
    outlasted the packet horizon, and the answer to sample k (the caller keeps it)."""
    d = rigs.command_delay
    for m in range(rigs.freeze_start[i], k):
        nxt = m + 1 + d
        nxt_input = log.truth[i, COMMAND_ROW, nxt] if nxt < k else rigs.command[i]
        observe_row(ctrl, i, log.y[i, m], log.aim[m], log.truth[i, COMMAND_ROW, m], nxt_input)
        _log_controller(ctrl, log, i, m, has_estimate)
    if reengages(k - rigs.freeze_start[i], rigs.horizon):
        engage_row(ctrl, i, y)
    rigs.freeze_start[i] = -1
    controller_row(ctrl, i, y, aim, rigs.command[i], True)


@numba.njit(cache=True, inline="always")
def _expect_applied(ctrl, rigs, i, k, applied):
    """`ControllerLoop._sent_answer` of rig `i`: note ``ctrl.u`` as the answer to sample k;
    if the plant applied over [t_(k-1), t_k] another command than the answer to sample
    k - 1 - d, the controller takes the applied one as the command acting next."""
    slot = k % ANSWERS_KEPT
    rigs.sent[i, slot] = ctrl.u[i]
    rigs.sent_sample[i, slot] = k
    j = k - 1 - rigs.command_delay
    if j >= 0:
        other = (
            rigs.sent_sample[i, j % ANSWERS_KEPT] != j or applied != rigs.sent[i, j % ANSWERS_KEPT]
        )
        rigs.mismatches[i] = rigs.mismatches[i] + 1 if other else 0
        if rigs.mismatches[i] >= EXPECT_APPLIED_AFTER:
            ctrl.u[i] = applied


@numba.njit(cache=True, nogil=True, _nrt=False)  # type: ignore[call-overload]  # not in the stubs
def _run_block(ctrl, rigs, inputs, log, first, stop, scratch):
    """Periods k0 .. k0 + n - 1 of rigs first .. stop - 1 (module docstring, steps 1-3):
    per period, steps 1-2 and the command choice rig by rig, then the plants of all rigs
    at once (`integrate_rigs`, vectorised). Runs without the GIL, so rigs can be split
    across threads; `scratch` is the thread's own `predict_row` work array.

    Compiled without numba's reference counting (``_nrt=False``): every tuple field read
    in a branch, array view and array argument of an inlined function otherwise counts a
    reference with an atomic increment and decrement (~5 ns each here, ~140 pairs per
    rig-period with `ntsmc_adrc`, most of the period's time). Nothing here, in the rows
    it inlines (`controller_row`) or in `predict_row` allocates an array, and every
    array it touches is owned by the caller for the whole call, so no count is needed.
    A controller row that allocates fails to compile here, naming the allocation."""
    n = inputs.aim.shape[0]
    h = rigs.period / rigs.substeps
    has_estimate = ctrl.estimate.shape[1] >= 4
    d = rigs.command_delay
    for group in range(first, stop, RIG_GROUP):
        group_stop = min(group + RIG_GROUP, stop)
        for j in range(n):
            k = inputs.k0 + j
            for i in range(group, group_stop):
                samples = rigs.answer_samples[i]
                arrivals = rigs.answer_arrivals[i]
                values = rigs.answer_values[i]
                spring = rigs.spring_after[i] if inputs.spring_after[j] else rigs.spring_before[i]
                rigs.spring[i] = spring
                truth = truth_rig(
                    rigs.variant,
                    rigs.coeffs,
                    rigs.state,
                    rigs.command[i],
                    inputs.force[j, 0, 0],
                    inputs.force_rate[j, 0, 0],
                    spring,
                    i,
                )
                _log_truth(log.truth, i, k, truth)
                y = sense_row(
                    rigs.state[0, i],
                    inputs.noise[i, j],
                    rigs.quantisation,
                    rigs.sensor_delay,
                    k,
                    i,
                )
                answered = False
                applied = rigs.command[i]  # over [t_(k-1), t_k]
                if inputs.frozen[j]:
                    if rigs.freeze_start[i] < 0:
                        rigs.freeze_start[i] = k
                elif rigs.freeze_start[i] >= 0:
                    _catch_up(ctrl, rigs, log, i, k, y, inputs.aim[j], has_estimate)
                    answered = True
                elif inputs.missed[j]:
                    coast_row(ctrl, i, inputs.aim[j])
                else:
                    controller_row(ctrl, i, y, inputs.aim[j], rigs.command[i], True)
                    answered = True
                log.u[i, k] = ctrl.u[i]  # the answer (or the held command)
                if answered:
                    _expect_applied(ctrl, rigs, i, k, applied)
                    if answer_too_old(k, inputs.late[j], k, d, rigs.max_age):
                        rigs.refused_commands[i] += 1
                    else:
                        slot = keep_answer(samples, arrivals, k, inputs.late[j])
                        values[slot] = log.u[i, k]
                        rigs.packet_lengths[i, slot] = 0
                        if rigs.horizon and inputs.needs_packet[j]:
                            if rigs.predicts:
                                predict_row(
                                    ctrl,
                                    i,
                                    log.aim[k + 1 : k + 1 + rigs.horizon],
                                    rigs.answer_packets[i, slot],
                                    scratch,
                                )
                            else:  # `ControllerLoop.packet`: its answer, held
                                rigs.answer_packets[i, slot, :] = log.u[i, k]
                            rigs.packet_lengths[i, slot] = rigs.horizon
                log.y[i, k] = y
                _log_controller(ctrl, log, i, k, has_estimate)
                wanted = k - d
                held, stale, _ = choose_command(wanted, rigs.held_sample[i], samples, arrivals)
                if held != rigs.held_sample[i]:
                    rigs.held_sample[i] = held
                    rigs.held_u[i] = values[held % ANSWERS_KEPT]
                rigs.stale_commands[i] += stale
                u = rigs.held_u[i]
                if wanted >= 0 and wanted - held > rigs.timeout:
                    u = 0.0
                    rigs.timed_out_periods[i] += 1
                elif stale and held >= 0:
                    slot = held % ANSWERS_KEPT
                    length = rigs.packet_lengths[i, slot]
                    if rigs.stale_fit >= 2:
                        u = extrapolated_command(
                            values, samples, arrivals, held, wanted, rigs.stale_fit
                        )
                    elif length:
                        u = rigs.answer_packets[i, slot, min(wanted - held, length) - 1]
                        rigs.packet_commands[i] += 1
                accept_command(u, rigs.command, rigs.rejected_commands, i)
            integrate_rigs(
                rigs.variant,
                rigs.coeffs,
                rigs.state,
                rigs.command,
                inputs.force[j],
                inputs.force_rate[j],
                rigs.spring,
                h,
                rigs.substeps,
                group,
                group_stop,
            )


def _needs_packet(
    late: np.ndarray, missed: np.ndarray, frozen: np.ndarray, m: int, horizon: int
) -> np.ndarray:
    """(m,) whether the packet of each of m answers can be played: one of the `horizon`
    answers after it is late, missed or held by a freeze (the fault schedule of m +
    horizon samples). Only those are computed offline; the rest would never be read."""
    faulty = np.concatenate([[0], np.cumsum((late > 0) | missed | frozen)])
    j = np.arange(m)
    return faulty[np.minimum(j + 1 + horizon, len(faulty) - 1)] - faulty[j + 1] > 0


def _rig_state(plant: PlantLoop, predicts: bool) -> RigState:
    model, batch = plant.model, plant.batch
    _, _, _, before, after = model.schedule.stepped()
    return RigState(
        model.variant_id,
        model.coeffs,
        model.state,
        model.command,
        model.rejected_commands,
        np.ascontiguousarray(before, dtype=float),
        np.ascontiguousarray(after, dtype=float),
        np.zeros(batch),
        float(plant.sensor.params.quantisation_m),
        plant.sensor.delay_ring(batch),
        np.full((batch, ANSWERS_KEPT), -1, dtype=np.int64),
        np.zeros((batch, ANSWERS_KEPT), dtype=np.int64),
        np.zeros((batch, ANSWERS_KEPT)),
        np.full(batch, -1, dtype=np.int64),
        np.zeros(batch),
        np.zeros(batch, dtype=np.int64),
        np.zeros(batch, dtype=np.int64),
        np.zeros(batch, dtype=np.int64),
        np.full(batch, -1, dtype=np.int64),
        np.zeros((batch, ANSWERS_KEPT, max(plant.horizon, 1))),
        np.zeros((batch, ANSWERS_KEPT), dtype=np.int64),
        np.zeros(batch, dtype=np.int64),
        np.zeros((batch, ANSWERS_KEPT)),
        np.full((batch, ANSWERS_KEPT), -1, dtype=np.int64),
        np.zeros(batch, dtype=np.int64),
        int(plant.horizon),
        bool(predicts),
        int(plant.delay),
        int(plant.fit),
        int(plant.max_age),
        int(plant.timeout),
        float(plant.period_s),
        int(model.substeps),
    )


def usable_cpus() -> int:
    """The CPUs this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def simulate(
    scenario: Scenario,
    controller: str,
    *,
    duration_s: float | None = None,
    plants: Sequence[PlantParams] | None = None,
    threads: int | None = None,
) -> list[TimeSeries]:
    """Run `controller` on `scenario`; one `TimeSeries` per rig.

    The loop of the ROS nodes (`rollservo_sim.loop`), compiled (module docstring).
    `plants` runs a batch with those parameter sets (the controllers keep the nominal
    gains); default one nominal rig. The rigs of a batch are split over `threads` threads
    (default `usable_cpus`; the compiled loop runs without the GIL); the results do not
    depend on it. Columns: x_d (raw reference), x, y, u (the controller's command in
    force: the held one on a missed sample), p_l, r1..r4 (TD), and with an observer
    z1..z4 and f (what z4 estimates).
    """
    run = scenario.run
    T = run.control_period_s
    n = int(round((duration_s if duration_s is not None else run.duration_s) / T))
    plant = PlantLoop(scenario, plants)
    loop = ControllerLoop(scenario, controller, plant.batch)
    ctrl = loop.ctrl
    if ctrl.kernel is None:  # a plugin's laws in Python: the halves in Python
        return _run_halves(plant, loop, n)
    log = _run_log(plant.batch, n, plant.horizon, ctrl.estimate is not None)
    x_d = np.empty(n)
    rigs = _rig_state(plant, ctrl.predicts)
    aim_offset = np.array([plant.delay * T, ctrl.reference_lead_s])
    _aims(T, reference_data(scenario.reference), aim_offset, log.aim)
    plugin = isinstance(ctrl, KernelPluginController)
    try:
        _run_blocks(scenario, plant, ctrl.kernel, rigs, log, x_d, threads)
    except numba.core.errors.TypingError as e:
        if not plugin:
            raise
        raise PluginError(
            f"controller plugin {ctrl.name!r}: its row does not compile in the offline "
            "loop, which runs without reference counts: a row may not allocate an "
            f"array (np.zeros, np.empty, ...); numba: {_numba_reason(e)}"
        ) from None
    if plugin:  # its row's commands, checked once
        check_commands(ctrl.name, log.u, "its row gave")
    meta = {**run_metadata(scenario, controller, duration_s=n * T), "source": "offline"}
    counters = {
        "stale_commands": rigs.stale_commands,
        "refused_old_commands": rigs.refused_commands,
        "timed_out_periods": rigs.timed_out_periods,
        "packet_commands": rigs.packet_commands,
        "rejected_commands": rigs.rejected_commands,
    }
    return _series(log, x_d, ctrl, counters, T, meta)


def _numba_reason(error: Exception) -> str:
    """The innermost line of a numba typing error that says what failed (not where: its
    frames, and the source it quotes from each ``File`` line to the ``^`` under it)."""
    frames = ("Failed in", "During:", "Rejected as", "With argument", "raised from")
    reasons, quoting = [], False
    for line in str(error).splitlines():
        text = line.strip()
        if text.startswith("File "):
            quoting = True
        elif quoting:
            quoting = "^" not in text
        elif text and not re.sub(r"^\w+Error: ", "", text).startswith(frames):
            reasons.append((len(line) - len(line.lstrip()), text))
    return max(reasons, key=lambda r: r[0])[1] if reasons else str(error).splitlines()[0]


def simulate_halves(
    scenario: Scenario,
    controller: str,
    *,
    duration_s: float | None = None,
    plants: Sequence[PlantParams] | None = None,
) -> list[TimeSeries]:
    """`simulate` with the two halves of the loop connected in Python, sample by sample,
    as the lockstep nodes run them (for any controller; what `simulate` runs for a
    controller plugin, which has no compiled kernel). Slower than the compiled loop and
    equal to it to the bit (`tests/test_plugins.py`)."""
    run = scenario.run
    n = int(
        round((duration_s if duration_s is not None else run.duration_s) / run.control_period_s)
    )
    plant = PlantLoop(scenario, plants)
    return _run_halves(plant, ControllerLoop(scenario, controller, plant.batch), n)


def _run_halves(plant: PlantLoop, loop: ControllerLoop, n: int) -> list[TimeSeries]:
    """n samples of `PlantLoop` and `ControllerLoop` connected directly (module docstring,
    steps 1-3); `simulate`'s columns and counters."""
    ctrl, batch, T = loop.ctrl, plant.batch, plant.period_s
    log = _run_log(batch, n, plant.horizon, ctrl.estimate is not None)
    x_d = np.array([loop.reference(k) for k in range(n)])

    def observed(j: int, aim: float) -> None:  # a caught-up sample's controller state
        log.reference[:, :, j] = ctrl.reference
        if ctrl.estimate is not None:
            log.estimate[:, :, j] = ctrl.estimate[:, :4]

    for k in range(n):
        truth, y = plant.measure()
        log.truth[:, :, k] = truth.T
        u = loop.answer(k, y, truth[COMMAND_ROW], observed=observed)
        if u is not None:
            plant.deliver(k, u, loop.packet(k))
        log.u[:, k] = ctrl.u if u is None else u  # the answer, or the command held
        log.y[:, k] = y
        observed(k, 0.0)
        plant.advance()
    counters = {
        "stale_commands": np.full(batch, plant.stale_commands),
        "refused_old_commands": np.full(batch, plant.refused_old_commands),
        "timed_out_periods": np.full(batch, plant.timed_out_periods),
        "packet_commands": np.full(batch, plant.packet_commands),
        "rejected_commands": plant.model.rejected_commands,
    }
    meta = {**run_metadata(plant.scenario, loop.name, duration_s=n * T), "source": "offline"}
    return _series(log, x_d, ctrl, counters, T, meta)


def _run_log(batch: int, n: int, horizon: int, has_eso: bool) -> RunLog:
    """The empty logs of n samples of `batch` rigs (z1..z4 only with an observer)."""
    return RunLog(
        np.empty((batch, len(ServoCylinder.TRUTH_ROWS), n)),
        np.empty((batch, n)),
        np.empty((batch, n)),
        np.empty((batch, 4, n)),
        np.empty((batch, 4 if has_eso else 0, n)),
        np.empty(n + horizon),
    )


def _run_blocks(
    scenario: Scenario,
    plant: PlantLoop,
    kernel,
    rigs: RigState,
    log: RunLog,
    x_d: np.ndarray,
    threads: int | None,
) -> None:
    """Run the len(x_d) periods block by block (`_block_inputs`, `_run_block`), the rigs
    split over `threads` threads (default `usable_cpus`); x_d(t_k) into `x_d`."""
    batch = plant.batch
    parts = min(batch, usable_cpus() if threads is None else max(1, int(threads)))
    bounds = np.linspace(0, batch, parts + 1).round().astype(int)
    t = plant.model.t
    scratch = np.empty((parts, PREDICT_SCRATCH))
    with ThreadPoolExecutor(parts) as pool:
        for k0 in range(0, len(x_d), BLOCK):
            m = min(BLOCK, len(x_d) - k0)
            inputs, t = _block_inputs(scenario, plant, rigs, log.aim, x_d, k0, m, t)
            if parts == 1:
                _run_block(kernel, rigs, inputs, log, 0, batch, scratch[0])
            else:
                list(
                    pool.map(
                        lambda lo, hi, work: _run_block(kernel, rigs, inputs, log, lo, hi, work),
                        bounds[:-1],
                        bounds[1:],
                        scratch,
                    )
                )


def _block_inputs(
    scenario: Scenario,
    plant: PlantLoop,
    rigs: RigState,
    aims: np.ndarray,
    x_d: np.ndarray,
    k0: int,
    m: int,
    t: float,
) -> tuple[BlockInputs, float]:
    """What periods k0 .. k0 + m - 1 need (`BlockInputs`; x_d(t_k) into `x_d`), from plant
    time `t` on; and the plant time after them."""
    model = plant.model
    step_time, force_before, force_after, _, _ = model.schedule.stepped()
    amps, omegas, phases = model.harmonics
    spring_after = np.empty(m, dtype=np.bool_)
    force = np.empty((m, rigs.substeps, 3))
    force_rate = np.empty((m, rigs.substeps, 3))
    t = _prepare(
        t,
        m,
        plant.period_s,
        rigs.substeps,
        step_time,
        force_before,
        force_after,
        amps,
        omegas,
        phases,
        reference_data(scenario.reference),
        k0,
        x_d[k0 : k0 + m],
        spring_after,
        force,
        force_rate,
    )
    late, missed, frozen = plant.faults.schedule(k0, m + plant.horizon)
    inputs = BlockInputs(
        k0,
        aims[k0 : k0 + m],
        late[:m],
        missed[:m],
        frozen[:m],
        _needs_packet(late, missed, frozen, m, plant.horizon),
        spring_after,
        np.ascontiguousarray(plant.sensor.noise(m, plant.batch).T),
        force,
        force_rate,
    )
    return inputs, t


def _series(
    log: RunLog,
    x_d: np.ndarray,
    ctrl,
    counters: dict[str, np.ndarray],
    period_s: float,
    meta: dict,
) -> list[TimeSeries]:
    """One `TimeSeries` per rig from the logs (`simulate`'s columns) and its counters."""
    rows = {name: log.truth[:, j] for j, name in enumerate(ServoCylinder.TRUTH_ROWS)}
    out = {
        "x": rows["position_m"],
        "y": log.y,
        "u": log.u,
        "u_applied": rows["command"],
        "p_l": rows["load_pressure_pa"],
    }
    for j in range(4):
        out[f"r{j + 1}"] = log.reference[:, j]
    if log.estimate.shape[1]:
        for j in range(4):
            out[f"z{j + 1}"] = log.estimate[:, j]
        out["f"] = disturbance_residual(
            ctrl.known_model,
            jerk=rows["jerk_m_s3"],
            command=rows["command"],
            position=rows["position_m"],
            velocity=rows["velocity_m_s"],
            acceleration=rows["acceleration_m_s2"],
        )
    t_k = sample_time(np.arange(len(x_d)), period_s)
    return [
        TimeSeries(
            t_k,
            {"x_d": x_d, **{k: v[i] for k, v in out.items()}},
            {**meta, "rig": i, **{name: int(c[i]) for name, c in counters.items()}},
        )
        for i in range(len(log.y))
    ]
