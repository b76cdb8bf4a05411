"""Nonsingular terminal sliding mode law, eq. 11–12, regularised so it never yields nan/inf."""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numba
import numpy as np

from rollservo_core.errors import ParameterError
from rollservo_core.params import spec


@numba.njit(cache=True, inline="always")
def sig(e, a):
    """sign(e) ``|e|^a``, the real-valued power used for e^a in eq. 11 (works for e < 0)."""
    if e == 0.0:
        return 0.0
    return (abs(e) ** a) * (1.0 if e > 0.0 else -1.0)


@numba.njit(cache=True, inline="always")
def reg_power(e, a, eps):
    """``|e|^a`` for a < 0, with ``|e|`` floored at eps > 0 (eq. 12's e^(alpha - 1) at e -> 0)."""
    m = abs(e)
    if m < eps:
        m = eps
    return m**a


@numba.njit(cache=True, inline="always")
def switching(s, boundary_layer):
    """sgn(s) of eq. 12, or s / phi saturated at 1 when a boundary layer phi > 0 is set."""
    if boundary_layer > 0.0:
        x = s / boundary_layer
        return 1.0 if x > 1.0 else (-1.0 if x < -1.0 else x)
    return 1.0 if s > 0.0 else (-1.0 if s < 0.0 else 0.0)


class NtsmcKernel(NamedTuple):
    """Gains of `NtsmcLaw` for `ntsmc_law_row`."""

    input_gain: float
    c1: float
    c2: float
    alpha1: float
    alpha2: float
    eps1: float
    eps2: float
    switching_gain: float
    reaching_gain: float
    boundary_layer: float
    printed: bool


@numba.njit(cache=True)
def ntsmc_law_row(law, e1, e2, e3, jerk_ref, f_hat):
    """Eq. 11 surface and eq. 12 law from the errors; returns (u unsaturated, s)."""
    c1, c2, a1, a2 = law.c1, law.c2, law.alpha1, law.alpha2
    s = e3 + c2 * sig(e2, a2) + c1 * sig(e1, a1)
    d2 = c2 * a2 * reg_power(e2, a2 - 1.0, law.eps2) * e3
    d1 = c1 * a1 * reg_power(e1, a1 - 1.0, law.eps1) * e2
    sw = law.switching_gain * switching(s, law.boundary_layer)
    if law.printed:
        # eq. 12 as printed: u = -b^-1 (-c2 a2 e2^(a2-1) e3 - c1 a1 e1^(a1-1) e2 + x_d'' - z4
        # + M sgn s); jerk_ref holds x_d'' here.
        u = -(-d2 - d1 + jerk_ref - f_hat + sw) / law.input_gain
    else:
        # from s' = -M sw(s) - K s with x''' = f + b0 u (eq. 14)
        u = (jerk_ref - f_hat - d2 - d1 - sw - law.reaching_gain * s) / law.input_gain
    return u, s


@numba.njit(cache=True)
def _ntsmc_batch(law, e1, e2, e3, jerk_ref, f_hat, out):
    for i in range(e1.shape[0]):
        out[i, 0], out[i, 1] = ntsmc_law_row(law, e1[i], e2[i], e3[i], jerk_ref[i], f_hat[i])


def _is_positive_odd(n: int) -> bool:
    return n > 0 and n % 2 == 1


@dataclass(frozen=True)
class TerminalExponents:
    """p, q of eq. 11: positive odd with 1 < p/q < 2; alpha1 = q/(2p - q), alpha2 = q/p."""

    p: int = spec(5, "1", low=1, doc="positive odd, 1 < p/q < 2")
    q: int = spec(3, "1", low=1, doc="positive odd")

    def validate(self) -> None:
        """p, q positive odd with 1 < p/q < 2."""
        if not _is_positive_odd(self.p):
            raise ParameterError("p", f"must be a positive odd integer, got {self.p}")
        if not _is_positive_odd(self.q):
            raise ParameterError("q", f"must be a positive odd integer, got {self.q}")
        if not 1.0 < self.p / self.q < 2.0:
            raise ParameterError("p", f"p/q must lie in (1, 2), got {self.p}/{self.q}")

    @property
    def alpha1(self) -> float:
        """q / (2p - q)."""
        return self.q / (2 * self.p - self.q)

    @property
    def alpha2(self) -> float:
        """q / p."""
        return self.q / self.p


@dataclass(frozen=True)
class NtsmcParams(TerminalExponents):
    """NTSMC surface s = e3 + c2 sig(e2)^alpha2 + c1 sig(e1)^alpha1 and law (eq. 11–12).

    ``c1``, ``c2`` follow from a bandwidth ``w`` and an error scale ``L``: at ``|e1|`` = L and
    ``|e2|`` = w L the surface equals the linear e3 + 2 w e2 + w^2 e1 (double root at -w),
    i.e. c1 = w^2 L^(1 - alpha1), c2 = 2 w (w L)^(1 - alpha2).
    """

    bandwidth_rad_s: float = spec(150.0, "rad/s", low=0.0, low_open=True, doc="w")
    error_scale_m: float = spec(1.0e-4, "m", low=0.0, low_open=True, doc="L")
    reaching_gain_1_s: float = spec(150.0, "1/s", low=0.0, doc="K in s' = -K s - M sw(s)")
    switching_gain_m_s3: float = spec(0.5, "m/s^3", low=0.0, doc="M of eq. 12")
    boundary_layer_m_s2: float = spec(
        0.05, "m/s^2", low=0.0, doc="phi of sat(s/phi); 0 uses sgn(s) as printed"
    )
    regularisation_m: float = spec(
        1.0e-6, "m", low=0.0, low_open=True, doc="|e| floor in e^(alpha-1); e2 uses w times it"
    )
    law: str = spec(
        "derived",
        choices=("derived", "printed"),
        doc="derived: sign-consistent with eq. 14; printed: eq. 12 as printed",
    )


class NtsmcLaw:
    """Eq. 12 evaluated from errors and the disturbance estimate; u is not yet saturated."""

    def __init__(self, params: NtsmcParams, input_gain_m_s3: float, batch: int = 1) -> None:
        self.params = params
        self.input_gain = input_gain_m_s3
        w, big_l = params.bandwidth_rad_s, params.error_scale_m
        self.c1 = w**2 * big_l ** (1.0 - params.alpha1)
        self.c2 = 2.0 * w * (w * big_l) ** (1.0 - params.alpha2)
        self._out = np.zeros((batch, 2))
        self.kernel = NtsmcKernel(
            input_gain_m_s3,
            self.c1,
            self.c2,
            params.alpha1,
            params.alpha2,
            params.regularisation_m,
            params.regularisation_m * params.bandwidth_rad_s,
            params.switching_gain_m_s3,
            params.reaching_gain_1_s,
            params.boundary_layer_m_s2,
            params.law == "printed",
        )

    def __call__(self, e1, e2, e3, jerk_ref, f_hat) -> np.ndarray:
        """(N, 2): raw command u and surface value s."""
        _ntsmc_batch(self.kernel, e1, e2, e3, jerk_ref, f_hat, self._out)
        return self._out
