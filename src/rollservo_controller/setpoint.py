"""Safety envelope of the user setpoint (the ``controllers.setpoint`` config section).

A setpoint from outside (the ROS setpoint topic) passes three checks before the loop sees it:
a position window (the cylinder's usable stroke), a message rate limit (a flood cannot take
the loop's time or swing the valve), and a speed limit that ramps the applied setpoint
towards an accepted target no faster than the cylinder can follow. Rejections are counted by
reason; nothing rejected reaches the controller.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from rollservo_core.errors import ParameterError
from rollservo_core.params import spec


@dataclass(frozen=True)
class SetpointParams:
    """Limits of the setpoint topic; defaults are this cylinder's (docs/guide/rig.md, "Safety
    envelope")."""

    min_position_m: float = spec(-5.0e-3, "m", doc="lowest accepted setpoint")
    max_position_m: float = spec(5.0e-3, "m", doc="highest accepted setpoint")
    max_speed_m_s: float = spec(
        0.02,
        "m/s",
        low=0.0,
        low_open=True,
        doc="applied setpoint ramps at most this fast (the valve's "
        "no-load piston speed at |u| = 1 is 25.7 mm/s)",
    )
    max_rate_hz: float = spec(
        20.0, "Hz", low=0.0, low_open=True, doc="setpoint messages accepted at most this often"
    )

    def validate(self) -> None:
        if not self.min_position_m < self.max_position_m:
            raise ParameterError("min_position_m", "must be below max_position_m")


class SetpointEnvelope:
    """Accept or reject setpoints (`offer`) and ramp the applied one (`step`).

    Time is an input: `offer` takes the arrival time (wall clock, s; the rate limit is on
    what users send), `step` the sample time (simulated, s; the ramp is on what the plant
    sees). The position window is the configured one within the plant's end stops. State:
    ``target`` (last accepted, m, None = scenario reference), ``applied`` (m),
    ``accepted`` and ``rejected`` (count per reason).
    """

    REASONS = ("not_finite", "outside_limits", "too_frequent")

    def __init__(
        self, params: SetpointParams, end_stops_m: tuple[float, float] = (-math.inf, math.inf)
    ) -> None:
        self.params = params
        self.window_m = (
            max(params.min_position_m, end_stops_m[0]),
            min(params.max_position_m, end_stops_m[1]),
        )
        self.accepted = 0
        self.rejected = dict.fromkeys(self.REASONS, 0)
        self.reset()

    def reset(self) -> None:
        self.target: float | None = None
        self.applied: float | None = None
        self._last_offer_s = -math.inf
        self._last_step_s: float | None = None

    def offer(self, value_m: float, now_s: float) -> str | None:
        """Take a setpoint that arrived at `now_s`; None if accepted, else the reason.

        NaN is the documented "release": back to the scenario reference (accepted).
        """
        p = self.params
        reason = None
        if math.isinf(value_m):
            reason = "not_finite"
        elif not math.isnan(value_m) and not self.window_m[0] <= value_m <= self.window_m[1]:
            reason = "outside_limits"
        elif now_s - self._last_offer_s < 1.0 / p.max_rate_hz:
            reason = "too_frequent"
        if reason is not None:
            self.rejected[reason] += 1
            return reason
        self._last_offer_s = now_s
        self.accepted += 1
        if math.isnan(value_m):
            self.target = self.applied = None
        else:
            self.target = value_m
        return None

    def step(self, reference_m: float, t_s: float) -> float:
        """Setpoint at sample time `t_s`: the ramp towards ``target``, starting from
        `reference_m` (where the loop is heading now) when a target takes over; with no
        target, `reference_m` itself."""
        last, self._last_step_s = self._last_step_s, t_s
        if self.target is None:
            return reference_m
        if self.applied is None or last is None:
            self.applied = reference_m
            last = t_s
        room = self.params.max_speed_m_s * max(t_s - last, 0.0)
        self.applied += min(max(self.target - self.applied, -room), room)
        return self.applied
