"""Foundations: parameter specs (`params`), errors, batch helpers (`batch`),
`TimeSeries` (`timeseries`), params-file reading (`config`) and discrete-time
helpers (`discrete`). Imports no other rollservo package.

Importing it also points numba's on-disk cache of compiled kernels at a directory named
after the source of the rollservo packages and of the installed controller plugins
(`compiled_cache_dir`): numba keys a cached function by its own file only, while the
compiled loops inline kernels from other files (a plugin's row among them), so an edit
there would otherwise run stale machine code. A ``NUMBA_CACHE_DIR`` set by the user is
left alone.
"""

from __future__ import annotations

import hashlib
import importlib.util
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


PLUGIN_GROUP = "rollservo.controllers"
"""The entry-point group of controller plugins (`rollservo_controller.plugins`)."""


def plugin_modules() -> list[str]:
    """Top-level modules the installed entry points of `PLUGIN_GROUP` name, read from the
    ``entry_points.txt`` of every distribution on ``sys.path`` (a scan ten times faster
    than `importlib.metadata`, for every process's start)."""
    header = f"[{PLUGIN_GROUP}]"
    found: set[str] = set()
    for entry in sys.path:
        try:
            listing = list(os.scandir(entry or "."))
        except OSError:
            continue
        for dist in listing:
            if not dist.name.endswith((".dist-info", ".egg-info")):
                continue
            try:
                text = Path(dist.path, "entry_points.txt").read_text()
            except OSError:
                continue
            if header not in text:
                continue
            section = text.split(header, 1)[1].split("\n[", 1)[0]
            for line in section.splitlines():
                if "=" in line:
                    found.add(line.split("=", 1)[1].strip().split(":")[0].split(".")[0])
    return sorted(found)


def _module_files(name: str) -> list[Path]:
    """The source files of top-level module `name` (a package: all of it), not imported."""
    try:
        spec = importlib.util.find_spec(name)
    except (ImportError, ValueError):
        return []
    if spec is None:
        return []
    if spec.submodule_search_locations:
        return sorted(p for d in spec.submodule_search_locations for p in Path(d).rglob("*.py"))
    return [Path(spec.origin)] if spec.origin and spec.origin.endswith(".py") else []


def compiled_cache_dir() -> Path:
    """``$XDG_CACHE_HOME/rollservo/numba/<hash of the source files>``: every rollservo
    file, and every file of each installed plugin whose source mentions numba (one in plain
    Python compiles nothing: editing it recompiles nothing)."""
    root = Path(__file__).resolve().parent.parent
    digest = hashlib.sha256()
    for package in PACKAGES:
        for path in sorted((root / package).rglob("*.py")):
            digest.update(str(path.relative_to(root)).encode())
            digest.update(path.read_bytes())
    for module in plugin_modules():
        sources = {path: path.read_bytes() for path in _module_files(module)}
        if not any(b"numba" in text for text in sources.values()):
            continue  # a law in plain Python: nothing of it is compiled
        for path, text in sources.items():
            digest.update(str(path).encode())
            digest.update(text)
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "rollservo" / "numba" / digest.hexdigest()[:16]


if "NUMBA_CACHE_DIR" not in os.environ:
    os.environ["NUMBA_CACHE_DIR"] = str(compiled_cache_dir())
    if "numba.core.config" in sys.modules:  # numba imported first: tell it too
        # setattr: a plain ModuleType has no declared CACHE_DIR attribute
        setattr(sys.modules["numba.core.config"], "CACHE_DIR", os.environ["NUMBA_CACHE_DIR"])
