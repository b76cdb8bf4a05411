"""``rollservo-rig --controller external``: an outside node controls the plant.

The outside node is the example of ``docs/guide/external_controller.md`` (a P law in
~50 lines of rclpy), taken from the page and written to a temporary file, so the page's
example is what runs. It is started as a user would, beside the launcher, with the same
``ROLLSERVO_COMMAND_TOKEN``; the run must give what a run of ours gives: exit 0, a metrics
JSON over every sample, a complete bag. In lockstep unless what is tested needs the wall
clock (marked ``realtime``). Without the outside node the launcher gives up after
``--external-timeout`` (exit 1); without the token it refuses to start (exit 2).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from rollservo_msgs_util.bag.reader import BagReader
from rollservo_msgs_util.bag.report import build_report
from rollservo_msgs_util.bag.series import decode_joint_states
from rollservo_msgs_util.ros.run_info import frame_id_hash
from rollservo_msgs_util.rig.external import (
    STAND_IN_NODE,
    external_run_info,
    missing_endpoints,
    reference_values,
)
from rollservo_msgs_util.rig.health import EXIT_NODE_FAILED, EXIT_USAGE, PUBLISHED_KEYS
from rollservo_msgs_util.ros import topics
from rollservo_msgs_util.ros.lifeline import COMMAND_TOKEN_ENV, LAUNCHER_PID_ENV
from rollservo_msgs_util.ros.realtime import fifo_refusal
from rollservo_sim.scenario import load_scenario

pytestmark = pytest.mark.ros  # starts ROS processes (tests/conftest.py)

ROOT = Path(__file__).resolve().parents[1]
GUIDE = ROOT / "docs" / "guide" / "external_controller.md"
TOKEN = "5eed0f00c0ffee42"
BEGIN, END = (
    "<!-- external-controller-example:begin -->",
    "<!-- external-controller-example:end -->",
)


def _example() -> str:
    """The outside node of the guide (its fenced Python block between the markers)."""
    text = GUIDE.read_text(encoding="utf-8")
    block = text[text.index(BEGIN) + len(BEGIN) : text.index(END)].strip()
    assert block.startswith("```python\n") and block.endswith("```"), block[:80]
    return block[len("```python\n") : -3]


def _rig_argv() -> list[str]:
    """``rollservo-rig`` of this venv (``python run_rig.py`` if it is not installed)."""
    script = Path(sys.executable).with_name("rollservo-rig")
    return [str(script)] if script.exists() else [sys.executable, str(ROOT / "run_rig.py")]


def _env(domain: int, token: str | None = TOKEN) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != COMMAND_TOKEN_ENV}
    env["ROS_DOMAIN_ID"] = str(domain)
    if token is not None:
        env[COMMAND_TOKEN_ENV] = token
    return env


def _start_rig(
    tmp: Path, domain: int, *extra: str, token: str | None = TOKEN, lockstep: bool = True
) -> subprocess.Popen:
    return subprocess.Popen(
        [
            *_rig_argv(),
            "--controller",
            "external",
            *(["--lockstep"] if lockstep else []),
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
        env=_env(domain, token),
        start_new_session=True,
    )


OUTSIDE_PRIORITY = 20
"""SCHED_FIFO priority of the outside node in real time, as the rig's loops (when granted):
a node on the normal scheduler runs below the rig's recorder (19) and, on a 2-core host
with the plant, the recorder and the stand-in, missed ~8 % of the samples."""


def _start_outside(tmp: Path, domain: int, *, realtime: bool = False) -> subprocess.Popen:
    path = tmp / "p_controller.py"
    path.write_text(_example(), encoding="utf-8")
    fifo = realtime and fifo_refusal(OUTSIDE_PRIORITY) is None

    def promote() -> None:  # in the child, before it runs Python
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(OUTSIDE_PRIORITY))

    with open(tmp / "p_controller.log", "wb") as log:
        return subprocess.Popen(
            [sys.executable, str(path)],
            env=_env(domain),
            stdout=log,
            stderr=subprocess.STDOUT,
            cwd=tmp,
            start_new_session=True,
            preexec_fn=promote if fifo else None,
        )


def _stop(proc: subprocess.Popen) -> None:
    """Stop a process this test started, and its children (own session)."""
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGINT)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def _children_of_launcher(pid: int) -> list[int]:
    """Processes still running that the launcher `pid` started (its lifeline variable)."""
    found = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            environ = Path(f"/proc/{entry}/environ").read_bytes().split(b"\0")
        except OSError:
            continue
        if f"{LAUNCHER_PID_ENV}={pid}".encode() in environ:
            found.append(int(entry))
    return found


def _run_with_outside(tmp: Path, domain: int, *extra: str, lockstep: bool):
    outside = _start_outside(tmp, domain, realtime=not lockstep)
    rig = _start_rig(tmp, domain, *extra, lockstep=lockstep)
    try:
        out, err = rig.communicate(timeout=300)
    finally:
        _stop(rig)
        _stop(outside)
    log = (tmp / "p_controller.log").read_text(errors="replace")
    return rig, out + err + "\n--- outside node:\n" + log[-2000:]


def _check_complete_run(
    tmp: Path, rig: subprocess.Popen, text: str, ticks: int, *, every_answer: bool = True
) -> dict:
    """Exit 0, metrics over every sample, the bag complete: what a run of ours gives.
    `every_answer`: the outside node answered every sample (lockstep: it must; in real
    time a Python node may miss a few, within the 1 % the exit code allows)."""
    assert rig.returncode == 0, text[-4000:]
    assert "untrustworthy" not in text, text[-4000:]
    assert not _children_of_launcher(rig.pid), "a child of the launcher outlived it"
    m = json.loads((tmp / "m.json").read_text())
    assert m["controller"] == "external" and m["scenario"] == "no_load_step"
    assert m["samples"] == ticks and m["problems"] == [], m
    assert m["finite"] and m["max_abs_command"] <= 1.0
    health = m["health"]
    assert health["ticks"] == health["expected_ticks"] == ticks
    answered = health["controller_samples"]  # what the stand-in saw
    assert answered == ticks if every_answer else answered >= 0.99 * ticks, health
    assert sorted(health["published"]) == sorted(PUBLISHED_KEYS)
    for topic, n in health["published"].items():
        assert health["recorded"].get(topic, 0) >= n, topic  # + resent samples
    assert health["published"][topics.REFERENCE] == ticks
    assert health["published"][topics.COMMAND] == answered
    assert health["published"][topics.ESTIMATE] == 0
    # the bag: every sample's position, truth, reference and the outside node's answer
    (bag,) = (tmp / "bags").iterdir()
    reader = BagReader(bag)
    for topic in (topics.POSITION, topics.TRUTH, topics.REFERENCE):
        data = decode_joint_states([msg.data for msg in reader.messages([topic])])
        assert len(np.unique(data.stamps_ns)) == ticks, topic
    commands = decode_joint_states([msg.data for msg in reader.messages([topics.COMMAND])])
    assert len(np.unique(commands.stamps_ns)) == answered  # every answer seen is recorded
    assert np.all(commands.frame_hashes == frame_id_hash(TOKEN))  # the token, every one
    report = build_report(bag)
    assert report.gaps["samples_aligned"] == ticks
    missing = {k: v for k, v in report.gaps.items() if k.startswith("missing_") and v}
    assert missing in ({}, {"missing_valve_command": ticks - answered}), report.gaps
    # the metrics JSON is the report of the bag, as for a controller of ours
    for key, value in report.metrics.items():
        if isinstance(value, float) and not np.isfinite(value):
            assert m[key] is None, key  # JSON null
        elif key != "bag":
            assert m[key] == value, key
    info = report.info[-1]
    assert info["controller"] == "external" and info["reference"]["kind"] == "step"
    assert info["command_frame_id_hash"] == frame_id_hash(TOKEN)
    assert "stamp_origin_ns" in info
    statuses = [
        msg for msg in reader.messages([topics.DIAGNOSTICS]) if STAND_IN_NODE.encode() in msg.data
    ]
    assert statuses, "no /diagnostics of the stand-in in the bag"
    return m


def test_an_outside_p_controller_drives_a_complete_lockstep_run(tmp_path, domain_id):
    rig, text = _run_with_outside(
        tmp_path, domain_id, "--scenario", "no_load_step", "--duration", "10", lockstep=True
    )
    m = _check_complete_run(tmp_path, rig, text, 10_000)
    # a P law on a 1 mm step: settled, no overshoot, tracking at rest well inside 1 um
    assert m["max_abs_error_after_settle_m"] < 1e-6, m
    assert m["overshoot"] < 0.01, m


@pytest.mark.realtime
def test_an_outside_p_controller_drives_a_complete_real_time_run(tmp_path, domain_id):
    rig, text = _run_with_outside(
        tmp_path, domain_id, "--scenario", "no_load_step", "--duration", "10", lockstep=False
    )
    m = _check_complete_run(tmp_path, rig, text, 10_000, every_answer=False)
    assert m["health"]["fail_safe_events"] == 0
    assert m["max_abs_error_after_settle_m"] < 1e-6, m


def test_without_an_outside_node_the_rig_exits_1_after_the_start_up_timeout(tmp_path, domain_id):
    rig = _start_rig(tmp_path, domain_id, "--duration", "2", "--external-timeout", "3")
    try:
        out, err = rig.communicate(timeout=240)
    finally:
        _stop(rig)
    assert rig.returncode == EXIT_NODE_FAILED, (out + err)[-3000:]
    lines = [x for x in err.splitlines() if x.startswith("run_rig.py:")]
    assert len(lines) == 1, err[-3000:]
    assert lines[0].startswith(
        "run_rig.py: no external controller: nothing subscribed /rollservo/position and "
        "published /rollservo/valve_command within 3 s"
    ), lines
    assert f"ROS_DOMAIN_ID={domain_id}" in lines[0]
    assert "rig waiting up to 3 s for an external controller" in err
    assert "rig ready" not in err  # the plant never started
    assert not _children_of_launcher(rig.pid), "a child of the launcher outlived it"


@pytest.mark.parametrize("token", [None, ""])
def test_external_mode_without_the_token_refuses_to_start_with_exit_2(tmp_path, token):
    started = time.monotonic()
    result = subprocess.run(
        [*_rig_argv(), "--controller", "external", "--log-dir", str(tmp_path / "logs")],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
        env=_env(0, token),
    )
    assert result.returncode == EXIT_USAGE, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: --controller external needs"), lines
    assert COMMAND_TOKEN_ENV in lines[0] and "header.frame_id" in lines[0]
    assert not (tmp_path / "logs").exists()  # nothing started
    assert not (tmp_path / "bags").exists()
    assert time.monotonic() - started < 60


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--controller", "external", "--offline"], "does not go with --offline"),
        (["--external-timeout", "5"], "--external-timeout needs --controller external"),
        (["--controller", "external", "--external-timeout", "0"], "must be a number of seconds"),
    ],
)
def test_external_mode_argument_errors_exit_2(tmp_path, args, needle):
    result = subprocess.run(
        [*_rig_argv(), *args],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
        env=_env(0),
    )
    assert result.returncode == EXIT_USAGE, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and needle in lines[0], lines


def test_what_the_launcher_still_waits_for_is_said_in_one_sentence():
    def say(**kw):
        args = {
            "readers": [],
            "writers": [],
            "best_effort_writers": [],
            "stand_in_matched": False,
            "recorder_subscribed": False,
        }
        return missing_endpoints(**{**args, **kw})

    assert say() == (f"nothing subscribed {topics.POSITION} and published {topics.COMMAND}")
    assert say(readers=["p"]) == (
        f"p subscribed {topics.POSITION}, but nothing published {topics.COMMAND}"
    )
    assert "best effort, the rig needs a reliable writer" in say(
        readers=["p"], writers=["p"], best_effort_writers=["p"]
    )
    assert say(writers=["p"], stand_in_matched=True) == (
        f"p published {topics.COMMAND}, but nothing subscribed {topics.POSITION}"
    )
    assert "recorder" in say(readers=["p"], writers=["p"], stand_in_matched=True)
    assert (
        say(readers=["p"], writers=["p"], stand_in_matched=True, recorder_subscribed=True) is None
    )


def test_the_run_info_of_an_external_run_has_every_field_of_ours_and_the_reference():
    scenario = load_scenario("no_load_sine")
    doc = external_run_info(
        scenario, duration_s=7.0, command_token=TOKEN, stamp_origin_ns=123, revision=1
    )
    for key in (
        "scenario",
        "controller",
        "control_period_s",
        "settle_time_s",
        "duration_s",
        "reference_kind",
        "step_time_s",
        "amplitude_m",
        "load_step_time_s",
        "known_model",
        "command_frame_id_hash",
        "stamp_origin_ns",
        "valid_from_stamp_ns",
        "revision",
    ):
        assert key in doc, key
    assert doc["controller"] == "external" and doc["duration_s"] == 7.0
    assert doc["command_frame_id_hash"] == frame_id_hash(TOKEN)
    assert len(doc["known_model"]) == 4 and doc["known_model"][3] > 0  # b0
    assert doc["reference"] == {
        "kind": "sine",
        "offset_m": 0.0,
        "amplitude_m": 1e-3,
        "angular_frequency_rad_s": 1.0,
        "step_time_s": 0.0,
    }
    json.dumps(doc)  # JSON-ready


def test_the_reference_of_an_external_run_is_x_d_and_its_derivatives():
    params = load_scenario("no_load_sine").reference
    t, h = 0.7, 1e-4
    x, r1, r2, r3, r4 = reference_values(params, t)
    assert x == r1 == pytest.approx(1e-3 * np.sin(t))
    d = [reference_values(params, t + s * h) for s in (-1, 1)]
    assert r2 == pytest.approx((d[1][0] - d[0][0]) / (2 * h), rel=1e-6)
    assert r3 == pytest.approx((d[1][2] - d[0][2]) / (2 * h), rel=1e-6)
    assert r4 == pytest.approx((d[1][3] - d[0][3]) / (2 * h), rel=1e-6)
    step = load_scenario("no_load_step").reference
    assert reference_values(step, 0.49)[0] == 0.0
    assert reference_values(step, 0.5) == (1e-3, 1e-3, 0.0, 0.0, 0.0)
