"""`rollservo_msgs_util.rig.health`: `assess_run` one rule per test, on the counters as the
nodes publish them (strings from /diagnostics), and the launcher's `exit_code`."""

from __future__ import annotations

import pytest

from rollservo_msgs_util.ros import topics
from rollservo_msgs_util.rig.health import (
    EXIT_NODE_FAILED,
    EXIT_OK,
    EXIT_RECORDING_FAILED,
    EXIT_UNTRUSTWORTHY,
    HealthLimits,
    assess_run,
    exit_code,
)

TICKS = 10_000


def _plant(**over) -> dict[str, str]:
    values = {
        "tick": TICKS,
        "published_position": TICKS,
        "published_truth": TICKS,
        "late_ticks": 3,
        "max_tick_lateness_ms": 1.5,
        "clock_slips": 0,
        "sim_time_behind_s": 0.0004,
        "stale_commands": 5,
        "rejected_commands": 0,
        "fail_safe_events": 0,
        "rt_demotions": 0,
        "final": "true",
    }
    values.update(over)
    return {k: str(v) for k, v in values.items()}


def _controller(**over) -> dict[str, str]:
    values = {
        "samples": TICKS,
        "published_command": TICKS,
        "published_reference": TICKS,
        "published_estimate": TICKS,
        "missed_samples": 0,
        "resyncs": 1,
        "rt_demotions": 0,
        "final": "true",
    }
    values.update(over)
    return {k: str(v) for k, v in values.items()}


def _bag(**missing) -> dict[str, int]:
    counts = {
        t: TICKS
        for t in (topics.POSITION, topics.TRUTH, topics.COMMAND, topics.REFERENCE, topics.ESTIMATE)
    }
    for name, n in missing.items():
        counts[getattr(topics, name.upper())] -= n
    return counts


def _assess(plant=None, controller=None, bag=None, **kw):
    return assess_run(
        expected_ticks=TICKS,
        plant=_plant() if plant is None else plant,
        controller=_controller() if controller is None else controller,
        bag_counts=_bag() if bag is None else bag,
        **kw,
    )


def test_a_clean_run_has_no_problems_and_reports_its_counts():
    health, problems = _assess()
    assert problems == []
    assert health["published"][topics.POSITION] == health["recorded"][topics.POSITION] == TICKS
    assert health["stale_commands"] == 5 and health["late_ticks"] == 3
    assert health["sim_time_behind_s"] == pytest.approx(0.0004)


def test_messages_missing_from_the_bag_are_named_per_topic_with_the_count():
    _, problems = _assess(bag=_bag(position=162, command=7))
    assert len(problems) == 2
    assert any(
        "/rollservo/position holds 9838 of 10000" in p and "162 lost" in p for p in problems
    )
    assert any("/rollservo/valve_command holds 9993 of 10000" in p for p in problems)


def test_a_run_cut_short_says_by_what_and_how_far_it_got():
    _, problems = _assess(
        plant=_plant(tick=9337, published_position=9337, published_truth=9337),
        controller=_controller(
            samples=9337, published_command=9337, published_reference=9337, published_estimate=9337
        ),
        bag=_bag(position=663, truth=663, command=663, reference=663, estimate=663),
        stopped_by="SIGINT",
    )
    assert problems == ["run cut short (stopped by SIGINT): 9337 of 10000 plant ticks"]


def test_fail_safe_events_make_a_run_untrustworthy():
    _, problems = _assess(plant=_plant(fail_safe_events=2))
    assert problems == ["2 fail-safe event(s): the valve was de-energised for lack of commands"]


@pytest.mark.parametrize(
    ("stale", "missed", "bad"), [(50, 49, False), (60, 41, True), (0, 101, True)]
)
def test_stale_commands_and_missed_samples_count_together_against_the_bound(stale, missed, bad):
    _, problems = _assess(
        plant=_plant(stale_commands=stale),
        controller=_controller(missed_samples=missed),
        limits=HealthLimits(max_loop_fault_fraction=0.01),
    )
    assert bool(problems) is bad
    if bad:
        assert problems[0].startswith("loop faults beyond the bound")


def test_the_scenarios_own_timing_faults_do_not_count_against_the_bound():
    # 6 % stale and 1 % missed, all of them drawn by scenario.timing on purpose
    _, problems = _assess(
        _plant(stale_commands=600, injected_late_commands=600),
        _controller(missed_samples=100, injected_missed_samples=100),
    )
    assert problems == []
    _, problems = _assess(
        _plant(stale_commands=700, injected_late_commands=600),
        _controller(missed_samples=100, injected_missed_samples=90),
    )
    assert len(problems) == 1 and "100 stale commands + 10 samples" in problems[0]


def test_simulated_time_behind_the_wall_clock_beyond_10_ms_is_reported():
    _, problems = _assess(plant=_plant(sim_time_behind_s=0.0123, clock_slips=1))
    assert "1 clock slip(s): the plant stalled for more than it could catch up" in problems
    assert "simulated time 12.3 ms behind the wall clock (bound 10 ms)" in problems


def test_a_real_time_demotion_by_the_watchdog_is_reported():
    _, problems = _assess(controller=_controller(rt_demotions=1))
    assert problems == [
        "1 real-time thread(s) spun and were demoted by the watchdog (see the node logs)"
    ]


def test_a_kernel_first_called_while_running_is_named_with_its_node():
    health, problems = _assess(
        controller=_controller(
            kernel_first_calls=1, kernel_first_called="rollservo_controller.kernels.coast_batch"
        )
    )
    assert health["kernel_first_calls"] == {
        topics.CONTROLLER_NODE: "rollservo_controller.kernels.coast_batch"
    }
    assert problems == [
        f"{topics.CONTROLLER_NODE} called kernel(s) with a new signature "
        "while running (rollservo_controller.kernels.coast_batch): loaded or "
        "compiled inside the loop, which the warm-up should have done"
    ]


def test_missing_final_diagnostics_mean_unknown_counters():
    _, problems = _assess(controller={})
    assert "no final diagnostics from the controller: its counters are unknown" in problems


def test_a_bag_missing_messages_makes_the_run_exit_4():
    _, problems = _assess(bag=_bag(position=7))
    assert (
        exit_code(recording_ok=True, node_codes={"plant": 0, "controller": 0}, problems=problems)
        == EXIT_UNTRUSTWORTHY
    )


def test_a_clean_run_exits_0():
    _, problems = _assess()
    assert (
        exit_code(recording_ok=True, node_codes={"plant": 0, "controller": 0}, problems=problems)
        == EXIT_OK
    )


def test_a_failed_recorder_then_a_failed_node_outrank_an_untrustworthy_run():
    _, problems = _assess(bag=_bag(position=7))
    assert (
        exit_code(recording_ok=False, node_codes={"plant": 1}, problems=problems)
        == EXIT_RECORDING_FAILED
    )
    assert (
        exit_code(recording_ok=True, node_codes={"plant": 0, "controller": -9}, problems=problems)
        == EXIT_NODE_FAILED
    )
