"""``run_rig.py`` fails loudly: a run that cannot be trusted exits non-zero with one line
per reason, and a second rig on a domain refuses to start.

Each test runs ``run_rig.py`` as a user would (a subprocess on its own reserved domain)
and disturbs it the way users do: Ctrl-C, a recorder that stops, a second rig. In lockstep
unless what is tested needs the wall clock (marked ``realtime``).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from rollservo_msgs_util.ros import topics
from rollservo_msgs_util.bag.reader import BagReader
from rollservo_msgs_util.rig.health import (
    EXIT_DOMAIN_IN_USE,
    EXIT_UNTRUSTWORTHY,
    PUBLISHED_KEYS,
    exit_code,
)
from rollservo_msgs_util.rig.recorder_process import RecorderResult
from rollservo_msgs_util.bag.report import build_report, plant_statuses
from rollservo_msgs_util.rig.rig import Rig
from rollservo_msgs_util.bag.series import decode_joint_states

pytestmark = pytest.mark.ros  # starts ROS processes (tests/conftest.py)

ROOT = Path(__file__).resolve().parents[1]


def _start_rig(tmp: Path, domain: int, *extra: str, duration: float = 4.0, lockstep: bool = True):
    return subprocess.Popen(
        [
            sys.executable,
            str(ROOT / "run_rig.py"),
            *(["--lockstep"] if lockstep else []),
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
            "--metrics-json",
            str(tmp / "m.json"),
            *extra,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=tmp,
    )


def _wait_ready(proc: subprocess.Popen, timeout_s: float = 90.0) -> list[str]:
    """stderr lines up to the "rig ready" line (the plant is at tick 0 then)."""
    lines, deadline = [], time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        line = proc.stderr.readline()
        if not line:
            break
        lines.append(line)
        if line.startswith("rig ready"):
            return lines
    raise AssertionError("run_rig.py never got ready:\n" + "".join(lines))


def _child(parent: int, needle: str) -> int:
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry}/stat").read_text()
            cmd = Path(f"/proc/{entry}/cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        if int(stat[stat.rindex(")") + 2 :].split()[1]) == parent and needle in cmd:
            return int(entry)
    raise AssertionError(f"no child of {parent} runs {needle!r}")


def _problems(proc: subprocess.Popen, before: list[str]) -> tuple[int, list[str], str]:
    out, err = proc.communicate(timeout=180)
    err = "".join(before) + err
    lines = [x for x in err.splitlines() if x.startswith("run_rig.py: untrustworthy run:")]
    return proc.returncode, lines, out + err


def test_ctrl_c_mid_run_exits_4_and_says_the_run_was_cut_short(tmp_path, domain_id):
    proc = _start_rig(tmp_path, domain_id, duration=30.0)
    before = _wait_ready(proc)
    time.sleep(2.0)  # some of the run, not all of it
    proc.send_signal(signal.SIGINT)
    code, lines, text = _problems(proc, before)
    assert code == EXIT_UNTRUSTWORTHY, text[-3000:]
    cut = [x for x in lines if "run cut short (stopped by SIGINT)" in x]
    assert len(cut) == 1 and "of 30000 plant ticks" in cut[0], text[-3000:]
    health = json.loads((tmp_path / "m.json").read_text())["health"]
    assert 0 < health["ticks"] < 30000
    assert health["stopped_by"] == "SIGINT"
    # every message published before the stop is in the bag; a sample whose answer was
    # late (a loaded host) was sent again and counts in both, the truth once per tick
    recorded, published = health["recorded"], health["published"]
    assert recorded[topics.POSITION] == published[topics.POSITION] >= health["ticks"]
    assert recorded[topics.TRUTH] == published[topics.TRUTH] == health["ticks"]


def test_a_bag_holding_fewer_messages_than_published_makes_the_launcher_exit_4(tmp_path):
    """The launcher's judgement of a finished run (`Rig.assess`, then `health.exit_code`)
    on the counts its recorder reported: the rule the realtime test below sees a stopped
    recorder trip, without the wall clock."""
    published = {
        topics.POSITION: 9000,
        topics.TRUTH: 9000,
        topics.COMMAND: 9000,
        topics.REFERENCE: 9000,
        topics.ESTIMATE: 0,
    }
    plant = {"tick": "9000", "published_position": "9000", "published_truth": "9000"}
    controller = {"published_command": "9000", "published_reference": "9000"}
    recorded = {**published, topics.POSITION: 6123}
    rig = Rig("no_load_sine", "pid_ff", 0, log_dir=tmp_path, duration_s=9.0)
    try:
        rig.monitor = SimpleNamespace(
            final={topics.PLANT_NODE: plant, topics.CONTROLLER_NODE: controller}
        )
        rig.recorder.result = RecorderResult(
            bag=tmp_path,
            ok=True,
            error=None,
            message_count=sum(recorded.values()),
            topics={t: {"type": "x", "message_count": n} for t, n in recorded.items()},
        )
        health, problems = rig.assess()
    finally:
        rig.monitor = None
        rig.close()
    assert health["recorded"][topics.POSITION] == 6123
    assert problems == [
        f"bag incomplete: {topics.POSITION} holds 6123 of 9000 published messages (2877 lost)"
    ]
    assert (
        exit_code(recording_ok=True, node_codes={"plant": 0, "controller": 0}, problems=problems)
        == EXIT_UNTRUSTWORTHY
    )


@pytest.mark.realtime
def test_samples_missing_from_the_bag_exit_4_naming_topic_and_count(tmp_path, domain_id):
    proc = _start_rig(tmp_path, domain_id, duration=9.0, lockstep=False)
    before = _wait_ready(proc)
    recorder = _child(proc.pid, "rollservo_msgs_util record")
    # longer than its sockets (4 MiB: ~1-2 s of the rig) and the writers' 1 s of history
    os.kill(recorder, signal.SIGSTOP)
    time.sleep(6.0)
    os.kill(recorder, signal.SIGCONT)
    code, lines, text = _problems(proc, before)
    assert code == EXIT_UNTRUSTWORTHY, text[-3000:]
    missing = [x for x in lines if "bag incomplete: /rollservo/position holds" in x]
    assert len(missing) == 1, text[-3000:]
    health = json.loads((tmp_path / "m.json").read_text())["health"]
    assert (
        health["recorded"]["/rollservo/position"]
        < health["published"]["/rollservo/position"]
        == 9000
    )
    assert "INCOMPLETE" in text


def test_a_second_rig_on_the_same_domain_refuses_to_start_and_the_first_runs_on(
    tmp_path, domain_id
):
    domain = domain_id
    with Rig(
        "no_load_sine",
        "pid_ff",
        domain,
        log_dir=tmp_path / "first",
        duration_s=60.0,
        lockstep=True,
    ) as first:
        first.start()
        first.wait_ready()
        second = subprocess.run(
            [
                sys.executable,
                str(ROOT / "run_rig.py"),
                "--duration",
                "2",
                "--domain-id",
                str(domain),
                "--log-dir",
                str(tmp_path / "second"),
                "--no-record",
            ],
            capture_output=True,
            text=True,
            timeout=120,
            cwd=tmp_path,
        )
        assert second.returncode == EXIT_DOMAIN_IN_USE, second.stderr[-3000:]
        errors = [x for x in second.stderr.splitlines() if x.startswith("run_rig.py:")]
        assert len(errors) == 1, second.stderr[-3000:]
        assert f"another rig is running on ROS_DOMAIN_ID={domain}" in errors[0]
        assert "(nodes rollservo_" in errors[0]  # whichever were discovered first
        for node in ("plant", "controller"):  # started, held at the gate, never joined
            assert (tmp_path / "second" / f"{node}.log").read_text() == "", node
        first.run_for(3.0)
        first.stop()
        health, problems = first.assess(stopped_by=None)
        # the refused rig published nothing here: only its launcher looked at the graph
        assert not [p for p in problems if "bag incomplete" in p], problems


def test_a_complete_lockstep_run_exits_0_with_no_problem_and_every_count_complete(
    tmp_path, domain_id
):
    proc = _start_rig(tmp_path, domain_id, duration=3.0)
    code, lines, text = _problems(proc, [])
    m = json.loads((tmp_path / "m.json").read_text())
    assert code == 0 and m["problems"] == [] and lines == [], text[-3000:]
    health = m["health"]
    assert health["ticks"] == health["expected_ticks"] == 3000
    assert sorted(health["published"]) == sorted(PUBLISHED_KEYS)
    for topic, n in health["published"].items():
        if topic != "/rollservo/eso_estimate":  # pid_ff has no observer
            assert n > 0
        assert health["recorded"].get(topic, 0) >= n, topic  # + resent samples


def test_a_stopped_recorder_pauses_a_lockstep_run_and_the_bag_loses_nothing(tmp_path, domain_id):
    """The real-time twin of this loses samples (the test above); in lockstep the loop
    waits for the recorder's acknowledgements, so nothing is lost."""
    proc = _start_rig(tmp_path, domain_id, duration=6.0)
    before = _wait_ready(proc)
    recorder = _child(proc.pid, "rollservo_msgs_util record")
    time.sleep(1.0)
    os.kill(recorder, signal.SIGSTOP)
    time.sleep(2.5)
    os.kill(recorder, signal.SIGCONT)
    code, lines, text = _problems(proc, before)
    assert code == 0, text[-3000:]
    health = json.loads((tmp_path / "m.json").read_text())["health"]
    assert sorted(health["published"]) == sorted(PUBLISHED_KEYS)
    for topic, n in health["published"].items():  # a resent sample and its repeated
        assert health["recorded"].get(topic, 0) >= n, topic  # answer are recorded twice
    assert health["ticks"] == 6000
    assert health["recorded"]["/clock"] == 6000  # every simulated time too


@pytest.mark.realtime
def test_a_frozen_host_is_caught_up_without_fail_safe_or_stale_commands(tmp_path, domain_id):
    """Both nodes frozen for 120 ms (what a VM pause does): the plant catches the missed
    periods up paced by the controller's answers, so they see the commands they would have
    seen on time — no fail-safe, no clock slip, no stale command from the freeze. (The
    rule on a fake clock, tick by tick: tests/test_plant_node_clock.py; this checks it
    holds with real processes frozen by the kernel.)"""
    proc = _start_rig(tmp_path, domain_id, duration=6.0, lockstep=False)
    before = _wait_ready(proc)
    nodes = [_child(proc.pid, "rollservo_plant"), _child(proc.pid, "rollservo_controller")]
    time.sleep(2.0)
    frozen_ns = time.time_ns()  # stamps are wall time (the ROS clock)
    for pid in nodes:
        os.kill(pid, signal.SIGSTOP)
    time.sleep(0.12)
    for pid in reversed(nodes):
        os.kill(pid, signal.SIGCONT)
    thawed_ns = time.time_ns()
    code, lines, text = _problems(proc, before)
    health = json.loads((tmp_path / "m.json").read_text())["health"]
    assert health["ticks"] == 6000, text[-3000:]
    assert health["late_ticks"] >= 100  # the freeze was caught up, not skipped
    assert health["max_tick_lateness_ms"] >= 100
    assert health["clock_slips"] == 0, text[-3000:]
    # no fail-safe from the freeze (a loaded host may stall the controller alone elsewhere)
    (bag,) = (tmp_path / "bags").iterdir()
    reader = BagReader(bag)
    fail_safe_at = [t for t, values in plant_statuses(reader) if values["fail_safe"] == "true"]
    assert not [t for t in fail_safe_at if frozen_ns <= t < thawed_ns + 10**9], text[-3000:]
    # the ~120 frozen periods got their own commands (a back-to-back catch-up made one stale
    # command per frozen period); the truth topic says per tick, so the stale commands a
    # loaded host makes elsewhere in the run do not count
    truth = decode_joint_states([m.data for m in reader.messages([topics.TRUTH])])
    in_freeze = (truth.stamps_ns >= frozen_ns) & (truth.stamps_ns < thawed_ns)
    age = truth.values[in_freeze, topics.TRUTH_FIELDS.index("command_age_periods")]
    assert len(age) >= 100 and np.count_nonzero(age >= 1) <= len(age) // 4, (
        np.count_nonzero(age >= 1),
        len(age),
        text[-3000:],
    )


@pytest.mark.realtime
def test_a_frozen_controller_is_caught_up_without_saturation_or_overshoot(tmp_path, domain_id):
    """The controller alone stopped for 100 ms (SIGSTOP: a host without real-time priority
    at its worst): the plant holds, plays the last packet and goes fail-safe; the resumed
    controller steps through its backlog and re-engages bumplessly (answering the backlog
    sample by sample drove the valve to -1 and +1: -145 um from 37 um). The same fault,
    seeded, offline and in lockstep: tests/test_stalls.py, tests/test_lockstep.py."""
    proc = _start_rig(
        tmp_path, domain_id, "--scenario", "load_noise", duration=6.0, lockstep=False
    )
    before = _wait_ready(proc)
    controller = _child(proc.pid, "rollservo_controller")
    time.sleep(3.0)  # past the settle time
    frozen_ns = time.time_ns()  # stamps are wall time (the ROS clock)
    os.kill(controller, signal.SIGSTOP)
    time.sleep(0.1)
    os.kill(controller, signal.SIGCONT)
    _, _, text = _problems(proc, before)
    (bag,) = (tmp_path / "bags").iterdir()
    report = build_report(bag, keep_series=True)
    series = report.series
    origin_ns = next(i["stamp_origin_ns"] for i in report.info if "stamp_origin_ns" in i)
    t_frozen = (frozen_ns - origin_ns) * 1e-9  # the series' time axis starts at t0
    e, u = series["x_d"] - series["x"], series["u"]
    window = (series.t >= t_frozen) & (series.t < t_frozen + 0.4)
    k = np.flatnonzero(window)[np.argmax(np.abs(e[window]))]  # the resume: the peak
    after = e[k : k + 500]
    overshoot = max(0.0, after.max() if e[k] < 0 else -after.min())
    assert abs(e[k]) > 10e-6, text[-3000:]  # the cylinder drifted while it was frozen
    assert overshoot <= 0.25 * abs(e[k]) + 2e-6, (overshoot, e[k], text[-3000:])
    assert np.abs(u[window]).max() < 1.0, text[-3000:]
    assert report.metrics["max_abs_error_after_settle_m"] <= abs(e[k]) + 2e-6
