"""External loading of the cylinder: load force F_L(t), spring k(t), disturbance force F_d(t).

All forces oppose extension (eq. 4: ``A_p p_l = m x'' + B_p x' + k x + F_L``). The paper's
disturbance ``d(t)`` is a jerk (m/s^3) in the x3 equation of eq. 5; from eq. 5,
``d = -F'/m - 4 beta_e C_t F / (m V)``, so ``d = D sin(w t)`` corresponds to the force
``F_d = (m D / w) cos(w t)`` (the C_t term is 2.5e-7 of it and neglected in that mapping).
Scenarios state F_d in newtons; `paper_jerk_to_force_amplitude` does the conversion.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np
from numpy.typing import ArrayLike

from rollservo_core.errors import ParameterError
from rollservo_core.params import spec


@dataclass(frozen=True)
class LoadParams:
    """Load schedule of one scenario, SI units."""

    force_n: float = spec(0.0, "N", doc="load force F_L before the step")
    force_after_step_n: float = spec(
        math.nan, "N", off=math.nan, doc="F_L after step_time_s (nan: no step)"
    )
    spring_after_step_n_per_m: float = spec(
        math.nan, "N/m", off=math.nan, doc="spring k after step_time_s (nan: no change)"
    )
    step_time_s: float = spec(math.inf, "s", low=0.0, off=math.inf, doc="time of the load step")
    disturbance_amplitude_n: float = spec(0.0, "N", doc="F_d = A cos(w t + phi)")
    disturbance_angular_frequency_rad_s: float = spec(1.0, "rad/s", low=0.0)
    disturbance_phase_rad: float = spec(0.0, "rad")
    eccentricity_frequency_hz: float = spec(0.0, "Hz", low=0.0, doc="roll rotation frequency f_r")
    eccentricity_amplitudes_n: tuple[float, ...] = spec(
        (), "N", doc="A_k of F_e = sum_k A_k cos(2 pi k f_r t + phi_k), k = 1, 2, ..."
    )
    eccentricity_phases_rad: tuple[float, ...] = spec((), "rad", doc="phi_k (default 0)")
    line_frequencies_hz: tuple[float, ...] = spec(
        (), "Hz", doc="excitation lines: F_x = sum_k A_k cos(2 pi f_k t + phi_k)"
    )
    line_amplitudes_n: tuple[float, ...] = spec((), "N", doc="A_k of the excitation lines")
    line_phases_rad: tuple[float, ...] = spec((), "rad", doc="phi_k of the lines (default 0)")

    def validate(self) -> None:
        """Harmonic phases, when given, match the amplitudes (nan marks 'no step')."""
        if self.eccentricity_phases_rad and (
            len(self.eccentricity_phases_rad) != len(self.eccentricity_amplitudes_n)
        ):
            raise ParameterError(
                "eccentricity_phases_rad", "needs one phase per entry of eccentricity_amplitudes_n"
            )
        n = len(self.line_frequencies_hz)
        if len(self.line_amplitudes_n) != n:
            raise ParameterError("line_amplitudes_n", "needs one entry per line frequency")
        if self.line_phases_rad and len(self.line_phases_rad) != n:
            raise ParameterError("line_phases_rad", "needs one entry per line frequency")


@numba.njit(cache=True, inline="always")
def external_force(t, load_force, amps, omegas, phases):
    """F(t) = F_L + sum_k A_k cos(w_k t + phi_k) and its rate dF/dt (N, N/s)."""
    f = load_force
    fr = 0.0
    for k in range(amps.shape[0]):
        arg = omegas[k] * t + phases[k]
        f += amps[k] * math.cos(arg)
        fr -= amps[k] * omegas[k] * math.sin(arg)
    return f, fr


@numba.njit(cache=True, inline="always")
def after_step(t, step_time, before, after):
    """`after` from the step time on (t >= step_time), else `before`."""
    return after if t >= step_time else before


def paper_jerk_to_force_amplitude(
    jerk_amplitude_m_s3: float, angular_frequency_rad_s: float, mass_kg: float
) -> float:
    """Force amplitude (N) of ``F_d = A cos(w t)`` that produces ``d = D sin(w t)`` (m/s^3)."""
    return mass_kg * jerk_amplitude_m_s3 / angular_frequency_rad_s


class LoadSchedule:
    """Evaluates F(t) = F_L(t) + F_d(t), dF/dt and k(t) for a batch of rigs.

    Parameters
    ----------
    load : LoadParams
        Schedule shared by all rigs of the batch.
    spring_n_per_m : array_like
        Spring stiffness before the step, one per rig (N/m).
    """

    def __init__(self, load: LoadParams, spring_n_per_m: ArrayLike) -> None:
        self.load = load
        self._spring_before = np.asarray(spring_n_per_m, dtype=float)
        after = load.spring_after_step_n_per_m
        self._spring_after = (
            self._spring_before if math.isnan(after) else np.full_like(self._spring_before, after)
        )
        self._force_after = (
            load.force_n if math.isnan(load.force_after_step_n) else load.force_after_step_n
        )
        self._harmonics = self.harmonics()

    @property
    def has_step(self) -> bool:
        """True when F_L or k changes at ``step_time_s``."""
        return math.isfinite(self.load.step_time_s) and (
            self._force_after != self.load.force_n or self._spring_after is not self._spring_before
        )

    def load_force(self, t: float) -> float:
        """F_L(t) in N."""
        return after_step(t, self.load.step_time_s, self.load.force_n, self._force_after)

    def harmonics(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(amplitudes N, angular frequencies rad/s, phases rad) of every cosine in F_d:
        the paper's disturbance, the roll eccentricity, the excitation lines."""
        p = self.load
        lines = len(p.line_frequencies_hz)
        amps = [p.disturbance_amplitude_n, *p.eccentricity_amplitudes_n, *p.line_amplitudes_n]
        w_r = 2.0 * math.pi * p.eccentricity_frequency_hz
        omegas = [
            p.disturbance_angular_frequency_rad_s,
            *(w_r * (k + 1) for k in range(len(p.eccentricity_amplitudes_n))),
            *(2.0 * math.pi * f for f in p.line_frequencies_hz),
        ]
        phases = [
            p.disturbance_phase_rad,
            *(p.eccentricity_phases_rad or [0.0] * len(p.eccentricity_amplitudes_n)),
            *(p.line_phases_rad or [0.0] * lines),
        ]
        return np.array(amps, float), np.array(omegas, float), np.array(phases, float)

    def disturbance_force(self, t: float) -> float:
        """F_d(t) in N: the paper's disturbance plus roll eccentricity."""
        return external_force(t, 0.0, *self._harmonics)[0]

    def disturbance_force_rate(self, t: float) -> float:
        """dF_d/dt in N/s."""
        return external_force(t, 0.0, *self._harmonics)[1]

    def spring(self, t: float) -> np.ndarray:
        """k(t) per rig in N/m."""
        return (
            self._spring_after
            if after_step(t, self.load.step_time_s, False, True)
            else self._spring_before
        )

    def stepped(self) -> tuple[float, float, float, np.ndarray, np.ndarray]:
        """(step time s, F_L before and after N, k before and after per rig N/m): the
        schedule as data for compiled code (`after_step`)."""
        return (
            float(self.load.step_time_s),
            float(self.load.force_n),
            float(self._force_after),
            self._spring_before,
            self._spring_after,
        )
