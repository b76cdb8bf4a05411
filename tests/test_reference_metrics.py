"""Every shipped scenario x controller offline, against stored metrics: a change that
only reorganises the closed loop (speed, layering) must leave every figure equal to
1e-9 relative (`rollservo_sim.regression.agree`); one that means to change results
re-stores them with `tools/reference_metrics.py` and says so."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from rollservo_sim.regression import agree, cases, number, run_case, stored

PATH = Path(__file__).resolve().parent / "data" / "reference_metrics.json"
STORED = json.loads(PATH.read_text(encoding="utf-8"))


def test_the_stored_reference_covers_every_scenario_and_controller():
    assert sorted(STORED) == sorted(f"{s}/{c}" for s, c in cases())


@pytest.mark.parametrize(
    "value, kept", [(math.nan, None), (math.inf, "inf"), (-math.inf, "-inf"), (1.5, 1.5)]
)
def test_nan_is_stored_as_none_and_inf_as_a_string(value, kept):
    assert json.loads(json.dumps(stored(value))) == kept


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf, 1.5, 0.0])
def test_number_reads_back_what_stored_keeps(value):
    back = number(json.loads(json.dumps(stored(value))))
    assert back == value or (math.isnan(back) and math.isnan(value))


@pytest.mark.parametrize(
    "key, a, b, same",
    [
        ("rms_error_m", 1.0, 1.0 + 1e-10, True),
        ("rms_error_m", 1.0, 1.0 + 1e-8, False),
        ("overshoot", 3e-7, 3e-7 + 1e-15, True),
        ("settle_time_s", None, None, True),
        ("settle_time_s", None, 0.05, False),
        ("max_abs_error_m", "inf", "inf", True),
        ("max_abs_error_m", "inf", "-inf", False),
        ("max_abs_error_m", "inf", None, False),
        ("max_abs_error_m", "inf", 1e300, False),
    ],
)
def test_figures_agree_to_1e_9_and_nan_and_inf_only_with_themselves(key, a, b, same):
    assert agree(key, a, b) is same and agree(key, b, a) is same


@pytest.mark.parametrize("scenario, controller", cases())
def test_offline_metrics_equal_the_stored_ones(scenario, controller):
    got = run_case(scenario, controller)
    want = STORED[f"{scenario}/{controller}"]
    assert sorted(got) == sorted(want)
    for key, value in want.items():
        assert agree(key, got[key], value), (key, got[key], value)
