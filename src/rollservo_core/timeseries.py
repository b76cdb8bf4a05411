"""One result shape for every source: a time axis and named columns of equal length."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

COLUMNS = {
    "x_d": "raw reference position, m",
    "x": "true cylinder position, m",
    "y": "measured position, m",
    "u": "valve command, 1",
    "u_applied": "valve command the plant applied over [t_(k-1), t_k], 1",
    "r1": "TD position, m",
    "r2": "TD velocity, m/s",
    "r3": "TD acceleration, m/s^2",
    "r4": "TD jerk, m/s^3",
    "z1": "ESO position, m",
    "z2": "ESO velocity, m/s",
    "z3": "ESO acceleration, m/s^2",
    "z4": "ESO total disturbance, m/s^3",
    "f": "true total disturbance in the ESO's sense, m/s^3",
    "p_l": "load pressure, Pa",
}


@dataclass
class TimeSeries:
    """Samples on one time axis ``t`` (s). Columns are 1-D arrays as long as ``t``.

    ``meta`` carries what produced it (scenario, controller, settle time, step time, ...).
    """

    t: np.ndarray
    columns: dict[str, np.ndarray]
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name, values in self.columns.items():
            if len(values) != len(self.t):
                raise ValueError(f"column {name!r} has {len(values)} samples, t has {len(self.t)}")

    def __getitem__(self, name: str) -> np.ndarray:
        return self.columns[name]

    def __contains__(self, name: str) -> bool:
        return name in self.columns

    def __len__(self) -> int:
        return len(self.t)

    @classmethod
    def from_mapping(
        cls,
        t: np.ndarray,
        columns: Mapping[str, np.ndarray],
        meta: Mapping[str, Any] | None = None,
    ) -> TimeSeries:
        return cls(
            np.asarray(t, float),
            {k: np.asarray(v, float) for k, v in columns.items()},
            dict(meta or {}),
        )
