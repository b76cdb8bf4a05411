"""Shared fixtures of the test suite: ROS domain ids, the ``realtime`` marker.

A ``realtime`` test judges the wall clock, which a virtual machine's host takes away when
its other guests are busy (CPU *steal*, /proc/stat; here a quiet host steals 1-10 ms/s,
a busy one 100-900 ms/s, and the loop's timing goes with it). So a realtime test that
fails while the host stole more than `CONTENDED_STEAL_S_PER_S` (measured from its setup
to its end; for a module's shared measurement, the most of any test of the module so far)
is reported as xfail with the figure, not as a pass: its result is no evidence either way.
On a quiet host it passes or fails as written. Lockstep tests are never excused.

Domain ids: every test that starts ROS processes takes one from `reserve_domain`, which
holds it for as long as the test (or module) needs it, across every pytest process on this
host: a domain d is reserved by binding TCP port ``32768 + d`` (the convention of ROS 2's
``domain_coordinator``, so its users and ours do not collide). Only 1..101: Fast DDS's
ports of domains 102..232 overlap the ephemeral port range.
"""

from __future__ import annotations

import contextlib
import os
import random
import socket
import time
from collections.abc import Iterator

import pytest

DOMAIN_IDS = range(1, 102)
PORT_BASE = 32768
CONTENDED_STEAL_S_PER_S = 0.05
"""CPU steal per second of wall time (all CPUs) beyond which a realtime result is void."""


@contextlib.contextmanager
def reserve_domain() -> Iterator[int]:
    """A ROS domain id no other test on this host uses until the block ends."""
    for domain in random.sample(DOMAIN_IDS, len(DOMAIN_IDS)):
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            sock.bind(("127.0.0.1", PORT_BASE + domain))
        except OSError:
            sock.close()
            continue
        try:
            yield domain
        finally:
            sock.close()
        return
    raise RuntimeError(f"every ROS domain id in {DOMAIN_IDS.start}..{DOMAIN_IDS.stop - 1} "
                       f"is reserved on this host")


@pytest.fixture
def domain_id() -> Iterator[int]:
    """A reserved ROS domain id for one test."""
    with reserve_domain() as domain:
        yield domain


@pytest.fixture
def domains() -> Iterator[callable]:
    """Factory of reserved domain ids (several per test), released after the test."""
    with contextlib.ExitStack() as stack:
        yield lambda: stack.enter_context(reserve_domain())


def pytest_configure(config) -> None:
    config.addinivalue_line(
        "markers", "realtime: runs the rig on the wall clock (rates, latency, fail-safe "
        "timing); asserts counts and ordering with generous bounds")


def host_steal_s() -> float:
    """CPU time the hypervisor has given to other guests since boot (all CPUs), s."""
    with open("/proc/stat") as f:
        fields = f.readline().split()  # cpu user nice system idle iowait irq softirq steal
    return int(fields[8]) / os.sysconf("SC_CLK_TCK")


_STEAL_START = pytest.StashKey[tuple[float, float]]()
_module_steal: dict[str, float] = {}
_excused: list[str] = []


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_setup(item):
    item.stash[_STEAL_START] = (time.monotonic(), host_steal_s())
    yield


def _steal_rate(item) -> float:
    """Steal per second since `item`'s setup, folded into its module's most so far."""
    t0, steal0 = item.stash[_STEAL_START]
    rate = (host_steal_s() - steal0) / max(time.monotonic() - t0, 1e-3)
    module = item.nodeid.split("::", 1)[0]
    _module_steal[module] = max(rate, _module_steal.get(module, 0.0))
    return _module_steal[module]


def _watched(item) -> bool:
    return item.get_closest_marker("realtime") is not None and _STEAL_START in item.stash


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    report = outcome.get_result()
    if report.when not in ("setup", "call") or not report.failed or not _watched(item):
        return
    rate = _steal_rate(item)
    if rate > CONTENDED_STEAL_S_PER_S:
        reason = (f"host contended: the hypervisor took {rate * 1e3:.0f} ms/s of CPU "
                  f"(steal > {CONTENDED_STEAL_S_PER_S * 1e3:.0f} ms/s): a wall-clock "
                  f"result here is no evidence")
        report.outcome, report.wasxfail = "skipped", reason
        failed = call.excinfo.exconly().splitlines()[0][:300] if call.excinfo else ""
        _excused.append(f"{item.nodeid}: {reason}; it failed with: {failed}")
    else:
        report.sections.append(("host steal", f"the hypervisor took {rate * 1e3:.1f} ms/s of "
                                f"CPU (excused above {CONTENDED_STEAL_S_PER_S * 1e3:.0f})"))


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_teardown(item):
    yield
    if _watched(item):
        _steal_rate(item)


def pytest_terminal_summary(terminalreporter) -> None:
    if _excused:
        terminalreporter.section("realtime failures on a contended host (xfail)")
        for line in _excused:
            terminalreporter.write_line(line)
