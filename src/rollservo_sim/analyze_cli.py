"""Margins and frequency responses of the rig's loops (`rollservo_sim.linear`).

    rollservo-analyze margins                              # every scenario x controller
    rollservo-analyze margins --scenario strip_entry --controller ntsmc_adrc --json m.json
    rollservo-analyze plot --scenario strip_entry --out figures/   # Bode and Nyquist
    rollservo-analyze freqresp --controller ladrc --plot fr.png    # identification, offline

``margins`` linearises each loop at its scenario's operating point (ZOH plant with its RK4
sub-steps, transducer and command delays, observer and law) and prints gain, phase and
delay margins, crossover, peak ``|S|``, bandwidth and stiffness. ``freqresp`` runs a scenario
with multisine excitation offline and sets its measured responses against the prediction
(the same as ``rollservo-bag freqresp`` for a rig's bag). Exit 2 on a bad argument or
config, naming it.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Any

from rollservo_controller.controllers import available_controllers
from rollservo_core.errors import ConfigError, ParameterError
from rollservo_sim.linear import NotLinearisable, frequency_grid, linearise, margins
from rollservo_sim.metrics import write_metrics_json
from rollservo_sim.scenario import Scenario, list_scenarios, load_scenario

EXIT_OK, EXIT_ERROR = 0, 2
IDENTIFICATION = "identification"


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="rollservo-analyze",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument(
        "--plant-file",
        type=Path,
        metavar="YAML",
        help="the plant's params file instead of config/plant.yaml (rollservo-bag identify)",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    mar = sub.add_parser(
        "margins", parents=[common], help="stability margins of every loop, as a table"
    )
    mar.add_argument(
        "--scenario",
        action="append",
        help="scenario name or YAML path (repeat; default: every shipped scenario)",
    )
    mar.add_argument("--controller", default="all", help="a controller, or all (default)")
    mar.add_argument("--json", type=Path, metavar="FILE", help="write the margins as JSON")
    mar.add_argument("--markdown", action="store_true", help="print a Markdown table")
    plot = sub.add_parser(
        "plot", parents=[common], help="Bode (L, S, T) and Nyquist figures of the loops"
    )
    plot.add_argument("--scenario", required=True, help="scenario name or YAML path")
    plot.add_argument("--controller", default="all", help="a controller, or all (default)")
    plot.add_argument("--out", type=Path, required=True, metavar="DIR", help="PNG directory")
    fr = sub.add_parser(
        "freqresp",
        parents=[common],
        help="measured (offline run) against predicted closed-loop responses",
    )
    fr.add_argument("--scenario", default=IDENTIFICATION, help="default: identification")
    fr.add_argument("--controller", required=True, help="a controller")
    fr.add_argument("--json", type=Path, metavar="FILE", help="write every line as JSON")
    fr.add_argument("--plot", type=Path, metavar="PNG", help="measured over predicted")
    fr.add_argument("--min-coherence", type=float, default=0.9)
    return parser


def _controllers(choice: str) -> list[str]:
    known = available_controllers()
    if choice == "all":
        return list(known)
    if choice not in known:
        raise ConfigError(f"unknown controller {choice!r}; choose one of {', '.join(known)}")
    return [choice]


def margin_rows(scenarios: list[Scenario], controllers: list[str]) -> list[dict[str, Any]]:
    """One row per (scenario, controller): the `Margins`, or why there are none."""
    rows = []
    for scenario in scenarios:
        for name in controllers:
            row: dict[str, Any] = {"scenario": scenario.name, "controller": name}
            try:
                loop = linearise(scenario, name)
            except NotLinearisable as err:
                rows.append({**row, "linearised": False, "notes": [str(err)]})
                continue
            rows.append(
                {**row, "linearised": True, **margins(loop).as_dict(), "notes": list(loop.notes)}
            )
    return rows


COLUMNS = (
    ("gain_margin_db", "GM dB", 1.0, ".1f"),
    ("gain_margin_frequency_hz", "at Hz", 1.0, ".0f"),
    ("gain_reduction_margin_db", "GR dB", 1.0, ".1f"),
    ("phase_margin_deg", "PM deg", 1.0, ".1f"),
    ("crossover_frequency_hz", "at Hz", 1.0, ".1f"),
    ("delay_margin_periods", "DM T", 1.0, ".2f"),
    ("peak_sensitivity", "peak S", 1.0, ".2f"),
    ("bandwidth_hz", "BW Hz", 1.0, ".0f"),
    ("stiffness_n_per_m", "k 0.1Hz GN/m", 1e-9, ".3g"),
)


def format_margins(rows: list[dict[str, Any]], *, markdown: bool = False) -> str:
    """The rows as a text or Markdown table (a loop that does not linearise: a dash and
    its reason below; a note marks ``*``)."""
    head = ["scenario", "controller"] + [c[1] for c in COLUMNS]
    body, notes = [], []
    for row in rows:
        mark = ""
        if row["notes"]:
            notes.append(f"{row['scenario']} / {row['controller']}: {row['notes'][0]}")
            mark = f" [{len(notes)}]"
        cells = [row["scenario"], row["controller"] + mark]
        for key, _, scale, fmt in COLUMNS:
            v = row.get(key)
            if v is None:
                cells.append("-")
            elif isinstance(v, float) and not math.isfinite(v):
                cells.append("inf" if v > 0 else ("-inf" if v < 0 else "-"))
            else:
                cells.append(format(v * scale, fmt))
        body.append(cells)
    if markdown:
        lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        lines += ["| " + " | ".join(c) + " |" for c in body]
    else:
        widths = [max(len(r[i]) for r in [head] + body) for i in range(len(head))]
        lines = ["  ".join(c.rjust(w) for c, w in zip(r, widths)) for r in [head] + body]
    lines += [""] + [f"[{i}] {n}" for i, n in enumerate(notes, 1)] if notes else []
    return "\n".join(lines)


def _margins(args: argparse.Namespace) -> int:
    names = args.scenario or list_scenarios()
    scenarios = [load_scenario(s, plant_file=args.plant_file) for s in names]
    rows = margin_rows(scenarios, _controllers(args.controller))
    print(format_margins(rows, markdown=args.markdown))
    if args.json:
        write_metrics_json(rows, args.json)
    return EXIT_OK


def _plot(args: argparse.Namespace) -> int:
    from rollservo_sim.loop_plots import plot_bode, plot_nyquist

    scenario = load_scenario(args.scenario, plant_file=args.plant_file)
    f = frequency_grid(scenario.run.control_period_s, 800)
    responses = {}
    for name in _controllers(args.controller):
        try:
            responses[name] = linearise(scenario, name).response(f)
        except NotLinearisable as err:
            print(f"skipped {name}: {err}", file=sys.stderr)
    args.out.mkdir(parents=True, exist_ok=True)
    title = f"{scenario.name}: loop cut at the valve"
    for path in (
        plot_bode(responses, args.out / f"{scenario.name}_bode.png", title=title),
        plot_nyquist(responses, args.out / f"{scenario.name}_nyquist.png", title=title),
    ):
        print(f"wrote {path}")
    return EXIT_OK


def write_check(result, json_path: Path | None, plot_path: Path | None) -> None:
    """Print a `rollservo_sim.freqresp.FrequencyCheck`; write its JSON and figure."""
    from rollservo_sim.freqresp import agreement_lines

    print("\n".join(agreement_lines(result)))
    if json_path:
        write_metrics_json(result.as_dict(), json_path)
    if plot_path:
        from rollservo_sim.loop_plots import plot_measured

        f = frequency_grid(result.loop.period_s, 400, lowest_hz=0.5)
        plot_measured(
            result.measured,
            result.loop.response(f),
            plot_path,
            title=f"{result.loop.scenario} / {result.loop.controller_name}",
            min_coherence=result.min_coherence,
        )
        print(f"wrote {plot_path}")


def _freqresp(args: argparse.Namespace) -> int:
    from rollservo_sim.freqresp import check
    from rollservo_sim.simulator import simulate

    scenario = load_scenario(args.scenario, plant_file=args.plant_file)
    name = _controllers(args.controller)[0]
    result = check(simulate(scenario, name)[0], scenario, name, min_coherence=args.min_coherence)
    write_check(result, args.json, args.plot)
    return EXIT_OK


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; return the exit code."""
    from rollservo_sim.freqresp import ExcitationError

    args = _parser().parse_args(argv)
    handlers = {"margins": _margins, "plot": _plot, "freqresp": _freqresp}
    try:
        return handlers[args.command](args)
    except (ConfigError, ParameterError, ExcitationError, NotLinearisable) as err:
        print(f"error: {err}", file=sys.stderr)
        return EXIT_ERROR
    except OSError as err:
        print(f"error: {err.filename}: {err.strerror}", file=sys.stderr)
        return EXIT_ERROR


if __name__ == "__main__":
    sys.exit(main())
