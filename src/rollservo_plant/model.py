"""Hydraulic servo cylinder of the rolling mill: eq. 1–4 (physical) and eq. 5 (third order).

Both variants are integrated with fixed-step RK4 over ``substeps`` sub-steps per control
period, with the valve command held constant over the period (zero-order hold). N rigs with
different parameters are stepped at once: the state and the coefficients are (rows, N)
arrays, one column per rig, so one RK4 sub-step of all rigs runs as SIMD instructions.

State per rig: ``(x, x', p_l, x_v, x_v')`` for the physical model (``p_l`` is replaced by
``x''`` in the third-order model). The spool states are used only with second-order valve
dynamics (``valve_natural_frequency_rad_s > 0``); otherwise ``x_v = u x_v,max`` at once.
Realism options of the physical model (each off by default, see `PlantParams`): valve
dynamics, spool stroke limit, valve null leakage, cylinder end stops.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numba
import numpy as np

from rollservo_core.batch import as_batch
from rollservo_plant.errors import PlantError
from rollservo_plant.loading import LoadParams, LoadSchedule, external_force
from rollservo_plant.params import PlantParams

PHYSICAL = 0
THIRD_ORDER = 1
MODEL_VARIANTS = {"physical": PHYSICAL, "third_order": THIRD_ORDER}
STATES = 5

# Columns of the coefficient matrix handed to the compiled kernels.
_COEFF_FIELDS = (
    "mass_kg",
    "viscous_damping_n_s_per_m",
    "bulk_modulus_pa",
    "volume_m3",
    "piston_area_m2",
    "leakage_m5_per_n_s",
    "discharge_coefficient",
    "area_gradient_m",
    "oil_density_kg_per_m3",
    "supply_pressure_pa",
    "spool_max_m",
    "valve_natural_frequency_rad_s",
    "valve_damping",
    "spool_stroke_limit_m",
    "valve_null_leakage_m5_per_n_s",
    "end_stop_min_m",
    "end_stop_max_m",
)
(
    _M,
    _BP,
    _BETA,
    _VOL,
    _AP,
    _CT,
    _CD,
    _W,
    _RHO,
    _PS,
    _XVMAX,
    _WV,
    _ZV,
    _XVLIM,
    _KNULL,
    _XMIN,
    _XMAX,
) = range(len(_COEFF_FIELDS))


# The kernels take one rig's coefficients as a tuple of scalars (`_rig_coeffs`) and use
# no branch that loads memory, so that `integrate_rigs`'s loop over the rigs compiles to
# SIMD instructions (4 rigs per AVX2 instruction). ``error_model="numpy"``: a division
# compiles without Python's zero check (every divisor is a validated positive parameter).


@numba.njit(cache=True, inline="always", error_model="numpy")
def _rig_coeffs(coeffs, i):
    """Rig `i`'s column of the (F, N) coefficient matrix as a tuple."""
    return (
        coeffs[0, i],
        coeffs[1, i],
        coeffs[2, i],
        coeffs[3, i],
        coeffs[4, i],
        coeffs[5, i],
        coeffs[6, i],
        coeffs[7, i],
        coeffs[8, i],
        coeffs[9, i],
        coeffs[10, i],
        coeffs[11, i],
        coeffs[12, i],
        coeffs[13, i],
        coeffs[14, i],
        coeffs[15, i],
        coeffs[16, i],
    )


@numba.njit(cache=True, inline="always", error_model="numpy")
def _spool(c, s3, u):
    """Spool position x_v (m): the valve state s3, or u x_v,max for an ideal valve;
    limited."""
    x_v = s3 if c[_WV] > 0.0 else u * c[_XVMAX]
    lim = c[_XVLIM]
    return lim if x_v > lim else (-lim if x_v < -lim else x_v)


@numba.njit(cache=True, inline="always", error_model="numpy")
def _load_flow(c, x_v, p_l):
    """Eq. 1: Q_l = C_d w x_v sqrt((p_s - p_l sgn x_v) / rho), root argument clamped at 0,
    minus the valve's null leakage K_null p_l."""
    sgn = 1.0 if x_v > 0.0 else (-1.0 if x_v < 0.0 else 0.0)
    drop = c[_PS] - p_l * sgn
    drop = drop if drop > 0.0 else 0.0
    return c[_CD] * c[_W] * x_v * math.sqrt(drop / c[_RHO]) - c[_KNULL] * p_l


@numba.njit(cache=True, inline="always", error_model="numpy")
def _derivative(variant, c, s0, s1, s2, s3, s4, u, force, force_rate, spring):
    """State derivative of one rig (see the module docstring for the state), as scalars
    in and out (they stay in registers through the RK4 stages)."""
    m, bp, beta, vol, ap, ct = c[_M], c[_BP], c[_BETA], c[_VOL], c[_AP], c[_CT]
    x_v = _spool(c, s3, u)
    if variant == PHYSICAL:  # states x, x', p_l
        d1 = (ap * s2 - bp * s1 - spring * s0 - force) / m  # eq. 4
        d2 = 4.0 * beta / vol * (_load_flow(c, x_v, s2) - ap * s1 - ct * s2)  # eq. 2
    else:  # states x, x', x''
        k4 = 4.0 * beta / vol
        a1 = -k4 * ct * spring / m
        a2 = -spring / m - k4 * (ap * ap + ct * bp) / m
        a3 = -bp / m - k4 * ct
        p_l = (m * s2 + bp * s1 + spring * s0 + force) / ap
        d = -force_rate / m - k4 * ct * force / m
        d1 = s2
        d2 = a1 * s0 + a2 * s1 + a3 * s2 + k4 * ap / m * _load_flow(c, x_v, p_l) + d  # eq. 5
    wv = c[_WV]
    valve = wv > 0.0  # second-order servo valve
    d4 = wv * wv * (u * c[_XVMAX] - s3) - 2.0 * c[_ZV] * wv * s4
    return s1, d1, d2, s4 if valve else 0.0, d4 if valve else 0.0


@numba.njit(cache=True, inline="always", error_model="numpy")
def _constrain(variant, c, s0, s1, s2, s3, s4):
    """Projections after a sub-step: |p_l| <= p_s, spool stroke, cylinder end stops."""
    if variant != PHYSICAL:
        return s0, s1, s2, s3, s4
    ps = c[_PS]
    s2 = ps if s2 > ps else (-ps if s2 < -ps else s2)
    lim = c[_XVLIM]
    open_end, closed_end = s3 > lim, s3 < -lim
    s4 = min(s4, 0.0) if open_end else (max(s4, 0.0) if closed_end else s4)
    s3 = lim if open_end else (-lim if closed_end else s3)
    x_min, x_max = c[_XMIN], c[_XMAX]
    below, above = s0 < x_min, s0 > x_max  # inelastic end stops
    s1 = max(s1, 0.0) if below else (min(s1, 0.0) if above else s1)
    s0 = x_min if below else (x_max if above else s0)
    return s0, s1, s2, s3, s4


@numba.njit(cache=True)
def stage_forces(t0, h, substeps, load_force, amps, omegas, phases, f, fr):
    """External force and its rate at the three RK4 stage times of every sub-step of a
    period starting at `t0` ((substeps, 3) each, shared by all rigs). The end of a
    sub-step is the start of the next (the same time to the bit), computed once."""
    for j in range(substeps):
        if j:
            f[j, 0], fr[j, 0] = f[j - 1, 2], fr[j - 1, 2]
        else:
            f[0, 0], fr[0, 0] = external_force(t0, load_force, amps, omegas, phases)
        for q in (1, 2):
            f[j, q], fr[j, q] = external_force(
                t0 + (j + 0.5 * q) * h, load_force, amps, omegas, phases
            )


@numba.njit(cache=True, inline="always")
def accept_command(requested, command, rejected, i):
    """Rig `i` takes `requested` if finite and in [-1, 1]; otherwise it holds its previous
    command and counts the rejection."""
    if math.isfinite(requested) and abs(requested) <= 1.0:
        command[i] = requested
    else:
        rejected[i] += 1


@numba.njit(cache=True, error_model="numpy")
def integrate_rigs(variant, coeffs, state, command, f, fr, spring, h, substeps, first, stop):
    """Advance rigs first .. stop - 1 (columns of the (5, N) `state`, in place) by
    `substeps` RK4 sub-steps of `h`, each with its `command` held, the forces `f`, `fr`
    of `stage_forces` and its `spring` (N,). One sub-step of all rigs at a time: the
    loop over rigs is vectorised (SIMD), with the same operations in the same order as
    one rig alone, so the results do not depend on the batch."""
    for j in range(substeps):
        f0, f1, f2, r0, r1, r2 = f[j, 0], f[j, 1], f[j, 2], fr[j, 0], fr[j, 1], fr[j, 2]
        # unsigned: indexing compiles without the negative-index wrap that stops SIMD
        for i in range(numba.uint64(first), numba.uint64(stop)):
            c = _rig_coeffs(coeffs, i)
            u, k = command[i], spring[i]
            s0, s1, s2, s3, s4 = state[0, i], state[1, i], state[2, i], state[3, i], state[4, i]
            a0, a1, a2, a3, a4 = _derivative(variant, c, s0, s1, s2, s3, s4, u, f0, r0, k)
            b0, b1, b2, b3, b4 = _derivative(
                variant,
                c,
                s0 + 0.5 * h * a0,
                s1 + 0.5 * h * a1,
                s2 + 0.5 * h * a2,
                s3 + 0.5 * h * a3,
                s4 + 0.5 * h * a4,
                u,
                f1,
                r1,
                k,
            )
            c0, c1, c2, c3, c4 = _derivative(
                variant,
                c,
                s0 + 0.5 * h * b0,
                s1 + 0.5 * h * b1,
                s2 + 0.5 * h * b2,
                s3 + 0.5 * h * b3,
                s4 + 0.5 * h * b4,
                u,
                f1,
                r1,
                k,
            )
            d0, d1, d2, d3, d4 = _derivative(
                variant,
                c,
                s0 + h * c0,
                s1 + h * c1,
                s2 + h * c2,
                s3 + h * c3,
                s4 + h * c4,
                u,
                f2,
                r2,
                k,
            )
            s0, s1, s2, s3, s4 = _constrain(
                variant,
                c,
                s0 + h / 6.0 * (a0 + 2.0 * b0 + 2.0 * c0 + d0),
                s1 + h / 6.0 * (a1 + 2.0 * b1 + 2.0 * c1 + d1),
                s2 + h / 6.0 * (a2 + 2.0 * b2 + 2.0 * c2 + d2),
                s3 + h / 6.0 * (a3 + 2.0 * b3 + 2.0 * c3 + d3),
                s4 + h / 6.0 * (a4 + 2.0 * b4 + 2.0 * c4 + d4),
            )
            state[0, i], state[1, i], state[2, i], state[3, i], state[4, i] = s0, s1, s2, s3, s4


@numba.njit(cache=True)
def _integrate(
    variant,
    coeffs,
    state,
    requested,
    command,
    rejected,
    t0,
    dt,
    substeps,
    load_force,
    spring,
    amps,
    omegas,
    phases,
):
    """Accept valid commands, then advance every rig by `dt` with RK4 sub-steps (in place).

    A requested command that is not finite or outside [-1, 1] is counted in `rejected` and
    the previous `command` is held.
    """
    n = state.shape[1]
    for i in range(n):
        accept_command(requested[i], command, rejected, i)
    h = dt / substeps
    f = np.empty((substeps, 3))
    fr = np.empty((substeps, 3))
    stage_forces(t0, h, substeps, load_force, amps, omegas, phases, f, fr)
    integrate_rigs(variant, coeffs, state, command, f, fr, spring, h, substeps, 0, n)


@numba.njit(cache=True, error_model="numpy")
def truth_rig(variant, coeffs, state, u, force, force_rate, spring, i):
    """Rig `i`'s true signals, a tuple in `ServoCylinder.TRUTH_ROWS` order, from its state
    (column of the (5, N) `state`) and command `u`."""
    c = _rig_coeffs(coeffs, i)
    s0, s1, s2, s3, s4 = state[0, i], state[1, i], state[2, i], state[3, i], state[4, i]
    _, d1, d2, _, _ = _derivative(variant, c, s0, s1, s2, s3, s4, u, force, force_rate, spring)
    m, bp, ap = c[_M], c[_BP], c[_AP]
    if variant == PHYSICAL:
        velocity, acceleration, pressure = s1, d1, s2
        jerk = (ap * d2 - bp * d1 - spring * s1 - force_rate) / m
    else:
        velocity, acceleration, jerk = s1, s2, d2
        pressure = (m * s2 + bp * s1 + spring * s0 + force) / ap
    disturbance = -force_rate / m - 4.0 * c[_BETA] / c[_VOL] * c[_CT] * force / m
    return velocity, acceleration, jerk, pressure, disturbance, s0, u, _spool(c, s3, u)


@numba.njit(cache=True)
def _truth(variant, coeffs, state, u, force, force_rate, spring, out):
    """Rows of `out` in `ServoCylinder.TRUTH_ROWS` order."""
    for i in range(state.shape[1]):
        truth = truth_rig(variant, coeffs, state, u[i], force, force_rate, spring[i], i)
        for row in range(len(truth)):
            out[row, i] = truth[row]


@dataclass
class PlantTruth:
    """True plant signals after a step, one entry per rig (SI units). Analysis only."""

    position_m: np.ndarray
    velocity_m_s: np.ndarray
    acceleration_m_s2: np.ndarray
    jerk_m_s3: np.ndarray
    load_pressure_pa: np.ndarray
    disturbance_m_s3: np.ndarray
    """External disturbance of eq. 5, d = -F'/m - 4 beta_e C_t F / (m V)."""
    command: np.ndarray
    """Valve command actually applied over the last period (after rejection), 1."""
    spool_m: np.ndarray
    """Spool position x_v, m."""


class ServoCylinder:
    """Batch of hydraulic servo cylinders driven by a normalised valve command.

    Parameters
    ----------
    params : PlantParams or sequence of PlantParams
        One parameter set per rig (a single one means a batch of one).
    load : LoadParams
        External load schedule (same for the whole batch).
    variant : {"physical", "third_order"}
        Eq. 1–4 with states (x, x', p_l), or the paper's eq. 5 with states (x, x', x'').
    substeps : int
        RK4 sub-steps per `step` call.

    Commands that are not finite or outside [-1, 1] are rejected: the previous valid command
    is held and ``rejected_commands`` counts them per rig.
    """

    def __init__(
        self,
        params: PlantParams | Sequence[PlantParams],
        load: LoadParams,
        *,
        variant: str = "physical",
        substeps: int = 10,
    ) -> None:
        if variant not in MODEL_VARIANTS:
            raise PlantError(
                f"model variant must be one of {', '.join(MODEL_VARIANTS)}, got {variant!r}"
            )
        if substeps < 1:
            raise PlantError(f"substeps must be >= 1, got {substeps}")
        self.params = [params] if isinstance(params, PlantParams) else list(params)
        self.variant = variant
        self.substeps = int(substeps)
        self.variant_id = MODEL_VARIANTS[variant]
        self.coeffs = np.array([[getattr(p, f) for p in self.params] for f in _COEFF_FIELDS])
        """(F, N): one row per `_COEFF_FIELDS` entry, one column per rig."""
        self.schedule = LoadSchedule(load, [p.spring_stiffness_n_per_m for p in self.params])
        if variant == "third_order":
            if self.schedule.has_step:
                raise PlantError(
                    "the third_order variant needs a smooth load; "
                    "use variant physical for load steps"
                )
            if any(p.has_realism_options for p in self.params):
                raise PlantError(
                    "valve dynamics, stroke limit, null leakage and end stops "
                    "need variant physical"
                )
        self.harmonics = self.schedule.harmonics()
        self.batch = len(self.params)
        self.reset()

    def reset(self, position_m: float = 0.0, t: float = 0.0) -> None:
        """Rest at `position_m`, in force equilibrium: p_l = (F(t) + k x) / A_p."""
        self.t = t
        self.state = np.zeros((STATES, self.batch))
        """(5, N): one row per state (module docstring), one column per rig."""
        self.state[0] = position_m
        if self.variant_id == PHYSICAL:
            force = self.schedule.load_force(t) + self.schedule.disturbance_force(t)
            spring = self.schedule.spring(t)
            self.state[2] = (force + spring * position_m) / self.coeffs[_AP]
        self.command = np.zeros(self.batch)
        self.rejected_commands = np.zeros(self.batch, dtype=np.int64)

    def step(self, command: np.ndarray | float, dt: float) -> None:
        """Hold `command` (normalised, [-1, 1]) for `dt` seconds and integrate."""
        _integrate(
            self.variant_id,
            self.coeffs,
            self.state,
            as_batch(command, self.batch),
            self.command,
            self.rejected_commands,
            self.t,
            dt,
            self.substeps,
            self.schedule.load_force(self.t),
            self.schedule.spring(self.t),
            *self.harmonics,
        )
        self.t += dt

    @property
    def position_m(self) -> np.ndarray:
        """True cylinder position x per rig, m."""
        return self.state[0]

    TRUTH_ROWS = (
        "velocity_m_s",
        "acceleration_m_s2",
        "jerk_m_s3",
        "load_pressure_pa",
        "disturbance_m_s3",
        "position_m",
        "command",
        "spool_m",
    )
    """Row order of `truth_array`."""

    def truth_array(self, out: np.ndarray | None = None) -> np.ndarray:
        """True signals now as an (8, N) array in `TRUTH_ROWS` order (written into `out`)."""
        t, sched = self.t, self.schedule
        out = np.empty((len(self.TRUTH_ROWS), self.batch)) if out is None else out
        force, force_rate = external_force(t, sched.load_force(t), *self.harmonics)
        _truth(
            self.variant_id,
            self.coeffs,
            self.state,
            self.command,
            force,
            force_rate,
            sched.spring(t),
            out,
        )
        return out

    def truth(self) -> PlantTruth:
        """True signals at the current time (the controller never reads these)."""
        rows = dict(zip(self.TRUTH_ROWS, self.truth_array()))
        return PlantTruth(**rows)
