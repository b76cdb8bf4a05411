"""rollservo: run the hydraulic gap-control rig (``rollservo-rig``, ``python run_rig.py``).

``rollservo-rig`` starts the ROS 2 plant and controller nodes as processes, runs the
default scenario in real time and prints the metrics of what the nodes published.
``--offline`` runs the same plant and controller code without middleware, in simulated
time, as fast as possible. ``--controller external`` runs the rig without a controller of
ours: an outside node (any language) answers the position samples
(docs/guide/external_controller.md).
"""

from __future__ import annotations

import argparse
import os
import sys

from rollservo_controller.controllers import DEFAULT_CONTROLLER, available_controllers
from rollservo_core.errors import ConfigError, ParameterError
from rollservo_msgs_util import DEFAULT_EXECUTOR, EXECUTORS, MAX_DOMAIN_ID
from rollservo_msgs_util.rig.external import (
    DEFAULT_EXTERNAL_TIMEOUT_S,
    EXTERNAL_CONTROLLER,
    MAX_EXTERNAL_TIMEOUT_S,
    token_problem,
)
from rollservo_msgs_util.rig.health import HealthLimits
from rollservo_sim.scenario import DEFAULT_SCENARIO, MAX_DURATION_S


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="run_rig.py",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "--scenario",
        default=DEFAULT_SCENARIO,
        help=f"name in config/scenarios/ or path to a scenario YAML (default "
        f"{DEFAULT_SCENARIO}); with --lockstep also several separated by commas, or 'all'",
    )
    parser.add_argument(
        "--controller",
        default=DEFAULT_CONTROLLER,
        help="a built-in controller or an installed plugin (--list-controllers); several "
        "separated by commas, or 'all', offline and in lockstep; or 'external' (the ROS rig "
        "without a controller of ours: an outside node answers the position samples; "
        "needs ROLLSERVO_COMMAND_TOKEN, see docs/guide/external_controller.md)",
    )
    parser.add_argument(
        "--plant-file",
        metavar="YAML",
        help="the plant's params file instead of config/plant.yaml (every mode), e.g. one "
        "written by rollservo-bag identify --write-plant; the scenario's plant overrides apply "
        "on top",
    )
    parser.add_argument(
        "--list-controllers",
        action="store_true",
        help="list the controllers, built-in and installed plugins, with where they come from",
    )
    parser.add_argument(
        "--duration",
        type=float,
        default=None,
        metavar="S",
        help="override the scenario duration, s",
    )
    parser.add_argument("--metrics-json", metavar="FILE", help="write the metrics as JSON")
    parser.add_argument(
        "--offline",
        action="store_true",
        help="run the core without ROS (simulated time, as fast as possible)",
    )
    parser.add_argument("--plots", metavar="DIR", help="offline: write PNG figures to DIR")
    parser.add_argument(
        "--sweep",
        type=int,
        metavar="N",
        help="offline: Monte-Carlo robustness sweep over N seeded draws of "
        "plant uncertainty (rollservo_sim.sweep); summary JSON via "
        "--metrics-json, error-distribution PNGs via --plots",
    )
    parser.add_argument(
        "--sweep-seed",
        type=int,
        default=0,
        metavar="SEED",
        help="seed of the sweep's plant draws (default 0)",
    )
    parser.add_argument(
        "--sweep-chunk",
        type=int,
        default=50,
        metavar="K",
        help="rigs simulated per batch in the sweep (memory; default 50)",
    )
    parser.add_argument(
        "--sweep-workers",
        type=int,
        default=None,
        metavar="W",
        help="worker processes of the sweep (default: usable CPUs, max 4)",
    )
    parser.add_argument(
        "--scheduler",
        default=None,
        metavar="ADDRESS",
        help="offline sweep: run its chunks on the Dask distributed scheduler "
        "at ADDRESS (e.g. tcp://host:8786) instead of local processes",
    )
    rig = parser.add_argument_group("ROS 2 rig (without --offline)")
    rig.add_argument(
        "--domain-id",
        type=int,
        default=int(os.environ.get("ROS_DOMAIN_ID", 0)),
        help="ROS_DOMAIN_ID of the rig's processes (isolates concurrent rigs)",
    )
    rig.add_argument(
        "--lockstep",
        action="store_true",
        help="simulated time over ROS: the plant waits for each answer, /clock "
        "and use_sim_time on every node; as fast as the loop allows, and "
        "the metrics equal --offline",
    )
    rig.add_argument(
        "--executor",
        choices=EXECUTORS,
        default=DEFAULT_EXECUTOR,
        help="rclpy executor of the nodes (docs/guide/rig.md: why events)",
    )
    rig.add_argument(
        "--rt-priority",
        type=int,
        default=20,
        choices=range(0, 99),
        metavar="0..98",
        help="SCHED_FIFO priority of the loop threads of plant and controller "
        "(0: normal scheduler; falls back to it with a warning when not "
        "permitted; a watchdog demotes a thread that spins)",
    )
    rig.add_argument(
        "--foxglove",
        type=int,
        nargs="?",
        const=8765,
        default=None,
        metavar="PORT",
        help="live view: relay every rig topic to a Foxglove WebSocket server "
        "on localhost:PORT (default 8765; 0: any free port); in "
        "Foxglove: Open connection > Foxglove WebSocket, then import "
        "docs/foxglove_layout.json",
    )
    rig.add_argument(
        "--external-timeout",
        type=float,
        default=None,
        metavar="S",
        help=f"--controller {EXTERNAL_CONTROLLER}: how long to wait, once the rig's nodes "
        "are ready, for an outside node that subscribes /rollservo/position and "
        "publishes /rollservo/valve_command (else exit 1; default "
        f"{DEFAULT_EXTERNAL_TIMEOUT_S:g} s)",
    )
    rig.add_argument("--log-dir", help="write node logs here instead of the terminal")
    rig.add_argument(
        "--bag-dir",
        default="bags",
        metavar="DIR",
        help="record every topic to DIR/<scenario>-<timestamp>/ (rosbag2 MCAP; "
        "default bags/); a failed recording exits 3",
    )
    rig.add_argument(
        "--no-record",
        action="store_true",
        help="keep no bag (the run is recorded to a temporary directory for "
        "the metrics and deleted at exit)",
    )
    rig.add_argument(
        "--max-loop-faults",
        type=float,
        default=HealthLimits.max_loop_fault_fraction,
        metavar="FRACTION",
        help="stale commands + samples the controller missed, as a fraction "
        "of the plant ticks, above which the run is untrustworthy "
        f"(exit 4; default {HealthLimits.max_loop_fault_fraction:g})",
    )
    return parser


def run_offline(args: argparse.Namespace) -> int:
    from rollservo_sim.metrics import compute_metrics, format_table, write_metrics_json
    from rollservo_sim.scenario import load_scenario
    from rollservo_sim.simulator import simulate

    scenario = load_scenario(args.scenario, plant_file=args.plant_file)
    names = (
        list(available_controllers()) if args.controller == "all" else args.controller.split(",")
    )
    if args.sweep is not None:
        from rollservo_sim.sweep import main_sweep

        return main_sweep(
            scenario,
            names,
            draws=args.sweep,
            seed=args.sweep_seed,
            chunk=args.sweep_chunk,
            duration_s=args.duration,
            workers=args.sweep_workers,
            scheduler=args.scheduler,
            metrics_json=args.metrics_json,
            plots=args.plots,
        )
    series = [simulate(scenario, name, duration_s=args.duration)[0] for name in names]
    rows = [compute_metrics(ts) for ts in series]
    print(
        f"scenario {scenario.name} ({scenario.run.description}), offline, "
        f"T = {scenario.run.control_period_s * 1e3:g} ms"
    )
    print(format_table(rows))
    if args.metrics_json:
        write_metrics_json(rows[0] if len(rows) == 1 else rows, args.metrics_json)
    if args.plots:
        from rollservo_sim.plots import plot_comparison

        for path in plot_comparison(series, args.plots):
            print(f"wrote {path}")
    return 0


def controller_listing() -> str:
    """One line per controller: its name and where it comes from (a plugin that cannot be
    used, and why)."""
    from rollservo_controller import plugins
    from rollservo_controller.controllers import CONTROLLERS

    lines = [f"{name:18s} built-in" for name in CONTROLLERS]
    for entry in plugins.installed(CONTROLLERS):
        description = entry.plugin.description if entry.plugin is not None else ""
        state = (
            f"plugin from {entry.origin}" if entry.error is None else f"NOT USABLE, {entry.error}"
        )
        lines.append(f"{entry.name:18s} {state}" + (f": {description}" if description else ""))
    return "\n".join(lines)


def unknown_controller(name: str) -> str:
    """Why `name` is not a controller: a plugin that cannot be used says why."""
    from rollservo_controller import plugins
    from rollservo_controller.controllers import CONTROLLERS

    try:
        plugins.find(name, CONTROLLERS)
    except plugins.PluginError as exc:
        return str(exc)
    return f"unknown controller {name!r}; choose one of {', '.join(available_controllers())}"


def argument_problem(args: argparse.Namespace) -> str | None:
    """What is wrong with the numeric arguments (checked before anything starts), or None."""
    if args.duration is not None and not 0.0 < args.duration <= MAX_DURATION_S:
        return (
            f"--duration {args.duration!r}: must be a number of seconds in (0, {MAX_DURATION_S:g}]"
        )
    if not 0 <= args.domain_id <= MAX_DOMAIN_ID:
        return (
            f"--domain-id {args.domain_id}: must be 0..{MAX_DOMAIN_ID} (ROS_DOMAIN_ID "
            f"range of Fast DDS's default ports)"
        )
    if args.foxglove is not None and not 0 <= args.foxglove <= 65535:
        return f"--foxglove {args.foxglove}: must be a TCP port 0..65535"
    if not 0.0 <= args.max_loop_faults <= 1.0:
        return f"--max-loop-faults {args.max_loop_faults!r}: must be a fraction in [0, 1]"
    timeout = getattr(args, "external_timeout", None)
    if timeout is not None:
        if args.controller != EXTERNAL_CONTROLLER:
            return f"--external-timeout needs --controller {EXTERNAL_CONTROLLER}"
        if not 0.0 < timeout <= MAX_EXTERNAL_TIMEOUT_S:
            return (
                f"--external-timeout {timeout!r}: must be a number of seconds in "
                f"(0, {MAX_EXTERNAL_TIMEOUT_S:g}]"
            )
    return None


def external_problem(args: argparse.Namespace, environ) -> str | None:
    """What stops ``--controller external`` (checked before anything starts), or None:
    the offline runner has no outside node to talk to, and the outside node needs the
    command token from the environment (`rollservo_msgs_util.rig.external.token_problem`)."""
    if args.controller != EXTERNAL_CONTROLLER:
        return None
    if args.offline:
        return (
            f"--controller {EXTERNAL_CONTROLLER} runs the ROS rig with an outside node over "
            "DDS; it does not go with --offline"
        )
    return token_problem(environ)


def announce_realtime(priority: int) -> None:
    """Say once, before the nodes start, when the real-time rig runs without SCHED_FIFO and
    what that means (docs/realtime.md)."""
    from rollservo_msgs_util.ros.realtime import REALTIME_HELP, fifo_refusal

    if priority <= 0:
        print(
            "rollservo-rig: --rt-priority 0: the loops run on the normal scheduler; a "
            "busy host delays answers (the plant holds, the controller catches up; see "
            "docs/realtime.md)",
            file=sys.stderr,
            flush=True,
        )
        return
    refusal = fifo_refusal(priority)
    if refusal is not None:
        print(
            f"rollservo-rig: real-time priority {priority} is not granted here "
            f"({refusal}): the loops run on the normal scheduler and a busy host delays "
            f"answers. To {REALTIME_HELP}. --rt-priority 0 silences this.",
            file=sys.stderr,
            flush=True,
        )


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.list_controllers:
        print(controller_listing())
        return 0
    for name in args.controller.split(","):
        if name not in ("all", EXTERNAL_CONTROLLER) and name not in available_controllers():
            print(f"error: {unknown_controller(name)}", file=sys.stderr)
            return 2
    problem = external_problem(args, os.environ)
    if problem:
        print(f"error: {problem}", file=sys.stderr)
        return 2
    if args.lockstep and args.offline:
        print("error: --lockstep runs the ROS rig; it does not go with --offline", file=sys.stderr)
        return 2
    if args.sweep is not None and not args.offline:
        print("error: --sweep needs --offline", file=sys.stderr)
        return 2
    if args.scheduler is not None and args.sweep is None:
        print(
            "error: --scheduler runs a sweep's chunks; it needs --offline --sweep N",
            file=sys.stderr,
        )
        return 2
    problem = argument_problem(args)
    if problem:
        print(f"error: {problem}", file=sys.stderr)
        return 2
    try:
        if args.offline:
            return run_offline(args)
        several = (
            "all" in (args.controller, args.scenario) or "," in args.scenario + args.controller
        )
        if several and not args.lockstep:
            print(
                "error: --controller all and several scenarios need --offline or --lockstep",
                file=sys.stderr,
            )
            return 2
        if several:
            if EXTERNAL_CONTROLLER in args.controller.split(","):
                print("error: several cases run our controllers, not 'external'", file=sys.stderr)
                return 2
            from rollservo_msgs_util.rig.session import lockstep_cases, run_cases

            return run_cases(args, lockstep_cases(args.scenario, args.controller))
        from rollservo_msgs_util.rig.rig import run_rig

        if not args.lockstep:
            announce_realtime(args.rt_priority)
        return run_rig(args)
    except (ConfigError, ParameterError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
