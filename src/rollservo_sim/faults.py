"""Seeded timing faults of the loop (``scenario.timing``), the same under every clock.

What a loaded host or network does to the rig, reproducibly and without one: a command that
arrives one or more periods late (meanwhile the plant holds the newest earlier command, or
extends their trend: `rollservo_sim.loop.extrapolated_command`),
and a position sample that never reaches the controller (no command answers it). The
closed loop (`rollservo_sim.loop`) applies them offline, in lockstep and in real time.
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


class TimingFaults:
    """The faults of each sample index for `params` and `seed`, drawn in blocks of `BLOCK`
    samples (a stream of their own, not the noise's), so a run of any length sees the same
    faults for the same seed and sample. Sample 0 is never missed (it starts the controller).
    """

    BLOCK = 4096

    def __init__(self, params: TimingFaultParams, seed: int) -> None:
        self.params = params
        self.seed = int(seed)
        self._block = -1
        self._late = np.zeros(0, dtype=np.int64)
        self._missed = np.zeros(0, dtype=np.bool_)

    def _load(self, k: int) -> int:
        block, i = divmod(k, self.BLOCK)
        if block != self._block:
            p = self.params
            rng = np.random.default_rng([self.seed, 0x7173, block])
            late = rng.random(self.BLOCK) < p.late_command_fraction
            self._late = np.where(late, rng.integers(1, p.late_command_max_periods + 1,
                                                     self.BLOCK), 0)
            self._missed = rng.random(self.BLOCK) < p.missed_sample_fraction
            if block == 0:
                self._missed[0] = False
            self._block = block
        return i

    def late(self, k: int) -> int:
        """Periods the answer to sample `k` arrives after its time (0: on time)."""
        if not self.params.late_command_fraction:
            return 0
        i = self._load(k)  # (loads the block: index after)
        return int(self._late[i])

    def missed(self, k: int) -> bool:
        """True if sample `k` never reaches the controller."""
        if not self.params.missed_sample_fraction or k < 0:
            return False
        i = self._load(k)
        return bool(self._missed[i])

    def schedule(self, start: int, count: int) -> tuple[np.ndarray, np.ndarray]:
        """`late` and `missed` of samples start .. start + count - 1 as arrays ((count,)
        int64 and bool), for compiled code."""
        late = np.zeros(count, dtype=np.int64)
        missed = np.zeros(count, dtype=np.bool_)
        if not self.params.active:
            return late, missed
        k = start
        while k < start + count:
            i = self._load(k)
            take = min(self.BLOCK - i, start + count - k)
            if self.params.late_command_fraction:
                late[k - start:k - start + take] = self._late[i:i + take]
            if self.params.missed_sample_fraction:
                missed[k - start:k - start + take] = self._missed[i:i + take]
            k += take
        return late, missed
