"""Tracking differentiators: fhan (eq. 8) and third-order TDs (eq. 7 and a convergent one)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numba
import numpy as np

from rollservo_core.batch import as_batch

from rollservo_core.params import spec


@numba.njit(cache=True, inline="always")
def fhan(x1_minus_v, x2, r, h):
    """Han's time-optimal synthesis function, eq. 8.

    Parameters
    ----------
    x1_minus_v : float
        Tracking error x1 - v.
    x2 : float
        Rate of x1.
    r : float
        Speed factor (acceleration limit, units of x per s^2).
    h : float
        Filter factor, s.

    The paper prints ``r sing(a)`` for ``|a| > d``; the standard (and stable) form, used
    here, is ``-r sign(a)``.
    """
    d = r * h
    d0 = h * d
    y = x1_minus_v + h * x2
    a0 = math.sqrt(d * d + 8.0 * r * abs(y))
    if abs(y) > d0:
        a = x2 + 0.5 * (a0 - d) * (1.0 if y > 0.0 else -1.0)
    else:
        a = x2 + y / h
    if abs(a) > d:
        return -r * (1.0 if a > 0.0 else -1.0)
    return -r * a / d


class TdKernel(NamedTuple):
    """What one TD step reads and writes (`td_row`): the state and output arrays of the
    batch (updated in place) and the parameters."""

    state: np.ndarray
    """(N, 4) cascade (x1, x2, y1, y2); (N, 3) printed (x1, x2, x3)."""
    out: np.ndarray
    """(N, 4) estimates of v and its first three derivatives (m, m/s, m/s^2, m/s^3)."""
    printed: bool
    speed: float
    speed2: float
    filter_factor: float


@numba.njit(cache=True, inline="always")
def td_row(td, i, v, dt):
    """One TD step (eq. 7-8) of rig `i` towards input `v` (a non-finite v holds), step `dt`.

    printed (eq. 7 as printed): fhan drives the third integrator, no feedback on x3
    (diverges). cascade: two fhan TDs, (x1, x2) tracks v, (y1, y2) tracks x2, so y2 ~ v''.
    """
    s = td.state[i]
    out = td.out[i]
    r, h = td.speed, td.filter_factor
    target = v if math.isfinite(v) else s[0]  # hold on a bad input
    if td.printed:
        u = fhan(s[0] - target, s[1], r, h)
        s[0] += dt * s[1]
        s[1] += dt * s[2]
        s[2] += dt * u
        out[0], out[1], out[2], out[3] = s[0], s[1], s[2], u
    else:
        u1 = fhan(s[0] - target, s[1], r, h)
        u2 = fhan(s[2] - s[1], s[3], td.speed2, h)
        s[0] += dt * s[1]
        s[1] += dt * u1
        s[2] += dt * s[3]
        s[3] += dt * u2
        out[0], out[1], out[2], out[3] = s[0], s[1], s[3], u2


@numba.njit(cache=True)
def _td_batch(td, v, dt):
    for i in range(v.shape[0]):
        td_row(td, i, v[i], dt)


@dataclass(frozen=True)
class TdParams:
    """Third-order tracking differentiator of the reference x_d."""

    form: str = spec("cascade", choices=("cascade", "printed"),
                     doc="cascade: convergent default; printed: eq. 7 as printed")
    speed_m_s2: float = spec(1.0, "m/s^2", low=0.0, low_open=True,
                             doc="r of the first fhan stage (acceleration limit)")
    speed2_m_s3: float = spec(100.0, "m/s^3", low=0.0, low_open=True,
                              doc="r of the second fhan stage (jerk limit; cascade only)")
    filter_factor_s: float = spec(0.002, "s", low=0.0, low_open=True, doc="h of fhan")


class ThirdOrderTD:
    """Third-order TD giving (v1, v2, v3, v4) ~ (v, v', v'', v''') for a batch.

    ``form="printed"`` is eq. 7 with fhan(x1 - v, x2, r, h) driving x3' and no feedback on
    x3: it diverges on a sine (kept for reproduction). ``form="cascade"`` feeds the rate of
    a second-order fhan TD into a second one, which converges and tracks v, v', v''.
    Discrete (forward Euler) at the step ``dt`` given to `step`, as in eq. 7.
    """

    def __init__(self, params: TdParams, batch: int = 1) -> None:
        self.params = params
        self.batch = batch
        self._out = np.zeros((batch, 4))
        self.reset()

    def reset(self, value: np.ndarray | float = 0.0) -> None:
        """Rest at `value` with zero derivatives."""
        p = self.params
        state = np.zeros((self.batch, 4 if p.form == "cascade" else 3))
        state[:, 0] = value
        self._out[:] = 0.0
        self._out[:, 0] = value
        self.kernel = TdKernel(state, self._out, p.form == "printed", p.speed_m_s2,
                               p.speed2_m_s3, p.filter_factor_s)

    def step(self, v: np.ndarray, dt: float) -> np.ndarray:
        """Advance by `dt` towards input `v` (a non-finite v holds); returns (N, 4) outputs."""
        _td_batch(self.kernel, as_batch(v, self.batch), dt)
        return self._out

    def lag_s(self, dt: float) -> float:
        """Steady-state delay of the tracked value behind a slow ramp input, s, at step
        `dt` (a fresh TD of the same parameters; exactly dt for the cascade TD with
        h = dt, whose linear zone is then a one-step delay)."""
        td = ThirdOrderTD(self.params, 1)
        slope = 1.0e-4 * self.params.speed_m_s2  # far inside the linear zone of fhan
        steps = max(200, int(round(20.0 * self.params.filter_factor_s / dt)))
        for k in range(steps + 1):
            td.step(np.array([slope * k * dt]), dt)
        return float(steps * dt - td.output[0, 0] / slope)

    @property
    def output(self) -> np.ndarray:
        """(N, 4): tracked value, first, second and third derivative."""
        return self._out
