"""Faults without violence, offline: a controller freeze or a latency burst costs what the
fault itself costs (`rollservo_sim.stalls`, docs/stall_matrix.md), and the plant behaves as
a servo amplifier (hold, play a packet, refuse old answers, de-energise past the
timeout)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from rollservo_sim.loop import COMMAND_ROW, ControllerLoop, PlantLoop, reengages
from rollservo_sim.scenario import load_scenario
from rollservo_sim.stalls import STALLS, Stall, stall_cell


@pytest.mark.parametrize("controller", ["ntsmc_adrc", "ntsmc", "pid_ff", "ladrc"])
@pytest.mark.parametrize(
    "scenario", ["no_load_sine", "load_noise", "roll_eccentricity", "strip_entry"]
)
def test_a_freeze_or_a_latency_burst_recovers_without_saturation_or_overshoot(
    scenario, controller
):
    s = load_scenario(scenario)
    for stall in STALLS:
        cell = stall_cell(s, controller, stall)
        assert cell.recovers, cell


@pytest.mark.parametrize(
    "controller, bound_m",
    [("ntsmc_adrc", 0.01e-6), ("pid_ff", 0.1e-6), ("ladrc", 0.01e-6), ("ntsmc", 0.35e-6)],
)
def test_a_freeze_the_packet_covers_costs_next_to_nothing(controller, bound_m):
    """1 and 10 ms: the plant plays the controller's own plan, and the controller answers on
    without re-engaging. Measured added error: ntsmc_adrc and ladrc 0.000 um, pid_ff
    0.003 / 0.062 um, ntsmc 0.25 / 0.29 um (its observer, not the re-engagement);
    re-engaging after them cost pid_ff 0.82 um and ladrc 0.29 um."""
    s = load_scenario("no_load_sine")
    for seconds in (0.001, 0.010):
        cell = stall_cell(s, controller, Stall(seconds))
        assert cell.added_error_m <= bound_m, (seconds, cell)


@pytest.mark.parametrize("horizon, failing", [(0, 18), (20, 1)])
def test_the_packet_horizon_is_the_one_measured_best(horizon, failing):
    # docs/stall_matrix.md with command_packet_periods = 10 (the default): no cell of the
    # four controllers fails; without packets 18 of 112 do, with 20 one (pid_ff's K_v
    # prediction drifts over 20 periods of eccentricity: 8.4 um overshoot after 13 um)
    fails = 0
    for name in ("no_load_sine", "load_noise", "roll_eccentricity", "strip_entry"):
        s = _run(name, command_packet_periods=horizon)
        for controller in ("ntsmc_adrc", "ntsmc", "pid_ff", "ladrc"):
            fails += sum(not stall_cell(s, controller, stall).recovers for stall in STALLS)
    assert fails == failing


def test_answering_the_whole_backlog_instead_saturates_the_valve(monkeypatch):
    # the counterfactual the catch-up replaces: every held sample answered in turn, the
    # answers arriving at once (the rig's behaviour before): the valve saturates
    s = load_scenario("no_load_sine")
    plant, loop = PlantLoop(s), ControllerLoop(s, "ntsmc_adrc")
    start, periods = 3000, 300
    applied = []
    backlog = []
    for k in range(start + periods + 300):
        truth, y = plant.measure()
        if start <= k < start + periods:
            backlog.append((k, y, truth[COMMAND_ROW]))
        else:
            for j, yj, aj in backlog:  # each answered with the error it had then
                plant.deliver(j, loop.answer(j, yj, aj))
            backlog = []
            plant.deliver(k, loop.answer(k, y, truth[COMMAND_ROW]))
        applied.append(float(plant.advance()[0]))
    assert max(map(abs, applied[start + periods :])) == 1.0
    caught_up = stall_cell(s, "ntsmc_adrc", Stall(periods * 1e-3))
    assert caught_up.max_command_recovery < 0.5


def _run(scenario: str, **run):
    s = load_scenario(scenario)
    return dataclasses.replace(s, run=dataclasses.replace(s.run, **run))


def _plant(**run):
    s = load_scenario("no_load_sine")
    return PlantLoop(dataclasses.replace(s, run=dataclasses.replace(s.run, **run)))


def test_an_answer_older_than_the_age_bound_is_refused_and_counted():
    plant = _plant(max_command_age_periods=3)  # d = 1
    for _ in range(10):
        plant.advance()
        plant.measure()
    assert plant.deliver(9, 0.5)
    assert plant.deliver(6, 0.2)  # would act 3 periods after its sample's due time
    assert not plant.deliver(5, 0.1)
    assert plant.refused_old_commands == 1


def test_past_the_timeout_the_held_command_gives_way_to_a_de_energised_valve():
    plant = _plant(command_timeout_periods=5)
    plant.deliver(0, 0.3)
    applied = []
    for _ in range(10):
        plant.measure()
        applied.append(float(plant.advance()[0]))
    # the answer to 0 acts over [t_1, t_2], then is held until it is 5 periods older
    # than the one due (sample 6 at t_7), then u = 0
    assert applied == [0.0] + [0.3] * 6 + [0.0] * 3
    assert plant.timed_out_periods == 3


def test_while_answers_are_missing_the_plant_plays_the_packet_then_holds_its_last():
    plant = _plant(command_timeout_periods=6)
    plant.deliver(0, 0.3, np.array([0.31, 0.32, 0.33]))
    applied = []
    for _ in range(9):
        plant.measure()
        applied.append(float(plant.advance()[0]))
    # d = 1: 0's answer over [t_1, t_2], its predictions for samples 1, 2, 3 after it,
    # then the last held until the timeout
    assert applied == [0.0, 0.3, 0.31, 0.32, 0.33, 0.33, 0.33, 0.33, 0.0]
    assert plant.packet_commands == 6


def test_a_packet_restores_every_controller_as_it_was():
    # a batch of 3 rigs and a 2-period command delay: every per-rig array is rig-major
    # (predict_row puts back each rig's row only)
    s = _run("load_noise", command_delay_periods=2)
    y = np.array([1.0, 2.0, 3.0]) * 1e-6
    for controller in ("ntsmc_adrc", "ntsmc", "pid_ff", "ladrc", "ntsmc_adrc_paper"):
        loop, twin = ControllerLoop(s, controller, 3), ControllerLoop(s, controller, 3)
        for k in range(50):
            loop.answer(k, y * k, 0.0)
            twin.answer(k, y * k, 0.0)
        packet = loop.packet(49)
        assert packet.shape == (s.run.command_packet_periods, 3)
        assert np.all(np.abs(packet) <= 1.0) and np.ptp(packet) > 0.0  # a prediction
        # stepping on after the packet gives what a controller that never made one gives
        for k in range(50, 60):
            assert np.array_equal(loop.answer(k, y * 50, 0.01), twin.answer(k, y * 50, 0.01))


@pytest.mark.parametrize(
    "held, horizon, engages", [(0, 0, False), (1, 0, True), (10, 10, False), (11, 10, True)]
)
def test_the_catch_up_re_engages_only_after_a_freeze_longer_than_the_packet(
    held, horizon, engages
):
    # the one rule of `ControllerLoop.catch_up` and the compiled loop's `_catch_up`
    assert reengages(held, horizon) is engages


def test_a_freeze_fault_holds_the_samples_and_the_catch_up_answers_the_newest_only():
    s = load_scenario("load_noise")
    s = dataclasses.replace(s, timing=Stall(0.02).timing(s.timing))
    plant, loop = PlantLoop(s), ControllerLoop(s, "ntsmc_adrc")
    start = 3000
    assert [plant.expects_answer(k) for k in (start - 1, start, start + 19, start + 20)] == [
        True,
        False,
        False,
        True,
    ]
    observed = []
    for k in range(start, start + 20):
        assert loop.answer(k, 0.0, 0.0, observed=lambda j, aim: observed.append(j)) is None
    assert len(loop.frozen) == 20 and not observed
    u = loop.answer(start + 20, 0.0, 0.0, observed=lambda j, aim: observed.append(j))
    assert u is not None and not loop.frozen
    assert observed == list(range(start, start + 20))  # each held one logged, once
    assert not plant.deliver(start + 5, 0.1)  # a held sample is never answered
