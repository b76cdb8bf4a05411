#!/usr/bin/env python3
"""Re-layer the source tree: foundations <- algorithms <- simulation <- ROS shells.

Issue 10, part 4 ("Layering without cycles"). Run on a clean git checkout::

    python3 tools/relayer.py CHECKOUT            # do it (stages the result, commits nothing)
    python3 tools/relayer.py CHECKOUT --dry-run  # say what would be done, change nothing

What it does, mechanically (so it can be re-run on a newer main):

1. ``git mv`` whole modules: the simulation half of ``rollservo_core`` (scenario, faults,
   loop, simulator, sweep, tuning, metrics, plots) into the new package ``rollservo_sim``;
   the node shells ``rollservo_plant/node.py`` and ``rollservo_controller/node.py`` into
   ``rollservo_msgs_util/nodes/{plant,controller}.py``.
2. Splits by top-level definition (``ast``): ``rollservo_controller/model_eso.py`` into
   ``rollservo_core/discrete.py`` (expm, zoh_discretise, acker), ``model_eso.py`` (the
   observer), ``discrete_ntsmc.py`` (the law and its surface design), ``ntsmc_adrc.py`` (TD ->
   observer -> law) and ``analysis.py`` (linear closed-loop check);
   ``rollservo_msgs_util/launcher.py`` into ``monitor.py`` (RigMonitor),
   ``recorder_process.py`` (the recorder methods of ``Rig`` as the mixin
   ``RecorderProcess``, RecorderResult, RecordingError) and ``rig.py`` (Rig, run_rig, the
   rest). Each piece gets the import block of the original, pruned to what it uses, plus
   explicit imports of what it uses from the other pieces; a split that would make two
   pieces import each other stops the script. A definition the tables below do not name
   stays in the remainder module and is reported.
3. Rewrites every import of a moved name in src/, tests/, bench/, tools/ and run_rig.py
   (``ast``: all Import/ImportFrom nodes, also inside functions; an import that now takes
   names from several modules becomes several statements), and every dotted module path
   (``rollservo_core.loop``, ``rollservo_controller.model_eso.DiscreteNtsmcLaw`` ...) in
   those files and in the Markdown, YAML and CI files.
4. A few exact-text edits of the README and docstrings (layout table, layer rule); each one
   that no longer matches is reported as "do by hand", nothing else is touched for it.
5. ``git add`` of the result, then a check: every file parses, no old module path is left,
   and no module imports a higher layer (the same rule as tests/test_layering.py).

Entry points: ``python -m rollservo_plant`` and ``python -m rollservo_controller`` stay the
commands (launcher, README, process names): their ``__main__.py`` only starts the shell
from the ROS layer. ``__main__.py`` is never imported, so it adds no edge to the import
graph; tests/test_layering.py exempts exactly these files.

Run twice: the second run finds the tree already re-layered and exits 0 without touching it;
a tree that is half re-layered (or dirty) is refused with the reason.
"""

from __future__ import annotations

import argparse
import ast
import io
import re
import subprocess
import sys
import textwrap
import tokenize
from dataclasses import dataclass, field
from pathlib import Path

LINE_LIMIT = 92

# ---------------------------------------------------------------------------------------
# The plan
# ---------------------------------------------------------------------------------------


def doc(text: str, indent: str = "") -> str:
    """A docstring from dedented `text`: quotes around it, the closing ones on a line of
    their own, each line indented by `indent`."""
    lines = textwrap.dedent(text).strip("\n").split("\n")
    lines[0] = '"""' + lines[0]
    return "".join((indent + line if line else "") + "\n" for line in lines + ['"""'])


SIM_MODULES = ("scenario", "faults", "loop", "simulator", "sweep", "tuning", "metrics",
               "plots")

MOVES: dict[str, str] = {
    **{f"rollservo_core.{m}": f"rollservo_sim.{m}" for m in SIM_MODULES},
    "rollservo_plant.node": "rollservo_msgs_util.nodes.plant",
    "rollservo_controller.node": "rollservo_msgs_util.nodes.controller",
}
"""Whole modules: old dotted name -> new dotted name."""

NEW_PACKAGES: dict[str, str] = {
    "rollservo_sim": doc("""
        Simulation layer: scenarios, seeded timing faults, the closed loop (`loop`), the
        offline simulator, the Monte-Carlo sweep, tuning, metrics and plots.

        Imports `rollservo_core`, `rollservo_plant` and `rollservo_controller`; no ROS.
        """),
    "rollservo_msgs_util.nodes": doc("""
        ROS 2 node shells: `plant` and `controller`, each around its half of
        `rollservo_sim.loop`. Started as ``python -m rollservo_plant`` and
        ``python -m rollservo_controller`` (those packages' ``__main__``).
        """),
}
"""New packages and their ``__init__.py``."""

PACKAGE_DOCS: dict[str, str] = {
    "rollservo_core": doc("""
        Foundations: parameter specs (`params`), errors, batch helpers (`batch`),
        `TimeSeries` (`timeseries`), params-file reading (`config`) and discrete-time
        helpers (`discrete`). Imports no other rollservo package.
        """),
    "rollservo_plant": doc("""
        Algorithms: the servo-cylinder plant (model, Table 1 parameters, loading, sensor).

        Imports only `rollservo_core`. ``python -m rollservo_plant`` (``__main__``) starts its
        ROS shell, `rollservo_msgs_util.nodes.plant`.
        """),
    "rollservo_controller": doc("""
        Algorithms: TDs, observers, NTSMC laws, linear ADRC and the controllers on one
        interface, setpoint envelope, references.

        Imports `rollservo_core` and `rollservo_plant`. ``python -m rollservo_controller``
        (``__main__``) starts its ROS shell, `rollservo_msgs_util.nodes.controller`.
        """),
}
"""Docstrings written into a package's ``__init__.py`` only if that file is empty."""


@dataclass
class Piece:
    module: str
    names: tuple[str, ...]
    doc: str


@dataclass
class MethodMove:
    """Methods of `host` (a class of the split file) that become the mixin `mixin` of a
    piece; the host then derives from the mixin."""

    host: str
    mixin: str
    methods: tuple[str, ...]
    doc: str


@dataclass
class Split:
    source: str                 # dotted module that is split
    rest: str                   # keeps everything no piece names (renamed if != source)
    rest_names: tuple[str, ...]  # what the rest is expected to keep (drift report only)
    rest_doc: str | None        # None: the rest keeps the original docstring
    doc_to: str | None          # piece that gets the original docstring instead
    doc_append: str             # paragraph appended to the original docstring
    pieces: tuple[Piece, ...]
    method_moves: dict[str, MethodMove] = field(default_factory=dict)
    bare_target: str = ""       # where a bare mention of `source` in prose now points


MODEL_ESO = Split(
    source="rollservo_controller.model_eso",
    rest="rollservo_controller.model_eso",
    rest_names=("_observer_step", "ModelEsoParams", "ObserverLayout", "ModelAssistedESO"),
    rest_doc=doc("""
        Model-assisted, exactly discretised fourth-order ESO (`ModelAssistedESO`) for the
        1 kHz loop: z1..z3 = x, x', x'', z4 = the residual disturbance; ZOH model of eq. 5
        (optionally with the servo valve and sensor-delay states, `ObserverLayout`), gains
        by Ackermann pole placement, optional fal shaping of the innovation.

        Why and how it is used with the discrete NTSMC law: `rollservo_controller.ntsmc_adrc`.
        """),
    doc_to="rollservo_controller.ntsmc_adrc",
    doc_append=textwrap.dedent("""\
        Where the parts live: the observer in `rollservo_controller.model_eso`, the law in
        `rollservo_controller.discrete_ntsmc`, the linear closed-loop check in
        `rollservo_controller.analysis`, `expm` / `zoh_discretise` / `acker` in
        `rollservo_core.discrete`; this module puts them together.
        """),
    pieces=(
        Piece("rollservo_core.discrete", ("_PADE_ORDER", "expm", "zoh_discretise", "acker"),
              doc("""
                  Discrete-time helpers: matrix exponential, exact zero-order-hold (ZOH)
                  discretisation, Ackermann pole placement.

                  Pure numpy: scipy is not a dependency of the project, so `expm` is scaling-and-
                  squaring with a diagonal Pade approximant (no eigen-decomposition: the plant
                  matrices can be nearly defective) and `acker` is Ackermann's formula. Used at
                  design time only (observer and law gains), never per sample.
                  """)),
        Piece("rollservo_controller.discrete_ntsmc",
              ("_fal_slope", "_law_step", "DiscreteNtsmcParams",
               "discrete_surface_coefficients", "surface_coefficients", "hydraulic_zeros",
               "surface_zeros", "DiscreteNtsmcLaw"),
              doc("""
                  Discrete-time NTSMC law for the ZOH-sampled plant (eq. 11-12): the surface on
                  the model-assisted ESO's estimated errors with regularised fractional powers, the
                  one-step ZOH prediction of the model terms and z4, a discrete reaching law with a
                  boundary layer; and the design of its surface zeros.

                  Design and reasons: `rollservo_controller.ntsmc_adrc`.
                  """)),
        Piece("rollservo_controller.ntsmc_adrc",
              ("ModelNtsmcAdrcConfig", "ModelAssistedNtsmcAdrc"), ""),
        Piece("rollservo_controller.analysis",
              ("law_gain", "closed_loop_matrix", "spectral_radius"),
              doc("""
                  Linear closed-loop analysis of `ModelAssistedNtsmcAdrc` (design check): the
                  law's linear-zone gain, the transition matrix of true ZOH plant + sensor delay +
                  observer + law, and its spectral radius (< 1: the sampled loop is locally stable).
                  """)),
    ),
    bare_target="rollservo_controller.model_eso",
)
"""model_eso.py: the observer keeps the file; the design docstring goes with the
composite controller (`ntsmc_adrc`). `surface_coefficients` and the other surface-zero
helpers stay with the law: its constructor uses them (in `analysis` they would make
discrete_ntsmc and analysis import each other)."""

LAUNCHER = Split(
    source="rollservo_msgs_util.launcher",
    rest="rollservo_msgs_util.rig",
    rest_names=("DOMAIN_CHECK_WINDOW_S", "STOP_TIMEOUT_S", "WALL_LIMIT_FACTOR",
                "WALL_LIMIT_EXTRA_S", "node_command", "DomainInUseError", "Rig",
                "bag_dir_for", "_StopRequest", "_start_and_run", "run_rig",
                "build_report_or_none"),
    rest_doc=None,
    doc_to=None,
    doc_append=textwrap.dedent("""\
        The launcher's monitor node is `rollservo_msgs_util.monitor.RigMonitor`; starting,
        watching and finishing the recorder is `rollservo_msgs_util.recorder_process`.
        """),
    pieces=(
        Piece("rollservo_msgs_util.monitor", ("LAUNCHER_NODE", "RIG_NODE_NAMES", "RigMonitor"),
              doc("""
                  The launcher's own rclpy node (`RigMonitor`): /diagnostics of the rig nodes,
                  the ROS graph (another rig on the domain?) and their parameters.
                  """)),
        Piece("rollservo_msgs_util.recorder_process",
              ("RECORDER_READY_TIMEOUT_S", "RECORDER_QUEUE_DEPTH",
               "RECORDER_FLUSH_INTERVAL_S", "RECORDER_CATCH_UP_S", "RecordingError",
               "RecorderResult"),
              doc("""
                  The rig's bag recorder process (``python -m rollservo_msgs_util record``):
                  start, READY, catch-up with the publishers' counts, finish and its result.
                  """)),
    ),
    method_moves={
        "rollservo_msgs_util.recorder_process": MethodMove(
            host="Rig", mixin="RecorderProcess",
            methods=("_start_recorder", "_check_recorder_ready", "_recorder_error",
                     "recorder_alive", "_recorded_counts", "published_counts",
                     "_wait_recorder_caught_up", "_finish_recorder"),
            doc=doc("""
                The bag recorder of a `rollservo_msgs_util.rig.Rig`, mixed into it.

                Uses the rig's ``procs``, ``_spawn``, ``stop_process``, ``monitor``,
                ``record_dir``, ``log_dir``, ``_tmp``, ``domain_id``, ``rt_priority``,
                ``lockstep`` and its recorder state (``recorder_result``,
                ``_recorder_lines``, ``_recorder_ready``, ``_recorder_failure``), all set
                in ``Rig.__init__``.
                """, indent="    ")),
    },
    bare_target="rollservo_msgs_util.rig",
)
"""launcher.py becomes rig.py (Rig, run_rig and the rest); the recorder methods of `Rig`
become the mixin `RecorderProcess`, whose state `Rig.__init__` still sets up."""

SPLITS: tuple[Split, ...] = (MODEL_ESO, LAUNCHER)

LAYER_PARAGRAPH = textwrap.dedent("""\
    Layers, each importing only those before it: foundations (`rollservo_core`) ←
    algorithms (`rollservo_plant`, `rollservo_controller`) ← simulation (`rollservo_sim`) ←
    ROS shells (`rollservo_msgs_util`). Only the shells import ROS, and no two packages import
    each other (`tests/test_layering.py`, which reads every import, also those inside
    functions). `python -m rollservo_plant` / `python -m rollservo_controller` start the node
    shells: their `__main__.py` are the only files below the shells that import them, and
    nothing imports a `__main__`. All numeric kernels are plain Python compiled with numba
    """)

DOC_EDITS: tuple[tuple[str, str, str], ...] = (
    ("README.md",
     "model-assisted ZOH ESO + discrete NTSMC (`model_eso.py`)",
     "model-assisted ZOH ESO (`model_eso.py`), discrete NTSMC law (`discrete_ntsmc.py`), "
     "the two with the TD (`ntsmc_adrc.py`), their linear closed-loop check "
     "(`analysis.py`)"),
    ("README.md",
     "| `src/rollservo_core` | validated parameter dataclasses, params-file reading, "
     "scenarios, the offline simulator, seeded timing faults (`faults.py`), `TimeSeries`, "
     "metrics, plots, Monte-Carlo sweep (`sweep.py`), tuning (`tuning.py`) |",
     "| `src/rollservo_core` | foundations: validated parameter dataclasses (`params.py`), "
     "errors, batch helpers, `TimeSeries`, params-file reading (`config.py`), `expm` / "
     "`zoh_discretise` / `acker` (`discrete.py`) |\n"
     "| `src/rollservo_sim` | scenarios, seeded timing faults (`faults.py`), the closed loop "
     "of both nodes and the simulator (`loop.py`), the offline simulator, metrics, plots, "
     "Monte-Carlo sweep (`sweep.py`), tuning (`tuning.py`) |"),
    ("README.md",
     "node `main` (`node_main.py`), real-time threads and watchdog (`realtime.py`), "
     "launcher (`launcher.py`),",
     "the node shells (`nodes/plant.py`, `nodes/controller.py`), node `main` "
     "(`node_main.py`), real-time threads and watchdog (`realtime.py`), launcher (`rig.py`; "
     "its monitor node `monitor.py`, the recorder process `recorder_process.py`),"),
    ("README.md",
     "No core module imports ROS. All numeric kernels are plain Python compiled with numba\n",
     LAYER_PARAGRAPH),
    ("README.md",
     "(`zoh_discretise`, `acker` from `model_eso`)",
     "(`zoh_discretise`, `acker` from `rollservo_core.discrete`)"),
    ("README.md",
     "`ntsmc_adrc` (default, `rollservo_controller.model_eso`)",
     "`ntsmc_adrc` (default, `rollservo_controller.ntsmc_adrc`)"),
    ("src/rollservo_msgs_util/rig.py",
     "        Simulated time (`rollservo_msgs_util.nodes.plant`: the plant waits for each "
     "answer, /clock,\n"
     "        ``use_sim_time`` on every node and in the recorder); the run equals "
     "``--offline``.\n",
     "        Simulated time (`rollservo_msgs_util.nodes.plant`: the plant waits for each "
     "answer,\n"
     "        /clock, ``use_sim_time`` on every node and in the recorder); the run equals\n"
     "        ``--offline``.\n"),
    ("src/rollservo_controller/controllers.py",
     "``ntsmc_adrc`` is the model-assisted form in\n    `rollservo_controller.model_eso`.",
     "``ntsmc_adrc`` is the model-assisted form in\n    `rollservo_controller.ntsmc_adrc`."),
    ("tests/test_model_eso.py",
     "Model-assisted ZOH ESO and discrete NTSMC law (rollservo_controller.model_eso).",
     "Model-assisted ZOH ESO and discrete NTSMC law (rollservo_controller.model_eso,\n"
     "rollservo_controller.discrete_ntsmc, rollservo_controller.analysis)."),
    ("src/rollservo_msgs_util/__init__.py",
     '"""ROS-facing side of rollservo: topics, nodes\' main, launcher, bags, reports."""',
     '"""ROS shells of rollservo (the top layer): node shells (`nodes`), topics, nodes\' '
     'main,\nlauncher (`rig`), bags, reports."""'),
)
"""(file, exact old text, new text): applied if found, else reported as "do by hand"."""

SELF = ("tools/relayer.py", "tests/test_layering.py")
PY_DIRS = ("src", "tests", "bench", "tools")
PY_FILES = ("run_rig.py",)


def is_text_file(relpath: str) -> bool:
    """Markdown anywhere, config YAML (comments name modules), the CI script."""
    return relpath.endswith(".md") or relpath == ".ci/run" or \
        (relpath.startswith("config/") and relpath.endswith(".yaml"))


LAYERS = {"rollservo_core": 0, "rollservo_plant": 1, "rollservo_controller": 1,
          "rollservo_sim": 2, "rollservo_msgs_util": 3}
LAYER_NAMES = ("foundations", "algorithms", "simulation", "ROS shells")


# ---------------------------------------------------------------------------------------
# Small helpers
# ---------------------------------------------------------------------------------------

class RelayerError(Exception):
    pass


def mod_path(root: Path, module: str) -> Path:
    return root / "src" / (module.replace(".", "/") + ".py")


def pkg_dir(root: Path, package: str) -> Path:
    return root / "src" / package.replace(".", "/")


def git(root: Path, *args: str) -> str:
    out = subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True)
    if out.returncode != 0:
        raise RelayerError(f"git {' '.join(args)}: {out.stderr.strip()}")
    return out.stdout


def rel(root: Path, path: Path) -> str:
    return path.relative_to(root).as_posix()


def statement_comments(lines: list[str], node: ast.stmt) -> list[str]:
    """Comments on the source lines of one statement (e.g. ``# noqa: E402``)."""
    text = "".join(lines[node.lineno - 1:node.end_lineno])
    out = []
    try:
        for tok in tokenize.generate_tokens(io.StringIO(text).readline):
            if tok.type == tokenize.COMMENT:
                out.append(tok.string)
    except (tokenize.TokenError, IndentationError):
        pass
    return out


def alias_text(alias: ast.alias) -> str:
    return alias.name + (f" as {alias.asname}" if alias.asname else "")


def format_from_import(indent: str, module: str, names: list[str],
                       comment: str = "") -> str:
    """``from module import a, b`` wrapped in the project's style (aligned parentheses)."""
    tail = f"  {comment}" if comment else ""
    one = f"{indent}from {module} import {', '.join(names)}"
    if len(one) <= LINE_LIMIT:  # a trailing "# noqa" may run past the limit, as before
        return one + tail + "\n"
    head = f"{indent}from {module} import ("
    pad = " " * len(head)
    rows, row = [], head
    for i, name in enumerate(names):
        piece = name + (", " if i < len(names) - 1 else ")")
        if row not in (head, pad) and len(row) + len(piece.rstrip()) > LINE_LIMIT:
            rows.append(row.rstrip())
            row = pad
        row += piece
    rows.append(row + tail)
    return "\n".join(rows) + "\n"


def bound_name(alias: ast.alias, is_from: bool) -> str:
    if alias.asname:
        return alias.asname
    return alias.name if is_from else alias.name.split(".")[0]


def used_names(tree: ast.AST) -> set[str]:
    """Every name the code reads, also inside quoted annotations ("ObserverLayout")."""
    names = set()
    annotations = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Name) and not isinstance(node.ctx, ast.Store):
            names.add(node.id)
        elif isinstance(node, ast.arg) and node.annotation is not None:
            annotations.append(node.annotation)
        elif isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and node.returns:
            annotations.append(node.returns)
        elif isinstance(node, ast.AnnAssign):
            annotations.append(node.annotation)
    for ann in annotations:
        for sub in ast.walk(ann):
            if isinstance(sub, ast.Constant) and isinstance(sub.value, str):
                names.update(re.findall(r"[A-Za-z_]\w*", sub.value))
    return names


def defined_names(node: ast.stmt) -> list[str]:
    if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
        return [node.name]
    if isinstance(node, ast.Assign):
        out = []
        for target in node.targets:
            for sub in ast.walk(target):
                if isinstance(sub, ast.Name):
                    out.append(sub.id)
        return out
    if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
        return [node.target.id]
    return []


def is_docstring(node: ast.stmt) -> bool:
    return isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant) and \
        isinstance(node.value.value, str)


BANNER = re.compile(r"^# -{20,}\n(?:# [^\n]*\n)+# -{20,}\n", re.MULTILINE)


def tidy_segment(text: str, first: bool) -> str:
    """Drop section banners (a split module is one section); at most 2 leading blank
    lines, exactly 2 for the first definition after the imports."""
    text = BANNER.sub("", text)
    body = text.lstrip("\n")
    lead = len(text) - len(body)
    blank = 2 if first else min(lead, 2)
    return "\n" * blank + body


# ---------------------------------------------------------------------------------------
# State: not done, done, or half done
# ---------------------------------------------------------------------------------------

def markers(root: Path) -> list[tuple[str, bool]]:
    """(what, done?) for every step whose result can be seen in the tree."""
    out = []
    for old, new in MOVES.items():
        out.append((f"{old} -> {new}",
                    not mod_path(root, old).exists() and mod_path(root, new).exists()))
    for split in SPLITS:
        for piece in split.pieces:
            out.append((f"{split.source} piece {piece.module}",
                        mod_path(root, piece.module).exists()))
        if split.rest != split.source:
            out.append((f"{split.source} -> {split.rest}",
                        not mod_path(root, split.source).exists()))
    return out


def preflight(root: Path, allow_dirty: bool) -> bool:
    """True if there is work to do; False if the tree is already re-layered."""
    if not (root / "src").is_dir():
        raise RelayerError(f"{root}: no src/ here (give the root of a rollservo checkout)")
    git(root, "rev-parse", "--is-inside-work-tree")
    state = markers(root)
    done = [w for w, d in state if d]
    if len(done) == len(state):
        return False
    if done:
        raise RelayerError("the tree is half re-layered (an earlier run stopped, or a hand "
                           "edit): done already: " + "; ".join(done) + ". Start again from a "
                           "clean checkout (git reset --hard && git clean -fd src).")
    missing = [old for old in MOVES if not mod_path(root, old).exists()]
    missing += [s.source for s in SPLITS if not mod_path(root, s.source).exists()]
    if missing:
        raise RelayerError("modules to move are missing: " + ", ".join(missing))
    dirty = git(root, "status", "--porcelain", "--untracked-files=no").strip()
    if dirty and not allow_dirty:
        raise RelayerError("the checkout has uncommitted changes (commit or stash them, or "
                           "pass --allow-dirty):\n" + dirty)
    return True


# ---------------------------------------------------------------------------------------
# Step 1: whole-module moves
# ---------------------------------------------------------------------------------------

class Tree:
    """The checkout, with a log of what was done and what to look at."""

    def __init__(self, root: Path, dry_run: bool) -> None:
        self.root = root
        self.dry_run = dry_run
        self.log: list[str] = []
        self.review: list[str] = []
        self.by_hand: list[str] = []
        self.new_files: list[Path] = []
        self.pending: dict[Path, str] = {}  # dry run: text that would be written
        self.touched: set[Path] = set()
        self.long_lines: list[tuple[Path, str]] = []

    def read(self, path: Path) -> str:
        if path in self.pending:
            return self.pending[path]
        return path.read_text(encoding="utf-8")

    def write(self, path: Path, text: str) -> None:
        self.touched.add(path)
        if self.dry_run:
            self.pending[path] = text
            return
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text, encoding="utf-8")

    def create(self, path: Path, text: str) -> None:
        self.log.append(f"create {rel(self.root, path)}")
        self.new_files.append(path)
        self.write(path, text)

    def git_mv(self, old: Path, new: Path) -> None:
        self.log.append(f"git mv {rel(self.root, old)} {rel(self.root, new)}")
        if self.dry_run:
            self.pending[new] = old.read_text(encoding="utf-8")
            return
        new.parent.mkdir(parents=True, exist_ok=True)
        git(self.root, "mv", rel(self.root, old), rel(self.root, new))


def ensure_package(tree: Tree, package: str, doc: str) -> None:
    init = pkg_dir(tree.root, package) / "__init__.py"
    if init.exists() or init in tree.pending:
        return
    tree.create(init, doc)
    top = pkg_dir(tree.root, package.split(".")[0])
    if "." not in package:
        typed = top / "py.typed"
        if not typed.exists():
            tree.create(typed, "")


def do_moves(tree: Tree) -> None:
    for package, doc in NEW_PACKAGES.items():
        ensure_package(tree, package, doc)
    for old, new in MOVES.items():
        tree.git_mv(mod_path(tree.root, old), mod_path(tree.root, new))


# ---------------------------------------------------------------------------------------
# Step 2: splits by top-level definition
# ---------------------------------------------------------------------------------------

@dataclass
class Source:
    text: str
    lines: list[str]
    tree: ast.Module
    docstring: ast.Expr | None
    imports: list[ast.stmt]
    segments: list[tuple[list[str], list[ast.stmt], int, int]]  # names, stmts, lines


def parse_source(text: str, where: str) -> Source:
    tree = ast.parse(text)
    lines = text.splitlines(keepends=True)
    body = list(tree.body)
    doc = body.pop(0) if body and is_docstring(body[0]) else None
    imports = [n for n in body if isinstance(n, (ast.Import, ast.ImportFrom))]
    segments: list[tuple[list[str], list[ast.stmt], int, int]] = []
    prev_end = (doc.end_lineno if doc else 0)
    for node in tree.body:
        if node is doc:
            continue
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            if segments:
                raise RelayerError(f"{where}:{node.lineno}: an import after the first "
                                   "definition; move it to the import block first")
            prev_end = node.end_lineno
            continue
        names = defined_names(node)
        if is_docstring(node) and segments and segments[-1][1] and \
                isinstance(segments[-1][1][-1], (ast.Assign, ast.AnnAssign)):
            seg = segments[-1]  # attribute docstring: belongs to the assignment above it
            segments[-1] = (seg[0], seg[1] + [node], seg[2], node.end_lineno)
        else:
            segments.append((names, [node], prev_end + 1, node.end_lineno))
        prev_end = node.end_lineno
    return Source(text, lines, tree, doc, imports, segments)


def import_block(src: Source, keep: set[str]) -> list[str]:
    """The original import statements, each reduced to the names in `keep`."""
    out = []
    for node in src.imports:
        is_from = isinstance(node, ast.ImportFrom)
        if is_from and node.module == "__future__":
            out.append("".join(src.lines[node.lineno - 1:node.end_lineno]))
            continue
        kept = [a for a in node.names if bound_name(a, is_from) in keep]
        if not kept:
            continue
        if len(kept) == len(node.names):
            out.append("".join(src.lines[node.lineno - 1:node.end_lineno]))
            continue
        comments = statement_comments(src.lines, node)
        comment = comments[-1] if comments else ""
        if is_from:
            out.append(format_from_import("", "." * node.level + (node.module or ""),
                                          [alias_text(a) for a in kept], comment))
        else:
            out.append(f"import {', '.join(alias_text(a) for a in kept)}"
                       + (f"  {comment}" if comment else "") + "\n")
    return out


def group_imports(stmts: list[str]) -> str:
    """Group as __future__ / standard library / third party / first party (sorted by
    module), each group in the original order."""
    future = [s for s in stmts if s.startswith("from __future__")]
    first = [s for s in stmts if re.match(r"(from|import) rollservo_", s)]
    other = [s for s in stmts if s not in future and s not in first]
    stdlib, third = [], []
    for s in other:
        name = re.match(r"(?:from|import) ([\w]+)", s).group(1)
        (stdlib if name in sys.stdlib_module_names else third).append(s)
    def new_module(stmt: str) -> str:
        module = re.match(r"(?:from|import) ([\w.]+)", stmt).group(1)
        return MOVES.get(module, module)

    first.sort(key=new_module)
    groups = [g for g in (future, stdlib, third, first) if g]
    return "\n".join("".join(g) for g in groups)


def split_module(tree: Tree, split: Split) -> dict[str, str]:
    """Cut `split.source` into its pieces; returns the routing {name: new module}."""
    root = tree.root
    src_path = mod_path(root, split.source)
    text = tree.read(src_path)
    src = parse_source(text, rel(root, src_path))
    owner: dict[str, str] = {}
    for piece in split.pieces:
        for name in piece.names:
            owner[name] = piece.module
    all_defined = [n for names, *_ in src.segments for n in names]
    for name in owner:
        if name not in all_defined:
            tree.review.append(f"{split.source}: {name} (to {owner[name]}) is not defined "
                               "there any more: check the split table")
    stray = [n for n in all_defined if n not in owner and n not in split.rest_names]
    if stray:
        tree.review.append(f"{split.source}: new top-level names kept in {split.rest}: "
                           + ", ".join(stray) + " (move them by hand if they belong "
                           "elsewhere)")

    modules = [p.module for p in split.pieces if p.module != split.rest] + [split.rest]
    seg_text: dict[str, list[str]] = {m: [] for m in modules}
    defines: dict[str, set[str]] = {m: set() for m in modules}
    mixins: dict[str, list[str]] = {}
    for names, stmts, first, last in src.segments:
        targets = {owner.get(n, split.rest) for n in names} or {split.rest}
        if len(targets) > 1:
            raise RelayerError(f"{split.source}:{stmts[0].lineno}: one statement defines "
                               f"{names}, which go to different modules {sorted(targets)}")
        target = targets.pop()
        body = "".join(src.lines[first - 1:last])
        node = stmts[0]
        for piece_mod, move in split.method_moves.items():
            if isinstance(node, ast.ClassDef) and node.name == move.host:
                body, moved = cut_methods(src, node, first, last, move, tree, split)
                mixins[piece_mod] = moved
                defines[piece_mod].add(move.mixin)
        seg_text[target].append(body)
        defines[target].update(names)

    # names each module uses from the others
    texts: dict[str, str] = {}
    needs: dict[str, dict[str, set[str]]] = {}
    for module in modules:
        parts = [tidy_segment(t, i == 0) for i, t in enumerate(seg_text[module])]
        if module in mixins:
            move = split.method_moves[module]
            parts.append(tidy_segment(f"\n\nclass {move.mixin}:\n{move.doc}"
                                      + "".join(mixins[module]), not parts))
        code = "".join(parts)
        texts[module] = code
        used = used_names(ast.parse(code))
        needs[module] = {}
        for other in modules:
            if other != module:
                got = used & defines[other]
                if got:
                    needs[module][other] = got
    check_acyclic(needs, split)

    routes: dict[str, str] = {}
    for module in modules:
        for name in defines[module]:
            routes[name] = module
    # re-exports: names the source imported; an importer of them goes to their origin
    for node in src.imports:
        if isinstance(node, ast.ImportFrom) and node.module and node.module != "__future__":
            for a in node.names:
                routes.setdefault(bound_name(a, True), f"{node.module}:{a.name}")

    original_doc = "".join(src.lines[src.docstring.lineno - 1:src.docstring.end_lineno]) \
        if src.docstring else ""
    carried = append_to_docstring(original_doc, split.doc_append)
    for module in modules:
        code = texts[module]
        used = used_names(ast.parse(code))
        stmts = import_block(src, used)
        for other, names in needs[module].items():
            stmts.append(format_from_import("", other, sorted(names, key=str.lower)))
        if module == split.rest:
            doc = split.rest_doc if split.rest_doc is not None else carried
        elif module == split.doc_to:
            doc = carried
        else:
            doc = next(p.doc for p in split.pieces if p.module == module)
        out = doc.rstrip("\n") + "\n\n" + group_imports(stmts) + code.rstrip("\n") + "\n"
        path = mod_path(root, module)
        if module == split.rest:
            if split.rest != split.source:
                tree.git_mv(src_path, path)
            tree.log.append(f"split {split.source}: {module} keeps "
                            f"{', '.join(sorted(defines[module]))}")
            tree.write(path, out)
        else:
            tree.log.append(f"split {split.source}: {module} gets "
                            f"{', '.join(sorted(defines[module]))}")
            tree.create(path, out)
    return routes


def append_to_docstring(doc: str, paragraph: str) -> str:
    if not doc or not paragraph:
        return doc
    body = doc.rstrip()
    quote = body[-3:]
    inner = body[:-3].rstrip("\n")
    return f"{inner}\n\n{paragraph.rstrip()}\n{quote}\n"


def cut_methods(src: Source, cls: ast.ClassDef, first: int, last: int, move: MethodMove,
                tree: Tree, split: Split) -> tuple[str, list[str]]:
    """Remove `move.methods` from class `cls` (lines first..last); the class then derives
    from the mixin. Returns (class text, [method texts])."""
    drop: list[tuple[int, int]] = []
    moved: list[str] = []
    found = set()
    prev_end = cls.body[0].lineno - 1
    for node in cls.body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and \
                node.name in move.methods:
            drop.append((prev_end + 1, node.end_lineno))
            moved.append("".join(src.lines[prev_end:node.end_lineno]))
            found.add(node.name)
        prev_end = node.end_lineno
    for name in move.methods:
        if name not in found:
            tree.review.append(f"{split.source}: {move.host}.{name} not found (split table)")
    keep = [i for i in range(first, last + 1) if not any(a <= i <= b for a, b in drop)]
    text = "".join(src.lines[i - 1] for i in keep)
    header = re.compile(rf"^class {move.host}\s*(?:\(([^)]*)\))?\s*:", re.MULTILINE)
    m = header.search(text)
    if m is None:
        raise RelayerError(f"{split.source}: cannot find the header of class {move.host}")
    bases = ", ".join([move.mixin] + ([m.group(1).strip()] if m.group(1) else []))
    text = text[:m.start()] + f"class {move.host}({bases}):" + text[m.end():]
    return text, moved


def check_acyclic(needs: dict[str, dict[str, set[str]]], split: Split) -> None:
    seen: dict[str, int] = {}

    def visit(node: str, path: list[str]) -> None:
        seen[node] = 1
        for nxt in needs[node]:
            if seen.get(nxt) == 1:
                cycle = path[path.index(nxt):] + [nxt] if nxt in path else [node, nxt]
                detail = "; ".join(f"{a} uses {sorted(needs[a][b])} of {b}"
                                   for a, b in zip(cycle, cycle[1:]))
                raise RelayerError(f"splitting {split.source} would make a cycle: {detail}. "
                                   "Move those names to one piece in the split table.")
            if seen.get(nxt) is None:
                visit(nxt, path + [nxt])
        seen[node] = 2

    for module in needs:
        if module not in seen:
            visit(module, [module])


# ---------------------------------------------------------------------------------------
# Step 3: imports and dotted paths everywhere
# ---------------------------------------------------------------------------------------

class Router:
    def __init__(self, routes: dict[str, dict[str, str]], bare: dict[str, str]) -> None:
        self.routes = routes    # split source -> {name: module or "origin:name"}
        self.bare = bare        # split source -> module for a bare mention

    def module(self, module: str) -> str:
        return MOVES.get(module, module)

    def name(self, source: str, name: str) -> tuple[str, str] | None:
        """(new module, name there) for `name` imported from the split module `source`."""
        target = self.routes[source].get(name)
        if target is None:
            return None
        if ":" in target:  # re-export: take it from where the source took it
            origin, real = target.split(":")
            origin = self.module(origin)
            if origin in self.routes:
                return self.name(origin, real)
            return origin, real
        return target, name


def rewrite_imports(text: str, router: Router, where: str, tree: Tree) -> str:
    try:
        module_ast = ast.parse(text)
    except SyntaxError as err:
        tree.review.append(f"{where}: not parsed ({err}); its imports were not rewritten")
        return text
    lines = text.splitlines(keepends=True)
    edits: list[tuple[int, int, str]] = []
    for node in ast.walk(module_ast):
        if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            new = rewrite_from(node, lines, router, where, tree)
        elif isinstance(node, ast.Import):
            new = rewrite_import(node, lines, router, where, tree)
        else:
            continue
        if new is not None:
            edits.append((node.lineno, node.end_lineno, new))
    for first, last, new in sorted(edits, reverse=True):
        tail = lines[last - 1]
        after = tail[len(tail.rstrip("\n")):]
        lines[first - 1:last] = [new.rstrip("\n") + (after or "\n")]
    return "".join(lines)


def rewrite_from(node: ast.ImportFrom, lines: list[str], router: Router, where: str,
                 tree: Tree) -> str | None:
    module = node.module
    groups: dict[str, list[str]] = {}
    changed = False
    for a in node.names:
        target, name = module, a.name
        if module in router.routes:
            routed = router.name(module, a.name)
            if routed is None:
                tree.review.append(f"{where}:{node.lineno}: {a.name} from {module}: not "
                                   f"a name of it; left to {router.bare[module]}")
                routed = (router.bare[module], a.name)
            target, name = routed
        elif module in MOVES:
            target = MOVES[module]
        elif f"{module}.{a.name}" in MOVES:  # from package import submodule
            target, name = MOVES[f"{module}.{a.name}"].rsplit(".", 1)
        elif f"{module}.{a.name}" in router.routes:
            tree.by_hand.append(f"{where}:{node.lineno}: 'from {module} import {a.name}' "
                                "imports a split module as a name: rewrite its uses")
        if target != module or name != a.name:
            changed = True
        asname = a.asname or (a.name if name != a.name else None)
        alias = f" as {asname}" if asname and asname != name else ""
        groups.setdefault(target, []).append(name + alias)
    if not changed:
        return None
    if lines[node.lineno - 1][:node.col_offset].strip():
        tree.by_hand.append(f"{where}:{node.lineno}: import shares its line with other code: "
                            "rewrite it by hand")
        return None
    comments = statement_comments(lines, node)
    comment = comments[-1] if comments else ""
    indent = " " * node.col_offset
    return "".join(format_from_import(indent, target, names, comment)
                   for target, names in groups.items())


def rewrite_import(node: ast.Import, lines: list[str], router: Router, where: str,
                   tree: Tree) -> str | None:
    changed = False
    names = []
    for a in node.names:
        name = a.name
        if name in router.routes:
            tree.by_hand.append(f"{where}:{node.lineno}: 'import {name}' of a split module: "
                                "route its attribute uses by hand")
        if name in MOVES:
            name, changed = MOVES[name], True
        names.append(name + (f" as {a.asname}" if a.asname else ""))
    if not changed:
        return None
    comments = statement_comments(lines, node)
    comment = comments[-1] if comments else ""
    return " " * node.col_offset + f"import {', '.join(names)}" + \
        (f"  {comment}" if comment else "") + "\n"


def dotted_rewriter(router: Router):
    """re.sub over text: moved module paths, names of split modules, file paths."""
    moves = sorted(MOVES, key=len, reverse=True)
    move_re = re.compile(r"(?<![\w.])(" + "|".join(re.escape(m) for m in moves)
                         + r")(?![\w])")
    split_re = re.compile(r"(?<![\w.])(" + "|".join(re.escape(s) for s in router.routes)
                          + r")(?:\.(\w+))?(?![\w])")
    named_re = re.compile(r"`(\w+)`( of | from | in )`(" + "|".join(
        re.escape(s) for s in router.routes) + r")`")
    file_moves = {m.replace(".", "/") + ".py": MOVES[m].replace(".", "/") + ".py"
                  for m in MOVES}
    file_moves.update({s.source.replace(".", "/") + ".py": s.rest.replace(".", "/") + ".py"
                       for s in SPLITS if s.rest != s.source})
    file_re = re.compile(r"(?<![\w/])(" + "|".join(re.escape(f) for f in file_moves) + r")")

    def split_sub(m: re.Match) -> str:
        source, name = m.group(1), m.group(2)
        if name is not None:
            routed = router.name(source, name)
            if routed is not None:
                return f"{routed[0]}.{routed[1]}"
            return f"{router.bare[source]}.{name}"
        return router.bare[source]

    def named_sub(m: re.Match) -> str:
        routed = router.name(m.group(3), m.group(1))
        target = routed[0] if routed else router.bare[m.group(3)]
        return f"`{m.group(1)}`{m.group(2)}`{target}`"

    def apply(text: str) -> str:
        text = named_re.sub(named_sub, text)
        text = split_re.sub(split_sub, text)
        text = move_re.sub(lambda m: MOVES[m.group(1)], text)
        return file_re.sub(lambda m: file_moves[m.group(1)], text)

    return apply


def scope_files(tree: Tree) -> tuple[list[Path], list[Path]]:
    root = tree.root
    tracked = [root / p for p in git(root, "ls-files").split("\n") if p]
    if tree.dry_run:
        tracked += list(tree.pending)
    else:
        tracked += tree.new_files
        for old, new in MOVES.items():
            tracked.append(mod_path(root, new))
    files = {p for p in tracked if p.exists() or p in tree.pending}
    py, text = [], []
    for p in sorted(files):
        r = rel(root, p)
        if r in SELF:
            continue
        if p.suffix == ".py" and (r.split("/")[0] in PY_DIRS or r in PY_FILES):
            py.append(p)
        elif is_text_file(r):
            text.append(p)
    return py, text


def rewrite_everything(tree: Tree, router: Router) -> None:
    dotted = dotted_rewriter(router)
    py, text = scope_files(tree)
    for path in py + text:
        if not (path.exists() or path in tree.pending):
            continue
        old = tree.read(path)
        new = old
        if path.suffix == ".py":
            new = rewrite_imports(new, router, rel(tree.root, path), tree)
        new = dotted(new)
        if new != old:
            tree.log.append(f"rewrite {rel(tree.root, path)}")
            tree.write(path, new)
            if path.suffix == ".py":  # lines a longer module path pushed over the limit
                before = {dotted(line) for line in old.splitlines() if len(line) > LINE_LIMIT}
                tree.long_lines += [(path, line) for line in new.splitlines()
                                    if len(line) > LINE_LIMIT and line not in before]


# ---------------------------------------------------------------------------------------
# Step 4: exact text edits, package docstrings
# ---------------------------------------------------------------------------------------

def doc_edits(tree: Tree) -> None:
    for name, old, new in DOC_EDITS:
        path = tree.root / name
        if not (path.exists() or path in tree.pending):
            tree.by_hand.append(f"{name}: missing; wanted to replace {old[:60]!r}...")
            continue
        text = tree.read(path)
        if old not in text:
            tree.by_hand.append(f"{name}: text not found, edit by hand: {old[:70]!r}... -> "
                                f"{new[:70]!r}...")
            continue
        tree.write(path, text.replace(old, new, 1))
        tree.log.append(f"edit {name}: {old[:50]!r}...")
    for package, doc in PACKAGE_DOCS.items():
        init = pkg_dir(tree.root, package) / "__init__.py"
        if tree.read(init).strip() == "":
            tree.write(init, doc)
            tree.log.append(f"docstring {rel(tree.root, init)}")
        else:
            tree.review.append(f"{rel(tree.root, init)} is not empty: its layer docstring "
                               "was not written")


def bare_mentions(tree: Tree) -> None:
    """A split module that keeps its name (model_eso: the observer) may be named in prose
    for the whole old module: list those mentions (outside the split's own files)."""
    kept = [s for s in SPLITS if s.rest == s.source]
    if not kept:
        return
    made = {mod_path(tree.root, p.module) for s in SPLITS for p in s.pieces} | \
        {mod_path(tree.root, s.rest) for s in SPLITS}
    pattern = re.compile(r"(?<![\w.])(" + "|".join(re.escape(s.source) for s in kept)
                         + r")(?![\w]|\.\w)")
    py, text = scope_files(tree)
    for path in py + text:
        if path in made or not (path.exists() or path in tree.pending):
            continue
        for i, line in enumerate(tree.read(path).splitlines(), 1):
            if pattern.search(line) and not re.match(r"\s*(from|import) ", line):
                tree.review.append(f"{rel(tree.root, path)}:{i}: names "
                                   f"{pattern.search(line).group(1)} (now the observer only): "
                                   f"{line.strip()[:70]}")


# ---------------------------------------------------------------------------------------
# Step 5: check
# ---------------------------------------------------------------------------------------

def src_imports(root: Path):
    for path in sorted((root / "src").rglob("*.py")):
        parts = path.relative_to(root / "src").with_suffix("").parts
        module = ".".join(p for p in parts if p != "__init__")
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                for a in node.names:
                    yield path, module, node.lineno, a.name
            elif isinstance(node, ast.ImportFrom):
                base = module.split(".")
                if not path.name == "__init__.py":
                    base = base[:-1]
                target = node.module or ""
                if node.level:
                    target = ".".join(base[:len(base) - node.level + 1]
                                      + ([target] if target else []))
                yield path, module, node.lineno, target


def check(tree: Tree) -> list[str]:
    root = tree.root
    problems = []
    for path in sorted(root.rglob("*.py")):
        if ".venv" in path.parts or ".git" in path.parts:
            continue
        try:
            ast.parse(path.read_text(encoding="utf-8"))
        except SyntaxError as err:
            problems.append(f"{rel(root, path)}: does not parse: {err}")
    for path, module, line, target in src_imports(root):
        if path.name == "__main__.py":
            continue
        mine, theirs = LAYERS.get(module.split(".")[0]), LAYERS.get(target.split(".")[0])
        if mine is not None and theirs is not None and theirs > mine:
            problems.append(f"{rel(root, path)}:{line}: {module} ({LAYER_NAMES[mine]}) imports "
                            f"{target} ({LAYER_NAMES[theirs]})")
    old_paths = re.compile(r"(?<![\w.])(" + "|".join(
        re.escape(m) for m in list(MOVES) + [s.source for s in SPLITS if s.rest != s.source])
        + r")(?![\w])")
    py, text = scope_files(tree)
    for path in py + text:
        for i, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            if old_paths.search(line):
                problems.append(f"{rel(root, path)}:{i}: old module path: {line.strip()}")
    return problems


# ---------------------------------------------------------------------------------------

def relayer(tree: Tree) -> Tree:
    do_moves(tree)
    routes = {s.source: split_module(tree, s) for s in SPLITS}
    router = Router(routes, {s.source: s.bare_target for s in SPLITS})
    rewrite_everything(tree, router)
    doc_edits(tree)
    bare_mentions(tree)
    for path, line in tree.long_lines:
        if line in tree.read(path).splitlines():
            tree.review.append(f"{rel(tree.root, path)}: a line is now {len(line)} characters "
                               f"(rewrap it): {line.strip()[:60]}...")
    return tree


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkout", type=Path, help="root of the checkout to re-layer")
    parser.add_argument("--dry-run", action="store_true", help="change nothing, say what")
    parser.add_argument("--allow-dirty", action="store_true",
                        help="run on a checkout with uncommitted changes")
    args = parser.parse_args(argv)
    root = args.checkout.resolve()
    try:
        if not preflight(root, args.allow_dirty):
            print(f"{root}: already re-layered, nothing to do")
            return 0
        # the whole run on paper first: a split table that no longer fits stops it here,
        # before anything is moved
        tree = relayer(Tree(root, dry_run=True))
        if not args.dry_run:
            try:
                tree = relayer(Tree(root, dry_run=False))
            except Exception:
                print("relayer: stopped half way; start again from a clean checkout (git "
                      "reset --hard && git clean -fd src)", file=sys.stderr)
                raise
    except RelayerError as err:
        print(f"relayer: {err}", file=sys.stderr)
        return 2
    for line in tree.log:
        print(line)
    if args.dry_run:
        print(f"dry run: {len(tree.pending)} files would be written; nothing changed")
    else:
        git(root, "add", "--", *sorted(rel(root, p) for p in tree.touched))
        problems = check(tree)
        for line in problems:
            print(f"CHECK: {line}")
        if problems:
            tree.by_hand.append(f"{len(problems)} check problem(s) above")
    for line in tree.review:
        print(f"REVIEW: {line}")
    for line in tree.by_hand:
        print(f"BY HAND: {line}")
    if not args.dry_run:
        print("staged; review with git diff --cached -M, then commit")
    return 1 if tree.by_hand else 0


if __name__ == "__main__":
    sys.exit(main())
