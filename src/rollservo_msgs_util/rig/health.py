"""Is a rig run trustworthy? Counters of the nodes and the bag -> health dict + problems.

Plain values in and out (no ROS node or message), so every rule is unit-tested.
`assess_run` takes the final /diagnostics values of the plant and the controller (strings,
as received, read with `rollservo_msgs_util.ros.diagnostics.counter`), the bag's
per-topic message counts and what the launcher saw; it returns the counts that go into the
metrics JSON (``health``) and one line per reason the run cannot be trusted. ``run_rig.py``
exits `EXIT_UNTRUSTWORTHY` when there is any.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from rollservo_msgs_util.ros import topics
from rollservo_msgs_util.ros.diagnostics import counter, value_number

EXIT_OK = 0
EXIT_NODE_FAILED = 1
"""A node exited early or with an error, or no data was collected."""
EXIT_USAGE = 2
"""Bad arguments or configuration (nothing started)."""
EXIT_RECORDING_FAILED = 3
"""The bag could not be written (at start: nothing ran; mid-run: the run was stopped)."""
EXIT_UNTRUSTWORTHY = 4
"""The run completed but its data cannot be trusted (reasons printed, one per line)."""
EXIT_DOMAIN_IN_USE = 5
"""Another rig's nodes are on the ROS domain: refused to start (or stopped)."""

PUBLISHED_KEYS = {
    topics.POSITION: (topics.PLANT_NODE, "published_position"),
    topics.TRUTH: (topics.PLANT_NODE, "published_truth"),
    topics.COMMAND: (topics.CONTROLLER_NODE, "published_command"),
    topics.REFERENCE: (topics.CONTROLLER_NODE, "published_reference"),
    topics.ESTIMATE: (topics.CONTROLLER_NODE, "published_estimate"),
}
"""Rig topic -> (node, /diagnostics key of its publisher's message counter)."""


@dataclass(frozen=True)
class HealthLimits:
    """Bounds of a trustworthy run.

    Attributes
    ----------
    max_loop_fault_fraction : float
        Stale commands (the plant held an older command) plus samples the controller
        never saw, as a fraction of the plant ticks — not counting the ones the scenario's
        own timing faults (``scenario.timing``) made on purpose.
    max_sim_time_behind_s : float
        Simulated time behind the wall clock at the end of the run, s.
    """

    max_loop_fault_fraction: float = 0.01
    max_sim_time_behind_s: float = 0.010


def _count(values: Mapping[str, Any], key: str) -> int:
    return counter(values, key) or 0


def assess_run(
    *,
    expected_ticks: int,
    plant: Mapping[str, Any],
    controller: Mapping[str, Any],
    bag_counts: Mapping[str, int] | None,
    stopped_by: str | None = None,
    limits: HealthLimits = HealthLimits(),
) -> tuple[dict[str, Any], list[str]]:
    """Counts of one run and the reasons it is not trustworthy (empty list: it is).

    Parameters
    ----------
    expected_ticks : int
        Plant ticks of the full run (duration / T).
    plant, controller : mapping
        Final /diagnostics values of the two nodes (empty if never received).
    bag_counts : mapping topic -> int, optional
        Messages per topic in the bag; None if there is no bag.
    stopped_by : str, optional
        Why the launcher ended the run early (``"SIGINT"``, ``"the wall-clock limit"``, ...).
    """
    health = _health(expected_ticks, plant, controller, bag_counts, stopped_by)
    problems = [
        *_completeness_problems(health, plant, controller),
        *_command_problems(health, limits),
        *_timing_problems(health, limits),
    ]
    return health, problems


def _health(
    expected_ticks: int,
    plant: Mapping[str, Any],
    controller: Mapping[str, Any],
    bag_counts: Mapping[str, int] | None,
    stopped_by: str | None,
) -> dict[str, Any]:
    """The counts of the run that go into the metrics JSON (``health``)."""
    published = {
        t: _count(plant if node == topics.PLANT_NODE else controller, key)
        for t, (node, key) in PUBLISHED_KEYS.items()
    }
    return {
        "expected_ticks": int(expected_ticks),
        "ticks": _count(plant, "tick"),
        "stopped_by": stopped_by,
        "published": published,
        "recorded": dict(bag_counts) if bag_counts is not None else None,
        "late_ticks": _count(plant, "late_ticks"),
        "max_tick_lateness_ms": value_number(plant, "max_tick_lateness_ms"),
        "clock_slips": _count(plant, "clock_slips"),
        "sim_time_behind_s": value_number(plant, "sim_time_behind_s"),
        "stale_commands": _count(plant, "stale_commands"),
        "injected_late_commands": _count(plant, "injected_late_commands"),
        "rejected_commands": _count(plant, "rejected_commands"),
        "foreign_commands": _count(plant, "foreign_commands"),
        "fail_safe_events": _count(plant, "fail_safe_events"),
        "controller_samples": _count(controller, "samples"),
        "controller_missed_samples": _count(controller, "missed_samples"),
        "injected_missed_samples": _count(controller, "injected_missed_samples"),
        "controller_resyncs": _count(controller, "resyncs"),
        "rt_demotions": _count(plant, "rt_demotions") + _count(controller, "rt_demotions"),
        "kernel_first_calls": {
            node: values.get("kernel_first_called", "none")
            for node, values in ((topics.PLANT_NODE, plant), (topics.CONTROLLER_NODE, controller))
            if _count(values, "kernel_first_calls")
        },
    }


def _completeness_problems(
    health: Mapping[str, Any], plant: Mapping[str, Any], controller: Mapping[str, Any]
) -> list[str]:
    """Is all of the run there: the final counters, every tick, every published message
    in the bag?"""
    problems = []
    if not plant:
        problems.append("no final diagnostics from the plant: its counters are unknown")
    if not controller:
        problems.append("no final diagnostics from the controller: its counters are unknown")
    ticks, expected_ticks = health["ticks"], health["expected_ticks"]
    stopped_by = health["stopped_by"]
    if ticks < expected_ticks:
        why = f" (stopped by {stopped_by})" if stopped_by else ""
        problems.append(f"run cut short{why}: {ticks} of {expected_ticks} plant ticks")
    elif stopped_by:
        problems.append(f"run stopped by {stopped_by}")
    bag_counts = health["recorded"]
    if bag_counts is not None:
        for topic, n in health["published"].items():
            got = int(bag_counts.get(topic, 0))
            if got < n:
                problems.append(
                    f"bag incomplete: {topic} holds {got} of {n} published "
                    f"messages ({n - got} lost)"
                )
    return problems


def _command_problems(health: Mapping[str, Any], limits: HealthLimits) -> list[str]:
    """Did the plant get the paired controller's valid commands, in time?"""
    problems = []
    if health["foreign_commands"]:
        problems.append(
            f"{health['foreign_commands']} valve command(s) from a writer other "
            f"than the paired controller (no run token): rejected, but someone "
            f"else published on {topics.COMMAND}"
        )
    if health["fail_safe_events"]:
        problems.append(
            f"{health['fail_safe_events']} fail-safe event(s): the valve was "
            "de-energised for lack of commands"
        )
    ticks = health["ticks"]
    stale = health["stale_commands"] - health["injected_late_commands"]
    missed = health["controller_missed_samples"] - health["injected_missed_samples"]
    faults = stale + missed
    allowed = limits.max_loop_fault_fraction * max(ticks, 1)
    if faults > allowed:
        problems.append(
            f"loop faults beyond the bound: {stale} stale commands + {missed} samples the "
            f"controller missed = {faults} > {allowed:.0f} "
            f"({limits.max_loop_fault_fraction:.2%} of {ticks} ticks; the scenario's own "
            "timing faults not counted)"
        )
    if health["rejected_commands"]:
        problems.append(
            f"{health['rejected_commands']} invalid valve command(s) rejected by the plant"
        )
    return problems


def _timing_problems(health: Mapping[str, Any], limits: HealthLimits) -> list[str]:
    """Did the loops keep time: no clock slip, simulated time on the wall clock, no
    demoted real-time thread, no kernel compiled inside the loop?"""
    problems = []
    if health["clock_slips"]:
        problems.append(
            f"{health['clock_slips']} clock slip(s): the plant stalled for more "
            "than it could catch up"
        )
    behind = health["sim_time_behind_s"]
    if math.isfinite(behind) and behind > limits.max_sim_time_behind_s:
        problems.append(
            f"simulated time {behind * 1e3:.1f} ms behind the wall clock "
            f"(bound {limits.max_sim_time_behind_s * 1e3:g} ms)"
        )
    if health["rt_demotions"]:
        problems.append(
            f"{health['rt_demotions']} real-time thread(s) spun and were demoted "
            "by the watchdog (see the node logs)"
        )
    for node, names in health["kernel_first_calls"].items():
        problems.append(
            f"{node} called kernel(s) with a new signature while running ({names}): "
            "loaded or compiled inside the loop, which the warm-up should have done"
        )
    return problems


def exit_code(
    *, recording_ok: bool, node_codes: Mapping[str, int | None], problems: Sequence[str]
) -> int:
    """The launcher's exit code of a run whose bag holds data: `EXIT_RECORDING_FAILED` if
    the recorder failed, else `EXIT_NODE_FAILED` if a node exited with an error (or its
    code is unknown), else `EXIT_UNTRUSTWORTHY` if `assess_run` found problems, else
    `EXIT_OK`."""
    if not recording_ok:
        return EXIT_RECORDING_FAILED
    if any(code != 0 for code in node_codes.values()):
        return EXIT_NODE_FAILED
    return EXIT_UNTRUSTWORTHY if problems else EXIT_OK
