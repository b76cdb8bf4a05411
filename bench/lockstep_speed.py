"""Lockstep rig against offline: speed in x real time and whether the metrics are equal.

    python bench/lockstep_speed.py                      # no_load_sine, ntsmc_adrc, 10 s
    python bench/lockstep_speed.py --all                # every scenario x controller, full
                                                        # scenario durations (~15 min)

Each case is ``run_rig.py --lockstep`` (recording on, as a user runs it) and ``run_rig.py
--offline`` with the same arguments, one after the other; nothing else should run beside
it (the speed is a wall-clock figure; the equality is not).
"""

from __future__ import annotations

import argparse
import json
import math
import re
import subprocess
import sys
import tempfile
from pathlib import Path

from rollservo_controller.controllers import CONTROLLERS
from rollservo_sim.scenario import list_scenarios, load_scenario

import _page

ROOT = Path(__file__).resolve().parents[1]
SPEED = re.compile(r"lockstep: ([0-9.]+) s simulated in ([0-9.]+) s wall time")


def _equal(a, b) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return a == b


def run_case(scenario: str, controller: str, duration: float, domain: int, tmp: Path) -> dict:
    rig_json, off_json = tmp / "rig.json", tmp / "offline.json"
    argv = ["--scenario", scenario, "--controller", controller, "--duration", str(duration)]
    rig = subprocess.run(
        [
            sys.executable,
            str(ROOT / "run_rig.py"),
            "--lockstep",
            *argv,
            "--domain-id",
            str(domain),
            "--bag-dir",
            str(tmp / "bags"),
            "--metrics-json",
            str(rig_json),
        ],
        capture_output=True,
        text=True,
        timeout=3600,
    )
    off = subprocess.run(
        [
            sys.executable,
            str(ROOT / "run_rig.py"),
            "--offline",
            *argv,
            "--metrics-json",
            str(off_json),
        ],
        capture_output=True,
        text=True,
    )
    if rig.returncode or off.returncode:
        return {"error": (rig.stderr or off.stderr).strip().splitlines()[-3:]}
    speed = SPEED.search(rig.stderr)
    a, b = json.loads(off_json.read_text()), json.loads(rig_json.read_text())
    unequal = sorted(k for k, v in a.items() if k != "source" and not _equal(v, b.get(k)))
    return {"sim_s": float(speed[1]), "wall_s": float(speed[2]), "unequal": unequal}


def render(rows: list[list], failures: int, steal: float | None) -> str:
    """The figures printed above as the page's section (`_page`): a summary, then every
    case (`rows`: scenario, controller, and the result of `run_case`)."""
    done = [(sc, c, r) for sc, c, r in rows if "error" not in r]
    sim = sum(r["sim_s"] for _, _, r in done)
    wall = sum(r["wall_s"] for _, _, r in done)
    speeds = [r["sim_s"] / r["wall_s"] for _, _, r in done]
    equal = sum(not r["unequal"] for _, _, r in done)
    cases = [
        [sc, f"`{c}`", "–", "–", "–", "FAILED: " + " / ".join(r["error"])]
        if "error" in r
        else [
            sc,
            f"`{c}`",
            f"{r['sim_s']:.1f}",
            f"{r['wall_s']:.2f}",
            f"{r['sim_s'] / r['wall_s']:.2f}×",
            "equal" if not r["unequal"] else "DIFFER: " + ", ".join(r["unequal"]),
        ]
        for sc, c, r in rows
    ]
    return "\n\n".join(
        [
            _page.header(steal),
            "Each case: `run_rig.py --lockstep` (recording on) and `run_rig.py --offline` with "
            "the same arguments; the loop wall time leaves out starting and stopping the "
            "processes.",
            _page.table(
                [
                    "cases",
                    "equal to offline",
                    "simulated",
                    "loop wall time",
                    "× real time",
                    "per case",
                    "failed or differed",
                ],
                [
                    [
                        len(rows),
                        f"{equal} of {len(rows)}",
                        f"{sim:.1f} s",
                        f"{wall:.1f} s",
                        f"{sim / wall:.2f}×" if wall else "–",
                        f"{min(speeds):.2f}–{max(speeds):.2f}×" if speeds else "–",
                        failures,
                    ]
                ],
            ),
            "<details><summary>every case</summary>\n\n"
            + _page.table(
                ["scenario", "controller", "sim [s]", "wall [s]", "× real time", "metrics"], cases
            )
            + "\n\n</details>",
        ]
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenario", default="no_load_sine")
    p.add_argument("--controller", default="ntsmc_adrc")
    p.add_argument("--all", action="store_true", help="every scenario x controller")
    p.add_argument(
        "--duration",
        type=float,
        default=None,
        help="simulated seconds (default: each scenario's duration)",
    )
    p.add_argument("--domain-id", type=int, default=77)
    _page.add_flag(p)
    args = p.parse_args(argv)
    steal0 = _page.steal_s()
    rows = []
    cases = (
        [(s, c) for s in list_scenarios() for c in CONTROLLERS]
        if args.all
        else [(args.scenario, args.controller)]
    )
    total_sim = total_wall = 0.0
    failures = 0
    print(
        f"{'scenario':18} {'controller':17} {'sim [s]':>8} {'wall [s]':>9} {'x real':>7}  metrics"
    )
    for scenario, controller in cases:
        duration = args.duration or load_scenario(scenario).run.duration_s
        with tempfile.TemporaryDirectory() as tmp:
            r = run_case(scenario, controller, duration, args.domain_id, Path(tmp))
        rows.append([scenario, controller, r])
        if "error" in r:
            failures += 1
            print(f"{scenario:18} {controller:17} FAILED: {' | '.join(r['error'])}")
            continue
        total_sim += r["sim_s"]
        total_wall += r["wall_s"]
        failures += bool(r["unequal"])
        same = "equal" if not r["unequal"] else "DIFFER: " + ", ".join(r["unequal"])
        print(
            f"{scenario:18} {controller:17} {r['sim_s']:8.1f} {r['wall_s']:9.2f} "
            f"{r['sim_s'] / r['wall_s']:7.2f}  {same}",
            flush=True,
        )
    if total_wall:
        print(
            f"total: {total_sim:.1f} s simulated in {total_wall:.1f} s of loop wall time "
            f"({total_sim / total_wall:.2f}x real time); {failures} case(s) failed or "
            f"differed"
        )
    if args.write_docs is not None:
        _page.write_section(
            _page.section_name(__file__, args.write_docs),
            render(rows, failures, _page.steal_since(steal0)),
        )
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
