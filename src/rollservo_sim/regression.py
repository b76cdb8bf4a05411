"""The regression reference: the kept offline metrics of every shipped scenario x
controller, pinned by ``tests/test_reference_metrics.py`` and stored by
``tools/reference_metrics.py`` in ``tests/data/reference_metrics.json`` (one definition
for both: the metrics kept, their JSON form and when two values are the same figure)."""

from __future__ import annotations

import math
from typing import Any

from rollservo_controller.controllers import CONTROLLERS
from rollservo_sim.metrics import compute_metrics
from rollservo_sim.scenario import list_scenarios, load_scenario
from rollservo_sim.simulator import simulate

KEYS = (
    "max_abs_error_m",
    "rms_error_m",
    "max_abs_error_after_settle_m",
    "rms_error_after_settle_m",
    "control_tv_per_s",
    "max_abs_command",
    "settle_time_s",
    "overshoot",
    "max_abs_error_after_load_step_m",
    "load_recovery_time_s",
    "disturbance_estimate_rms_error",
)
"""The metrics kept (those a scenario has)."""
ABSOLUTE_TOLERANCE = {"overshoot": 1e-14}
"""An overshoot of a few 1e-7 of the step is (x - target) / h of positions equal to 10
digits: its last bits are the positions' (one ulp of a 1 mm position is 2e-16 of h), and
they differ by 2e-9 relative between machines (other figures by 1e-11)."""


def stored(value: float) -> float | str | None:
    """A figure as JSON keeps it: nan as None, +-inf as "inf" / "-inf"."""
    if math.isnan(value):
        return None
    if math.isinf(value):
        return "inf" if value > 0 else "-inf"
    return float(value)


def number(value: float | str | None) -> float:
    """A stored figure as a float, the inverse of `stored`: None is nan, "inf" / "-inf"
    infinite."""
    return math.nan if value is None else float(value)


def agree(key: str, a: float | str | None, b: float | str | None) -> bool:
    """Whether two stored values of metric `key` are the same figure: numbers to 1e-9
    relative (absolute `ABSOLUTE_TOLERANCE`, else 1e-18); nan (None) and +-inf only
    equal themselves."""
    if isinstance(a, float) and isinstance(b, float):
        return math.isclose(a, b, rel_tol=1e-9, abs_tol=ABSOLUTE_TOLERANCE.get(key, 1e-18))
    return a == b


def run_case(scenario: str, controller: str) -> dict[str, Any]:
    """The kept metrics of one offline run (the scenario's own duration), as `stored`."""
    m = compute_metrics(simulate(load_scenario(scenario), controller)[0])
    return {k: stored(m[k]) for k in KEYS if k in m}


def cases() -> list[tuple[str, str]]:
    """Every shipped scenario (evaluation and tuning ones) x every controller."""
    return [(s, c) for s in list_scenarios() for c in CONTROLLERS]


def reference_metrics() -> dict[str, dict[str, Any]]:
    return {f"{s}/{c}": run_case(s, c) for s, c in cases()}
