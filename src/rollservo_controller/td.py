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
    blend: np.ndarray
    """(N, 4) re-engagement offset (`engage_td_row`): c0, c1, c2 of
    o(t) = exp(-w t) (c0 + c1 t + c2 t^2) and t since engaging, s (< 0: none)."""
    reengage_rate: float
    """w of the offset, rad/s."""


@numba.njit(cache=True, inline="always")
def _subtract_blend(td, i, dt, out):
    """Subtract the re-engagement offset o(t) and its first three derivatives from the
    outputs of rig `i` after advancing its time by `dt`; ends it once it has decayed."""
    b = td.blend[i]
    if b[3] < 0.0:
        return
    w = td.reengage_rate
    t = b[3] + dt
    if w * t > 40.0:  # exp(-40): below any resolution of the position
        b[3] = -1.0
        return
    b[3] = t
    p = b[0] + t * (b[1] + t * b[2])
    p1 = b[1] + 2.0 * b[2] * t
    p2 = 2.0 * b[2]
    e = math.exp(-w * t)
    out[0] -= e * p
    out[1] -= e * (p1 - w * p)
    out[2] -= e * (p2 - 2.0 * w * p1 + w * w * p)
    out[3] -= e * (-3.0 * w * p2 + 3.0 * w * w * p1 - w * w * w * p)


@numba.njit(cache=True, inline="always")
def engage_td_row(td, i, position, velocity, acceleration):
    """Bumpless re-engagement of rig `i`: from now the outputs start at the plant's
    estimated (position, velocity, acceleration) (m, m/s, m/s^2) and return to the TD's
    own through an offset o(t) with a triple pole at -w (`TdParams.reengage_bandwidth_rad_s`;
    o starts at the difference, with its rate and acceleration, and decays to 0 without
    changing sign for a position offset alone). The TD's own state is not touched."""
    out, b, w = td.out[i], td.blend[i], td.reengage_rate
    o0, o1, o2 = out[0] - position, out[1] - velocity, out[2] - acceleration
    b[0] = o0
    b[1] = o1 + w * o0
    b[2] = 0.5 * (o2 + 2.0 * w * o1 + w * w * o0)
    b[3] = 0.0
    out[0], out[1], out[2] = position, velocity, acceleration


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
        _subtract_blend(td, i, dt, out)
    else:
        u1 = fhan(s[0] - target, s[1], r, h)
        u2 = fhan(s[2] - s[1], s[3], td.speed2, h)
        s[0] += dt * s[1]
        s[1] += dt * u1
        s[2] += dt * s[3]
        s[3] += dt * u2
        out[0], out[1], out[2], out[3] = s[0], s[1], s[3], u2
    _subtract_blend(td, i, dt, out)


@numba.njit(cache=True)
def _td_batch(td, v, dt):
    for i in range(v.shape[0]):
        td_row(td, i, v[i], dt)


@dataclass(frozen=True)
class TdParams:
    """Third-order tracking differentiator of the reference x_d."""

    form: str = spec(
        "cascade",
        choices=("cascade", "printed"),
        doc="cascade: convergent default; printed: eq. 7 as printed",
    )
    speed_m_s2: float = spec(
        1.0, "m/s^2", low=0.0, low_open=True, doc="r of the first fhan stage (acceleration limit)"
    )
    speed2_m_s3: float = spec(
        100.0,
        "m/s^3",
        low=0.0,
        low_open=True,
        doc="r of the second fhan stage (jerk limit; cascade only)",
    )
    filter_factor_s: float = spec(0.001, "s", low=0.0, low_open=True, doc="h of fhan")
    reengage_bandwidth_rad_s: float = spec(
        100.0,
        "rad/s",
        low=0.0,
        low_open=True,
        doc="after a stall the outputs start where the plant is and rejoin the TD's "
        "through an offset with a triple pole here (bumpless re-engagement)",
    )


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
        blend = np.zeros((self.batch, 4))
        blend[:, 3] = -1.0
        self.kernel = TdKernel(
            state,
            self._out,
            p.form == "printed",
            p.speed_m_s2,
            p.speed2_m_s3,
            p.filter_factor_s,
            blend,
            p.reengage_bandwidth_rad_s,
        )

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
