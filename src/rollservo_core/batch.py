"""Helpers for arrays with a leading batch dimension."""

from __future__ import annotations

import numpy as np


def as_batch(value: np.ndarray | float, batch: int) -> np.ndarray:
    """`value` as a float array of shape (batch,); scalars are repeated."""
    if isinstance(value, np.ndarray) and value.shape == (batch,) and value.dtype == np.float64:
        return value
    if isinstance(value, (float, int, np.floating, np.integer)):
        return np.full(batch, float(value))  # 4x faster than broadcast_to (per sample)
    return np.broadcast_to(np.asarray(value, dtype=float), (batch,))
