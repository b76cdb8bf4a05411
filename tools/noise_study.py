#!/usr/bin/env python3
"""Noise study: max |e| after settle and control TV against sensor noise, all four
controllers, nominal plant and the robustness sweep's plant draws (`rollservo_sim.noise_study`).

    python tools/noise_study.py                  # load_noise, sigma 0.1..5 um, 100 draws
    python tools/noise_study.py --draws 0        # nominal plant only (seconds)

Also prints the linear noise budget of ntsmc_adrc's reaching gain (`noise_budget`).
Writes docs/<scenario>_noise_study.json, docs/figures/<scenario>_noise_study.png and the
table between the ``<!-- noise-study:begin -->`` / ``<!-- noise-study:end -->`` markers of
docs/control/noise_study.md (``--no-page`` leaves the page alone).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from rollservo_sim.noise_study import (
    STUDY_CONTROLLERS,
    STUDY_SIGMAS_M,
    format_noise_budget,
    format_noise_table,
    noise_budget,
    plot_noise_study,
    run_noise_study,
    write_noise_study,
)
from rollservo_sim.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]

BEGIN, END = "<!-- noise-study:begin -->", "<!-- noise-study:end -->"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="load_noise")
    ap.add_argument("--controllers", default=",".join(STUDY_CONTROLLERS))
    ap.add_argument("--sigmas-um", default=",".join(f"{s * 1e6:g}" for s in STUDY_SIGMAS_M))
    ap.add_argument(
        "--draws",
        type=int,
        default=100,
        help="plant draws of the robustness sweep per sigma (0: nominal only)",
    )
    ap.add_argument("--seed", type=int, default=0, help="sweep seed")
    ap.add_argument("--no-page", action="store_true", help="do not rewrite the docs page")
    args = ap.parse_args(argv)
    scenario = load_scenario(args.scenario)
    sigmas = [float(s) * 1e-6 for s in args.sigmas_um.split(",")]
    start = time.perf_counter()
    study = run_noise_study(
        scenario,
        args.controllers.split(","),
        sigmas,
        draws=args.draws,
        seed=args.seed,
        progress=sys.stdout,
    )
    print(f"wall time {time.perf_counter() - start:.1f} s")
    write_noise_study(study, ROOT / "docs" / f"{scenario.name}_noise_study.json")
    plot_noise_study(study, ROOT / "docs" / "figures" / f"{scenario.name}_noise_study.png")
    budget = format_noise_budget(noise_budget(scenario, sigmas))
    table = (
        f"{format_noise_table(study)}\n\nLinear noise budget of `ntsmc_adrc` "
        f"(`noise_budget`): predicted control TV [1/s] / position jitter [um std] "
        f"for reaching gains K, observer designed for each sigma:\n\n{budget}"
    )
    print(table)
    if not args.no_page:
        page = ROOT / "docs" / "control" / "noise_study.md"
        text = page.read_text(encoding="utf-8")
        if BEGIN not in text:
            print(f"{page} has no {BEGIN} marker; table not written", file=sys.stderr)
            return 1
        head, rest = text.split(BEGIN, 1)
        _, tail = rest.split(END, 1)
        page.write_text(f"{head}{BEGIN}\n{table}\n{END}{tail}", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
