"""Excitation (multisine reference, load lines) and the H1 estimate of `rollservo_sim.freqresp`."""

import dataclasses
import math

import numpy as np
import pytest

from rollservo_controller.reference import ReferenceParams, reference_position
from rollservo_core.errors import ParameterError
from rollservo_core.timeseries import TimeSeries
from rollservo_plant.loading import LoadParams, LoadSchedule
from rollservo_sim.freqresp import ExcitationError, load_force, measure
from rollservo_sim.scenario import load_scenario
from rollservo_sim.simulator import simulate


@pytest.fixture(scope="module")
def identification():
    return load_scenario("identification")


def test_a_multisine_reference_is_the_sum_of_its_lines():
    ref = ReferenceParams(
        kind="multisine",
        offset_m=1e-3,
        line_frequencies_hz=(1.0, 7.0),
        line_amplitudes_m=(2e-6, 3e-7),
        line_phases_rad=(0.5, 0.0),
    )
    t = 0.123
    expected = 1e-3 + 2e-6 * math.sin(2 * math.pi * t + 0.5) + 3e-7 * math.sin(14 * math.pi * t)
    assert reference_position(ref, t) == pytest.approx(expected, rel=1e-15)


def test_load_lines_add_cosines_to_the_disturbance_force():
    load = LoadParams(line_frequencies_hz=(2.0,), line_amplitudes_n=(5e3,), line_phases_rad=(1.0,))
    schedule = LoadSchedule(load, [0.0])
    t = 0.3
    assert schedule.disturbance_force(t) == pytest.approx(5e3 * math.cos(4 * math.pi * t + 1.0))


@pytest.mark.parametrize(
    "section, values, key",
    [
        ("reference", {"kind": "multisine"}, "line_frequencies_hz"),
        (
            "reference",
            {"kind": "multisine", "line_frequencies_hz": [1, 2], "line_amplitudes_m": [1e-6]},
            "line_amplitudes_m",
        ),
        ("load", {"line_frequencies_hz": [2], "line_amplitudes_n": []}, "line_amplitudes_n"),
    ],
)
def test_bad_excitation_lines_name_the_key_and_the_file(tmp_path, section, values, key):
    import yaml

    path = tmp_path / "bad_lines.yaml"
    path.write_text(yaml.safe_dump({"/**": {"ros__parameters": {"scenario": {section: values}}}}))
    with pytest.raises(ParameterError) as err:
        load_scenario(path)
    assert f"scenario.{section}.{key}" in str(err.value) and str(path) in str(err.value)


def test_the_estimate_recovers_a_known_linear_filter(identification):
    """x = a delayed, scaled x_d and u = x_d filtered by a first-order lag: the H1
    estimates are those filters' responses at every line, coherence 1."""
    ts = simulate(identification, "ladrc")[0]
    x_d = ts["x_d"]
    x = 0.5 * np.concatenate([[x_d[0]] * 3, x_d[:-3]])
    u = np.empty_like(x_d)
    u[0] = x_d[0]
    for k in range(1, x_d.size):
        u[k] = 0.9 * u[k - 1] + 0.1 * x_d[k]
    fake = TimeSeries.from_mapping(ts.t, {"x_d": x_d, "x": x, "u": u}, ts.meta)
    got = measure(fake, identification)
    z = np.exp(2j * np.pi * got.reference_to_position.frequency_hz * 1e-3)
    np.testing.assert_allclose(got.reference_to_position.response, 0.5 * z**-3, atol=1e-9)
    np.testing.assert_allclose(got.reference_to_command.response, 0.1 / (1 - 0.9 / z), rtol=1e-9)
    assert np.all(got.reference_to_position.coherence > 1 - 1e-9)


def test_a_run_without_excitation_is_refused_naming_what_to_add():
    scenario = load_scenario("no_load_step")
    ts = simulate(scenario, "pid_ff")[0]
    with pytest.raises(ExcitationError, match="excites nothing.*line_frequencies_hz"):
        measure(ts, scenario)


def test_a_run_too_short_is_refused_naming_the_samples_needed(identification):
    ts = simulate(identification, "pid_ff", duration_s=3.0)[0]
    with pytest.raises(ExcitationError, match="need at least 2 segments of 1000"):
        measure(ts, identification)


def test_non_finite_samples_are_refused_naming_the_column(identification):
    ts = simulate(identification, "pid_ff", duration_s=5.0)[0]
    ts.columns["x"][3000] = math.nan
    with pytest.raises(ExcitationError, match="column 'x' has non-finite samples"):
        measure(ts, identification)


def test_a_line_that_is_not_periodic_in_the_segment_is_refused(identification):
    load = dataclasses.replace(
        identification.load,
        line_frequencies_hz=(2.5,),
        line_amplitudes_n=(1e3,),
        line_phases_rad=(),
    )
    scenario = dataclasses.replace(identification, load=load)
    ts = simulate(scenario, "pid_ff", duration_s=5.0)[0]
    with pytest.raises(ExcitationError, match="line 2.5 Hz is not a whole number of cycles"):
        measure(ts, scenario)


def test_the_load_force_is_the_schedules(identification):
    t = np.array([0.0, 0.1234])
    schedule = LoadSchedule(identification.load, [0.0])
    expected = [schedule.load_force(tk) + schedule.disturbance_force(tk) for tk in t]
    np.testing.assert_allclose(load_force(identification, t), expected, rtol=1e-12)
