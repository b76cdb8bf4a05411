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
ABSOLUTE = {"overshoot": 1e-14}
"""An overshoot of a few 1e-7 of the step is (x - target) / h of positions equal to 10
digits: its last bits are the positions' (one ulp of a 1 mm position is 2e-16 of h), and
they differ by 2e-9 relative between this machine and the one that stored them (other
figures by 1e-11)."""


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
            assert got[key] == pytest.approx(value, rel=1e-9, abs=ABSOLUTE.get(key, 1e-18)), key
