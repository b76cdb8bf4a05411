"""The suite on both cores (pytest-xdist, ``-n 2``) without a timing test sharing the
machine: a readers-writer lock across the workers (``fcntl.flock`` on files in the temp
directory).

A test of a module that judges the wall clock (it has a ``realtime`` test: its module
fixtures may measure too) holds the lock exclusively from before its fixtures are set up
until they are torn down; every other test holds it shared. So while a realtime module
runs, the other worker waits, and two realtime tests never overlap; everything else runs
two at a time. A turnstile lock keeps a waiting exclusive holder from being starved by a
stream of shared ones. Several pytest runs on one host share the lock too.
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

    def __init__(self) -> None:
        self.exclusive_modules: set[str] = set()
        self._held: int | None = None

    def pytest_collection_modifyitems(self, items: list[pytest.Item]) -> None:
        self.exclusive_modules = {
            item.module.__name__
            for item in items
            if item.get_closest_marker("realtime") is not None and item.module is not None
        }

    def exclusive(self, item: pytest.Item) -> bool:
        """Whether `item` needs the machine to itself."""
        module = getattr(item, "module", None)
        return module is not None and module.__name__ in self.exclusive_modules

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
        turnstile = os.open(TURNSTILE, os.O_RDWR | os.O_CREAT, 0o600)
        try:
            fcntl.flock(turnstile, fcntl.LOCK_EX)
            main = os.open(MAIN_LOCK, os.O_RDWR | os.O_CREAT, 0o600)
            fcntl.flock(main, fcntl.LOCK_EX if exclusive else fcntl.LOCK_SH)
            self._held = main
        finally:
            os.close(turnstile)  # closing releases it

    def _release(self) -> None:
        if self._held is not None:
            os.close(self._held)
            self._held = None
