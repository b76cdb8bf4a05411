"""Pytest plugin: a failed ``realtime`` test is run once more, alone, after the rest.

A ``realtime`` test judges the wall clock, which this VM's host takes away when its other
guests are busy (CPU *steal* in /proc/stat: 1-10 ms/s when quiet, 100-900 ms/s when not).
So a realtime test that fails in its call is not reported failed at once: it is reported
``RERUN`` and run again after every other test has finished, when nothing else of the
suite runs. Its result is the re-run's:

- the re-run passes: the test passes (the first failure is listed with both outcomes);
- the re-run fails on a quiet host: the test fails;
- the re-run fails while the host stole more than `CONTENDED_STEAL_S_PER_S` (measured for
  that test alone, from its setup to its end): ``UNJUDGED`` — no evidence either way. The
  run's last line counts them, and more than `MAX_UNJUDGED` fail the run.

A setup error is never re-run or excused, nor is any test not marked ``realtime``. The
terminal summary lists every re-run with both outcomes and the steal of each.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import pytest

CONTENDED_STEAL_S_PER_S = 0.05
"""CPU steal per second of wall time (all CPUs) beyond which a realtime result is void."""
MAX_UNJUDGED = 2
"""More realtime tests than this that cannot be judged fail the run."""
MIN_WINDOW_S = 1.0
"""Steal is averaged over at least this long: one 10 ms steal tick in a 0.1 s test is not
a contended host."""


def host_steal_s() -> float:
    """CPU time the hypervisor has given to other guests since boot (all CPUs), s."""
    with open("/proc/stat") as f:
        fields = f.readline().split()  # cpu user nice system idle iowait irq softirq steal
    return int(fields[8]) / os.sysconf("SC_CLK_TCK")


def _xdist_worker(session: pytest.Session):
    """The pytest-xdist worker's interactor of this process (None if not a worker)."""
    if not hasattr(session.config, "workerinput"):
        return None
    return next(
        (p for p in session.config.pluginmanager.get_plugins() if hasattr(p, "item_index")),
        None,
    )


@dataclass
class Attempt:
    """One run of a realtime test: its outcome and the host steal while it ran."""

    outcome: str
    steal_s_per_s: float
    failure: str = ""


@dataclass
class Record:
    """The attempts of one realtime test that failed its first run."""

    nodeid: str
    attempts: list[Attempt] = field(default_factory=list)


_START = pytest.StashKey[tuple[float, float]]()
_ATTEMPT = "realtime_attempt"  # user property: (host steal s/s, first failure line)


class RealtimeRetry:
    """The plugin (registered by ``tests/conftest.py``); `steal_s` reads the host's steal
    counter, s (a fake one in the plugin's own tests)."""

    def __init__(self, steal_s: Callable[[], float] = host_steal_s) -> None:
        self.steal_s = steal_s
        self.pending: list[pytest.Item] = []
        self.records: dict[str, Record] = {}
        self.unjudged: list[str] = []
        self.rerunning = False

    # -- measurement ----------------------------------------------------------------------
    def _steal_rate(self, item: pytest.Item) -> float:
        t0, steal0 = item.stash[_START]
        elapsed = max(time.monotonic() - t0, MIN_WINDOW_S)
        return (self.steal_s() - steal0) / elapsed

    @pytest.hookimpl(tryfirst=True)
    def pytest_runtest_setup(self, item: pytest.Item) -> None:
        if item.get_closest_marker("realtime") is not None:
            item.stash[_START] = (time.monotonic(), self.steal_s())

    # -- verdicts (where the test runs: a pytest-xdist worker, or this process) -----------
    @pytest.hookimpl(wrapper=True)
    def pytest_runtest_makereport(self, item: pytest.Item, call: pytest.CallInfo):
        report = yield
        if report.when != "call" or _START not in item.stash:
            return report
        rate = self._steal_rate(item)
        failure = call.excinfo.exconly().splitlines()[0][:300] if report.failed else ""
        if not self.rerunning:
            if report.failed:
                self.pending.append(item)
                report.outcome = "rerun"
        elif report.failed and rate > CONTENDED_STEAL_S_PER_S:
            report.outcome = "unjudged"
        # what the summary needs, in the report (it travels from a worker to the controller)
        report.user_properties.append((_ATTEMPT, (rate, failure)))
        return report

    # -- the record (where the reports are logged: the controller under pytest-xdist) ------
    def pytest_runtest_logreport(self, report) -> None:
        attempt = dict(report.user_properties).get(_ATTEMPT) if report.when == "call" else None
        if attempt is None:
            return
        rate, failure = attempt
        if report.outcome == "rerun":
            self.records[report.nodeid] = Record(report.nodeid)
        record = self.records.get(report.nodeid)
        if record is None:  # passed the first time: nothing to record
            return
        record.attempts.append(
            Attempt(
                "failed" if report.outcome in ("rerun", "unjudged") else report.outcome,
                rate,
                failure,
            )
        )
        if report.outcome == "unjudged":
            self.unjudged.append(report.nodeid)

    def pytest_report_teststatus(self, report):
        if report.when == "call" and report.outcome == "rerun":
            return "rerun", "R", ("RERUN", {"yellow": True})
        if report.when == "call" and report.outcome == "unjudged":
            return "unjudged", "U", ("UNJUDGED", {"yellow": True})
        return None

    # -- the re-runs, after every other test ------------------------------------------------
    @pytest.hookimpl(wrapper=True)
    def pytest_runtestloop(self, session: pytest.Session):
        result = yield
        if self.pending and not session.shouldstop:
            self.rerunning = True
            items = self.pending
            worker = _xdist_worker(session)
            for item, next_item in zip(items, [*items[1:], None]):
                item._initrequest()  # fresh fixtures: the first run's were torn down
                if worker is not None:  # it sends reports as those of the item it ran last
                    worker.item_index = session.items.index(item)
                item.ihook.pytest_runtest_protocol(item=item, nextitem=next_item)
        return result

    @pytest.hookimpl(tryfirst=True)
    def pytest_sessionfinish(self, session: pytest.Session) -> None:
        if len(self.unjudged) > MAX_UNJUDGED:
            session.exitstatus = pytest.ExitCode.TESTS_FAILED

    def pytest_terminal_summary(self, terminalreporter) -> None:
        if not self.records:
            return
        terminalreporter.section("realtime tests run twice")
        for record in self.records.values():
            runs = "; ".join(
                f"{'first' if i == 0 else 're-run'}: {a.outcome}, host steal "
                f"{a.steal_s_per_s * 1e3:.1f} ms/s" + (f" ({a.failure})" if a.failure else "")
                for i, a in enumerate(record.attempts)
            )
            terminalreporter.write_line(f"{record.nodeid}: {runs}")
        if self.unjudged:
            verdict = (
                f"the run fails: more than {MAX_UNJUDGED}"
                if len(self.unjudged) > MAX_UNJUDGED
                else f"at most {MAX_UNJUDGED} allowed"
            )
            terminalreporter.write_line(
                f"{len(self.unjudged)} realtime test(s) failed twice, the second time on a "
                f"contended host (steal > {CONTENDED_STEAL_S_PER_S * 1e3:.0f} ms/s): "
                f"not judged ({verdict})",
                yellow=True,
                bold=True,
            )
