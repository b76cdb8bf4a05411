"""One tuning procedure for every controller: a small seeded search over bandwidth gains.

The procedure (the same for ``ntsmc_adrc``, ``ntsmc_adrc_paper``, ``ntsmc``, ``pid_ff`` and
``ladrc``):

1. **Parameters**: 1-3 bandwidth-type gains per controller (`TUNABLE`), each searched in
   log scale between fixed bounds. Everything else keeps its configured value.
2. **Tuning scenarios** (``config/scenarios/tuning_*.yaml``), not used for evaluation:
   other amplitudes, frequencies, disturbances, noise and seeds than the evaluation
   scenarios: no load (ideal valve), loaded (ideal valve), and loaded with the plant's
   realism options on (100 Hz servo valve, 1 um quantisation, one-sample delay), so that
   tuned gains do not rely on an ideal valve.
3. **Robustness set**: each candidate runs on a batch of five rigs per tuning scenario,
   the nominal plant and four fixed corners of the sweep's uncertainty box
   (`ROBUST_CORNERS`: mass, bulk modulus, supply pressure, valve gain and leakage at
   their limits); the controller keeps the nominal model, as in the sweep.
4. **Objective** (`Objective`), worst case over the rigs, averaged over the scenarios:

       J = mean_scenarios[ max_rigs(max ``|e|`` after settle) / amplitude
                           + tv_weight * max_rigs(control TV) ]

   with ``tv_weight = 1e-4`` s (a control total variation of 10 /s costs as much as an error
   of 0.1 % of the amplitude), chosen before any run. A mean, not a max, over scenarios:
   a scenario whose error does not depend on a controller's searched gains (e.g. the
   valve case of ``ntsmc_adrc``, which has its own valve-case gains) must not mask the
   others. The module defaults of `tune` (6 / 24) are for tests; ``rollservo-tune`` uses
   ``n_init = 8``, ``max_evaluations = 30``, seed 0. A candidate is **feasible** only if
   on every rig all samples are finite, max ``|e|`` after settle <= 50 % of the amplitude and
   ``|u|`` >= 0.99 on at most 5 % of the samples after settle (no bang-bang); infeasible
   candidates cost ``10 + error`` so the search can still rank them.
5. **Search** (`minimise`): the configured values first, then a seeded Latin hypercube of
   ``n_init`` points in the unit cube of the log-scaled parameters, then a compass
   (pattern) search from the best point (step 1/4 of the box, halved on failure, down to
   1/32), within ``max_evaluations``. Bounds are never left.
6. **Decision**: the tuned values are written only if they are feasible and lower J than
   the configured values by at least 1 %; `rollservo-tune` then re-runs the evaluation
   scenarios and prints before/after, so a tuned result that is worse there is visible.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rollservo_core.errors import ParameterError
from rollservo_core.params import replace as replace_params
from rollservo_sim.metrics import error_scale_m
from rollservo_sim.sweep import DEFAULT_UNCERTAINTY


@dataclass(frozen=True)
class TunableParameter:
    """One searched gain: ``controllers.<section>.<key>`` in [low, high]."""

    section: str
    key: str
    low: float
    high: float
    log: bool = True

    def __post_init__(self) -> None:
        if not (0.0 < self.low < self.high and math.isfinite(self.high)):
            raise ParameterError(
                f"{self.section}.{self.key}",
                f"bounds need 0 < low < high < inf, got {self.low}, {self.high}",
            )

    @property
    def name(self) -> str:
        return f"{self.section}.{self.key}"

    def value(self, unit: float) -> float:
        """Map a unit-cube coordinate in [0, 1] to the parameter value."""
        unit = min(1.0, max(0.0, float(unit)))
        if self.log:
            return self.low * (self.high / self.low) ** unit
        return self.low + (self.high - self.low) * unit

    def unit(self, value: float) -> float:
        """Inverse of `value` (clipped to [0, 1])."""
        if self.log:
            u = math.log(value / self.low) / math.log(self.high / self.low)
        else:
            u = (value - self.low) / (self.high - self.low)
        return min(1.0, max(0.0, u))


TUNABLE: dict[str, tuple[TunableParameter, ...]] = {
    # Kalman observer's disturbance rate (its bandwidth against the sensor noise), reaching
    # gain (position bandwidth; K T <= 1), surface frequency; model_eso is shared with
    # ntsmc, which is tuned after it with model_eso fixed
    "ntsmc_adrc": (
        TunableParameter("model_eso", "disturbance_rate_m_s4", 1.0e3, 1.0e8),
        TunableParameter("discrete_ntsmc", "reaching_gain_1_s", 5.0, 1000.0),
        TunableParameter("discrete_ntsmc", "bandwidth_rad_s", 400.0, 10000.0),
    ),
    # Euler fal ESO (w_o T < 2), surface bandwidth, reaching gain (paper form)
    "ntsmc_adrc_paper": (
        TunableParameter("eso", "bandwidth_rad_s", 100.0, 1900.0),
        TunableParameter("ntsmc_adrc", "bandwidth_rad_s", 10.0, 600.0),
        TunableParameter("ntsmc_adrc", "reaching_gain_1_s", 10.0, 600.0),
    ),
    # same observer (model_eso, tuned with ntsmc_adrc) and law as ntsmc_adrc, without -z4
    "ntsmc": (
        TunableParameter("ntsmc", "reaching_gain_1_s", 5.0, 1000.0),
        TunableParameter("ntsmc", "bandwidth_rad_s", 400.0, 10000.0),
    ),
    "pid_ff": (TunableParameter("pid_ff", "bandwidth_rad_s", 10.0, 600.0),),
    "ladrc": (
        TunableParameter("ladrc", "bandwidth_rad_s", 10.0, 600.0),
        TunableParameter("ladrc", "observer_bandwidth_rad_s", 30.0, 3000.0),
    ),
}


def tunable_parameters(controller: str) -> tuple[TunableParameter, ...]:
    """What ``rollservo-tune`` searches for `controller`: `TUNABLE`, or an installed
    plugin's ``tunable`` (in its own section); empty if it names none."""
    if controller in TUNABLE:
        return TUNABLE[controller]
    from rollservo_controller.controllers import CONTROLLERS
    from rollservo_controller.plugins import find

    plugin = find(controller, CONTROLLERS)
    if plugin is None:
        return ()
    return tuple(
        TunableParameter(controller, key, low, high) for key, (low, high) in plugin.tunable.items()
    )


TUNING_SCENARIOS = ("tuning_no_load", "tuning_load", "tuning_mill")
"""Tuning scenarios in ``config/scenarios/`` (never used for the evaluation tables)."""


def _box_corner(*ends: str) -> dict[str, float]:
    """The factors at one corner of the sweep's uncertainty box: "low" or "high" for each
    parameter of `DEFAULT_UNCERTAINTY`, in its order."""
    return {u.field: getattr(u, end) for u, end in zip(DEFAULT_UNCERTAINTY, ends, strict=True)}


ROBUST_CORNERS: tuple[dict[str, float], ...] = (
    {},
    _box_corner("high", "low", "high", "low", "low"),  # heavy, soft, leaky, weak: slowest
    _box_corner("low", "high", "low", "high", "high"),  # the opposite: fastest
    _box_corner("high", "high", "high", "high", "high"),
    _box_corner("low", "low", "low", "low", "low"),
)
"""Multiplicative factors on the scenario plant: nominal and four corners of the sweep box
(mass, bulk modulus, leakage, supply pressure, valve gain)."""


def robust_plants(
    nominal: Any, corners: Sequence[Mapping[str, float]] = ROBUST_CORNERS
) -> list[Any]:
    """The nominal `PlantParams` scaled by each corner's factors."""
    return [
        dataclasses.replace(nominal, **{k: getattr(nominal, k) * f for k, f in c.items()})
        for c in corners
    ]


@dataclass(frozen=True)
class Objective:
    """Cost of one candidate from its per-rig results (see the module docstring)."""

    tv_weight_s: float = 1.0e-4
    stable_error_fraction: float = 0.5
    saturation_fraction: float = 0.05
    unstable_penalty: float = 10.0

    def rig_terms(
        self,
        t: np.ndarray,
        e: np.ndarray,
        u: np.ndarray,
        amplitude_m: float,
        settle_time_s: float,
        period_s: float,
    ) -> tuple[float, float, bool]:
        """(max ``|e|`` after settle / amplitude, control TV 1/s, feasible) of one rig."""
        late = t >= t[0] + settle_time_s
        finite = bool(np.all(np.isfinite(e)) and np.all(np.isfinite(u)))
        if not finite or not late.any():
            return math.inf, math.inf, False
        err = float(np.max(np.abs(e[late]))) / amplitude_m
        tv = float(np.sum(np.abs(np.diff(u)))) / (len(u) * period_s)
        saturated = float(np.mean(np.abs(u[late]) >= 0.99))
        feasible = err <= self.stable_error_fraction and saturated <= self.saturation_fraction
        return err, tv, feasible

    def cost(self, err: float, tv: float, feasible: bool) -> float:
        """J for the worst-case error fraction and TV of a candidate."""
        if not (math.isfinite(err) and math.isfinite(tv)):
            return math.inf
        j = err + self.tv_weight_s * tv
        return j if feasible else self.unstable_penalty + min(err, 1.0e3)


@dataclass
class Evaluation:
    """One evaluated candidate."""

    values: dict[str, float]
    cost: float
    feasible: bool
    error_fraction: float = math.nan
    control_tv_per_s: float = math.nan
    note: str = ""


@dataclass
class SearchResult:
    """History of `minimise`; ``best`` is the lowest cost (feasible ones first)."""

    evaluations: list[Evaluation] = field(default_factory=list)

    @property
    def best(self) -> Evaluation:
        return min(self.evaluations, key=lambda ev: (not ev.feasible, ev.cost))


def latin_hypercube(n: int, dims: int, rng: np.random.Generator) -> np.ndarray:
    """(n, dims) points in [0, 1): one per stratum in every dimension
    (`scipy.stats.qmc.LatinHypercube`, drawn from `rng`)."""
    from scipy.stats import qmc

    return qmc.LatinHypercube(d=dims, rng=rng).random(n) if n else np.zeros((0, dims))


def minimise(
    evaluate: Callable[[np.ndarray], Evaluation],
    dims: int,
    *,
    start: np.ndarray | None = None,
    start_evaluation: Evaluation | None = None,
    seed: int = 0,
    n_init: int = 6,
    max_evaluations: int = 24,
    initial_step: float = 0.25,
    min_step: float = 1.0 / 32.0,
    callback: Callable[[int, np.ndarray, Evaluation], None] | None = None,
) -> SearchResult:
    """Seeded derivative-free minimisation over the unit cube [0, 1]^dims.

    `start` (the configured values) is evaluated first, then `n_init` Latin-hypercube
    points, then a compass search from the best point so far: each coordinate +/- step,
    move to the first improvement, halve the step when none improves, stop below
    `min_step` or at `max_evaluations`. Points are clipped to the cube and never
    evaluated twice; `start_evaluation`, if given, is the known result at `start` (it is
    recorded, not re-run).
    """
    if dims < 1:
        raise ParameterError("dims", f"must be >= 1, got {dims}")
    if max_evaluations < 1:
        raise ParameterError("max_evaluations", f"must be >= 1, got {max_evaluations}")
    rng = np.random.default_rng(seed)
    run = _Evaluations(evaluate, max_evaluations, callback)
    points = []
    if start is not None:
        start = np.clip(np.asarray(start, dtype=float), 0.0, 1.0)
        if start_evaluation is not None:
            run.record(start, start_evaluation)
        points.append(start)
    points += list(latin_hypercube(n_init, dims, rng))
    best_x, best_ev = None, None
    for x in points:
        ev = run(x)
        if ev is not None and _better(ev, best_ev):
            best_x, best_ev = np.clip(x, 0.0, 1.0), ev
    if best_x is not None and best_ev is not None:
        _compass_search(run, best_x, best_ev, dims, initial_step, min_step)
    return run.result


class _Evaluations:
    """The evaluations of `minimise`: each point of the unit cube (to 9 decimals) run
    once, at most `limit` runs, recorded in order in `result` and passed to `callback`."""

    def __init__(
        self,
        evaluate: Callable[[np.ndarray], Evaluation],
        limit: int,
        callback: Callable[[int, np.ndarray, Evaluation], None] | None,
    ) -> None:
        self.evaluate = evaluate
        self.limit = limit
        self.callback = callback
        self.result = SearchResult()
        self.seen: dict[tuple[float, ...], Evaluation] = {}

    @property
    def exhausted(self) -> bool:
        return len(self.result.evaluations) >= self.limit

    def record(self, x: np.ndarray, ev: Evaluation) -> None:
        """Keep `ev` as the result at `x` (in the cube)."""
        self.seen[tuple(np.round(x, 9))] = ev
        self.result.evaluations.append(ev)

    def __call__(self, x: np.ndarray) -> Evaluation | None:
        """The result at `x` (clipped to the cube): the known one, a new run, or None
        once the runs are exhausted."""
        x = np.clip(np.asarray(x, dtype=float), 0.0, 1.0)
        known = self.seen.get(tuple(np.round(x, 9)))
        if known is not None:
            return known
        if self.exhausted:
            return None
        ev = self.evaluate(x)
        self.record(x, ev)
        if self.callback is not None:
            self.callback(len(self.result.evaluations), x, ev)
        return ev


def _better(a: Evaluation, b: Evaluation | None) -> bool:
    """`a` beats `b` (None: nothing yet): feasible first, then the lower cost."""
    return b is None or (not a.feasible, a.cost) < (not b.feasible, b.cost)


def _compass_search(
    run: _Evaluations,
    best_x: np.ndarray,
    best_ev: Evaluation,
    dims: int,
    step: float,
    min_step: float,
) -> None:
    """The compass search of `minimise` from `best_x`: each of the `dims` coordinates
    +/- `step`, move to the first improvement, halve the step when none improves, until
    it is below `min_step` or the runs are exhausted."""
    while step >= min_step and not run.exhausted:
        moved = False
        for d in range(dims):
            for sign in (1.0, -1.0):
                trial = best_x.copy()
                trial[d] = min(1.0, max(0.0, trial[d] + sign * step))
                if np.allclose(trial, best_x):
                    continue
                ev = run(trial)
                if ev is None:
                    break
                if _better(ev, best_ev):
                    best_x, best_ev, moved = trial, ev, True
                    break
            if moved:
                break
        if not moved:
            step /= 2.0


def with_values(config: Any, values: Mapping[str, float]) -> Any:
    """Copy of a `ControllerConfig` with ``{"section.key": value}`` applied (validated)."""
    sections: dict[str, dict[str, float]] = {}
    for name, value in values.items():
        if name.startswith("_"):
            continue
        section, key = name.split(".", 1)
        sections.setdefault(section, {})[key] = value
    changes = {s: replace_params(config.section(s), **kv) for s, kv in sections.items()}
    return config.replace_sections(changes)


@dataclass
class TuningResult:
    """Outcome of `tune` for one controller."""

    controller: str
    parameters: tuple[TunableParameter, ...]
    search: SearchResult
    default: Evaluation
    best: Evaluation

    @property
    def improved(self) -> bool:
        """Feasible and at least 1 % lower J than the configured values."""
        return self.best.feasible and (
            not self.default.feasible or self.best.cost < 0.99 * self.default.cost
        )

    @property
    def tuned_values(self) -> dict[str, float]:
        return {p.name: self.best.values[p.name] for p in self.parameters}


def scenario_terms(
    controller: str,
    scenario: Any,
    values: Mapping[str, float],
    objective: Objective,
    corners: Sequence[Mapping[str, float]],
    simulate_fn: Callable[..., Any] | None = None,
) -> tuple[float, float, bool] | str:
    """One scenario of a candidate: (worst-rig error fraction, worst-rig TV, feasible), or
    the message of a rejected parameter (e.g. K T > 1 in the discrete law). A task of its
    own (`rollservo_sim.cluster`): picklable arguments, small result."""
    if simulate_fn is None:
        from rollservo_sim.simulator import simulate

        simulate_fn = simulate
    try:
        run_scn = dataclasses.replace(
            scenario, controllers=with_values(scenario.controllers, values)
        )
        series = simulate_fn(run_scn, controller, plants=robust_plants(scenario.plant, corners))
    except (ParameterError, ValueError) as exc:
        return str(exc)
    amp = error_scale_m(
        abs(scenario.reference.amplitude_m) if scenario.reference.kind != "constant" else 0.0
    )
    worst_err, worst_tv, feasible = 0.0, 0.0, True
    for ts in series:
        err, tv, ok = objective.rig_terms(
            ts.t,
            ts["x"] - ts["x_d"],
            ts["u"],
            amp,
            scenario.run.settle_time_s,
            scenario.run.control_period_s,
        )
        worst_err, worst_tv = max(worst_err, err), max(worst_tv, tv)
        feasible = feasible and ok
    return worst_err, worst_tv, feasible


def evaluate_candidate(
    controller: str,
    scenarios: Sequence[Any],
    values: Mapping[str, float],
    objective: Objective,
    *,
    corners: Sequence[Mapping[str, float]] = ROBUST_CORNERS,
    simulate_fn: Callable[..., Any] | None = None,
    run: Callable[[Callable[..., Any], Sequence[tuple]], list[Any]] | None = None,
) -> Evaluation:
    """Run `controller` with `values` on every scenario x robust rig.

    ``error_fraction`` and ``control_tv_per_s`` are the scenario means of the worst rig;
    ``note`` lists the worst-rig error of each scenario (% of amplitude). A reference
    without amplitude (constant) is scaled by 1 mm. `run` (from
    `rollservo_sim.cluster.task_runner`) runs the scenarios, e.g. as parallel Dask tasks;
    default one after the other here.
    """
    args = [
        (controller, scn, dict(values), objective, tuple(corners), simulate_fn)
        for scn in scenarios
    ]
    terms = run(scenario_terms, args) if run is not None else [scenario_terms(*a) for a in args]
    rejected = [t for t in terms if isinstance(t, str)]
    if rejected:
        return Evaluation(dict(values), math.inf, False, note=f"rejected: {rejected[0]}")
    scored = [t for t in terms if not isinstance(t, str)]
    errs = [t[0] for t in scored]
    tvs = [t[1] for t in scored]
    feasible = all(t[2] for t in scored)
    err, tv = float(np.mean(errs)), float(np.mean(tvs))
    return Evaluation(
        dict(values),
        objective.cost(err, tv, feasible),
        feasible,
        err,
        tv,
        note=" ".join(f"{100 * e:.3g}%" for e in errs),
    )


def tune(
    controller: str,
    scenarios: Sequence[Any],
    *,
    objective: Objective = Objective(),
    seed: int = 0,
    n_init: int = 6,
    max_evaluations: int = 24,
    parameters: Sequence[TunableParameter] | None = None,
    corners: Sequence[Mapping[str, float]] = ROBUST_CORNERS,
    callback: Callable[[int, Evaluation], None] | None = None,
    simulate_fn: Callable[..., Any] | None = None,
    scheduler: str | None = None,
) -> TuningResult:
    """Tune `controller`'s `TUNABLE` gains on `scenarios` (their controller config is the
    starting point); see the module docstring for the procedure. With `scheduler` (a Dask
    scheduler address) each candidate's scenarios run as parallel tasks on that cluster;
    the search and its result are the same."""
    from rollservo_sim.cluster import task_runner

    params = tuple(parameters if parameters is not None else tunable_parameters(controller))
    base = scenarios[0].controllers
    current = {p.name: float(getattr(base.section(p.section), p.key)) for p in params}
    start = np.array([p.unit(current[p.name]) for p in params])
    inside = all(p.low <= current[p.name] <= p.high for p in params)
    with task_runner(scheduler) as run:

        def evaluate(x: np.ndarray) -> Evaluation:
            values = {p.name: p.value(u) for p, u in zip(params, x)}
            return evaluate_candidate(
                controller,
                scenarios,
                values,
                objective,
                corners=corners,
                simulate_fn=simulate_fn,
                run=run,
            )

        # the configured values are evaluated as they are (even outside the search box)
        default = evaluate_candidate(
            controller,
            scenarios,
            current,
            objective,
            corners=corners,
            simulate_fn=simulate_fn,
            run=run,
        )
        default.note = f"configured {default.note}"
        if callback is not None:
            callback(1, default)
        search = minimise(
            evaluate,
            len(params),
            start=start,
            start_evaluation=default if inside else None,
            seed=seed,
            n_init=n_init,
            max_evaluations=max_evaluations,
            callback=None
            if callback is None
            else (lambda i, _x, ev: callback(i + (0 if inside else 1), ev)),
        )
    best = search.best
    if (default.feasible, -default.cost) > (best.feasible, -best.cost):
        best = default
    return TuningResult(controller, params, search, default, best)


# ----------------------------------------------------------------------------------------
# Writing tuned values into a params file, keeping its layout and comments
# ----------------------------------------------------------------------------------------


def format_value(value: float) -> str:
    """Four significant digits, always a YAML float (``150.0``, ``2.35e-05``)."""
    text = f"{value:.4g}"
    if "e" in text:
        mant, exp = text.split("e")
        if "." not in mant:
            mant += ".0"
        return f"{mant}e{int(exp):+03d}"
    return text if "." in text else text + ".0"


def update_params_text(
    text: str, values: Mapping[str, float], *, root: str = "controllers"
) -> str:
    """Set ``root.section.key`` values in a params-file text; comments and layout kept
    (a round trip through ruamel.yaml: untouched lines come back byte for byte).

    A key missing from an existing section is added as its first entry; a missing section
    raises `ParameterError` (this only edits, it does not restructure the file).
    """
    import io

    from ruamel.yaml import YAML

    yaml = YAML()  # round-trip mode
    yaml.width = 4096  # never re-wrap a long line
    # new values as `format_value` writes them (a float to YAML 1.1 readers too: "2.35e-05"
    # without a dot is a string to PyYAML)
    yaml.representer.add_representer(
        float, lambda rep, v: rep.represent_scalar("tag:yaml.org,2002:float", format_value(v))
    )
    doc = yaml.load(text)
    node = None
    for params in (doc or {}).values():  # "/**" or a node name
        ros = params.get("ros__parameters") if isinstance(params, Mapping) else None
        if isinstance(ros, Mapping) and root in ros:
            node = ros[root]
            break
    if node is None:
        raise ParameterError(root, "section not found in the params file")
    for name, value in values.items():
        section, key = name.split(".", 1)
        if not isinstance(node.get(section), Mapping):
            raise ParameterError(section, "section not found in the params file")
        if key in node[section]:
            node[section][key] = float(value)
        else:
            node[section].insert(0, key, float(value))
    out = io.StringIO()
    yaml.dump(doc, out)
    return out.getvalue()


def write_tuned_values(path: str | Path, values: Mapping[str, float]) -> None:
    """Rewrite `path` with `values` (see `update_params_text`); atomic replace."""
    path = Path(path)
    new = update_params_text(path.read_text(encoding="utf-8"), values)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(new, encoding="utf-8")
    tmp.replace(path)
