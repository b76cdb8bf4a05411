"""Monte-Carlo robustness sweep: N seeded draws of plant uncertainty, batched, per controller.

Every controller keeps its *nominal* gains and model (the scenario's plant); only the
simulated rigs differ. The draws are scaled copies of the scenario's plant:

=====================  ==============  ===========  ==========================================
parameter              distribution    range        `PlantParams` field scaled
=====================  ==============  ===========  ==========================================
mass                   uniform         x0.7..x1.3   ``mass_kg``
bulk modulus           uniform         x0.7..x1.3   ``bulk_modulus_pa``
leakage                log-uniform     x0.1..x10    ``leakage_m5_per_n_s``
supply pressure        uniform         x0.9..x1.1   ``supply_pressure_pa``
valve gain             uniform         x0.8..x1.2   ``discharge_coefficient``
=====================  ==============  ===========  ==========================================

The valve gain is mapped to the discharge coefficient C_d: the flow gain of eq. 1,
``K_q = C_d w sqrt(p_s / rho)``, scales with it one to one and nothing else in the model
depends on C_d (the area gradient w would do the same in eq. 1). The supply pressure
draw changes K_q too (by sqrt), as on a real rig.

Draw i uses row i of ``default_rng(seed).random((N, 5))``, so the first M draws of a sweep
of N > M draws are the M draws of a sweep of M (prefix property), and the same seed gives
the same plants.

A run is **stable** when every sample of the tracking error e = x - x_d and of the command u
is finite *and* max ``|e|`` after the scenario's settle time is at most
``stable_error_fraction`` (default 0.5) times the reference amplitude (1 mm for a constant
reference, which has none). Non-finite runs count with an infinite error in the
percentiles (written as null in JSON).

Memory and speed: the draws are simulated in chunks of ``chunk`` rigs (one `simulate` call
each), spread over ``workers`` processes (default: the usable CPUs, at most 4), and only
per-rig metrics leave a worker, so the peak is one chunk's time series per worker (about
25 arrays x samples x chunk x 8 bytes: ~100 MB for 10 s at 1 kHz and chunk = 50). Each
chunk is one call of the compiled closed loop (`rollservo_sim.simulator`): one thread per
worker process, all of the usable CPUs' threads when the sweep runs in this process.

Scale-out: with ``scheduler`` (a Dask distributed scheduler address, e.g.
``tcp://host:8786``) the same chunks are submitted as Dask tasks instead, one task per
(controller, chunk), so any number of machines can share a sweep. A chunk's result depends
only on (scenario, controller, its plants, seed, chunk), never on where it ran: the JSON
equals the local run's except for the timing and executor keys (`EXECUTION_KEYS`). The
workers need this package installed (the same version) and import it themselves.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import multiprocessing
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import numpy as np
from scipy import stats
from tqdm import tqdm

from rollservo_core.errors import ParameterError
from rollservo_sim.metrics import CONSTANT_REFERENCE_SCALE_M, compute_metrics, error_scale_m
from rollservo_sim.scenario import Scenario
from rollservo_plant.params import PlantParams

DISTRIBUTIONS = ("uniform", "log_uniform")
EXECUTION_KEYS = (
    "wall_time_s",
    "workers",
    "scheduler",
    "compute_time_s",
    "rig_seconds_per_compute_s",
)
"""Summary keys that describe how a sweep ran, not what it found."""


@dataclass(frozen=True)
class Uncertainty:
    """One uncertain plant parameter: ``field`` of `PlantParams` times a random factor."""

    name: str
    field: str
    distribution: str
    low: float
    high: float

    def __post_init__(self) -> None:
        if self.field not in {f.name for f in dataclasses.fields(PlantParams)}:
            raise ParameterError(
                f"uncertainty.{self.name}.field", f"not a PlantParams field: {self.field!r}"
            )
        if self.distribution not in DISTRIBUTIONS:
            raise ParameterError(
                f"uncertainty.{self.name}.distribution",
                f"must be one of {', '.join(DISTRIBUTIONS)}, got {self.distribution!r}",
            )
        if not (0.0 < self.low <= self.high and math.isfinite(self.high)):
            raise ParameterError(
                f"uncertainty.{self.name}.low",
                f"need 0 < low <= high < inf, got {self.low}, {self.high}",
            )

    def factor(self, unit_draw: np.ndarray) -> np.ndarray:
        """Map uniform draws in [0, 1) to factors in [low, high)."""
        if self.distribution == "uniform":
            return self.low + (self.high - self.low) * unit_draw
        lo, hi = math.log(self.low), math.log(self.high)
        return np.exp(lo + (hi - lo) * unit_draw)


DEFAULT_UNCERTAINTY = (
    Uncertainty("mass", "mass_kg", "uniform", 0.7, 1.3),
    Uncertainty("bulk_modulus", "bulk_modulus_pa", "uniform", 0.7, 1.3),
    Uncertainty("leakage", "leakage_m5_per_n_s", "log_uniform", 0.1, 10.0),
    Uncertainty("supply_pressure", "supply_pressure_pa", "uniform", 0.9, 1.1),
    Uncertainty("valve_gain", "discharge_coefficient", "uniform", 0.8, 1.2),
)
"""The issue's ranges: mass +/-30 %, beta_e +/-30 %, C_t x0.1..x10, p_s +/-10 %, K_q +/-20 %."""


def draw_factors(
    draws: int, seed: int, uncertainty: Sequence[Uncertainty] = DEFAULT_UNCERTAINTY
) -> np.ndarray:
    """(draws, len(uncertainty)) multiplicative factors; row i is draw i (prefix-stable)."""
    if isinstance(draws, bool) or not isinstance(draws, (int, np.integer)) or draws < 1:
        raise ParameterError("draws", f"must be an integer >= 1, got {draws!r}")
    unit = np.random.default_rng(seed).random((int(draws), len(uncertainty)))
    return np.column_stack([u.factor(unit[:, j]) for j, u in enumerate(uncertainty)])


def perturbed_plants(
    nominal: PlantParams,
    factors: np.ndarray,
    uncertainty: Sequence[Uncertainty] = DEFAULT_UNCERTAINTY,
) -> list[PlantParams]:
    """One `PlantParams` per row of `factors`: the nominal fields times the factors."""
    plants = []
    for row in np.atleast_2d(factors):
        changes = {u.field: getattr(nominal, u.field) * float(f) for u, f in zip(uncertainty, row)}
        plants.append(dataclasses.replace(nominal, **changes))
    return plants


@dataclass
class ControllerSweep:
    """Per-draw results of one controller (arrays of length `draws`)."""

    controller: str
    max_abs_error_after_settle_m: np.ndarray
    rms_error_after_settle_m: np.ndarray
    control_tv_per_s: np.ndarray
    finite: np.ndarray
    stable: np.ndarray
    compute_time_s: float
    """Seconds spent simulating this controller (summed over chunks and workers)."""


def stability(
    max_abs_error_after_settle_m: np.ndarray,
    finite: np.ndarray,
    amplitude_m: float,
    stable_error_fraction: float,
) -> np.ndarray:
    """Boolean per draw: finite and max ``|e|`` after settle <= fraction * amplitude."""
    err = np.asarray(max_abs_error_after_settle_m, dtype=float)
    ok = np.asarray(finite, dtype=bool) & np.isfinite(err)
    return ok & (err <= stable_error_fraction * amplitude_m)


def percentiles(values: np.ndarray, key: str) -> dict[str, float]:
    """p50, p95 and max; a percentile is a value of the sample (the inverted CDF), never an
    interpolation, so diverged draws (inf) give inf, not nan between two infs."""
    v = np.where(np.isfinite(values), values, np.inf)
    p50, p95 = np.percentile(v, [50, 95], method="inverted_cdf")
    return {f"{key}_p50": float(p50), f"{key}_p95": float(p95), f"{key}_max": float(np.max(v))}


def rank_correlations(
    factors: np.ndarray, errors: np.ndarray, names: Sequence[str]
) -> dict[str, float] | None:
    """Spearman rank correlation of each factor column with the errors (inf for a diverged
    draw; ties share their average rank, so the result does not depend on draw order);
    None when the errors do not vary or there are fewer than 3 draws."""
    if len(errors) < 3 or len(np.unique(errors)) < 2:
        return None
    return {
        name: float(stats.spearmanr(factors[:, j], errors).statistic)
        for j, name in enumerate(names)
    }


@dataclass
class SweepResult:
    """All draws of one scenario; `summary` gives the JSON-ready dictionary."""

    scenario: str
    seed: int
    factors: np.ndarray
    uncertainty: tuple[Uncertainty, ...]
    amplitude_m: float
    duration_s: float
    settle_time_s: float
    stable_error_fraction: float
    chunk: int
    controllers: dict[str, ControllerSweep]
    wall_time_s: float = 0.0
    workers: int = 1
    scheduler: str | None = None

    @property
    def draws(self) -> int:
        return int(self.factors.shape[0])

    def controller_summary(self, name: str) -> dict[str, Any]:
        """Keys: draws, stable_fraction, ..._p50/_p95/_max of the error (m and %), TV, time."""
        r = self.controllers[name]
        amp = self.amplitude_m
        out: dict[str, Any] = {
            "draws": self.draws,
            "stable_fraction": float(np.mean(r.stable)),
            "finite_fraction": float(np.mean(r.finite)),
        }
        out.update(percentiles(r.max_abs_error_after_settle_m, "max_abs_error_after_settle_m"))
        if amp:
            out.update(
                percentiles(
                    100.0 * r.max_abs_error_after_settle_m / amp, "max_abs_error_after_settle_pct"
                )
            )
        out.update(percentiles(r.rms_error_after_settle_m, "rms_error_after_settle_m"))
        out.update(percentiles(r.control_tv_per_s, "control_tv_per_s"))
        worst = int(
            np.argmax(
                np.where(
                    np.isfinite(r.max_abs_error_after_settle_m),
                    r.max_abs_error_after_settle_m,
                    np.inf,
                )
            )
        )
        out["worst_draw"] = {
            "index": worst,
            **{u.name: float(self.factors[worst, j]) for j, u in enumerate(self.uncertainty)},
        }
        # Spearman rank correlation of each factor with the error: which uncertainty hurts
        err = np.where(
            np.isfinite(r.max_abs_error_after_settle_m), r.max_abs_error_after_settle_m, np.inf
        )
        correlation = rank_correlations(self.factors, err, [u.name for u in self.uncertainty])
        if correlation is not None:
            out["error_rank_correlation"] = correlation
        out["compute_time_s"] = r.compute_time_s
        out["rig_seconds_per_compute_s"] = (
            self.draws * self.duration_s / r.compute_time_s if r.compute_time_s > 0 else math.nan
        )
        return out

    def summary(self) -> dict[str, Any]:
        """JSON-ready summary; with one controller its keys are also at the top level."""
        out: dict[str, Any] = {
            "scenario": self.scenario,
            "draws": self.draws,
            "seed": self.seed,
            "duration_s": self.duration_s,
            "settle_time_s": self.settle_time_s,
            "amplitude_m": self.amplitude_m,
            "stable_definition": (
                f"all e and u finite and max |e| after {self.settle_time_s:g}"
                f" s <= {self.stable_error_fraction:g} x amplitude"
                + (
                    ""
                    if self.amplitude_m
                    else f" (constant reference: x {CONSTANT_REFERENCE_SCALE_M:g} m)"
                )
            ),
            "stable_bound_m": self.stable_error_fraction * error_scale_m(self.amplitude_m),
            "stable_error_fraction": self.stable_error_fraction,
            "chunk": self.chunk,
            "workers": self.workers,
            "scheduler": self.scheduler,
            "uncertainty": [
                {
                    "name": u.name,
                    "field": u.field,
                    "distribution": u.distribution,
                    "low": u.low,
                    "high": u.high,
                }
                for u in self.uncertainty
            ],
            "wall_time_s": self.wall_time_s,
            "controllers": {name: self.controller_summary(name) for name in self.controllers},
        }
        if len(self.controllers) == 1:
            (only,) = out["controllers"].values()
            out = {**only, **out}
        return out


def _chunk_metrics(
    scenario: Scenario,
    name: str,
    duration: float,
    plants: Sequence[PlantParams],
    simulate_fn: Callable[..., Any] | None,
    threads: int | None = 1,
) -> tuple[np.ndarray, float]:
    """(rigs, 4) array of (max ``|e|`` after settle, rms e after settle, TV, finite) and the
    seconds it took; only these numbers leave the worker, never the time series.
    `threads`: of `simulate` (1 where processes or a cluster already fill the CPUs)."""
    if simulate_fn is None:
        from rollservo_sim.simulator import simulate

        simulate_fn = functools.partial(simulate, threads=threads)
    start = time.perf_counter()
    series = simulate_fn(scenario, name, duration_s=duration, plants=plants)
    out = np.empty((len(series), 4))
    for i, ts in enumerate(series):
        m = compute_metrics(ts)
        ok = bool(m["finite"])
        out[i] = (
            m["max_abs_error_after_settle_m"] if ok else math.inf,
            m["rms_error_after_settle_m"] if ok else math.inf,
            m["control_tv_per_s"],
            float(ok),
        )
    del series
    return out, time.perf_counter() - start


def default_workers() -> int:
    """Worker processes for the sweep: the CPUs this process may use, at most 4."""
    from rollservo_sim.simulator import usable_cpus

    return max(1, min(4, usable_cpus()))


def run_sweep(
    scenario: Scenario,
    controllers: Sequence[str],
    *,
    draws: int = 200,
    seed: int = 0,
    chunk: int = 50,
    duration_s: float | None = None,
    stable_error_fraction: float = 0.5,
    uncertainty: Sequence[Uncertainty] = DEFAULT_UNCERTAINTY,
    workers: int | None = None,
    scheduler: str | None = None,
    progress: TextIO | None = None,
    simulate_fn: Callable[..., Any] | None = None,
) -> SweepResult:
    """Simulate every controller on `draws` perturbed plants of `scenario`.

    Parameters
    ----------
    scenario : Scenario
        Its plant is the nominal one (controllers are built from it) and the centre of
        the draws.
    controllers : sequence of str
        Controller names (`rollservo_controller.controllers.CONTROLLERS`).
    draws, seed : int
        Number of perturbed plants and the seed of their draw.
    chunk : int
        Rigs per `simulate` call (memory vs per-step overhead). With measurement noise
        the noise sequence of a rig depends on its chunk (one seeded sensor per call),
        so results are reproducible for a given (seed, chunk), whatever `workers` is.
    duration_s : float, optional
        Override the scenario duration.
    stable_error_fraction : float
        Stability bound on max ``|e|`` after settle, as a fraction of the amplitude.
    workers : int, optional
        Processes that simulate chunks in parallel (default `default_workers`), one
        thread each; 1 runs everything in this process, each chunk's rigs split over the
        usable CPUs. Ignored with `scheduler`.
    scheduler : str, optional
        Address of a Dask distributed scheduler: run the chunks as tasks there (the
        cluster's workers) instead of local processes; results are identical.
    progress : text stream, optional
        Where the progress bar goes (e.g. ``sys.stderr``); None for silence.
    simulate_fn : callable, optional
        Replacement for `rollservo_sim.simulator.simulate` (tests; forces one worker).
    """
    workers = _checked_workers(chunk, stable_error_fraction, workers)
    uncertainty = tuple(uncertainty)
    factors = draw_factors(draws, seed, uncertainty)
    plants = perturbed_plants(scenario.plant, factors, uncertainty)
    run = scenario.run
    duration = run.duration_s if duration_s is None else float(duration_s)
    amplitude = (
        0.0 if scenario.reference.kind == "constant" else abs(scenario.reference.amplitude_m)
    )
    rows = _ChunkRows(controllers, draws, progress)
    tasks = [
        (name, lo, min(draws, lo + chunk)) for name in controllers for lo in range(0, draws, chunk)
    ]
    start_all = time.perf_counter()
    used = _run_chunks(
        tasks,
        rows.store,
        scenario,
        duration,
        plants,
        workers=workers,
        scheduler=scheduler,
        simulate_fn=simulate_fn,
    )
    rows.bar.close()
    return SweepResult(
        scenario.name,
        seed,
        factors,
        uncertainty,
        amplitude,
        duration,
        run.settle_time_s,
        stable_error_fraction,
        chunk,
        rows.sweeps(error_scale_m(amplitude), stable_error_fraction),
        time.perf_counter() - start_all,
        used,
        scheduler,
    )


def _checked_workers(chunk: int, stable_error_fraction: float, workers: int | None) -> int:
    """The worker processes `run_sweep` may use; `ParameterError` for a bad chunk size,
    stability bound or worker count."""
    if isinstance(chunk, bool) or not isinstance(chunk, (int, np.integer)) or chunk < 1:
        raise ParameterError("chunk", f"must be an integer >= 1, got {chunk!r}")
    if not stable_error_fraction > 0.0:
        raise ParameterError(
            "stable_error_fraction", f"must be > 0, got {stable_error_fraction!r}"
        )
    workers = default_workers() if workers is None else int(workers)
    if workers < 1:
        raise ParameterError("workers", f"must be >= 1, got {workers}")
    return workers


class _ChunkRows:
    """The per-draw rows of every controller as the chunks come in (`store`), with the
    progress bar and the seconds each controller took."""

    def __init__(self, controllers: Sequence[str], draws: int, progress: TextIO | None) -> None:
        self.bar = tqdm(
            total=len(controllers) * draws,
            file=progress,
            disable=progress is None,
            unit="draw",
            dynamic_ncols=True,
            mininterval=0.0,
        )  # every chunk shows
        self.table = {name: np.empty((draws, 4)) for name in controllers}
        self.seconds = {name: 0.0 for name in controllers}

    def store(self, task: tuple[str, int, int], rows: np.ndarray, took: float) -> None:
        """Keep the rows of one (controller, lo, hi) task, computed in `took` seconds."""
        name, lo, hi = task
        self.table[name][lo:hi] = rows
        self.seconds[name] += took
        self.bar.set_postfix_str(name, refresh=False)
        self.bar.update(hi - lo)

    def sweeps(self, scale_m: float, stable_error_fraction: float) -> dict[str, ControllerSweep]:
        """Every controller's `ControllerSweep`; `scale_m`: the amplitude the stability
        bound is a fraction of (`error_scale_m`)."""
        results: dict[str, ControllerSweep] = {}
        for name, cols in self.table.items():
            finite = cols[:, 3] > 0.5
            stable = stability(cols[:, 0], finite, scale_m, stable_error_fraction)
            results[name] = ControllerSweep(
                name,
                cols[:, 0].copy(),
                cols[:, 1].copy(),
                cols[:, 2].copy(),
                finite,
                stable,
                self.seconds[name],
            )
        return results


def _run_chunks(
    tasks: Sequence[tuple[str, int, int]],
    store: Callable[[tuple[str, int, int], np.ndarray, float], None],
    scenario: Scenario,
    duration: float,
    plants: Sequence[PlantParams],
    *,
    workers: int,
    scheduler: str | None,
    simulate_fn: Callable[..., Any] | None,
) -> int:
    """Compute every (controller, lo, hi) task's `_chunk_metrics` and `store` it: on the
    Dask `scheduler`, in this process (`simulate_fn`, or one worker), or in up to
    `workers` processes; returns the number of workers used."""
    used = 1 if simulate_fn is not None else min(workers, len(tasks))
    if scheduler is not None:
        if simulate_fn is not None:
            raise ParameterError("scheduler", "cannot be combined with simulate_fn")
        return _run_on_dask(scheduler, tasks, store, scenario, duration, plants)
    if used == 1:
        for task in tasks:
            store(
                task,
                *_chunk_metrics(
                    scenario, task[0], duration, plants[task[1] : task[2]], simulate_fn, None
                ),
            )
        return used
    methods = multiprocessing.get_all_start_methods()
    ctx = multiprocessing.get_context("fork" if "fork" in methods else "spawn")
    with ProcessPoolExecutor(max_workers=used, mp_context=ctx) as pool:
        futures = {
            pool.submit(_chunk_metrics, scenario, t[0], duration, plants[t[1] : t[2]], None): t
            for t in tasks
        }
        for fut in as_completed(futures):
            store(futures[fut], *fut.result())
    return used


def _run_on_dask(
    scheduler: str,
    tasks: Sequence[tuple[str, int, int]],
    store: Callable[[tuple[str, int, int], np.ndarray, float], None],
    scenario: Scenario,
    duration: float,
    plants: Sequence[PlantParams],
) -> int:
    """Submit every (controller, chunk) task to the Dask scheduler at `scheduler`, store
    the results as they complete; returns the number of workers the cluster had."""
    from distributed import as_completed as completed

    from rollservo_sim.cluster import connect

    with connect(scheduler) as client:
        futures = {
            client.submit(
                _chunk_metrics, scenario, t[0], duration, plants[t[1] : t[2]], None, pure=False
            ): t
            for t in tasks
        }
        for fut in completed(futures):
            store(futures[fut], *fut.result())
        return max(1, len(client.scheduler_info().get("workers", {})))


def format_sweep_table(result: SweepResult) -> str:
    """Text table: stable fraction, max ``|e|`` after settle percentiles (um, % of amplitude)."""
    pct = bool(result.amplitude_m)
    head = ["controller", "stable", "p50 [um]", "p95 [um]", "max [um]"]
    head += ["p95 [%]", "max [%]"] if pct else []
    head += ["TV p50 [1/s]", "compute [s]"]
    rows = [head]

    def fmt(v: float, scale: float = 1.0) -> str:
        return f"{v * scale:.3g}" if math.isfinite(v) else "inf"

    for name in result.controllers:
        s = result.controller_summary(name)
        key = "max_abs_error_after_settle"
        row = [name, f"{100.0 * s['stable_fraction']:.1f} %"]
        row += [fmt(s[f"{key}_m_{q}"], 1e6) for q in ("p50", "p95", "max")]
        if pct:
            row += [fmt(s[f"{key}_pct_{q}"]) for q in ("p95", "max")]
        row += [fmt(s["control_tv_per_s_p50"]), f"{s['compute_time_s']:.1f}"]
        rows.append(row)
    widths = [max(len(r[i]) for r in rows) for i in range(len(head))]
    return "\n".join("  ".join(c.rjust(w) for c, w in zip(r, widths)) for r in rows)


def plot_sweep(result: SweepResult, out_dir: str | Path) -> list[Path]:
    """PNG per controller (histogram of max ``|e|`` after settle, % of amplitude) and an ECDF."""
    from rollservo_sim.plots import plt, save_png

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    amp = error_scale_m(result.amplitude_m)
    unit = (
        "% of amplitude" if result.amplitude_m else f"% of {CONSTANT_REFERENCE_SCALE_M * 1e3:g} mm"
    )
    bound = 100.0 * result.stable_error_fraction
    finite_all = np.concatenate(
        [
            r.max_abs_error_after_settle_m[np.isfinite(r.max_abs_error_after_settle_m)]
            for r in result.controllers.values()
        ]
    )
    pos = finite_all[finite_all > 0]
    lo = max(1e-6, 100.0 * pos.min() / amp / 1.5) if len(pos) else 1e-3
    hi = max(bound * 4.0, 100.0 * pos.max() / amp * 1.5) if len(pos) else bound * 4.0
    bins = np.geomspace(lo, hi, 50)
    for name, r in result.controllers.items():
        err = 100.0 * r.max_abs_error_after_settle_m / amp
        shown = np.clip(err[np.isfinite(err)], lo, hi)
        fig, ax = plt.subplots(figsize=(7, 3.8))
        ax.hist(shown, bins=bins.tolist(), color="C0", alpha=0.8)
        ax.axvline(bound, color="C3", ls="--", lw=1.0, label=f"stable bound {bound:g} %")
        s = result.controller_summary(name)
        n_inf = int(np.sum(~np.isfinite(err)))
        title = (
            f"{result.scenario}, {name}: {result.draws} draws, stable "
            f"{100.0 * s['stable_fraction']:.1f} %" + (f", {n_inf} non-finite" if n_inf else "")
        )
        ax.set(xscale="log", xlabel=f"max |e| after settle [{unit}]", ylabel="draws", title=title)
        ax.legend()
        ax.grid(alpha=0.3)
        paths.append(save_png(fig, out_dir / f"{result.scenario}_sweep_{name}.png"))
    fig, ax = plt.subplots(figsize=(7, 4))
    for name, r in result.controllers.items():
        err = np.sort(
            np.where(
                np.isfinite(r.max_abs_error_after_settle_m),
                100.0 * r.max_abs_error_after_settle_m / amp,
                hi,
            )
        )
        ax.step(
            np.clip(err, lo, hi), np.arange(1, len(err) + 1) / len(err), where="post", label=name
        )
    ax.axvline(bound, color="k", ls="--", lw=0.8)
    ax.set(
        xscale="log",
        xlabel=f"max |e| after settle [{unit}]",
        ylabel="fraction of draws",
        title=f"{result.scenario}: error distribution, {result.draws} draws",
    )
    ax.legend()
    ax.grid(alpha=0.3)
    paths.append(save_png(fig, out_dir / f"{result.scenario}_sweep_cdf.png"))
    return paths


def main_sweep(
    scenario: Scenario,
    controllers: Sequence[str],
    *,
    draws: int,
    seed: int = 0,
    chunk: int = 50,
    duration_s: float | None = None,
    workers: int | None = None,
    scheduler: str | None = None,
    metrics_json: str | None = None,
    plots: str | None = None,
    stream: TextIO = sys.stdout,
    progress: TextIO | None = sys.stderr,
) -> int:
    """What ``run_rig.py --offline --sweep N`` does: run, print, write JSON and PNGs."""
    from rollservo_sim.metrics import write_metrics_json

    result = run_sweep(
        scenario,
        controllers,
        draws=draws,
        seed=seed,
        chunk=chunk,
        duration_s=duration_s,
        workers=workers,
        scheduler=scheduler,
        progress=progress,
    )
    summary = result.summary()
    print(
        f"sweep {scenario.name}: {result.draws} draws (seed {seed}), "
        f"{result.duration_s:g} s each, stable = {summary['stable_definition']}",
        file=stream,
    )
    print(format_sweep_table(result), file=stream)
    rig_s = result.draws * result.duration_s * len(controllers)
    print(
        f"wall time {result.wall_time_s:.1f} s for {len(controllers)} controller(s) x "
        f"{result.draws} draws x {result.duration_s:g} s ({rig_s / result.wall_time_s:.0f} "
        f"rig-s per wall s, {result.workers} "
        + (f"Dask worker(s) at {scheduler}" if scheduler else "worker process(es)")
        + f", chunks of {chunk})",
        file=stream,
    )
    if metrics_json:
        write_metrics_json(summary, metrics_json)
    if plots:
        for path in plot_sweep(result, plots):
            print(f"wrote {path}", file=stream)
    return 0
