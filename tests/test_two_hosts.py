"""Two hosts for real: the plant (and the launcher, the recorder) in network namespace A,
the controller in namespace B, joined only by a veth pair, all DDS traffic UDPv4 over it.

Runs ``bench/two_hosts.py`` (which makes and always removes the namespaces) and checks
what it measured: the loop over the link, nothing crossing a downed link, the plant's
fail-safe within its command timeout on every outage, and recovery without a restart.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import reserve_domain

pytestmark = pytest.mark.ros  # starts ROS processes (tests/conftest.py)

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT / "bench" / "two_hosts.py"
FAULTS = (0.05, 0.5, 5.0)


def _why_not() -> str | None:
    if os.geteuid() != 0:
        return "needs root to create network namespaces (ip netns add)"
    probe = subprocess.run(
        ["ip", "netns", "add", f"rsprobe{os.getpid()}"], capture_output=True, text=True
    )
    if probe.returncode != 0:
        return f"cannot create network namespaces here: {probe.stderr.strip()}"
    subprocess.run(["ip", "netns", "delete", f"rsprobe{os.getpid()}"], capture_output=True)
    return None


def _bench(out: Path) -> dict:
    with reserve_domain() as domain:
        proc = subprocess.run(
            [
                sys.executable,
                str(BENCH),
                "--no-shm",
                "--duration",
                "6",
                "--gap",
                "3",
                "--faults",
                *map(str, FAULTS),
                "--domain-id",
                str(domain),
                "--json",
                str(out),
            ],
            capture_output=True,
            text=True,
            timeout=600,
        )
    print(proc.stdout)
    assert proc.returncode == 0, proc.stderr[-3000:]
    names = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    left = [n for n in names.split("\n") if n.startswith(("rsA", "rsB"))]
    assert not left, left  # the bench removed its namespaces
    return json.loads(out.read_text())


@pytest.fixture(scope="module")
def measured(tmp_path_factory):
    """The bench's figures. A fail-safe in a run without outages is a stall of this host,
    not of the link (docs/benchmarks.md "Long runs": a few in 10 minutes; the bench lists them as
    ``host_stalls``): such a measurement is taken once more, and the second one counts."""
    why = _why_not()
    if why:
        pytest.skip(why)
    out = tmp_path_factory.mktemp("two_hosts")
    result = _bench(out / "first.json")
    if result["one_host_udp"]["host_stalls"] or result["two_hosts"]["host_stalls"]:
        print("a stall of the host in a run without outages: measured again")
        result = _bench(out / "second.json")
    return result


@pytest.mark.realtime
def test_the_loop_runs_over_the_link_as_well_as_on_one_host(measured):
    one, two = measured["one_host_udp"], measured["two_hosts"]
    assert two["two_hosts"] and not one["two_hosts"]
    assert len(two["host_stalls"]) <= 1, two["problems"]  # the host's rate, not the link's
    assert two["loss"] and all(c["lost"] == 0 for c in two["loss"].values()), two["loss"]
    # what the link costs the loop is its round trip: the veth's hop adds tens of us to the
    # loopback's ~500 (p50 over the link 488-532 us, one host 429-535 us, 4 runs here). The
    # plant's periods in band are its timer's, which the host's load moves: 70.7-92.6 % on
    # one host and 73.9-89.2 % over the link in 6 s runs at 29-96 ms/s of steal (CI failed
    # once on 81.8 against 90.5 %): printed by the bench, no evidence about the link
    assert two["round_trip_us"]["p50"] <= 1.5 * one["round_trip_us"]["p50"], (
        two["round_trip_us"],
        one["round_trip_us"],
    )
    # the link does not cost tracking: max |e| 0.006 um over the link and on one host (2 runs)
    e_one = one["max_abs_error_outside_stalls_um"]
    e_two = two["max_abs_error_outside_stalls_um"]
    assert e_two <= 1.5 * e_one, (e_two, e_one)


@pytest.mark.realtime
@pytest.mark.parametrize("index", range(len(FAULTS)))
def test_a_downed_link_passes_nothing_puts_the_plant_in_fail_safe_and_recovers(measured, index):
    run = measured["link_faults"]
    fault = run["faults"][index]
    assert fault["length_s"] == FAULTS[index]
    assert fault["commands_during_outage"] == 0, fault  # proof the traffic is on the veth
    assert fault["fail_safe"], fault
    timeout_ms = 20.0  # the plant's command_timeout_s
    assert timeout_ms <= fault["fail_safe_latency_ms"] <= timeout_ms + 20.0, fault
    assert math.isfinite(fault["recovered_after_s"]) and fault["recovered_after_s"] < 0.5, (
        fault
    )  # no restart; the link's ARP retry is 50 ms (bench/two_hosts.py)
    # tracking is back 0.5 s after the fail-safe clears: measured 0.006-0.010 um after
    # outages of 0.05-5 s (2 runs), 0.006 um on one host without any
    one = measured["one_host_udp"]["max_abs_error_outside_stalls_um"]
    assert fault["max_abs_error_after_um"] <= 2.5 * one, (fault, one)
