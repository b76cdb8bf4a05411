"""Soak bench: ``run_rig.py`` for a long time with recording, watched from outside.

    python bench/soak.py --duration 600                      # 10 min, defaults of run_rig.py
    python bench/soak.py --duration 3600 --rt-priority 0 --interval 60

Runs ``run_rig.py`` as a user would (its own domain, a bag, ``--metrics-json``) and samples
every process of the rig (launcher, recorder, plant, controller) every ``--interval`` s from
``/proc``: CPU (% of one core over the interval) and RSS. At the end it prints the over-time
table, per-topic messages published vs recorded, the loop counters of the run (late ticks,
stale commands, missed samples, fail-safe events, simulated time behind the wall clock,
real-time demotions), the exit code and problems of ``run_rig.py``, and max |e| after settle
against the offline simulator on the same scenario, controller and duration; also the CPU
time the hypervisor stole (``/proc/stat``), which stalls every thread of this VM. Nothing
else should run beside it: the figures are this machine's.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import _page

ROOT = Path(__file__).resolve().parents[1]
ROLES = {
    "rollservo_plant": "plant",
    "rollservo_controller": "controller",
    "rollservo_msgs_util record": "recorder",
}
_TICKS = os.sysconf("SC_CLK_TCK")
_PAGE_MB = os.sysconf("SC_PAGE_SIZE") / 2**20


def _children(pid: int) -> list[int]:
    out = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry}/stat").read_text()
        except OSError:
            continue
        if int(stat[stat.rindex(")") + 2 :].split()[1]) == pid:
            out.append(int(entry))
    return out


def _role(pid: int) -> str | None:
    try:
        cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return None
    return next((role for key, role in ROLES.items() if key in cmd), None)


def _cpu_rss(pid: int) -> tuple[float, float] | None:
    """(CPU seconds, RSS MiB) of a process, None if it is gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text()
        fields = fields[fields.rindex(")") + 2 :].split()
        rss_pages = int(Path(f"/proc/{pid}/statm").read_text().split()[1])
    except (OSError, IndexError):
        return None
    return (int(fields[11]) + int(fields[12])) / _TICKS, rss_pages * _PAGE_MB


def _peak_rss_mb(pid: int) -> float | None:
    """Peak RSS so far (VmHWM) of a process, MiB; None if it is gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return None


def _steal_s() -> float:
    """CPU time the hypervisor gave to other guests (all CPUs, ``/proc/stat``), s."""
    fields = Path("/proc/stat").read_text().splitlines()[0].split()
    return int(fields[8]) / _TICKS


def _offline_error(scenario: str, controller: str, duration: float) -> float:
    from rollservo_sim.metrics import compute_metrics
    from rollservo_sim.scenario import load_scenario
    from rollservo_sim.simulator import simulate

    ts = simulate(load_scenario(scenario), controller, duration_s=duration)[0]
    return compute_metrics(ts)["max_abs_error_after_settle_m"]


def _met(ok: bool) -> str:
    return "met" if ok else "**missed**"


def render(args, f: dict) -> str:
    """The figures printed above as the page's section (`_page`), with the soak's targets;
    `f` holds the run's figures (rows sampled from /proc, metrics of `run_rig.py`)."""
    h, m, rows, roles = f["metrics"]["health"], f["metrics"], f["rows"], f["roles"]
    steady = [r for r in rows if r["t_s"] >= 60.0] or rows

    def samples(key: str) -> list[float]:
        return [r[key] for r in steady if key in r]

    rss = []
    for role in roles:
        got = samples(f"{role}_rss_mb")
        if got:
            rss.append(f"{role} {min(got):.1f}–{max(got):.1f} (spread {max(got) - min(got):.1f})")
    cpu = [
        f"{role} {sum(v) / len(v):.1f} %"
        for role in ("plant", "controller", "recorder")
        if (v := samples(f"{role}_cpu_pct"))
    ]
    both = [
        r.get("plant_cpu_pct", 0.0) + r.get("controller_cpu_pct", 0.0)
        for r in steady
        if "plant_cpu_pct" in r
    ]
    recorded = h["recorded"] or {}
    published = h["published"]
    all_in = all(recorded.get(t, 0) == n for t, n in published.items())
    faults = h["stale_commands"] + h["controller_missed_samples"]
    fault_pct = 100.0 * faults / max(h["ticks"], 1)
    ratio = f["rig_error"] / f["offline_error"]
    if not both:
        cpu_row = ["–", "≤ 100 %"]
    else:
        mean, peak = sum(both) / len(both), max(both)
        cpu_row = [
            f"mean {mean:.1f} %, max {peak:.1f} % of one core per {args.interval:g} s "
            f"sample ({', '.join(cpu)})",
            "≤ 100 % — "
            + (
                "met"
                if peak <= 100.0
                else "met on the mean, not on every sample"
                if mean <= 100.0
                else "**missed**"
            ),
        ]
    summary = [
        [
            "exit code",
            f"{f['code']} ({'; '.join(m['problems']) or 'no problem found'})",
            f"0 — {_met(f['code'] == 0)}",
        ],
        [
            "messages published → in the bag",
            f"{'all' if all_in else 'not all'}: {sum(recorded.values())} of "
            f"{sum(published.values())} on {len(published)} topics",
            f"all — {_met(all_in)}",
        ],
        ["fail-safe events", h["fail_safe_events"], f"0 — {_met(h['fail_safe_events'] == 0)}"],
        [
            "simulated time behind the wall clock at the end",
            f"{h['sim_time_behind_s'] * 1e3:.2f} ms ({h['clock_slips']} clock slips)",
            f"≤ 10 ms — {_met(h['sim_time_behind_s'] <= 0.010)}",
        ],
        [
            "max |e| after settle",
            f"{f['rig_error'] * 1e6:.3f} µm vs "
            f"{f['offline_error'] * 1e6:.3f} µm offline ({ratio:.2f}×)",
            f"≤ 1.3× — {_met(ratio <= 1.3)}",
        ],
        [
            "RSS after the first minute, MB",
            "; ".join(rss) + f"; launcher peak (VmHWM, with "
            f"the report after the run) {f['launcher_peak_mb']:.1f}",
            "flat within 20 MB",
        ],
        ["plant + controller CPU", *cpu_row],
        [
            "late ticks / max lateness",
            f"{h['late_ticks']} / {h['max_tick_lateness_ms']:.1f} ms "
            f"(ticks {h['ticks']} of {h['expected_ticks']})",
            "—",
        ],
        [
            "stale commands / missed samples",
            f"{h['stale_commands']} / "
            f"{h['controller_missed_samples']} ({fault_pct:.2f} % of ticks)",
            f"≤ 1 % — {_met(fault_pct <= 1.0)}",
        ],
        ["real-time demotions", h["rt_demotions"], "—"],
        [
            "hypervisor steal",
            f"{f['steal_s']:.2f} s over the run ({1e3 * f['steal_s'] / f['wall_s']:.0f} ms/s)",
            "—",
        ],
    ]
    over_time = [
        [
            f"{r['t_s']:.0f}",
            f"{r['load1']:.2f}",
            f"{r['steal_ms_per_s']:.1f}",
            *(
                f"{r.get(f'{role}_cpu_pct', float('nan')):.0f} / "
                f"{r.get(f'{role}_rss_mb', float('nan')):.0f}"
                for role in roles
            ),
        ]
        for r in rows
    ]
    return "\n\n".join(
        [
            _page.header(f["steal_s"]),
            f"`run_rig.py --scenario {args.scenario} --controller {args.controller} --duration "
            f"{args.duration:g} --rt-priority {args.rt_priority}` with recording, every rig "
            f"process sampled from /proc every {args.interval:g} s; {f['wall_s']:.0f} s of wall "
            f"time.",
            _page.table(["figure", "value", "target"], summary),
            _page.table(
                ["topic", "published", "recorded"],
                [[f"`{t}`", n, recorded.get(t, 0)] for t, n in published.items()],
            ),
            "<details><summary>over time</summary>\n\n"
            + _page.table(
                ["t [s]", "load", "steal [ms/s]", *(f"{role} CPU % / RSS MB" for role in roles)],
                over_time,
            )
            + "\n\n</details>",
        ]
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=600.0, help="simulated seconds")
    p.add_argument("--scenario", default="no_load_sine")
    p.add_argument("--controller", default="ntsmc_adrc")
    p.add_argument("--rt-priority", type=int, default=20)
    p.add_argument("--interval", type=float, default=10.0, help="sampling period, s")
    p.add_argument("--domain-id", type=int, default=None)
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        help="keep the bag, logs and metrics here (default: a temporary dir)",
    )
    _page.add_flag(p)
    args = p.parse_args(argv)
    domain = args.domain_id if args.domain_id is not None else random.randint(1, 101)
    out = args.out or Path(tempfile.mkdtemp(prefix="rollservo-soak-"))
    out.mkdir(parents=True, exist_ok=True)
    metrics_path = out / "metrics.json"
    argv_rig = [
        sys.executable,
        str(ROOT / "run_rig.py"),
        "--scenario",
        args.scenario,
        "--controller",
        args.controller,
        "--duration",
        str(args.duration),
        "--domain-id",
        str(domain),
        "--rt-priority",
        str(args.rt_priority),
        "--bag-dir",
        str(out / "bags"),
        "--metrics-json",
        str(metrics_path),
        "--log-dir",
        str(out / "logs"),
    ]
    print(f"soak: {' '.join(argv_rig[1:])}", flush=True)
    with open(out / "run_rig.stdout", "wb") as so, open(out / "run_rig.stderr", "wb") as se:
        proc = subprocess.Popen(argv_rig, stdout=so, stderr=se)
        pids = {"launcher": proc.pid}
        last: dict[str, tuple[float, float]] = {}
        rows: list[dict] = []
        t0 = time.monotonic()
        steal0 = last_steal = _steal_s()
        next_sample = t0 + args.interval
        launcher_peak_mb = 0.0  # read every 0.5 s: the report after the run is in it
        while proc.poll() is None:
            time.sleep(min(0.5, max(0.0, next_sample - time.monotonic())))
            launcher_peak_mb = max(launcher_peak_mb, _peak_rss_mb(proc.pid) or 0.0)
            if len(pids) < 1 + len(ROLES):  # scanning /proc is kernel work: only until found
                for child in _children(proc.pid):
                    role = _role(child)
                    if role is not None and role not in pids:
                        pids[role] = child
            if time.monotonic() < next_sample:
                continue
            now = time.monotonic()
            steal = _steal_s()
            row = {
                "t_s": now - t0,
                "load1": os.getloadavg()[0],
                "steal_ms_per_s": 1e3 * (steal - last_steal) / args.interval,
            }
            last_steal = steal
            for role, pid in pids.items():
                got = _cpu_rss(pid)
                if got is None:
                    continue
                cpu, rss = got
                if role in last:
                    prev_t, prev_cpu = last[role]
                    row[f"{role}_cpu_pct"] = 100.0 * (cpu - prev_cpu) / (now - prev_t)
                row[f"{role}_rss_mb"] = rss
                last[role] = (now, cpu)
            rows.append(row)
            next_sample += args.interval
        code = proc.wait()
    wall = time.monotonic() - t0
    steal_total = _steal_s() - steal0
    roles = [r for r in ("launcher", "recorder", "plant", "controller") if r in pids]
    print(
        f"\nrun_rig.py exit code {code}, wall {wall:.0f} s, CPU stolen by the hypervisor "
        f"{steal_total:.2f} s (bag, logs, metrics in {out})"
    )
    print(
        "\n| t [s] | load | steal [ms/s] | "
        + " | ".join(f"{r} CPU % / RSS MB" for r in roles)
        + " |"
    )
    print("|---|---|---|" + "---|" * len(roles))
    for row in rows:
        cells = [
            f"{row.get(f'{r}_cpu_pct', float('nan')):.0f} / "
            f"{row.get(f'{r}_rss_mb', float('nan')):.0f}"
            for r in roles
        ]
        print(
            f"| {row['t_s']:.0f} | {row['load1']:.2f} | {row['steal_ms_per_s']:.1f} | "
            + " | ".join(cells)
            + " |"
        )
    steady = [r for r in rows if r["t_s"] >= 60.0] or rows
    print("\nafter the first minute:")
    for role in roles:
        cpu = [r[f"{role}_cpu_pct"] for r in steady if f"{role}_cpu_pct" in r]
        rss = [r[f"{role}_rss_mb"] for r in steady if f"{role}_rss_mb" in r]
        if cpu and rss:
            print(
                f"  {role:10s} CPU mean {sum(cpu) / len(cpu):5.1f} % max {max(cpu):5.1f} %"
                f"  RSS {min(rss):6.1f} .. {max(rss):6.1f} MB (spread "
                f"{max(rss) - min(rss):.1f} MB)"
            )
    print(
        f"  launcher peak RSS (VmHWM, with the report it computes after the run) "
        f"{launcher_peak_mb:.1f} MB"
    )
    both = [
        r.get("plant_cpu_pct", 0.0) + r.get("controller_cpu_pct", 0.0)
        for r in steady
        if "plant_cpu_pct" in r
    ]
    if both:
        print(
            f"  plant + controller CPU mean {sum(both) / len(both):.1f} %, max "
            f"{max(both):.1f} % of one core (budget: 100 %, half of this 2-core host)"
        )
    if not metrics_path.exists():
        print("no metrics written:")
        print((out / "run_rig.stderr").read_text()[-3000:])
        return 1
    m = json.loads(metrics_path.read_text())
    h = m["health"]
    print("\n| topic | published | recorded |\n|---|---|---|")
    for topic, n in h["published"].items():
        print(f"| {topic} | {n} | {(h['recorded'] or {}).get(topic, 0)} |")
    print(
        f"\nticks {h['ticks']}/{h['expected_ticks']}, late ticks {h['late_ticks']}, max tick "
        f"lateness {h['max_tick_lateness_ms']:.2f} ms, clock slips {h['clock_slips']}, "
        f"stale commands {h['stale_commands']}, controller missed samples "
        f"{h['controller_missed_samples']}, fail-safe events {h['fail_safe_events']}, "
        f"sim time behind {h['sim_time_behind_s'] * 1e3:.2f} ms, rt demotions "
        f"{h['rt_demotions']}"
    )
    offline = _offline_error(args.scenario, args.controller, args.duration)
    rig = m["max_abs_error_after_settle_m"]
    print(
        f"max |e| after settle: rig {rig * 1e6:.3f} um, offline {offline * 1e6:.3f} um, "
        f"ratio {rig / offline:.2f}"
    )
    print("problems: " + ("; ".join(m["problems"]) if m["problems"] else "none"))
    if args.write_docs is not None:
        _page.write_section(
            _page.section_name(__file__, args.write_docs),
            render(
                args,
                dict(
                    metrics=m,
                    rows=rows,
                    roles=roles,
                    code=code,
                    wall_s=wall,
                    steal_s=steal_total,
                    launcher_peak_mb=launcher_peak_mb,
                    rig_error=rig,
                    offline_error=offline,
                ),
            ),
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
