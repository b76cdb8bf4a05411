#!/usr/bin/env python3
"""Write the margins table of docs/control/frequency_response.md: every controller on the
shipped evaluation scenarios (`rollservo-analyze margins --markdown`), between the
``<!-- margins:begin -->`` / ``<!-- margins:end -->`` markers.

    python tools/margins_table.py            # ~40 s
"""

from __future__ import annotations

import sys
from pathlib import Path

from rollservo_controller.controllers import CONTROLLERS
from rollservo_sim.analyze_cli import format_margins, margin_rows
from rollservo_sim.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
PAGE = ROOT / "docs" / "control" / "frequency_response.md"
SCENARIOS = (
    "no_load_step",
    "load_noise",
    "roll_eccentricity",
    "strip_entry",
    "identification",
)
"""The evaluation scenarios with distinct operating points (no_load_sine, timing_faults and
paper_third_order share theirs with no_load_step and load_noise)."""
BEGIN, END = "<!-- margins:begin -->", "<!-- margins:end -->"


def main() -> int:
    rows = margin_rows([load_scenario(s) for s in SCENARIOS], list(CONTROLLERS))
    table = format_margins(rows, markdown=True)
    print(table)
    text = PAGE.read_text(encoding="utf-8")
    if BEGIN not in text or END not in text:
        print(f"{PAGE} has no {BEGIN} ... {END} markers; table not written", file=sys.stderr)
        return 1
    head, rest = text.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    PAGE.write_text(f"{head}{BEGIN}\n{table}\n{END}{tail}", encoding="utf-8")
    print(f"wrote {PAGE}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
