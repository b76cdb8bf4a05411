"""The real-time plant node's safety rules on a fake clock: fail-safe, the run token,
catch-up after a frozen host, clock slips.

The node (`rollservo_msgs_util.nodes.plant.PlantNode`, in this process) is driven as its
spin loop drives it — `next_deadline_ns`, then `on_deadline(now)` — with a monotonic
clock the test sets, and a fake controller answers samples through the node's command
callback, as the transport would. Nothing here depends on how busy the host is; the
realtime tests of the rig keep only what needs the wall clock (the watchdog's timing in a
running rig, the loop's rate).
"""

from __future__ import annotations

from collections import deque

import pytest
import rclpy

from rollservo_msgs_util.ros import topics
from rollservo_msgs_util.ros.convert import joint_state_cdr, joint_state_from_cdr
from rollservo_msgs_util.ros.lifeline import COMMAND_TOKEN_ENV
from rollservo_msgs_util.nodes import plant as plant_module
from rollservo_msgs_util.rig.rig import node_command

pytestmark = pytest.mark.ros  # starts ROS processes (tests/conftest.py)

TOKEN = "0123456789abcdef"
T_NS = 1_000_000  # the scenario's control period
TIMEOUT_MS = 20.0  # the node's command_timeout_s
U = 0.01  # the fake controller's answer
ROUND_TRIP_NS = 300_000  # sample out, answer back (p50 of this machine's rig)
APPLIED = topics.TRUTH_FIELDS.index("applied_command")
AGE = topics.TRUTH_FIELDS.index("command_age_periods")


class FakeClock:
    """``time`` as the plant module sees it: monotonic and system time, set by the test."""

    def __init__(self) -> None:
        self.now_ns = 10**12

    def monotonic_ns(self) -> int:
        return self.now_ns

    def time_ns(self) -> int:
        return self.now_ns


class DrivenPlant:
    """A `PlantNode` run on a `FakeClock` as its spin loop runs it, with a fake controller
    whose answers arrive `ROUND_TRIP_NS` after their sample (the event that comes first,
    the node's deadline or an answer, happens first)."""

    def __init__(self, node, clock: FakeClock) -> None:
        self.node, self.clock = node, clock
        self.in_flight: deque[tuple[int, bytes]] = deque()  # (arrival, command)
        self.truth: list[tuple[float, ...]] = []  # per tick: topics.TRUTH_FIELDS
        publish = node.pub_truth.publish
        node.pub_truth.publish = lambda data: (
            self.truth.append(joint_state_from_cdr(data)[2]),
            publish(data),
        )

    def _tick(self) -> int:
        """Deliver the answers that arrive before the node's next deadline, then run that
        tick; the index of the sample it published."""
        while True:
            deadline = max(self.node.next_deadline_ns(), self.clock.now_ns)
            if self.in_flight and self.in_flight[0][0] <= deadline:
                arrival, data = self.in_flight.popleft()
                self.clock.now_ns = max(self.clock.now_ns, arrival)
                self.node._on_command(data, self.clock.now_ns)
                continue
            self.clock.now_ns = deadline
            self.node.on_deadline(deadline)
            return self.node.k - 1

    def run(self, ticks: int, *, answer: bool = True, token: str = TOKEN) -> None:
        """Run `ticks` ticks; the controller answers each sample (with `token`) or not."""
        for _ in range(ticks):
            j = self._tick()
            if answer:
                stamp = topics.sample_stamp_ns(self.node.stamp_origin_ns, j, T_NS)
                data, _ = joint_state_cdr(stamp, token, topics.command_names(0), (U,))
                self.in_flight.append((self.clock.now_ns + ROUND_TRIP_NS, data))

    def freeze(self, ms: float) -> None:
        """The host stops this loop and the controller for `ms` milliseconds."""
        self.clock.now_ns += int(ms * 1e6)
        self.in_flight = deque((t + int(ms * 1e6), data) for t, data in self.in_flight)


@pytest.fixture
def plant(monkeypatch, domain_id):
    monkeypatch.setenv(COMMAND_TOKEN_ENV, TOKEN)
    clock = FakeClock()
    monkeypatch.setattr(plant_module, "time", clock)
    argv = node_command(
        "rollservo_plant", "no_load_sine", params={"command_timeout_s": TIMEOUT_MS * 1e-3}
    )
    rclpy.init(args=argv[argv.index("--ros-args") :], domain_id=domain_id)
    node = plant_module.PlantNode()
    try:
        driven = DrivenPlant(node, clock)
        driven.run(200)  # 0.2 s of a healthy loop
        assert not node.fail_safe and node.k == 200
        yield driven
    finally:
        node.destroy_node()
        rclpy.shutdown()


def _first_fail_safe_tick(plant: DrivenPlant, ticks: int, **run) -> int:
    """Run `ticks` ticks; the index of the first one that found the valve timed out."""
    for n in range(ticks):
        plant.run(1, **run)
        if plant.node.fail_safe:
            return n
    raise AssertionError(
        f"no fail-safe within {ticks} ticks: {plant.node.fail_safe_events} "
        f"events, {plant.node.foreign_commands} foreign commands"
    )


def test_without_commands_the_valve_is_de_energised_after_the_timeout_and_recovers(plant):
    node = plant.node
    first = _first_fail_safe_tick(plant, 100, answer=False)  # the controller is killed
    assert first == TIMEOUT_MS  # the first tick past the timeout (commands came each tick)
    assert node.fail_safe_events == 1
    assert TIMEOUT_MS < node._fault_latency_ms <= TIMEOUT_MS + 1.0
    plant.run(10, answer=False)
    assert [t[APPLIED] for t in plant.truth[-10:]] == [0.0] * 10  # spool at null
    plant.run(5)  # the controller is back
    assert not node.fail_safe and node.fail_safe_events == 1
    plant.run(5)
    assert [t[APPLIED] for t in plant.truth[-3:]] == [U] * 3


def test_commands_without_the_run_token_never_feed_the_watchdog(plant):
    node = plant.node
    first = _first_fail_safe_tick(plant, 100, token="rogue")
    assert first == TIMEOUT_MS  # as if nothing had come
    assert node.foreign_commands == first and node.rejected_commands == 0  # 1 in flight
    plant.run(10, token="rogue")
    assert node.fail_safe and [t[APPLIED] for t in plant.truth[-10:]] == [0.0] * 10


def test_a_frozen_host_is_caught_up_tick_by_tick_paced_by_the_answers(plant):
    """Both nodes frozen for 120 ms (a VM pause): every missed tick runs, each as soon as
    the answer it applies has come, so each applies its own sample's command."""
    node = plant.node
    plant.freeze(120)
    start = node.k
    plant.run(200)
    caught_up = plant.truth[-200:]
    assert node.k == start + 200 and node.clock_slips == 0
    assert node.late_ticks >= 110 and node.max_lateness_ns >= 119 * T_NS
    assert not node.fail_safe and node.fail_safe_events == 0
    assert [t[AGE] for t in caught_up] == [0.0] * 200  # no stale command
    assert [t[APPLIED] for t in caught_up] == [U] * 200
    assert node.loop.stale_commands == 0


def test_a_stall_longer_than_the_catch_up_re_bases_the_schedule_as_a_clock_slip(plant):
    node = plant.node
    stall_ms = plant_module.MAX_CATCH_UP_TICKS + 150
    plant.freeze(stall_ms)
    plant.run(50)
    assert node.clock_slips == 1 and not node.fail_safe
    assert node.wall_behind_ns == pytest.approx(stall_ms * 1e6, abs=2 * T_NS)
    assert node.late_ticks == 0 and node.loop.stale_commands == 0  # on the new schedule
