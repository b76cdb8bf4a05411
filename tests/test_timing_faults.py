"""Seeded timing faults offline (`rollservo_sim.faults`): a late command is replaced by the
newest earlier one, held (or, with the non-hardware fit, their trend), as on the rig;
controllers predict across missed samples."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from rollservo_sim.faults import TimingFaultParams, TimingFaults
from rollservo_sim.loop import COMMAND_ROW, PlantLoop
from rollservo_sim.metrics import compute_metrics
from rollservo_sim.scenario import load_scenario
from rollservo_sim.simulator import simulate

FAULTS = TimingFaultParams(
    late_command_fraction=0.05, late_command_max_periods=1, missed_sample_fraction=0.01
)


def _with(scenario: str, faults: TimingFaultParams):
    s = load_scenario(scenario)
    return dataclasses.replace(s, timing=faults)


def test_the_same_seed_draws_the_same_faults_and_about_the_asked_fractions():
    n = 100_000
    draw = TimingFaults(FAULTS, seed=3, period_s=1e-3)
    late = np.array([draw.late(k) for k in range(n)])
    missed = np.array([draw.missed(k) for k in range(n)])
    again = TimingFaults(FAULTS, seed=3, period_s=1e-3)
    backwards = [again.missed(k) for k in range(n - 1, -1, -1)]  # any order of asking
    assert backwards[::-1] == list(missed)
    assert [again.late(k) for k in range(n)] == list(late)
    assert np.mean(late > 0) == pytest.approx(0.05, abs=0.003)
    assert np.mean(missed) == pytest.approx(0.01, abs=0.001)
    assert set(np.unique(late)) == {0, 1}
    assert not missed[0]


class _Faults:
    """Fixed faults by sample index (the table of a test)."""

    def __init__(self, late, missed):
        self._late, self._missed = late, missed

    def late(self, k):
        return self._late[k]

    def missed(self, k):
        return k >= 0 and self._missed[k]

    def frozen(self, k):
        return False


def test_a_late_command_is_replaced_by_the_newest_earlier_one_that_arrived():
    s = dataclasses.replace(
        load_scenario("no_load_sine"),
        run=dataclasses.replace(load_scenario("no_load_sine").run, command_delay_periods=0),
    )
    plant = PlantLoop(s)
    plant.faults = _Faults(late=[0, 0, 1, 0, 2, 0, 0, 0], missed=[0, 0, 0, 0, 0, 1, 0, 0])
    applied = []
    for k in range(7):
        plant.deliver(k, float(k))  # the answer to sample 5 never comes: refused
        plant.advance()
        applied.append(plant.held_sample)
    # 2 is late (hold 1), 3 on time, 4 two periods late (hold 3), 5 never sent, 6 on time
    assert applied == [0, 1, 1, 3, 3, 3, 6]
    assert plant.stale_commands == 3


def _run(scenario: str = "no_load_sine", **run):
    s = load_scenario(scenario)
    return dataclasses.replace(s, run=dataclasses.replace(s.run, **run))


def _fit(periods: int, scenario: str = "no_load_sine"):
    s = load_scenario(scenario)
    return dataclasses.replace(
        s, run=dataclasses.replace(s.run, stale_command_fit_periods=periods)
    )


def _applied_over_a_stall(fit: int, answers, stalled_from: int, periods: int):
    """Commands the plant applies when the answers from sample `stalled_from` on do not
    come for `periods` periods (d = 1: the answer to sample k acts over [t_(k+1), ...])."""
    plant = PlantLoop(_fit(fit))
    applied = []
    for k in range(stalled_from + periods + 1):
        if k < stalled_from:
            plant.deliver(k, answers[k])
        plant.advance()
        applied.append(float(plant.measure()[0][COMMAND_ROW, 0]))
    return applied[stalled_from:], plant.stale_commands


def test_a_stale_period_extends_the_line_of_the_newest_answers():
    ramp = [0.01 + 0.002 * k for k in range(60)]
    applied, stale = _applied_over_a_stall(40, ramp, stalled_from=50, periods=6)
    # answers 0..49 came; over the stall the plant applies the ramp's 50, 51, ... and
    # reports it with the sample, so the controller's observer sees what acted
    np.testing.assert_allclose(applied, ramp[49:56], rtol=1e-12)
    assert stale == 6


def test_with_a_fit_of_0_the_newest_answer_is_held():
    ramp = [0.01 + 0.002 * k for k in range(60)]
    applied, stale = _applied_over_a_stall(0, ramp, stalled_from=50, periods=6)
    assert applied == [ramp[49]] * 7 and stale == 6


def test_the_extension_stops_after_fit_periods_and_inside_the_valve_range():
    ramp = [0.5 + 0.01 * k for k in range(30)]  # 20 periods on would ask 1.19
    applied, _ = _applied_over_a_stall(10, ramp, stalled_from=20, periods=20)
    assert applied[10] == pytest.approx(ramp[19] + 0.1)  # held from 10 periods on
    assert applied[11:] == [applied[10]] * 10
    steep = [0.9 + 0.01 * k for k in range(30)]
    applied, _ = _applied_over_a_stall(10, steep, stalled_from=10, periods=10)
    assert max(applied) == 1.0


def test_answers_that_have_not_arrived_are_left_out_of_the_line():
    plant = PlantLoop(_fit(40))
    plant.faults = _Faults(late=[0] * 9 + [5] + [0] * 40, missed=[0] * 50)
    for k in range(11):
        plant.deliver(k, 0.01 * k if k != 9 else 0.9)  # 9 arrives at sample 14
        plant.advance()
    # [t_10, t_11] wants the answer to 9, which arrives only at sample 14: the line
    # through 0..8 (0.01 per period) gives 0.09, leaving out 9's 0.9
    assert plant.stale_commands == 1
    assert float(plant.measure()[0][COMMAND_ROW, 0]) == pytest.approx(0.09)


def test_the_packets_bridge_a_stall_that_the_bare_hold_pays_for(monkeypatch):
    # the rig's worst events before the catch-up: the controller's answers stop for ~9
    # periods and then all arrive at once (measured in a 10-minute rig bag). The plant
    # plays out the packet of the newest answer it has; without packets it holds it
    # (and the non-hardware fit extends the trend)
    stall = 9

    def stalls(self, start, count):  # the answers to 9 samples each second come at once
        k = np.arange(start, start + count)
        phase = k % 1000
        late = np.where((k > 2000) & (phase < stall), stall - phase, 0)
        none = np.zeros(count, dtype=np.bool_)
        return late.astype(np.int64), none, none

    nominal = _error(load_scenario("no_load_sine"), "ntsmc_adrc")
    monkeypatch.setattr(TimingFaults, "schedule", stalls)
    packets = _error(load_scenario("no_load_sine"), "ntsmc_adrc")
    held = _error(_run(command_packet_periods=0), "ntsmc_adrc")
    fitted = _error(_run(command_packet_periods=0, stale_command_fit_periods=40), "ntsmc_adrc")
    assert packets <= 1.01 * nominal, (packets, nominal)  # measured: equal to 1e-10
    assert fitted <= 1.3 * nominal, (fitted, nominal)
    assert held > 3 * nominal, (held, nominal)  # measured 37 nm against 5.8 nm


def test_reporting_the_command_that_was_assumed_changes_nothing():
    # with a one-period command delay the plant applies u(k-2) over [t_k-1, t_k] and says
    # so with sample k: the observer assumed exactly that, so no correction (bit-equal)
    from rollservo_controller.controllers import make_controller

    s = load_scenario("load_noise")
    told, not_told = (
        make_controller(
            "ntsmc_adrc",
            s.controllers,
            1e-3,
            plant=s.plant,
            loop_delay_samples=s.loop_delay_samples,
            command_delay_periods=1,
        )
        for _ in range(2)
    )
    rng = np.random.default_rng(1)
    u_told, u_not = [], []
    for k in range(300):
        y, x_d = 1e-4 * np.sin(k * 1e-2) + rng.normal(0, 1e-6), 1e-4 * np.sin(k * 1e-2)
        applied = u_told[k - 2] if k >= 2 else 0.0
        u_told.append(float(told.step(y, x_d, applied)[0]))
        u_not.append(float(not_told.step(y, x_d)[0]))
    assert u_told == u_not
    assert max(map(abs, u_told)) > 1e-3  # the loop did something


def _error(scenario, controller: str) -> float:
    return compute_metrics(simulate(scenario, controller)[0])["max_abs_error_after_settle_m"]


@pytest.mark.parametrize(
    "controller, allowance_m",
    [("ntsmc_adrc", 5e-9), ("ntsmc", 0.4e-6), ("pid_ff", 5e-9), ("ladrc", 5e-9)],
)
def test_controllers_predict_across_missed_samples(controller, allowance_m):
    # 1 % of samples never reach the controller; dropping them instead of predicting cost
    # pid_ff 16x, ladrc 295x and ntsmc_adrc 250x its max error here (ladrc's is 3 nm,
    # ntsmc_adrc's 6 nm: hence the 5 nm). ntsmc's sgn-like switching (boundary layer
    # 1e-9 m/s^2) answers each coast with a kick: 0.33 um with the prediction (0.84 um
    # dropping), against 0.056 um without faults
    nominal = _error(load_scenario("no_load_sine"), controller)
    missed = _error(
        _with("no_load_sine", TimingFaultParams(missed_sample_fraction=0.01)), controller
    )
    assert missed <= 1.3 * nominal + allowance_m, (missed, nominal)


def test_ntsmc_adrc_keeps_its_error_with_late_commands_and_missed_samples():
    nominal = _error(load_scenario("no_load_sine"), "ntsmc_adrc")
    assert _error(_with("no_load_sine", FAULTS), "ntsmc_adrc") <= 1.5 * nominal


def test_the_timing_faults_scenario_loads_with_its_faults():
    s = load_scenario("timing_faults")
    assert s.timing == FAULTS


@pytest.mark.parametrize("steps", [1, 2])
def test_the_input_correction_makes_the_observer_as_if_it_had_known_the_applied_input(steps):
    from rollservo_controller.model_eso import ModelAssistedESO, ModelEsoParams
    from rollservo_plant.params import PlantParams

    params = ModelEsoParams(sensor_delay_samples=1)
    truth, wrong = (ModelAssistedESO(params, PlantParams(), 1e-3) for _ in range(2))
    rng = np.random.default_rng(0)
    u = rng.uniform(-0.1, 0.1, 40)
    y = np.cumsum(rng.normal(0, 1e-6, 40))
    m = 10  # at step m the second observer assumes 0.05 more than was applied
    for k in range(40):
        truth.step(y[k], u[k])
        if k == m + steps:  # told `steps` steps later: correct by the difference
            wrong.state += -0.05 * wrong.input_correction(steps)
        wrong.step(y[k], u[k] + (0.05 if k == m else 0.0))
        if k >= m + steps:
            np.testing.assert_allclose(wrong.state, truth.state, rtol=1e-9, atol=1e-15)
