"""Linear ADRC (rollservo_controller.ladrc): gains, observer poles, tracking, bad input.

Closed-loop tests run ``ladrc`` with the parameter sets they build through
`rollservo_sim.simulator.simulate` on the shipped no_load_sine scenario (the loop of
`rollservo_sim.loop`: physical plant eq. 1-4, RK4, 10 sub-steps, 1 ms control period, one
period of command delay); the controller only sees the measured position.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from rollservo_controller.ladrc import LadrcParams, LinearAdrc, bandwidth_gains, reduced_model
from rollservo_controller.td import TdParams
from rollservo_core.errors import ParameterError
from rollservo_sim.metrics import compute_metrics
from rollservo_core.params import build
from rollservo_sim.scenario import load_scenario
from rollservo_sim.simulator import simulate
from rollservo_plant.params import PlantParams

T = 1.0e-3
NO_LOAD = PlantParams(spring_stiffness_n_per_m=0.0)
TD = TdParams(filter_factor_s=1.0e-3)


def _max_error_after(params: LadrcParams, duration_s: float = 3.0, settle_s: float = 2.0):
    """Max |x_d - x| after `settle_s` of ladrc with `params` and `TD` on no_load_sine
    (1 mm sine, k = 0, F_d = 75 kN cos t)."""
    sc = load_scenario("no_load_sine")
    sc = dataclasses.replace(
        sc,
        run=dataclasses.replace(sc.run, settle_time_s=settle_s),
        controllers=dataclasses.replace(sc.controllers, ladrc=params, td=TD),
    )
    m = compute_metrics(simulate(sc, "ladrc", duration_s=duration_s)[0])
    assert m["finite"]
    return m["max_abs_error_after_settle_m"]


@pytest.mark.parametrize(
    "order, expected",
    [
        (1, [50.0]),
        (2, [2500.0, 100.0]),
        (3, [125000.0, 7500.0, 150.0]),
    ],
)
def test_feedback_gains_are_the_binomial_coefficients_of_the_bandwidth(order, expected):
    np.testing.assert_allclose(bandwidth_gains(50.0, order), expected)


@pytest.mark.parametrize("order", [1, 2, 3])
@pytest.mark.parametrize(
    "discretisation, current", [("zoh", True), ("zoh", False), ("euler", False)]
)
def test_observer_error_poles_sit_at_the_discrete_image_of_w_o(order, discretisation, current):
    p = LadrcParams(
        order=order,
        discretisation=discretisation,
        current_estimator=current,
        observer_bandwidth_rad_s=400.0,
    )
    ctl = LinearAdrc(p, TD, PlantParams(), T)
    c = np.zeros(order + 1)
    c[0] = 1.0
    m = ctl.ad - np.outer(ctl.gain, c) @ ctl.ad if current else ctl.ad - np.outer(ctl.gain, c)
    target = math.exp(-0.4) if discretisation == "zoh" else 1.0 - 0.4
    # a repeated pole splits by ~ eps^(1/n) under rounding
    np.testing.assert_allclose(np.abs(np.linalg.eigvals(m)), target, atol=2e-3)


def test_first_order_input_gain_is_the_valve_velocity_gain():
    _, b0 = reduced_model(NO_LOAD, 1)
    k_v = NO_LOAD.flow_gain_m2_per_s * NO_LOAD.spool_max_m / NO_LOAD.piston_area_m2
    assert b0 == pytest.approx(k_v, rel=1e-3)


def test_default_tracks_the_no_load_sine_within_ten_nanometres():
    """Code defaults (100/500 rad/s): measured 0.00022 um (the one-period reference advance
    cancels the TD's 1 ms lag; 0.99 um without command delay)."""
    assert _max_error_after(LadrcParams()) <= 0.01e-6


def test_exact_leso_is_stable_where_the_euler_leso_is_not():
    """Model-free third order at w_c = 234 rad/s, w_o = 5 w_c (PAPER-NOTES' limits):
    measured 5.7 um (ZOH) and 1.1 mm, the valve saturated (Euler)."""
    base = dict(order=3, bandwidth_rad_s=234.0, observer_bandwidth_rad_s=1170.0)
    zoh = _max_error_after(LadrcParams(**base, discretisation="zoh"))
    euler = _max_error_after(LadrcParams(**base, discretisation="euler", current_estimator=False))
    assert zoh <= 0.02e-3
    assert euler >= 0.5e-3


def test_outputs_have_the_batch_shape_and_order_three_exposes_z4():
    n = 5
    third = LinearAdrc(LadrcParams(order=3, model_assisted=True), TD, PlantParams(), T, n)
    first = LinearAdrc(LadrcParams(order=1), TD, PlantParams(), T, n)
    for ctl in (third, first):
        assert ctl.step(np.zeros(n), 1e-4).shape == (n,)
        assert ctl.reference.shape == (n, 4)
    assert third.estimate.shape == (n, 4)
    assert third.known_model[:3] == pytest.approx(PlantParams().third_order_coefficients())
    assert first.estimate is None and first.observer_state.shape == (n, 2)


def test_never_returns_nan_or_leaves_the_valve_range_for_garbage_input():
    rng = np.random.default_rng(3)
    n = 16
    bad = np.array([np.nan, np.inf, -np.inf, 1e300, -1e300, 0.0])
    ctls = [LinearAdrc(LadrcParams(order=o), TD, PlantParams(), T, n) for o in (1, 2, 3)]
    for _ in range(300):
        y = rng.normal(scale=10.0 ** rng.uniform(-6, 1), size=n)
        y[rng.integers(0, n, 3)] = rng.choice(bad, 3)
        x_d = rng.normal(scale=1e-3, size=n)
        x_d[rng.integers(0, n)] = np.nan
        for ctl in ctls:
            u = ctl.step(y, x_d)
            assert np.all(np.isfinite(u)) and np.all(np.abs(u) <= 1.0)
            assert np.all(np.isfinite(ctl.observer_state))
    assert all(ctl.rejected_measurements.sum() > 0 for ctl in ctls)


@pytest.mark.parametrize(
    "values, match",
    [
        ({"order": 0}, "order"),
        ({"order": 4}, "order"),
        ({"discretisation": "tustin"}, "discretisation"),
        ({"bandwidth_rad_s": -1.0}, "bandwidth_rad_s"),
        ({"observer_bandwidth_rad_s": 0.0}, "observer_bandwidth_rad_s"),
        ({"command_limit": 1.5}, "command_limit"),
    ],
)
def test_bad_parameters_are_rejected_by_name(values, match):
    with pytest.raises(ParameterError, match=match):
        build(LadrcParams, values)


def test_euler_observer_beyond_its_stability_limit_is_rejected():
    with pytest.raises(ParameterError, match="observer_bandwidth_rad_s"):
        LinearAdrc(
            LadrcParams(discretisation="euler", observer_bandwidth_rad_s=2500.0),
            TD,
            PlantParams(),
            T,
        )
