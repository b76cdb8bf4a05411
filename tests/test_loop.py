"""The closed loop's halves (`rollservo_sim.loop`) and what every run shares."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from rollservo_sim.loop import PlantLoop, disturbance_residual, run_metadata, start_position
from rollservo_sim.scenario import load_scenario


def test_a_step_run_starts_at_rest_before_the_step_and_a_sine_on_the_sine():
    step = load_scenario("no_load_step").reference
    assert start_position(step) == step.offset_m
    sine = dataclasses.replace(load_scenario("no_load_sine").reference, offset_m=2e-4)
    assert start_position(sine) == 2e-4


def test_the_plant_applies_the_answer_to_sample_k_minus_d_and_holds_when_it_is_missing():
    s = load_scenario("no_load_sine")  # d = 1
    plant = PlantLoop(s)
    assert plant.wanted_sample == -1 and plant.next_command_ready()
    plant.deliver(0, 0.1)
    plant.advance()  # [t_0, t_1]: no answer acts yet (d = 1)
    assert plant.held_sample == -1 and plant.stale_commands == 0
    assert plant.next_command_ready()  # the answer to sample 0 is here
    plant.advance()  # [t_1, t_2]: the answer to sample 0
    assert plant.held_sample == 0 and np.all(plant.held_u == 0.1)
    assert plant.command_age == 0
    plant.advance()  # the answer to sample 1 never came: 0 is held, counted stale
    assert plant.held_sample == 0 and plant.stale_commands == 1
    plant.advance()  # nor the answer to sample 2: the held one is two periods old
    assert plant.command_age == 2 and plant.stale_commands == 2
    assert not plant.deliver(7, 0.5)  # a sample not measured yet is refused


def test_metadata_gives_a_constant_reference_amplitude_0_and_names_a_load_step():
    s = load_scenario("strip_entry")
    meta = run_metadata(s, "pid_ff")
    assert meta["load_step_time_s"] == s.load.step_time_s and math.isfinite(
        meta["load_step_time_s"]
    )
    const = dataclasses.replace(s, reference=dataclasses.replace(s.reference, kind="constant"))
    assert run_metadata(const, "pid_ff")["amplitude_m"] == 0.0
    assert run_metadata(load_scenario("no_load_sine"), "pid_ff")["load_step_time_s"] is None


def test_the_residual_is_the_jerk_left_over_by_the_known_model():
    r = disturbance_residual(
        (1.0, 2.0, 3.0, 4.0),
        jerk=np.array([100.0]),
        command=np.array([2.0]),
        position=np.array([1.0]),
        velocity=np.array([1.0]),
        acceleration=np.array([1.0]),
    )
    assert r.tolist() == [100.0 - 8.0 - 1.0 - 2.0 - 3.0]
