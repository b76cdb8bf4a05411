"""A PD + velocity feed-forward law for the rollservo rig, as a controller plugin.

    u = K_p (e + T_d e_f') + x_d' / K_v,   e = aim - y,   K_p = bandwidth / K_v

saturated to [-1, 1]; e_f' is the error's rate through a first-order filter of time
constant T_f, x_d' the rate of the aim. Installed (``pip install ./examples/pd_controller``),
it is the controller ``pd``: ``rollservo-rig --controller pd``, its parameters in the
section ``controllers.pd`` of a params file.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from rollservo_controller.plugins import ControllerPlugin, Sample
from rollservo_core.params import spec


@dataclass(frozen=True)
class PdParams:
    """Gains of `PdFeedForward` (section ``controllers.pd``)."""

    bandwidth_rad_s: float = spec(
        200.0, "rad/s", low=0.0, low_open=True, doc="loop crossover; K_p = bandwidth / K_v"
    )
    derivative_time_s: float = spec(0.0, "s", low=0.0, doc="T_d; 0 disables the derivative")
    derivative_filter_s: float = spec(
        0.002, "s", low=0.0, low_open=True, doc="T_f of the derivative's first-order filter"
    )
    velocity_gain_m_s: float = spec(
        0.02567, "m/s", low=0.0, low_open=True, doc="K_v: piston speed per unit command"
    )
    feedforward: bool = spec(True, doc="add the aim's rate / K_v")


class PdFeedForward:
    """One rig's PD + feed-forward law (the plugin's `Law`)."""

    def __init__(self, params: PdParams, period_s: float, plant: object) -> None:
        self.params = params
        self.period_s = period_s
        self.gain = params.bandwidth_rad_s / params.velocity_gain_m_s
        self.reset(0.0)

    def reset(self, position_m: float) -> None:
        self.last_error = math.nan
        self.error_rate = 0.0
        self.last_aim = position_m

    def step(self, sample: Sample) -> float:
        p, period = self.params, sample.period_s
        error = sample.aim - sample.y
        if math.isfinite(self.last_error):
            blend = period / (p.derivative_filter_s + period)
            self.error_rate += blend * ((error - self.last_error) / period - self.error_rate)
        self.last_error = error
        u = self.gain * (error + p.derivative_time_s * self.error_rate)
        if p.feedforward:
            u += (sample.aim - self.last_aim) / period / p.velocity_gain_m_s
        self.last_aim = sample.aim
        return min(1.0, max(-1.0, u))

    def coast(self, sample: Sample) -> None:
        """No measurement: keep the aim's rate continuous for the next step."""
        self.last_aim = sample.aim


PARAMS_FILE = Path(__file__).with_name("pd.yaml")
"""The packaged parameters of ``pd`` and ``pd_compiled``."""

PLUGIN = ControllerPlugin(
    name="pd",
    params=PdParams,
    make=PdFeedForward,
    params_file=PARAMS_FILE,
    tunable={"bandwidth_rad_s": (20.0, 2000.0)},
    description="PD + velocity feed-forward in plain Python (examples/pd_controller)",
)
