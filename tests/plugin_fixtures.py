"""Controller plugins that misbehave, for tests/test_plugins.py and test_plugin_rig.py to
register (`plugin_helpers.register_fixtures`).

A module of the tests' directory, not written per test: numba's cache index of the
compiled loops names the kernel types here, so every test session must be able to
import them (`rollservo_controller.kernels`)."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import NamedTuple
import numba
import numpy as np
from rollservo_controller.kernels import register_row
from rollservo_controller.plugins import ControllerPlugin


@dataclass(frozen=True)
class NoParams:
    pass


class Law:
    def __init__(self, params, period_s, plant):
        pass

    def reset(self, position_m):
        pass


class Raises(Law):
    def step(self, sample):
        raise ZeroDivisionError("a bug in the law")


class Nan(Law):
    def step(self, sample):
        return math.nan


class TooBig(Law):
    def step(self, sample):
        return 1.5


STEPS = [0]  # every law of the process: a resync builds new ones


class RaisesLater(Law):
    def step(self, sample):
        STEPS[0] += 1
        if STEPS[0] > 1500:  # well into the run, after the warm-up's steps
            raise RuntimeError("the law broke")
        return 0.0


class Slow(Law):
    def step(self, sample):
        STEPS[0] += 1
        if STEPS[0] > 1000:
            time.sleep(0.005)
        return 0.0


RAISES = ControllerPlugin("raises", NoParams, Raises)
NAN = ControllerPlugin("nan", NoParams, Nan)
TOO_BIG = ControllerPlugin("too_big", NoParams, TooBig)
CLASH = ControllerPlugin("pid_ff", NoParams, TooBig)
NEITHER = ControllerPlugin("neither", NoParams)
RAISES_LATER = ControllerPlugin("raises_later", NoParams, RaisesLater)
SLOW = ControllerPlugin("slow", NoParams, Slow)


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


class AllocatingRow(NamedTuple):
    u: np.ndarray
    rejected_measurements: np.ndarray
    estimate: np.ndarray


@register_row(AllocatingRow)
@numba.njit(inline="always")
def allocating_row(c, i, y, x_d, applied, use_applied):
    work = np.zeros(2)  # a row may not allocate: the compiled loop has no reference counts
    c.u[i] = work[0]


def arrays(n):
    return np.zeros(n), np.zeros(n, dtype=np.int64), np.zeros((n, 0))


NO_ESTIMATE = ControllerPlugin(
    "no_estimate", NoParams, kernel=lambda p, t, plant, x: NoEstimate(*arrays(len(x))[:2])
)
UNREGISTERED = ControllerPlugin(
    "unregistered", NoParams, kernel=lambda p, t, plant, x: Unregistered(*arrays(len(x)))
)
ALLOCATING_ROW = ControllerPlugin(
    "allocating_row", NoParams, kernel=lambda p, t, plant, x: AllocatingRow(*arrays(len(x)))
)
NAN_ROW = ControllerPlugin(
    "nan_row", NoParams, kernel=lambda p, t, plant, x: NanRow(*arrays(len(x)))
)
