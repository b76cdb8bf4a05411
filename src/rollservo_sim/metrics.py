"""Tracking metrics of one `TimeSeries`, the same for offline runs and recorded bags.

The tracking error is e = x - x_d: true position minus the raw (un-smoothed) reference.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from rollservo_core.timeseries import TimeSeries

SETTLE_BAND = 0.02
"""Settling band for steps, as a fraction of the step height."""
RECOVERY_BAND_M = 5e-6
"""After a load step, the position counts as recovered once ``|e|`` stays below this, m."""


CONSTANT_REFERENCE_SCALE_M = 1.0e-3
"""What an error is judged against when the reference has no amplitude (constant), m."""


def error_scale_m(amplitude_m: float) -> float:
    """The amplitude an error is judged against, m: `amplitude_m`, or
    `CONSTANT_REFERENCE_SCALE_M` for a constant reference (0)."""
    return amplitude_m or CONSTANT_REFERENCE_SCALE_M


SUM_BLOCK = 16384
"""Sums (rms, total variation) add the samples of each block of this many sample indices
(k // SUM_BLOCK) with numpy and the blocks' sums with `math.fsum`: the result is the same
however a run is handed to `MetricsAccumulator`, whole or in pieces."""


class _Band:
    """When a signal last left a band for good: the time of the sample after the last one
    outside it (None: never outside; nan: the last sample seen is outside)."""

    def __init__(self) -> None:
        self.back_s: float | None = None

    def add(self, t: np.ndarray, outside: np.ndarray) -> None:
        idx = np.flatnonzero(outside)
        if len(idx):
            self.back_s = math.nan if idx[-1] == len(t) - 1 else float(t[idx[-1] + 1])
        elif len(t) and self.back_s is not None and math.isnan(self.back_s):
            self.back_s = float(t[0])

    def time_after(self, start_s: float) -> float:
        """s from `start_s` until the signal stayed in the band (0 if never outside)."""
        return 0.0 if self.back_s is None else self.back_s - start_s


class _Stat:
    """Count, block-wise sum of squares and largest magnitude of one signal."""

    def __init__(self) -> None:
        self.n = 0
        self.sums: list[float] = []
        self.peak = math.nan

    def add(self, values: np.ndarray) -> None:
        if len(values):
            self.n += len(values)
            self.sums.append(float(np.sum(values * values)))
            top = float(np.max(np.abs(values)))
            self.peak = top if math.isnan(self.peak) else max(self.peak, top)

    @property
    def rms(self) -> float:
        return math.sqrt(math.fsum(self.sums) / self.n) if self.n else math.nan


class MetricsAccumulator:
    """`compute_metrics` of a run handed over in consecutive pieces (`add`, rows in time
    order after every earlier one), in memory that does not grow with the run: what a
    report of an hours-long bag needs. ``result()`` equals `compute_metrics` of the whole.

    A step's target is the reference at its first sample at or after the step time, and
    it starts from the reference before the step (or where the cylinder is at the first
    sample, for a step at it).
    """

    def __init__(self, meta: dict[str, Any], *, settle_time_s: float | None = None) -> None:
        self.meta = meta
        self.settle_s = meta.get("settle_time_s", 2.0) if settle_time_s is None else settle_time_s
        self.period_s = float(meta.get("control_period_s", 0.0))
        self.load_step_s = meta.get("load_step_time_s")
        self.step_s = (
            float(meta.get("step_time_s", 0.0)) if meta.get("reference_kind") == "step" else None
        )
        self._pending: dict[str, np.ndarray] | None = None
        self._block: np.int64 | None = None
        self.first_t: float | None = None
        self.last_t: float | None = None
        self.last_u: float | None = None
        self.error, self.late, self.command = _Stat(), _Stat(), _Stat()
        self.estimate_error, self.disturbance = _Stat(), _Stat()
        self.has_estimate = True
        self.tv_sums: list[float] = []
        self.finite = True
        self.x_d_range = (math.inf, -math.inf)
        self.after_load, self.load_band = _Stat(), _Band()
        self.step_start: float | None = None
        self.step_target: float | None = None
        self.overshoot, self.step_band = -math.inf, _Band()

    def add(self, ts: TimeSeries) -> MetricsAccumulator:
        """Take the next rows of the run; returns self."""
        if not len(ts):
            return self
        cols = {"t": ts.t, "x": ts["x"], "x_d": ts["x_d"], "u": ts["u"]}
        if "z4" in ts and "f" in ts:
            cols.update(z4=ts["z4"], f=ts["f"])
        else:
            self.has_estimate = False
        if self.first_t is None:
            self.first_t = float(ts.t[0])
            if self.step_s is not None:
                self.step_start = float(ts["x_d"][0] if ts.t[0] < self.step_s else ts["x"][0])
        period = self.period_s if self.period_s > 0 else 1.0
        blocks = np.floor_divide(np.rint(ts.t / period).astype(np.int64), SUM_BLOCK)
        cuts = np.flatnonzero(np.diff(blocks)) + 1
        for lo, hi in zip((0, *cuts), (*cuts, len(blocks))):
            part = {k: v[lo:hi] for k, v in cols.items()}
            if self._pending is not None and blocks[lo] == self._block:
                part = {
                    k: np.concatenate((self._pending[k], v))
                    for k, v in part.items()
                    if k in self._pending
                }
            elif self._pending is not None:
                self._take(self._pending)
            self._pending, self._block = part, blocks[lo]
        return self

    def _take(self, rows: dict[str, np.ndarray]) -> None:
        """Fold one whole block of rows into the sums."""
        t, x, x_d, u = rows["t"], rows["x"], rows["x_d"], rows["u"]
        e = x - x_d
        assert self.first_t is not None  # set by `add` before its rows reach a block
        late = t >= self.first_t + self.settle_s
        self.error.add(e)
        self.late.add(e[late])
        self.command.add(u)
        previous = u[:0] if self.last_u is None else np.array([self.last_u])
        self.tv_sums.append(float(np.sum(np.abs(np.diff(np.concatenate((previous, u)))))))
        self.last_u, self.last_t = float(u[-1]), float(t[-1])
        self.finite = self.finite and bool(np.all(np.isfinite(e)) and np.all(np.isfinite(u)))
        self.x_d_range = (
            min(self.x_d_range[0], float(np.min(x_d))),
            max(self.x_d_range[1], float(np.max(x_d))),
        )
        if self.has_estimate and "z4" in rows:
            self.estimate_error.add((rows["z4"] - rows["f"])[late])
            self.disturbance.add(rows["f"][late])
        if self.load_step_s is not None and math.isfinite(self.load_step_s):
            after = t >= self.load_step_s
            self.after_load.add(e[after])
            self.load_band.add(t[after], np.abs(e[after]) > RECOVERY_BAND_M)
        if self.step_s is not None:
            after = t >= self.step_s
            if self.step_target is None and np.any(after):
                self.step_target = float(x_d[after][0])
            if self.step_target is not None:
                assert self.step_start is not None  # set with first_t when step_s is
                height = self.step_target - self.step_start
                xx = x[after]
                if len(xx):
                    self.overshoot = max(
                        self.overshoot, float(np.max((xx - self.step_target) * np.sign(height)))
                    )
                self.step_band.add(
                    t[after], np.abs(xx - self.step_target) > SETTLE_BAND * abs(height)
                )

    def result(self) -> dict[str, Any]:
        """The metrics dict (JSON-ready): errors in m, control total variation in 1/s."""
        if self._pending is not None:
            self._take(self._pending)
            self._pending = None
        meta = self.meta
        duration = 0.0
        if self.first_t is not None:
            assert self.last_t is not None  # rows were added, so a block was taken
            duration = self.last_t - self.first_t + self.period_s
        lo, hi = self.x_d_range
        m: dict[str, Any] = {
            "scenario": meta.get("scenario", ""),
            "controller": meta.get("controller", ""),
            "source": meta.get("source", ""),
            "samples": self.error.n,
            "duration_s": duration,
            "settle_time_after_s": float(self.settle_s),
            "amplitude_m": float(meta.get("amplitude_m", (hi - lo) / 2)),
            "max_abs_error_m": self.error.peak,
            "rms_error_m": self.error.rms,
            "max_abs_error_after_settle_m": self.late.peak,
            "rms_error_after_settle_m": self.late.rms,
            "control_tv_per_s": math.fsum(self.tv_sums) / duration if duration else math.nan,
            "max_abs_command": self.command.peak,
            "finite": self.finite,
        }
        amp = m["amplitude_m"]
        m["max_abs_error_after_settle_pct"] = (
            100.0 * m["max_abs_error_after_settle_m"] / amp if amp else math.nan
        )
        if self.has_estimate and self.first_t is not None:
            m["disturbance_estimate_rms_error"] = self.estimate_error.rms
            m["disturbance_rms"] = self.disturbance.rms
        load = self.load_step_s
        if (
            load is not None
            and math.isfinite(load)
            and self.first_t is not None
            and self.first_t <= load <= self.last_t
        ):
            m["max_abs_error_after_load_step_m"] = self.after_load.peak
            m["load_recovery_time_s"] = self.load_band.time_after(load)
        if self.step_s is not None:
            height = 0.0
            if self.step_target is not None:
                assert self.step_start is not None  # set with first_t when step_s is
                height = self.step_target - self.step_start
            settled = height != 0.0
            m["settle_time_s"] = self.step_band.time_after(self.step_s) if settled else math.nan
            m["overshoot"] = max(0.0, self.overshoot) / abs(height) if settled else math.nan
        return m


def compute_metrics(ts: TimeSeries, *, settle_time_s: float | None = None) -> dict[str, Any]:
    """Metrics dict (JSON-ready) of a whole run: errors in m, control total variation in
    1/s (`MetricsAccumulator` given the run in one piece)."""
    return MetricsAccumulator(ts.meta, settle_time_s=settle_time_s).add(ts).result()


def write_metrics_json(metrics: dict[str, Any] | list[dict[str, Any]], path: str | Path) -> None:
    """Write metrics as JSON (nan written as null)."""

    def clean(obj: Any) -> Any:
        if isinstance(obj, float) and not math.isfinite(obj):
            return None
        if isinstance(obj, dict):
            return {k: clean(v) for k, v in obj.items()}
        if isinstance(obj, list):
            return [clean(v) for v in obj]
        return obj

    Path(path).write_text(json.dumps(clean(metrics), indent=2) + "\n", encoding="utf-8")


TABLE_COLUMNS = (
    ("controller", "controller", "{}"),
    ("max_abs_error_after_settle_m", "max abs e after settle [um]", "{:.3g}"),
    ("max_abs_error_after_settle_pct", "[% of amp.]", "{:.3g}"),
    ("rms_error_after_settle_m", "rms e after settle [um]", "{:.3g}"),
    ("control_tv_per_s", "control TV [1/s]", "{:.3g}"),
    ("settle_time_s", "settle [s]", "{:.3g}"),
    ("max_abs_error_after_load_step_m", "load-step dip [um]", "{:.3g}"),
    ("load_recovery_time_s", "recovery [s]", "{:.3g}"),
    ("overshoot", "overshoot [%]", "{:.3g}"),
)


def format_table(rows: list[dict[str, Any]], *, markdown: bool = False) -> str:
    """Metrics rows as a text (or markdown) table; errors shown in micrometres."""
    keys = [c for c in TABLE_COLUMNS if any(c[0] in r for r in rows)]
    if len({r.get("scenario") for r in rows}) > 1:
        keys = [("scenario", "scenario", "{}")] + keys

    def cell(row: dict[str, Any], key: str, fmt: str) -> str:
        value = row.get(key)
        if value is None or (isinstance(value, float) and not math.isfinite(value)):
            return "-"
        if key.endswith("_m"):
            value = value * 1e6
        elif key == "overshoot":
            value = value * 100.0
        return fmt.format(value)

    table = [[label for _, label, _ in keys]]
    table += [[cell(r, k, f) for k, _, f in keys] for r in rows]
    if markdown:
        lines = ["| " + " | ".join(table[0]) + " |", "|" + "---|" * len(keys)]
        lines += ["| " + " | ".join(r) + " |" for r in table[1:]]
        return "\n".join(lines)
    widths = [max(len(r[i]) for r in table) for i in range(len(keys))]
    return "\n".join("  ".join(c.rjust(w) for c, w in zip(r, widths)) for r in table)
