"""Compiled controller plugins that are wrong (tests/test_plugins.py registers them).

A module of the tests' directory, not written per test: numba's cache index of the
compiled loops names these kernel types, so every test session must be able to import
them (`rollservo_controller.kernels`)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple
import numba
import numpy as np
from rollservo_controller.kernels import register_row
from rollservo_controller.plugins import ControllerPlugin


@dataclass(frozen=True)
class NoParams:
    pass


class NoEstimate(NamedTuple):
    u: np.ndarray
    rejected_measurements: np.ndarray


class Unregistered(NamedTuple):
    u: np.ndarray
    rejected_measurements: np.ndarray
    estimate: np.ndarray


class NanRow(NamedTuple):
    u: np.ndarray
    rejected_measurements: np.ndarray
    estimate: np.ndarray


@register_row(NanRow)
@numba.njit(inline="always")
def nan_row(c, i, y, x_d, applied, use_applied):
    c.u[i] = math.nan


def arrays(n):
    return np.zeros(n), np.zeros(n, dtype=np.int64), np.zeros((n, 0))


NO_ESTIMATE = ControllerPlugin(
    "no_estimate", NoParams, kernel=lambda p, t, plant, x: NoEstimate(*arrays(len(x))[:2])
)
UNREGISTERED = ControllerPlugin(
    "unregistered", NoParams, kernel=lambda p, t, plant, x: Unregistered(*arrays(len(x)))
)
NAN_ROW = ControllerPlugin(
    "nan_row", NoParams, kernel=lambda p, t, plant, x: NanRow(*arrays(len(x)))
)
