"""Command line ``rollservo-bag record|replay|info|report ...`` (also
``python -m rollservo_msgs_util``).

Exit codes: 0 success (also after SIGINT/SIGTERM), 2 error (one ``error: ...`` line on
stderr, no traceback; argparse usage errors also exit 2).
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import json
import os
import signal
import sys
import threading
import warnings
from datetime import datetime
from pathlib import Path
from typing import Any

from rollservo_msgs_util import MAX_DOMAIN_ID
from rollservo_msgs_util.bag.errors import BagError
from rollservo_msgs_util.bag.writer import DEFAULT_FLUSH_INTERVAL_S
from rollservo_msgs_util.ros.lifeline import STOP_SIGNALS, die_with_launcher, exit_by_deadline

EXIT_OK = 0
EXIT_ERROR = 2
RECORDER_EXIT_DEADLINE_S = 10.0
"""``record`` still running this long after its first stop signal is ended by force, its
stacks on stderr (`exit_by_deadline`): a stuck close cannot outlive the rig (closing
writes the last chunk and the index only)."""


def _domain_id(text: str) -> int:
    value = int(text)
    if not 0 <= value <= MAX_DOMAIN_ID:
        raise argparse.ArgumentTypeError(f"domain id must be 0..{MAX_DOMAIN_ID}, got {value}")
    return value


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="rollservo-bag", description="rosbag2-compatible MCAP bags"
    )
    sub = parser.add_subparsers(dest="command", required=True)
    _add_record(sub)
    _add_replay(sub)
    _add_info(sub)
    _add_report(sub)
    _add_freqresp(sub)
    _add_identify(sub)
    return parser


def _add_record(sub: argparse._SubParsersAction) -> None:
    rec = sub.add_parser(
        "record",
        help="record every topic of a ROS domain",
        description="Record every topic of the domain (also ones appearing "
        "later) until SIGINT/SIGTERM. Prints 'READY <bag dir>' when "
        "recording and 'SAVED <bag dir> <n> messages' on exit.",
    )
    target = rec.add_mutually_exclusive_group(required=True)
    target.add_argument("--output", "-o", help="bag directory to create")
    target.add_argument(
        "--cases",
        action="store_true",
        help="a bag per case of a launcher: 'bag <dir> <summary JSON>' on stdin opens "
        "one (READY), 'end' closes it (SAVED, its summary written); end of stdin: exit",
    )
    rec.add_argument("--domain-id", type=_domain_id, help="ROS domain id (default ROS_DOMAIN_ID)")
    rec.add_argument(
        "--exclude", metavar="REGEX", help="do not record topics matching REGEX (re.search)"
    )
    rec.add_argument(
        "--compression",
        choices=["auto", "zstd", "lz4", "none"],
        default="auto",
        help="chunk compression (default: zstd if available)",
    )
    rec.add_argument(
        "--summary-json",
        metavar="FILE",
        type=Path,
        help="on exit write bag path, per-topic counts and status to FILE",
    )
    rec.add_argument(
        "--queue-depth",
        type=int,
        default=1000,
        help="subscription queue depth in messages (default 1000)",
    )
    rec.add_argument(
        "--discovery-interval",
        type=float,
        default=0.5,
        metavar="S",
        help="graph polling period in s (default 0.5)",
    )
    rec.add_argument(
        "--rt-priority",
        type=int,
        default=0,
        choices=range(0, 99),
        metavar="0..98",
        help="SCHED_FIFO priority of the Fast DDS reception threads only "
        "(0: normal scheduler; the Python writer thread always is)",
    )
    rec.add_argument(
        "--use-sim-time",
        action="store_true",
        help="log times from the recorded /clock (simulated time), as rosbag2's --use-sim-time",
    )
    rec.add_argument(
        "--foxglove-port",
        type=int,
        metavar="PORT",
        help="also relay every recorded message to a Foxglove WebSocket "
        "server on localhost:PORT (0: any free port)",
    )
    rec.add_argument(
        "--flush-interval",
        type=float,
        default=DEFAULT_FLUSH_INTERVAL_S,
        metavar="S",
        help="longest time recorded messages stay in memory only, "
        f"s (default {DEFAULT_FLUSH_INTERVAL_S:g}; what a kill -9 can lose "
        "on top of the recorder's backlog)",
    )
    rec.add_argument(
        "--max-file-duration",
        type=float,
        default=0.0,
        metavar="S",
        help="split the bag into MCAP files of S s each, as ros2 bag record's "
        "--max-bag-duration (default 0: one file; memory then grows by "
        "one chunk index entry per flush)",
    )


def _add_replay(sub: argparse._SubParsersAction) -> None:
    play = sub.add_parser(
        "replay",
        help="republish a bag",
        description="Republish recorded messages with recorded timing/QoS.",
    )
    play.add_argument("bag", help="bag directory or .mcap file")
    play.add_argument("--rate", type=float, default=1.0, help="speed factor (default 1)")
    play.add_argument("--loop", action="store_true", help="repeat until SIGINT")
    play.add_argument("--topics", nargs="+", metavar="TOPIC", help="only these topics")
    play.add_argument("--clock", action="store_true", help="publish /clock from bag time")
    play.add_argument("--clock-hz", type=float, default=100.0, help="/clock rate (default 100)")
    play.add_argument("--domain-id", type=_domain_id, help="ROS domain id (default ROS_DOMAIN_ID)")
    play.add_argument(
        "--wait-for-subscribers",
        action="store_true",
        help="start only when every replayed topic (and /clock) has a subscriber",
    )
    play.add_argument(
        "--queue-depth",
        type=int,
        default=1000,
        help="publisher queue depth in messages (default 1000)",
    )


def _add_info(sub: argparse._SubParsersAction) -> None:
    info = sub.add_parser("info", help="summarise a bag (like ros2 bag info)")
    info.add_argument("bag", help="bag directory or .mcap file")


def _add_report(sub: argparse._SubParsersAction) -> None:
    rep = sub.add_parser(
        "report",
        help="metrics and figures of a recorded rig run",
        description="Metrics of a rig bag (the same conversion and metrics "
        "as run_rig.py's live output), message loss per rig topic, loop "
        "period and round-trip latency; optional PNG figures.",
    )
    rep.add_argument("bag", help="bag directory or .mcap file")
    rep.add_argument(
        "--plots",
        metavar="DIR",
        type=Path,
        help="write tracking, error, control, disturbance, loop-period and round-trip PNGs to DIR",
    )
    rep.add_argument(
        "--metrics-json",
        metavar="FILE",
        type=Path,
        help="write the metrics as JSON (same keys as run_rig.py)",
    )
    rep.add_argument(
        "--duration",
        type=float,
        metavar="S",
        help="only samples before S s (default: the run's duration from run_info)",
    )


def _add_freqresp(sub: argparse._SubParsersAction) -> None:
    fr = sub.add_parser(
        "freqresp",
        help="measured closed-loop frequency responses of a rig bag against the prediction",
        description="H1 estimates (with coherence) of x / x_d, u / x_d and x / F_L at the "
        "excitation lines of the bag's scenario (config/scenarios/identification.yaml), "
        "set against the linearised loop (rollservo-analyze).",
    )
    fr.add_argument("bag", help="bag directory or .mcap file")
    fr.add_argument(
        "--scenario", help="scenario name or YAML path (default: the one the bag names)"
    )
    fr.add_argument("--json", type=Path, metavar="FILE", help="write every line as JSON")
    fr.add_argument("--plot", type=Path, metavar="PNG", help="measured over predicted")
    fr.add_argument("--min-coherence", type=float, default=0.9)


def _add_identify(sub: argparse._SubParsersAction) -> None:
    ident = sub.add_parser(
        "identify",
        help="fit the cylinder's physical parameters to a bag or CSV of an identification run",
        description="Fit C_d (flow gain), beta_e, C_t, m and B_p of eq. 1-4 to a run with "
        "multisine excitation (config/scenarios/identification.yaml), from a rig bag or a "
        "CSV (time_s, command, position_m [, load_pressure_pa]); 95 %% intervals, the "
        "parameters the data cannot identify kept nominal; optionally the fit of a held-out "
        "run (NRMSE of its position) and a plant params file for run_rig.py --plant-file.",
    )
    ident.add_argument("data", help="bag directory, .mcap file or .csv file")
    ident.add_argument(
        "--scenario",
        help="the run's scenario, name or YAML (default: the bag's; a CSV: identification)",
    )
    ident.add_argument(
        "--with-pressure", action="store_true", help="fit the load pressure too (bag: p_l)"
    )
    ident.add_argument("--held-out", metavar="DATA", help="a run to check the fit on")
    ident.add_argument(
        "--held-out-scenario", metavar="S", help="its scenario (default: the bag's)"
    )
    ident.add_argument("--json", type=Path, metavar="FILE", help="write the fit as JSON")
    ident.add_argument("--write-plant", type=Path, metavar="YAML", help="write the plant file")
    ident.add_argument(
        "--plant-file",
        type=Path,
        metavar="YAML",
        help="the nominal plant's params file (default config/plant.yaml)",
    )


def _size(n: int) -> str:
    value = float(n)
    for unit in ("B", "KiB", "MiB", "GiB"):
        if value < 1024 or unit == "GiB":
            return f"{value:.0f} {unit}" if unit == "B" else f"{value:.1f} {unit}"
        value /= 1024
    raise AssertionError("unreachable")


def _stamp(ns: int) -> str:
    when = datetime.fromtimestamp(ns / 1e9)
    return f"{when.strftime('%b %e %Y %H:%M:%S')}.{when.microsecond // 1000:03d} ({ns / 1e9:.3f})"


def _info(args: argparse.Namespace) -> int:
    from rollservo_msgs_util.bag.reader import BagReader

    bag = BagReader(args.bag)
    start, end = bag.start_time_ns, bag.end_time_ns  # None both: no messages
    span_ns = end - start if start is not None and end is not None else 0
    label = "Files:"
    lines = []
    for path in bag.files:
        lines.append(f"{label:<19}{path.name}")
        label = ""
    lines += [
        f"{'Bag size:':<19}{_size(bag.size_bytes)}",
        f"{'Storage id:':<19}mcap",
        f"{'ROS Distro:':<19}{(bag.metadata or {}).get('ros_distro', 'unknown')}",
        f"{'Duration:':<19}{span_ns / 1e9:.3f}s",
    ]
    if start is not None and end is not None:
        lines += [f"{'Start:':<19}{_stamp(start)}", f"{'End:':<19}{_stamp(end)}"]
    lines.append(f"{'Messages:':<19}{bag.message_count}")
    if bag.truncated:
        lines.append(f"{'Truncated:':<19}yes (read up to the last complete chunk)")
    label = "Topic information:"
    for topic in sorted(bag.topics.values(), key=lambda t: t.name):
        lines.append(
            f"{label:<19}Topic: {topic.name} | Type: {topic.type} | "
            f"Count: {topic.message_count} | "
            f"Serialization Format: {topic.serialization_format}"
        )
        label = ""
    if not bag.topics:
        lines.append(label)
    print("\n".join(lines))
    return EXIT_OK


def _write_summary(path: Path | None, summary: dict[str, Any]) -> None:
    if path is None:
        return
    try:
        path.write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    except OSError as err:
        print(f"error: cannot write summary {path}: {err.strerror}", file=sys.stderr)


def _record(args: argparse.Namespace) -> int:
    from rollservo_msgs_util.bag.recorder import Recorder

    live = None
    if args.foxglove_port is not None:
        from rollservo_msgs_util.bag.foxglove_live import FoxgloveRelay

        try:
            live = FoxgloveRelay(args.foxglove_port)
        except Exception as err:  # foxglove-sdk raises its own (e.g. port in use)
            raise BagError(
                f"cannot start the Foxglove server on port {args.foxglove_port}: {err}"
            ) from None
    recorder = Recorder(
        args.output,
        domain_id=args.domain_id,
        exclude=args.exclude,
        compression=args.compression,
        queue_depth=args.queue_depth,
        discovery_interval_s=args.discovery_interval,
        flush_interval_s=args.flush_interval,
        max_file_duration_s=args.max_file_duration,
        rt_priority=args.rt_priority,
        use_sim_time=args.use_sim_time,
        live=live,
    )

    def stop(signum, frame) -> None:  # noqa: ARG001 - signal API
        if not recorder.stop_requested:
            exit_by_deadline(RECORDER_EXIT_DEADLINE_S)
        recorder.request_stop()

    for sig in STOP_SIGNALS:
        signal.signal(sig, stop)
    die_with_launcher()  # SIGTERM (the bag is closed) when the launcher is gone
    # the summary file of each bag: --summary-json, or with --cases the one its "bag"
    # line named (bags open in the order they were asked for)
    summaries: collections.deque[Path | None] = collections.deque([args.summary_json])
    saved_writers: list = []

    def ready() -> None:
        if args.cases:
            summaries.popleft()
        _say(f"READY {recorder.bag_dir}" + (f" FOXGLOVE {live.port}" if live else ""))

    def saved() -> None:
        saved_writers.append(recorder.writer)
        summary = recorder.summary()
        _write_summary(summaries[0], {**summary, "status": "ok", "error": None})
        _say(f"SAVED {summary['bag']} {summary['message_count']} messages")

    if args.cases:
        threading.Thread(
            target=_read_cases, args=(recorder, summaries), name="cases", daemon=True
        ).start()
    try:
        recorder.run(on_ready=ready, on_closed=saved)
    except BagError as err:
        if recorder.writer is not None:
            _write_summary(
                summaries[0], {**recorder.summary(), "status": "error", "error": str(err)}
            )
        raise
    finally:
        if live is not None:
            live.close()
    if recorder.writer is not None and recorder.writer not in saved_writers:
        saved()  # closed by the stop
    return EXIT_OK


def _read_cases(recorder, summaries: collections.deque[Path | None]) -> None:
    """``record --cases``: the launcher's stdin lines to `Recorder.request_bag`."""
    for line in sys.stdin:
        word, *rest = line.split()
        if word == "bag" and len(rest) == 2:
            summaries.append(Path(rest[1]))
            recorder.request_bag(rest[0])
        elif word == "end":
            recorder.request_bag(None)
    recorder.request_bag(None)
    recorder.request_stop()


def _say(line: str) -> None:
    """Print a status line for the launcher; if it is gone (closed pipe) say nothing."""
    try:
        print(line, flush=True)
    except BrokenPipeError:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())


def _replay(args: argparse.Namespace) -> int:
    from rollservo_msgs_util.bag.replay import Player

    player = Player(
        args.bag,
        rate=args.rate,
        loop=args.loop,
        topics=args.topics,
        clock=args.clock,
        clock_hz=args.clock_hz,
        domain_id=args.domain_id,
        wait_for_subscribers=args.wait_for_subscribers,
        queue_depth=args.queue_depth,
    )
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: player.request_stop())
    player.run()
    print(
        f"REPLAYED {sum(player.published.values())} messages from {player.reader.path}", flush=True
    )
    return EXIT_OK


def _report(args: argparse.Namespace) -> int:
    from rollservo_sim.metrics import format_table, write_metrics_json
    from rollservo_msgs_util.bag.report import build_report, plot_timing, summary_lines

    report = build_report(args.bag, duration_s=args.duration, keep_series=bool(args.plots))
    meta = report.meta
    print(
        f"bag {report.metrics['bag']}: scenario {meta['scenario']}, controller "
        f"{meta['controller']}, T = {meta['control_period_s'] * 1e3:g} ms, "
        f"{report.metrics['samples']} samples" + (" (truncated bag)" if report.truncated else "")
    )
    print(format_table([report.metrics]))
    print("\n".join(summary_lines(report)))
    if args.metrics_json:
        try:
            write_metrics_json(report.metrics, args.metrics_json)
        except OSError as err:
            raise BagError(f"cannot write {args.metrics_json}: {err.strerror}") from None
    if args.plots:
        from rollservo_sim.plots import plot_comparison

        prefix = str(meta.get("scenario") or "run")
        assert report.series is not None  # kept: keep_series=True with --plots
        try:
            paths = plot_comparison([report.series], args.plots, prefix=prefix)
            paths += plot_timing(report, args.plots, prefix=prefix)
        except OSError as err:
            raise BagError(f"cannot write plots to {args.plots}: {err.strerror}") from None
        for path in paths:
            print(f"wrote {path}")
    return EXIT_OK


def _freqresp(args: argparse.Namespace) -> int:
    from rollservo_core.errors import ConfigError, ParameterError
    from rollservo_msgs_util.bag.report import build_report
    from rollservo_sim.analyze_cli import write_check
    from rollservo_sim.freqresp import ExcitationError, check
    from rollservo_sim.linear import NotLinearisable
    from rollservo_sim.scenario import load_scenario

    report = build_report(args.bag, keep_series=True)
    series, meta = report.series, report.meta
    assert series is not None  # keep_series=True
    controller = str(meta["controller"])
    if "->" in controller:
        raise BagError(f"the controller changed during the run ({controller}): one per bag")
    try:
        scenario = load_scenario(args.scenario or str(meta["scenario"]))
        result = check(series, scenario, controller, min_coherence=args.min_coherence)
        write_check(result, args.json, args.plot)
    except (ConfigError, ParameterError, ExcitationError, NotLinearisable) as err:
        raise BagError(str(err)) from None
    except OSError as err:
        raise BagError(f"{err.filename}: {err.strerror}") from None
    return EXIT_OK


def _identification_data(path: str, scenario_name: str | None, plant_file, with_pressure):
    """(data, scenario) of a bag or a CSV."""
    from rollservo_msgs_util.bag.report import build_report
    from rollservo_sim import identify
    from rollservo_sim.scenario import load_scenario

    if path.endswith(".csv"):
        scenario = load_scenario(scenario_name or "identification", plant_file=plant_file)
        data = identify.read_csv(path)
        if with_pressure and data.pressure is None:
            raise BagError(f"{path}: --with-pressure needs a {identify.PRESSURE_COLUMN} column")
        return (data if with_pressure else dataclasses.replace(data, pressure=None)), scenario
    report = build_report(path, keep_series=True)
    assert report.series is not None  # keep_series=True
    scenario = load_scenario(scenario_name or str(report.meta["scenario"]), plant_file=plant_file)
    return identify.series_data(report.series, source=path, with_pressure=with_pressure), scenario


def _identify(args: argparse.Namespace) -> int:
    from rollservo_core.config import CONFIG_DIR
    from rollservo_core.errors import ConfigError, ParameterError
    from rollservo_sim import identify
    from rollservo_sim.metrics import write_metrics_json

    try:
        data, scenario = _identification_data(
            args.data, args.scenario, args.plant_file, args.with_pressure
        )
        result = identify.identify(data, scenario)
        doc = result.as_dict()
        print(
            f"{data.source}: scenario {scenario.name}, {result.segments} segments, "
            f"lines NRMSE {result.lines_nrmse:.4f}, position NRMSE {result.fit_nrmse:.4f}"
            + (", with pressure" if result.used_pressure else "")
        )
        for e in result.estimates:
            if e.identifiable:
                print(
                    f"  {e.name:<28} {e.value:.6g}  95 % [{e.low:.6g}, {e.high:.6g}]"
                    f"  ({e.value / e.nominal - 1.0:+.1%} of nominal)"
                )
            else:
                print(f"  {e.name:<28} not identifiable from these data: kept {e.value:.6g}")
        if args.held_out:
            held, held_scenario = _identification_data(
                args.held_out, args.held_out_scenario, args.plant_file, False
            )
            plant = identify.identified_plant(result, held_scenario)
            predicted = identify.simulate_open_loop([plant], held_scenario, held)[0][0]
            doc["held_out"] = {
                "source": held.source,
                "scenario": held_scenario.name,
                "nrmse": identify.nrmse(predicted, held.position),
            }
            print(f"held-out {held.source}: position NRMSE {doc['held_out']['nrmse']:.4f}")
        if args.json:
            write_metrics_json(doc, args.json)
        if args.write_plant:
            base = args.plant_file or CONFIG_DIR / "plant.yaml"
            print(f"wrote {identify.write_plant_file(result, args.write_plant, base)}")
    except (ConfigError, ParameterError, identify.IdentificationError) as err:
        raise BagError(str(err)) from None
    except OSError as err:
        raise BagError(f"{err.filename}: {err.strerror}") from None
    return EXIT_OK


def _one_line_warning(message, category, filename, lineno, file=None, line=None) -> None:
    print(f"warning: {message}", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; return the exit code."""
    args = _parser().parse_args(argv)
    warnings.showwarning = _one_line_warning
    handlers = {
        "record": _record,
        "replay": _replay,
        "info": _info,
        "report": _report,
        "freqresp": _freqresp,
        "identify": _identify,
    }
    try:
        return handlers[args.command](args)
    except BagError as err:
        print(f"error: {err}", file=sys.stderr)
        return EXIT_ERROR
