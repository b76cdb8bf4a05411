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
"""After a load step, the position counts as recovered once |e| stays below this, m."""


def _rms(values: np.ndarray) -> float:
    return float(np.sqrt(np.mean(values**2))) if len(values) else math.nan


def _max_abs(values: np.ndarray) -> float:
    return float(np.max(np.abs(values))) if len(values) else math.nan


def step_response(t: np.ndarray, x: np.ndarray, step_time_s: float, start_m: float,
                  height_m: float) -> tuple[float, float]:
    """Settle time (s after the step, 2 % band, nan if never) and overshoot (fraction)."""
    after = t >= step_time_s
    tt, xx = t[after], x[after]
    if not len(tt) or height_m == 0.0:
        return math.nan, math.nan
    target = start_m + height_m
    outside = np.flatnonzero(np.abs(xx - target) > SETTLE_BAND * abs(height_m))
    if len(outside) == 0:
        settle = 0.0
    elif outside[-1] == len(xx) - 1:
        settle = math.nan
    else:
        settle = float(tt[outside[-1] + 1] - step_time_s)
    overshoot = max(0.0, float(np.max((xx - target) * np.sign(height_m))) / abs(height_m))
    return settle, overshoot


def _recovery_time(t: np.ndarray, e: np.ndarray, start_s: float) -> float:
    """Time from `start_s` until |e| stays within `RECOVERY_BAND_M` (nan if never)."""
    outside = np.flatnonzero(np.abs(e) > RECOVERY_BAND_M)
    if len(outside) == 0:
        return 0.0
    if outside[-1] == len(e) - 1:
        return math.nan
    return float(t[outside[-1] + 1] - start_s)


def compute_metrics(ts: TimeSeries, *, settle_time_s: float | None = None) -> dict[str, Any]:
    """Metrics dict (JSON-ready): errors in m, control total variation in 1/s."""
    meta = ts.meta
    settle = meta.get("settle_time_s", 2.0) if settle_time_s is None else settle_time_s
    t = ts.t
    e = ts["x"] - ts["x_d"]
    late = t >= t[0] + settle
    duration = float(t[-1] - t[0]) + float(meta.get("control_period_s", 0.0)) if len(t) else 0.0
    u = ts["u"]
    finite = bool(np.all(np.isfinite(e)) and np.all(np.isfinite(u)))
    m: dict[str, Any] = {
        "scenario": meta.get("scenario", ""),
        "controller": meta.get("controller", ""),
        "source": meta.get("source", ""),
        "samples": int(len(t)),
        "duration_s": duration,
        "settle_time_after_s": float(settle),
        "amplitude_m": float(meta.get("amplitude_m", (np.max(ts["x_d"]) - np.min(ts["x_d"])) / 2)),
        "max_abs_error_m": _max_abs(e),
        "rms_error_m": _rms(e),
        "max_abs_error_after_settle_m": _max_abs(e[late]),
        "rms_error_after_settle_m": _rms(e[late]),
        "control_tv_per_s": float(np.sum(np.abs(np.diff(u))) / duration) if duration else math.nan,
        "max_abs_command": _max_abs(u),
        "finite": finite,
    }
    amp = m["amplitude_m"]
    m["max_abs_error_after_settle_pct"] = 100.0 * m["max_abs_error_after_settle_m"] / amp \
        if amp else math.nan
    if "z4" in ts and "f" in ts:
        m["disturbance_estimate_rms_error"] = _rms((ts["z4"] - ts["f"])[late])
        m["disturbance_rms"] = _rms(ts["f"][late])
    load_step = meta.get("load_step_time_s")
    if load_step is not None and math.isfinite(load_step) and t[0] <= load_step <= t[-1]:
        after = t >= load_step
        m["max_abs_error_after_load_step_m"] = _max_abs(e[after])
        m["load_recovery_time_s"] = _recovery_time(t[after], e[after], load_step)
    if meta.get("reference_kind") == "step":
        step_time = float(meta.get("step_time_s", 0.0))
        before = t < step_time
        # where the step starts: the reference before it, or (a step at the first sample)
        # where the cylinder rests then; its height is signed
        start = float(ts["x_d"][before][0] if np.any(before) else ts["x"][0])
        settle_s, overshoot = step_response(t, ts["x"], step_time, start,
                                            float(ts["x_d"][-1]) - start)
        m["settle_time_s"] = settle_s
        m["overshoot"] = overshoot
    return m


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
