import math
from pathlib import Path

import pytest

from rollservo_core.errors import ConfigError, ParameterError
from rollservo_sim.scenario import list_scenarios, load_scenario

BASE = """/**:
  ros__parameters:
    scenario:
      duration_s: 1.0
      reference: {kind: sine, amplitude_m: 1.0e-3}
"""


def _write(tmp_path: Path, extra: str) -> Path:
    path = tmp_path / "bad.yaml"
    path.write_text(BASE + extra, encoding="utf-8")
    return path


@pytest.mark.parametrize(
    "name",
    [
        "no_load_sine",
        "no_load_step",
        "load_noise",
        "paper_third_order",
        "roll_eccentricity",
        "strip_entry",
    ],
)
def test_shipped_scenarios_load(name):
    assert load_scenario(name).name == name


def test_every_shipped_scenario_is_listed():
    assert {"no_load_sine", "no_load_step", "load_noise"} <= set(list_scenarios())


def test_paper_values_are_in_si_units():
    plant = load_scenario("load_noise").plant
    assert plant.bulk_modulus_pa == 7.0e8 and plant.piston_area_m2 == 0.1256
    assert load_scenario("no_load_sine").plant.spring_stiffness_n_per_m == 0.0


BAD = [
    ("    plant: {mass_kg: -1500.0}\n", "plant.mass_kg", "must be >"),
    ("    plant: {mass_kg: .nan}\n", "plant.mass_kg", "finite"),
    ("    plant: {mass_kgs: 1.0}\n", "plant.mass_kgs", "unknown key"),
    ("    controllers: {ntsmc_adrc: {p: 4, q: 3}}\n", "controllers.ntsmc_adrc.p", "odd"),
    ("    controllers: {ntsmc_adrc: {p: 7, q: 3}}\n", "controllers.ntsmc_adrc.p", r"\(1, 2\)"),
    (
        "    controllers: {eso: {bandwidth_rad_s: 0.0}}\n",
        "controllers.eso.bandwidth_rad_s",
        "must be >",
    ),
    (
        "    controllers: {eso: {bandwidth_rad_s: -5.0}}\n",
        "controllers.eso.bandwidth_rad_s",
        "must be >",
    ),
    ("    controllers: {td: {form: magic}}\n", "controllers.td.form", "one of"),
    ("    controllers: {ntsmc_adrc: {p: 5.5}}\n", "controllers.ntsmc_adrc.p", "integer"),
    ("    plant: {end_stop_min_m: 0.01, end_stop_max_m: 0.0}\n", "plant.end_stop_min_m", "below"),
    ("    plant: {spool_stroke_limit_m: .nan}\n", "plant.spool_stroke_limit_m", "finite"),
]


@pytest.mark.parametrize("extra, key, reason", BAD, ids=[b[1] + ":" + b[2] for b in BAD])
def test_bad_parameter_names_the_key_and_the_file(tmp_path, extra, key, reason):
    path = _write(tmp_path, extra)
    with pytest.raises(ParameterError, match=reason) as info:
        load_scenario(path)
    assert info.value.key == key
    assert str(path) in str(info.value)


LOAD_BAD = [
    (
        "      load: {eccentricity_amplitudes_n: [1.0e5, .nan]}\n",
        "scenario.load.eccentricity_amplitudes_n[1]",
        "finite",
    ),
    (
        "      load: {eccentricity_amplitudes_n: 5.0}\n",
        "scenario.load.eccentricity_amplitudes_n",
        "list",
    ),
    (
        "      load: {eccentricity_amplitudes_n: [1.0, 2.0], eccentricity_phases_rad: [0.0]}\n",
        "scenario.load.eccentricity_phases_rad",
        "one phase per",
    ),
    ("      sensor: {delay_samples: -1}\n", "scenario.sensor.delay_samples", ">= 0"),
]


@pytest.mark.parametrize("extra, key, reason", LOAD_BAD, ids=[b[1] for b in LOAD_BAD])
def test_bad_scenario_section_names_the_key(tmp_path, extra, key, reason):
    with pytest.raises(ParameterError, match=reason) as info:
        load_scenario(_write(tmp_path, extra))
    assert info.value.key == key


def test_unknown_scenario_key_is_rejected(tmp_path):
    path = _write(tmp_path, "      durations_s: 3.0\n")
    with pytest.raises(ParameterError, match="scenario.durations_s"):
        load_scenario(path)


def test_scientific_notation_without_sign_reads_as_float(tmp_path):
    path = _write(tmp_path, "    plant: {bulk_modulus_pa: 7e8}\n")
    assert load_scenario(path).plant.bulk_modulus_pa == 7e8


def test_file_that_is_not_a_params_file_is_a_config_error(tmp_path):
    path = tmp_path / "x.yaml"
    path.write_text("- just\n- a list\n", encoding="utf-8")
    with pytest.raises(ConfigError, match=str(path)):
        load_scenario(path)


def test_unknown_scenario_name_lists_the_known_ones():
    with pytest.raises(ConfigError, match="no_load_sine"):
        load_scenario("no_such_scenario")


def test_nan_marker_for_no_load_step_is_accepted():
    assert math.isnan(load_scenario("no_load_sine").load.force_after_step_n)
