"""Plant identification (`rollservo_sim.identify`) on runs of plants off the nominal."""

import dataclasses
import json

import numpy as np
import pytest

from rollservo_msgs_util.bag.cli import main as bag_main
from rollservo_sim import identify
from rollservo_sim.scenario import load_scenario
from rollservo_sim.simulator import simulate

NOMINAL = load_scenario("identification").plant
TRUE_PLANTS = {
    "mass x1.3": {"mass_kg": 1.3 * NOMINAL.mass_kg},
    "beta_e x0.7": {"bulk_modulus_pa": 0.7 * NOMINAL.bulk_modulus_pa},
    "C_d x0.8": {"discharge_coefficient": 0.8 * NOMINAL.discharge_coefficient},
    "leakage x10": {"leakage_m5_per_n_s": 10.0 * NOMINAL.leakage_m5_per_n_s},
    "combined": {
        "mass_kg": 1.3 * NOMINAL.mass_kg,
        "bulk_modulus_pa": 0.7 * NOMINAL.bulk_modulus_pa,
        "discharge_coefficient": 0.8 * NOMINAL.discharge_coefficient,
        "leakage_m5_per_n_s": 10.0 * NOMINAL.leakage_m5_per_n_s,
    },
}
IDENTIFIABLE = ("discharge_coefficient", "bulk_modulus_pa", "mass_kg", "viscous_damping_n_s_per_m")


@pytest.fixture(scope="module")
def scenario():
    return load_scenario("identification")


def _run(scenario, change, controller="ladrc", duration_s=10.0):
    """The true plant and its identification run: 8 segments after the settle time (the
    scenario's 16 give intervals 1.4 times narrower, the same values to 0.05 %)."""
    true = dataclasses.replace(scenario.plant, **change)
    return true, simulate(scenario, controller, plants=[true], duration_s=duration_s)[0]


def _held_out(true):
    """no_load_sine (1 mm at 1 rad/s, 10 s) on the true plant with the identification
    rig's valve, run by pid_ff: other signals, other controller."""
    base = load_scenario("no_load_sine")
    realism = {
        k: getattr(true, k)
        for k in (
            "valve_natural_frequency_rad_s",
            "valve_damping",
            "valve_null_leakage_m5_per_n_s",
        )
    }
    held = dataclasses.replace(base, plant=dataclasses.replace(base.plant, **realism))
    plant = dataclasses.replace(true, spring_stiffness_n_per_m=0.0)
    return held, identify.series_data(simulate(held, "pid_ff", plants=[plant])[0])


@pytest.mark.parametrize("name", TRUE_PLANTS)
def test_the_identifiable_parameters_come_back_within_5_percent(scenario, name):
    true, ts = _run(scenario, TRUE_PLANTS[name])
    result = identify.identify(identify.series_data(ts), scenario)
    got = {e.name: e for e in result.estimates}
    for p in IDENTIFIABLE:
        assert got[p].identifiable, got[p]
        assert got[p].value == pytest.approx(getattr(true, p), rel=0.05), got[p]
        assert got[p].low < got[p].value < got[p].high
    leak = got["leakage_m5_per_n_s"]  # no line of a 1 s period sees it
    assert not leak.identifiable and leak.value == NOMINAL.leakage_m5_per_n_s
    held, data = _held_out(true)
    predicted = identify.simulate_open_loop([identify.identified_plant(result, held)], held, data)[
        0
    ][0]
    assert identify.nrmse(predicted, data.position) < 0.02


def test_the_nominal_plant_does_not_fit_a_run_of_another(scenario):
    """The held-out check can fail: the nominal model on the combined plant's run."""
    true, _ = _run(scenario, TRUE_PLANTS["combined"], duration_s=2.0)
    held, data = _held_out(true)
    nominal = dataclasses.replace(held.plant)
    predicted = identify.simulate_open_loop([nominal], held, data)[0][0]
    assert identify.nrmse(predicted, data.position) > 0.1


def test_a_csv_export_gives_the_same_fit_and_a_plant_file_every_mode_loads(scenario, tmp_path):
    true, ts = _run(scenario, TRUE_PLANTS["combined"], controller="ntsmc_adrc")
    csv_path = identify.write_csv(identify.series_data(ts), tmp_path / "run.csv")
    js, plant_file = tmp_path / "fit.json", tmp_path / "plant.yaml"
    args = ["identify", str(csv_path), "--json", str(js), "--write-plant", str(plant_file)]
    assert bag_main(args) == 0
    direct = identify.identify(identify.series_data(ts), scenario)
    doc = json.loads(js.read_text())
    assert [p["value"] for p in doc["parameters"]] == pytest.approx(
        [e.value for e in direct.estimates], rel=1e-6
    )  # the CSV's period is its times' median step: 1e-18 s off, 1e-8 in the fit
    loaded = load_scenario("no_load_step", plant_file=plant_file).plant
    for p in IDENTIFIABLE:
        assert getattr(loaded, p) == pytest.approx(getattr(true, p), rel=0.05)
    assert loaded.leakage_m5_per_n_s == NOMINAL.leakage_m5_per_n_s
    assert loaded.spring_stiffness_n_per_m == 0.0  # the scenario's own override on top


def _csv(tmp_path, text):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    return str(path)


@pytest.mark.parametrize(
    "text, message",
    [
        (
            "time_s,position_m\n0,0\n0.001,0\n",
            "missing column(s) command; found time_s, position_m",
        ),
        ("time_s,command,position_m\n0,0,0\n0.001,nan,0\n", "command is not finite at 1 samples"),
        ("time_s,command,position_m\n0,0,0\n0.001,x,0\n", "bad.csv:3: command is not a number"),
        ("time_s,command,position_m\n0,0,0\n0.001,0,0\n0.003,0,0\n", "not evenly spaced"),
        ("time_s,command,position_m\n0,0,0\n0.001,0,0\n", "need at least 4 segments"),
    ],
)
def test_bad_data_exit_2_naming_what_is_missing(tmp_path, capsys, text, message):
    assert bag_main(["identify", _csv(tmp_path, text)]) == 2
    assert message in capsys.readouterr().err


def test_a_run_without_excitation_is_refused(scenario, tmp_path, capsys):
    quiet = load_scenario("no_load_step")
    ts = simulate(quiet, "pid_ff", duration_s=8.0)[0]
    path = identify.write_csv(identify.series_data(ts), tmp_path / "quiet.csv")
    assert bag_main(["identify", str(path), "--scenario", "no_load_step"]) == 2
    assert "has no excitation lines" in capsys.readouterr().err
    silent = dataclasses.replace(identify.series_data(ts), command=np.zeros(ts.t.size))
    with pytest.raises(identify.IdentificationError, match="no excitation at the lines"):
        identify.identify(silent, scenario)
