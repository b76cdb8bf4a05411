"""Seeded timing faults of the loop for the offline simulator (``scenario.timing``).

What a loaded host or network does to the rig, reproducibly and without one: a command that
arrives one or more periods late (the plant holds the newest earlier command meanwhile, as
`rollservo_plant.node` does), and a position sample that never reaches the controller (no
command answers it). Only `rollservo_core.simulator` applies them; the ROS rig has its own.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rollservo_core.params import spec


@dataclass(frozen=True)
class TimingFaultParams:
    """Fractions of samples hit, and how late a late command is (uniform in 1..max)."""

    late_command_fraction: float = spec(0.0, "1", low=0.0, high=1.0,
                                        doc="commands that arrive late")
    late_command_max_periods: int = spec(1, "1", low=1, high=100,
                                         doc="a late command is 1..this many periods late")
    missed_sample_fraction: float = spec(0.0, "1", low=0.0, high=0.5,
                                         doc="position samples the controller never gets")

    @property
    def active(self) -> bool:
        return self.late_command_fraction > 0.0 or self.missed_sample_fraction > 0.0


def draw_timing_faults(params: TimingFaultParams, n: int, seed: int
                       ) -> tuple[np.ndarray, np.ndarray]:
    """(lateness in periods per sample (int, 0 = on time), missed-sample mask) for `n`
    samples; the same `seed` gives the same faults (a stream of its own, not the noise's)."""
    rng = np.random.default_rng([seed, 0x7173])
    late = np.where(rng.random(n) < params.late_command_fraction,
                    rng.integers(1, params.late_command_max_periods + 1, n), 0)
    missed = rng.random(n) < params.missed_sample_fraction
    missed[0] = False  # the first sample starts the controller
    return late.astype(np.int64), missed


def newest_arrived(wanted: int, held: int, late: np.ndarray, missed: np.ndarray) -> int:
    """Sample whose answer the plant applies when it wants the answer to `wanted` and holds
    the answer to `held`: the newest answer in (held, wanted] that has arrived by then (a
    late answer to j arrives ``late[j]`` periods after its time), else `held` (-1: none)."""
    for j in range(wanted, held, -1):
        if not missed[j] and j + late[j] <= wanted:
            return j
    return held
