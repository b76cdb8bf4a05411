"""Plant and controller on two "hosts": network namespaces joined only by a veth pair.

Namespace A holds the launcher, the plant and the recorder; namespace B the controller. All
DDS traffic is UDPv4 over the veth (``FASTDDS_BUILTIN_TRANSPORTS=UDPv4``: the namespaces
share /dev/shm, and shared memory would not be a second host). Needs root (``ip netns``).

    python bench/two_hosts.py                     # one host, then two; link faults
    python bench/two_hosts.py --faults 0.05 0.5 5 --gap 3 --json out.json

Runs: one host with Fast DDS's default transports (shared memory), one host on UDPv4
loopback, two hosts; then two hosts with the link faults, one after the other, `--gap` s
apart (the run lasts the faults plus the gaps).

Prints, per configuration: launcher start -> rig ready (process start, warm-up, discovery,
matching), loop round trip p50/p99 (the plant's send of y_k -> its receipt of u_k, from
/diagnostics), periods within T +/- 20 %, max |e| after settle; and per link fault
(``ip link set ... down``, up again after the fault's length): fail-safe latency (the
command age when the plant de-energised the valve), commands in the bag that answer a
sample sent while the link was down (there must be none: the proof that the traffic
crosses the veth), how long after the link came back the fail-safe cleared, and the max
|e| from 0.5 s after the fail-safe cleared to the next fault.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from rollservo_msgs_util.ros import topics

import _page

ARP_RETRY_MS = 50
"""``retrans_time_ms`` of the veth ends (Linux default 1000). When a downed link comes back,
the first ARP request can reach the peer before its end is ready and go unanswered; the
sender asks again only after this long, and until then nothing is sent (measured with a
packet capture on both ends: the request at link-up unanswered, the reply to the retry 1 s
later; 5 of 15 outages took ~1 s longer to recover)."""
NET = "10.231.77"
"""/30 of the veth pair: A is .1, B is .2 (link-local to the two namespaces)."""


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True)


class TwoHosts:
    """Namespaces A and B and the veth pair between them; removed on exit, whatever
    happens (deleting a namespace deletes its end of the pair and so the pair)."""

    def __init__(self, tag: str | None = None) -> None:
        tag = tag or str(os.getpid())
        self.a, self.b = f"rsA{tag}", f"rsB{tag}"
        self.veth_a, self.veth_b = f"rsa{tag}"[:15], f"rsb{tag}"[:15]

    def __enter__(self) -> TwoHosts:
        try:
            _ip("netns", "add", self.a)
            _ip("netns", "add", self.b)
            _ip(
                "link",
                "add",
                self.veth_a,
                "netns",
                self.a,
                "type",
                "veth",
                "peer",
                "name",
                self.veth_b,
                "netns",
                self.b,
            )
            for ns, dev, host in ((self.a, self.veth_a, 1), (self.b, self.veth_b, 2)):
                _ip("-n", ns, "addr", "add", f"{NET}.{host}/30", "dev", dev)
                _ip("-n", ns, "link", "set", "lo", "up")
                _ip("-n", ns, "link", "set", dev, "up")
                # multicast (DDS discovery) leaves by the veth: the only way out
                _ip("-n", ns, "route", "add", "224.0.0.0/4", "dev", dev)
                subprocess.run(
                    [
                        "ip",
                        "netns",
                        "exec",
                        ns,
                        "sysctl",
                        "-q",
                        "-w",
                        f"net.ipv4.neigh.{dev}.retrans_time_ms={ARP_RETRY_MS}",
                    ],
                    check=True,
                    capture_output=True,
                )
        except BaseException:
            self.__exit__()
            raise
        return self

    def __exit__(self, *_exc) -> None:
        for ns in (self.a, self.b):
            subprocess.run(["ip", "netns", "delete", ns], capture_output=True)

    def exec_prefix(self, ns: str) -> list[str]:
        return ["ip", "netns", "exec", ns]

    def set_link(self, up: bool) -> None:
        _ip("-n", self.a, "link", "set", self.veth_a, "up" if up else "down")


def can_make_namespaces() -> str | None:
    """None, or why namespaces cannot be made here."""
    if os.geteuid() != 0:
        return "needs root (ip netns add)"
    try:
        with TwoHosts(f"chk{os.getpid()}"[-9:]):
            return None
    except (OSError, subprocess.CalledProcessError) as exc:
        return f"ip netns / veth not available: {getattr(exc, 'stderr', exc)!s}".strip()


# -- inside namespace A -------------------------------------------------------------------


def _inside(args) -> dict:
    """The rig, run from namespace A with the controller in namespace B."""
    from rollservo_msgs_util.rig.rig import Rig
    from rollservo_sim.metrics import compute_metrics

    prefix = ["ip", "netns", "exec", args.controller_ns] if args.controller_ns else []

    class SplitRig(Rig):
        def controller_command(self) -> list[str]:
            return [*prefix, *super().controller_command()]

    faults = list(args.faults)
    out: dict = {"two_hosts": bool(prefix), "faults": []}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = args.keep or tmp
        t_start = time.monotonic()
        with SplitRig(
            args.scenario,
            args.controller,
            args.domain_id,
            rt_priority=20,
            log_dir=Path(tmp) / "logs",
            record_dir=Path(tmp) / "bag",
            duration_s=args.duration,
        ) as rig:
            rig.start()
            rig.wait_ready()
            out["start_to_ready_s"] = time.monotonic() - t_start
            t_ready = time.monotonic()
            at = t_ready
            for length in faults:
                at += args.gap
                _sleep_until(at)
                at += length
                # the window is inside the outage: the link is down once `ip` returns
                subprocess.run(["ip", "link", "set", args.veth, "down"], check=True)
                down = time.time_ns()
                time.sleep(length)
                up = time.time_ns()
                subprocess.run(["ip", "link", "set", args.veth, "up"], check=True)
                out["faults"].append({"length_s": length, "down_ns": down, "up_ns": up})
            rig.run_for(args.duration)
            rig.stop()
            health, problems = rig.assess()
            report = rig.report()
            out["health"], out["problems"] = health, problems
            out["metrics"] = compute_metrics(report.series)
            out["loss"] = report.loss
            _link_figures(out, report, Path(tmp) / "bag", args.duration)
    return out


def fault_run_duration(faults: list[float], gap: float) -> float:
    """Length of a run with `faults` (s each), `gap` s before, between and after them."""
    return float(sum(faults) + gap * (len(faults) + 1))


def _sleep_until(t: float) -> None:
    time.sleep(max(0.0, t - time.monotonic()))


def _link_figures(out: dict, report, bag: Path, duration: float) -> None:
    """Round trip and periods from /diagnostics and the bag; per-fault figures."""
    from rollservo_msgs_util.bag import BagReader
    from rollservo_msgs_util.bag.report import fail_safe_onsets, plant_statuses
    from rollservo_msgs_util.bag.series import stamp_origin_ns

    reader = BagReader(bag)
    statuses = plant_statuses(reader)
    rtt = [
        (float(v["round_trip_us_p50"]), float(v["round_trip_us_p99"]))
        for _, v in statuses
        if v.get("running") == "true"
        and "round_trip_us_p50" in v
        and v["round_trip_us_p50"] not in ("nan", "inf")
    ]
    if rtt:  # the 1 s windows of the run, median of each percentile
        out["round_trip_us"] = {
            "p50": float(np.median([r[0] for r in rtt])),
            "p99": float(np.median([r[1] for r in rtt])),
        }
    out["periods_in_band"] = report.periods.fraction_between(800_000, 1_200_000)

    def stamps(topic: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(header stamps, publish times, receive times) of a topic's messages, ns."""
        messages = list(reader.messages([topic]))
        heads = [reader.deserialize(m).header.stamp for m in messages]
        return (
            np.array([h.sec * 10**9 + h.nanosec for h in heads], dtype=np.int64),
            np.array([m.publish_time_ns for m in messages], dtype=np.int64),
            np.array([m.log_time_ns for m in messages], dtype=np.int64),
        )

    # when the plant sent each answered sample (its rmw source time, this host's clock):
    # a stamp is t0 + k T, which the wall clock drifts from over a run
    position_stamps, position_sent, _ = stamps(topics.POSITION)
    order = np.argsort(position_stamps)
    # when each command left the controller (its host's rmw source time; the namespaces
    # share one clock) and reached the recorder beside the plant
    command_stamps, command_sent, command_received = stamps(topics.COMMAND)
    at = np.clip(np.searchsorted(position_stamps[order], command_stamps), 0, len(order) - 1)
    answered_sent = np.where(
        position_stamps[order][at] == command_stamps, position_sent[order][at], -1
    )
    t0 = stamp_origin_ns(report.info)
    series = report.series
    e = np.abs(series["x"] - series["x_d"])
    # each fault's window: from the link going down to 1 s after it is back
    outages = [(f["down_ns"], f["up_ns"] + 1_000_000_000) for f in out["faults"]]
    onsets = fail_safe_onsets(statuses)
    fail_safe = [(t, v.get("fail_safe") == "true") for t, v in statuses]
    # a fail-safe that no outage explains: a stall of this host (commands stopped for more
    # than the command timeout with the link up); t_s is when the commands stopped
    out["host_stalls"] = [
        {"t_s": (t - t0) * 1e-9 - float(age) * 1e-3, "command_age_ms": float(age)}
        for t, age in onsets
        if not any(a <= t <= b for a, b in outages)
    ]
    # the tracking error the link is answerable for: after settle, without the 0.5 s that
    # follow each stall of the host (a single-process stall on this VM, docs/benchmarks.md
    # "Long runs")
    settled = series.t >= series.t[0] + out["metrics"]["settle_time_after_s"]
    for stall in out["host_stalls"]:
        settled &= ~((series.t >= stall["t_s"]) & (series.t < stall["t_s"] + 0.5))
    out["max_abs_error_outside_stalls_um"] = (
        float(e[settled].max() * 1e6) if settled.any() else float("nan")
    )
    for i, fault in enumerate(out["faults"]):
        down, up = fault["down_ns"], fault["up_ns"]
        window_end = outages[i][1]
        # commands that crossed while the link was down: sent after it went down and
        # received beside the plant before it was back. Only a path other than the veth
        # carries one
        through = (command_sent > down) & (command_received < up)
        fault["commands_during_outage"] = int(np.count_nonzero(through))
        fault["through_after_down_us"] = [  # (sent, received) - down of the first few
            (int(sent - down) // 1000, int(received - down) // 1000)
            for sent, received in zip(command_sent[through][:5], command_received[through][:5])
        ]
        # samples the plant sent while the link was down and the controller answered all
        # the same, (sample sent, answer received) - down: an answer received after the
        # link was back is a late delivery, not a crossing (CI had one in a 50 ms outage)
        late = (answered_sent > down) & (answered_sent < up)
        fault["late_answers"] = [  # (sample sent, answer received) - down
            (int(sent - down) // 1000, int(received - down) // 1000)
            for sent, received in zip(answered_sent[late][:5], command_received[late][:5])
        ]
        on = [age for t, age in onsets if down <= t <= window_end]
        fault["fail_safe"] = any(is_on and down <= t <= window_end for t, is_on in fail_safe)
        fault["fail_safe_events"] = len(on)
        fault["fail_safe_latency_ms"] = on[0] if on else float("nan")
        off = [t for t, is_on in fail_safe if not is_on and t > up]
        fault["recovered_after_s"] = (off[0] - up) * 1e-9 if off else float("nan")
        # from 0.5 s after the loop is back (the fail-safe cleared) to the next fault: the
        # next outage or stall of the host, whose cost is not this fault's
        back = fault["recovered_after_s"] if math.isfinite(fault["recovered_after_s"]) else 0.0
        start = (up - t0) * 1e-9 + back + 0.5
        end = min(
            [(f["down_ns"] - t0) * 1e-9 for f in out["faults"][i + 1 :]]
            + [s["t_s"] for s in out["host_stalls"] if s["t_s"] > start]
            + [duration]
        )
        window = (series.t >= start) & (series.t < end)
        fault["max_abs_error_after_um"] = (
            float(e[window].max() * 1e6) if window.any() else float("nan")
        )


# -- outside: set up, run, print ----------------------------------------------------------


def run(
    hosts: TwoHosts | None,
    *,
    scenario: str,
    controller: str,
    duration: float,
    faults: list[float],
    domain_id: int,
    udp: bool = True,
    gap: float = 3.0,
    keep: str | None = None,
) -> dict:
    """One rig run (two hosts if `hosts`, else one; `udp`: UDPv4 only, else Fast DDS's
    default, shared memory on one host) in a child process; its result."""
    with tempfile.NamedTemporaryFile("r", suffix=".json") as result:
        argv = [
            sys.executable,
            __file__,
            "--inside",
            result.name,
            "--scenario",
            scenario,
            *(["--keep", keep] if keep else []),
            "--controller",
            controller,
            "--duration",
            str(duration),
            "--domain-id",
            str(domain_id),
            "--gap",
            str(gap),
            "--faults",
            *map(str, faults),
        ]
        udp_only = {"FASTDDS_BUILTIN_TRANSPORTS": topics.UDP_ONLY_TRANSPORTS}
        env = {**os.environ, **(udp_only if udp else {})}
        if hosts is not None:
            argv = [
                *hosts.exec_prefix(hosts.a),
                *argv,
                "--controller-ns",
                hosts.b,
                "--veth",
                hosts.veth_a,
            ]
        proc = subprocess.run(
            argv, env=env, capture_output=True, text=True, timeout=duration * 3 + 120
        )
        if proc.returncode != 0:
            raise RuntimeError(f"rig run failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
        return json.loads(Path(result.name).read_text())


def _print(name: str, r: dict) -> None:
    m = r["metrics"]
    rtt = r.get("round_trip_us", {})
    print(
        f"{name}: start to ready {r['start_to_ready_s']:.2f} s, round trip p50 "
        f"{rtt.get('p50', float('nan')):.0f} / p99 {rtt.get('p99', float('nan')):.0f} us, "
        f"periods in band {r['periods_in_band'] * 100:.2f} %, max |e| after settle "
        f"{m['max_abs_error_after_settle_m'] * 1e6:.3f} um, fail-safe events "
        f"{r['health']['fail_safe_events']}"
    )
    for stall in r["host_stalls"]:
        print(
            f"  stall of the host (no outage): no command for {stall['command_age_ms']:.1f} "
            f"ms from t = {stall['t_s']:.3f} s, fail-safe; max |e| after settle without "
            f"0.5 s after each stall {r['max_abs_error_outside_stalls_um']:.3f} um"
        )
    for f in r["faults"]:
        print(
            f"  link down {f['length_s'] * 1e3:g} ms: fail-safe {f['fail_safe']} after "
            f"{f['fail_safe_latency_ms']:.1f} ms (command age; {f['fail_safe_events']} "
            f"event(s) up to 1 s after the link is back), commands through while "
            f"down {f['commands_during_outage']}, answers to samples sent while down "
            f"{len(f['late_answers'])}, cleared {f['recovered_after_s']:.3f} s "
            f"after link up, max |e| after recovery {f['max_abs_error_after_um']:.3f} um"
        )


def _length(s: float) -> str:
    return f"{s * 1e3:g} ms" if s < 1.0 else f"{s:g} s"


def render(args, results: dict, steal: float | None) -> str:
    """The figures printed above as the page's section (`_page`): one row per
    configuration, then the link faults, one row per outage length (" / " between runs of
    the same length, in order)."""
    names = {
        "one_host_shm": "one host, shared memory",
        "one_host_udp": "one host, UDPv4 loopback",
        "two_hosts": "two hosts over the veth",
    }
    rows = []
    for key, name in names.items():
        if key not in results:
            continue
        r = results[key]
        rtt = r.get("round_trip_us", {})
        rows.append(
            [
                name,
                f"{r['start_to_ready_s']:.2f} s",
                f"{rtt.get('p50', float('nan')):.0f} / {rtt.get('p99', float('nan')):.0f} µs",
                f"{r['periods_in_band'] * 100:.2f} %",
                f"{r['metrics']['max_abs_error_after_settle_m'] * 1e6:.3f} µm",
                r["health"]["fail_safe_events"],
                len(r["host_stalls"])
                if not r["host_stalls"]
                else f"{len(r['host_stalls'])} (max |e| after settle "
                f"without 0.5 s after each: {r['max_abs_error_outside_stalls_um']:.3f} µm)",
            ]
        )
    parts = [
        _page.header(steal),
        f"`{args.scenario}`, `{args.controller}`, {args.duration:g} s runs. Start → ready is "
        f"the launcher's: process start, numba warm-up, discovery and matching; a stall of "
        f"the host is a fail-safe without an outage.",
        _page.table(
            [
                "",
                "start → ready",
                "round trip p50 / p99",
                "periods within T ± 20 %",
                "max |e| after settle",
                "fail-safe events",
                "stalls of the host",
            ],
            rows,
        ),
    ]
    faults = results.get("link_faults", {}).get("faults", [])
    if faults:
        by_length: dict[float, list[dict]] = {}
        for f in faults:
            by_length.setdefault(f["length_s"], []).append(f)

        def cells(fs, fmt) -> str:
            return " / ".join(fmt(f) for f in fs)

        parts += [
            f"Link faults, one run (`ip link set <veth A> down`, up again after the outage; "
            f"{args.gap:g} s apart). Fail-safe after: the command age when the plant "
            f"de-energised the valve.",
            _page.table(
                [
                    "outage",
                    "fail-safe after (command age)",
                    "commands through while down",
                    "commands answering a sample sent while down",
                    "fail-safe cleared after link up",
                    "max |e| from 0.5 s after that to the next fault",
                ],
                [
                    [
                        _length(length),
                        cells(fs, lambda f: f"{f['fail_safe_latency_ms']:.1f}") + " ms",
                        cells(fs, lambda f: f"{f['commands_during_outage']}"),
                        cells(fs, lambda f: f"{len(f['late_answers'])}"),
                        cells(fs, lambda f: f"{f['recovered_after_s'] * 1e3:.0f}") + " ms",
                        cells(fs, lambda f: f"{f['max_abs_error_after_um']:.3f}") + " µm",
                    ]
                    for length, fs in by_length.items()
                ],
            ),
        ]
        stalls = results["link_faults"]["host_stalls"]
        if stalls:
            parts.append(
                f"Stalls of the host in the fault run (a fail-safe without an "
                f"outage): {len(stalls)}, at t = "
                + ", ".join(f"{st['t_s']:.3f} s" for st in stalls)
                + "."
            )
    return "\n\n".join(parts)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default="no_load_sine")
    ap.add_argument("--controller", default="ntsmc_adrc")
    ap.add_argument("--duration", type=float, default=10.0, help="s of each run without faults")
    ap.add_argument(
        "--faults",
        type=float,
        nargs="*",
        default=[0.05, 0.5, 5.0],
        help="link-down lengths, s, one after the other in the last run",
    )
    ap.add_argument(
        "--gap", type=float, default=3.0, help="s before, between and after the faults"
    )
    ap.add_argument(
        "--no-shm", action="store_true", help="skip the one-host run with shared memory"
    )
    ap.add_argument("--json", help="also write every result here")
    ap.add_argument("--keep", help="keep the last run's bag and logs in this directory")
    ap.add_argument("--domain-id", type=int, default=61)
    ap.add_argument("--inside", help=argparse.SUPPRESS)
    ap.add_argument("--controller-ns", help=argparse.SUPPRESS)
    ap.add_argument("--veth", help=argparse.SUPPRESS)
    _page.add_flag(ap)
    args = ap.parse_args()
    steal0 = _page.steal_s()
    if args.inside:
        Path(args.inside).write_text(json.dumps(_inside(args), default=str))
        return 0
    why = can_make_namespaces()
    if why:
        print(f"two_hosts: {why}", file=sys.stderr)
        return 2
    common = dict(
        scenario=args.scenario, controller=args.controller, domain_id=args.domain_id, gap=args.gap
    )
    results = {}
    if not args.no_shm:
        results["one_host_shm"] = run(None, faults=[], udp=False, duration=args.duration, **common)
        _print("one host (shared memory)", results["one_host_shm"])
    results["one_host_udp"] = run(None, faults=[], duration=args.duration, **common)
    _print("one host (UDPv4 loopback)", results["one_host_udp"])
    with TwoHosts() as hosts:
        results["two_hosts"] = run(hosts, faults=[], duration=args.duration, **common)
        _print("two hosts (veth)", results["two_hosts"])
        if args.faults:
            results["link_faults"] = run(
                hosts,
                faults=args.faults,
                keep=args.keep,
                duration=fault_run_duration(args.faults, args.gap),
                **common,
            )
            _print("two hosts, link faults", results["link_faults"])
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1, default=str))
    if args.write_docs is not None:
        _page.write_section(
            _page.section_name(__file__, args.write_docs),
            render(args, results, _page.steal_since(steal0)),
        )
    return 0


if __name__ == "__main__":
    with contextlib.suppress(KeyboardInterrupt):
        sys.exit(main())
