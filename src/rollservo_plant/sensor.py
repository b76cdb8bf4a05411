"""Position transducer: seeded Gaussian noise and optional quantisation."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from rollservo_core.params import spec


@dataclass(frozen=True)
class SensorParams:
    """Position measurement y(k) = q(x(k - delay) + n), n ~ N(0, noise_std_m^2), q rounding."""

    noise_std_m: float = spec(0.0, "m", low=0.0)
    quantisation_m: float = spec(0.0, "m", low=0.0, doc="0 disables quantisation")
    delay_samples: int = spec(
        0, "1", low=0, high=100, doc="transport delay of the transducer in control periods"
    )

    @property
    def error_std_m(self) -> float:
        """Standard deviation of y - x(k - delay), m: the noise and the rounding error of
        the quantiser (uniform, q / sqrt(12)), independent of each other."""
        return math.hypot(self.noise_std_m, self.quantisation_m / math.sqrt(12.0))


@numba.njit(cache=True)
def sense_row(x, noise, quantisation, delayed, k, i):
    """Measurement k of rig `i` from its true position `x` (m): x + `noise`, rounded to
    `quantisation` (0: none), delayed by ``delayed.shape[0]`` samples through the ring
    `delayed` (D, N) (sample 0 fills it: the cylinder was at rest there before)."""
    y = x + noise
    if quantisation > 0.0:
        y = np.rint(y / quantisation) * quantisation
    depth = delayed.shape[0]
    if depth:
        if k == 0:
            delayed[:, i] = y
        slot = k % depth
        y, delayed[slot, i] = delayed[slot, i], y
    return y


@numba.njit(cache=True)
def _sense_batch(x, noise, quantisation, delayed, k, out):
    for i in range(x.shape[0]):
        out[i] = sense_row(x[i], noise[i], quantisation, delayed, k, i)


class PositionSensor:
    """Measures a batch of true positions (`sense_row`). The same seed gives bit-identical
    samples."""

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
        self.k = 0
        self._delayed = np.empty((self.params.delay_samples, 0))

    def noise(self, samples: int, batch: int) -> np.ndarray:
        """The noise of the next `samples` measurements, (samples, batch), m (zeros without
        noise); `measure` takes its noise from here, so both see one stream."""
        if self.params.noise_std_m <= 0.0:
            return np.zeros((samples, batch))
        parts = []
        while samples > 0:
            if self._next >= len(self._noise) or self._noise.shape[1] != batch:
                self._noise = self._rng.normal(
                    0.0, self.params.noise_std_m, size=(self._BLOCK, batch)
                )
                self._next = 0
            take = min(samples, len(self._noise) - self._next)
            parts.append(self._noise[self._next : self._next + take])
            self._next += take
            samples -= take
        return parts[0] if len(parts) == 1 else np.concatenate(parts)

    def delay_ring(self, batch: int) -> np.ndarray:
        """The transducer's delay ring (D, batch) that `sense_row` reads and writes."""
        if self._delayed.shape[1] != batch:
            self._delayed = np.zeros((self.params.delay_samples, batch))
        return self._delayed

    def measure(self, position_m: np.ndarray) -> np.ndarray:
        """Measured positions, m."""
        x = np.asarray(position_m, dtype=float)
        batch = x.shape[0]
        y = np.empty(batch)
        _sense_batch(
            x,
            self.noise(1, batch)[0],
            self.params.quantisation_m,
            self.delay_ring(batch),
            self.k,
            y,
        )
        self.k += 1
        return y
