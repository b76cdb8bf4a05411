"""The headline figures of every shipped scenario x controller offline (the README results
table's) against upper bounds kept by hand in tests/data/guarded_figures.json.

`tools/reference_metrics.py` re-stores tests/data/reference_metrics.json with whatever the
code produces, so `tests/test_reference_metrics.py` pins figures, not their quality; no
tool writes these bounds: a change that makes a figure worse than its bound raises it by
hand, in a commit that says why.

A bound is the figure measured when it was set times a factor, rounded up to 3 significant
digits:

- 1.05 for the errors (max and rms |e| after settle, the load-step dip) and the control
  TV, so that a 10 % worse figure fails (with the rounding a bound is at most 1.061x the
  figure). The offline run is deterministic, its figures equal to ~1e-9 relative across
  machines: the 5 % are room for changes meant to move results, not for noise.
- 1.2 for the settle and recovery times, counted in 1 ms control periods (a 37 ms
  recovery may take 7 periods more), and for the overshoot, but at least 1e-5 of the step:
  `ntsmc_adrc` and `ladrc` overshoot the 1 mm step by 0.35 and 1.0 nm, rounding of the
  position.
- null for a figure that was nan (`ntsmc_adrc_paper` never settles on `no_load_step`): not
  bounded. A bounded figure that becomes nan or infinite fails.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from rollservo_sim.regression import cases, number, run_case

PATH = Path(__file__).resolve().parent / "data" / "guarded_figures.json"
BOUNDS = {
    case: bounds
    for case, bounds in json.loads(PATH.read_text(encoding="utf-8")).items()
    if not case.startswith("_")
}
FIGURES = (
    "max_abs_error_after_settle_m",
    "rms_error_after_settle_m",
    "control_tv_per_s",
    "settle_time_s",
    "overshoot",
    "max_abs_error_after_load_step_m",
    "load_recovery_time_s",
)
"""The guarded figures, each where the scenario has it."""


def test_every_scenario_and_controller_is_guarded():
    assert sorted(BOUNDS) == sorted(f"{s}/{c}" for s, c in cases())


@pytest.mark.parametrize("scenario, controller", cases(), ids=[f"{s}/{c}" for s, c in cases()])
def test_headline_figures_stay_within_their_bounds(scenario, controller):
    got = run_case(scenario, controller)
    bounds = BOUNDS[f"{scenario}/{controller}"]
    assert sorted(bounds) == sorted(key for key in FIGURES if key in got)
    worse = [
        f"{scenario}/{controller} {key}: measured {number(got[key]):.6g} > bound {bound:.6g}"
        for key, bound in bounds.items()
        if bound is not None and not number(got[key]) <= bound
    ]
    if worse:
        pytest.fail("\n".join(worse), pytrace=False)
