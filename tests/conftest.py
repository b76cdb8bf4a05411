"""Shared fixtures of the test suite: ROS domain ids, the ``ros`` and ``realtime`` markers.

A ``realtime`` test judges the wall clock; one that fails is run once more after the rest
of the suite, and its result is the re-run's (`realtime_retry`). Every other test passes
or fails as written. The suite runs on two pytest-xdist workers; a realtime test, and one
that shares a module or class fixture with it, has the machine to itself (`machine_share`).

Domain ids: every test that starts ROS processes takes one from `reserve_domain`, which
holds it for as long as the test (or module) needs it, across every pytest process on this
host: a domain d is reserved by binding TCP port ``32768 + d`` (the convention of ROS 2's
``domain_coordinator``, so its users and ours do not collide). Only 1..101: Fast DDS's
ports of domains 102..232 overlap the ephemeral port range. Such a test is marked ``ros``
(its module's ``pytestmark``), and `reserve_domain` refuses a test that is not: so
``-m "not ros"`` is the quick check that starts no ROS process, and it stays that.

A run of the whole suite (no paths given) first fills the numba kernel cache: both parts
of ``python -m rollservo_sim.warm`` side by side, ~110 s on a cold cache here, ~3 s on a warm
one (`pytest_sessionstart`). Otherwise the first test to meet a kernel compiles it, inside
its own time: a realtime test then has the machine to itself while it compiles, and two
workers compile the same kernel.

The example plugin's modules (examples/pd_controller) can be imported in every session,
registered or not: numba's cache index of the compiled loops names its kernel type once a
test has compiled it (`rollservo_controller.kernels`).
"""

from __future__ import annotations

import contextlib
import random
import socket
import subprocess
import sys
import time
from collections.abc import Iterator

import pytest

from plugin_helpers import EXAMPLE_SRC, register_example
from machine_share import MachineShare
from realtime_retry import RealtimeRetry

sys.path.append(str(EXAMPLE_SRC))

pytest_plugins = ["pytester"]  # tests/test_realtime_retry.py runs pytest inside pytest

DOMAIN_IDS = range(1, 102)
PORT_BASE = 32768


_running: list[pytest.Item] = []
"""The test being run (setup, call and teardown, module fixtures included)."""


@pytest.hookimpl(wrapper=True)
def pytest_runtest_protocol(item: pytest.Item, nextitem):  # noqa: ARG001 - hook API
    _running.append(item)
    try:
        return (yield)
    finally:
        _running.pop()


@contextlib.contextmanager
def reserve_domain() -> Iterator[int]:
    """A ROS domain id no other test on this host uses until the block ends; only for a
    test marked ``ros`` (RuntimeError otherwise)."""
    if _running and _running[-1].get_closest_marker("ros") is None:
        raise RuntimeError(
            f"{_running[-1].nodeid} starts ROS processes but is not marked ros: "
            "add pytestmark = pytest.mark.ros to its module"
        )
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
    raise RuntimeError(
        f"every ROS domain id in {DOMAIN_IDS.start}..{DOMAIN_IDS.stop - 1} "
        f"is reserved on this host"
    )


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


def pytest_sessionstart(session: pytest.Session) -> None:
    """Warm the kernel cache before a run of the whole suite (module docstring); in the
    xdist controller, or the only process with ``-n 0``."""
    config = session.config
    if (
        hasattr(config, "workerinput")
        or config.args_source != pytest.Config.ArgsSource.TESTPATHS
        or config.option.collectonly
    ):
        return
    from rollservo_sim.warm import PARTS

    start = time.monotonic()
    procs = [
        subprocess.Popen(
            [sys.executable, "-m", "rollservo_sim.warm", part],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        for part in PARTS
    ]
    outputs = [proc.communicate()[0] for proc in procs]
    reporter = config.pluginmanager.get_plugin("terminalreporter")
    failed = [out for proc, out in zip(procs, outputs) if proc.returncode != 0]
    for out in failed:  # the tests that need those kernels report it too
        reporter.write_line(f"kernel cache warm-up failed:\n{out[-3000:]}", red=True)
    if not failed:
        reporter.write_line(f"kernel cache warmed in {time.monotonic() - start:.0f} s")


def pytest_configure(config) -> None:
    config.addinivalue_line(
        "markers",
        "ros: starts ROS processes or nodes (takes a domain id from reserve_domain); "
        '-m "not ros" is the quick check',
    )
    config.addinivalue_line(
        "markers",
        "realtime: judges the wall clock (rates, latencies, the watchdog's real "
        "timing); a failure is run once more after the rest of the suite",
    )
    config.pluginmanager.register(RealtimeRetry(), "realtime_retry")
    config.pluginmanager.register(MachineShare(), "machine_share")


@pytest.fixture
def pd(monkeypatch: pytest.MonkeyPatch, tmp_path) -> Iterator[str]:
    """The example plugins ``pd`` and ``pd_compiled`` registered (examples/pd_controller)."""
    from rollservo_controller import plugins

    register_example(monkeypatch, tmp_path / "site")
    yield "pd"
    plugins.forget_installed()
