"""Fourth-order extended state observer with fal gains (eq. 9, eq. 10)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numba
import numpy as np

from rollservo_core.errors import ParameterError
from rollservo_core.params import spec


@numba.njit(cache=True, inline="always")
def fal(e, alpha, delta):
    """Eq. 10: ``|e|^alpha`` sign(e) outside [-delta, delta], e / delta^(1 - alpha) inside."""
    if abs(e) > delta:
        return (abs(e) ** alpha) * (1.0 if e > 0.0 else -1.0)
    return e / delta ** (1.0 - alpha)


class EsoKernel(NamedTuple):
    """State and gains of `ExtendedStateObserver` for `eso_row`."""

    z: np.ndarray
    beta: np.ndarray
    alpha: np.ndarray
    delta: float
    scale: np.ndarray
    input_gain: float


@numba.njit(cache=True)
def eso_row(eso, i, y, u, dt):
    """One forward-Euler step of eq. 9 (fal of eq. 10) for rig `i`, z updated in place."""
    s = eso.z[i]
    beta, alpha, scale, delta = eso.beta, eso.alpha, eso.scale, eso.delta
    eps = s[0] - y
    f2 = scale[1] * fal(eps, alpha[1], delta)
    f3 = scale[2] * fal(eps, alpha[2], delta)
    f4 = scale[3] * fal(eps, alpha[3], delta)
    d0 = s[1] - beta[0] * eps
    d1 = s[2] - beta[1] * f2
    d2 = s[3] - beta[2] * f3 + eso.input_gain * u
    d3 = -beta[3] * f4
    s[0] += dt * d0
    s[1] += dt * d1
    s[2] += dt * d2
    s[3] += dt * d3


@numba.njit(cache=True)
def _eso_batch(eso, y, u, dt):
    for i in range(y.shape[0]):
        eso_row(eso, i, y[i], u[i], dt)


@dataclass(frozen=True)
class EsoParams:
    """Fourth-order ESO of eq. 9 with bandwidth parameterisation (s + w_o)^4."""

    bandwidth_rad_s: float = spec(600.0, "rad/s", low=0.0, low_open=True, doc="w_o")
    input_gain_m_s3: float = spec(
        2.0e5, "m/s^3", low=0.0, low_open=True, doc="b0: jerk per unit valve command"
    )
    fal_alpha2: float = spec(0.5, "1", low=0.0, low_open=True, high=1.0, doc="alpha_1 (z2)")
    fal_alpha3: float = spec(0.25, "1", low=0.0, low_open=True, high=1.0, doc="alpha_2 (z3)")
    fal_alpha4: float = spec(
        0.125, "1", low=0.0, low_open=True, high=1.0, doc="alpha_3 (z4; eq. 9 prints alpha_2 here)"
    )
    fal_delta_m: float = spec(1.0e-3, "m", low=0.0, low_open=True, doc="linear zone of fal")
    fal_normalised: bool = spec(
        True,
        doc="scale fal by delta^(1-alpha) so the ESO equals "
        "the linear (s + w_o)^4 observer for |e| <= delta",
    )

    def validate(self) -> None:
        """The Euler-discretised ESO at 1 ms needs w_o T < 2 (poles at 1 - w_o T)."""
        if not math.isfinite(self.bandwidth_rad_s):
            raise ParameterError("bandwidth_rad_s", "must be finite")


class ExtendedStateObserver:
    """Eq. 9: z1..z3 estimate x, x', x''; z4 the total disturbance f in x''' = f + b0 u.

    Gains ``beta = (4 w_o, 6 w_o^2, 4 w_o^3, w_o^4)``. Discretised with forward Euler at the
    controller period (Han's discrete ESO): z(k+1) = z(k) + T zdot(z(k), y(k), u(k)),
    stable for w_o T < 2. The printed eq. 9 uses fal(e, alpha_2) in both the z3 and z4
    equations while the text lists alpha_1..alpha_3; we use alpha_3 for z4.
    """

    def __init__(self, params: EsoParams, batch: int = 1) -> None:
        self.params = params
        self.batch = batch
        w = params.bandwidth_rad_s
        self._beta = np.array([4.0 * w, 6.0 * w**2, 4.0 * w**3, w**4])
        self._alpha = np.array([1.0, params.fal_alpha2, params.fal_alpha3, params.fal_alpha4])
        if params.fal_normalised:
            self._scale = params.fal_delta_m ** (1.0 - self._alpha)
        else:
            self._scale = np.ones(4)
        self.reset()

    def reset(self, position_m: np.ndarray | float = 0.0) -> None:
        """Estimates at rest at `position_m`, zero disturbance."""
        self.z = np.zeros((self.batch, 4))
        self.z[:, 0] = position_m
        self.kernel = EsoKernel(
            self.z,
            self._beta,
            self._alpha,
            self.params.fal_delta_m,
            self._scale,
            self.params.input_gain_m_s3,
        )

    def step(self, y: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
        """Update with measurement `y` (m) and the command `u` applied since; returns z."""
        _eso_batch(self.kernel, y, u, dt)
        return self.z
