"""Install a controller plugin for a test the way ``pip install`` registers one: a
``*.dist-info`` directory with an ``entry_points.txt`` on the import path (in this process
and, through PYTHONPATH, in the rig's processes)."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

from rollservo_controller import plugins

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE_SRC = ROOT / "examples" / "pd_controller" / "src"
"""The example plugin's source (``pip install ./examples/pd_controller`` installs it)."""
FIXTURES = ROOT / "tests"
"""Where `plugin_fixtures`, the misbehaving plugins, is."""


def register(
    monkeypatch: pytest.MonkeyPatch,
    site: Path,
    entry_points: dict[str, str],
    *,
    dist: str = "rollservo-test-plugins",
    code: dict[str, str] | None = None,
    paths: tuple[Path, ...] = (),
) -> Path:
    """Write a distribution `dist` into `site` whose ``rollservo.controllers`` entry
    points are `entry_points` (name -> ``module:object``), with modules `code` (module
    name -> source), and put `site` and `paths` on the import path."""
    site.mkdir(parents=True, exist_ok=True)
    for module, source in (code or {}).items():
        (site / f"{module}.py").write_text(source, encoding="utf-8")
        monkeypatch.delitem(sys.modules, module, raising=False)  # another test's: import anew
    info = site / f"{dist.replace('-', '_')}-0.1.0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(
        f"Metadata-Version: 2.1\nName: {dist}\nVersion: 0.1.0\n", encoding="utf-8"
    )
    lines = "".join(f"{name} = {target}\n" for name, target in entry_points.items())
    (info / "entry_points.txt").write_text(
        f"[{plugins.ENTRY_POINT_GROUP}]\n{lines}", encoding="utf-8"
    )
    for path in (*paths, site):
        monkeypatch.syspath_prepend(str(path))
    old = os.environ.get("PYTHONPATH")
    monkeypatch.setenv(
        "PYTHONPATH", os.pathsep.join([str(site), *map(str, paths), *([old] if old else [])])
    )
    plugins.forget_installed()
    return site


TUNED = """
from pathlib import Path
from pd_controller import PdFeedForward, PdParams
from rollservo_controller.plugins import ControllerPlugin

PLUGIN = ControllerPlugin(
    "pd_tuned", PdParams, PdFeedForward, params_file=Path(__file__).with_name("tuned.yaml")
)
"""
"""A plugin of the example's law with its own packaged params file (`register_tuned`)."""


def register_tuned(monkeypatch: pytest.MonkeyPatch, site: Path, params: str) -> Path:
    """The plugin ``pd_tuned``: the example's law, its packaged params file
    ``tuned.yaml`` holding the section ``controllers.pd_tuned`` `params` (YAML lines of
    key: value); returns that file."""
    register(
        monkeypatch,
        site,
        {"pd_tuned": "pd_tuned:PLUGIN"},
        code={"pd_tuned": TUNED},
        paths=(EXAMPLE_SRC,),
    )
    body = "".join(f"        {line.strip()}\n" for line in params.strip().splitlines())
    path = site / "tuned.yaml"
    path.write_text(
        f"/**:\n  ros__parameters:\n    controllers:\n      pd_tuned:\n{body}", encoding="utf-8"
    )
    return path


def register_example(monkeypatch: pytest.MonkeyPatch, site: Path) -> Path:
    """The example plugins ``pd`` and ``pd_compiled`` (examples/pd_controller), as its
    pyproject registers them."""
    return register(
        monkeypatch,
        site,
        {"pd": "pd_controller:PLUGIN", "pd_compiled": "pd_controller.compiled:PLUGIN"},
        dist="rollservo-pd-controller",
        paths=(EXAMPLE_SRC,),
    )
