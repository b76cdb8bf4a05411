"""Position transducer: seeded Gaussian noise and optional quantisation."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rollservo_core.params import spec


@dataclass(frozen=True)
class SensorParams:
    """Position measurement y = q(x + n), n ~ N(0, noise_std_m^2), q = rounding to a step."""

    noise_std_m: float = spec(0.0, "m", low=0.0)
    quantisation_m: float = spec(0.0, "m", low=0.0, doc="0 disables quantisation")


class PositionSensor:
    """Measures a batch of true positions. The same seed gives bit-identical samples."""

    def __init__(self, params: SensorParams, seed: int) -> None:
        self.params = params
        self.seed = seed
        self.reset()

    def reset(self) -> None:
        """Restart the noise sequence from the seed."""
        self._rng = np.random.default_rng(self.seed)

    def measure(self, position_m: np.ndarray) -> np.ndarray:
        """Measured positions, m."""
        y = np.array(position_m, dtype=float)
        if self.params.noise_std_m > 0.0:
            y += self._rng.normal(0.0, self.params.noise_std_m, size=y.shape)
        q = self.params.quantisation_m
        if q > 0.0:
            y = np.round(y / q) * q
        return y
