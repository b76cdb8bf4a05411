"""Noise-aware NTSMC-ADRC: the Kalman observer (`steady_state_kalman`), the reference lead
that removes the TD-lag floor, and the figures of the comparison with the baselines
(offline, shipped scenarios and tuned gains; the bounds are the issue's, the margins are
what was measured: docs/control/paper.md "Honest result")."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from rollservo_controller.controllers import make_controller
from rollservo_controller.model_eso import ModelAssistedESO, ModelEsoParams
from rollservo_controller.td import TdParams, ThirdOrderTD
from rollservo_core.discrete import steady_state_kalman
from rollservo_plant.params import PlantParams
from rollservo_plant.sensor import SensorParams
from rollservo_sim.metrics import compute_metrics
from rollservo_sim.noise_study import run_noise_study, with_sensor_noise
from rollservo_sim.scenario import load_scenario
from rollservo_sim.simulator import simulate
from rollservo_sim.sweep import run_sweep

T = 1.0e-3
BASELINES = ("pid_ff", "ladrc")


def _metrics(scenario, controller: str) -> dict:
    return compute_metrics(simulate(scenario, controller)[0])


def _error(scenario, controller: str) -> float:
    return _metrics(scenario, controller)["max_abs_error_after_settle_m"]


def _delayed_model() -> tuple[np.ndarray, np.ndarray]:
    eso = ModelAssistedESO(ModelEsoParams(sensor_delay_samples=1), PlantParams(), T)
    scale = eso.layout.scale(T)
    c = np.zeros(eso.layout.size)
    c[eso.layout.measured] = 1.0
    return (eso.ad * scale[:, None]) / scale[None, :], c


def test_the_kalman_covariance_solves_the_filter_riccati_equation():
    a, c = _delayed_model()
    q = np.diag([0.0, 0.0, 0.0, 1e-8, 0.0])
    r = 1e-12
    p, gain = steady_state_kalman(a, c, q, r)
    pc = p @ c
    rhs = a @ p @ a.T - np.outer(a @ pc, a @ pc) / (c @ pc + r) + q
    assert np.linalg.norm(rhs - p) <= 1e-9 * np.linalg.norm(p)
    np.testing.assert_allclose(gain, pc / (c @ pc + r))
    # the current-form error dynamics (I - L C) A are stable
    assert np.max(np.abs(np.linalg.eigvals((np.eye(5) - np.outer(gain, c)) @ a))) < 1.0


def test_the_kalman_covariance_is_the_limit_of_the_riccati_recursion():
    a, c = _delayed_model()
    q = np.diag([0.0, 0.0, 0.0, 1e-6, 0.0])
    r = 1e-12
    p, _ = steady_state_kalman(a, c, q, r)
    it = np.eye(5) * 1e-6
    for _ in range(20000):
        pc = it @ c
        it = a @ it @ a.T - np.outer(a @ pc, a @ pc) / (c @ pc + r) + q
    np.testing.assert_allclose(p, it, rtol=1e-6, atol=1e-6 * np.max(np.abs(p)))


def test_a_zero_noise_variance_is_rejected():
    a, c = _delayed_model()
    with pytest.raises(ValueError, match="noise variance"):
        steady_state_kalman(a, c, np.eye(5), 0.0)


def test_the_observer_takes_the_scenario_sensor_error_a_declared_one_and_a_floor():
    sensor = SensorParams(noise_std_m=1e-6, quantisation_m=1e-6)
    assert sensor.error_std_m == pytest.approx(math.hypot(1e-6, 1e-6 / math.sqrt(12)))
    scenario_noise = make_controller(
        "ntsmc_adrc", load_scenario().controllers, T, sensor_error_std_m=sensor.error_std_m
    )
    assert scenario_noise.eso.measurement_noise_m == sensor.error_std_m
    declared = ModelAssistedESO(
        ModelEsoParams(measurement_noise_m=3e-6),
        PlantParams(),
        T,
        sensor_error_std_m=sensor.error_std_m,
    )
    assert declared.measurement_noise_m == 3e-6
    noise_free = ModelAssistedESO(ModelEsoParams(), PlantParams(), T)
    assert noise_free.measurement_noise_m == ModelEsoParams().min_measurement_noise_m


def test_a_noisier_sensor_gives_a_slower_observer():
    slowest = [
        np.max(
            np.abs(
                ModelAssistedESO(
                    ModelEsoParams(), PlantParams(), T, sensor_error_std_m=s
                ).error_poles()
            )
        )
        for s in (0.1e-6, 1e-6, 10e-6)
    ]
    assert slowest[0] < slowest[1] < slowest[2] < 1.0


def test_the_kalman_observer_beats_pole_placement_under_noise():
    scenario = load_scenario("load_noise")
    cfg = scenario.controllers
    placed = dataclasses.replace(
        scenario,
        controllers=dataclasses.replace(
            cfg, model_eso=dataclasses.replace(cfg.model_eso, gain_design="pole_placement")
        ),
    )
    kalman, pole = _metrics(scenario, "ntsmc_adrc"), _metrics(placed, "ntsmc_adrc")
    # measured 1.41 vs 4.0 um, TV 0.65 vs 51 /s
    assert kalman["max_abs_error_after_settle_m"] < 0.5 * pole["max_abs_error_after_settle_m"]
    assert kalman["control_tv_per_s"] < 0.05 * pole["control_tv_per_s"]


@pytest.mark.parametrize("h_periods, lag_periods", [(1, 1.0), (2, 3.0)])
def test_the_td_lag_is_measured_on_a_ramp(h_periods, lag_periods):
    td = ThirdOrderTD(TdParams(filter_factor_s=h_periods * T))
    assert td.lag_s(T) == pytest.approx(lag_periods * T, rel=1e-6)


def test_ntsmc_adrc_leads_its_reference_by_the_td_lag_and_the_baselines_do_not():
    cfg = load_scenario().controllers
    assert make_controller("ntsmc_adrc", cfg, T).reference_lead_s == pytest.approx(T)
    for name in BASELINES:
        assert make_controller(name, cfg, T).reference_lead_s == 0.0


def test_no_load_sine_meets_the_0_01_percent_target_without_the_td_lag_floor():
    """The accuracy target on no_load_sine (docs/control/paper.md "Honest result"): max |e|
    after settle <= 0.01 % of the amplitude, a tenth of the floor the TD's 1 ms lag leaves
    without the reference lead (0.1 %). Measured 0.00058 %; tests/test_guarded_figures.py
    bounds the figure itself."""
    scenario = load_scenario("no_load_sine")
    assert _error(scenario, "ntsmc_adrc") <= 1e-4 * scenario.reference.amplitude_m


@pytest.mark.parametrize("sigma_m", [None, 2e-6])
def test_under_noise_ntsmc_adrc_is_the_most_accurate_and_calm(sigma_m):
    scenario = load_scenario("load_noise")
    if sigma_m is not None:
        scenario = with_sensor_noise(scenario, sigma_m)
    ours = _metrics(scenario, "ntsmc_adrc")
    best = min(_error(scenario, name) for name in BASELINES)
    # measured at 1 um: 1.41 um vs 1.56 (ladrc); at 2 um: 2.25 vs 3.14 (ladrc)
    assert ours["max_abs_error_after_settle_m"] <= best
    # measured TV 0.65 vs 22 /s (1 um), 0.80 vs 23 /s (2 um)
    assert ours["control_tv_per_s"] <= _metrics(scenario, "ntsmc")["control_tv_per_s"] / 5


@pytest.mark.parametrize("scenario_name", ["roll_eccentricity", "strip_entry"])
def test_on_the_mill_disturbances_ntsmc_adrc_is_as_accurate_as_the_baselines(scenario_name):
    scenario = load_scenario(scenario_name)
    ours = _error(scenario, "ntsmc_adrc")
    for name in (*BASELINES, "ntsmc"):
        theirs = _error(scenario, name)
        # strip_entry holds still behind a 1 um quantiser: every controller sits at about
        # half a quantum (ntsmc_adrc 0.540 um, ladrc 0.531 um), docs/control/paper.md
        # "Honest result"
        slack = 1.05 if scenario_name == "strip_entry" and name == "ladrc" else 1.0
        assert ours <= slack * theirs, (name, ours, theirs)


def test_the_load_noise_sweep_finds_ntsmc_adrc_stable_in_at_least_99_percent():
    result = run_sweep(load_scenario("load_noise"), ["ntsmc_adrc"], draws=200, seed=0)
    summary = result.summary()
    assert summary["stable_fraction"] >= 0.99
    # measured p95 1.33 um (ladrc 1.48 um)
    assert summary["max_abs_error_after_settle_m_p95"] <= 1.5e-6


def test_the_noise_study_has_a_row_per_sigma_and_controller():
    study = run_noise_study(
        load_scenario("load_noise"), ["ntsmc_adrc", "ladrc"], [0.5e-6, 2e-6], draws=0
    )
    assert study.sigmas_m == [0.5e-6, 2e-6] and study.controllers == ["ntsmc_adrc", "ladrc"]
    noisy, calm = study.row(2e-6, "ladrc"), study.row(0.5e-6, "ladrc")
    assert noisy["max_abs_error_after_settle_m"] > calm["max_abs_error_after_settle_m"]
    assert noisy["control_tv_per_s"] > calm["control_tv_per_s"]


def test_the_linear_noise_response_predicts_the_simulated_valve_activity():
    from rollservo_controller.analysis import noise_response
    from rollservo_controller.reference import ReferenceParams
    from rollservo_sim.loop import ControllerLoop

    base = load_scenario("no_load_sine")  # noise only: hold still, no load disturbance
    scenario = dataclasses.replace(
        with_sensor_noise(base, 1e-6),
        reference=ReferenceParams(kind="constant"),
        load=dataclasses.replace(base.load, disturbance_amplitude_n=0.0),
    )
    ts = simulate(scenario, "ntsmc_adrc")[0]
    after = ts.t >= scenario.run.settle_time_s
    predicted = noise_response(
        ControllerLoop(scenario, "ntsmc_adrc").ctrl,
        scenario.plant,
        delay_samples=scenario.loop_delay_samples,
    )
    # measured: TV 0.618 vs 0.621 /s, position std 0.316 vs 0.323 um
    assert compute_metrics(ts)["control_tv_per_s"] == pytest.approx(
        1e-6 * predicted.control_tv_per_s, rel=0.1
    )
    assert np.std(ts["x"][after]) == pytest.approx(1e-6 * predicted.position_std, rel=0.1)
    assert np.std(ts["u"][after]) == pytest.approx(1e-6 * predicted.command_std, rel=0.1)


def test_the_noise_budget_charges_more_valve_activity_for_more_gain_and_more_noise():
    from rollservo_sim.noise_study import noise_budget

    rows = noise_budget(load_scenario("load_noise"), [0.5e-6, 2e-6], [30.0, 300.0])
    tv = {(r["sigma_m"], r["reaching_gain_1_s"]): r["control_tv_per_s"] for r in rows}
    assert tv[(0.5e-6, 30.0)] < tv[(0.5e-6, 300.0)] < tv[(2e-6, 300.0)]
    assert tv[(0.5e-6, 30.0)] < tv[(2e-6, 30.0)]
