"""The robustness sweep on Dask distributed: a `LocalCluster` started here stands in for a
cluster; the chunks run as its tasks and the summary equals the local run's."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import pytest

from rollservo_sim.scenario import load_scenario
from rollservo_sim.sweep import EXECUTION_KEYS, run_sweep

distributed = pytest.importorskip("distributed")
ROOT = Path(__file__).resolve().parents[1]


def _without_execution(summary):
    if isinstance(summary, dict):
        return {k: _without_execution(v) for k, v in summary.items() if k not in EXECUTION_KEYS}
    return summary


@pytest.fixture(scope="module")
def cluster():
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
    ) as local:
        yield local


def test_a_sweep_on_dask_gives_the_same_summary_as_the_local_run(cluster):
    scenario = load_scenario("load_noise")  # measurement noise: seeded per chunk
    kwargs = dict(draws=12, seed=3, chunk=5, duration_s=2.5)
    local = run_sweep(scenario, ["ntsmc_adrc", "pid_ff"], workers=1, **kwargs)
    remote = run_sweep(
        scenario, ["ntsmc_adrc", "pid_ff"], scheduler=cluster.scheduler_address, **kwargs
    )
    assert remote.workers == 2 and remote.summary()["scheduler"] == cluster.scheduler_address
    a = json.dumps(_without_execution(local.summary()), sort_keys=True)
    b = json.dumps(_without_execution(remote.summary()), sort_keys=True)
    assert a == b


def test_run_rig_sweep_takes_a_scheduler_address(cluster, tmp_path):
    out = tmp_path / "sweep.json"
    proc = subprocess.run(
        [
            sys.executable,
            str(ROOT / "run_rig.py"),
            "--offline",
            "--sweep",
            "4",
            "--sweep-chunk",
            "2",
            "--duration",
            "2.5",
            "--scenario",
            "no_load_sine",
            "--controller",
            "ladrc",
            "--scheduler",
            cluster.scheduler_address,
            "--metrics-json",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    assert f"Dask worker(s) at {cluster.scheduler_address}" in proc.stdout
    assert json.loads(out.read_text())["stable_fraction"] == 1.0


def test_an_unreachable_scheduler_is_a_clear_error(monkeypatch):
    from rollservo_sim import cluster

    monkeypatch.setattr(cluster, "CONNECT_TIMEOUT_S", 1.0)
    with pytest.raises(ValueError, match="scheduler.*cannot reach tcp://127.0.0.1:9"):
        run_sweep(
            load_scenario("no_load_sine"),
            ["ladrc"],
            draws=2,
            duration_s=2.5,
            scheduler="tcp://127.0.0.1:9",
        )


def test_scheduler_without_a_sweep_is_refused():
    proc = subprocess.run(
        [
            sys.executable,
            str(ROOT / "run_rig.py"),
            "--offline",
            "--scheduler",
            "tcp://127.0.0.1:9",
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2 and "--scheduler" in proc.stderr


def test_tuning_on_dask_makes_the_same_search_as_the_local_run(cluster):
    from rollservo_sim.tuning import TunableParameter, tune

    base = load_scenario("tuning_load")
    short = [
        dataclasses.replace(
            base, run=dataclasses.replace(base.run, duration_s=2.0, settle_time_s=1.0)
        ),
        dataclasses.replace(
            load_scenario("tuning_no_load"),
            run=dataclasses.replace(
                load_scenario("tuning_no_load").run, duration_s=2.0, settle_time_s=1.0
            ),
        ),
    ]
    params = (TunableParameter("ladrc", "bandwidth_rad_s", 10.0, 600.0),)
    kwargs = dict(parameters=params, n_init=2, max_evaluations=4, seed=1)
    local = tune("ladrc", short, **kwargs)
    remote = tune("ladrc", short, scheduler=cluster.scheduler_address, **kwargs)
    assert [(e.values, e.cost, e.note) for e in remote.search.evaluations] == [
        (e.values, e.cost, e.note) for e in local.search.evaluations
    ]
    assert remote.tuned_values == local.tuned_values
