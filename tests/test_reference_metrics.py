"""Every shipped scenario x controller offline, against stored metrics: a change that
only reorganises the closed loop (speed, layering) must leave every figure equal to
1e-9 relative; one that means to change results re-stores them with
`tools/reference_metrics.py` and says so."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from rollservo_sim.regression import cases, run_case

PATH = Path(__file__).resolve().parent / "data" / "reference_metrics.json"
STORED = json.loads(PATH.read_text(encoding="utf-8"))


def test_the_stored_reference_covers_every_scenario_and_controller():
    assert sorted(STORED) == sorted(f"{s}/{c}" for s, c in cases())


@pytest.mark.parametrize("scenario, controller", cases())
def test_offline_metrics_equal_the_stored_ones(scenario, controller):
    got = run_case(scenario, controller)
    want = STORED[f"{scenario}/{controller}"]
    assert sorted(got) == sorted(want)
    for key, value in want.items():
        if value is None:
            assert got[key] is None, key
        else:
            assert got[key] == pytest.approx(value, rel=1e-9, abs=1e-18), key
