"""Model-assisted ZOH ESO and discrete NTSMC law (rollservo_controller.model_eso,
rollservo_controller.discrete_ntsmc, rollservo_controller.analysis).

Closed-loop tests run ``ntsmc_adrc`` through `rollservo_sim.simulator.simulate` (the loop
of `rollservo_sim.loop`: physical plant eq. 1-4, RK4, 10 sub-steps, 1 ms control period,
the shipped scenarios' one period of command delay and their sensor) with the tuned gains
of config/controllers.yaml; the controller only sees the measured position.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from rollservo_controller.discrete_ntsmc import (
    DiscreteNtsmcLaw,
    DiscreteNtsmcParams,
    surface_coefficients,
)
from rollservo_controller.model_eso import ModelAssistedESO, ModelEsoParams
from rollservo_controller.ntsmc_adrc import ModelAssistedNtsmcAdrc, ModelNtsmcAdrcConfig
from rollservo_core.discrete import acker, expm, zoh_discretise
from rollservo_controller.analysis import closed_loop_matrix, spectral_radius
from rollservo_sim.metrics import compute_metrics
from rollservo_sim.scenario import load_scenario
from rollservo_sim.simulator import simulate
from rollservo_core.errors import ParameterError
from rollservo_plant.loading import LoadParams
from rollservo_plant.model import ServoCylinder
from rollservo_plant.params import PlantParams

T = 1.0e-3
NO_LOAD = PlantParams(spring_stiffness_n_per_m=0.0)


def _closed_loop(name, duration_s, *, plants=None, **parts):
    """ntsmc_adrc on the shipped scenario `name` for `duration_s` via `simulate`; each
    keyword in `parts` (run, reference, load, sensor) maps to the fields replaced in that
    part of the scenario. One `TimeSeries` per rig in `plants` (default the nominal one)."""
    sc = load_scenario(name)
    sc = dataclasses.replace(
        sc,
        **{key: dataclasses.replace(getattr(sc, key), **fields) for key, fields in parts.items()},
    )
    return simulate(sc, "ntsmc_adrc", duration_s=duration_s, plants=plants)


def test_expm_matches_closed_form():
    a = np.array([[0.0, 1.0], [-4.0, 0.0]])  # harmonic oscillator, w = 2
    e = expm(a * 0.7)
    c, s = math.cos(1.4), math.sin(1.4)
    np.testing.assert_allclose(e, [[c, s / 2.0], [-2.0 * s, c]], rtol=1e-12, atol=1e-12)
    # large norm (scaling and squaring) on a nilpotent chain: exp = I + A + A^2/2
    n = np.diag([1.0e3, 1.0e3], k=1)
    np.testing.assert_allclose(expm(n), np.eye(3) + n + n @ n / 2.0, rtol=1e-12)


def test_zoh_of_triple_integrator_is_exact():
    a = np.diag([1.0, 1.0], k=1)
    ad, bd = zoh_discretise(a, np.array([0.0, 0.0, 1.0]), T)
    np.testing.assert_allclose(ad, [[1, T, T * T / 2], [0, 1, T], [0, 0, 1]], rtol=1e-12)
    np.testing.assert_allclose(bd, [T**3 / 6, T * T / 2, T], rtol=1e-12)


def test_acker_places_observer_poles():
    rng = np.random.default_rng(1)
    a = rng.normal(size=(4, 4))
    c = np.array([1.0, 0.0, 0.0, 0.0])
    poles = np.array([0.1, 0.2, 0.3 + 0.1j, 0.3 - 0.1j])
    gain = acker(a, c, poles)
    got = np.sort_complex(np.linalg.eigvals(a - np.outer(gain, c)))
    np.testing.assert_allclose(got, np.sort_complex(poles), atol=1e-8)


@pytest.mark.parametrize("current", [True, False])
def test_observer_error_poles_at_exp_minus_wo_t(current):
    params = ModelEsoParams(current_estimator=current, gain_design="pole_placement")
    eso = ModelAssistedESO(params, PlantParams(), T)
    # a quadruple pole splits by ~ eps^(1/4) under rounding; 1e-3 is far below any effect
    np.testing.assert_allclose(
        np.abs(eso.error_poles()), math.exp(-params.bandwidth_rad_s * T), atol=1e-3
    )


def test_observer_converges_to_states_and_disturbance_of_known_plant():
    """Eq. 5 plant driven open loop, F_d = 75 kN cos t (d = 50 sin t), wrong initial z1.

    z4 estimates the residual of the jerk not explained by the nominal a1..a3, b0 model:
    the disturbance d plus the valve-gain change (b(p_l) - b0) u of eq. 1.
    """
    plant = ServoCylinder(
        NO_LOAD, LoadParams(disturbance_amplitude_n=75e3), variant="third_order", substeps=10
    )
    eso = ModelAssistedESO(ModelEsoParams(), NO_LOAD, T)
    a1, a2, a3 = NO_LOAD.third_order_coefficients()
    b0 = NO_LOAD.input_gain_m_per_s3
    eso.reset(0.5e-3)
    u_prev = 0.0
    errs = []
    for k in range(1500):
        eso.step(plant.position_m, u_prev)
        tr = plant.truth()
        residual = (
            tr.jerk_m_s3[0]
            - a1 * tr.position_m[0]
            - a2 * tr.velocity_m_s[0]
            - a3 * tr.acceleration_m_s2[0]
            - b0 * u_prev
        )
        if k * T >= 0.5:
            errs.append(
                [
                    eso.z[0, 1] - tr.velocity_m_s[0],
                    eso.z[0, 2] - tr.acceleration_m_s2[0],
                    eso.z[0, 3] - residual,
                ]
            )
        u_prev = 0.02 * math.sin(3.0 * k * T)
        plant.step(u_prev, T)
    errs = np.abs(np.array(errs)).max(axis=0)
    # amplitudes: velocity ~5e-4 m/s, acceleration ~4e-4 m/s^2, residual ~60 m/s^3
    assert errs[0] < 1e-6
    assert errs[1] < 1e-4
    assert errs[2] < 1.0


def test_observer_and_controller_stay_finite_for_random_inputs():
    rng = np.random.default_rng(7)
    n = 16
    ctl = ModelAssistedNtsmcAdrc(ModelNtsmcAdrcConfig(), PlantParams(), T, n)
    bad = np.array([np.nan, np.inf, -np.inf, 1e300, -1e300, 0.0])
    for _ in range(500):
        y = rng.normal(scale=10.0 ** rng.uniform(-6, 1), size=n)
        y[rng.integers(0, n, 3)] = rng.choice(bad, 3)
        x_d = rng.normal(scale=1e-3, size=n)
        x_d[rng.integers(0, n)] = np.nan
        u = ctl.step(y, x_d)
        assert np.all(np.isfinite(u)) and np.all(np.abs(u) <= 1.0)
        assert np.all(np.isfinite(ctl.estimate))
    eso = ModelAssistedESO(ModelEsoParams(), PlantParams(), T, n)
    for _ in range(500):
        z = eso.step(rng.choice(bad, n) * rng.random(n), rng.choice(bad, n))
        assert np.all(np.isfinite(z))


def test_reaching_gain_beyond_one_period_is_rejected():
    eso = ModelAssistedESO(ModelEsoParams(), PlantParams(), T)
    with pytest.raises(ParameterError):
        DiscreteNtsmcLaw(DiscreteNtsmcParams(reaching_gain_1_s=1500.0), eso.ad, eso.bd, T)


def test_no_load_sine_tracks_to_a_few_nanometres():
    """no_load_sine: 1 mm sine, k = 0, F_d = 75 kN cos t: max |x_d - x| after 2 s measured
    5.76 nm (0.00058 %); bound 1.2x that."""
    m = compute_metrics(_closed_loop("no_load_sine", 8.0)[0])
    assert m["finite"]
    assert m["max_abs_error_after_settle_m"] <= 1.2 * 5.76e-9


def test_loaded_sine_with_noise_meets_the_2_percent_target():
    """load_noise: 0.5 mm sine, k = 2.5e9, F_L = 2 MN, F_d = 11.94 kN cos 2 pi t, 1 um
    noise drawn with seed 3 instead of the scenario's 1: max |x_d - x| after 2 s within the
    accuracy target on load_noise (docs/control/paper.md "Honest result"), 2 % of 0.5 mm.
    Measured 1.03 um (0.21 %); tests/test_guarded_figures.py bounds the scenario's own figure."""
    m = compute_metrics(_closed_loop("load_noise", 8.0, run={"seed": 3})[0])
    assert m["finite"]
    assert m["max_abs_error_after_settle_m"] <= 0.02 * 0.5e-3


def test_step_settles_within_100_ms_without_overshoot():
    """no_load_step (F_d = 75 kN cos t) with the 1 mm step at t = 0 from rest at 0, against
    the accuracy targets (docs/control/paper.md "Honest result"): inside the 2 % band from
    100 ms on (measured 59 ms) and peak <= 1.05 mm (measured 1.0000004 mm).
    (compute_metrics takes the start of a step from x_d[0], already 1 mm at t = 0, hence
    computed here.)"""
    ts = _closed_loop(
        "no_load_step", 0.3, reference={"offset_m": 0.0, "amplitude_m": 1e-3, "step_time_s": 0.0}
    )[0]
    x = ts["x"]
    assert x[0] == 0.0 and np.all(ts["x_d"] == 1e-3)
    outside = np.nonzero(np.abs(x - 1e-3) > 0.02e-3)[0]
    assert outside.size and outside[-1] + 1 < x.size  # left the start, settled in the run
    assert ts.t[outside[-1] + 1] <= 0.1
    assert x.max() <= 1.05e-3


def test_no_load_sine_robust_to_plant_parameter_errors():
    """Observer and law use the nominal no_load_sine plant; the rigs have m, beta_e +/-30 %,
    p_s +/-10 %: max |x_d - x| after 2 s measured 1.86 nm (m + 30 %) and 9.12 nm (m - 30 %);
    bound 1.2x the worst."""
    nominal = load_scenario("no_load_sine").plant
    changes = [
        dict(mass_kg=1950.0, bulk_modulus_pa=4.9e8, supply_pressure_pa=3.42e7),
        dict(mass_kg=1050.0, bulk_modulus_pa=9.1e8, supply_pressure_pa=4.18e7),
        dict(mass_kg=1950.0, bulk_modulus_pa=9.1e8, supply_pressure_pa=3.42e7),
        dict(mass_kg=1050.0, bulk_modulus_pa=4.9e8, supply_pressure_pa=4.18e7),
    ]
    rigs = [dataclasses.replace(nominal, **c) for c in changes]
    runs = _closed_loop("no_load_sine", 8.0, plants=rigs)
    assert len(runs) == len(rigs)
    for ts in runs:
        m = compute_metrics(ts)
        assert m["finite"]
        assert m["max_abs_error_after_settle_m"] <= 1.2 * 9.12e-9


# ----------------------------------------------------------------------------------------
# Servo-valve dynamics and sensor delay (valve-aware observer and law)
# ----------------------------------------------------------------------------------------

VALVE = PlantParams(valve_natural_frequency_rad_s=628.3, valve_damping=0.7)
VALVE_NO_LOAD = dataclasses.replace(VALVE, spring_stiffness_n_per_m=0.0)


VALVE_LAW = DiscreteNtsmcParams(bandwidth_rad_s=2800.0, reaching_gain_1_s=700.0)
"""The law's gains of this analysis: stiffer than the shipped ones (3556 rad/s, K 96.96 /s),
under which the ideal-valve law is stable on the valve plant too (spectral radius 0.94)."""


def _valve_ctl(nominal, **eso):
    return ModelAssistedNtsmcAdrc(
        ModelNtsmcAdrcConfig(eso=ModelEsoParams(**eso), law=VALVE_LAW), nominal, T
    )


def test_valve_model_adds_valve_and_delay_states_with_designed_error_poles():
    ideal = ModelAssistedESO(ModelEsoParams(), PlantParams(), T)
    assert ideal.layout.size == 4  # ideal valve: the original fourth-order observer
    eso = ModelAssistedESO(
        ModelEsoParams(sensor_delay_samples=2, gain_design="pole_placement"), VALVE, T
    )
    assert eso.layout.size == 8 and eso.layout.measured == 7 and eso.z.shape == (1, 4)
    got = np.sort(np.abs(eso.error_poles()))
    want = np.sort(np.abs(np.r_[eso._design_poles(), 0.0]))
    # six coincident poles at exp(-w_o T) split by ~eps^(1/6) under rounding
    np.testing.assert_allclose(got, want, atol=5e-3)
    forced = ModelAssistedESO(ModelEsoParams(valve_model="ideal"), VALVE, T)
    assert forced.layout.size == 4


def test_n_state_surface_places_the_u_to_s_zeros():
    eso = ModelAssistedESO(ModelEsoParams(), VALVE, T)
    ph = eso.layout.physical
    a, b = eso.ad[np.ix_(ph, ph)], eso.bd[ph]
    zeros = [0.3 + 0.2j, 0.3 - 0.2j, 0.5 + 0.1j, 0.5 - 0.1j]
    c = surface_coefficients(a, b, zeros, scale=eso.layout.scale(T)[ph])
    assert c[2] == 1.0
    # the zeros of c (zI - A)^-1 b are the eigenvalues of the sliding dynamics
    # (I - b c / (c b)) A restricted to c x = 0: all but one eigenvalue (0) are the zeros
    proj = (np.eye(5) - np.outer(b, c) / (c @ b)) @ a
    eig = np.linalg.eigvals(proj)
    eig = eig[np.argsort(np.abs(eig))][1:]
    np.testing.assert_allclose(np.sort_complex(eig), np.sort_complex(np.array(zeros)), atol=1e-6)


@pytest.mark.parametrize(
    "nominal, true_base, factors",
    [
        (VALVE, VALVE, (0.7, 0.76, 1.0, 1.19, 1.3)),  # loaded, b(p_l)/b0 of u > 0 / u < 0
        (VALVE_NO_LOAD, VALVE_NO_LOAD, (0.9, 1.0, 1.1)),  # no load (supply pressure +/-10 %)
        (VALVE_NO_LOAD, VALVE, (0.76, 1.19)),  # strip entry: model unloaded
    ],
)
def test_valve_aware_loop_is_stable_for_valve_and_gain_errors(nominal, true_base, factors):
    """Linear closed loop (ZOH plant + valve + 0/1-sample delay + observer + law): the
    plant's valve at 0.7 / 1 / 1.3 times the nominal natural frequency, the valve gain
    b/b0 as listed. The one-period law of the ideal-valve design on the same plant is
    unstable (spectral radius 1.13 without any delay)."""
    ctl = _valve_ctl(nominal)
    worst = 0.0
    for wf in (0.7, 1.0, 1.3):
        plant = dataclasses.replace(true_base, valve_natural_frequency_rad_s=628.3 * wf)
        for delay in (0, 1):
            for bf in factors:
                m = closed_loop_matrix(ctl, plant, delay_samples=delay, gain_factor=bf)
                worst = max(worst, spectral_radius(m))
    assert worst < 0.99
    ideal_law = _valve_ctl(nominal, valve_model="ideal")
    assert spectral_radius(closed_loop_matrix(ideal_law, true_base)) > 1.0


@pytest.fixture(scope="module")
def eccentricity():
    """roll_eccentricity (100 Hz valve, 1 um quantisation, 1-sample delay), plant valve at
    0.7 / 1 / 1.3 times the nominal w_v; the controllers keep the nominal 628.3 rad/s."""
    sc = load_scenario("roll_eccentricity")
    plants = [
        dataclasses.replace(sc.plant, valve_natural_frequency_rad_s=628.3 * f)
        for f in (0.7, 1.0, 1.3)
    ]
    return {
        name: [compute_metrics(ts) for ts in simulate(sc, name, plants=plants)]
        for name in ("ntsmc_adrc", "ntsmc", "pid_ff")
    }


def test_ntsmc_adrc_holds_roll_eccentricity_with_valve_dynamics(eccentricity):
    """Bound 1.5 um: 1.5 quantisation steps, below pid_ff's 1.9 um (measured 0.74 um
    nominal, 0.92 um with the valve 30 % slow). TV <= 20/s: measured 4.6/s (9.6/s with the
    slow valve); the ideal-valve law limit-cycled here at 1250/s."""
    for m in eccentricity["ntsmc_adrc"]:
        assert m["finite"]
        assert m["max_abs_error_after_settle_m"] <= 1.5e-6
        assert m["control_tv_per_s"] <= 20.0
    for m, pid in zip(eccentricity["ntsmc_adrc"], eccentricity["pid_ff"]):
        assert m["max_abs_error_after_settle_m"] < pid["max_abs_error_after_settle_m"]


def test_ntsmc_holds_roll_eccentricity_with_valve_dynamics(eccentricity):
    """Same observer and law without -z4, switching M = 1000 m/s^3: measured 1.0-1.25 um,
    TV about 50/s (sgn-like switching); bounds 2 um and 100/s."""
    for m in eccentricity["ntsmc"]:
        assert m["finite"]
        assert m["max_abs_error_after_settle_m"] <= 2.0e-6
        assert m["control_tv_per_s"] <= 100.0


def test_ntsmc_adrc_strip_entry_recovers_and_stays_quiet():
    """Load step 0 -> 2 MN and k 0 -> 2.5e9 at 1 s with every realism option on. The
    first-millisecond deflection (204 um) is the same for every controller; from 2 s on
    |e| <= 1.5 um (measured 0.55 um) and control TV <= 20/s (measured 3.2/s; the ideal-
    valve law limit-cycled at 157/s over the run)."""
    sc = load_scenario("strip_entry")
    ts = simulate(sc, "ntsmc_adrc")[0]
    late = ts.t >= 2.0
    e = np.abs(ts["x"] - ts["x_d"])
    assert np.all(np.isfinite(e)) and np.all(np.isfinite(ts["u"]))
    assert e[late].max() <= 1.5e-6
    u = ts["u"][late]
    assert np.abs(np.diff(u)).sum() / (u.size * T) <= 20.0
