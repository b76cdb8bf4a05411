"""An echo joining the running rig: `bench/echo_like.py` (a `ros2 topic echo` of the
position topic that falls behind) starts after the rig is ready; per trial, the max error
after settle against offline, samples the controller missed, stale commands.

    python bench/echo_join.py --trials 4        # load_noise, ntsmc_adrc, 10 s each

Target (issue 9): within 1.3x the offline error and no command missing, every trial.
"""

from __future__ import annotations

import argparse
import random
import subprocess
import sys
import tempfile
from pathlib import Path

from rollservo_sim.metrics import compute_metrics
from rollservo_sim.scenario import load_scenario
from rollservo_sim.simulator import simulate
from rollservo_msgs_util.rig.rig import Rig

import _page


def outside_env(env: dict[str, str]) -> dict[str, str]:
    """The rig's environment without its Fast DDS transport choice: an outside tool
    (``ros2 topic echo``) runs with Fast DDS's defaults."""
    return {k: v for k, v in env.items() if k != "FASTDDS_BUILTIN_TRANSPORTS"}


def trial(scenario: str, controller: str, duration: float, echo: bool) -> dict:
    domain = random.randint(1, 101)
    with (
        tempfile.TemporaryDirectory() as tmp,
        Rig(scenario, controller, domain, rt_priority=20, log_dir=tmp, duration_s=duration) as rig,
    ):
        rig.start()
        rig.wait_ready()
        reader = None
        if echo:  # joins mid-run: discovery and matching happen while the loop runs
            reader = subprocess.Popen(
                [
                    sys.executable,
                    str(Path(__file__).with_name("echo_like.py")),
                    "--domain-id",
                    str(domain),
                    "--duration",
                    str(duration),
                ],
                stdout=subprocess.DEVNULL,
                env=outside_env(rig.env),
            )
        rig.run_for(duration)
        if reader is not None:
            reader.wait(timeout=60)
        rig.stop()
        ts, gaps = rig.timeseries()
        health, problems = rig.assess()
    return {
        "problems": problems,
        "error_m": compute_metrics(ts)["max_abs_error_after_settle_m"],
        "missed": health["controller_missed_samples"],
        "stale": health["stale_commands"],
        "missing_commands": gaps["missing_valve_command"],
    }


def _span(values, fmt: str = "{:g}", unit: str = "") -> str:
    """min–max of `values` (one value if they are equal)."""
    lo, hi = fmt.format(min(values)), fmt.format(max(values))
    return (lo if lo == hi else f"{lo}–{hi}") + unit


def render(args, e_off: float, results: list[dict], ok: int, steal: float | None) -> str:
    """The figures printed above as the page's section (`_page`)."""
    echo = "yes" if not args.no_echo else "no (the same trials without it)"
    trials = [
        [
            i + 1,
            f"{r['error_m'] * 1e6:.3f}",
            f"{r['error_m'] / e_off:.2f}×",
            r["missed"],
            r["missing_commands"],
            r["stale"],
            "; ".join(r["problems"]),
        ]
        for i, r in enumerate(results)
    ]
    summary = (
        [
            f"{ok} of {args.trials}",
            _span([r["error_m"] / e_off for r in results], "{:.2f}", "×"),
            _span([r["missed"] for r in results]),
            _span([r["missing_commands"] for r in results]),
            _span([r["stale"] for r in results]),
        ]
        if results
        else ["0 of 0"] + ["–"] * 4
    )
    return "\n\n".join(
        [
            _page.header(steal),
            f"`{args.scenario}`, `{args.controller}`, {args.duration:g} s per trial, offline "
            f"max \\|e\\| after settle {e_off * 1e6:.3f} µm; `bench/echo_like.py` joining mid-run "
            f"(with Fast DDS's defaults, as an outside tool runs): {echo}. Target: within 1.3× "
            f"the offline error and no command missing, every trial.",
            _page.table(
                [
                    "trials within 1.3× offline, no command missing",
                    "max |e| / offline",
                    "missed samples",
                    "commands missing",
                    "stale commands",
                ],
                [summary],
            ),
            "<details><summary>every trial</summary>\n\n"
            + _page.table(
                [
                    "trial",
                    "max |e| [µm]",
                    "/ offline",
                    "missed samples",
                    "commands missing",
                    "stale commands",
                    "problems",
                ],
                trials,
            )
            + "\n\n</details>",
        ]
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--trials", type=int, default=4)
    p.add_argument("--duration", type=float, default=10.0)
    p.add_argument("--scenario", default="load_noise")
    p.add_argument("--controller", default="ntsmc_adrc")
    p.add_argument("--no-echo", action="store_true", help="the same trials without it")
    _page.add_flag(p)
    args = p.parse_args(argv)
    steal0 = _page.steal_s()
    results = []
    offline = compute_metrics(
        simulate(load_scenario(args.scenario), args.controller, duration_s=args.duration)[0]
    )
    e_off = offline["max_abs_error_after_settle_m"]
    print(
        f"{args.scenario}, {args.controller}, {args.duration:g} s, offline max |e| after "
        f"settle {e_off * 1e6:.3f} um; echo joining mid-run: {not args.no_echo}"
    )
    ok = 0
    for i in range(args.trials):
        r = trial(args.scenario, args.controller, args.duration, not args.no_echo)
        results.append(r)
        good = r["error_m"] <= 1.3 * e_off and r["missing_commands"] == 0
        ok += good
        print(
            f"trial {i + 1}: max |e| {r['error_m'] * 1e6:8.3f} um ({r['error_m'] / e_off:5.2f}x)"
            f", missed samples {r['missed']}, commands missing {r['missing_commands']}, "
            f"stale commands {r['stale']}{'' if good else '  <- misses the target'}"
        )
        for line in r["problems"]:
            print(f"    {line}")
    print(f"{ok} of {args.trials} trials within 1.3x offline with no command missing")
    if args.write_docs is not None:
        _page.write_section(
            _page.section_name(__file__, args.write_docs),
            render(args, e_off, results, ok, _page.steal_since(steal0)),
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
