"""Controllers on one interface: ``ntsmc_adrc``, ``ntsmc_adrc_paper``, ``ntsmc``, ``pid_ff``,
``ladrc``.

Every controller gets the same inputs, the measured position y (m) and the raw reference
x_d (m), once per control period T, and returns the normalised valve command u in [-1, 1].
All of them smooth x_d with the same third-order TD, so they track the same trajectory.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, NamedTuple, Protocol

import numba
import numpy as np

from rollservo_core.batch import as_batch

from rollservo_controller import plugins
from rollservo_controller.errors import ControllerError
from rollservo_controller.eso import EsoKernel, EsoParams, ExtendedStateObserver, eso_row
from rollservo_controller.kernels import (
    KernelController,
    accept_measurement,
    coast_batch,
    engage_batch,
    observe_batch,
    register_row,
    saturate,
)
from rollservo_controller.ladrc import LadrcParams, LinearAdrc
from rollservo_controller.plugins import KernelPluginController, PluginController
from rollservo_controller.discrete_ntsmc import DiscreteNtsmcParams
from rollservo_controller.ntsmc_adrc import ModelAssistedNtsmcAdrc, ModelNtsmcAdrcConfig
from rollservo_controller.model_eso import ModelEsoParams
from rollservo_controller.ntsmc import NtsmcKernel, NtsmcLaw, NtsmcParams, ntsmc_law_row
from rollservo_controller.setpoint import SetpointParams
from rollservo_controller.td import TdKernel, TdParams, ThirdOrderTD, td_row
from rollservo_core.params import build, spec
from rollservo_plant.params import PlantParams


@dataclass(frozen=True)
class PidFfParams:
    """PID on the position error plus velocity feed-forward u_ff = x_d' / K_v."""

    bandwidth_rad_s: float = spec(
        247.8, "rad/s", low=0.0, low_open=True, doc="loop crossover; K_p = bandwidth / K_v"
    )
    integral_time_s: float = spec(0.0, "s", low=0.0, doc="T_i; 0 disables the integral")
    derivative_time_s: float = spec(0.0, "s", low=0.0, doc="T_d; 0 disables the derivative")
    derivative_filter_s: float = spec(
        0.002, "s", low=0.0, low_open=True, doc="first-order filter on the derivative"
    )
    velocity_gain_m_s: float = spec(
        0.02567,
        "m/s",
        low=0.0,
        low_open=True,
        doc="K_v: piston speed per unit command (K_q x_v,max/A_p)",
    )
    feedforward: bool = spec(True, doc="add x_d' / K_v")


@dataclass(frozen=True)
class ControllerConfig:
    """All tunable parameters of every controller (the ``controllers`` config section)."""

    td: TdParams = field(default_factory=TdParams)
    model_eso: ModelEsoParams = field(default_factory=ModelEsoParams)
    discrete_ntsmc: DiscreteNtsmcParams = field(default_factory=DiscreteNtsmcParams)
    eso: EsoParams = field(default_factory=EsoParams)
    ntsmc_adrc: NtsmcParams = field(default_factory=NtsmcParams)
    ntsmc: DiscreteNtsmcParams = field(
        default_factory=lambda: DiscreteNtsmcParams(
            bandwidth_rad_s=3415.0,
            reaching_gain_1_s=847.4,
            compensate_disturbance=False,
            switching_gain_m_s3=1000.0,
            boundary_layer_m_s2=1e-9,
        )
    )
    pid_ff: PidFfParams = field(default_factory=PidFfParams)
    ladrc: LadrcParams = field(default_factory=LadrcParams)
    setpoint: SetpointParams = field(default_factory=SetpointParams)
    plugins: tuple[tuple[str, Any], ...] = ()
    """Sections of installed controller plugins given in the config, (name, params) in
    name order (`rollservo_controller.plugins`); a plugin not listed takes its packaged
    parameters (`rollservo_controller.plugins.packaged_params`)."""

    SECTIONS = {
        "td": TdParams,
        "model_eso": ModelEsoParams,
        "discrete_ntsmc": DiscreteNtsmcParams,
        "eso": EsoParams,
        "ntsmc_adrc": NtsmcParams,
        "ntsmc": DiscreteNtsmcParams,
        "pid_ff": PidFfParams,
        "ladrc": LadrcParams,
        "setpoint": SetpointParams,
    }

    @classmethod
    def sections(cls) -> dict[str, type]:
        """Every section: the built-in ones, then one per installed plugin (its name)."""
        found = plugins.working(CONTROLLERS)
        return {**cls.SECTIONS, **{name: p.params for name, p in found.items()}}

    def section(self, name: str) -> Any:
        """The parameters of section `name` (a plugin's: as given, or its defaults)."""
        if name in self.SECTIONS:
            return getattr(self, name)
        given = dict(self.plugins)
        if name in given:
            return given[name]
        plugin = plugins.working(CONTROLLERS).get(name)
        if plugin is None:
            raise ControllerError(f"no controller section {name!r}")
        return plugins.packaged_params(plugin)

    def replace_sections(self, changes: Mapping[str, Any]) -> ControllerConfig:
        """A copy with the sections in `changes` (name -> parameters) replaced."""
        builtin = {k: v for k, v in changes.items() if k in self.SECTIONS}
        given = {**dict(self.plugins), **{k: v for k, v in changes.items() if k not in builtin}}
        return dataclasses.replace(self, **builtin, plugins=tuple(sorted(given.items())))

    @classmethod
    def from_mapping(
        cls, values: Mapping[str, Any], *, source: str | None = None, prefix: str = ""
    ) -> ControllerConfig:
        """Validated config from a nested mapping; errors name ``prefix`` + key and `source`."""
        from rollservo_core.errors import ParameterError

        sections = cls.sections()
        unknown = set(values) - set(sections)
        if unknown:
            key = sorted(unknown)[0]
            raise ParameterError(
                prefix + key, "unknown key; known keys: " + ", ".join(sections), source
            )
        defaults = cls()
        parts: dict[str, Any] = {}
        for name, kind in sections.items():
            if name not in cls.SECTIONS and name not in values:
                continue  # a plugin's section not given: its defaults
            base = defaults.section(name).__dict__
            parts[name] = build(
                kind,
                {**base, **dict(values.get(name, {}) or {})},
                source=source,
                prefix=f"{prefix}{name}.",
            )
        return cls().replace_sections(parts)


class Controller(Protocol):
    """What the runner and the ROS node need from a controller.

    ``reference_lead_s``: how far beyond the time its command starts acting (t_k + d T)
    the controller wants the reference sampled, s (`rollservo_sim.loop.ControllerLoop.aim`).
    ``kernel``: its state and design as arrays (`rollservo_controller.kernels`).
    ``predicts``: whether its packets carry a prediction from its model (`predict_row`),
    or only its command repeated (a hold).
    """

    name: str
    predicts: bool
    u: np.ndarray
    rejected_measurements: np.ndarray
    reference_lead_s: float

    @property
    def kernel(self) -> tuple | None: ...

    def reset(self, position_m: float | np.ndarray = 0.0) -> None: ...

    def step(
        self,
        y: np.ndarray | float,
        x_d: np.ndarray | float,
        applied: np.ndarray | float | None = None,
    ) -> np.ndarray: ...

    @property
    def reference(self) -> np.ndarray: ...

    @property
    def estimate(self) -> np.ndarray | None: ...


PLUGIN_CONTROLLERS = (PluginController, KernelPluginController)
"""A plugin's controller: it coasts, observes and re-engages through its own methods."""


def coast(ctrl: Controller, x_d: np.ndarray | float) -> None:
    """Advance `ctrl` over a sample that never arrived: the plant held the last command
    (`rollservo_controller.kernels.coast_row`; a plugin: its laws' ``coast``). The next
    real sample then finds the observer where the plant is, not one period behind."""
    if isinstance(ctrl, PLUGIN_CONTROLLERS):
        ctrl.coast(x_d)
    else:
        coast_batch(ctrl.kernel, as_batch(x_d, ctrl.u.shape[0]))


def observe(
    ctrl: Controller, y: np.ndarray, x_d: np.ndarray, applied: np.ndarray, next_input: np.ndarray
) -> None:
    """Step `ctrl` through a sample of a backlog it will not answer, with the command the
    plant applied; it then holds `next_input` (`rollservo_controller.kernels.observe_row`)."""
    if isinstance(ctrl, PLUGIN_CONTROLLERS):
        ctrl.observe(y, x_d, applied, next_input)
    else:
        observe_batch(ctrl.kernel, y, x_d, applied, next_input)


def engage(ctrl: Controller, y: np.ndarray) -> None:
    """Bumpless re-engagement after a stall (`rollservo_controller.kernels.engage_row`)."""
    if isinstance(ctrl, PLUGIN_CONTROLLERS):
        ctrl.engage(y)
    else:
        engage_batch(ctrl.kernel, y)


class PaperNtsmcAdrcKernel(NamedTuple):
    """State and design of `NtsmcAdrc` for `paper_ntsmc_adrc_row`."""

    u: np.ndarray
    rejected_measurements: np.ndarray
    estimate: np.ndarray
    td: TdKernel
    last_y: np.ndarray
    recoveries: np.ndarray
    eso: EsoKernel
    law: NtsmcKernel
    jerk_column: int
    """TD output the law feeds forward: 2 (x_d'', the printed law) or 3 (x_d''')."""
    surface: np.ndarray
    period: float


@register_row(PaperNtsmcAdrcKernel)
@numba.njit(cache=True, inline="always")
def paper_ntsmc_adrc_row(c, i, y, x_d, applied, use_applied):
    """TD (eq. 7-8) -> fal ESO (eq. 9-10) -> NTSMC (eq. 11-12) with -z4, for rig `i`; a
    non-finite command restarts the ESO at the measurement (counted in `recoveries`)."""
    y = accept_measurement(y, c.last_y, c.rejected_measurements, i)
    td_row(c.td, i, x_d, c.period)
    ref = c.td.out[i]
    eso_row(c.eso, i, y, c.u[i], c.period)
    z = c.eso.z[i]
    u, c.surface[i] = ntsmc_law_row(
        c.law, z[0] - ref[0], z[1] - ref[1], z[2] - ref[2], ref[c.jerk_column], z[3]
    )
    c.u[i], diverged = saturate(u)
    if diverged:  # never hand nan/inf to the valve: restart the estimator instead
        c.recoveries[i] += 1
        z[:] = 0.0
        z[0] = y


class PidFfKernel(NamedTuple):
    """State and gains of `PidFeedForward` for `pid_ff_row`."""

    u: np.ndarray
    rejected_measurements: np.ndarray
    estimate: np.ndarray
    """(N, 0): no observer."""
    td: TdKernel
    last_y: np.ndarray
    integral: np.ndarray
    derivative: np.ndarray
    previous_error: np.ndarray
    proportional_gain: float
    velocity_gain: float
    feedforward: bool
    derivative_time: float
    derivative_filter: float
    integral_time: float
    period: float


@register_row(PidFfKernel)
@numba.njit(cache=True, inline="always")
def pid_ff_row(c, i, y, x_d, applied, use_applied):
    """PID on the TD reference with velocity feed-forward and conditional integration
    (no wind-up while the valve saturates), for rig `i`. Without a valid measurement (a
    missed sample, a packet's prediction) the position is predicted with the model the
    feed-forward inverts: the piston moves K_v u per unit command."""
    if not math.isfinite(y):
        c.last_y[i] += c.velocity_gain * c.u[i] * c.period
    y = accept_measurement(y, c.last_y, c.rejected_measurements, i)
    td_row(c.td, i, x_d, c.period)
    ref = c.td.out[i]
    kp, dt = c.proportional_gain, c.period
    e = ref[0] - y
    u = kp * e
    if c.feedforward:
        u = u + ref[1] / c.velocity_gain
    if c.derivative_time > 0.0:
        a = dt / (c.derivative_filter + dt)
        c.derivative[i] += a * ((e - c.previous_error[i]) / dt - c.derivative[i])
        u = u + kp * c.derivative_time * c.derivative[i]
    c.previous_error[i] = e
    if c.integral_time > 0.0:
        candidate = c.integral[i] + kp * dt / c.integral_time * e
        if abs(u + candidate) <= 1.0:
            c.integral[i] = candidate
        u = u + c.integral[i]
    c.u[i] = saturate(u)[0]


class _TdController(KernelController):
    """Shared part: TD on the reference, the last valid measurement, the command."""

    name = ""
    reference_lead_s = 0.0
    predicts = False

    def __init__(self, config: ControllerConfig, period_s: float, batch: int) -> None:
        if not period_s > 0.0:
            raise ControllerError(f"control period must be > 0 s, got {period_s}")
        self.config = config
        self.period_s = period_s
        self.batch = batch
        self.td = ThirdOrderTD(config.td, batch)

    def reset(self, position_m: float | np.ndarray = 0.0) -> None:
        """Forget all state; rest at `position_m` with u = 0."""
        self.td.reset(position_m)
        self.u = np.zeros(self.batch)
        self.rejected_measurements = np.zeros(self.batch, dtype=np.int64)
        self._last_y = np.broadcast_to(np.asarray(position_m, float), (self.batch,)).copy()

    @property
    def reference(self) -> np.ndarray:
        """(N, 4) TD output: x_d, x_d', x_d'', x_d''' (m, m/s, m/s^2, m/s^3)."""
        return self.td.output

    @property
    def estimate(self) -> np.ndarray | None:
        """(N, 4) ESO estimate z1..z4 (m, m/s, m/s^2, m/s^3), or None without an ESO."""
        return None


class NtsmcAdrc(_TdController):
    """Paper form: TD (eq. 7–8) + fal ESO (eq. 9–10, Euler) + NTSMC (eq. 11–12) with -z4
    (`paper_ntsmc_adrc_row`).

    Registered as ``ntsmc_adrc_paper``; at a 1 ms period on the physical plant it does not
    track (docs/control/paper.md, "Honest result"). ``ntsmc_adrc`` is the model-assisted form in
    `rollservo_controller.ntsmc_adrc`.
    """

    name = "ntsmc_adrc_paper"
    predicts = True

    def __init__(self, config: ControllerConfig, period_s: float, batch: int = 1) -> None:
        super().__init__(config, period_s, batch)
        self.eso = ExtendedStateObserver(config.eso, batch)
        self.law = NtsmcLaw(config.ntsmc_adrc, config.eso.input_gain_m_s3, batch)
        self.known_model = (0.0, 0.0, 0.0, config.eso.input_gain_m_s3)
        self.reset()

    def reset(self, position_m: float | np.ndarray = 0.0) -> None:
        super().reset(position_m)
        self.eso.reset(position_m)
        self.surface = np.zeros(self.batch)
        self.recoveries = np.zeros(self.batch, dtype=np.int64)
        self.kernel = PaperNtsmcAdrcKernel(
            self.u,
            self.rejected_measurements,
            self.eso.z,
            self.td.kernel,
            self._last_y,
            self.recoveries,
            self.eso.kernel,
            self.law.kernel,
            2 if self.law.params.law == "printed" else 3,
            self.surface,
            self.period_s,
        )

    @property
    def estimate(self) -> np.ndarray:
        return self.eso.z


class PidFeedForward(_TdController):
    """Industrial baseline: PID on y with velocity feed-forward and anti-windup
    (`pid_ff_row`)."""

    name = "pid_ff"
    predicts = True  # with its K_v model of the valve and piston (`pid_ff_row`)

    def __init__(self, config: ControllerConfig, period_s: float, batch: int = 1) -> None:
        super().__init__(config, period_s, batch)
        self.params = config.pid_ff
        self.reset()

    def reset(self, position_m: float | np.ndarray = 0.0) -> None:
        super().reset(position_m)
        p = self.params
        self.kernel = PidFfKernel(
            self.u,
            self.rejected_measurements,
            np.zeros((self.batch, 0)),
            self.td.kernel,
            self._last_y,
            np.zeros(self.batch),
            np.zeros(self.batch),
            np.zeros(self.batch),
            p.bandwidth_rad_s / p.velocity_gain_m_s,
            p.velocity_gain_m_s,
            p.feedforward,
            p.derivative_time_s,
            p.derivative_filter_s,
            p.integral_time_s,
            self.period_s,
        )


CONTROLLERS = ("ntsmc_adrc", "ntsmc_adrc_paper", "ntsmc", "pid_ff", "ladrc")
"""The built-in controllers."""
DEFAULT_CONTROLLER = "ntsmc_adrc"
"""What a rig runs unless told otherwise (`--controller`, the node's ``controller``)."""


def available_controllers() -> tuple[str, ...]:
    """The built-in controllers, then the installed plugins that can be used (by name)."""
    return CONTROLLERS + tuple(plugins.working(CONTROLLERS))


def make_controller(
    name: str,
    config: ControllerConfig,
    period_s: float,
    batch: int = 1,
    *,
    plant: PlantParams | None = None,
    loop_delay_samples: int | None = None,
    command_delay_periods: int | None = None,
    sensor_error_std_m: float = 0.0,
) -> Controller:
    """Build controller `name` (one of `CONTROLLERS`).

    `plant` is the nominal model from which ``ntsmc_adrc`` and ``ntsmc`` build their
    observer and law (pass the scenario's plant; default Table 1). `loop_delay_samples`,
    when given, is the known delay of the loop in periods (transducer delay plus command
    delay, `Scenario.loop_delay_samples`); it replaces ``model_eso.sensor_delay_samples``.
    `command_delay_periods` (the scenario's) lets ``ntsmc_adrc`` and ``ntsmc`` use the
    command the plant reports it applied (``step(y, x_d, applied)``); the others ignore it.
    `sensor_error_std_m` (the scenario sensor's `SensorParams.error_std_m`) sets the
    measurement noise of the Kalman observer of ``ntsmc_adrc`` and ``ntsmc``.
    ``ntsmc`` is the paper's baseline on the same observer and law: no -z4 compensation,
    sgn-like switching (boundary layer 1e-9 m/s^2) with a gain M that dominates the
    disturbance.
    """
    if loop_delay_samples is not None:
        config = dataclasses.replace(
            config,
            model_eso=dataclasses.replace(
                config.model_eso, sensor_delay_samples=int(loop_delay_samples)
            ),
        )
    if name in ("ntsmc_adrc", "ntsmc"):  # one observer and law; ntsmc with its own gains
        law = config.discrete_ntsmc if name == "ntsmc_adrc" else config.ntsmc
        ctrl = ModelAssistedNtsmcAdrc(
            ModelNtsmcAdrcConfig(td=config.td, eso=config.model_eso, law=law),
            plant or PlantParams(),
            period_s,
            batch,
            command_delay_periods=command_delay_periods,
            sensor_error_std_m=sensor_error_std_m,
        )
        ctrl.name = name
        return ctrl
    if name == "ntsmc_adrc_paper":
        return NtsmcAdrc(config, period_s, batch)
    if name == "pid_ff":
        return PidFeedForward(config, period_s, batch)
    if name == "ladrc":
        return LinearAdrc(config.ladrc, config.td, plant or PlantParams(), period_s, batch)
    plugin = plugins.find(name, CONTROLLERS)
    if plugin is not None:
        kind = PluginController if plugin.kernel is None else KernelPluginController
        return kind(plugin, config.section(name), period_s, batch, plant or PlantParams())
    raise ControllerError(
        f"unknown controller {name!r}; choose one of {', '.join(available_controllers())}"
    )
