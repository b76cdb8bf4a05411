"""Import layering of src/: foundations < algorithms < simulation < ROS shells.

Every module under src/ is parsed with ast (nothing is imported or run) and every Import and
ImportFrom node is read, also those inside functions (lazy imports count: a lower layer may
not name a higher one at all). A module belongs to the layer of its top-level package:

  foundations   rollservo_core        param specs, errors, batch, timeseries, config, discrete
  algorithms    rollservo_plant       plant model, parameters, loading, sensor
                rollservo_controller  TDs, observers, laws, controllers, setpoint, reference
  simulation    rollservo_sim         scenario, faults, loop, simulator, sweep, tuning, ...
  ROS shells    rollservo_msgs_util   node shells, topics, bags, launcher, report, CLI

A module may import its own layer and those below. The one exception are ``__main__.py``
entry points: ``python -m rollservo_plant`` runs ``rollservo_plant/__main__.py``, which starts
the plant's shell (``rollservo_msgs_util.nodes.plant``). Nothing imports a ``__main__``
(checked below), so it adds no edge to the import graph of the library; it is how the
documented command lines and process names stay as they are.
"""

from __future__ import annotations

import ast
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src"

LAYERS = {
    "rollservo_core": 0,
    "rollservo_plant": 1,
    "rollservo_controller": 1,
    "rollservo_sim": 2,
    "rollservo_msgs_util": 3,
}
LAYER_NAMES = ("foundations", "algorithms", "simulation", "ROS shells")
SHELLS = 3


def _module_name(path: Path) -> str:
    parts = path.relative_to(SRC).with_suffix("").parts
    return ".".join(p for p in parts if p != "__init__")


def _imports(path: Path):
    """(line, imported module) of every import in the file, relative ones resolved."""
    module = _module_name(path)
    package = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[:len(package) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module
            folder = SRC / target.replace(".", "/")
            submodules = [a.name for a in node.names  # from package import submodule
                          if (folder / f"{a.name}.py").exists() or (folder / a.name).is_dir()]
            if len(submodules) < len(node.names):
                yield node.lineno, target
            for name in submodules:
                yield node.lineno, f"{target}.{name}"


def _all_imports():
    """(path, module, line, imported module) for every module under src/."""
    for path in sorted(SRC.rglob("*.py")):
        module = _module_name(path)
        for line, target in _imports(path):
            yield path, module, line, target


def _layer(module: str) -> int | None:
    return LAYERS.get(module.split(".")[0])


def _where(path: Path, line: int) -> str:
    return f"{path.relative_to(SRC.parent)}:{line}"


def _is_entry_point(path: Path) -> bool:
    return path.name == "__main__.py"


def test_every_package_under_src_has_a_layer():
    packages = sorted(p.name for p in SRC.iterdir() if (p / "__init__.py").exists())
    missing = [p for p in packages if p not in LAYERS]
    assert not missing, f"packages without a layer in tests/test_layering.py: {missing}"


def test_no_module_imports_a_higher_layer():
    bad = []
    for path, module, line, target in _all_imports():
        mine, theirs = _layer(module), _layer(target)
        if mine is None or theirs is None or _is_entry_point(path):
            continue
        if theirs > mine:
            bad.append(f"{_where(path, line)}: {module} ({LAYER_NAMES[mine]}) imports "
                       f"{target} ({LAYER_NAMES[theirs]})")
    assert not bad, "imports of a higher layer:\n" + "\n".join(sorted(set(bad)))


def test_no_import_cycle_between_packages():
    edges: dict[str, dict[str, str]] = {}
    for path, module, line, target in _all_imports():
        a, b = module.split(".")[0], target.split(".")[0]
        if a != b and b in LAYERS and a in LAYERS and not _is_entry_point(path):
            edges.setdefault(a, {}).setdefault(b, _where(path, line))
    cycles = _strongly_connected(edges)
    detail = []
    for group in cycles:
        detail.append(" <-> ".join(sorted(group)) + ": " + "; ".join(
            f"{a} -> {b} ({where})" for a in sorted(group)
            for b, where in sorted(edges.get(a, {}).items()) if b in group))
    assert not cycles, "packages that import each other:\n" + "\n".join(detail)


def test_no_module_imports_an_entry_point():
    bad = [f"{_where(path, line)}: {module} imports {target}"
           for path, module, line, target in _all_imports()
           if target.split(".")[-1] == "__main__"]
    assert not bad, "a __main__ must stay an entry point only:\n" + "\n".join(bad)


def _is_ros(module: str) -> bool:
    top = module.split(".")[0]
    return top in ("rclpy", "rosidl_runtime_py", "rosbag2_py") or \
        top.endswith(("_msgs", "_interfaces", "_srvs"))


def test_only_the_ros_shells_import_ros():
    bad = [f"{_where(path, line)}: {module} ({LAYER_NAMES[_layer(module)]}) imports {target}"
           for path, module, line, target in _all_imports()
           if _layer(module) is not None and _layer(module) < SHELLS and _is_ros(target)
           and not _is_entry_point(path)]
    assert not bad, "ROS below the shell layer:\n" + "\n".join(bad)


def _strongly_connected(edges: dict[str, dict[str, str]]) -> list[set[str]]:
    """Groups of two or more packages that reach each other (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[set[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in edges.get(v, {}):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            group = set()
            while True:
                w = stack.pop()
                on_stack.discard(w)
                group.add(w)
                if w == v:
                    break
            if len(group) > 1:
                out.append(group)

    for v in sorted(set(edges) | {w for ws in edges.values() for w in ws}):
        if v not in index:
            visit(v)
    return out
