"""Reference trajectories x_d(t) of the scenarios (paper section 4), in metres."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba

from rollservo_core.params import spec

REFERENCE_KINDS = ("sine", "step", "constant")


@dataclass(frozen=True)
class ReferenceParams:
    """x_d(t) = offset + amplitude * shape(t)."""

    kind: str = spec("sine", choices=REFERENCE_KINDS)
    amplitude_m: float = spec(1.0e-3, "m", doc="sine amplitude or step height")
    angular_frequency_rad_s: float = spec(1.0, "rad/s", low=0.0, doc="sine only")
    offset_m: float = spec(0.0, "m")
    step_time_s: float = spec(0.0, "s", low=0.0, doc="step only")


@numba.njit(cache=True)
def reference_at(kind, offset, amplitude, angular_frequency, step_time, t):
    """x_d at time `t` (s), m, for `REFERENCE_KINDS` index `kind` (compiled code)."""
    if kind == 0:
        return offset + amplitude * math.sin(angular_frequency * t)
    if kind == 1:
        return offset + (amplitude if t >= step_time else 0.0)
    return offset


def reference_position(params: ReferenceParams, t: float) -> float:
    """x_d at time `t` (s), in m."""
    return reference_at(*reference_data(params), t)


def reference_data(params: ReferenceParams) -> tuple[int, float, float, float, float]:
    """The leading arguments of `reference_at` for `params`."""
    return (
        REFERENCE_KINDS.index(params.kind),
        params.offset_m,
        params.amplitude_m,
        params.angular_frequency_rad_s,
        params.step_time_s,
    )
