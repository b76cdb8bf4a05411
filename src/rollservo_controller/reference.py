"""Reference trajectories x_d(t) of the scenarios (paper section 4), in metres."""

from __future__ import annotations

import math
from dataclasses import dataclass

from rollservo_core.params import spec


@dataclass(frozen=True)
class ReferenceParams:
    """x_d(t) = offset + amplitude * shape(t)."""

    kind: str = spec("sine", choices=("sine", "step", "constant"))
    amplitude_m: float = spec(1.0e-3, "m", doc="sine amplitude or step height")
    angular_frequency_rad_s: float = spec(1.0, "rad/s", low=0.0, doc="sine only")
    offset_m: float = spec(0.0, "m")
    step_time_s: float = spec(0.0, "s", low=0.0, doc="step only")


def reference_position(params: ReferenceParams, t: float) -> float:
    """x_d at time `t` (s), in m."""
    if params.kind == "sine":
        return params.offset_m + params.amplitude_m * math.sin(
            params.angular_frequency_rad_s * t)
    if params.kind == "step":
        return params.offset_m + (params.amplitude_m if t >= params.step_time_s else 0.0)
    return params.offset_m
