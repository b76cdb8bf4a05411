"""Seeded timing faults of the loop (``scenario.timing``), the same under every clock.

What a loaded host or network does to the rig, reproducibly and without one:

* a command that arrives one or more periods late (meanwhile the plant holds the newest
  earlier command: `rollservo_sim.loop.PlantLoop`);
* a position sample that never reaches the controller (no command answers it);
* a **controller freeze** (a process stopped, a host without real-time priority): from
  sample a the controller answers nothing for D periods, then resumes with the samples
  a .. a + D queued and catches up (`rollservo_sim.loop.ControllerLoop.catch_up`); the
  answer to sample a + D is its first;
* a **latency burst**: every answer to the samples of a window arrives k periods late.

Freezes and bursts come as one scheduled event (``*_at_s``) and as seeded events at a mean
rate (``*_rate_hz``); a seeded event lies within one block of `TimingFaults.BLOCK` samples.
The closed loop (`rollservo_sim.loop`) applies them offline, in lockstep and in real time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from rollservo_core.params import spec


@dataclass(frozen=True)
class TimingFaultParams:
    """Fractions of samples hit, how late a late command is (uniform in 1..max), and the
    controller freezes and latency bursts."""

    late_command_fraction: float = spec(
        0.0, "1", low=0.0, high=1.0, doc="commands that arrive late"
    )
    late_command_max_periods: int = spec(
        1, "1", low=1, high=100, doc="a late command is 1..this many periods late"
    )
    missed_sample_fraction: float = spec(
        0.0, "1", low=0.0, high=0.5, doc="position samples the controller never gets"
    )
    controller_freeze_s: float = spec(
        0.0, "s", low=0.0, high=1.0, doc="length of each controller freeze (0: none)"
    )
    controller_freeze_at_s: float = spec(
        math.inf, "s", low=0.0, off=math.inf, doc="one freeze starting at this time (inf: none)"
    )
    controller_freeze_rate_hz: float = spec(
        0.0, "1/s", low=0.0, high=10.0, doc="seeded freezes, mean number per second"
    )
    latency_burst_s: float = spec(
        0.0, "s", low=0.0, high=2.0, doc="length of each latency burst (0: none)"
    )
    latency_burst_periods: int = spec(
        5, "1", low=1, high=100, doc="during a burst every answer is this many periods late"
    )
    latency_burst_at_s: float = spec(
        math.inf, "s", low=0.0, off=math.inf, doc="one burst starting at this time (inf: none)"
    )
    latency_burst_rate_hz: float = spec(
        0.0, "1/s", low=0.0, high=10.0, doc="seeded bursts, mean number per second"
    )

    @property
    def freezes(self) -> bool:
        return self.controller_freeze_s > 0.0 and (
            math.isfinite(self.controller_freeze_at_s) or self.controller_freeze_rate_hz > 0.0
        )

    @property
    def bursts(self) -> bool:
        return self.latency_burst_s > 0.0 and (
            math.isfinite(self.latency_burst_at_s) or self.latency_burst_rate_hz > 0.0
        )

    @property
    def active(self) -> bool:
        return (
            self.late_command_fraction > 0.0
            or self.missed_sample_fraction > 0.0
            or self.freezes
            or self.bursts
        )


class TimingFaults:
    """The faults of each sample index for `params`, `seed` and the control period
    `period_s`, drawn in blocks of `BLOCK` samples (a stream of their own, not the
    noise's), so a run of any length sees the same faults for the same seed and sample.
    Sample 0 is never missed (it starts the controller); a sample in a freeze is not
    missed (the freeze decides its fate)."""

    BLOCK = 4096

    def __init__(self, params: TimingFaultParams, seed: int, period_s: float) -> None:
        self.params = params
        self.seed = int(seed)
        self._block = -1
        self._late = np.zeros(0, dtype=np.int64)
        self._missed = np.zeros(0, dtype=np.bool_)
        self._frozen = np.zeros(0, dtype=np.bool_)
        self._freeze_periods = int(round(params.controller_freeze_s / period_s))
        self._burst_periods = int(round(params.latency_burst_s / period_s))
        self._freeze_rate = params.controller_freeze_rate_hz * period_s  # per sample
        self._burst_rate = params.latency_burst_rate_hz * period_s
        self._freeze_at = self._start(
            params.controller_freeze_at_s, period_s, self._freeze_periods
        )
        self._burst_at = self._start(params.latency_burst_at_s, period_s, self._burst_periods)

    @staticmethod
    def _start(at_s: float, period_s: float, periods: int) -> int:
        """Sample index of a scheduled event (-1: none)."""
        return int(round(at_s / period_s)) if periods and math.isfinite(at_s) else -1

    def _windows(
        self, rng, rate: float, periods: int, scheduled: int, k0: int, flags: np.ndarray
    ) -> None:
        """Mark the samples of every event window [a, a + periods) within this block."""
        if not periods:
            return
        starts = []
        if rate > 0.0:
            count = rng.poisson(rate * self.BLOCK)
            starts = [
                int(a) for a in rng.integers(0, self.BLOCK, count) if a + periods < self.BLOCK
            ]  # seeded: within the block
        if scheduled >= 0:
            starts.append(scheduled - k0)
        for a in starts:
            lo, hi = max(a, 0), min(a + periods, self.BLOCK)
            if lo < hi:
                flags[lo:hi] = True

    def _load(self, k: int) -> int:
        block, i = divmod(k, self.BLOCK)
        if block != self._block:
            p = self.params
            rng = np.random.default_rng([self.seed, 0x7173, block])
            late = rng.random(self.BLOCK) < p.late_command_fraction
            self._late = np.where(
                late, rng.integers(1, p.late_command_max_periods + 1, self.BLOCK), 0
            )
            self._missed = rng.random(self.BLOCK) < p.missed_sample_fraction
            if block == 0:
                self._missed[0] = False
            k0 = block * self.BLOCK
            events = np.random.default_rng([self.seed, 0x5CA1, block])
            self._frozen = np.zeros(self.BLOCK, dtype=np.bool_)
            self._windows(
                events, self._freeze_rate, self._freeze_periods, self._freeze_at, k0, self._frozen
            )
            resumes = np.zeros(self.BLOCK, dtype=np.bool_)  # the sample a freeze ends at
            resumes[1:] = self._frozen[:-1] & ~self._frozen[1:]
            resumes[0] = self._freeze_at >= 0 and self._freeze_at + self._freeze_periods == k0
            self._missed &= ~(self._frozen | resumes)
            burst = np.zeros(self.BLOCK, dtype=np.bool_)
            self._windows(events, self._burst_rate, self._burst_periods, self._burst_at, k0, burst)
            self._late = np.where(
                burst, np.maximum(self._late, p.latency_burst_periods), self._late
            )
            self._block = block
        return i

    def late(self, k: int) -> int:
        """Periods the answer to sample `k` arrives after its time (0: on time)."""
        if not (self.params.late_command_fraction or self.params.bursts) or k < 0:
            return 0
        i = self._load(k)  # (loads the block: index after)
        return int(self._late[i])

    def missed(self, k: int) -> bool:
        """True if sample `k` never reaches the controller."""
        if not self.params.missed_sample_fraction or k < 0:
            return False
        i = self._load(k)
        return bool(self._missed[i])

    def frozen(self, k: int) -> bool:
        """True if sample `k` reaches a frozen controller: it is answered by nothing; the
        first sample after the freeze is answered by the catch-up."""
        if not self.params.freezes or k < 0:
            return False
        i = self._load(k)
        return bool(self._frozen[i])

    def schedule(self, start: int, count: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """`late`, `missed` and `frozen` of samples start .. start + count - 1 as arrays
        ((count,) int64, bool, bool), for compiled code."""
        late = np.zeros(count, dtype=np.int64)
        missed = np.zeros(count, dtype=np.bool_)
        frozen = np.zeros(count, dtype=np.bool_)
        if not self.params.active:
            return late, missed, frozen
        k = start
        while k < start + count:
            i = self._load(k)
            take = min(self.BLOCK - i, start + count - k)
            window = slice(k - start, k - start + take)
            late[window] = self._late[i : i + take]
            missed[window] = self._missed[i : i + take]
            frozen[window] = self._frozen[i : i + take]
            k += take
        return late, missed, frozen
