"""Hydraulic servo cylinder of the rolling mill: eq. 1–4 (physical) and eq. 5 (third order).

Both variants are integrated with fixed-step RK4 over ``substeps`` sub-steps per control
period, with the valve command held constant over the period (zero-order hold). Every array
has a leading batch dimension, so N rigs with different parameters are stepped at once.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numba
import numpy as np

from rollservo_core.batch import as_batch
from rollservo_plant.errors import PlantError
from rollservo_plant.loading import LoadParams, LoadSchedule
from rollservo_plant.params import PlantParams

PHYSICAL = 0
THIRD_ORDER = 1
MODEL_VARIANTS = {"physical": PHYSICAL, "third_order": THIRD_ORDER}

# Columns of the coefficient matrix handed to the compiled kernels.
_COEFF_FIELDS = ("mass_kg", "viscous_damping_n_s_per_m", "bulk_modulus_pa", "volume_m3",
                 "piston_area_m2", "leakage_m5_per_n_s", "discharge_coefficient",
                 "area_gradient_m", "oil_density_kg_per_m3", "supply_pressure_pa",
                 "spool_max_m")


@numba.njit(cache=True)
def _load_flow(c, u, p_l):
    """Eq. 1: Q_l = C_d w x_v sqrt((p_s - p_l sgn x_v) / rho), root argument clamped at 0."""
    x_v = u * c[10]
    sgn = 1.0 if x_v > 0.0 else (-1.0 if x_v < 0.0 else 0.0)
    drop = c[9] - p_l * sgn
    if drop < 0.0:
        drop = 0.0
    return c[6] * c[7] * x_v * math.sqrt(drop / c[8])


@numba.njit(cache=True)
def _derivative(variant, c, s, u, force, force_rate, spring, out):
    """State derivative of one rig. Physical s = (x, x', p_l); third order s = (x1, x2, x3)."""
    m, bp, beta, vol, ap, ct = c[0], c[1], c[2], c[3], c[4], c[5]
    if variant == PHYSICAL:
        x, v, p_l = s[0], s[1], s[2]
        out[0] = v
        out[1] = (ap * p_l - bp * v - spring * x - force) / m                         # eq. 4
        out[2] = 4.0 * beta / vol * (_load_flow(c, u, p_l) - ap * v - ct * p_l)       # eq. 2
    else:
        x1, x2, x3 = s[0], s[1], s[2]
        k4 = 4.0 * beta / vol
        a1 = -k4 * ct * spring / m
        a2 = -spring / m - k4 * (ap * ap + ct * bp) / m
        a3 = -bp / m - k4 * ct
        p_l = (m * x3 + bp * x2 + spring * x1 + force) / ap
        d = -force_rate / m - k4 * ct * force / m
        out[0] = x2
        out[1] = x3
        out[2] = a1 * x1 + a2 * x2 + a3 * x3 + k4 * ap / m * _load_flow(c, u, p_l) + d  # eq. 5


@numba.njit(cache=True)
def _integrate(variant, coeffs, state, u, t0, dt, substeps, load_force, spring,
               dist_amp, dist_w, dist_phase):
    """Advance every rig of the batch by `dt` with RK4 sub-steps; returns nothing (in place)."""
    h = dt / substeps
    k1 = np.empty(3)
    k2 = np.empty(3)
    k3 = np.empty(3)
    k4 = np.empty(3)
    tmp = np.empty(3)
    for i in range(state.shape[0]):
        c = coeffs[i]
        s = state[i]
        for j in range(substeps):
            t = t0 + j * h
            for stage in range(4):
                ts = t if stage == 0 else (t + 0.5 * h if stage < 3 else t + h)
                f = load_force + dist_amp * math.cos(dist_w * ts + dist_phase)
                fr = -dist_amp * dist_w * math.sin(dist_w * ts + dist_phase)
                if stage == 0:
                    _derivative(variant, c, s, u[i], f, fr, spring[i], k1)
                    for n in range(3):
                        tmp[n] = s[n] + 0.5 * h * k1[n]
                elif stage == 1:
                    _derivative(variant, c, tmp, u[i], f, fr, spring[i], k2)
                    for n in range(3):
                        tmp[n] = s[n] + 0.5 * h * k2[n]
                elif stage == 2:
                    _derivative(variant, c, tmp, u[i], f, fr, spring[i], k3)
                    for n in range(3):
                        tmp[n] = s[n] + h * k3[n]
                else:
                    _derivative(variant, c, tmp, u[i], f, fr, spring[i], k4)
            for n in range(3):
                s[n] += h / 6.0 * (k1[n] + 2.0 * k2[n] + 2.0 * k3[n] + k4[n])
            if variant == PHYSICAL:  # the load pressure cannot leave [-p_s, p_s]
                ps = c[9]
                if s[2] > ps:
                    s[2] = ps
                elif s[2] < -ps:
                    s[2] = -ps


@numba.njit(cache=True)
def _truth(variant, coeffs, state, u, force, force_rate, spring, out):
    """Rows of `out`: velocity, acceleration, jerk, load pressure, disturbance d (eq. 5)."""
    deriv = np.empty(3)
    for i in range(state.shape[0]):
        c = coeffs[i]
        s = state[i]
        _derivative(variant, c, s, u[i], force, force_rate, spring[i], deriv)
        m, bp, ap = c[0], c[1], c[4]
        if variant == PHYSICAL:
            out[0, i], out[1, i], out[3, i] = s[1], deriv[1], s[2]
            out[2, i] = (ap * deriv[2] - bp * deriv[1] - spring[i] * s[1] - force_rate) / m
        else:
            out[0, i], out[1, i], out[2, i] = s[1], s[2], deriv[2]
            out[3, i] = (m * s[2] + bp * s[1] + spring[i] * s[0] + force) / ap
        out[4, i] = -force_rate / m - 4.0 * c[2] / c[3] * c[5] * force / m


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

    def __init__(self, params: PlantParams | Sequence[PlantParams], load: LoadParams,
                 *, variant: str = "physical", substeps: int = 10) -> None:
        if variant not in MODEL_VARIANTS:
            raise PlantError(f"model variant must be one of {', '.join(MODEL_VARIANTS)}, "
                             f"got {variant!r}")
        if substeps < 1:
            raise PlantError(f"substeps must be >= 1, got {substeps}")
        self.params = [params] if isinstance(params, PlantParams) else list(params)
        self.variant = variant
        self.substeps = int(substeps)
        self._variant_id = MODEL_VARIANTS[variant]
        self._coeffs = np.array([[getattr(p, f) for f in _COEFF_FIELDS] for p in self.params])
        self.schedule = LoadSchedule(load, [p.spring_stiffness_n_per_m for p in self.params])
        if variant == "third_order" and self.schedule.has_step:
            raise PlantError("the third_order variant needs a smooth load; "
                             "use variant physical for load steps")
        self.batch = len(self.params)
        self.reset()

    def reset(self, position_m: float = 0.0, t: float = 0.0) -> None:
        """Rest at `position_m`, in force equilibrium: p_l = (F(t) + k x) / A_p."""
        self.t = t
        self.state = np.zeros((self.batch, 3))
        self.state[:, 0] = position_m
        if self._variant_id == PHYSICAL:
            force = self.schedule.load_force(t) + self.schedule.disturbance_force(t)
            spring = self.schedule.spring(t)
            self.state[:, 2] = (force + spring * position_m) / self._coeffs[:, 4]
        self.command = np.zeros(self.batch)
        self.rejected_commands = np.zeros(self.batch, dtype=np.int64)

    def step(self, command: np.ndarray | float, dt: float) -> None:
        """Hold `command` (normalised, [-1, 1]) for `dt` seconds and integrate."""
        u = as_batch(command, self.batch)
        valid = np.isfinite(u) & (np.abs(u) <= 1.0)
        self.rejected_commands += ~valid
        self.command = np.where(valid, u, self.command)
        load = self.schedule.load
        _integrate(self._variant_id, self._coeffs, self.state, self.command, self.t, dt,
                   self.substeps, self.schedule.load_force(self.t), self.schedule.spring(self.t),
                   load.disturbance_amplitude_n, load.disturbance_angular_frequency_rad_s,
                   load.disturbance_phase_rad)
        self.t += dt

    @property
    def position_m(self) -> np.ndarray:
        """True cylinder position x per rig, m."""
        return self.state[:, 0]

    def truth(self) -> PlantTruth:
        """True signals at the current time (the controller never reads these)."""
        t, sched = self.t, self.schedule
        force = sched.load_force(t) + sched.disturbance_force(t)
        out = np.empty((5, self.batch))
        _truth(self._variant_id, self._coeffs, self.state, self.command, force,
               sched.disturbance_force_rate(t), sched.spring(t), out)
        vel, acc, jerk, p_l, disturbance = out
        return PlantTruth(self.state[:, 0].copy(), vel, acc, jerk, p_l, disturbance,
                          self.command.copy())
