"""The sampled-data loop of a scenario, linearised at its operating point.

At sample k the loop runs (`rollservo_sim.loop`): the sensor reads y_k = x(t_(k - D)), the
controller answers u_k = C(y_k, aim_k, applied_k) with aim_k = x_d(t_k + d T + lead) and
applied_k the command the plant applied over [t_(k-1), t_k], and the plant integrates
[t_k, t_(k+1)] holding u_(k-d). `linearise` takes both halves from the project's own code
and differentiates them numerically, one period at a time:

* the plant: `ServoCylinder.step` over one period (RK4 sub-steps, ZOH command, valve
  dynamics if the scenario has them), in the state x, x', p_l, x_v, x_v' (eq. 1-4);
* the controller: its ``step`` on its whole kernel state (TD, observer, law, held
  command), whatever the controller is, a plugin's kernel controller too;

and joins them with the exact delays z^-D (transducer) and z^-d (command). The result is a
discrete state-space model at the loop's own sample period: no c2d, no Pade. Around an
operating point with a load the valve's flow gain differs by the sign of the spool
opening (eq. 1: sqrt(p_s - p_l) opening, sqrt(p_s + p_l) closing); the command and the
spool are differentiated across that kink with steps far wider than the spool's
equilibrium opening, which gives the mean of the two gains, what a small sine around the
operating point sees (its describing function).

`LoopResponse` evaluates it: loop gain at the valve L, sensitivity S = 1/(1 + L),
complementary sensitivity T = L/(1 + L), reference -> position and load force -> position;
`margins` reads gain, phase and delay margins, bandwidth and peak ``|S|`` off it.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import control
import numpy as np

from rollservo_controller.controllers import Controller
from rollservo_controller.reference import ReferenceParams
from rollservo_plant.loading import LoadParams
from rollservo_plant.model import STATES, ServoCylinder
from rollservo_plant.sensor import SensorParams
from rollservo_sim.faults import TimingFaultParams
from rollservo_sim.loop import COMMAND_ROW, ControllerLoop, PlantLoop
from rollservo_sim.scenario import Scenario

SETTLE_S = 3.0
"""How long the nonlinear loop holds the operating point before it is linearised, s."""
COMMAND_STEP = 1.0e-3
"""Difference step of the valve command, 1 (wide against the equilibrium opening)."""
POSITION_STEP_M = 1.0e-9
"""Difference step of positions (plant, measurement, reference), m."""
RELATIVE_STEP = 1.0e-8
"""Difference step of a controller state s: RELATIVE_STEP * (1 + ``|s|``)."""
LINEARITY_TOLERANCE = 1.0e-3
"""Largest relative change of the controller's Jacobian between its step and a step ten
times smaller; beyond it the controller has no linearisation here (a relay)."""


SWITCHING_LAWS = {
    "ntsmc_adrc": "discrete_ntsmc",
    "ntsmc": "ntsmc",
    "ntsmc_adrc_paper": "ntsmc_adrc",
}
"""The config section of each sliding-mode controller's law (its ``switching_gain_m_s3``)."""


class NotLinearisable(ValueError):
    """The controller is not differentiable at the operating point (a switching term)."""


def without_switching(scenario: Scenario, controller: str) -> Scenario:
    """`scenario` with `controller`'s switching term M sat(s / phi) off (M = 0)."""
    section = SWITCHING_LAWS[controller]
    law = scenario.controllers.section(section)
    controllers = scenario.controllers.replace_sections(
        {section: dataclasses.replace(law, switching_gain_m_s3=0.0)}
    )
    return dataclasses.replace(scenario, controllers=controllers)


@dataclass(frozen=True)
class OperatingPoint:
    """Where the loop is linearised: the steady state its scenario ends in (SI units)."""

    position_m: float
    load_force_n: float
    spring_n_per_m: float
    load_pressure_pa: float
    command: float
    """Valve command that holds it, 1."""


def operating_point_scenarios(scenario: Scenario) -> tuple[Scenario, Scenario]:
    """(the controller's, the plant's) scenario held at `scenario`'s operating point: the
    reference at rest where it ends (a sine: its offset), the load after any step, held
    constant, no disturbance, no timing faults; the plant's sensor without noise and
    rounding (the controller keeps its own sensor model: its observer gains depend on it)."""
    ref, load = scenario.reference, scenario.load
    position = ref.offset_m + (ref.amplitude_m if ref.kind == "step" else 0.0)
    force = load.force_n if math.isnan(load.force_after_step_n) else load.force_after_step_n
    spring = scenario.plant.spring_stiffness_n_per_m
    if not math.isnan(load.spring_after_step_n_per_m):
        spring = load.spring_after_step_n_per_m
    controller_side = dataclasses.replace(
        scenario,
        reference=ReferenceParams(kind="constant", offset_m=position),
        timing=TimingFaultParams(),
    )
    plant_side = dataclasses.replace(
        controller_side,
        load=LoadParams(force_n=force),
        sensor=SensorParams(delay_samples=scenario.sensor.delay_samples),
        plant=dataclasses.replace(scenario.plant, spring_stiffness_n_per_m=spring),
    )
    return controller_side, plant_side


@dataclass(frozen=True)
class LinearLoop:
    """The loop linearised at `operating_point`, as discrete state-space blocks (period T).

    ``plant``: inputs (applied command, 1; load force, N) -> outputs (true position, m;
    measured position y, m: the transducer delay included). ``controller``: inputs
    (y, m; aim, m; applied command, 1) -> output (command u, 1).
    """

    scenario: str
    controller_name: str
    period_s: float
    command_delay: int
    reference_lead_s: float
    plant: control.StateSpace
    controller: control.StateSpace
    operating_point: OperatingPoint
    force_input: _ForceInput
    """How a load force sine enters the plant's sampled state (the force acts between the
    samples; it is not held like the command)."""
    notes: tuple[str, ...] = ()

    def _blocks(self, applied_from: str) -> list[control.StateSpace]:
        t = self.period_s
        return [
            self.plant,
            self.controller,
            _delay(self.command_delay, t, "u", "u_delayed"),
            _delay(1, t, applied_from, "applied"),
        ]

    def open_loop(self) -> control.StateSpace:
        """The valve's input -> the command the controller sends to act next (u delayed by
        d): the loop cut at the valve, L = -open_loop. The plant's report of the command it
        applied stays connected (it is the amplifier's number, before the valve): a valve
        gain k times the nominal makes the loop gain k L."""
        return self._open_loop

    def closed_loop(self) -> control.StateSpace:
        """Inputs (aim, m; load force, N; command disturbance at the valve, 1;
        measurement error, m) -> outputs (true position, m; command u, 1; applied
        command, 1; measured position, m)."""
        return self._closed_loop

    @functools.cached_property
    def _open_loop(self) -> control.StateSpace:
        """`open_loop`, interconnected once (a loop's blocks never change)."""
        return control.interconnect(
            self._blocks("u_delayed")
            + [control.summing_junction(["y"], "y_meas", dt=self.period_s)],
            inplist=["ua"],
            outlist=["u_delayed"],
            check_unused=False,
        )

    @functools.cached_property
    def _closed_loop(self) -> control.StateSpace:
        """`closed_loop`, interconnected once."""
        t = self.period_s
        return control.interconnect(
            self._blocks("ua")
            + [
                control.summing_junction(["u_delayed", "du"], "ua", dt=t),
                control.summing_junction(["y", "noise"], "y_meas", dt=t),
            ],
            inplist=["aim", "force", "du", "noise"],
            outlist=["x", "u", "ua", "y_meas"],
            check_unused=False,
        )

    def spectral_radius(self) -> float:
        """Largest ``|pole|`` of the closed loop (< 1: locally stable)."""
        a = self.closed_loop().A
        return float(np.max(np.abs(np.linalg.eigvals(a)))) if a.size else 0.0

    def response(self, frequency_hz: np.ndarray, *, with_force: bool = True) -> LoopResponse:
        """The loop's frequency responses at `frequency_hz` (up to the Nyquist frequency);
        ``force_to_position`` only `with_force` (it costs four plant steps a frequency)."""
        f = np.asarray(frequency_hz, dtype=float)
        w = 2.0 * np.pi * f
        z = np.exp(1j * w * self.period_s)
        loop_gain = -np.asarray(self.open_loop()(z)).reshape(-1)
        cl = np.asarray(self.closed_loop()(z))  # (outputs, inputs, frequencies)
        aim_advance = z**self.command_delay * np.exp(1j * w * self.reference_lead_s)
        return LoopResponse(
            frequency_hz=f,
            loop_gain=loop_gain,
            reference_to_position=cl[0, 0] * aim_advance,
            reference_to_command=cl[1, 0] * aim_advance,
            force_to_position=self._force_to_position(w) if with_force else None,
        )

    def _force_to_position(self, w: np.ndarray) -> np.ndarray:
        """x_k / F(t_k) for a force F = e^(j w t) acting through each period: it enters
        the plant's sampled state as `force_input` (w), not as a held input."""
        cl = self.closed_loop()
        big = cl.A.shape[0]
        out = np.empty(w.shape, dtype=complex)
        b = np.zeros(big, dtype=complex)
        for i, wi in enumerate(w):
            psi = self.force_input(wi / (2.0 * math.pi))
            b[: psi.size] = psi  # the plant's states come first in the interconnection
            z = np.exp(1j * wi * self.period_s)
            out[i] = cl.C[0] @ np.linalg.solve(z * np.eye(big) - cl.A, b)
        return out


class _ForceInput:
    """Psi(f): the change of the plant's kept states over one period (from the operating
    point, command held) per unit of a force line e^(j 2 pi f t) over that period, from
    `ServoCylinder.step` itself (its RK4 stages sample the force as a run's do): the
    response to cos(2 pi f t) plus j times that to sin(2 pi f t), by central differences."""

    def __init__(self, scenario: Scenario, state: np.ndarray, command: float, keep: np.ndarray):
        self.scenario, self.state, self.command, self.keep = scenario, state, command, keep
        self.amplitude = 1.0e-6 * max(abs(scenario.load.force_n), 1.0e5)

    def _end(self, frequency_hz: float, amplitude: float, phase: float) -> np.ndarray:
        run, load = self.scenario.run, self.scenario.load
        line = dataclasses.replace(
            load,
            line_frequencies_hz=(frequency_hz,),
            line_amplitudes_n=(amplitude,),
            line_phases_rad=(phase,),
        )
        cyl = ServoCylinder(
            self.scenario.plant, line, variant=run.plant_model, substeps=run.plant_substeps
        )
        cyl.state[:, 0] = self.state
        cyl.step(self.command, run.control_period_s)
        return cyl.state[self.keep, 0]

    def __call__(self, frequency_hz: float) -> np.ndarray:
        a = self.amplitude
        cos, sin = (
            (self._end(frequency_hz, a, phase) - self._end(frequency_hz, -a, phase)) / (2.0 * a)
            for phase in (0.0, -0.5 * math.pi)
        )
        return cos + 1j * sin


def _delay(periods: int, period_s: float, inp: str, out: str) -> control.StateSpace:
    """z^-periods from signal `inp` to `out`."""
    sys = control.tf([1.0], [1.0] + [0.0] * periods, period_s)
    return control.ss(sys, inputs=[inp], outputs=[out])


@dataclass(frozen=True)
class LoopResponse:
    """Frequency responses of the linear loop (complex, at ``frequency_hz``).

    ``loop_gain``: L at the valve (`LinearLoop.open_loop`); ``reference_to_position``:
    x / x_d (the TD, the aim's advance d T + lead and the feed-forward included), m/m;
    ``reference_to_command``: u / x_d, 1/m; ``force_to_position``: x / F_L, m/N (the
    loop's compliance; None unless asked for).
    """

    frequency_hz: np.ndarray
    loop_gain: np.ndarray
    reference_to_position: np.ndarray
    reference_to_command: np.ndarray
    force_to_position: np.ndarray | None

    @property
    def sensitivity(self) -> np.ndarray:
        """S = 1 / (1 + L) at the valve."""
        return 1.0 / (1.0 + self.loop_gain)

    @property
    def complementary_sensitivity(self) -> np.ndarray:
        """T = L / (1 + L) at the valve."""
        return self.loop_gain / (1.0 + self.loop_gain)


@dataclass(frozen=True)
class Margins:
    """Stability margins of the loop cut at the valve, and what the loop achieves."""

    gain_margin_db: float
    """Smallest factor (dB) by which the loop gain can grow before it is unstable (inf:
    the phase never crosses -180 deg)."""
    gain_margin_frequency_hz: float
    gain_reduction_margin_db: float
    """A conditionally stable loop: the gain change (dB, < 0) by which a loss of loop gain
    destabilises it (-inf: none)."""
    phase_margin_deg: float
    """180 deg + angle L at the gain crossover where it is smallest in size, wrapped to
    [-180, 180) (< 0 at a crossover past -180 deg: a phase lead of that size destabilises;
    inf: ``|L|`` never crosses 1)."""
    crossover_frequency_hz: float
    crossovers: tuple[tuple[float, float], ...]
    """Every gain crossover: (frequency Hz, phase margin deg) there."""
    delay_margin_s: float
    """Smallest extra loop delay that destabilises: over the gain crossovers, the phase
    lag that takes L to -180 deg (mod 360) over the crossover frequency."""
    delay_margin_periods: float
    """`delay_margin_s` in control periods."""
    peak_sensitivity: float
    """max ``|S|`` (its inverse is the distance of L to -1)."""
    peak_sensitivity_frequency_hz: float
    bandwidth_hz: float
    """Where ``|x / x_d|`` first falls 3 dB below its value at 0.1 Hz (nan: not below the
    Nyquist frequency)."""
    stiffness_n_per_m: float
    """1 / ``|x / F_L|`` at `frequency_grid`'s lowest frequency (0.1 Hz), N/m."""
    spectral_radius: float
    stable: bool

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready (inf and nan stay floats: `write_metrics_json` writes them as null)."""
        return dataclasses.asdict(self)


def frequency_grid(period_s: float, points: int = 4000, lowest_hz: float = 0.1) -> np.ndarray:
    """Log-spaced frequencies from `lowest_hz` to just below the Nyquist frequency, Hz."""
    return np.geomspace(lowest_hz, 0.999 / (2.0 * period_s), points)


def _crossings(values: np.ndarray) -> np.ndarray:
    """Indices i where `values` changes sign between i and i + 1."""
    return np.flatnonzero(np.signbit(values[:-1]) != np.signbit(values[1:]))


def _refine(evaluate, f0: float, f1: float, residual) -> float:
    """The frequency in [f0, f1] where residual(evaluate(f)) changes sign (bisection)."""
    r0 = residual(evaluate(f0))
    for _ in range(60):
        mid = 0.5 * (f0 + f1)
        rm = residual(evaluate(mid))
        if np.signbit(rm) == np.signbit(r0):
            f0, r0 = mid, rm
        else:
            f1 = mid
    return 0.5 * (f0 + f1)


def margins(loop: LinearLoop, *, points: int = 4000) -> Margins:
    """Gain, phase and delay margins of `loop` (every crossing of a dense grid up to the
    Nyquist frequency, refined by bisection on the exact z-domain response; at the
    Nyquist frequency itself L is real), peak ``|S|``, the reference bandwidth and the
    stiffness."""
    t = loop.period_s
    f = frequency_grid(t, points)
    resp = loop.response(f, with_force=False)
    open_loop = loop.open_loop()

    def gain(freq: float) -> complex:
        return complex(-np.asarray(open_loop(np.exp(2j * np.pi * freq * t))).reshape(-1)[0])

    phase_crossings = []  # (frequency, -20 log10 |L|) where L is real and negative
    for i in _crossings(np.imag(resp.loop_gain)):
        fc = _refine(gain, f[i], f[i + 1], lambda g: g.imag)
        if gain(fc).real < 0.0:
            phase_crossings.append((fc, -20.0 * math.log10(abs(gain(fc)))))
    nyquist = 0.5 / t
    if gain(nyquist).real < 0.0:
        phase_crossings.append((nyquist, -20.0 * math.log10(abs(gain(nyquist)))))
    up = [(db, fc) for fc, db in phase_crossings if db > 0.0]
    down = [db for _, db in phase_crossings if db <= 0.0]
    gm_up, gm_up_f = min(up) if up else (math.inf, math.nan)
    crossovers = []  # (frequency, phase margin in [-180, 180))
    for i in _crossings(np.abs(resp.loop_gain) - 1.0):
        fc = _refine(gain, f[i], f[i + 1], lambda g: abs(g) - 1.0)
        crossovers.append((fc, (math.degrees(np.angle(gain(fc))) + 360.0) % 360.0 - 180.0))
    pm_f, pm = min(crossovers, key=lambda c: abs(c[1])) if crossovers else (math.nan, math.inf)
    lags = [(m if m >= 0.0 else m + 360.0, fc) for fc, m in crossovers]  # lag to reach -180
    dm = min((math.radians(lag) / (2.0 * math.pi * fc) for lag, fc in lags), default=math.inf)
    s = np.abs(resp.sensitivity)
    peak = int(np.argmax(s))
    tr = np.abs(resp.reference_to_position)
    below = np.flatnonzero(tr < tr[0] / math.sqrt(2.0))
    force = loop.response(f[:1]).force_to_position
    assert force is not None
    radius = loop.spectral_radius()
    return Margins(
        gain_margin_db=gm_up,
        gain_margin_frequency_hz=gm_up_f,
        gain_reduction_margin_db=max(down, default=-math.inf),
        phase_margin_deg=pm,
        crossover_frequency_hz=pm_f,
        crossovers=tuple((float(fc), float(m)) for fc, m in crossovers),
        delay_margin_s=dm,
        delay_margin_periods=dm / t,
        peak_sensitivity=float(s[peak]),
        peak_sensitivity_frequency_hz=float(f[peak]),
        bandwidth_hz=float(f[below[0]]) if below.size else math.nan,
        stiffness_n_per_m=float(1.0 / abs(force[0])),
        spectral_radius=radius,
        stable=radius < 1.0,
    )


# --- linearisation ------------------------------------------------------------------


def _kernel_arrays(kernel: tuple, path: str = "") -> Iterator[tuple[str, np.ndarray]]:
    """(path, array) of every array in a kernel tuple, nested tuples walked."""
    for name in kernel._fields:  # type: ignore[attr-defined]
        value = getattr(kernel, name)
        if isinstance(value, tuple) and hasattr(value, "_fields"):
            yield from _kernel_arrays(value, f"{path}{name}.")
        elif isinstance(value, np.ndarray):
            yield path + name, value


def _state_arrays(ctrl: Controller, batch: int) -> dict[str, np.ndarray]:
    """The controller's per-rig float arrays (its state), by path, each array once."""
    kernel = ctrl.kernel
    if kernel is None:
        raise NotLinearisable(f"controller {ctrl.name!r} has no kernel state to linearise")
    seen: set[int] = set()
    out = {}
    for path, value in _kernel_arrays(kernel):
        if value.dtype.kind == "f" and value.ndim and value.shape[0] == batch:
            if id(value) not in seen:
                seen.add(id(value))
                out[path] = value
    return out


class _ControllerMap:
    """The controller's step as a function of (state vector, y, aim, applied), for a
    batch of perturbed copies of one state."""

    def __init__(self, scenario: Scenario, name: str, state: dict[str, np.ndarray], batch: int):
        self.ctrl = ControllerLoop(scenario, name, batch).ctrl
        self.arrays = _state_arrays(self.ctrl, batch)
        one = _state_arrays(ControllerLoop(scenario, name, batch + 1).ctrl, batch + 1)
        self.arrays = {p: a for p, a in self.arrays.items() if p in one}
        self.paths = [p for p in self.arrays if p in state]
        self.sizes = [int(np.prod(self.arrays[p].shape[1:])) for p in self.paths]
        self.x0 = np.concatenate([state[p].reshape(-1) for p in self.paths])
        self.u_index = self._offset("u")

    def _offset(self, path: str) -> int:
        return sum(self.sizes[: self.paths.index(path)])

    def name_of(self, index: int) -> str:
        """Kernel path and element of state-vector entry `index` (an input past them)."""
        start = 0
        for path, size in zip(self.paths, self.sizes):
            if index < start + size:
                return f"{path}[{index - start}]"
            start += size
        return ("y", "aim", "applied")[index - start]

    def __call__(self, x: np.ndarray, inputs: np.ndarray) -> np.ndarray:
        """x: (batch, n) states; inputs: (batch, 3) y, aim, applied -> (batch, n) next."""
        start = 0
        for path, size in zip(self.paths, self.sizes):
            arr = self.arrays[path]
            arr[...] = x[:, start : start + size].reshape(arr.shape)
            start += size
        self.ctrl.step(inputs[:, 0].copy(), inputs[:, 1].copy(), inputs[:, 2].copy())
        return np.concatenate([self.arrays[p].reshape(x.shape[0], -1) for p in self.paths], axis=1)


def _jacobian(func, x0: np.ndarray, steps: np.ndarray) -> np.ndarray:
    """Central-difference Jacobian of ``func(batch of points) -> batch of values`` at x0,
    one batch for all columns: column j from x0 +- steps[j] e_j."""
    n = x0.size
    points = np.repeat(x0[np.newaxis], 2 * n, axis=0)
    idx = np.arange(n)
    points[2 * idx, idx] += steps
    points[2 * idx + 1, idx] -= steps
    values = func(points)
    return ((values[0::2] - values[1::2]) / (2.0 * steps[:, np.newaxis])).T


def _live(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Mask of the states that matter: drop, until none is left to drop, a state nothing
    reads (its columns of A and C are zero) and a constant nothing drives (its row of
    A is e_j and of B zero), so no spurious pole at 0 or 1 is left in the model."""
    keep = np.ones(a.shape[0], dtype=bool)
    changed = True
    while changed:
        changed = False
        for j in np.flatnonzero(keep):
            others = keep.copy()
            others[j] = False
            unread = not np.any(a[others, j]) and not np.any(c[:, j])
            row = a[j, keep].copy()
            row[np.flatnonzero(keep) == j] -= 1.0
            constant = not np.any(row) and not np.any(b[j])
            if unread or constant:
                keep[j] = False
                changed = True
    return keep


def _controller_model(
    scenario: Scenario, name: str, ctrl_state: dict[str, np.ndarray], inputs0: np.ndarray
) -> control.StateSpace:
    """The controller's step, linearised: inputs (y, aim, applied) -> u."""
    probe = _ControllerMap(scenario, name, ctrl_state, 1)
    n = probe.x0.size
    x0 = np.concatenate([probe.x0, inputs0])
    steps = np.concatenate(
        [
            RELATIVE_STEP * (1.0 + np.abs(probe.x0)),
            [POSITION_STEP_M, POSITION_STEP_M, COMMAND_STEP],
        ]
    )
    cmap = _ControllerMap(scenario, name, ctrl_state, 2 * x0.size)

    def func(points: np.ndarray) -> np.ndarray:
        return cmap(points[:, :n], points[:, n:])

    jac = _jacobian(func, x0, steps)
    finer = steps.copy()
    finer[:n] /= 10.0
    finer[n:-1] /= 10.0
    check = _jacobian(func, x0, finer)
    scale = np.maximum(np.abs(jac), np.abs(check)).max(axis=1, keepdims=True)
    scale[scale == 0.0] = 1.0
    worst = float(np.max(np.abs(jac - check) / scale))
    if worst > LINEARITY_TOLERANCE:
        row = int(np.argmax(np.max(np.abs(jac - check) / scale, axis=1)))
        raise NotLinearisable(
            f"controller {name!r} is not differentiable at the operating point: its step "
            f"changes by {worst:.1%} between two difference steps (state {cmap.name_of(row)})"
        )
    a, b = jac[:, :n], jac[:, n:]
    cu = np.zeros(n)
    cu[cmap.u_index] = 1.0
    c, d = (cu @ a)[np.newaxis], (cu @ b)[np.newaxis]
    keep = _live(a, b, c)
    sys = control.ss(
        a[np.ix_(keep, keep)],
        b[keep],
        c[:, keep],
        d,
        scenario.run.control_period_s,
        inputs=["y_meas", "aim", "applied"],
        outputs=["u"],
    )
    return sys


def _plant_model(
    plant_scenario: Scenario, state0: np.ndarray, u0: float
) -> tuple[control.StateSpace, _ForceInput]:
    """One period of the plant (`ServoCylinder.step`), linearised, with the transducer
    delay: inputs (applied command, load force held over the period) -> (true position,
    measured position); and how a force line enters it (`LinearLoop.force_input`)."""
    run, params = plant_scenario.run, plant_scenario.plant
    t = run.control_period_s
    xv_max = params.spool_max_m
    wv = max(params.valve_natural_frequency_rad_s, 1.0 / t)
    pressure_step = 1.0e-6 * params.supply_pressure_pa
    steps = np.array(
        [
            POSITION_STEP_M,
            POSITION_STEP_M / t,
            pressure_step,
            COMMAND_STEP * xv_max,
            COMMAND_STEP * xv_max * wv,
        ][:STATES]
    )
    if run.plant_model != "physical":
        steps[2] = POSITION_STEP_M / t**2
    force0 = plant_scenario.load.force_n

    def advance(points: np.ndarray, force: float) -> np.ndarray:
        load = dataclasses.replace(plant_scenario.load, force_n=force)
        cyl = ServoCylinder(
            [params] * points.shape[0], load, variant=run.plant_model, substeps=run.plant_substeps
        )
        cyl.state[:] = points[:, :STATES].T
        cyl.step(points[:, STATES].copy(), t)
        return cyl.state.T.copy()

    x0 = np.concatenate([state0, [u0]])
    jac = _jacobian(lambda p: advance(p, force0), x0, np.append(steps, COMMAND_STEP))
    force_step = 1.0e-6 * max(abs(force0), 1.0e5)
    column = (
        advance(x0[np.newaxis], force0 + force_step) - advance(x0[np.newaxis], force0 - force_step)
    )[0] / (2.0 * force_step)
    a, b = jac[:, :STATES], np.column_stack([jac[:, STATES], column])
    c = np.zeros((1, STATES))
    c[0, 0] = 1.0
    keep = _live(a, b, c)
    a, b, c = a[np.ix_(keep, keep)], b[keep], c[:, keep]
    delay = plant_scenario.sensor.delay_samples
    n = a.shape[0]
    big_a = np.zeros((n + delay, n + delay))
    big_a[:n, :n] = a
    big_b = np.zeros((n + delay, 2))
    big_b[:n] = b
    big_c = np.zeros((2, n + delay))
    big_c[0, :n] = c[0]
    if delay:  # ring: r1 = x(k-1), ..., rD = x(k-D); y = rD
        big_a[n, :n] = c[0]
        for j in range(1, delay):
            big_a[n + j, n + j - 1] = 1.0
        big_c[1, n + delay - 1] = 1.0
    else:
        big_c[1, :n] = c[0]
    sys = control.ss(
        big_a, big_b, big_c, np.zeros((2, 2)), t, inputs=["ua", "force"], outputs=["x", "y"]
    )
    return sys, _ForceInput(plant_scenario, state0, u0, keep)


def linearise(scenario: Scenario, controller: str, *, settle_s: float = SETTLE_S) -> LinearLoop:
    """`scenario`'s loop with `controller`, linearised at its operating point
    (`operating_point_scenarios`) after the nonlinear loop has held it for `settle_s`.

    A sliding-mode law whose switching term M sat(s / phi) makes it a relay there (no
    derivative: ``ntsmc``'s boundary layer is 1e-9 m/s^2) is linearised with that term
    off (`without_switching`), and `LinearLoop.notes` says so; any other controller
    without a derivative there raises `NotLinearisable`."""
    try:
        return _linearise(scenario, controller, settle_s)
    except NotLinearisable as err:
        if controller not in SWITCHING_LAWS:
            raise
        loop = _linearise(without_switching(scenario, controller), controller, settle_s)
        note = (
            f"linearised without its switching term (switching_gain_m_s3 = 0 in "
            f"controllers.{SWITCHING_LAWS[controller]}): {err}"
        )
        return dataclasses.replace(loop, notes=loop.notes + (note,))


def _linearise(scenario: Scenario, controller: str, settle_s: float) -> LinearLoop:
    """`linearise` without the fallback."""
    ctrl_side, plant_side = operating_point_scenarios(scenario)
    plant = PlantLoop(plant_side)
    loop = ControllerLoop(ctrl_side, controller)
    n = int(round(settle_s / plant.period_s))
    truth, y = plant.measure()
    for k in range(n):
        u = loop.answer(k, y, truth[COMMAND_ROW])
        assert u is not None  # no timing faults: every sample is answered
        plant.deliver(k, u)
        plant.advance()
        truth, y = plant.measure()
    applied = float(truth[COMMAND_ROW][0])
    state = {p: a[:1].copy() for p, a in _state_arrays(loop.ctrl, 1).items()}
    position = float(plant.model.position_m[0])
    ctrl_sys = _controller_model(
        ctrl_side, controller, state, np.array([float(y[0]), loop.aim(n), applied])
    )
    plant_sys, force_input = _plant_model(plant_side, plant.model.state[:, 0].copy(), applied)
    op = OperatingPoint(
        position_m=position,
        load_force_n=plant_side.load.force_n,
        spring_n_per_m=plant_side.plant.spring_stiffness_n_per_m,
        load_pressure_pa=float(truth[ServoCylinder.TRUTH_ROWS.index("load_pressure_pa")][0]),
        command=applied,
    )
    return LinearLoop(
        scenario=scenario.name,
        controller_name=controller,
        period_s=plant.period_s,
        command_delay=scenario.run.command_delay_periods,
        reference_lead_s=loop.ctrl.reference_lead_s,
        plant=plant_sys,
        controller=ctrl_sys,
        operating_point=op,
        force_input=force_input,
    )
