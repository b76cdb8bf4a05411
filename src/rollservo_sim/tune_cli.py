"""Tune every controller the same way and write the tuned gains into config/controllers.yaml.

The procedure is `rollservo_sim.tuning` (module docstring): 1-3 bandwidth-type gains per
controller, a seeded Latin-hypercube + compass search on the tuning scenarios
(``config/scenarios/tuning_*.yaml``, never used for evaluation), each candidate run on the
nominal plant and four corners of the sweep's uncertainty box, objective ``max |e| after
settle / amplitude + 1e-4 s * control TV`` (worst rig, mean over the three tuning
scenarios), constrained to stable runs. Gains are written only when the tuned values are
feasible and lower the objective by >= 1 %. Afterwards the evaluation scenarios are run with
the configured ("before") and tuned ("after") gains and both are printed, so a tuned result
that is worse on them is visible.

    rollservo-tune                       # all controllers, write config/controllers.yaml
    rollservo-tune --controller ladrc    # one controller
    rollservo-tune --dry-run             # search and report, write nothing
"""

from __future__ import annotations

import argparse
import math
import shutil
import sys
import tempfile
import time
from pathlib import Path

from rollservo_controller.controllers import available_controllers
from rollservo_core.config import CONFIG_DIR
from rollservo_core.errors import ConfigError, ParameterError
from rollservo_sim.metrics import compute_metrics, error_scale_m, write_metrics_json
from rollservo_sim.scenario import load_scenario
from rollservo_sim.simulator import simulate
from rollservo_sim.tuning import (
    tunable_parameters,
    TUNING_SCENARIOS,
    Evaluation,
    Objective,
    TuningResult,
    format_value,
    tune,
    write_tuned_values,
)

EVALUATION_SCENARIOS = (
    "no_load_sine",
    "no_load_step",
    "load_noise",
    "roll_eccentricity",
    "strip_entry",
)


def _fmt_values(values: dict[str, float]) -> str:
    return "  ".join(f"{k}={format_value(v)}" for k, v in values.items())


def _evaluate(controllers: list[str], config_file: Path) -> dict[tuple[str, str], dict]:
    rows = {}
    for name in EVALUATION_SCENARIOS:
        scenario = load_scenario(name, controllers_file=config_file)
        for c in controllers:
            rows[(name, c)] = compute_metrics(simulate(scenario, c)[0])
    return rows


def _cell(m: dict, key: str, scale: float = 1.0) -> str:
    v = m.get(key)
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return f"{v * scale:.3g}"


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="rollservo-tune",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "--controller",
        default="all",
        help="a controller (built-in or an installed plugin), or all (default)",
    )
    parser.add_argument(
        "--config",
        type=Path,
        default=CONFIG_DIR / "controllers.yaml",
        help="controllers params file to start from and write into",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--max-evals",
        type=int,
        default=30,
        help="objective evaluations per controller (incl. the configured)",
    )
    parser.add_argument("--n-init", type=int, default=8, help="Latin-hypercube points")
    parser.add_argument(
        "--tv-weight",
        type=float,
        default=Objective().tv_weight_s,
        help="objective weight of the control TV, s (fraction of amplitude per 1/s)",
    )
    parser.add_argument("--dry-run", action="store_true", help="do not write the config")
    parser.add_argument(
        "--no-evaluate",
        action="store_true",
        help="skip the before/after run on the evaluation scenarios",
    )
    parser.add_argument("--report-json", type=Path, help="write the search history as JSON")
    parser.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="run each candidate's tuning scenarios as parallel tasks on the "
        "Dask distributed scheduler at ADDRESS (e.g. tcp://host:8786)",
    )
    return parser


def _controllers(choice: str) -> list[str] | None:
    """The controllers `--controller` names (``all``: every available one that names
    tuning parameters); None (said why on stderr) if the one named has none."""
    if choice == "all":
        return [name for name in available_controllers() if tunable_parameters(name)]
    if not tunable_parameters(choice):
        known = [name for name in available_controllers() if tunable_parameters(name)]
        print(
            f"error: no tuning parameters for controller {choice!r}; choose one of "
            f"{', '.join(known)}",
            file=sys.stderr,
        )
        return None
    return [choice]


def _show(i: int, ev: Evaluation) -> None:
    """Print evaluation `i` of the search (the `tune` callback)."""
    vals = {k: v for k, v in ev.values.items() if not k.startswith("_")}
    err = ev.error_fraction * 100.0
    print(
        f"  #{i:2d}  {_fmt_values(vals)}  J = {ev.cost:.4g}  "
        f"(max e {err:.3g} %, TV {ev.control_tv_per_s:.3g}/s, "
        f"{'feasible' if ev.feasible else 'INFEASIBLE'}) {ev.note}",
        flush=True,
    )


def _tune_all(
    names: list[str], config_file: Path, objective: Objective, args: argparse.Namespace
) -> list[dict]:
    """Tune each controller in turn (`_tune_one`); their report entries."""
    start = time.perf_counter()
    report = [_tune_one(name, config_file, objective, args) for name in names]
    print(f"\ntuning wall time {time.perf_counter() - start:.1f} s")
    return report


def _tune_one(
    name: str, config_file: Path, objective: Objective, args: argparse.Namespace
) -> dict:
    """Search `name`'s gains on the tuning scenarios, print the outcome, write the tuned
    values into `config_file` if they improved (and not ``--dry-run``); its report entry."""
    scenarios = [load_scenario(s, controllers_file=config_file) for s in TUNING_SCENARIOS]
    print(
        f"\n== {name}: "
        + ", ".join(
            f"{p.name} in [{format_value(p.low)}, {format_value(p.high)}]"
            for p in tunable_parameters(name)
        )
        + f"  (tuning scenarios {', '.join(TUNING_SCENARIOS)}, "
        f"5 rigs each, seed {args.seed})",
        flush=True,
    )
    start = time.perf_counter()
    result = tune(
        name,
        scenarios,
        objective=objective,
        seed=args.seed,
        n_init=args.n_init,
        max_evaluations=args.max_evals,
        callback=_show,
        scheduler=args.scheduler,
    )
    wall = time.perf_counter() - start
    verdict = "improved" if result.improved else "kept configured values"
    print(
        f"  -> {verdict}: J {result.default.cost:.4g} -> {result.best.cost:.4g}  "
        f"{_fmt_values(result.tuned_values)}  "
        f"({len(result.search.evaluations)} evaluations, {wall:.1f} s)"
    )
    written = bool(result.improved and not args.dry_run)
    if written:
        write_tuned_values(config_file, result.tuned_values)
        print(f"  wrote {config_file}")
    return _report_entry(name, result, written, wall)


def _report_entry(name: str, result: TuningResult, written: bool, wall: float) -> dict:
    """What ``--report-json`` keeps of one controller's tuning."""
    return {
        "controller": name,
        "improved": result.improved,
        "written": written,
        "configured": result.default.values,
        "configured_cost": result.default.cost,
        "tuned": result.tuned_values,
        "tuned_cost": result.best.cost,
        "tuned_feasible": result.best.feasible,
        "wall_time_s": wall,
        "history": [
            {
                "values": ev.values,
                "cost": ev.cost,
                "feasible": ev.feasible,
                "error_fraction": ev.error_fraction,
                "control_tv_per_s": ev.control_tv_per_s,
            }
            for ev in result.search.evaluations
        ],
    }


def _tuned_file(config_file: Path, before: Path, report: list[dict], dry_run: bool) -> Path:
    """The params file with the tuned gains: `config_file` (written by `_tune_one`), or
    with ``--dry-run`` a copy of `before` with what would have been written."""
    if not dry_run:
        return config_file
    after_file = before.with_name("controllers_tuned.yaml")
    shutil.copyfile(before, after_file)
    for r in report:
        if r["improved"]:
            write_tuned_values(after_file, r["tuned"])
    return after_file


def _compare(names: list[str], before: Path, after: Path, report: list[dict]) -> None:
    """Run the evaluation scenarios with the `before` and `after` params files, print both
    per scenario and controller, and add them to the controllers' report entries."""
    old = _evaluate(names, before)
    new = _evaluate(names, after)
    print(
        "\nevaluation scenarios, before -> after (max |e| after settle in um and % "
        "of amplitude, control TV in 1/s, step settle in s / overshoot in %):"
    )
    for (scn, c), m0 in old.items():
        m1 = new[(scn, c)]
        print(_comparison(scn, c, m0, m1))
        for r in report:
            if r["controller"] == c:
                r.setdefault("evaluation", {})[scn] = {"before": m0, "after": m1}


def _comparison(scn: str, c: str, m0: dict, m1: dict) -> str:
    """One line of `_compare`: before -> after metrics, WORSE if the error grew (by > 5 %
    and by more than 0.01 % of the amplitude)."""
    key = "max_abs_error_after_settle"
    line = (
        f"  {scn:17s} {c:17s} e {_cell(m0, key + '_m', 1e6)} -> "
        f"{_cell(m1, key + '_m', 1e6)} um ({_cell(m0, key + '_pct')} -> "
        f"{_cell(m1, key + '_pct')} %)   TV "
        f"{_cell(m0, 'control_tv_per_s')} -> {_cell(m1, 'control_tv_per_s')}"
    )
    if "settle_time_s" in m0:
        line += (
            f"   settle {_cell(m0, 'settle_time_s')} -> "
            f"{_cell(m1, 'settle_time_s')} s, overshoot "
            f"{_cell(m0, 'overshoot', 100)} -> {_cell(m1, 'overshoot', 100)}"
            " %"
        )
    e0 = m0["max_abs_error_after_settle_m"]
    e1 = m1["max_abs_error_after_settle_m"]
    worse = e1 > 1.05 * e0 and e1 - e0 > 1e-4 * error_scale_m(m0["amplitude_m"])
    return line + ("   WORSE" if worse else "")


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    names = _controllers(args.controller)
    if names is None:
        return 2
    objective = Objective(tv_weight_s=args.tv_weight)
    config_file = args.config.resolve()
    if not config_file.is_file():
        print(f"error: --config {args.config}: no such file", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory(prefix="rollservo_tune_") as tmp:
        before = Path(tmp) / "controllers_before.yaml"
        shutil.copyfile(config_file, before)
        try:
            report = _tune_all(names, config_file, objective, args)
            if not args.no_evaluate:
                tuned = _tuned_file(config_file, before, report, args.dry_run)
                _compare(names, before, tuned, report)
        except (ConfigError, ParameterError) as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
    if args.report_json:
        write_metrics_json(report, args.report_json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
