"""`realtime_retry`: a failed realtime test is run once more after the rest; its result
is the re-run's; a failure on a contended host is unjudged, at most two of them.

Each test runs pytest on a small suite of its own (pytester) with the plugin reading a
fake steal counter: `steal(s)` inside an inner test makes the host steal s seconds.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

TESTS = Path(__file__).resolve().parent
CONFTEST = """
import os
import pytest
from realtime_retry import RealtimeRetry

STOLEN = [0.0]

def steal(seconds):
    STOLEN[0] += seconds

@pytest.fixture
def log(tmp_path_factory):
    path = tmp_path_factory.getbasetemp() / "order.txt"
    def write(text):
        with open(path, "a") as f:
            f.write(text + "\\n")
    return write

def pytest_configure(config):
    config.addinivalue_line("markers", "realtime: wall clock")
    config.pluginmanager.register(RealtimeRetry(lambda: STOLEN[0]), "realtime_retry")
"""


@pytest.fixture
def suite(pytester):
    pytester.makeconftest(CONFTEST)
    return pytester


def _order(pytester) -> list[str]:
    return (pytester.path.parent / "basetemp" / "order.txt").read_text().split()


def _run(pytester, source: str):
    pytester.makepyfile(test_inner=source)
    return pytester.runpytest(
        "-p", "no:cacheprovider", f"--basetemp={pytester.path.parent / 'basetemp'}"
    )


def test_a_realtime_test_that_fails_on_a_quiet_host_fails_the_run(suite):
    result = _run(
        suite,
        """
import pytest

@pytest.mark.realtime
def test_slow():
    assert False, "too slow"
""",
    )
    assert result.ret == pytest.ExitCode.TESTS_FAILED
    assert result.parseoutcomes() == dict(failed=1, rerun=1)
    result.stdout.fnmatch_lines(
        [
            "*test_slow: first: failed, host steal 0.0 ms/s "
            "(AssertionError: too slow*); re-run: failed, host steal "
            "0.0 ms/s (AssertionError: too slow*"
        ]
    )


def test_one_that_fails_once_and_passes_the_re_run_after_the_rest_passes_and_is_listed(suite):
    result = _run(
        suite,
        """
import pytest

TRIES = []

@pytest.mark.realtime
def test_flaky(log):
    TRIES.append(1)
    log("flaky")
    assert len(TRIES) > 1, "late ticks"

def test_later(log):
    log("later")
""",
    )
    assert result.ret == pytest.ExitCode.OK
    assert result.parseoutcomes() == dict(passed=2, rerun=1)
    assert _order(suite) == ["flaky", "later", "flaky"]
    result.stdout.fnmatch_lines(
        ["*realtime tests run twice*", "*test_flaky: first: failed*late ticks*; re-run: passed*"]
    )


def test_a_re_run_that_fails_on_a_contended_host_is_unjudged_and_said_in_the_last_line(suite):
    result = _run(
        suite,
        """
import pytest
from conftest import steal

@pytest.mark.realtime
def test_contended():
    steal(0.5)
    assert False
""",
    )
    assert result.ret == pytest.ExitCode.OK
    assert result.parseoutcomes() == dict(rerun=1, unjudged=1)
    assert "1 unjudged" in result.stdout.lines[-1]
    result.stdout.fnmatch_lines(
        [
            "*re-run: failed, host steal 500.0 ms/s*",
            "1 realtime test(s) failed twice*not judged (at most 2*",
        ]
    )


def test_more_than_two_unjudged_tests_fail_the_run(suite):
    result = _run(
        suite,
        """
import pytest
from conftest import steal

@pytest.mark.realtime
@pytest.mark.parametrize("case", range(3))
def test_contended(case):
    steal(0.5)
    assert False
""",
    )
    assert result.ret == pytest.ExitCode.TESTS_FAILED
    assert result.parseoutcomes() == dict(rerun=3, unjudged=3)
    result.stdout.fnmatch_lines(["3 realtime test(s) failed twice*the run fails: more than 2)"])


def test_a_realtime_setup_error_is_neither_re_run_nor_excused(suite):
    result = _run(
        suite,
        """
import pytest
from conftest import steal

@pytest.fixture
def rig(log):
    log("setup")
    steal(0.5)
    raise RuntimeError("rig never got ready")

@pytest.mark.realtime
def test_needs_rig(rig):
    pass
""",
    )
    assert result.ret == pytest.ExitCode.TESTS_FAILED
    assert result.parseoutcomes() == dict(errors=1)
    assert _order(suite) == ["setup"]


def test_a_test_not_marked_realtime_is_never_re_run(suite):
    result = _run(
        suite,
        """
from conftest import steal

def test_logic(log):
    log("logic")
    steal(0.5)
    assert False
""",
    )
    assert result.ret == pytest.ExitCode.TESTS_FAILED
    assert result.parseoutcomes() == dict(failed=1)
    assert _order(suite) == ["logic"]


def test_on_two_workers_a_contended_rerun_is_unjudged_in_the_last_line(suite, monkeypatch):
    # the inner run's processes import the plugin from here
    monkeypatch.setenv(
        "PYTHONPATH",
        os.pathsep.join([str(TESTS), *os.environ.get("PYTHONPATH", "").split(os.pathsep)]),
    )
    suite.makepyfile(
        test_inner="""
import pytest
from conftest import steal

@pytest.mark.realtime
def test_contended():
    steal(0.5)
    assert False

RUNS = []

@pytest.mark.realtime
def test_flaky():
    RUNS.append(1)
    assert len(RUNS) > 1

def test_plain():
    pass
"""
    )
    result = suite.runpytest_subprocess(
        "-n", "2", "-p", "no:cacheprovider", f"--basetemp={suite.path.parent / 'basetemp'}"
    )
    assert result.ret == pytest.ExitCode.OK
    assert "2 passed, 2 rerun, 1 unjudged" in result.stdout.lines[-1]
    result.stdout.fnmatch_lines(["*test_contended: first: failed*re-run: failed*"])
    result.stdout.fnmatch_lines(["*test_flaky: first: failed*re-run: passed*"])
