"""What a stall costs: one controller freeze or latency burst at a time, against the same
run without it (the stall matrix of docs/stall_matrix.md, `tools/stall_matrix.py`).

A cell runs `simulate` twice on one scenario and controller, once with the fault
scheduled at `STALL_AT_S` (``scenario.timing``: ``controller_freeze_*`` or
``latency_burst_*``) and once without, and reads the error e = x_d - x (m) of both:

* ``error_at_resume_m``: e at the first sample after the fault (the freeze's end: the
  first the controller answers again; the burst's end);
* ``overshoot_m``: the largest error of the other sign within `RECOVERY_S` after it (0 if
  none) — what the recovery adds beyond correcting the error it resumed from;
* ``max_command_recovery``: max ``|u|`` applied from the resume over `COMMAND_WINDOW_S`
  (1: the valve saturated);
* ``added_error_m``: max ``|e|`` from the fault's start to `RECOVERY_S` after its end, less
  the same without the fault.

The criterion (`StallCell.recovers`): the valve does not saturate in the recovery where
the run without the fault does not, and the overshoot is at most `OVERSHOOT_SHARE` of the
error at resume plus `OVERSHOOT_ALLOWANCE_M`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from rollservo_core.timeseries import TimeSeries
from rollservo_sim.faults import TimingFaultParams
from rollservo_sim.scenario import Scenario
from rollservo_sim.simulator import simulate

STALL_AT_S = 3.0
"""When the fault starts, s (after every shipped scenario's settle time and load step)."""
RECOVERY_S = 0.5
COMMAND_WINDOW_S = 0.3
OVERSHOOT_SHARE = 0.25
OVERSHOOT_ALLOWANCE_M = 2e-6
FREEZES_S = (0.010, 0.030, 0.100, 0.300)
BURSTS = ((5, 0.2), (10, 0.2), (20, 0.2))
"""(periods late, lasting s)."""


@dataclass(frozen=True)
class Stall:
    """One fault: a controller freeze of ``seconds``, or (``periods`` > 0) a latency burst
    of ``periods`` periods lasting ``seconds``."""

    seconds: float
    periods: int = 0

    @property
    def label(self) -> str:
        if self.periods:
            return f"burst {self.periods} T x {self.seconds * 1e3:g} ms"
        return f"freeze {self.seconds * 1e3:g} ms"

    def timing(self, base: TimingFaultParams) -> TimingFaultParams:
        if self.periods:
            return dataclasses.replace(
                base,
                latency_burst_s=self.seconds,
                latency_burst_periods=self.periods,
                latency_burst_at_s=STALL_AT_S,
            )
        return dataclasses.replace(
            base, controller_freeze_s=self.seconds, controller_freeze_at_s=STALL_AT_S
        )


STALLS = tuple(Stall(s) for s in FREEZES_S) + tuple(Stall(s, p) for p, s in BURSTS)


@dataclass(frozen=True)
class StallCell:
    """What `stall_cell` measured (errors in m, the command in 1)."""

    scenario: str
    controller: str
    stall: Stall
    error_at_resume_m: float
    overshoot_m: float
    max_command_recovery: float
    nominal_max_command: float
    added_error_m: float

    @property
    def saturates(self) -> bool:
        """The valve saturated in the recovery, and not in the run without the fault."""
        return self.max_command_recovery >= 1.0 and self.nominal_max_command < 1.0

    @property
    def recovers(self) -> bool:
        return not self.saturates and self.overshoot_m <= (
            OVERSHOOT_SHARE * abs(self.error_at_resume_m) + OVERSHOOT_ALLOWANCE_M
        )


def _error(ts: TimeSeries) -> np.ndarray:
    return ts["x_d"] - ts["x"]


def stall_cell(scenario: Scenario, controller: str, stall: Stall) -> StallCell:
    """Run `scenario` with and without `stall` (module docstring)."""
    T = scenario.run.control_period_s
    duration = STALL_AT_S + stall.seconds + RECOVERY_S + 0.2
    faulty = dataclasses.replace(scenario, timing=stall.timing(scenario.timing))
    with_fault = simulate(faulty, controller, duration_s=duration)[0]
    without = simulate(scenario, controller, duration_s=duration)[0]
    e, e0 = _error(with_fault), _error(without)
    start = int(round(STALL_AT_S / T))
    resume = start + int(round(stall.seconds / T))
    after = slice(resume, resume + int(round(RECOVERY_S / T)))
    command = slice(resume, resume + int(round(COMMAND_WINDOW_S / T)))
    whole = slice(start, after.stop)
    e_resume = float(e[resume])
    tail = e[after]
    overshoot = float(max(0.0, tail.max() if e_resume < 0 else -tail.min()))
    return StallCell(
        scenario.name,
        controller,
        stall,
        e_resume,
        overshoot,
        float(np.abs(with_fault["u"][command]).max()),
        float(np.abs(without["u"][command]).max()),
        float(np.abs(e[whole]).max() - np.abs(e0[whole]).max()),
    )
