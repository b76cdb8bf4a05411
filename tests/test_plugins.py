"""Controller plugins (`rollservo_controller.plugins`): a law from another distribution,
registered by entry point, runs through the same loop halves as the built-in controllers.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from rollservo_controller import plugins
from rollservo_controller.controllers import (
    CONTROLLERS,
    ControllerConfig,
    available_controllers,
    make_controller,
)
from rollservo_controller.errors import ControllerError
from rollservo_core.errors import ParameterError
from rollservo_sim.metrics import compute_metrics
from rollservo_sim.scenario import load_scenario
from rollservo_core import compiled_cache_dir, plugin_modules
from rollservo_sim import simulator
from rollservo_sim.simulator import simulate, simulate_halves

from plugin_helpers import FIXTURES, register, register_tuned


@pytest.fixture
def bad(monkeypatch, tmp_path):
    register(
        monkeypatch,
        tmp_path / "bad",
        {
            "raises": "plugin_fixtures:RAISES",
            "nan": "plugin_fixtures:NAN",
            "too_big": "plugin_fixtures:TOO_BIG",
            "pid_ff": "plugin_fixtures:CLASH",
            "broken": "no_such_module:PLUGIN",
            "neither": "plugin_fixtures:NEITHER",
            "no_estimate": "plugin_fixtures:NO_ESTIMATE",
            "unregistered": "plugin_fixtures:UNREGISTERED",
            "nan_row": "plugin_fixtures:NAN_ROW",
            "allocating_row": "plugin_fixtures:ALLOCATING_ROW",
        },
        paths=(FIXTURES,),
    )
    yield
    plugins.forget_installed()


def _scenario(name="no_load_sine", **run):
    s = load_scenario(name)
    return dataclasses.replace(s, run=dataclasses.replace(s.run, **run)) if run else s


def test_an_installed_plugin_is_a_controller_by_its_entry_point_name(pd):
    assert available_controllers() == (*CONTROLLERS, "pd", "pd_compiled")
    entry = plugins.installed(CONTROLLERS)[0]
    assert entry.origin == "rollservo-pd-controller 0.1.0 (pd = pd_controller:PLUGIN)"
    assert make_controller("pd", ControllerConfig(), 1e-3).name == "pd"


def test_without_plugins_only_the_built_in_controllers_are_available(monkeypatch):
    monkeypatch.setattr(plugins.metadata, "entry_points", lambda group: [])
    plugins.forget_installed()
    try:
        assert available_controllers() == CONTROLLERS
    finally:
        plugins.forget_installed()


def test_the_example_pd_law_tracks_the_sine_offline(pd):
    m = compute_metrics(simulate(_scenario(), "pd", duration_s=3.0)[0])  # settled after 2 s
    assert m["max_abs_error_after_settle_m"] < 5e-6  # of a 1 mm sine; 10 s: 0.96 um


@pytest.mark.parametrize("controller", CONTROLLERS)
def test_the_halves_in_python_equal_the_compiled_loop_to_the_bit(controller):
    # timing faults: late commands, missed samples (coast), stale periods and packets
    s = _scenario("timing_faults")
    compiled = simulate(s, controller, duration_s=0.4)[0]
    python = simulate_halves(s, controller, duration_s=0.4)[0]
    assert python.columns.keys() == compiled.columns.keys()
    for name in compiled.columns:
        assert np.array_equal(python[name], compiled[name], equal_nan=True), name
    assert python.meta == compiled.meta


def test_a_compiled_plugin_runs_in_the_compiled_loop_and_equals_its_python_law(pd, monkeypatch):
    s = _scenario("timing_faults")  # missed samples, a freeze: coast, catch-up, re-engage
    python = simulate(s, "pd", duration_s=0.4)[0]
    monkeypatch.setattr(simulator, "_run_halves", None)  # the compiled loop or nothing
    compiled = simulate(s, "pd_compiled", duration_s=0.4)[0]
    assert python.columns.keys() == compiled.columns.keys()
    for name in compiled.columns:
        assert np.array_equal(python[name], compiled[name], equal_nan=True), name


def test_a_compiled_plugin_in_the_python_halves_equals_the_compiled_loop(pd):
    s = _scenario("timing_faults")
    compiled = simulate(s, "pd_compiled", duration_s=0.4)[0]
    python = simulate_halves(s, "pd_compiled", duration_s=0.4)[0]
    for name in compiled.columns:
        assert np.array_equal(python[name], compiled[name], equal_nan=True), name


def test_a_plugin_takes_its_parameters_from_its_section_of_the_config(pd):
    config = ControllerConfig.from_mapping({"pd": {"bandwidth_rad_s": 50.0}}, source="c.yaml")
    assert config.section("pd").bandwidth_rad_s == 50.0
    assert ControllerConfig().section("pd").bandwidth_rad_s == 200.0  # packaged default
    assert make_controller("pd", config, 1e-3).laws[0].gain == 50.0 / 0.02567


def test_a_plugin_starts_at_its_packaged_params_file_and_a_users_file_overrides_it(
    monkeypatch, tmp_path
):
    register_tuned(monkeypatch, tmp_path / "site", "bandwidth_rad_s: 150.0")
    try:
        assert ControllerConfig().section("pd_tuned").bandwidth_rad_s == 150.0
        given = {"pd_tuned": {"derivative_time_s": 0.001}}
        config = ControllerConfig.from_mapping(given, source="mine.yaml")
        assert config.section("pd_tuned") == dataclasses.replace(
            ControllerConfig().section("pd_tuned"), derivative_time_s=0.001
        )  # the user's key over the packaged ones
        given = {"pd_tuned": {"bandwidth_rad_s": 90.0}}
        assert ControllerConfig.from_mapping(given).section("pd_tuned").bandwidth_rad_s == 90.0
    finally:
        plugins.forget_installed()


def test_a_bad_value_in_a_plugins_packaged_params_file_names_the_key_and_the_file(
    monkeypatch, tmp_path
):
    path = register_tuned(monkeypatch, tmp_path / "site", "bandwidth_rad_s: -5.0")
    try:
        with pytest.raises(ParameterError) as err:
            make_controller("pd_tuned", ControllerConfig(), 1e-3)
        assert "controllers.pd_tuned.bandwidth_rad_s" in str(err.value)
        assert str(path) in str(err.value)
    finally:
        plugins.forget_installed()


def test_a_bad_plugin_parameter_names_the_key_and_the_file(pd):
    with pytest.raises(ParameterError, match=r"controllers\.pd\.bandwidth_rad_s.*c\.yaml"):
        ControllerConfig.from_mapping(
            {"pd": {"bandwidth_rad_s": -1.0}}, source="c.yaml", prefix="controllers."
        )


def test_a_plugin_whose_step_raises_is_an_error_naming_it(bad):
    ctrl = make_controller("raises", ControllerConfig(), 1e-3)
    with pytest.raises(plugins.PluginError, match="'raises': step raised ZeroDivisionError"):
        ctrl.step(0.0, 1e-4)


@pytest.mark.parametrize("name, shown", [("nan", "nan"), ("too_big", "1.5")])
def test_a_plugin_command_that_is_not_finite_or_out_of_range_is_an_error(bad, name, shown):
    ctrl = make_controller(name, ControllerConfig(), 1e-3)
    with pytest.raises(plugins.PluginError, match=f"plugin '{name}': step returned {shown}"):
        ctrl.step(0.0, 1e-4)


def test_a_plugin_that_does_not_import_is_an_error_naming_it_and_its_distribution(bad):
    with pytest.raises(plugins.PluginError) as err:
        make_controller("broken", ControllerConfig(), 1e-3)
    assert str(err.value) == (
        "controller plugin 'broken' from rollservo-test-plugins 0.1.0 "
        "(broken = no_such_module:PLUGIN): does not import: "
        "ModuleNotFoundError: No module named 'no_such_module'"
    )
    assert "broken" not in available_controllers()


@pytest.mark.parametrize(
    "name, why",
    [
        ("no_estimate", "its kernel needs a field 'estimate': a 2-D float64 array"),
        ("unregistered", "its kernel type Unregistered has no row function"),
    ],
)
def test_a_compiled_plugin_with_a_bad_kernel_is_an_error_naming_it(bad, name, why):
    with pytest.raises(plugins.PluginError, match=f"controller plugin '{name}': {why}"):
        make_controller(name, ControllerConfig(), 1e-3)


def test_a_compiled_plugin_row_giving_a_bad_command_is_an_error_naming_it(bad):
    with pytest.raises(plugins.PluginError, match="'nan_row': step returned nan"):
        make_controller("nan_row", ControllerConfig(), 1e-3).step(0.0, 1e-4)
    with pytest.raises(
        plugins.PluginError, match=r"'nan_row': its row gave nan \(rig 0, sample 0\)"
    ):
        simulate(_scenario(), "nan_row", duration_s=0.01)


def test_a_compiled_plugin_row_that_allocates_is_an_error_naming_it_offline(bad):
    assert make_controller("allocating_row", ControllerConfig(), 1e-3).step(0.0, 1e-4) == 0.0
    with pytest.raises(
        plugins.PluginError,
        match=r"'allocating_row': its row does not compile in the offline loop, which runs "
        r"without reference counts: a row may not allocate an array \(np.zeros, np.empty, ...\); "
        r"numba: Only accept returning of array passed into the function as argument",
    ):
        simulate(_scenario(), "allocating_row", duration_s=0.01)


def test_a_plugin_with_neither_a_law_nor_a_kernel_is_refused(bad):
    refused = {p.name: p.error for p in plugins.installed(CONTROLLERS)}["neither"]
    assert refused == "its ControllerPlugin has neither make nor kernel"


def test_the_compiled_cache_is_keyed_by_a_compiled_plugins_source_too(monkeypatch, tmp_path):
    code = {"my_row": "import numba\nX = 1\n", "my_law": "X = 1\n"}
    entry_points = {"row": "my_row:PLUGIN", "law": "my_law:PLUGIN"}
    site = register(monkeypatch, tmp_path / "site", entry_points, code=code)
    before = compiled_cache_dir()
    assert {"my_row", "my_law"} <= set(plugin_modules())
    (site / "my_law.py").write_text("X = 2\n")  # a law in plain Python: not compiled
    assert compiled_cache_dir() == before
    (site / "my_row.py").write_text("import numba\nX = 2\n")  # a researcher edits a row
    assert compiled_cache_dir() != before
    plugins.forget_installed()


def test_a_plugin_named_like_a_built_in_controller_is_refused(bad):
    refused = {p.name: p.error for p in plugins.installed(CONTROLLERS)}["pid_ff"]
    assert refused.startswith("refused: the name of a built-in controller")
    assert make_controller("pid_ff", ControllerConfig(), 1e-3).name == "pid_ff"  # ours


def test_a_non_finite_measurement_is_rejected_and_the_law_coasts(pd):
    ctrl = make_controller("pd", ControllerConfig(), 1e-3)
    ctrl.reset(0.0)
    u = ctrl.step(0.0, 1e-5)
    assert ctrl.step(math.nan, 2e-5)[0] == u[0]  # held
    assert ctrl.rejected_measurements[0] == 1


def test_an_unknown_controller_lists_the_plugins_too(pd):
    with pytest.raises(ControllerError, match="choose one of ntsmc_adrc, .*, ladrc, pd"):
        make_controller("nope", ControllerConfig(), 1e-3)


def test_rollservo_tune_searches_a_plugins_tunable_parameters(pd, capsys):
    from rollservo_sim.tune_cli import main

    args = ["--controller", "pd", "--max-evals", "2", "--n-init", "1", "--dry-run"]
    assert main([*args, "--no-evaluate"]) == 0
    out = capsys.readouterr().out
    assert "== pd: pd.bandwidth_rad_s in [20.0, 2000.0]" in out
    assert "pd.bandwidth_rad_s=200.0" in out  # the packaged default, evaluated first
