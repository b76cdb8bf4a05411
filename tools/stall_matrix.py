#!/usr/bin/env python3
"""Write docs/stall_matrix.md: what each controller freeze and latency burst costs, offline,
on the shipped scenarios x the five controllers (`rollservo_sim.stalls`).

    python tools/stall_matrix.py [--out docs/stall_matrix.md]

Deterministic (seeded, simulated time): the figures depend on the code, not on the host.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from rollservo_controller.controllers import CONTROLLERS
from rollservo_sim.scenario import load_scenario
from rollservo_sim.stalls import (
    OVERSHOOT_ALLOWANCE_M,
    OVERSHOOT_SHARE,
    STALL_AT_S,
    STALLS,
    stall_cell,
)

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ("no_load_sine", "load_noise", "roll_eccentricity", "strip_entry")
HEADER = f"""# Stall matrix (offline)

Written by `python tools/stall_matrix.py` (`rollservo_sim.stalls`): one fault at
t = {STALL_AT_S:g} s per run, against the same run without it. A *freeze* is the controller
answering nothing for that long (the plant plays the packet of predicted commands that
came with the last answer, then holds its last entry, then de-energises the valve after
`command_timeout_periods`), then catching up (`ControllerLoop.catch_up`: re-engaged
bumplessly if the freeze outlasted the packet). A *burst* is every answer arriving k
periods late for 200 ms.

Columns: the error x_d - x at the first sample after the fault (um), the overshoot (the
largest error of the other sign within 0.5 s, um), max |u| applied in the 0.3 s after it,
the error added over the fault and its recovery (um), and whether the recovery meets the
criterion: no valve saturation that the run without the fault does not have, overshoot
<= {OVERSHOOT_SHARE:.0%} of the error at resume + {OVERSHOOT_ALLOWANCE_M * 1e6:g} um.
The printed paper law (`ntsmc_adrc_paper`) is reported, not held to it (it does not track
at 1 ms, docs/control/paper.md "Honest result").

"""


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "stall_matrix.md")
    args = parser.parse_args()
    lines = [HEADER]
    for name in SCENARIOS:
        scenario = load_scenario(name)
        lines += [
            f"## {name}\n",
            "| controller | fault | error at resume, um | overshoot, um "
            "| max \\|u\\| recovery | added error, um | recovers |",
            "|---|---|---:|---:|---:|---:|---|",
        ]
        for controller in CONTROLLERS:
            for stall in STALLS:
                c = stall_cell(scenario, controller, stall)
                lines.append(
                    f"| {controller} | {stall.label} | {c.error_at_resume_m * 1e6:.1f} "
                    f"| {c.overshoot_m * 1e6:.1f} | {c.max_command_recovery:.3f} "
                    f"| {c.added_error_m * 1e6:.1f} "
                    f"| {'yes' if c.recovers else '**no**'} |"
                )
                print(lines[-1], flush=True)
        lines.append("")
    args.out.write_text("\n".join(lines) + "\n", encoding="utf-8")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
