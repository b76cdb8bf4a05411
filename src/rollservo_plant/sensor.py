"""Position transducer: seeded Gaussian noise and optional quantisation."""

from __future__ import annotations

import math

from collections import deque
from dataclasses import dataclass

import numpy as np

from rollservo_core.params import spec


@dataclass(frozen=True)
class SensorParams:
    """Position measurement y(k) = q(x(k - delay) + n), n ~ N(0, noise_std_m^2), q rounding."""

    noise_std_m: float = spec(0.0, "m", low=0.0)
    quantisation_m: float = spec(0.0, "m", low=0.0, doc="0 disables quantisation")
    delay_samples: int = spec(0, "1", low=0, high=100,
                              doc="transport delay of the transducer in control periods")

    @property
    def error_std_m(self) -> float:
        """Standard deviation of y - x(k - delay), m: the noise and the rounding error of
        the quantiser (uniform, q / sqrt(12)), independent of each other."""
        return math.hypot(self.noise_std_m, self.quantisation_m / math.sqrt(12.0))


class PositionSensor:
    """Measures a batch of true positions. The same seed gives bit-identical samples."""

    def __init__(self, params: SensorParams, seed: int) -> None:
        self.params = params
        self.seed = seed
        self.reset()

    _BLOCK = 1024
    """Noise samples are drawn this many periods at a time (same stream, less overhead)."""

    def reset(self) -> None:
        """Restart the noise sequence from the seed."""
        self._rng = np.random.default_rng(self.seed)
        self._noise = np.empty((0, 0))
        self._next = 0
        self._delayed: deque[np.ndarray] = deque()

    def measure(self, position_m: np.ndarray) -> np.ndarray:
        """Measured positions, m."""
        y = np.array(position_m, dtype=float)
        if self.params.noise_std_m > 0.0:
            if self._next >= len(self._noise) or self._noise.shape[1:] != y.shape:
                self._noise = self._rng.normal(0.0, self.params.noise_std_m,
                                               size=(self._BLOCK, *y.shape))
                self._next = 0
            y += self._noise[self._next]
            self._next += 1
        q = self.params.quantisation_m
        if q > 0.0:
            y = np.round(y / q) * q
        delay = self.params.delay_samples
        if delay:
            if not self._delayed:  # start as if the cylinder had been at rest there
                self._delayed.extend(y.copy() for _ in range(delay))
            self._delayed.append(y)
            y = self._delayed.popleft()
        return y
