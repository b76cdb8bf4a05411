import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rollservo_controller.controllers import CONTROLLERS
from rollservo_sim.metrics import compute_metrics
from rollservo_sim.scenario import load_scenario
from rollservo_sim.simulator import simulate

ROOT = Path(__file__).resolve().parents[1]
REQUIRED_KEYS = {
    "scenario",
    "controller",
    "samples",
    "max_abs_error_m",
    "rms_error_m",
    "max_abs_error_after_settle_m",
    "rms_error_after_settle_m",
    "amplitude_m",
    "control_tv_per_s",
    "disturbance_estimate_rms_error",
}


@pytest.fixture(scope="module")
def no_load_sine():
    scenario = load_scenario("no_load_sine")
    return {name: compute_metrics(simulate(scenario, name)[0]) for name in CONTROLLERS}


def test_run_rig_offline_writes_the_metrics_json(tmp_path):
    out = tmp_path / "m.json"
    proc = subprocess.run(
        [
            sys.executable,
            str(ROOT / "run_rig.py"),
            "--offline",
            "--scenario",
            "no_load_sine",
            "--controller",
            "ntsmc_adrc",
            "--duration",
            "3",
            "--metrics-json",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    metrics = json.loads(out.read_text())
    assert REQUIRED_KEYS <= set(metrics)
    assert metrics["samples"] == 3000


def test_run_rig_reports_a_bad_scenario_in_one_line(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("/**:\n  ros__parameters:\n    plant: {mass_kg: -1.0}\n", encoding="utf-8")
    proc = subprocess.run(
        [sys.executable, str(ROOT / "run_rig.py"), "--offline", "--scenario", str(bad)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0
    assert "plant.mass_kg" in proc.stderr and str(bad) in proc.stderr


def test_same_seed_gives_bit_identical_runs():
    scenario = load_scenario("load_noise")
    a = simulate(scenario, "ntsmc_adrc", duration_s=0.5)[0]
    b = simulate(scenario, "ntsmc_adrc", duration_s=0.5)[0]
    assert np.array_equal(a["x"], b["x"]) and np.array_equal(a["u"], b["u"])


def test_batch_of_identical_rigs_matches_a_single_run():
    scenario = load_scenario("no_load_sine")
    single = simulate(scenario, "pid_ff", duration_s=0.5)[0]
    batch = simulate(scenario, "pid_ff", duration_s=0.5, plants=[scenario.plant] * 3)
    assert all(np.array_equal(ts["x"], single["x"]) for ts in batch)


def test_industrial_baseline_tracks_the_no_load_sine(no_load_sine):
    assert no_load_sine["pid_ff"]["max_abs_error_after_settle_m"] < 0.005 * 1e-3


def test_ntsmc_adrc_beats_ntsmc_on_max_error_after_settle(no_load_sine):
    assert (
        no_load_sine["ntsmc_adrc"]["max_abs_error_after_settle_m"]
        < no_load_sine["ntsmc"]["max_abs_error_after_settle_m"]
    )


def test_ntsmc_adrc_meets_the_papers_3_percent_on_no_load_sine(no_load_sine):
    """The paper's claim (Fig. 7): NTSMC-ADRC's max tracking error below 0.03 of the sine's
    amplitude. Measured 0.00058 % (5.76 nm of 1 mm); tests/test_guarded_figures.py bounds
    the figure itself."""
    m = no_load_sine["ntsmc_adrc"]
    assert m["max_abs_error_after_settle_m"] <= 0.03 * m["amplitude_m"]


def test_ntsmc_adrc_moves_the_valve_less_than_ntsmc(no_load_sine):
    tv = {name: m["control_tv_per_s"] for name, m in no_load_sine.items()}
    assert tv["ntsmc_adrc"] < tv["ntsmc"]


def test_every_controller_stays_finite(no_load_sine):
    assert all(m["finite"] for m in no_load_sine.values())
