"""Closed-loop frequency responses measured from a run: H1 estimates with coherence.

A run of a scenario with multisine excitation (``config/scenarios/identification.yaml``:
the reference on some lines, the load force on others, each line a whole number of cycles
in `SEGMENT_S`) gives, at each excited line, x / x_d and u / x_d at the reference's lines
and x / F at the load's. The estimator is Welch's H1 = P_io / P_ii over the run's whole
segments after the settle time (rectangular window: a periodic excitation has no leakage
in it), with the coherence ``|P_io|^2 / (P_ii P_oo)``; the same samples come from an offline
run, a lockstep run or a real-time rig's bag (`rollservo_msgs_util.bag`).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import signal

from rollservo_core.timeseries import TimeSeries
from rollservo_plant.loading import LoadSchedule, external_force
from rollservo_sim.linear import LinearLoop, LoopResponse, linearise
from rollservo_sim.scenario import Scenario

SEGMENT_S = 1.0
"""Welch segment, s: every excitation line completes whole cycles in it."""


class ExcitationError(ValueError):
    """The run cannot give a frequency response (too short, not excited, not finite)."""


@dataclass(frozen=True)
class MeasuredPath:
    """One measured response at its input's lines."""

    frequency_hz: np.ndarray
    response: np.ndarray
    """Complex H1 estimate (output unit per input unit)."""
    coherence: np.ndarray


@dataclass(frozen=True)
class MeasuredResponse:
    """What a run measured: x / x_d and u / x_d at the reference's lines, x / F_L at the
    load's (each None where the scenario does not excite that input)."""

    reference_to_position: MeasuredPath | None
    reference_to_command: MeasuredPath | None
    force_to_position: MeasuredPath | None
    segments: int


def load_force(scenario: Scenario, t: np.ndarray) -> np.ndarray:
    """F(t) of `scenario`'s load schedule (before any step, with every harmonic), N."""
    schedule = LoadSchedule(scenario.load, [scenario.plant.spring_stiffness_n_per_m])
    harmonics = schedule.harmonics()
    return np.array([external_force(tk, schedule.load_force(tk), *harmonics)[0] for tk in t])


def _h1(inp: np.ndarray, out: np.ndarray, fs: float, n: int) -> tuple:
    """Frequencies, H1 = P_io / P_ii and coherence of `out` against `inp`, Welch segments
    of `n` samples without overlap or window."""
    f, pii = signal.welch(inp, fs=fs, window="boxcar", nperseg=n, noverlap=0)
    _, pio = signal.csd(inp, out, fs=fs, window="boxcar", nperseg=n, noverlap=0)
    _, poo = signal.welch(out, fs=fs, window="boxcar", nperseg=n, noverlap=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return f, pio / pii, np.abs(pio) ** 2 / (pii * poo)


def _path(inp, out, lines, fs, n) -> MeasuredPath:
    f, h, coh = _h1(inp, out, fs, n)
    idx = np.rint(np.asarray(lines) * n / fs).astype(int)
    return MeasuredPath(f[idx], h[idx], coh[idx])


def measure(
    ts: TimeSeries, scenario: Scenario, *, segment_s: float = SEGMENT_S
) -> MeasuredResponse:
    """H1 estimates of `ts` (a run of `scenario`) over whole segments after the settle time.

    Raises `ExcitationError` naming what is missing: no excitation lines in the scenario,
    fewer than two segments of samples, non-finite samples."""
    ref_lines = (
        tuple(scenario.reference.line_frequencies_hz)
        if (scenario.reference.kind == "multisine")
        else ()
    )
    load_lines = tuple(scenario.load.line_frequencies_hz)
    if not ref_lines and not load_lines:
        raise ExcitationError(
            f"scenario {scenario.name!r} excites nothing: give reference.kind multisine with "
            "line_frequencies_hz, or load.line_frequencies_hz (see identification.yaml)"
        )
    period = float(ts.meta.get("control_period_s", scenario.run.control_period_s))
    fs, n = 1.0 / period, int(round(segment_s / period))
    for f in ref_lines + load_lines:
        if abs(f * segment_s - round(f * segment_s)) > 1e-9 or f >= 0.5 * fs:
            raise ExcitationError(
                f"line {f} Hz is not a whole number of cycles in {segment_s} s below the "
                f"Nyquist frequency {0.5 * fs} Hz"
            )
    keep = ts.t >= float(scenario.run.settle_time_s) - 0.5 * period
    segments = int(np.count_nonzero(keep)) // n
    if segments < 2:
        raise ExcitationError(
            f"{np.count_nonzero(keep)} samples after the settle time "
            f"{scenario.run.settle_time_s} s: need at least 2 segments of {n}"
        )
    take = np.flatnonzero(keep)[: segments * n]
    t = ts.t[take]
    x, u = ts["x"][take], ts["u"][take]
    for name, values in (("x", x), ("u", u), ("x_d", ts["x_d"][take])):
        if not np.all(np.isfinite(values)):
            raise ExcitationError(f"column {name!r} has non-finite samples")
    ref = rtc = frc = None
    if ref_lines:
        x_d = ts["x_d"][take]
        ref = _path(x_d, x, ref_lines, fs, n)
        rtc = _path(x_d, u, ref_lines, fs, n)
    if load_lines:
        frc = _path(load_force(scenario, t), x, load_lines, fs, n)
    return MeasuredResponse(ref, rtc, frc, segments)


@dataclass(frozen=True)
class Agreement:
    """Prediction against measurement on one path, where the coherence is high enough."""

    path: str
    lines: int
    """Lines compared (coherence at least `min_coherence`, at most `max_frequency_hz`)."""
    max_gain_error_db: float
    max_phase_error_deg: float
    worst_frequency_hz: float


def compare(
    measured: MeasuredResponse,
    predicted_at,
    *,
    min_coherence: float = 0.9,
    max_frequency_hz: float = 200.0,
) -> list[Agreement]:
    """Gain (dB) and phase (deg) errors of the prediction on every measured path;
    `predicted_at(frequency_hz) -> LoopResponse` (`LinearLoop.response`)."""
    out = []
    for name in ("reference_to_position", "reference_to_command", "force_to_position"):
        path: MeasuredPath | None = getattr(measured, name)
        if path is None:
            continue
        ok = (path.coherence >= min_coherence) & (path.frequency_hz <= max_frequency_hz)
        if not np.any(ok):
            out.append(Agreement(name, 0, math.nan, math.nan, math.nan))
            continue
        f = path.frequency_hz[ok]
        predicted: LoopResponse = predicted_at(f)
        ratio = path.response[ok] / getattr(predicted, name)
        gain = 20.0 * np.log10(np.abs(ratio))
        phase = np.degrees(np.angle(ratio))
        worst = int(np.argmax(np.maximum(np.abs(gain), np.abs(phase) / 5.0)))
        out.append(
            Agreement(
                name,
                int(ok.sum()),
                float(np.max(np.abs(gain))),
                float(np.max(np.abs(phase))),
                float(f[worst]),
            )
        )
    return out


@dataclass(frozen=True)
class FrequencyCheck:
    """A run's measured responses against the linearised loop's prediction."""

    measured: MeasuredResponse
    loop: LinearLoop
    agreements: list[Agreement]
    min_coherence: float

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready: every measured line with its prediction, and the agreement."""
        paths = {}
        for name in ("reference_to_position", "reference_to_command", "force_to_position"):
            m: MeasuredPath | None = getattr(self.measured, name)
            if m is None:
                continue
            p = getattr(self.loop.response(m.frequency_hz), name)
            paths[name] = {
                "frequency_hz": m.frequency_hz.tolist(),
                "measured_gain_db": (20.0 * np.log10(np.abs(m.response))).tolist(),
                "measured_phase_deg": np.degrees(np.angle(m.response)).tolist(),
                "coherence": m.coherence.tolist(),
                "predicted_gain_db": (20.0 * np.log10(np.abs(p))).tolist(),
                "predicted_phase_deg": np.degrees(np.angle(p)).tolist(),
            }
        return {
            "scenario": self.loop.scenario,
            "controller": self.loop.controller_name,
            "segments": self.measured.segments,
            "min_coherence": self.min_coherence,
            "notes": list(self.loop.notes),
            "agreement": [dataclasses.asdict(a) for a in self.agreements],
            "paths": paths,
        }


def check(
    ts: TimeSeries,
    scenario: Scenario,
    controller: str,
    *,
    min_coherence: float = 0.9,
    max_frequency_hz: float = 200.0,
) -> FrequencyCheck:
    """Measure `ts` (`measure`), linearise `scenario` with `controller` and compare."""
    measured = measure(ts, scenario)
    loop = linearise(scenario, controller)
    agreements = compare(
        measured, loop.response, min_coherence=min_coherence, max_frequency_hz=max_frequency_hz
    )
    return FrequencyCheck(measured, loop, agreements, min_coherence)


def agreement_lines(result: FrequencyCheck) -> list[str]:
    """The comparison as text, a line per path."""
    lines = [
        f"{result.loop.scenario} / {result.loop.controller_name}: {result.measured.segments} "
        f"segments of {SEGMENT_S:g} s; lines with coherence >= {result.min_coherence:g}"
    ]
    for a in result.agreements:
        if a.lines:
            lines.append(
                f"  {a.path:<22} {a.lines:>3} lines  max |gain error| {a.max_gain_error_db:.2f} dB"
                f"  max |phase error| {a.max_phase_error_deg:.1f} deg"
                f"  (worst at {a.worst_frequency_hz:g} Hz)"
            )
        else:
            lines.append(f"  {a.path:<22}   0 lines with enough coherence")
    lines += [f"  note: {n}" for n in result.loop.notes]
    return lines
