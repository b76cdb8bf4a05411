"""Monte-Carlo robustness sweep (rollservo_sim.sweep) and ``run_rig.py --sweep``."""

from __future__ import annotations

import io
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rollservo_core.errors import ParameterError
from rollservo_sim.scenario import load_scenario
from rollservo_sim.sweep import (
    DEFAULT_UNCERTAINTY,
    Uncertainty,
    draw_factors,
    percentiles,
    perturbed_plants,
    rank_correlations,
    run_sweep,
    stability,
)
from rollservo_core.timeseries import TimeSeries
from rollservo_plant.params import PlantParams

ROOT = Path(__file__).resolve().parents[1]
SUMMARY_KEYS = {
    "draws",
    "stable_fraction",
    "max_abs_error_after_settle_m_p50",
    "max_abs_error_after_settle_m_p95",
    "max_abs_error_after_settle_m_max",
}


def _fake_simulate(scenario, controller, *, duration_s=None, plants=None):
    """Synthetic runs: error 1 um, except rigs heavier than 1.1 x nominal (error 1 mm)."""
    t = np.arange(0.0, 3.0, 1e-3)
    nominal = scenario.plant.mass_kg
    out = []
    for p in plants:
        amp = 1e-3 if p.mass_kg > 1.1 * nominal else 1e-6
        out.append(
            TimeSeries(
                t,
                {"x_d": np.zeros_like(t), "x": amp * np.sin(10.0 * t), "u": np.zeros_like(t)},
                {"settle_time_s": 2.0, "control_period_s": 1e-3, "amplitude_m": 1e-3},
            )
        )
    return out


def test_draws_are_reproducible_for_a_seed_and_differ_between_seeds():
    np.testing.assert_array_equal(draw_factors(50, 7), draw_factors(50, 7))
    assert not np.allclose(draw_factors(50, 7), draw_factors(50, 8))


def test_a_smaller_sweep_is_a_prefix_of_a_larger_one():
    np.testing.assert_array_equal(draw_factors(30, 3), draw_factors(200, 3)[:30])


def test_draws_respect_the_ranges_and_leakage_is_log_uniform():
    f = draw_factors(4000, 1)
    for j, u in enumerate(DEFAULT_UNCERTAINTY):
        assert f[:, j].min() >= u.low and f[:, j].max() < u.high
    leak = [j for j, u in enumerate(DEFAULT_UNCERTAINTY) if u.name == "leakage"][0]
    assert np.median(f[:, leak]) == pytest.approx(1.0, abs=0.15)  # geometric centre
    assert np.mean(f[:, leak] < 1.0) == pytest.approx(0.5, abs=0.05)


def test_valve_gain_scales_the_discharge_coefficient_only():
    nominal = PlantParams()
    names = [u.name for u in DEFAULT_UNCERTAINTY]
    row = np.ones(len(names))
    row[names.index("valve_gain")] = 1.2
    (plant,) = perturbed_plants(nominal, row[None, :])
    assert plant.discharge_coefficient == pytest.approx(1.2 * nominal.discharge_coefficient)
    assert plant.flow_gain_m2_per_s == pytest.approx(1.2 * nominal.flow_gain_m2_per_s)
    assert plant.area_gradient_m == nominal.area_gradient_m
    assert plant.mass_kg == nominal.mass_kg


@pytest.mark.parametrize(
    "err, finite, stable",
    [
        (1e-6, True, True),
        (0.5e-3, True, True),  # exactly at the bound (50 % of 1 mm)
        (0.51e-3, True, False),
        (1e-6, False, False),  # a non-finite sample anywhere
        (math.inf, True, False),
        (math.nan, True, False),
    ],
)
def test_stability_is_finite_and_error_within_half_the_amplitude(err, finite, stable):
    got = stability(np.array([err]), np.array([finite]), 1e-3, 0.5)
    assert bool(got[0]) is stable


def test_summary_has_the_required_keys_and_the_stable_fraction_of_the_synthetic_case():
    scenario = load_scenario("no_load_sine")
    result = run_sweep(scenario, ["pid_ff"], draws=40, seed=5, chunk=7, simulate_fn=_fake_simulate)
    summary = result.summary()
    mass = draw_factors(40, 5)[:, 0]
    assert SUMMARY_KEYS <= set(summary) and SUMMARY_KEYS <= set(summary["controllers"]["pid_ff"])
    assert summary["draws"] == 40
    assert summary["stable_fraction"] == pytest.approx(np.mean(mass <= 1.1))
    assert summary["max_abs_error_after_settle_m_max"] == pytest.approx(1e-3, rel=1e-3)


@pytest.mark.parametrize("draws", [0, -3, 1.5, True])
def test_bad_draw_counts_are_rejected(draws):
    with pytest.raises(ParameterError, match="draws"):
        draw_factors(draws, 0)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(field="mass", distribution="uniform", low=0.7, high=1.3), "field"),
        (dict(field="mass_kg", distribution="normal", low=0.7, high=1.3), "distribution"),
        (dict(field="mass_kg", distribution="uniform", low=0.0, high=1.3), "low"),
        (dict(field="mass_kg", distribution="log_uniform", low=2.0, high=1.0), "low"),
    ],
)
def test_bad_uncertainty_definitions_are_rejected(kwargs, match):
    with pytest.raises(ParameterError, match=match):
        Uncertainty("x", **kwargs)


def test_a_sweep_draws_its_progress_on_the_stream_it_is_given_and_ends_the_line():
    stream = io.StringIO()
    scenario = load_scenario("no_load_sine")
    run_sweep(scenario, ["pid_ff"], draws=4, chunk=2, workers=1, duration_s=0.05, progress=stream)
    text = stream.getvalue()
    assert "2/4" in text and "4/4" in text and "pid_ff" in text and text.endswith("\n")


def test_run_rig_sweep_writes_the_summary_and_one_png_per_controller(tmp_path):
    out = tmp_path / "sweep.json"
    proc = subprocess.run(
        [
            sys.executable,
            str(ROOT / "run_rig.py"),
            "--offline",
            "--sweep",
            "4",
            "--scenario",
            "no_load_sine",
            "--controller",
            "pid_ff",
            "--duration",
            "2.2",
            "--metrics-json",
            str(out),
            "--plots",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(out.read_text())
    assert SUMMARY_KEYS <= set(summary) and summary["draws"] == 4
    assert summary["stable_fraction"] == 1.0
    assert (tmp_path / "no_load_sine_sweep_pid_ff.png").stat().st_size > 0
    assert "wall time" in proc.stdout and "4/4" in proc.stderr


def test_percentiles_of_diverged_draws_are_inf_not_nan():
    values = np.array([1.0, 2.0, np.inf, np.inf, np.nan])
    got = percentiles(values, "e")
    assert got == {"e_p50": np.inf, "e_p95": np.inf, "e_max": np.inf}
    assert percentiles(np.array([3.0, 1.0, 2.0]), "e")["e_p50"] == 2.0  # a sample value


def test_rank_correlation_does_not_depend_on_the_order_of_tied_draws():
    rng = np.random.default_rng(3)
    factors = rng.random((40, 2))
    errors = np.where(factors[:, 0] > 0.5, np.inf, factors[:, 0])  # half diverged
    order = rng.permutation(40)
    a = rank_correlations(factors, errors, ["a", "b"])
    b = rank_correlations(factors[order], errors[order], ["a", "b"])
    assert a == pytest.approx(b, rel=1e-12) and a["a"] > 0.8
    assert rank_correlations(factors, np.full(40, np.inf), ["a", "b"]) is None
