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

Inside the ROS shells every module belongs to one subpackage, by job, ranked lowest first:

  0  ros     the ROS plumbing: topics, conversion, /diagnostics, parameters, real time,
             the lifeline
  1  bag     bags: writer, reader, recorder, replay, Foxglove relay, report, bag CLI
  2  nodes   the plant and controller node shells and their main
  2  rig     the launcher: rig, monitor, recorder process, health, rig CLI

A module imports its own subpackage and those of a lower rank: nodes and rig share a rank
and import neither each other (the launcher starts the nodes as processes). The package's
top holds only ``__init__.py`` (constants every subpackage may import), ``__main__.py``
and ``py.typed``: no flat module, and no import of one.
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

SHELLS_PACKAGE = "rollservo_msgs_util"
SUBPACKAGES = {"ros": 0, "bag": 1, "nodes": 2, "rig": 2}
"""Subpackages of the ROS shells and their rank (see the module docstring)."""
TOP_FILES = ("__init__.py", "__main__.py", "py.typed")
"""The only files at the top of the ROS shells package."""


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
                base = package[: len(package) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module
            folder = SRC / target.replace(".", "/")
            submodules = [
                a.name
                for a in node.names  # from package import submodule
                if (folder / f"{a.name}.py").exists() or (folder / a.name).is_dir()
            ]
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
            bad.append(
                f"{_where(path, line)}: {module} ({LAYER_NAMES[mine]}) imports "
                f"{target} ({LAYER_NAMES[theirs]})"
            )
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
        detail.append(
            " <-> ".join(sorted(group))
            + ": "
            + "; ".join(
                f"{a} -> {b} ({where})"
                for a in sorted(group)
                for b, where in sorted(edges.get(a, {}).items())
                if b in group
            )
        )
    assert not cycles, "packages that import each other:\n" + "\n".join(detail)


def test_no_module_imports_an_entry_point():
    bad = [
        f"{_where(path, line)}: {module} imports {target}"
        for path, module, line, target in _all_imports()
        if target.split(".")[-1] == "__main__"
    ]
    assert not bad, "a __main__ must stay an entry point only:\n" + "\n".join(bad)


def _is_ros(module: str) -> bool:
    top = module.split(".")[0]
    return top in ("rclpy", "rosidl_runtime_py", "rosbag2_py") or top.endswith(
        ("_msgs", "_interfaces", "_srvs")
    )


def test_only_the_ros_shells_import_ros():
    bad = [
        f"{_where(path, line)}: {module} ({LAYER_NAMES[_layer(module)]}) imports {target}"
        for path, module, line, target in _all_imports()
        if _layer(module) is not None
        and _layer(module) < SHELLS
        and _is_ros(target)
        and not _is_entry_point(path)
    ]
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


# -- inside the ROS shells ----------------------------------------------------------------
def _subpackage(module: str) -> str | None:
    """The ROS shells' subpackage `module` is in (None: not in one)."""
    parts = module.split(".")
    if parts[0] == SHELLS_PACKAGE and len(parts) > 1 and parts[1] in SUBPACKAGES:
        return parts[1]
    return None


def _imports_not_below(subpackage: str) -> list[str]:
    """Imports by `subpackage`'s modules of another subpackage not ranked below it."""
    rank = SUBPACKAGES[subpackage]
    below = [s for s, r in SUBPACKAGES.items() if r < rank]  # lowest first
    rule = (
        f"{subpackage} may import only {', '.join(below)}"
        if below
        else f"{subpackage} imports no other subpackage"
    )
    return sorted(
        {
            f"{_where(path, line)}: {module} imports {target} ({rule})"
            for path, module, line, target in _all_imports()
            if _subpackage(module) == subpackage
            and not _is_entry_point(path)
            and _subpackage(target) not in (None, subpackage)
            and SUBPACKAGES[_subpackage(target)] >= rank
        }
    )


def test_the_ros_shells_have_no_flat_module():
    top = SRC / SHELLS_PACKAGE
    bad = [
        f"{path.relative_to(SRC.parent)}:1: a flat module of {SHELLS_PACKAGE}; put it in "
        f"one of its subpackages ({', '.join(SUBPACKAGES)})"
        for path in sorted(top.iterdir())
        if path.is_file() and path.name not in TOP_FILES and not path.name.startswith(".")
    ]  # an editor's swap file is no module
    assert not bad, "files at the top of the ROS shells:\n" + "\n".join(bad)


def test_every_subpackage_of_the_ros_shells_has_a_rank():
    top = SRC / SHELLS_PACKAGE
    found = {p.name for p in top.iterdir() if (p / "__init__.py").exists()}
    assert found == set(SUBPACKAGES), (
        f"subpackages of {SHELLS_PACKAGE} without a rank in tests/test_layering.py: "
        f"{sorted(found - set(SUBPACKAGES))}; ranked but absent: "
        f"{sorted(set(SUBPACKAGES) - found)}"
    )


def _names_bound_at_top(path: Path) -> set[str]:
    names = set()
    for node in ast.parse(path.read_text(encoding="utf-8"), str(path)).body:
        targets = (
            node.targets
            if isinstance(node, ast.Assign)
            else [node.target]
            if isinstance(node, ast.AnnAssign)
            else []
        )
        names.update(x.id for x in targets if isinstance(x, ast.Name))
        if isinstance(node, (ast.FunctionDef, ast.ClassDef)):
            names.add(node.name)
    return names


def test_no_module_imports_a_flat_module_of_the_ros_shells():
    root = SRC / SHELLS_PACKAGE / "__init__.py"
    constants = _names_bound_at_top(root)
    bad = set()
    for path in sorted(SRC.rglob("*.py")):
        for line, target in _imports(path):
            parts = target.split(".")
            if (
                parts[0] == SHELLS_PACKAGE
                and len(parts) > 1
                and parts[1] not in (*SUBPACKAGES, "__main__")
            ):
                bad.add(f"{_where(path, line)}: imports {target}")
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
            if (
                isinstance(node, ast.ImportFrom)
                and not node.level
                and node.module == SHELLS_PACKAGE
            ):
                for alias in node.names:
                    if alias.name not in (*SUBPACKAGES, *constants):
                        bad.add(
                            f"{_where(path, node.lineno)}: imports {alias.name} from "
                            f"{SHELLS_PACKAGE}, neither a subpackage nor a name of "
                            f"its __init__"
                        )
    assert not bad, (
        f"imports of a flat module of {SHELLS_PACKAGE} (only its __init__ and "
        "its subpackages may be imported):\n" + "\n".join(sorted(bad))
    )


def test_the_ros_plumbing_imports_no_other_subpackage():
    bad = _imports_not_below("ros")
    assert not bad, "rollservo_msgs_util.ros imports a subpackage above it:\n" + "\n".join(bad)


def test_bag_imports_only_the_ros_plumbing():
    bad = _imports_not_below("bag")
    assert not bad, "rollservo_msgs_util.bag imports a subpackage above it:\n" + "\n".join(bad)


def test_nodes_import_only_ros_and_bag():
    bad = _imports_not_below("nodes")
    assert not bad, "rollservo_msgs_util.nodes imports a subpackage not below it:\n" + "\n".join(
        bad
    )


def test_rig_imports_only_ros_and_bag_not_the_nodes():
    bad = _imports_not_below("rig")
    assert not bad, (
        "rollservo_msgs_util.rig imports a subpackage not below it (it starts "
        "the nodes as processes):\n" + "\n".join(bad)
    )
