import dataclasses

import numpy as np
import pytest

from rollservo_plant.errors import PlantError
from rollservo_plant.loading import LoadParams, paper_jerk_to_force_amplitude
from rollservo_plant.model import ServoCylinder
from rollservo_plant.params import PlantParams
from rollservo_plant.sensor import PositionSensor, SensorParams

NO_LOAD = dataclasses.replace(PlantParams(), spring_stiffness_n_per_m=0.0)


def test_constant_command_gives_the_valve_flow_velocity():
    plant = ServoCylinder(NO_LOAD, LoadParams())
    for _ in range(200):
        plant.step(0.01, 1e-3)
    p = NO_LOAD
    expected = p.flow_gain_m2_per_s * 0.01 * p.spool_max_m / p.piston_area_m2  # Q = A_p v
    assert plant.truth().velocity_m_s[0] == pytest.approx(expected, rel=1e-3)


def test_loaded_run_starts_in_force_equilibrium():
    plant = ServoCylinder(PlantParams(), LoadParams(force_n=2e6))
    assert plant.state[2, 0] == pytest.approx(2e6 / 0.1256)
    for _ in range(100):
        plant.step(0.0, 1e-3)
    assert abs(plant.position_m[0]) < 1e-8  # only leakage moves it


def test_third_order_variant_matches_the_physical_model():
    load = LoadParams(disturbance_amplitude_n=75e3)
    a = ServoCylinder(NO_LOAD, load, variant="physical")
    b = ServoCylinder(NO_LOAD, load, variant="third_order")
    for k in range(2000):
        u = 0.05 * np.sin(5e-3 * k)
        a.step(u, 1e-3)
        b.step(u, 1e-3)
    assert a.position_m[0] == pytest.approx(b.position_m[0], rel=1e-6, abs=1e-12)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf, 1.5, -1.01])
def test_bad_commands_are_rejected_counted_and_not_integrated(bad):
    plant = ServoCylinder(NO_LOAD, LoadParams())
    plant.step(0.02, 1e-3)
    plant.step(bad, 1e-3)
    assert plant.rejected_commands[0] == 1
    assert plant.command[0] == 0.02
    assert np.isfinite(plant.state).all()


def test_load_pressure_never_leaves_the_supply_range():
    plant = ServoCylinder(PlantParams(), LoadParams(force_n=2e6))
    for _ in range(500):
        plant.step(1.0, 1e-3)
    assert abs(plant.state[2, 0]) <= PlantParams().supply_pressure_pa


def test_batch_rigs_follow_their_own_parameters():
    heavy = dataclasses.replace(NO_LOAD, mass_kg=3000.0)
    plant = ServoCylinder([NO_LOAD, heavy], LoadParams(disturbance_amplitude_n=75e3))
    single = ServoCylinder(heavy, LoadParams(disturbance_amplitude_n=75e3))
    for _ in range(300):
        plant.step(np.array([0.01, 0.01]), 1e-3)
        single.step(0.01, 1e-3)
    assert plant.position_m[1] == single.position_m[0]


def test_third_order_variant_refuses_load_steps():
    with pytest.raises(PlantError, match="third_order"):
        ServoCylinder(
            NO_LOAD, LoadParams(force_after_step_n=1e6, step_time_s=1.0), variant="third_order"
        )


def test_same_seed_gives_bit_identical_measurements():
    x = np.zeros(3)
    a = PositionSensor(SensorParams(noise_std_m=1e-6, quantisation_m=1e-7), seed=3)
    b = PositionSensor(SensorParams(noise_std_m=1e-6, quantisation_m=1e-7), seed=3)
    assert np.array_equal([a.measure(x) for _ in range(5)], [b.measure(x) for _ in range(5)])


def test_paper_disturbance_maps_to_75_kN_for_no_load():
    assert paper_jerk_to_force_amplitude(50.0, 1.0, 1500.0) == pytest.approx(75e3)


def _run(params, load=LoadParams(), command=0.01, periods=200):
    plant = ServoCylinder(params, load)
    for _ in range(periods):
        plant.step(command, 1e-3)
    return plant


def test_servo_valve_dynamics_delay_the_spool():
    ideal = ServoCylinder(NO_LOAD, LoadParams())
    slow = ServoCylinder(
        dataclasses.replace(NO_LOAD, valve_natural_frequency_rad_s=300.0), LoadParams()
    )
    ideal.step(0.5, 1e-3)
    slow.step(0.5, 1e-3)
    assert ideal.truth().spool_m[0] == pytest.approx(0.5e-3)
    assert 0.0 < slow.truth().spool_m[0] < 0.1e-3
    assert _run(
        dataclasses.replace(NO_LOAD, valve_natural_frequency_rad_s=300.0), command=0.5
    ).truth().spool_m[0] == pytest.approx(0.5e-3, rel=1e-3)


def test_spool_stroke_limit_caps_the_flow():
    limited = _run(
        dataclasses.replace(
            NO_LOAD, valve_natural_frequency_rad_s=2000.0, spool_stroke_limit_m=0.2e-3
        ),
        command=1.0,
        periods=50,
    )
    assert limited.truth().spool_m[0] == pytest.approx(0.2e-3)
    free_speed = NO_LOAD.flow_gain_m2_per_s * 0.2e-3 / NO_LOAD.piston_area_m2
    assert limited.truth().velocity_m_s[0] == pytest.approx(free_speed, rel=1e-2)


def test_null_leakage_bleeds_the_load_pressure_at_null():
    load = LoadParams(force_n=2e6)
    tight = _run(PlantParams(), load, command=0.0, periods=500)
    leaky = _run(
        dataclasses.replace(PlantParams(), valve_null_leakage_m5_per_n_s=1.5e-12),
        load,
        command=0.0,
        periods=500,
    )
    assert leaky.position_m[0] < tight.position_m[0] - 1e-6  # the load pushes it back


def test_end_stop_holds_the_piston():
    stopped = _run(dataclasses.replace(NO_LOAD, end_stop_max_m=1e-3), command=0.5, periods=300)
    assert stopped.position_m[0] == pytest.approx(1e-3)
    assert stopped.truth().velocity_m_s[0] == 0.0


def test_roll_eccentricity_harmonics_add_to_the_disturbance_force():
    load = LoadParams(eccentricity_frequency_hz=2.0, eccentricity_amplitudes_n=(1e5, 3e4))
    plant = ServoCylinder(PlantParams(), load)
    t = 0.1
    expected = 1e5 * np.cos(2 * np.pi * 2 * t) + 3e4 * np.cos(2 * np.pi * 4 * t)
    assert plant.schedule.disturbance_force(t) == pytest.approx(expected)


def test_sensor_delay_returns_the_sample_from_k_periods_ago():
    sensor = PositionSensor(SensorParams(delay_samples=2), seed=0)
    out = [sensor.measure(np.array([float(k)]))[0] for k in range(5)]
    assert out == [0.0, 0.0, 0.0, 1.0, 2.0]


def test_third_order_variant_refuses_realism_options():
    with pytest.raises(PlantError, match="physical"):
        ServoCylinder(
            dataclasses.replace(NO_LOAD, valve_natural_frequency_rad_s=600.0),
            LoadParams(),
            variant="third_order",
        )
