"""Lockstep rig (``run_rig.py --lockstep``) against the offline simulator: the same loop
over ROS topics in simulated time gives the same metrics, number for number.

Every shipped scenario x controller runs as a user would run it (a ``run_rig.py``
subprocess each, recording included); lockstep does not depend on the wall clock, so the
runs go two at a time on their own domains without changing a digit. `DURATION_S`
covers the settle time and the load steps of every scenario (full-length runs of all of
them: ``python bench/lockstep_speed.py --all``).
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from rollservo_controller.controllers import CONTROLLERS
from rollservo_sim.scenario import list_scenarios

from conftest import reserve_domain

ROOT = Path(__file__).resolve().parents[1]
DURATION_S = 2.5
PARALLEL_RUNS = 2


def _lockstep(tmp: Path, scenario: str, controller: str, *extra: str) -> tuple[dict, str]:
    out = tmp / f"{Path(scenario).stem}-{controller}.json"  # (a name, or a file's path)
    with reserve_domain() as domain:
        proc = subprocess.run(
            [
                sys.executable,
                str(ROOT / "run_rig.py"),
                "--lockstep",
                "--scenario",
                scenario,
                "--controller",
                controller,
                "--duration",
                str(DURATION_S),
                "--domain-id",
                str(domain),
                "--bag-dir",
                str(tmp / "bags"),
                "--log-dir",
                str(tmp / f"logs-{Path(scenario).stem}-{controller}"),
                "--metrics-json",
                str(out),
                *extra,
            ],
            capture_output=True,
            text=True,
            timeout=600,
        )
    assert proc.returncode == 0, (
        f"{scenario}/{controller}: exit {proc.returncode}\n{proc.stderr[-3000:]}"
    )
    return json.loads(out.read_text()), proc.stderr


def _offline(tmp: Path, scenario: str, controller: str, duration_s: float = DURATION_S) -> dict:
    out = tmp / f"{Path(scenario).stem}-{controller}-offline.json"
    proc = subprocess.run(
        [
            sys.executable,
            str(ROOT / "run_rig.py"),
            "--offline",
            "--scenario",
            scenario,
            "--controller",
            controller,
            "--duration",
            str(duration_s),
            "--metrics-json",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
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


def test_every_scenario_and_controller_gives_the_offline_metrics_in_lockstep(tmp_path):
    cases = [(s, c) for s in list_scenarios() for c in CONTROLLERS]

    def compare(case):
        scenario, controller = case
        lockstep, _ = _lockstep(tmp_path, scenario, controller, "--no-record")
        return case, _differences(_offline(tmp_path, scenario, controller), lockstep)

    with ThreadPoolExecutor(PARALLEL_RUNS) as pool:
        results = list(pool.map(compare, cases))
    unequal = {f"{s}/{c}": d for (s, c), d in results if d}
    assert not unequal, json.dumps(unequal, indent=1)
    assert len(results) == len(list_scenarios()) * len(CONTROLLERS) >= 50


def test_a_controller_freeze_and_a_latency_burst_give_the_offline_metrics_in_lockstep(tmp_path):
    # the plant does not wait for the answers a freeze holds and runs ahead; the
    # controller keeps every sample, steps through them at the freeze's end and answers
    # the newest (a reader depth of 10 lost 16 of the 100 held samples)
    scenario = str(ROOT / "tests" / "data" / "freeze_and_burst.yaml")
    lockstep, stderr = _lockstep(tmp_path, scenario, "ntsmc_adrc", "--no-record")
    assert not _differences(_offline(tmp_path, scenario, "ntsmc_adrc"), lockstep)
    assert "untrustworthy" not in stderr  # the freeze's stale periods are the scenario's
