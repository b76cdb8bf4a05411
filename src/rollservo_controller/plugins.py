"""Controllers from other distributions: the ``rollservo.controllers`` entry-point group.

A distribution registers a controller with an entry point whose object is a
`ControllerPlugin`::

    [project.entry-points."rollservo.controllers"]
    pd_ff_example = "pd_controller:PLUGIN"

The plugin names its parameters (a frozen dataclass of `rollservo_core.params.spec` fields,
with units and ranges: the section ``controllers.<name>`` of the params YAML, live-settable
on the controller node like ours) and a factory of its law. A law is a small object, one
per rig, with

* ``reset(position_m)``: at rest at `position_m` (m);
* ``step(sample) -> u``: one control period (`Sample`), the normalised valve command, a
  finite number in [-1, 1];
* optionally ``coast(sample)``: a sample that never came (``sample.y`` is NaN, the plant
  holds the last command); without it the law is simply not stepped;
* optionally ``engage(position_m)``: re-engage after a stall, from the estimated or
  measured position (the built-in controllers restart their reference smoother there).

Or, for speed, the plugin gives a compiled form instead (``kernel``): a ``NamedTuple`` of
arrays with the whole state and design of a batch of rigs, and a numba row function that
steps one rig of it, registered with `rollservo_controller.kernels.register_row` (the
built-in controllers' form, `rollservo_controller.kernels`). It then runs in the compiled
offline loop and through the same kernels on the ROS nodes (`KernelPluginController`).

`PluginController` runs the laws of a batch of rigs on the interface of the built-in
controllers (`rollservo_controller.controllers.Controller`), so the loop halves, the
offline simulator, the ROS nodes, the sweep and the tuning run a plugin as they run ours,
in a Python loop (not compiled). A plugin that raises, returns a non-finite or
out-of-range command, or whose entry point does not import, is a `PluginError` that names
it and where it comes from.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
from collections.abc import Callable, Collection, Mapping
from dataclasses import dataclass
from importlib import metadata
from typing import Any, NamedTuple, Protocol

import numpy as np

from rollservo_controller.errors import ControllerError
from rollservo_controller.kernels import (
    KernelController,
    coast_batch,
    engage_batch,
    has_row,
    observe_batch,
)
from rollservo_core import PLUGIN_GROUP
from rollservo_core.batch import as_batch
from rollservo_core.config import read_params_file
from rollservo_core.params import build

ENTRY_POINT_GROUP = PLUGIN_GROUP
RESERVED_NAMES = ("all", "external")
"""Names no plugin may take besides the built-in controllers' (command-line choices)."""


class PluginError(ControllerError):
    """A controller plugin failed: it does not import, raised, or returned a bad command.
    The message names the plugin and its entry point."""


class Sample(NamedTuple):
    """What a law gets each control period (SI units)."""

    y: float
    """Measured position, m (NaN in `coast`: no measurement)."""
    aim: float
    """The reference where this command acts, m (x_d at t_k + d T + the plugin's lead)."""
    applied: float
    """The command the plant applied over the period that just ended, normalised [-1, 1];
    NaN if not known."""
    period_s: float
    """Control period T, s."""


class Law(Protocol):
    """One rig's controller of a plugin (``coast`` and ``engage`` are optional)."""

    def reset(self, position_m: float) -> None: ...

    def step(self, sample: Sample) -> float: ...


@dataclass(frozen=True)
class ControllerPlugin:
    """What an entry point of the ``rollservo.controllers`` group names.

    Parameters
    ----------
    name : str
        The controller's name (``--controller NAME``); must equal the entry point's name.
    params : type
        Frozen dataclass of `rollservo_core.params.spec` fields: the section
        ``controllers.<name>``.
    make : callable, optional
        ``make(params, period_s, plant) -> Law``: one law per rig; `plant` is the nominal
        `rollservo_plant.params.PlantParams` of the scenario.
    kernel : callable, optional
        The compiled form, used instead of `make` when given:
        ``kernel(params, period_s, plant, positions) -> NamedTuple``, the state and design
        of ``len(positions)`` rigs at rest at `positions` (m, (N,)), with at least the
        fields ``u`` ((N,) float64, the commands), ``rejected_measurements`` ((N,) int64)
        and ``estimate`` ((N, 0), or (N, 4) with an observer's z1..z4), and optionally
        ``td`` (a `rollservo_controller.td.TdKernel`, the reference smoother the loop logs
        and restarts after a stall). Its row function, registered with
        `rollservo_controller.kernels.register_row`, steps rig i:
        ``row(kernel, i, y, x_d, applied, use_applied)``, writing ``kernel.u[i]``; y is NaN
        for a sample that never came.
    predicts : bool, optional
        With `kernel`: its row steps sensibly without a measurement (a model to predict
        with), so its packets carry predictions rather than its command held.
    tunable : mapping of str to (float, float), optional
        Parameters ``rollservo-tune`` searches, name -> (low, high), searched on a log
        scale (both > 0).
    params_file : path, optional
        A ROS 2 params file packaged with the plugin: its section ``controllers.<name>``
        gives the parameters' packaged values over the dataclass defaults
        (`packaged_params`); a user's params file overrides them.
    reference_lead_s : float, optional
        How far beyond the time its command acts the law wants its aim, s.
    description : str, optional
        One line for ``--list-controllers``.
    """

    name: str
    params: type
    make: Callable[..., Law] | None = None
    kernel: Callable[..., tuple] | None = None
    predicts: bool = False
    tunable: Mapping[str, tuple[float, float]] = dataclasses.field(default_factory=dict)
    params_file: str | os.PathLike[str] | None = None
    reference_lead_s: float = 0.0
    description: str = ""


@dataclass(frozen=True)
class InstalledPlugin:
    """One entry point of the group: its plugin, or why it cannot be used."""

    name: str
    origin: str
    """Distribution, version and entry point, e.g. ``pd-controller 0.1.0 (pd = pd:PLUGIN)``."""
    plugin: ControllerPlugin | None
    error: str | None


def _origin(entry: metadata.EntryPoint) -> str:
    dist = entry.dist
    where = f"{dist.name} {dist.version}" if dist is not None else "unknown distribution"
    return f"{where} ({entry.name} = {entry.value})"


def _checked_plugin(entry: metadata.EntryPoint, reserved: Collection[str]) -> InstalledPlugin:
    origin = _origin(entry)

    def refused(why: str) -> InstalledPlugin:
        return InstalledPlugin(entry.name, origin, None, why)

    if entry.name in reserved or entry.name in RESERVED_NAMES:
        return refused("refused: the name of a built-in controller or command-line choice")
    try:
        plugin = entry.load()
    except Exception as exc:  # any import failure of someone else's code
        return refused(f"does not import: {type(exc).__name__}: {exc}")
    if not isinstance(plugin, ControllerPlugin):
        return refused(f"names a {type(plugin).__name__}, not a ControllerPlugin")
    if plugin.name != entry.name:
        return refused(f"its ControllerPlugin is named {plugin.name!r}, not {entry.name!r}")
    if not (dataclasses.is_dataclass(plugin.params) and isinstance(plugin.params, type)):
        return refused("its params is not a dataclass")
    if plugin.make is None and plugin.kernel is None:
        return refused("its ControllerPlugin has neither make nor kernel")
    return InstalledPlugin(entry.name, origin, plugin, None)


@functools.cache
def _discovered(reserved: tuple[str, ...]) -> tuple[InstalledPlugin, ...]:
    entries = sorted(metadata.entry_points(group=ENTRY_POINT_GROUP), key=lambda e: e.name)
    return tuple(_checked_plugin(entry, reserved) for entry in entries)


def installed(reserved: Collection[str]) -> tuple[InstalledPlugin, ...]:
    """Every entry point of the group (read once per process), each checked: a name in
    `reserved` (the built-in controllers) or `RESERVED_NAMES` is refused."""
    return _discovered(tuple(sorted(reserved)))


def forget_installed() -> None:
    """Read the entry points again on the next call (after installing a plugin)."""
    _discovered.cache_clear()
    _packaged.cache_clear()


def packaged_params(plugin: ControllerPlugin) -> Any:
    """`plugin`'s parameters as packaged: its dataclass defaults, with the section
    ``controllers.<name>`` of its `params_file` (if any) over them; a bad value is a
    `rollservo_core.errors.ParameterError` naming the key and the file."""
    path = None if plugin.params_file is None else str(plugin.params_file)
    return _packaged(plugin.params, plugin.name, path)


@functools.cache
def _packaged(kind: type, name: str, path: str | None) -> Any:
    if path is None:
        return kind()
    sections = read_params_file(path).get("controllers") or {}
    return build(kind, sections.get(name) or {}, source=path, prefix=f"controllers.{name}.")


def working(reserved: Collection[str]) -> dict[str, ControllerPlugin]:
    """The plugins that can be used, by name."""
    return {p.name: p.plugin for p in installed(reserved) if p.plugin is not None}


def find(name: str, reserved: Collection[str]) -> ControllerPlugin | None:
    """The plugin `name`; None if no entry point has that name; `PluginError` if it has
    one that cannot be used."""
    for entry in installed(reserved):
        if entry.name == name:
            if entry.plugin is None:
                raise PluginError(f"controller plugin {name!r} from {entry.origin}: {entry.error}")
            return entry.plugin
    return None


class _OfPlugin:
    """What both forms of a plugin's controller know of it, and how they call its code."""

    def __init__(self, plugin: ControllerPlugin, period_s: float, batch: int) -> None:
        self.plugin = plugin
        self.name = plugin.name
        self.reference_lead_s = float(plugin.reference_lead_s)
        self.period_s = float(period_s)
        self.batch = int(batch)

    def _call(self, what: str, fn: Callable[..., Any], *args: Any) -> Any:
        try:
            return fn(*args)
        except Exception as exc:  # someone else's code: name it, keep the cause
            raise PluginError(
                f"controller plugin {self.name!r}: {what} raised {type(exc).__name__}: {exc}"
            ) from exc


class PluginController(_OfPlugin):
    """The laws of a plugin for a batch of rigs, on the built-in controllers' interface.

    A non-finite measurement is rejected (counted in ``rejected_measurements``) and the
    rig coasts instead of stepping, as the built-in controllers do. A law has no compiled
    kernel (``kernel`` is None) and no model to predict with (``predicts`` is False: its
    packets repeat its command, which the plant holds).
    """

    predicts = False
    kernel = None
    estimate = None

    def __init__(
        self, plugin: ControllerPlugin, params: Any, period_s: float, batch: int, plant: Any
    ) -> None:
        super().__init__(plugin, period_s, batch)
        make = plugin.make
        assert make is not None  # (PluginController: the plugins with a law)
        self.laws = [self._call("make", make, params, period_s, plant) for _ in range(batch)]
        self.u = np.zeros(self.batch)
        self.rejected_measurements = np.zeros(self.batch, dtype=np.int64)
        self._aim = np.zeros(self.batch)

    def _command(self, u: Any, i: int) -> float:
        try:
            value = float(u)
        except (TypeError, ValueError):
            value = math.nan
        if not (math.isfinite(value) and -1.0 <= value <= 1.0):
            raise PluginError(
                f"controller plugin {self.name!r}: step returned {u!r} (rig {i}); a command "
                "must be a finite number in [-1, 1]"
            )
        return value

    def reset(self, position_m: float | np.ndarray = 0.0) -> None:
        """All rigs at rest at `position_m` (m), the command 0."""
        positions = as_batch(position_m, self.batch)
        for law, position in zip(self.laws, positions, strict=True):
            self._call("reset", law.reset, float(position))
        self.u[:] = 0.0
        self.rejected_measurements[:] = 0
        self._aim[:] = positions

    def step(
        self,
        y: np.ndarray | float,
        x_d: np.ndarray | float,
        applied: np.ndarray | float | None = None,
    ) -> np.ndarray:
        """One control period of every rig: measured `y` (m), aim `x_d` (m), the command
        the plant `applied` (None: not known) -> the commands, (N,) (a new array)."""
        ys, aims = as_batch(y, self.batch), as_batch(x_d, self.batch)
        known = as_batch(math.nan if applied is None else applied, self.batch)
        for i, law in enumerate(self.laws):
            sample = Sample(float(ys[i]), float(aims[i]), float(known[i]), self.period_s)
            if not math.isfinite(sample.y):
                self.rejected_measurements[i] += 1
                self._coast_law(law, sample._replace(y=math.nan))
                continue
            self.u[i] = self._command(self._call("step", law.step, sample), i)
        self._aim[:] = aims
        return self.u.copy()

    def _coast_law(self, law: Law, sample: Sample) -> None:
        coast = getattr(law, "coast", None)
        if coast is not None:
            self._call("coast", coast, sample)

    def coast(self, x_d: np.ndarray | float) -> None:
        """A sample that never came: each law's ``coast`` (if it has one) with the held
        command as the applied one; the commands stay held."""
        aims = as_batch(x_d, self.batch)
        for i, law in enumerate(self.laws):
            self._coast_law(law, Sample(math.nan, float(aims[i]), float(self.u[i]), self.period_s))
        self._aim[:] = aims

    def observe(
        self, y: np.ndarray, x_d: np.ndarray, applied: np.ndarray, next_input: np.ndarray
    ) -> None:
        """A sample of a backlog that will not be answered: stepped with the command the
        plant applied; the command then held is `next_input`, the one it applied next."""
        self.step(y, x_d, applied)
        self.u[:] = as_batch(next_input, self.batch)

    def engage(self, y: np.ndarray | float) -> None:
        """Re-engage after a stall at the measured position (each law's ``engage``, if any)."""
        positions = as_batch(y, self.batch)
        for law, position in zip(self.laws, positions, strict=True):
            engage = getattr(law, "engage", None)
            if engage is not None:
                self._call("engage", engage, float(position))

    @property
    def reference(self) -> np.ndarray:
        """(N, 4): the last aim and zeros (a plugin has no reference smoother to show)."""
        out = np.zeros((self.batch, 4))
        out[:, 0] = self._aim
        return out


class KernelPluginController(_OfPlugin, KernelController):
    """A plugin's compiled form (``ControllerPlugin.kernel``) on the built-in controllers'
    interface: stepped by the same compiled kernels as ours (`rollservo_controller.kernels`),
    offline inside the compiled loop. A kernel of the wrong shape, a row that is not
    registered, or a command that is not finite and in [-1, 1] is a `PluginError` naming
    the plugin."""

    kernel: Any  # the plugin's NamedTuple

    def __init__(
        self, plugin: ControllerPlugin, params: Any, period_s: float, batch: int, plant: Any
    ) -> None:
        super().__init__(plugin, period_s, batch)
        self.predicts = bool(plugin.predicts)
        self._design = (params, self.period_s, plant)
        self.reset()

    def reset(self, position_m: float | np.ndarray = 0.0) -> None:
        """A new kernel: all rigs at rest at `position_m` (m)."""
        positions = as_batch(position_m, self.batch).astype(float)
        make_kernel: Callable[..., Any] | None = self.plugin.kernel
        assert make_kernel is not None  # (KernelPluginController: the compiled plugins)
        kernel = self._call("kernel", make_kernel, *self._design, positions.copy())
        self._check(kernel)
        self.kernel = kernel
        self.u = kernel.u
        self.rejected_measurements = kernel.rejected_measurements
        self._aim = positions

    def _check(self, kernel: Any) -> None:
        def bad(why: str) -> PluginError:
            return PluginError(f"controller plugin {self.name!r}: its kernel {why}")

        if not (isinstance(kernel, tuple) and hasattr(kernel, "_asdict")):
            raise bad(f"is a {type(kernel).__name__}, not a NamedTuple")
        n = self.batch
        fields_of = kernel._asdict()
        for field, dtype, ndim in (
            ("u", np.float64, 1),
            ("rejected_measurements", np.int64, 1),
            ("estimate", np.float64, 2),
        ):
            a = fields_of.get(field)
            if not (isinstance(a, np.ndarray) and a.dtype == dtype and a.ndim == ndim):
                raise bad(f"needs a field {field!r}: a {ndim}-D {np.dtype(dtype)} array")
            if a.shape[0] != n:
                raise bad(f"field {field!r} has {a.shape[0]} rows, not the batch's {n}")
        columns = np.shape(fields_of["estimate"])[1]
        if columns not in (0, 4):
            raise bad(f"field 'estimate' has {columns} columns, not 0 or 4")
        if not has_row(type(kernel)):
            raise bad(
                f"type {type(kernel).__name__} has no row function "
                "(rollservo_controller.kernels.register_row)"
            )

    def step(
        self,
        y: np.ndarray | float,
        x_d: np.ndarray | float,
        applied: np.ndarray | float | None = None,
    ) -> np.ndarray:
        """`KernelController.step`, its commands checked."""
        u = self._call("step", super().step, y, x_d, applied)
        check_commands(self.name, u)
        self._aim[:] = as_batch(x_d, self.batch)
        return u

    def coast(self, x_d: np.ndarray | float) -> None:
        """`rollservo_controller.kernels.coast_row` of every rig."""
        aims = as_batch(x_d, self.batch)
        coast_batch(self.kernel, aims)
        self._aim[:] = aims

    def observe(
        self, y: np.ndarray, x_d: np.ndarray, applied: np.ndarray, next_input: np.ndarray
    ) -> None:
        """`rollservo_controller.kernels.observe_row` of every rig."""
        observe_batch(self.kernel, y, x_d, applied, next_input)
        self._aim[:] = as_batch(x_d, self.batch)

    def engage(self, y: np.ndarray) -> None:
        """`rollservo_controller.kernels.engage_row` of every rig."""
        engage_batch(self.kernel, as_batch(y, self.batch))

    @property
    def reference(self) -> np.ndarray:
        """(N, 4): the TD output with a ``td`` field, else the last aim and zeros."""
        if "td" in self.kernel._fields:
            return self.kernel.td.out.copy()
        out = np.zeros((self.batch, 4))
        out[:, 0] = self._aim
        return out

    @property
    def estimate(self) -> np.ndarray | None:
        """(N, 4) observer estimate z1..z4, or None without one."""
        return self.kernel.estimate if self.kernel.estimate.shape[1] else None


def check_commands(name: str, u: np.ndarray, where: str = "step returned") -> None:
    """`PluginError` naming plugin `name` unless every command of `u` ((N,) per rig, or
    (N, n) per rig and sample) is finite and in [-1, 1]."""
    bad = ~(np.abs(u) <= 1.0)  # NaN: bad
    if bad.any():
        at = tuple(int(j) for j in np.argwhere(bad)[0])
        place = f"rig {at[0]}" + (f", sample {at[1]}" if len(at) > 1 else "")
        raise PluginError(
            f"controller plugin {name!r}: {where} {float(u[at])!r} ({place}); a command must "
            "be a finite number in [-1, 1]"
        )
