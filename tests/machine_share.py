"""The suite on both cores (pytest-xdist, ``-n 2``) without a timing test sharing the
machine: a readers-writer lock across the workers (``fcntl.flock`` on files in the temp
directory).

An exclusive test holds the lock exclusively from before its fixtures are set up until
they are torn down; every other test holds it shared. A test is exclusive if it judges
the wall clock (marked ``realtime``) or if it uses a fixture wider than a function (class,
module, package, session) that a realtime test uses too: such a fixture (a rig run that
realtime tests read) may be set up or torn down inside that test's own setup or teardown.
So while an exclusive test runs, the other worker waits, and two exclusive tests never
overlap; everything else runs two at a time. A turnstile lock keeps a waiting exclusive
holder from being starved by a stream of shared ones. Several pytest runs on one host
share the lock too.
"""

from __future__ import annotations

import fcntl
import os
import tempfile
from pathlib import Path

import pytest

LOCK_DIR = Path(tempfile.gettempdir())
MAIN_LOCK = LOCK_DIR / f"rollservo-tests-{os.getuid()}.lock"
TURNSTILE = LOCK_DIR / f"rollservo-tests-{os.getuid()}.turnstile"


class MachineShare:
    """The plugin (registered by ``tests/conftest.py``)."""

    def __init__(self, lock_dir: Path = LOCK_DIR) -> None:
        self.main_lock = lock_dir / MAIN_LOCK.name
        self.turnstile = lock_dir / TURNSTILE.name
        self.exclusive_ids: set[str] = set()
        self._held: int | None = None

    def pytest_collection_modifyitems(self, items: list[pytest.Item]) -> None:
        realtime = [item for item in items if item.get_closest_marker("realtime") is not None]
        shared = set().union(*map(_wide_fixtures, realtime))
        self.exclusive_ids = {item.nodeid for item in realtime} | {
            item.nodeid for item in items if _wide_fixtures(item) & shared
        }

    def exclusive(self, item: pytest.Item) -> bool:
        """Whether `item` needs the machine to itself."""
        return item.nodeid in self.exclusive_ids

    @pytest.hookimpl(wrapper=True, tryfirst=True)
    def pytest_runtest_setup(self, item: pytest.Item):
        self._acquire(exclusive=self.exclusive(item))
        return (yield)

    @pytest.hookimpl(wrapper=True, trylast=True)
    def pytest_runtest_teardown(self, item: pytest.Item, nextitem: pytest.Item | None):
        try:
            return (yield)
        finally:
            self._release()

    def _acquire(self, *, exclusive: bool) -> None:
        if self._held is not None:  # (a setup that failed before its teardown)
            self._release()
        turnstile = os.open(self.turnstile, os.O_RDWR | os.O_CREAT, 0o600)
        try:
            fcntl.flock(turnstile, fcntl.LOCK_EX)
            main = os.open(self.main_lock, os.O_RDWR | os.O_CREAT, 0o600)
            fcntl.flock(main, fcntl.LOCK_EX if exclusive else fcntl.LOCK_SH)
            self._held = main
        finally:
            os.close(turnstile)  # closing releases it

    def _release(self) -> None:
        if self._held is not None:
            os.close(self._held)
            self._held = None


def _wide_fixtures(item: pytest.Item) -> set[tuple[str, str]]:
    """(defining node id, name) of the fixtures wider than a function that `item` uses,
    of this suite's own (pytest's and plugins' have no node id: ``tmp_path_factory``)."""
    info = getattr(item, "_fixtureinfo", None)  # (none on non-python items)
    if info is None:
        return set()
    return {
        (fixturedef.baseid, fixturedef.argname)
        for name in info.names_closure
        for fixturedef in info.name2fixturedefs.get(name, ())[-1:]
        if fixturedef.scope != "function" and fixturedef.baseid
    }
