"""Loop timing statistics and /diagnostics messages of the rig nodes."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

# numpy's percentile machinery takes ~10 ms on its first call: pay that at import, not in
# the first diagnostics of a running loop
np.percentile(np.stack((np.zeros(2), np.ones(2))), (50, 99), axis=1)

OK = DiagnosticStatus.OK
WARN = DiagnosticStatus.WARN
ERROR = DiagnosticStatus.ERROR


class LoopStats:
    """Periods of a loop (wall clock, ns) over the current diagnostics window.

    ``tick(now_ns)`` once per loop iteration; ``window()`` returns the statistics of the
    ticks since the previous ``window()`` call and starts a new window. With
    ``keep_all=True`` every period is also kept for a dump (benchmarks).
    """

    def __init__(
        self, nominal_period_s: float, *, capacity: int = 8192, keep_all: bool = False
    ) -> None:
        self.nominal_ns = int(round(nominal_period_s * 1e9))
        self._buf = np.zeros(capacity, dtype=np.int64)
        self._n = 0
        self._last_ns: int | None = None
        self._window_start_ns: int | None = None
        self.total_ticks = 0
        self._all: list[np.ndarray] | None = [] if keep_all else None

    def tick(self, now_ns: int) -> None:
        if self._last_ns is not None and self._n < len(self._buf):
            self._buf[self._n] = now_ns - self._last_ns
            self._n += 1
        if self._window_start_ns is None:
            self._window_start_ns = now_ns
        self._last_ns = now_ns
        self.total_ticks += 1

    def window(self, now_ns: int) -> dict[str, float]:
        periods = self._buf[: self._n].copy()
        span = (now_ns - self._window_start_ns) * 1e-9 if self._window_start_ns else 0.0
        self._n = 0
        self._window_start_ns = self._last_ns
        if self._all is not None and len(periods):
            self._all.append(periods)
        if not len(periods):
            return {"rate_hz": 0.0, "ticks": 0}
        us = periods * 1e-3
        dev = np.abs(periods - self.nominal_ns) * 1e-3
        # one percentile call per array: built in the plant's slack after a tick, where
        # every 100 us counts
        (p50, p99), (j50, j99) = np.percentile(np.stack((us, dev)), (50, 99), axis=1).T
        return {
            "rate_hz": len(periods) / span if span > 0 else 0.0,
            "ticks": int(len(periods)),
            "period_p50_us": float(p50),
            "period_p99_us": float(p99),
            "period_max_us": float(us.max()),
            "jitter_p50_us": float(j50),
            "jitter_p99_us": float(j99),
            "jitter_max_us": float(dev.max()),
        }

    def all_periods_ns(self) -> np.ndarray:
        """Every period seen so far (``keep_all=True`` only), ns."""
        parts = list(self._all or []) + [self._buf[: self._n].copy()]
        return np.concatenate(parts) if parts else np.zeros(0, dtype=np.int64)


class Samples:
    """A window of scalar samples (latencies, ages) with percentile summaries."""

    def __init__(self, capacity: int = 8192, *, keep_all: bool = False) -> None:
        self._buf = np.zeros(capacity)
        self._n = 0
        self._all: list[np.ndarray] | None = [] if keep_all else None

    def add(self, value: float) -> None:
        if self._n < len(self._buf):
            self._buf[self._n] = value
            self._n += 1

    def window(self, prefix: str, scale: float = 1.0) -> dict[str, float]:
        values = self._buf[: self._n].copy()
        self._n = 0
        if self._all is not None and len(values):
            self._all.append(values)
        if not len(values):
            return {}
        p50, p99 = np.percentile(values, (50, 99)) * scale
        return {
            f"{prefix}_p50": float(p50),
            f"{prefix}_p99": float(p99),
            f"{prefix}_max": float(values.max() * scale),
        }

    def all_values(self) -> np.ndarray:
        parts = list(self._all or []) + [self._buf[: self._n].copy()]
        return np.concatenate(parts) if parts else np.zeros(0)


def _fmt(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value)


def status(
    name: str, hardware_id: str, level: int, message: str, values: Mapping[str, Any]
) -> DiagnosticStatus:
    """One DiagnosticStatus; `values` become KeyValue pairs (floats with 6 digits)."""
    st = DiagnosticStatus()
    st.level = level
    st.name = name
    st.message = message
    st.hardware_id = hardware_id
    st.values = [KeyValue(key=k, value=_fmt(v)) for k, v in values.items()]
    return st


def array(stamp, statuses: list[DiagnosticStatus]) -> DiagnosticArray:
    msg = DiagnosticArray()
    msg.header.stamp = stamp
    msg.status = statuses
    return msg


def status_values(st: DiagnosticStatus) -> dict[str, str]:
    """{key: value} of a received DiagnosticStatus."""
    return {kv.key: kv.value for kv in st.values}


def value_number(values: Mapping[str, Any], key: str) -> float:
    """A /diagnostics value (`status_values`) as a float; nan if absent or not a number."""
    try:
        return float(values.get(key, "nan"))
    except (TypeError, ValueError):
        return math.nan


def counter(values: Mapping[str, Any], key: str) -> int | None:
    """A node's /diagnostics counter as an int; None if it does not report it."""
    value = value_number(values, key)
    return int(value) if math.isfinite(value) else None
