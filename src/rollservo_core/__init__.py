"""Foundations: parameter specs (`params`), errors, batch helpers (`batch`),
`TimeSeries` (`timeseries`), params-file reading (`config`) and discrete-time
helpers (`discrete`). Imports no other rollservo package.

Importing it also points numba's on-disk cache of compiled kernels at a directory named
after the source the compiled code can depend on, ours and the installed controller
plugins' (`compiled_cache_dir`): numba keys a cached function by its own file only, while
the compiled loops inline kernels from other files (a plugin's row among them), so an edit
there would otherwise run stale machine code. A ``NUMBA_CACHE_DIR`` set by the user is
left alone.
"""

from __future__ import annotations

import hashlib
import importlib.util
import os
import re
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


_USES_NUMBA = re.compile(rb"^[ \t]*(?:import|from)[ \t]+numba\b", re.M)
_IMPORTS = re.compile(
    rb"^[ \t]*(?:from[ \t]+(rollservo_\w+(?:\.\w+)*)[ \t]+import[ \t]*(\([^)]*\)|[^\n]*)"
    rb"|import[ \t]+(rollservo_\w+(?:\.\w+)*))",
    re.M,
)


def compiled_sources(root: Path | None = None) -> list[Path]:
    """The rollservo source files compiled code can depend on: every module that imports
    numba, every rollservo module those import (at the top or in a function, directly or
    not) and their packages' ``__init__``; under `root` (the directory of the installed
    packages, default: this one's). The ROS shells and the analyses that only call compiled
    code are not among them: editing one recompiles nothing."""
    root = root or Path(__file__).resolve().parent.parent
    texts: dict[str, bytes] = {}
    paths: dict[str, Path] = {}
    for package in PACKAGES:
        for path in sorted((root / package).rglob("*.py")):
            parts = path.relative_to(root).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            texts[name], paths[name] = path.read_bytes(), path
    todo = [name for name, text in texts.items() if _USES_NUMBA.search(text)]
    needed: set[str] = set()
    while todo:
        name = todo.pop()
        if name in needed:
            continue
        needed.add(name)
        parents = name.split(".")
        todo += [".".join(parents[:i]) for i in range(1, len(parents))]
        for found in _IMPORTS.finditer(texts[name]):
            module = (found[1] or found[3]).decode()
            names = re.findall(rb"\w+", found[2] or b"")
            todo += [m for m in (module, *(f"{module}.{n.decode()}" for n in names)) if m in texts]
    return sorted(paths[name] for name in needed)


def compiled_cache_dir(root: Path | None = None) -> Path:
    """``$XDG_CACHE_HOME/rollservo/numba/<hash>``, the hash of the `compiled_sources`
    (under `root`) and of every file of each installed plugin whose source mentions numba
    (one in plain Python compiles nothing: editing it recompiles nothing)."""
    root = root or Path(__file__).resolve().parent.parent
    digest = hashlib.sha256()
    for path in compiled_sources(root):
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
