#!/usr/bin/env python3
"""Regenerate the README's results table and the figures in docs/figures/.

Runs every evaluation scenario with every controller offline and writes the metrics table
between the ``<!-- results:begin -->`` / ``<!-- results:end -->`` markers of README.md.
"""

from __future__ import annotations

import sys
from pathlib import Path

from rollservo_controller.controllers import CONTROLLERS
from rollservo_sim.metrics import compute_metrics, format_table, write_metrics_json
from rollservo_sim.plots import plot_comparison
from rollservo_sim.scenario import load_scenario
from rollservo_sim.simulator import simulate

ROOT = Path(__file__).resolve().parents[1]

SCENARIOS = (
    "no_load_sine",
    "no_load_step",
    "load_noise",
    "paper_third_order",
    "roll_eccentricity",
    "strip_entry",
)
"""Paper section 4 (the first four) and the rolling-mill scenarios; not the tuning ones."""
BEGIN, END = "<!-- results:begin -->", "<!-- results:end -->"


def main() -> int:
    figures = ROOT / "docs" / "figures"
    rows = []
    for name in SCENARIOS:
        scenario = load_scenario(name)
        series = [simulate(scenario, c)[0] for c in CONTROLLERS]
        rows += [compute_metrics(ts) for ts in series]
        plot_comparison(series, figures)
    write_metrics_json(rows, ROOT / "docs" / "results.json")
    table = format_table(rows, markdown=True)
    readme = ROOT / "README.md"
    text = readme.read_text(encoding="utf-8")
    head, rest = text.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    readme.write_text(f"{head}{BEGIN}\n{table}\n{END}{tail}", encoding="utf-8")
    print(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
