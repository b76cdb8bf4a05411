"""Lockstep rig against offline: speed in x real time and whether the metrics are equal.

    python bench/lockstep_speed.py                      # no_load_sine, ntsmc_adrc, 10 s
    python bench/lockstep_speed.py --all                # every scenario x controller, full
                                                        # scenario durations (~15 min)

The cases run as one ``run_rig.py --lockstep`` command (recording on, as a user runs it;
several cases: one persistent rig, `rollservo_msgs_util.rig.session`), then each offline
in this process; nothing else should run beside it (the speed is a wall-clock figure; the
equality is not). Two figures per case: the loop's (from the first step to the last
answer, printed by the rig) and, for the command, its wall time from start to exit.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from rollservo_controller.controllers import CONTROLLERS
from rollservo_msgs_util.rig.launcher import main as run_rig_main
from rollservo_sim.scenario import list_scenarios, load_scenario

import _page

ROOT = Path(__file__).resolve().parents[1]
SPEED = re.compile(r"lockstep: ([0-9.]+) s simulated in ([0-9.]+) s wall time")


def _equal(a, b) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return a == b


def _offline(scenario: str, controller: str, duration: float, tmp: Path) -> dict:
    out = tmp / "offline.json"
    argv = ["--offline", "--scenario", scenario, "--controller", controller]
    run_rig_main([*argv, "--duration", str(duration), "--metrics-json", str(out)])
    return json.loads(out.read_text())


def run_cases(
    cases: list[tuple[str, str]], duration: float | None, domain: int, tmp: Path
) -> tuple[list[dict], float, str]:
    """One ``run_rig.py --lockstep`` command for `cases` (all scenarios x all controllers,
    or one): per case its speed and the metrics that differ from offline; the command's
    wall time; its stderr's last lines if it failed."""
    scenarios = sorted({s for s, _ in cases}, key=[s for s, _ in cases].index)
    controllers = sorted({c for _, c in cases}, key=[c for _, c in cases].index)
    rig_json = tmp / "rig.json"
    argv = [
        sys.executable,
        str(ROOT / "run_rig.py"),
        "--lockstep",
        "--scenario",
        "all" if len(scenarios) > 1 else scenarios[0],
        "--controller",
        "all" if len(controllers) > 1 else controllers[0],
        *(["--duration", str(duration)] if duration else []),
        "--domain-id",
        str(domain),
        "--bag-dir",
        str(tmp / "bags"),
        "--metrics-json",
        str(rig_json),
    ]
    started = time.monotonic()
    rig = subprocess.run(argv, capture_output=True, text=True, timeout=7200)
    command_s = time.monotonic() - started
    speeds = SPEED.findall(rig.stderr)
    rows = json.loads(rig_json.read_text()) if rig_json.exists() else []
    rows = rows if isinstance(rows, list) else [rows]
    results = []
    for (scenario, controller), speed in zip(cases, speeds):
        row = next(
            (
                r
                for r in rows
                if (r["scenario"], r["controller"]) == (load_scenario(scenario).name, controller)
            ),
            None,
        )
        if row is None:
            results.append({"error": ["no metrics"]})
            continue
        off = _offline(scenario, controller, float(speed[0]), tmp)
        unequal = sorted(k for k, v in off.items() if k != "source" and not _equal(v, row.get(k)))
        results.append({"sim_s": float(speed[0]), "wall_s": float(speed[1]), "unequal": unequal})
    results += [{"error": rig.stderr.strip().splitlines()[-3:]}] * (len(cases) - len(results))
    return results, command_s, rig.stderr


def render(rows: list[list], failures: int, command_s: float, steal: float | None) -> str:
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
            "The cases: one `run_rig.py --lockstep` command (recording on; several cases run "
            "in one persistent rig), and `run_rig.py --offline` of each. The loop wall time "
            "leaves out starting and stopping; the command's is from its start to its exit.",
            _page.table(
                [
                    "cases",
                    "equal to offline",
                    "simulated",
                    "loop wall time",
                    "× real time",
                    "per case",
                    "command wall time",
                    "× real time from the command",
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
                        f"{command_s:.1f} s",
                        f"{sim / command_s:.2f}×" if command_s else "–",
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
        help="simulated seconds (default: 10 s for one case, each scenario's for --all)",
    )
    p.add_argument("--domain-id", type=int, default=77)
    _page.add_flag(p)
    args = p.parse_args(argv)
    steal0 = _page.steal_s()
    cases = (
        [(s, c) for s in list_scenarios() for c in CONTROLLERS]
        if args.all
        else [(args.scenario, args.controller)]
    )
    duration = args.duration or (None if args.all else 10.0)
    with tempfile.TemporaryDirectory() as tmp:
        results, command_s, _ = run_cases(cases, duration, args.domain_id, Path(tmp))
    rows = [[s, c, r] for (s, c), r in zip(cases, results)]
    print(
        f"{'scenario':18} {'controller':17} {'sim [s]':>8} {'wall [s]':>9} {'x real':>7}  metrics"
    )
    failures = 0
    for scenario, controller, r in rows:
        if "error" in r:
            failures += 1
            print(f"{scenario:18} {controller:17} FAILED: {' | '.join(r['error'])}")
            continue
        failures += bool(r["unequal"])
        same = "equal" if not r["unequal"] else "DIFFER: " + ", ".join(r["unequal"])
        print(
            f"{scenario:18} {controller:17} {r['sim_s']:8.1f} {r['wall_s']:9.2f} "
            f"{r['sim_s'] / r['wall_s']:7.2f}  {same}"
        )
    done = [r for _, _, r in rows if "error" not in r]
    sim = sum(r["sim_s"] for r in done)
    wall = sum(r["wall_s"] for r in done)
    if wall:
        print(
            f"total: {sim:.1f} s simulated in {wall:.1f} s of loop wall time "
            f"({sim / wall:.2f}x real time); the command took {command_s:.1f} s "
            f"({sim / command_s:.2f}x real time, {(command_s - wall) / len(cases):.2f} s per "
            f"case besides the loop); {failures} case(s) failed or differed"
        )
    if args.write_docs is not None:
        _page.write_section(
            _page.section_name(__file__, args.write_docs),
            render(rows, failures, command_s, _page.steal_since(steal0)),
        )
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
