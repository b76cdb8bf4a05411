"""Tuning procedure (rollservo_sim.tuning): search, constraints, objective, config writing."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from rollservo_controller.controllers import CONTROLLERS, ControllerConfig
from rollservo_core.config import read_params_file
from rollservo_core.errors import ParameterError
from rollservo_sim.scenario import load_scenario
from rollservo_core.timeseries import TimeSeries
from rollservo_sim.tuning import (
    TUNABLE,
    Evaluation,
    Objective,
    TunableParameter,
    minimise,
    tune,
    update_params_text,
)


def _quadratic(optimum: float):
    calls = []

    def evaluate(x: np.ndarray) -> Evaluation:
        calls.append(float(x[0]))
        return Evaluation({"u": float(x[0])}, (float(x[0]) - optimum) ** 2, True)

    return evaluate, calls


def test_search_finds_the_minimum_of_a_one_dimensional_function():
    evaluate, calls = _quadratic(0.37)
    best = minimise(evaluate, 1, seed=1, n_init=4, max_evaluations=40).best
    assert best.values["u"] == pytest.approx(0.37, abs=0.02)
    assert all(0.0 <= c <= 1.0 for c in calls)


def test_search_never_prefers_an_infeasible_point():
    """Cost falls towards u = 1, but only u <= 0.3 is feasible: the best is at the edge."""

    def evaluate(x: np.ndarray) -> Evaluation:
        u = float(x[0])
        return Evaluation({"u": u}, 1.0 - u, u <= 0.3)

    best = minimise(evaluate, 1, seed=0, n_init=5, max_evaluations=30).best
    assert best.feasible and 0.25 <= best.values["u"] <= 0.3


def test_search_is_seeded_and_keeps_to_its_budget():
    runs = []
    for _ in range(2):
        evaluate, calls = _quadratic(0.8)
        minimise(evaluate, 1, seed=4, n_init=3, max_evaluations=7)
        runs.append(calls)
    assert runs[0] == runs[1] and len(runs[0]) == 7


def test_log_parameter_maps_the_unit_interval_geometrically():
    p = TunableParameter("pid_ff", "bandwidth_rad_s", 10.0, 1000.0)
    assert p.value(0.5) == pytest.approx(100.0)
    assert p.unit(p.value(0.3)) == pytest.approx(0.3)
    assert p.value(2.0) == pytest.approx(1000.0)  # clipped to the bounds


@pytest.mark.parametrize("low, high", [(0.0, 1.0), (5.0, 5.0), (10.0, 1.0), (1.0, math.inf)])
def test_bad_parameter_bounds_are_rejected(low, high):
    with pytest.raises(ParameterError, match="bounds"):
        TunableParameter("pid_ff", "bandwidth_rad_s", low, high)


@pytest.mark.parametrize(
    "err, tv, feasible, expected",
    [
        (0.01, 10.0, True, 0.011),
        (0.01, 10.0, False, 10.01),
        (math.inf, 1.0, False, math.inf),
        (0.01, math.nan, True, math.inf),
    ],
)
def test_objective_adds_the_weighted_tv_and_penalises_infeasible(err, tv, feasible, expected):
    assert Objective(tv_weight_s=1e-4).cost(err, tv, feasible) == pytest.approx(expected)


def test_objective_marks_a_saturating_rig_infeasible():
    t = np.arange(0.0, 2.0, 1e-3)
    u = np.where(t > 1.5, 1.0, 0.0)  # saturated on 25 % of the samples after 1 s
    _, _, ok = Objective().rig_terms(t, 1e-6 * np.ones_like(t), u, 1e-3, 1.0, 1e-3)
    assert not ok


def test_every_controller_has_tunable_gains_that_exist_in_the_config():
    config = ControllerConfig()
    assert set(CONTROLLERS) <= set(TUNABLE)
    for params in TUNABLE.values():
        assert 1 <= len(params) <= 3
        for p in params:
            assert hasattr(getattr(config, p.section), p.key), p.name


def test_tune_finds_the_gain_that_minimises_a_synthetic_error():
    """Fake plant: max error = (1 + ln(bw / 150)^2) um; the search must land near 150."""

    def fake_simulate(scenario, controller, *, duration_s=None, plants=None):
        bw = scenario.controllers.pid_ff.bandwidth_rad_s
        t = np.arange(0.0, 2.0, 1e-3)
        e = 1e-6 * (1.0 + math.log(bw / 150.0) ** 2) * np.sin(20.0 * t)
        return [
            TimeSeries(t, {"x_d": np.zeros_like(t), "x": e, "u": np.zeros_like(t)}) for _ in plants
        ]

    scenario = dataclasses.replace(
        load_scenario("no_load_sine"),
        run=dataclasses.replace(load_scenario("no_load_sine").run, settle_time_s=0.5),
    )
    result = tune(
        "pid_ff", [scenario], seed=0, n_init=4, max_evaluations=25, simulate_fn=fake_simulate
    )
    assert result.improved
    assert result.tuned_values["pid_ff.bandwidth_rad_s"] == pytest.approx(150.0, rel=0.1)


TEXT = """/**:
  ros__parameters:
    controllers:
      pid_ff:                   # industrial baseline
        bandwidth_rad_s: 100.0  # loop crossover
        feedforward: true
      ladrc:
        order: 1
"""


def test_writing_tuned_values_keeps_comments_and_adds_missing_keys(tmp_path):
    new = update_params_text(
        TEXT, {"pid_ff.bandwidth_rad_s": 123.456, "ladrc.bandwidth_rad_s": 80.0}
    )
    assert "        bandwidth_rad_s: 123.5  # loop crossover\n" in new
    assert "# industrial baseline" in new and "feedforward: true" in new
    path = tmp_path / "c.yaml"
    path.write_text(new)
    values = read_params_file(path)["controllers"]
    assert values["pid_ff"]["bandwidth_rad_s"] == 123.5
    assert values["ladrc"] == {"bandwidth_rad_s": 80.0, "order": 1}


def test_writing_into_a_missing_section_is_an_error():
    with pytest.raises(ParameterError, match="ntsmc"):
        update_params_text(TEXT, {"ntsmc.bandwidth_rad_s": 1.0})


def test_latin_hypercube_puts_one_point_in_every_stratum_of_every_dimension():
    from rollservo_sim.tuning import latin_hypercube

    points = latin_hypercube(7, 3, np.random.default_rng(5))
    assert points.shape == (7, 3)
    for column in points.T:
        assert sorted(np.floor(column * 7).astype(int)) == list(range(7))
    assert np.array_equal(points, latin_hypercube(7, 3, np.random.default_rng(5)))


def test_writing_a_tuned_value_into_the_shipped_gains_changes_only_its_line():
    from rollservo_core.config import CONFIG_DIR

    text = (CONFIG_DIR / "controllers.yaml").read_text()
    new = update_params_text(text, {"pid_ff.bandwidth_rad_s": 2.345e-5})
    changed = [(a, b) for a, b in zip(text.splitlines(), new.splitlines()) if a != b]
    assert len(new.splitlines()) == len(text.splitlines()) and len(changed) == 1, changed
    assert changed[0][1].split("#")[0].split(":")[1].strip() == "2.345e-05"
