"""Foundations: parameter specs (`params`), errors, batch helpers (`batch`),
`TimeSeries` (`timeseries`), params-file reading (`config`) and discrete-time
helpers (`discrete`). Imports no other rollservo package.

Importing it also points numba's on-disk cache of compiled kernels at a directory named
after the source of the rollservo packages (`compiled_cache_dir`): numba keys a cached
function by its own file only, while the compiled loops inline kernels from other
files, so an edit there would otherwise run stale machine code. A ``NUMBA_CACHE_DIR``
set by the user is left alone.
"""

from __future__ import annotations

import hashlib
import os
import sys
from pathlib import Path

PACKAGES = (
    "rollservo_core",
    "rollservo_plant",
    "rollservo_controller",
    "rollservo_sim",
    "rollservo_msgs_util",
)


def compiled_cache_dir() -> Path:
    """``$XDG_CACHE_HOME/rollservo/numba/<hash of every rollservo source file>``."""
    root = Path(__file__).resolve().parent.parent
    digest = hashlib.sha256()
    for package in PACKAGES:
        for path in sorted((root / package).rglob("*.py")):
            digest.update(str(path.relative_to(root)).encode())
            digest.update(path.read_bytes())
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "rollservo" / "numba" / digest.hexdigest()[:16]


if "NUMBA_CACHE_DIR" not in os.environ:
    os.environ["NUMBA_CACHE_DIR"] = str(compiled_cache_dir())
    if "numba.core.config" in sys.modules:  # numba imported first: tell it too
        # setattr: a plain ModuleType has no declared CACHE_DIR attribute
        setattr(sys.modules["numba.core.config"], "CACHE_DIR", os.environ["NUMBA_CACHE_DIR"])
