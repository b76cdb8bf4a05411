#!/usr/bin/env python3
"""Store the offline metrics of every shipped scenario x controller as the regression
reference of `tests/test_reference_metrics.py` (tests/data/reference_metrics.json).

Run it only when a change is *meant* to alter the closed loop's results, and say so in
the commit: the test then pins the new figures. A change that only reorganises code (e.g.
a faster loop) must leave them equal to 1e-9 relative without re-running this.

    python tools/reference_metrics.py
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from rollservo_sim.regression import reference_metrics

ROOT = Path(__file__).resolve().parents[1]
PATH = ROOT / "tests" / "data" / "reference_metrics.json"


def main() -> int:
    rows = reference_metrics()
    PATH.write_text(json.dumps(rows, indent=1, sort_keys=True) + "\n", encoding="utf-8")
    print(f"wrote {PATH.relative_to(ROOT)}: {len(rows)} scenario x controller runs")
    return 0


if __name__ == "__main__":
    sys.exit(main())
