"""The cylinder's physical parameters (eq. 1–4) fitted to a run with multisine excitation.

The data: time, the valve command the plant applied, the measured position, and where
measured the load pressure (a bag of the rig, `series_data`, or a CSV file, `read_csv`);
the load force is the scenario's schedule. The excitation lines are the scenario's
(``config/scenarios/identification.yaml``): each is a whole number of cycles in a 1 s
segment, so averaging the segments' DFT at the lines removes what is not periodic (the
sensor noise, and what the controller feeds back of it); closed-loop data then need no
special treatment.

The model is the project's own plant, nonlinear: `ServoCylinder` driven open loop by the
recorded commands and the scenario's load from rest at the first sample, its position
delayed by the transducer's delay, averaged at the lines the same way (each segment
detrended first: an integrating plant drifts). A linear model at the operating point is
not enough here: unloaded, the valve's flow-pressure gain grows with the spool's opening
(eq. 1), and the excitation's opening damps the pressure as a leakage a thousand times
C_t would. `scipy.optimize.least_squares` fits the log of the parameters to the averaged
lines, each residual divided by its standard error (the segments' scatter); the 95 %
interval of each parameter comes from the Jacobian at the optimum. What the signals tell
apart:

* the command path gives the flow gain C_d w x_v,max sqrt(p_s / rho) / A_p;
* the force path gives the oil column's stiffness 4 beta_e A_p^2 / V at low frequency and
  the mass m above it; the damping B_p shapes the phase towards the hydraulic resonance;
* the leakage C_t acts on the pressure over V / (4 beta_e C_t) ~ 2700 s, and the valve's
  flow-pressure gain is larger by orders: no line of a 1 s period sees it. It comes out
  as not identifiable and stays at its nominal value.

A parameter whose 95 % interval is wider than `IDENTIFIABLE_WITHIN` of its value is not
identifiable from these data: it is fixed at the nominal value and the rest fitted again.
Geometry (A_p, V, w, x_v,max), supply pressure, oil density, the spring and the valve's
dynamics are taken as known (drawings and data sheets).
"""

from __future__ import annotations

import csv
import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy import signal
from scipy.optimize import least_squares

from rollservo_core.timeseries import TimeSeries
from rollservo_plant.model import ServoCylinder
from rollservo_plant.params import PlantParams
from rollservo_sim.freqresp import SEGMENT_S
from rollservo_sim.scenario import Scenario

PARAMETERS = (
    "discharge_coefficient",
    "bulk_modulus_pa",
    "leakage_m5_per_n_s",
    "mass_kg",
    "viscous_damping_n_s_per_m",
)
"""The physical parameters fitted (C_d stands for the flow gain C_d w: w is geometry)."""
IDENTIFIABLE_WITHIN = 0.05
"""Largest half-width of a parameter's 95 % interval, relative to its value, for it to
count as identified."""
CSV_COLUMNS = ("time_s", "command", "position_m")
"""Required columns of an identification CSV (optional: ``load_pressure_pa``)."""
PRESSURE_COLUMN = "load_pressure_pa"
MIN_SEGMENTS = 4
"""Fewest whole segments after the settle time a fit accepts."""
SEARCH_FACTOR = 20.0
"""The fit searches each parameter within this factor of its nominal value."""
DIVERGED = 1.0e6
"""The standardised residual of a line whose simulation diverged."""


class IdentificationError(ValueError):
    """The data cannot identify the plant (too short, not excited, not finite, columns)."""


@dataclass(frozen=True)
class IdentificationData:
    """One run's signals on the control period's grid (SI units)."""

    period_s: float
    t: np.ndarray
    command: np.ndarray
    """Valve command applied over [t_(k-1), t_k], 1."""
    position: np.ndarray
    """Measured position y_k, m (the transducer's delay is the scenario's)."""
    pressure: np.ndarray | None
    """Load pressure at t_k, Pa (None: not measured)."""
    source: str


def series_data(
    ts: TimeSeries, *, source: str = "run", with_pressure: bool = False
) -> IdentificationData:
    """The signals of a run (offline, lockstep or a rig's bag): the applied command and the
    measured position, and the load pressure if `with_pressure`."""
    for name in ("y", "u_applied") + (("p_l",) if with_pressure else ()):
        if name not in ts:
            raise IdentificationError(f"{source} has no column {name!r}")
    period = float(ts.meta["control_period_s"])
    pressure = ts["p_l"] if with_pressure else None
    return _checked(IdentificationData(period, ts.t, ts["u_applied"], ts["y"], pressure, source))


def read_csv(path: str | Path) -> IdentificationData:
    """An identification CSV: a header row naming `CSV_COLUMNS` (and optionally
    ``load_pressure_pa``), one row per control period, evenly spaced."""
    path = Path(path)
    try:
        with path.open(newline="", encoding="utf-8") as f:
            reader = csv.DictReader(f)
            header = list(reader.fieldnames or [])
            missing = [c for c in CSV_COLUMNS if c not in header]
            if missing:
                raise IdentificationError(
                    f"{path}: missing column(s) {', '.join(missing)}; found "
                    f"{', '.join(header) or 'none'} (need {', '.join(CSV_COLUMNS)})"
                )
            names = [*CSV_COLUMNS] + ([PRESSURE_COLUMN] if PRESSURE_COLUMN in header else [])
            rows = [
                [_number(row, name, path, line) for name in names]
                for line, row in enumerate(reader, start=2)
            ]
    except OSError as err:
        raise IdentificationError(f"{path}: {err.strerror}") from None
    if len(rows) < 2:
        raise IdentificationError(f"{path}: {len(rows)} data rows")
    cols = dict(zip(names, np.array(rows, dtype=float).T))
    t = cols["time_s"]
    steps = np.diff(t)
    period = float(np.median(steps))
    if not period > 0.0 or np.max(np.abs(steps - period)) > 1e-6 * period:
        raise IdentificationError(f"{path}: time_s is not evenly spaced (median step {period} s)")
    return _checked(
        IdentificationData(
            period, t, cols["command"], cols["position_m"], cols.get(PRESSURE_COLUMN), str(path)
        )
    )


def _number(row: dict[str, str], name: str, path: Path, line: int) -> float:
    text = row.get(name)
    try:
        return float(text)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise IdentificationError(f"{path}:{line}: {name} is not a number: {text!r}") from None


def write_csv(data: IdentificationData, path: str | Path) -> Path:
    """`data` as an identification CSV (what `read_csv` reads)."""
    path = Path(path)
    header = [*CSV_COLUMNS] + ([PRESSURE_COLUMN] if data.pressure is not None else [])
    cols = [data.t, data.command, data.position]
    if data.pressure is not None:
        cols.append(data.pressure)
    with path.open("w", newline="", encoding="utf-8") as f:
        out = csv.writer(f)
        out.writerow(header)
        out.writerows(zip(*(c.tolist() for c in cols)))
    return path


def _checked(data: IdentificationData) -> IdentificationData:
    signals = {"time": data.t, "command": data.command, "position": data.position}
    if data.pressure is not None:
        signals["pressure"] = data.pressure
    for name, values in signals.items():
        bad = np.flatnonzero(~np.isfinite(values))
        if bad.size:
            raise IdentificationError(
                f"{data.source}: {name} is not finite at {bad.size} samples (first: sample "
                f"{bad[0]})"
            )
    return data


def excitation_lines(scenario: Scenario) -> np.ndarray:
    """Every excitation line of `scenario` (reference and load), Hz, ascending."""
    freqs = set(scenario.load.line_frequencies_hz)
    if scenario.reference.kind == "multisine":
        freqs |= set(scenario.reference.line_frequencies_hz)
    if not freqs:
        raise IdentificationError(
            f"scenario {scenario.name!r} has no excitation lines: identify from a run of "
            "one that has (config/scenarios/identification.yaml)"
        )
    return np.array(sorted(freqs), dtype=float)


class _Segments:
    """The whole `SEGMENT_S` segments after the settle time and the DFT bins of the
    lines: each segment detrended (its mean and slope removed), then its DFT at the
    lines, (..., segments, lines)."""

    def __init__(self, data: IdentificationData, scenario: Scenario) -> None:
        self.frequency_hz = excitation_lines(scenario)
        self.n = int(round(SEGMENT_S / data.period_s))
        settle = scenario.run.settle_time_s - 0.5 * data.period_s
        self.first = int(np.searchsorted(data.t, settle))
        self.segments = (data.t.size - self.first) // self.n
        if self.segments < MIN_SEGMENTS:
            raise IdentificationError(
                f"{data.source}: {data.t.size - self.first} samples after the settle time "
                f"{scenario.run.settle_time_s} s: need at least {MIN_SEGMENTS} segments "
                f"of {self.n}"
            )
        self.bins = np.rint(self.frequency_hz * SEGMENT_S).astype(int)

    def dft(self, values: np.ndarray) -> np.ndarray:
        stop = self.first + self.segments * self.n
        seg = values[..., self.first : stop].reshape(*values.shape[:-1], self.segments, self.n)
        seg = signal.detrend(seg, axis=-1, type="linear")
        return np.fft.rfft(seg, axis=-1)[..., self.bins] / self.n


@dataclass(frozen=True)
class LineData:
    """The segment-averaged DFT of the measured signals at the excitation lines."""

    frequency_hz: np.ndarray
    position: np.ndarray
    position_se: np.ndarray
    """Standard error of ``position`` from the segments' scatter, m."""
    pressure: np.ndarray | None
    pressure_se: np.ndarray | None
    segments: int


def lines(data: IdentificationData, scenario: Scenario) -> LineData:
    """Average the whole `SEGMENT_S` segments after the settle time at every excitation
    line of `scenario`."""
    segs = _Segments(data, scenario)
    if not np.any(np.abs(segs.dft(data.command).mean(axis=0)) > 0.0):
        raise IdentificationError(f"{data.source}: the command has no excitation at the lines")
    x = segs.dft(data.position)
    p = segs.dft(data.pressure) if data.pressure is not None else None

    def se(v: np.ndarray) -> np.ndarray:
        return np.maximum(np.std(v, axis=0, ddof=1) / math.sqrt(segs.segments), 1e-30)

    return LineData(
        segs.frequency_hz,
        x.mean(axis=0),
        se(x),
        None if p is None else p.mean(axis=0),
        None if p is None else se(p),
        segs.segments,
    )


def simulate_open_loop(
    plants: Sequence[PlantParams], scenario: Scenario, data: IdentificationData
) -> tuple[np.ndarray, np.ndarray]:
    """What each of `plants` (one rig each, side by side) gives under `data`'s applied
    commands and `scenario`'s load schedule, from rest at the first sample: the measured
    position (the transducer's delay included) and the load pressure, (rigs, samples)
    each. The fit's model, and how an identified plant reproduces a run it was not
    fitted to."""
    run = scenario.run
    cyl = ServoCylinder(
        list(plants), scenario.load, variant=run.plant_model, substeps=run.plant_substeps
    )
    cyl.reset(position_m=float(data.position[0]))
    n = data.t.size
    position, pressure = np.empty((len(plants), n)), np.empty((len(plants), n))
    for k in range(n):
        position[:, k] = cyl.state[0]
        pressure[:, k] = cyl.state[2]
        if k + 1 < n:
            cyl.step(float(data.command[k + 1]), data.period_s)
    delay = scenario.sensor.delay_samples
    if delay:
        position = np.concatenate(
            [np.repeat(position[:, :1], delay, axis=1), position[:, : n - delay]], axis=1
        )
    return position, pressure


def nrmse(predicted: np.ndarray, measured: np.ndarray) -> float:
    """||predicted - measured|| / ||measured - mean(measured)||."""
    return float(
        np.linalg.norm(predicted - measured) / np.linalg.norm(measured - np.mean(measured))
    )


@dataclass(frozen=True)
class Estimate:
    """One fitted parameter (SI units of its `PlantParams` field)."""

    name: str
    value: float
    nominal: float
    low: float
    """95 % confidence interval (nan: not identifiable, kept nominal)."""
    high: float
    identifiable: bool


@dataclass(frozen=True)
class Identification:
    """The fit: every parameter (identified or kept nominal), the plant it makes and how
    well it fits the lines."""

    estimates: tuple[Estimate, ...]
    plant: PlantParams
    lines_nrmse: float
    """||predicted - measured|| / ||measured|| of the lines' position phasors."""
    fit_nrmse: float
    """`nrmse` of the identified plant's open-loop position against the measured one
    over the fitted samples (the sensor noise included: a 0.1 um noise on the 5 um
    multisine is 2 % by itself)."""
    segments: int
    used_pressure: bool
    source: str

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready."""
        return {
            "source": self.source,
            "segments": self.segments,
            "used_pressure": self.used_pressure,
            "lines_nrmse": self.lines_nrmse,
            "fit_nrmse": self.fit_nrmse,
            "parameters": [dataclasses.asdict(e) for e in self.estimates],
        }


def identify(
    data: IdentificationData,
    scenario: Scenario,
    *,
    parameters: Sequence[str] = PARAMETERS,
) -> Identification:
    """Fit `parameters` of `scenario.plant` (the nominal model, and the start) to `data`
    (a run of `scenario`: its load schedule and lines)."""
    unknown = [p for p in parameters if p not in PARAMETERS]
    if unknown:
        raise IdentificationError(
            f"cannot fit {', '.join(unknown)}; choose from {', '.join(PARAMETERS)}"
        )
    model = _LineModel(data, scenario)
    free = list(parameters)
    while True:
        theta, half = model.fit(free)
        wide = [p for p, h in zip(free, half) if not math.expm1(h) <= IDENTIFIABLE_WITHIN]
        if not wide or len(wide) == len(free):
            break
        free = [p for p in free if p not in wide]
    fitted = {p: (float(v), float(h)) for p, v, h in zip(free, np.exp(theta), half)}
    fitted = {p: vh for p, vh in fitted.items() if p not in wide}
    nominal = scenario.plant
    plant = dataclasses.replace(nominal, **{p: v for p, (v, _) in fitted.items()})
    estimates = []
    for p in PARAMETERS:
        nom = float(getattr(nominal, p))
        if p in fitted:
            v, h = fitted[p]
            estimates.append(Estimate(p, v, nom, v * math.exp(-h), v * math.exp(h), True))
        else:
            estimates.append(Estimate(p, nom, nom, math.nan, math.nan, False))
    measured = model.measured.position
    simulated, _ = simulate_open_loop([plant], scenario, data)
    predicted = model.segments.dft(simulated).mean(axis=-2)[0]
    first = model.segments.first
    position = simulated[0]
    return Identification(
        tuple(estimates),
        plant,
        float(np.linalg.norm(predicted - measured) / np.linalg.norm(measured)),
        nrmse(position[first:], data.position[first:]),
        model.measured.segments,
        model.measured.pressure is not None,
        data.source,
    )


class _LineModel:
    """The lines of the open-loop simulation against the measured ones."""

    def __init__(self, data: IdentificationData, scenario: Scenario) -> None:
        self.data, self.scenario = data, scenario
        self.segments = _Segments(data, scenario)
        self.measured = lines(data, scenario)

    def predict(self, plants: Sequence[PlantParams]) -> tuple[np.ndarray, np.ndarray]:
        """(rigs, lines) position and pressure phasors of each plant."""
        position, pressure = simulate_open_loop(plants, self.scenario, self.data)
        return (
            self.segments.dft(position).mean(axis=-2),
            self.segments.dft(pressure).mean(axis=-2),
        )

    def residuals(self, free: Sequence[str], thetas: np.ndarray) -> np.ndarray:
        """(rigs, residuals): each row's standardised errors, real and imaginary parts."""
        nominal = self.scenario.plant
        plants = [dataclasses.replace(nominal, **dict(zip(free, np.exp(th)))) for th in thetas]
        pos, pres = self.predict(plants)
        m = self.measured
        parts = [(pos - m.position) / m.position_se]
        if m.pressure is not None:
            assert m.pressure_se is not None
            parts.append((pres - m.pressure) / m.pressure_se)
        r = np.concatenate(parts, axis=1)
        r = np.concatenate([r.real, r.imag], axis=1)
        return np.where(np.isfinite(r), r, DIVERGED)  # a plant the RK4 steps cannot follow

    def fit(self, free: Sequence[str], step: float = 1e-4) -> tuple[np.ndarray, np.ndarray]:
        """least_squares on log(parameters) from the nominal values: (theta, half-width of
        each one's 95 % interval in log units). The Jacobian's columns come from one
        batch of plants side by side."""

        def fun(theta: np.ndarray) -> np.ndarray:
            return self.residuals(free, theta[np.newaxis])[0]

        def jac(theta: np.ndarray) -> np.ndarray:
            batch = np.vstack([theta, theta + step * np.eye(theta.size)])
            r = self.residuals(free, batch)
            return ((r[1:] - r[0]) / step).T

        start = np.log([float(getattr(self.scenario.plant, p)) for p in free])
        span = math.log(SEARCH_FACTOR)
        fit = least_squares(
            fun, start, jac=jac, bounds=(start - span, start + span), x_scale="jac"
        )
        dof = max(fit.fun.size - len(free), 1)
        var = _variances(np.asarray(fit.jac)) * float(fit.fun @ fit.fun) / dof
        return fit.x, 1.96 * np.sqrt(var)


def _variances(jac: np.ndarray) -> np.ndarray:
    """diag((J^T J)^-1) per unit residual variance; infinite for a parameter the residuals
    do not see (its column under 1e-6 of the largest) and for all when the others are
    collinear (condition number over 1e12 after scaling the columns to unit norm)."""
    norms = np.linalg.norm(jac, axis=0)
    seen = norms > 1e-6 * norms.max()
    var = np.full(norms.size, np.inf)
    scaled = jac[:, seen] / norms[seen]
    normal = scaled.T @ scaled
    if seen.any() and np.linalg.cond(normal) < 1e12:
        var[seen] = np.diag(np.linalg.inv(normal)) / norms[seen] ** 2
    return var


def write_plant_file(result: Identification, path: str | Path, base: str | Path) -> Path:
    """A plant params file: the ``plant`` section of `base` (default config/plant.yaml)
    with the identified parameters in place of its values, the fit in the header; it loads
    wherever a plant file does (``run_rig.py --plant-file``, every mode)."""
    import yaml

    from rollservo_core.config import read_params_file

    plant = dict(read_params_file(base).get("plant", {}))
    lines_ = [
        f"# Plant identified by rollservo-bag identify from {result.source}",
        f"# ({result.segments} segments of {SEGMENT_S:g} s; lines NRMSE "
        f"{result.lines_nrmse:.4f}).",
        f"# Every other value is {Path(base).name}'s. 95 % intervals:",
    ]
    for e in result.estimates:
        if e.identifiable:
            plant[e.name] = e.value
            lines_.append(f"#   {e.name}: {e.value:.6g} [{e.low:.6g}, {e.high:.6g}]")
        else:
            lines_.append(f"#   {e.name}: not identifiable from these data, kept {e.value:.6g}")
    body = yaml.safe_dump({"/**": {"ros__parameters": {"plant": plant}}}, sort_keys=False)
    path = Path(path)
    path.write_text("\n".join(lines_) + "\n" + body, encoding="utf-8")
    return path


def identified_plant(result: Identification, scenario: Scenario) -> PlantParams:
    """`scenario`'s plant with the identified parameters of `result` (its other values:
    the scenario's, e.g. a held-out run's spring and valve)."""
    return dataclasses.replace(
        scenario.plant, **{e.name: e.value for e in result.estimates if e.identifiable}
    )
