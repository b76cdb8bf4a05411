"""The rig survives its users: a killed or hung-up launcher, bad and flooding setpoints,
a rogue valve-command publisher.

Each test runs the real processes on its own reserved domain; outside clients are separate
rclpy processes (the real ros2cli is not installable here). The rigs run in lockstep
(simulated time), so what a user does is judged against the offline run bit for bit; the
tests that need the wall clock (how soon a killed launcher's rig is gone, the watchdog, the
setpoint flood) are marked ``realtime``.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from rollservo_sim.metrics import compute_metrics
from rollservo_sim.simulator import simulate
from rollservo_msgs_util.ros import topics
from rollservo_msgs_util.bag.reader import BagReader
from rollservo_msgs_util.bag.report import fail_safe_onsets, plant_statuses
from rollservo_msgs_util.rig.rig import Rig
from rollservo_msgs_util.bag.series import decode_joint_states
from conftest import reserve_domain

pytestmark = pytest.mark.ros  # starts ROS processes (tests/conftest.py)

ROOT = Path(__file__).resolve().parents[1]


def _descendants(pid: int) -> list[int]:
    children: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                stat = Path(f"/proc/{entry}/stat").read_text()
            except OSError:
                continue
            ppid = int(stat[stat.rindex(")") + 2 :].split()[1])
            children.setdefault(ppid, []).append(int(entry))
    found, todo = [], [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            found.append(child)
            todo.append(child)
    return found


def _alive(pids: list[int]) -> list[str]:
    """Those of `pids` still running (zombies count as gone), with their command lines."""
    out = []
    for pid in pids:
        try:
            stat = Path(f"/proc/{pid}/stat").read_text()
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        if stat[stat.rindex(")") + 2] != "Z":
            out.append(f"{pid}: {cmd}")
    return out


def _start_and_wait_ready(tmp: Path, domain: int, duration: float = 60.0) -> subprocess.Popen:
    proc = subprocess.Popen(
        [
            sys.executable,
            str(ROOT / "run_rig.py"),
            "--lockstep",
            "--controller",
            "pid_ff",
            "--duration",
            str(duration),
            "--domain-id",
            str(domain),
            "--log-dir",
            str(tmp / "logs"),
            "--bag-dir",
            str(tmp / "bags"),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=tmp,
    )
    lines = []
    while line := proc.stderr.readline():
        lines.append(line)
        if line.startswith("rig ready"):
            return proc
    raise AssertionError("run_rig.py never got ready:\n" + "".join(lines))


def _log_tails(tmp: Path, lines: int = 40) -> str:
    """The last `lines` of each rig process's log (a stuck one's stacks end up there)."""
    return "\n".join(
        f"--- {log.name}\n" + "\n".join(log.read_text(errors="replace").splitlines()[-lines:])
        for log in sorted((tmp / "logs").rglob("*.log"))
    )


def _bag_dir(tmp: Path) -> Path:
    (bag,) = (tmp / "bags").iterdir()
    return bag


@pytest.fixture(scope="module", params=[signal.SIGKILL, signal.SIGHUP], ids=lambda s: s.name)
def killed_launcher(request, tmp_path_factory):
    """run_rig.py killed (or hung up) 1 s into its run, its rig waited for (at most 30 s),
    then the launcher: (the rig's pids, those still running then, s from the signal until
    none ran, bag dir, the tails of the rig's logs)."""
    tmp = tmp_path_factory.mktemp("killed_launcher")
    with reserve_domain() as domain:
        proc = _start_and_wait_ready(tmp, domain)
        rig = _descendants(proc.pid)
        time.sleep(1.0)  # mid-run
        os.kill(proc.pid, request.param)
        t0 = time.monotonic()
        while _alive(rig) and time.monotonic() < t0 + 30.0:
            time.sleep(0.01)
        gone_after_s, running = time.monotonic() - t0, _alive(rig)
        proc.wait(timeout=30)
        return rig, running, gone_after_s, _bag_dir(tmp), _log_tails(tmp)


def test_no_rig_process_outlives_a_killed_or_hung_up_launcher(killed_launcher):
    rig, running, _, bag, logs = killed_launcher
    assert len(rig) >= 3, rig  # recorder, plant, controller
    assert running == [], f"{running}\n{logs}"
    # the recorder closed the bag on the way out: it reads to the end
    reader = BagReader(bag)
    assert not reader.truncated
    assert sum(1 for _ in reader.messages([topics.POSITION])) > 100


@pytest.mark.realtime
def test_the_rig_of_a_killed_or_hung_up_launcher_is_gone_within_2_s(killed_launcher):
    """Measured here: 0.3 s after SIGKILL, 0.9-1.0 s after SIGHUP (the launcher itself,
    stopping the run in order and reporting it, exits after 1.8-2.3 s)."""
    _, running, gone_after_s, _, logs = killed_launcher
    print(f"every rig process gone {gone_after_s:.2f} s after the signal")
    assert gone_after_s <= 2.0, f"{running}\n{logs}"


def test_a_closed_terminal_stops_the_run_loudly_not_silently(tmp_path, domain_id):
    proc = _start_and_wait_ready(tmp_path, domain_id)
    time.sleep(1.0)
    proc.send_signal(signal.SIGHUP)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 4, err[-3000:]
    assert "run cut short (stopped by SIGHUP)" in err, err[-3000:]
    assert "Traceback" not in err, err[-3000:]
    assert "Traceback" not in (tmp_path / "logs" / "recorder.log").read_text()


# -- setpoints and rogue writers: an outside rclpy process beside a Rig ------------------

SETPOINTS = textwrap.dedent("""
    import json, sys, time
    import rclpy
    from rclpy.node import Node
    from rollservo_msgs_util.ros import topics
    rclpy.init(domain_id=int(sys.argv[1]))
    node = Node("outside_setpoints")
    count, values = int(sys.argv[2]), json.loads(sys.argv[3])
    pub = node.create_publisher(topics.TYPES[topics.SETPOINT], topics.SETPOINT,
                                topics.SETPOINT_QOS)
    end = time.monotonic() + 10.0
    while time.monotonic() < end and not topics.reaches_node(node, pub, topics.SETPOINT,
                                                             topics.CONTROLLER_NODE):
        time.sleep(0.01)
    running = []  # joined before the run: act once it runs (its first position sample)
    node.create_subscription(topics.TYPES[topics.POSITION], topics.POSITION,
                             running.append, topics.CONTROL_SUB_QOS)
    while not running and time.monotonic() < end + 60.0:
        rclpy.spin_once(node, timeout_sec=0.05)
    time.sleep(0.5)  # half a second into the run
    t0 = time.monotonic()
    for i in range(count):  # as fast as Python publishes
        msg = topics.TYPES[topics.SETPOINT]()
        msg.data = values[i % len(values)]
        pub.publish(msg)
    print(json.dumps({"sent": count, "rate_hz": count / (time.monotonic() - t0)}))
    time.sleep(0.5)  # let the last ones arrive
    node.destroy_node()
    rclpy.try_shutdown()
""")

ROGUE = textwrap.dedent("""
    import sys, time
    import rclpy
    from rclpy.node import Node
    from rollservo_msgs_util.ros import topics
    rclpy.init(domain_id=int(sys.argv[1]))
    node = Node("rogue_valve")
    pub = node.create_publisher(topics.TYPES[topics.COMMAND], topics.COMMAND,
                                topics.DATA_PUB_QOS)
    def answer(sample):  # u = 1 for every sample, with the sample's own stamp
        msg = topics.TYPES[topics.COMMAND]()
        msg.header.stamp = sample.header.stamp
        msg.name = [topics.VALVE_JOINT]
        msg.position = [1.0]
        pub.publish(msg)
    node.create_subscription(topics.TYPES[topics.POSITION], topics.POSITION, answer,
                             topics.CONTROL_SUB_QOS)
    from rclpy.experimental import EventsExecutor
    ex = EventsExecutor()
    ex.add_node(node)
    end = time.monotonic() + float(sys.argv[2])
    while time.monotonic() < end:
        ex.spin_once(timeout_sec=0.05)
    print("answered", flush=True)
""")


def _client(r: Rig, tmp: Path, source: str, node_name: str, *args: str) -> subprocess.Popen:
    """Start an outside client and the run once the rig has discovered it: a participant
    joining mid-run still disturbs the loop in about half the runs here (docs/benchmarks.md
    "Echo join", `bench/echo_join.py`) — that is measured there, not what these tests are
    about."""
    script = tmp / "client.py"
    script.write_text(source)
    proc = subprocess.Popen(
        [sys.executable, str(script), str(r.domain_id), *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=r.env,
    )
    deadline = time.monotonic() + 30.0
    while node_name not in r.monitor.node.get_node_names() and time.monotonic() < deadline:
        time.sleep(0.02)
    assert proc.poll() is None, proc.communicate()[1]
    r.wait_ready()
    return proc


def _finish(proc: subprocess.Popen) -> str:
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    return out


DURATION_S = 8.0


@pytest.fixture
def rig(tmp_path, domain_id):
    with Rig(
        "no_load_sine", "pid_ff", domain_id, log_dir=tmp_path, duration_s=DURATION_S, lockstep=True
    ) as r:
        r.start()  # the run itself starts in `_client`, once the client is discovered
        yield r


@pytest.fixture
def realtime_rig(tmp_path, domain_id):
    with Rig(
        "no_load_sine",
        "pid_ff",
        domain_id,
        rt_priority=20,
        log_dir=tmp_path,
        duration_s=DURATION_S,
    ) as r:
        r.start()
        yield r


def _offline_metrics(r: Rig) -> dict:
    m = compute_metrics(simulate(r.scenario, r.controller, duration_s=DURATION_S)[0])
    return {k: v for k, v in m.items() if k != "source"}


def _rig_metrics(r: Rig) -> dict:
    return {k: v for k, v in r.report().metrics.items() if k not in ("source", "bag")}


def _final(r: Rig, node: str) -> dict[str, str]:
    """Final /diagnostics values of `node` (stops the rig: they come at shutdown)."""
    r.stop()
    return r.monitor.final[node]


def _truth(r: Rig, field: str) -> np.ndarray:
    """One field of the plant's analysis truth topic in the bag, per tick."""
    bag = BagReader(r.record_dir)
    raw = [m.data for m in bag.messages([topics.TRUTH], log_time_order=False)]
    return decode_joint_states(raw).values[:, topics.TRUTH_FIELDS.index(field)]


def _applied_command(r: Rig) -> np.ndarray:
    """The valve command the plant applied, per tick."""
    return _truth(r, "applied_command")


def test_a_1_m_setpoint_is_rejected_with_one_line_and_the_cylinder_does_not_move(rig, tmp_path):
    _finish(_client(rig, tmp_path, SETPOINTS, "outside_setpoints", "1", "[1.0]"))
    rig.run_for(DURATION_S)
    ctrl = _final(rig, topics.CONTROLLER_NODE)
    assert int(ctrl["rejected_setpoints_outside_limits"]) == 1, ctrl
    assert int(ctrl["accepted_setpoints"]) == 0, ctrl
    log = (tmp_path / "controller.log").read_text()
    assert (
        log.count(
            "setpoint 1.0 m rejected (outside limits): the accepted window is [-0.005, 0.005] m"
        )
        == 1
    ), log
    # the cylinder kept following the scenario's 1 mm sine: the run is the offline one
    assert _rig_metrics(rig) == _offline_metrics(rig)


@pytest.mark.realtime
def test_a_setpoint_flood_is_rate_limited_and_keeps_the_valve_in_band(realtime_rig, tmp_path):
    """On the wall clock: in lockstep the loop keeps the controller so busy that only a few
    dozen of the flood's messages reach it (measured: 39 of 20 000), no flood at all."""
    rig = realtime_rig
    out = _finish(
        _client(rig, tmp_path, SETPOINTS, "outside_setpoints", "20000", "[0.2e-3, -0.2e-3]")
    )
    flood = json.loads(out.strip().splitlines()[-1])
    rig.run_for(DURATION_S)
    plant, ctrl = _final(rig, topics.PLANT_NODE), _final(rig, topics.CONTROLLER_NODE)
    print(
        f"flood: {flood}, {ctrl['accepted_setpoints']} accepted, "
        f"{ctrl['rejected_setpoints_too_frequent']} rate-limited; stale commands "
        f"{plant['stale_commands']}, missed samples {ctrl['missed_samples']}"
    )
    assert flood["rate_hz"] > 2000  # a real flood
    seconds = 20000 / flood["rate_hz"] + 0.5
    assert 1 <= int(ctrl["accepted_setpoints"]) <= seconds * 20 + 2  # max_rate_hz 20
    received = int(ctrl["accepted_setpoints"]) + int(ctrl["rejected_setpoints"])
    assert (
        int(ctrl["rejected_setpoints_too_frequent"])
        == received - int(ctrl["accepted_setpoints"])
        > 1000
    ), ctrl
    # (what the flood costs the loop, stale commands and missed samples, is measured, not
    # asserted: docs/guide/rig.md "Safety envelope")
    # each accepted change is ramped at max_speed_m_s (0.02 m/s): on every tick the valve
    # stays within what that speed needs (K_v = 25.67 mm/s per unit command) plus the
    # loop's margin; measured here, 5 runs: max |u| 0.834-0.838 over all 8000 ticks (0-9
    # stale commands). A stall of the controller alone during a ramp leaves the plant
    # holding a ramp command (offline: 10 ms of it overshoot to 0.97, 15 ms saturate).
    u = np.abs(_applied_command(rig))
    print(f"valve: max |u| {u.max():.3f} over {len(u)} ticks")
    assert len(u) >= 0.99 * DURATION_S / 1e-3, len(u)  # the plant recorded every tick
    assert np.max(u) <= 0.02 / 0.02567 + 0.15


def _plant_diag_when(r: Rig, predicate, timeout_s: float = 20.0) -> dict[str, str]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        entry = r.monitor.diagnostics.get(topics.PLANT_NODE)
        if entry is not None and predicate(entry[2]):
            return entry[2]
        time.sleep(0.01)
    raise AssertionError(
        f"plant diagnostics never met the condition: "
        f"{r.monitor.diagnostics.get(topics.PLANT_NODE)}"
    )


def test_a_rogue_valve_publisher_changes_nothing_and_is_reported(rig, tmp_path):
    rogue = _client(rig, tmp_path, ROGUE, "rogue_valve", "30.0")
    rig.run_for(DURATION_S)
    rogue.kill()
    rogue.wait()
    plant = _final(rig, topics.PLANT_NODE)
    assert int(plant["foreign_commands"]) > 1000, plant
    assert _rig_metrics(rig) == _offline_metrics(rig)  # not one sample changed
    _, problems = rig.assess()
    assert [p for p in problems if "from a writer other than the paired controller" in p]
    texts = [m.data for m in BagReader(rig.record_dir).messages([topics.DIAGNOSTICS])]
    assert any(b"without this run's token" in t and b"rogue_valve" in t for t in texts)


@pytest.mark.realtime
def test_a_rogue_valve_publisher_does_not_feed_the_watchdog(realtime_rig, tmp_path):
    rig = realtime_rig
    rogue = _client(rig, tmp_path, ROGUE, "rogue_valve", "8.0")
    seen = _plant_diag_when(rig, lambda v: int(v["foreign_commands"]) > 500)
    rogue_from_s = float(seen["sim_time_s"]) - 0.4  # it answered >= 500 samples by then
    time.sleep(0.3)
    controller = rig.procs["controller"]
    before_freeze_s = float(rig.monitor.diagnostics[topics.PLANT_NODE][2]["sim_time_s"])
    frozen_ns = time.time_ns()  # /diagnostics stamps are wall time in real time
    controller.send_signal(signal.SIGSTOP)  # the real writer freezes for 0.5 s: the rogue,
    time.sleep(0.5)  # still answering every sample, must not hold the plant's watchdog
    thawed_ns = time.time_ns()
    controller.send_signal(signal.SIGCONT)
    _finish(rogue)
    rig.run_for(DURATION_S)
    plant = _final(rig, topics.PLANT_NODE)
    # the freeze tripped the watchdog once (the rogue's commands did not feed it) and it held
    # while the rogue went on (before: 26 on/off in 1 s); judged within the freeze, and in
    # the second after it, where the controller's catch-up after SIGCONT may trip it once
    # more (a loaded host may stall the controller alone elsewhere in the run: CI once had
    # 3 events in 8 s at 15 ms/s of steal)
    statuses = plant_statuses(BagReader(rig.record_dir))
    onsets = [t for t, _ in fail_safe_onsets(statuses)]
    during = [t for t in onsets if frozen_ns <= t <= thawed_ns]
    after = [t for t in onsets if thawed_ns < t <= thawed_ns + 10**9]
    assert len(during) == 1 and len(after) <= 1, (during, after, frozen_ns, thawed_ns, plant)
    held = [v["fail_safe"] for t, v in statuses if during[0] <= t <= thawed_ns]
    assert held and set(held) == {"true"}, held
    # while the rogue answered and the controller ran, u = 1 was never applied (after the
    # freeze the controller itself saturates to catch up: that is its own command)
    u = _applied_command(rig)
    window = slice(int(rogue_from_s * 1000), int(before_freeze_s * 1000))
    assert window.stop - window.start >= 300, (rogue_from_s, before_freeze_s)
    assert np.max(np.abs(u[window])) < 0.2
