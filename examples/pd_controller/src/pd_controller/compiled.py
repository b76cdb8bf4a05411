"""The law of `pd_controller` in the compiled form: the state of a batch of rigs as
arrays in a ``NamedTuple`` (a kernel) and a numba function that steps one rig of it.
Installed, it is the controller ``pd_compiled``: it gives ``pd``'s results to the bit and
runs inside rollservo's compiled offline loop, hundreds of times faster than the Python
law (`rollservo_controller.plugins`, "compiled form").
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numba
import numpy as np

from rollservo_controller.kernels import register_row
from rollservo_controller.plugins import ControllerPlugin

from pd_controller import PARAMS_FILE, PdParams


class PdKernel(NamedTuple):
    """State and gains of N rigs of the PD + feed-forward law (`pd_row`)."""

    u: np.ndarray
    """(N,) the commands, normalised [-1, 1]."""
    rejected_measurements: np.ndarray
    """(N,) int64: non-finite measurements, not stepped."""
    estimate: np.ndarray
    """(N, 0): no observer."""
    last_error: np.ndarray
    """(N,) m; NaN before the first step."""
    error_rate: np.ndarray
    """(N,) m/s, filtered."""
    last_aim: np.ndarray
    """(N,) m."""
    gain: float
    """K_p = bandwidth / K_v, 1/m."""
    derivative_time: float
    """T_d, s."""
    derivative_filter: float
    """T_f, s."""
    velocity_gain: float
    """K_v, m/s."""
    feedforward: bool
    period: float
    """T, s."""


def make_kernel(
    params: PdParams, period_s: float, plant: object, positions: np.ndarray
) -> PdKernel:
    """N = len(positions) rigs at rest at `positions` (m), the command 0."""
    n = positions.shape[0]
    return PdKernel(
        u=np.zeros(n),
        rejected_measurements=np.zeros(n, dtype=np.int64),
        estimate=np.zeros((n, 0)),
        last_error=np.full(n, math.nan),
        error_rate=np.zeros(n),
        last_aim=positions.copy(),
        gain=params.bandwidth_rad_s / params.velocity_gain_m_s,
        derivative_time=params.derivative_time_s,
        derivative_filter=params.derivative_filter_s,
        velocity_gain=params.velocity_gain_m_s,
        feedforward=params.feedforward,
        period=float(period_s),
    )


@register_row(PdKernel)
@numba.njit(cache=True, inline="always")
def pd_row(c, i, y, aim, applied, use_applied):
    """One period of rig `i`: `pd_controller.PdFeedForward.step`, operation for operation
    (so the same bits). A non-finite y (a sample that never came, or a bad one) is not
    stepped: the aim's rate stays continuous and the command is held."""
    if not math.isfinite(y):
        c.rejected_measurements[i] += 1  # (not counted for a missed sample: the loop
        c.last_aim[i] = aim  # restores the count)
        return
    period = c.period
    error = aim - y
    if math.isfinite(c.last_error[i]):
        blend = period / (c.derivative_filter + period)
        c.error_rate[i] += blend * ((error - c.last_error[i]) / period - c.error_rate[i])
    c.last_error[i] = error
    u = c.gain * (error + c.derivative_time * c.error_rate[i])
    if c.feedforward:
        u += (aim - c.last_aim[i]) / period / c.velocity_gain
    c.last_aim[i] = aim
    c.u[i] = min(1.0, max(-1.0, u))


PLUGIN = ControllerPlugin(
    name="pd_compiled",
    params=PdParams,
    kernel=make_kernel,
    params_file=PARAMS_FILE,
    tunable={"bandwidth_rad_s": (20.0, 2000.0)},
    description="the pd law compiled with numba (examples/pd_controller)",
)
