"""The linearised loop (`rollservo_sim.linear`) against the loop it linearises."""

import dataclasses

import numpy as np
import pytest

from rollservo_controller.analysis import closed_loop_matrix
from rollservo_controller.controllers import make_controller
from rollservo_sim.freqresp import check
from rollservo_sim.linear import NotLinearisable, linearise, margins
from rollservo_sim.scenario import load_scenario
from rollservo_sim.simulator import simulate

LINEAR = ("ntsmc_adrc", "pid_ff", "ladrc")
"""Controllers linear around rest (ntsmc's switching term is not; the paper's law has no
derivative there)."""


@pytest.fixture(scope="module")
def identification():
    return load_scenario("identification")


@pytest.mark.parametrize("controller", LINEAR)
def test_the_prediction_matches_the_offline_response_within_1_db_and_5_deg(
    identification, controller
):
    result = check(simulate(identification, controller)[0], identification, controller)
    assert [a.path for a in result.agreements] == [
        "reference_to_position",
        "reference_to_command",
        "force_to_position",
    ]
    for a in result.agreements:
        assert a.lines >= 25, a  # of 28: coherence >= 0.9 nearly everywhere
        assert a.max_gain_error_db <= 1.0, a
        assert a.max_phase_error_deg <= 5.0, a


def test_a_wrong_plant_model_is_seen_in_the_comparison(identification):
    """The comparison can fail: a prediction for a valve 30 % stronger than the run's."""
    ts = simulate(identification, "pid_ff")[0]
    stronger = dataclasses.replace(
        identification.plant,
        discharge_coefficient=1.3 * identification.plant.discharge_coefficient,
    )
    wrong = check(ts, dataclasses.replace(identification, plant=stronger), "pid_ff")
    assert max(a.max_gain_error_db for a in wrong.agreements) > 1.0


@pytest.mark.parametrize("controller", LINEAR + ("ntsmc",))
def test_a_valve_gain_past_the_gain_margin_destabilises_the_offline_loop(controller):
    """C_d scales the valve's flow gain: 0.85 x the gain margin stays at rest after the
    step, 1.15 x it oscillates near the gain margin's frequency."""
    scenario = load_scenario("no_load_step")
    m = margins(linearise(scenario, controller))
    assert m.stable and 3.0 < m.gain_margin_db < 20.0
    errors = {}
    for factor in (0.85, 1.15):
        plant = dataclasses.replace(
            scenario.plant,
            discharge_coefficient=scenario.plant.discharge_coefficient
            * factor
            * 10.0 ** (m.gain_margin_db / 20.0),
        )
        ts = simulate(scenario, controller, plants=[plant], duration_s=3.0)[0]
        late = ts.t > 2.0
        e = ts["x"][late] - ts["x_d"][late]
        errors[factor] = np.abs(e).max()
        if factor > 1.0:
            spectrum = np.abs(np.fft.rfft(e - e.mean()))
            peak = np.fft.rfftfreq(e.size, scenario.run.control_period_s)[np.argmax(spectrum)]
            assert 0.6 * m.gain_margin_frequency_hz < peak < 1.2 * m.gain_margin_frequency_hz
    assert errors[0.85] < 1e-6 and errors[1.15] > 1e-5, errors


def test_the_closed_loop_poles_are_the_analytic_ones_of_ntsmc_adrc():
    """`rollservo_controller.analysis.closed_loop_matrix` derives the loop by hand (eq. 5
    plant, ideal valve, the period of delay on the sensor side, the observer fed its own
    command): the dominant pole agrees to 1e-5, the others within 0.2 % (here the delay is
    the command's, and the observer takes the command the plant reports it applied)."""
    scenario = load_scenario("no_load_step")
    ctrl = make_controller(
        "ntsmc_adrc",
        scenario.controllers,
        scenario.run.control_period_s,
        plant=scenario.plant,
        loop_delay_samples=scenario.loop_delay_samples,
        command_delay_periods=scenario.run.command_delay_periods,
    )
    analytic = np.linalg.eigvals(closed_loop_matrix(ctrl, scenario.plant, delay_samples=1))
    numeric = np.linalg.eigvals(linearise(scenario, "ntsmc_adrc").closed_loop().A)
    numeric, analytic = (np.sort(np.abs(p))[::-1][:6] for p in (numeric, analytic))
    assert numeric[0] == pytest.approx(analytic[0], rel=1e-5)
    np.testing.assert_allclose(numeric, analytic, rtol=2e-3)


def test_ntsmc_is_linearised_without_its_switching_term_and_says_so():
    loop = linearise(load_scenario("no_load_step"), "ntsmc")
    assert len(loop.notes) == 1 and "without its switching term" in loop.notes[0]
    assert "controllers.ntsmc" in loop.notes[0]


def test_the_paper_law_at_rest_has_no_linearisation_and_the_error_names_its_state():
    with pytest.raises(NotLinearisable, match=r"ntsmc_adrc_paper.*surface"):
        linearise(load_scenario("no_load_step"), "ntsmc_adrc_paper")


def test_margins_read_the_loop_gain_at_their_frequencies():
    loop = linearise(load_scenario("no_load_step"), "pid_ff")
    m = margins(loop)
    at = loop.response(np.array([m.gain_margin_frequency_hz, m.crossover_frequency_hz]))
    gm, pm = at.loop_gain
    assert abs(gm.imag) < 1e-9 * abs(gm) and gm.real < 0.0
    assert -20.0 * np.log10(abs(gm)) == pytest.approx(m.gain_margin_db, abs=1e-6)
    assert abs(pm) == pytest.approx(1.0, abs=1e-9)
    assert 180.0 + np.degrees(np.angle(pm)) == pytest.approx(m.phase_margin_deg, abs=1e-6)
    assert m.delay_margin_s == pytest.approx(
        np.radians(m.phase_margin_deg) / (2 * np.pi * m.crossover_frequency_hz)
    )
