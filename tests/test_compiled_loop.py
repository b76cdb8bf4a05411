"""The compiled offline loop (`rollservo_sim.simulator`) is the loop of the two halves the
ROS nodes run (`PlantLoop`, `ControllerLoop`), sample for sample, to the bit."""

from __future__ import annotations

import dataclasses
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rollservo_controller.controllers import CONTROLLERS
from rollservo_core import compiled_cache_dir
from rollservo_sim import simulator
from rollservo_sim.loop import COMMAND_ROW, ControllerLoop, PlantLoop
from rollservo_sim.scenario import load_scenario
from rollservo_sim.simulator import simulate

ROOT = Path(__file__).resolve().parents[1]


def stepped_halves(scenario, controller, samples, plants=None):
    """The loop of the nodes in Python: measure, answer (or coast), deliver, advance."""
    plant = PlantLoop(scenario, plants)
    loop = ControllerLoop(scenario, controller, plant.batch)
    rows = {name: [] for name in ("x", "y", "u", "reference", "estimate", "command")}

    def observed(j, aim):  # a sample stepped through by a catch-up: logged then
        rows["reference"][j] = loop.ctrl.reference.copy()
        if loop.ctrl.estimate is not None:
            rows["estimate"][j] = loop.ctrl.estimate[:, :4].copy()

    for k in range(samples):
        truth, y = plant.measure()
        u = loop.answer(k, y, truth[COMMAND_ROW], observed=observed)
        if u is not None:
            plant.deliver(k, u, loop.packet(k))
        rows["x"].append(truth[5].copy())
        rows["command"].append(truth[COMMAND_ROW].copy())
        rows["y"].append(y.copy())
        rows["u"].append(loop.ctrl.u.copy() if u is None else u.copy())  # the answer
        rows["reference"].append(loop.ctrl.reference.copy())
        if loop.ctrl.estimate is not None:
            rows["estimate"].append(loop.ctrl.estimate[:, :4].copy())
        plant.advance()
    return {k: np.array(v) for k, v in rows.items()}, plant


def faulty_scenario():
    """Every part of the loop at once: noise, quantiser, a 2-sample transducer delay, a
    2-period command delay, late (up to 2 periods) and missed samples, a load step, a
    30 ms controller freeze (its catch-up), a latency burst of 4 periods past the age
    bound, which the plant refuses, and the command timeout."""
    s = load_scenario("strip_entry")
    noisy = load_scenario("timing_faults")
    return dataclasses.replace(
        s,
        run=dataclasses.replace(
            s.run,
            command_delay_periods=2,
            seed=5,
            max_command_age_periods=1,
            command_timeout_periods=25,
        ),
        load=dataclasses.replace(s.load, step_time_s=0.25),
        sensor=dataclasses.replace(s.sensor, noise_std_m=0.5e-6, delay_samples=2),
        timing=dataclasses.replace(
            noisy.timing,
            late_command_fraction=0.2,
            late_command_max_periods=2,
            missed_sample_fraction=0.05,
            controller_freeze_s=0.03,
            controller_freeze_at_s=0.1,
            latency_burst_s=0.02,
            latency_burst_periods=4,
            latency_burst_at_s=0.2,
        ),
    )


@pytest.mark.parametrize("controller", CONTROLLERS)
def test_the_compiled_loop_equals_the_halves_stepped_as_the_nodes_do(controller, monkeypatch):
    monkeypatch.setattr(simulator, "BLOCK", 37)  # cross many block boundaries
    s = faulty_scenario()
    n = 400
    assert s.load.step_time_s < n * s.run.control_period_s
    want, plant = stepped_halves(s, controller, n)
    got = simulate(s, controller, duration_s=n * s.run.control_period_s)[0]
    assert plant.stale_commands > 0 and plant.faults.schedule(0, n)[1].any()
    assert plant.faults.schedule(0, n)[2].sum() == 30
    assert plant.refused_old_commands > 0 and plant.timed_out_periods > 0
    assert plant.packet_commands > 0
    for column, key in (("x", "x"), ("y", "y"), ("u", "u")):
        np.testing.assert_array_equal(got[column], want[key][:, 0], err_msg=column)
    for j in range(4):
        np.testing.assert_array_equal(got[f"r{j + 1}"], want["reference"][:, 0, j])
        if want["estimate"].size:
            np.testing.assert_array_equal(got[f"z{j + 1}"], want["estimate"][:, 0, j])
    assert got.meta["stale_commands"] == plant.stale_commands
    assert got.meta["refused_old_commands"] == plant.refused_old_commands
    assert got.meta["timed_out_periods"] == plant.timed_out_periods
    assert got.meta["packet_commands"] == plant.packet_commands


def test_a_batch_gives_the_same_rigs_whatever_the_thread_count():
    s = load_scenario("load_noise")
    plants = [dataclasses.replace(s.plant, mass_kg=s.plant.mass_kg * f) for f in (0.8, 1.0, 1.3)]
    one = simulate(s, "ntsmc_adrc", duration_s=0.3, plants=plants, threads=1)
    three = simulate(s, "ntsmc_adrc", duration_s=0.3, plants=plants, threads=3)
    for a, b in zip(one, three):
        for column in a.columns:
            np.testing.assert_array_equal(a[column], b[column], err_msg=column)
    assert not np.array_equal(one[0]["x"], one[2]["x"])  # the rigs do differ


@pytest.mark.parametrize("controller", ["ntsmc_adrc", "ladrc"])
def test_packets_of_a_batch_do_not_depend_on_the_thread_count(controller):
    # faults make the rigs compute packets (a saved, stepped and restored state) while
    # other threads step other rigs; 4 rigs: as many as the estimate's columns, the size
    # at which restoring anything but the rig's own row would touch the others
    s = faulty_scenario()
    plants = [
        dataclasses.replace(s.plant, mass_kg=s.plant.mass_kg * f) for f in (0.8, 0.9, 1.1, 1.3)
    ]
    one = simulate(s, controller, duration_s=0.4, plants=plants, threads=1)
    two = simulate(s, controller, duration_s=0.4, plants=plants, threads=2)
    assert min(rig.meta["packet_commands"] for rig in one) > 0
    for a, b in zip(one, two):
        for column in a.columns:
            np.testing.assert_array_equal(a[column], b[column], err_msg=column)


def test_a_rig_of_a_batch_is_the_rig_run_alone():
    s = load_scenario("roll_eccentricity")
    other = dataclasses.replace(s.plant, bulk_modulus_pa=s.plant.bulk_modulus_pa * 0.7)
    batch = simulate(s, "ladrc", duration_s=0.2, plants=[other, s.plant])
    alone = simulate(s, "ladrc", duration_s=0.2)[0]
    np.testing.assert_array_equal(batch[1]["x"], alone["x"])


def _cache_dir(env):
    code = "import os, rollservo_core; print(os.environ['NUMBA_CACHE_DIR'])"
    return subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True
    ).stdout.strip()


def test_compiled_kernels_are_cached_under_a_hash_of_the_source_unless_the_user_says():
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    env["PYTHONPATH"] = str(ROOT / "src")
    import rollservo_core

    assert _cache_dir(env) == str(rollservo_core.compiled_cache_dir())
    assert Path(_cache_dir(env)).parent.name == "numba"
    assert _cache_dir({**env, "NUMBA_CACHE_DIR": "/tmp/mine"}) == "/tmp/mine"


@pytest.mark.parametrize(
    ("edited", "recompiles"),
    [
        ("rollservo_core/params.py", True),  # no numba in it; the kernels import it
        ("rollservo_controller/td.py", True),
        ("rollservo_msgs_util/rig/rig.py", False),  # a ROS shell
        ("rollservo_sim/tune_cli.py", False),  # a command line
        ("rollservo_sim/identify.py", False),  # an analysis that calls the loops
    ],
)
def test_an_edit_changes_the_cache_only_where_compiled_code_can_depend_on_it(
    tmp_path, edited, recompiles
):
    src = tmp_path / "src"
    shutil.copytree(ROOT / "src", src, ignore=shutil.ignore_patterns("__pycache__", "*-info"))
    before = compiled_cache_dir(src)
    assert before == compiled_cache_dir()  # named after the source, not where it lies
    with open(src / edited, "a", encoding="utf-8") as file:
        file.write("\nEDITED = 1\n")
    assert (compiled_cache_dir(src) != before) == recompiles
