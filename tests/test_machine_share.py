"""`machine_share`: which tests hold the machine exclusively, and that they do.

Each test runs pytest on a small suite of its own (pytester) with the plugin's lock files in
the inner suite's directory (the outer suite holds the host's). An inner test finds out how
it holds the lock by asking for it shared without blocking: refused while held exclusively.
"""

from __future__ import annotations

import pytest

CONFTEST = """
import fcntl
import os
from pathlib import Path

import pytest
from machine_share import MachineShare

LOCK_DIR = Path(__file__).parent

@pytest.fixture
def held(request):
    def write():
        probe = os.open(request.config.pluginmanager.get_plugin("machine_share").main_lock,
                        os.O_RDWR)
        try:
            fcntl.flock(probe, fcntl.LOCK_SH | fcntl.LOCK_NB)
            how = "shared"
        except BlockingIOError:
            how = "exclusive"
        finally:
            os.close(probe)
        with open(LOCK_DIR / "held.txt", "a") as f:
            f.write(f"{request.node.name} {how}\\n")
    return write

def pytest_configure(config):
    config.addinivalue_line("markers", "realtime: wall clock")
    config.pluginmanager.register(MachineShare(LOCK_DIR), "machine_share")
"""


def _held(pytester, source: str) -> dict[str, str]:
    pytester.makeconftest(CONFTEST)
    pytester.makepyfile(test_inner=source)
    result = pytester.runpytest("-p", "no:cacheprovider")
    assert result.ret == pytest.ExitCode.OK, result.stdout.str()
    lines = (pytester.path / "held.txt").read_text().split("\n")
    return dict(line.split() for line in lines if line)


def test_a_realtime_test_holds_the_machine_and_a_plain_one_shares_it(pytester):
    held = _held(
        pytester,
        """
import pytest

@pytest.mark.realtime
def test_timed(held, tmp_path_factory):
    held()

def test_plain(held, tmp_path_factory):
    held()
""",
    )
    assert held == {"test_timed": "exclusive", "test_plain": "shared"}


def test_a_test_reading_a_realtime_tests_module_fixture_holds_the_machine_too(pytester):
    held = _held(
        pytester,
        """
import pytest

@pytest.fixture(scope="module")
def run():
    return "a rig run"

@pytest.fixture(scope="module")
def other():
    return "another run"

def test_reads_the_run_first(held, run):
    held()

@pytest.mark.realtime
def test_times_the_run(held, run):
    held()

def test_reads_another_run(held, other):
    held()
""",
    )
    assert held == {
        "test_reads_the_run_first": "exclusive",
        "test_times_the_run": "exclusive",
        "test_reads_another_run": "shared",
    }


def test_a_function_fixture_of_the_same_name_is_not_shared(pytester):
    held = _held(
        pytester,
        """
import pytest

@pytest.fixture
def run():
    return "a rig run of this test's own"

@pytest.mark.realtime
def test_times_its_run(held, run):
    held()

def test_reads_its_run(held, run):
    held()
""",
    )
    assert held == {"test_times_its_run": "exclusive", "test_reads_its_run": "shared"}
