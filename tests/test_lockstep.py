"""Lockstep rig (``run_rig.py --lockstep``) against the offline simulator: the same loop
over ROS topics in simulated time gives the same metrics, number for number.

Every shipped scenario x controller is a test of its own (``-k load_noise-pid_ff``), each a
case of one persistent lockstep rig (`rollservo_msgs_util.rig.session`, recording
included) that this module starts once; the offline side runs in this process
(``run_rig.py --offline``'s own ``main``). `DURATION_S` covers the settle time and the load
steps of every scenario (full-length runs of all of them: ``python bench/lockstep_speed.py
--all``). The command-line paths (one run, several cases, Ctrl-C) run ``run_rig.py`` as a
user does.
"""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from rollservo_controller.controllers import CONTROLLERS
from rollservo_msgs_util.rig.launcher import build_parser
from rollservo_msgs_util.rig.launcher import main as run_rig_main
from rollservo_msgs_util.rig.rig import StopRequest, run_case
from rollservo_msgs_util.rig.session import LockstepSession
from rollservo_sim.metrics import write_metrics_json
from rollservo_sim.scenario import list_scenarios

from conftest import reserve_domain

pytestmark = pytest.mark.ros  # starts ROS processes (tests/conftest.py)

ROOT = Path(__file__).resolve().parents[1]
DURATION_S = 2.5
CASES = [(s, c) for s in list_scenarios() for c in CONTROLLERS]


def _lockstep_argv(
    scenario: str, controller: str, duration_s: float, domain: int, *extra: str
) -> list[str]:
    """``run_rig.py --lockstep`` of `scenario` x `controller` (each may name several)."""
    return [
        sys.executable,
        str(ROOT / "run_rig.py"),
        "--lockstep",
        "--scenario",
        scenario,
        "--controller",
        controller,
        "--duration",
        str(duration_s),
        "--domain-id",
        str(domain),
        *extra,
    ]


def _lockstep(tmp: Path, scenario: str, controller: str, *extra: str) -> tuple[dict, str]:
    out = tmp / f"{Path(scenario).stem}-{controller}.json"  # (a name, or a file's path)
    with reserve_domain() as domain:
        proc = subprocess.run(
            _lockstep_argv(
                scenario,
                controller,
                DURATION_S,
                domain,
                "--bag-dir",
                str(tmp / "bags"),
                "--log-dir",
                str(tmp / f"logs-{Path(scenario).stem}-{controller}"),
                "--metrics-json",
                str(out),
                *extra,
            ),
            capture_output=True,
            text=True,
            timeout=600,
        )
    assert proc.returncode == 0, (
        f"{scenario}/{controller}: exit {proc.returncode}\n{proc.stderr[-3000:]}"
    )
    return json.loads(out.read_text()), proc.stderr


def _offline(tmp: Path, scenario: str, controller: str, duration_s: float = DURATION_S) -> dict:
    """``run_rig.py --offline`` (in this process) of one case: its metrics."""
    out = tmp / f"{Path(scenario).stem}-{controller}-offline.json"
    argv = ["--offline", "--scenario", scenario, "--controller", controller]
    code = run_rig_main([*argv, "--duration", str(duration_s), "--metrics-json", str(out)])
    assert code == 0, f"offline {scenario}/{controller}: exit {code}"
    return json.loads(out.read_text())


def _differences(offline: dict, lockstep: dict) -> dict:
    """Keys of the offline metrics whose lockstep value is not the same number."""

    def same(a, b):
        if isinstance(a, float) and isinstance(b, float):
            return a == b or (math.isnan(a) and math.isnan(b))
        return a == b

    return {
        k: (v, lockstep.get(k))
        for k, v in offline.items()
        if k != "source" and not same(v, lockstep.get(k))
    }


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    """One persistent lockstep rig for the module's cases."""
    logs = tmp_path_factory.mktemp("session-logs")
    with reserve_domain() as domain, LockstepSession(domain, log_dir=logs) as rig:
        rig.start()
        yield rig


def _case(session: LockstepSession, tmp: Path, scenario: str, controller: str) -> dict:
    """One case of `session` as ``run_rig.py --lockstep`` runs it: its metrics."""
    args = build_parser().parse_args(["--lockstep", "--no-record"])
    rig = session.case(scenario, controller, duration_s=DURATION_S)
    code, metrics = run_case(rig, args, DURATION_S, StopRequest())
    assert code == 0 and metrics is not None, (
        f"{scenario}/{controller}: exit {code}; see the logs in {session.log_dir}"
    )
    out = tmp / "lockstep.json"
    write_metrics_json(metrics, out)  # as run_rig.py writes it (nan as null)
    return json.loads(out.read_text())


@pytest.mark.parametrize(("scenario", "controller"), CASES, ids=[f"{s}-{c}" for s, c in CASES])
def test_a_case_of_the_persistent_lockstep_rig_gives_its_offline_metrics(
    session, tmp_path, scenario, controller
):
    lockstep = _case(session, tmp_path, scenario, controller)
    assert not _differences(_offline(tmp_path, scenario, controller), lockstep)
    assert not lockstep["problems"]


def test_every_shipped_scenario_and_controller_is_a_case():
    assert len(CASES) == len(list_scenarios()) * len(CONTROLLERS) >= 50


def test_a_controller_freeze_and_a_latency_burst_give_the_offline_metrics_in_lockstep(tmp_path):
    # the plant does not wait for the answers a freeze holds and runs ahead; the
    # controller keeps every sample, steps through them at the freeze's end and answers
    # the newest (a reader depth of 10 lost 16 of the 100 held samples)
    scenario = str(ROOT / "tests" / "data" / "freeze_and_burst.yaml")
    lockstep, stderr = _lockstep(tmp_path, scenario, "ntsmc_adrc", "--no-record")
    assert not _differences(_offline(tmp_path, scenario, "ntsmc_adrc"), lockstep)
    assert "untrustworthy" not in stderr  # the freeze's stale periods are the scenario's


def _children(pid: int) -> list[int]:
    """Pids of the processes `pid` started."""
    out = subprocess.run(["ps", "-eo", "pid,ppid"], capture_output=True, text=True).stdout
    return [int(p) for p, pp in (line.split() for line in out.splitlines()[1:]) if int(pp) == pid]


def _alive(pids: list[int], within_s: float = 2.0) -> list[int]:
    """Those of `pids` still running `within_s` from now."""
    deadline = time.monotonic() + within_s
    while (alive := [p for p in pids if Path(f"/proc/{p}").exists()]) and (
        time.monotonic() < deadline
    ):
        time.sleep(0.05)
    return alive


def test_several_cases_run_in_one_session_with_a_bag_each(tmp_path):
    out = tmp_path / "cases.json"
    with reserve_domain() as domain:
        proc = subprocess.run(
            _lockstep_argv(
                "no_load_sine,load_noise",
                "pid_ff",
                0.5,
                domain,
                "--bag-dir",
                str(tmp_path / "bags"),
                "--metrics-json",
                str(out),
            ),
            capture_output=True,
            text=True,
            timeout=300,
        )
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = json.loads(out.read_text())
    assert [(r["scenario"], r["controller"]) for r in rows] == [
        ("no_load_sine", "pid_ff"),
        ("load_noise", "pid_ff"),
    ]
    bags = sorted(p.name.rsplit("-", 2)[0] for p in (tmp_path / "bags").iterdir())
    assert bags == ["load_noise-pid_ff", "no_load_sine-pid_ff"]
    assert proc.stderr.count("rig ready on") == 2
    assert proc.stdout.count("no_load_sine") == 2  # its own row, then the table of both


def test_ctrl_c_ends_a_session_within_its_case_and_leaves_nothing(tmp_path):
    out = tmp_path / "cases.json"
    with reserve_domain() as domain:
        proc = subprocess.Popen(
            _lockstep_argv("all", "all", 1, domain, "--no-record", "--metrics-json", str(out)),
            stderr=subprocess.PIPE,
            stdout=subprocess.DEVNULL,
            text=True,
        )
        try:
            assert proc.stderr is not None
            ready = 0
            for line in proc.stderr:  # the second case is running
                ready += line.startswith("rig ready on")
                if ready == 2:
                    break
            children = _children(proc.pid)
            proc.send_signal(signal.SIGINT)
            started = time.monotonic()
            stderr = proc.stderr.read()
            code = proc.wait(30)
            took = time.monotonic() - started
        finally:
            if proc.poll() is None:
                proc.kill()
    assert len(children) == 3, children  # plant, controller, recorder
    assert code == 4 and took < 15, (code, took, stderr[-2000:])  # as a one-run rig's
    assert "run cut short (stopped by SIGINT)" in stderr
    assert "SIGINT: cases left out" in stderr
    assert "Traceback" not in stderr
    rows = json.loads(out.read_text())
    assert [r["controller"] for r in rows][:1] == [CONTROLLERS[0]]  # the cases that ran
    assert len(rows) <= 2
    assert not _alive(children)
