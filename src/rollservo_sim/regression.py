"""The regression reference: the kept offline metrics of every shipped scenario x
controller, pinned by ``tests/test_reference_metrics.py`` and stored by
``tools/reference_metrics.py`` in ``tests/data/reference_metrics.json`` (one definition
for both)."""

from __future__ import annotations

import math
from typing import Any

from rollservo_controller.controllers import CONTROLLERS
from rollservo_sim.metrics import compute_metrics
from rollservo_sim.scenario import list_scenarios, load_scenario
from rollservo_sim.simulator import simulate

KEYS = ("max_abs_error_m", "rms_error_m", "max_abs_error_after_settle_m",
        "rms_error_after_settle_m", "control_tv_per_s", "max_abs_command",
        "settle_time_s", "overshoot", "max_abs_error_after_load_step_m",
        "load_recovery_time_s", "disturbance_estimate_rms_error")
"""The metrics kept (those a scenario has; nan as None)."""


def run_case(scenario: str, controller: str) -> dict[str, Any]:
    """The kept metrics of one offline run (the scenario's own duration)."""
    m = compute_metrics(simulate(load_scenario(scenario), controller)[0])
    return {k: (None if not math.isfinite(m[k]) else float(m[k])) for k in KEYS if k in m}


def cases() -> list[tuple[str, str]]:
    """Every shipped scenario (evaluation and tuning ones) x every controller."""
    return [(s, c) for s in list_scenarios() for c in CONTROLLERS]


def reference_metrics() -> dict[str, dict[str, Any]]:
    return {f"{s}/{c}": run_case(s, c) for s, c in cases()}
