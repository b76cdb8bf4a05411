"""Reference trajectories x_d(t) of the scenarios (paper section 4), in metres."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from rollservo_core.errors import ParameterError
from rollservo_core.params import spec

REFERENCE_KINDS = ("sine", "step", "constant", "multisine")


@dataclass(frozen=True)
class ReferenceParams:
    """x_d(t) = offset + amplitude * shape(t)."""

    kind: str = spec("sine", choices=REFERENCE_KINDS)
    amplitude_m: float = spec(1.0e-3, "m", doc="sine amplitude or step height")
    angular_frequency_rad_s: float = spec(1.0, "rad/s", low=0.0, doc="sine only")
    offset_m: float = spec(0.0, "m")
    step_time_s: float = spec(0.0, "s", low=0.0, doc="step only")
    line_frequencies_hz: tuple[float, ...] = spec(
        (), "Hz", doc="multisine only: x_d = offset + sum_k a_k sin(2 pi f_k t + phi_k)"
    )
    line_amplitudes_m: tuple[float, ...] = spec((), "m", doc="multisine only: a_k")
    line_phases_rad: tuple[float, ...] = spec((), "rad", doc="multisine only: phi_k (default 0)")

    def validate(self) -> None:
        """A multisine has lines, one amplitude (and phase, if given) per frequency."""
        n = len(self.line_frequencies_hz)
        if self.kind == "multisine" and not n:
            raise ParameterError("line_frequencies_hz", "a multisine needs at least one line")
        if len(self.line_amplitudes_m) != n:
            raise ParameterError("line_amplitudes_m", "needs one entry per line frequency")
        if self.line_phases_rad and len(self.line_phases_rad) != n:
            raise ParameterError("line_phases_rad", "needs one entry per line frequency")


@numba.njit(cache=True)
def reference_at(kind, offset, amplitude, angular_frequency, step_time, lines, t):
    """x_d at time `t` (s), m, for `REFERENCE_KINDS` index `kind` (compiled code);
    `lines`: (3, K) angular frequencies (rad/s), amplitudes (m) and phases of a multisine."""
    if kind == 0:
        return offset + amplitude * math.sin(angular_frequency * t)
    if kind == 1:
        return offset + (amplitude if t >= step_time else 0.0)
    if kind == 3:
        x = offset
        for k in range(lines.shape[1]):
            x += lines[1, k] * math.sin(lines[0, k] * t + lines[2, k])
        return x
    return offset


def reference_position(params: ReferenceParams, t: float) -> float:
    """x_d at time `t` (s), in m."""
    return reference_at(*reference_data(params), t)


def reference_data(params: ReferenceParams) -> tuple[int, float, float, float, float, np.ndarray]:
    """The leading arguments of `reference_at` for `params`."""
    n = len(params.line_frequencies_hz)
    lines = np.array(
        [
            [2.0 * math.pi * f for f in params.line_frequencies_hz],
            list(params.line_amplitudes_m),
            list(params.line_phases_rad or (0.0,) * n),
        ],
        dtype=float,
    ).reshape(3, n)
    return (
        REFERENCE_KINDS.index(params.kind),
        params.offset_m,
        params.amplitude_m,
        params.angular_frequency_rad_s,
        params.step_time_s,
        lines,
    )
