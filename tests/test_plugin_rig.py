"""Controller plugins on the ROS rig: a plugin runs in lockstep equal to offline to the bit,
and a plugin that fails (raises, or is too slow for real time) fails the run with a reason
that names it, the bag complete."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from rollservo_controller import plugins
from rollservo_msgs_util.rig.rig import Rig
from rollservo_msgs_util.ros import topics

from conftest import reserve_domain
from plugin_helpers import FIXTURES, register, register_tuned
from test_lockstep import _differences, _lockstep, _offline

pytestmark = pytest.mark.ros  # starts ROS processes (tests/conftest.py)

ROOT = Path(__file__).resolve().parents[1]
RT = 20  # SCHED_FIFO priority of the loops; the normal scheduler where not permitted


@pytest.fixture
def failing(monkeypatch, tmp_path):
    register(
        monkeypatch,
        tmp_path / "failing",
        {"raises_later": "plugin_fixtures:RAISES_LATER", "slow": "plugin_fixtures:SLOW"},
        paths=(FIXTURES,),
    )
    yield
    plugins.forget_installed()


def _rig(tmp: Path, controller: str, *extra: str, duration: float = 3.0):
    out = tmp / "m.json"
    with reserve_domain() as domain:
        proc = subprocess.run(
            [
                sys.executable,
                str(ROOT / "run_rig.py"),
                "--controller",
                controller,
                "--duration",
                str(duration),
                "--domain-id",
                str(domain),
                "--bag-dir",
                str(tmp / "bags"),
                "--log-dir",
                str(tmp / "logs"),
                "--metrics-json",
                str(out),
                *extra,
            ],
            capture_output=True,
            text=True,
            timeout=300,
        )
    return proc, (json.loads(out.read_text()) if out.exists() else None)


@pytest.mark.parametrize("controller", ["pd", "pd_compiled"])
def test_a_plugin_in_lockstep_gives_its_offline_metrics_to_the_bit(pd, tmp_path, controller):
    lockstep, _ = _lockstep(tmp_path, "timing_faults", controller)
    assert not _differences(_offline(tmp_path, "timing_faults", controller), lockstep)


def test_a_plugins_packaged_parameters_reach_the_controller_node(pd, monkeypatch, tmp_path):
    register_tuned(monkeypatch, tmp_path / "tuned", "bandwidth_rad_s: 120.0")
    try:
        lockstep, _ = _lockstep(tmp_path, "no_load_sine", "pd_tuned", "--no-record")
        offline = _offline(tmp_path, "no_load_sine", "pd_tuned")
    finally:
        plugins.forget_installed()
    assert not _differences(offline, lockstep)  # the node took 120 rad/s, as offline did
    default = _offline(tmp_path, "no_load_sine", "pd")  # the same law at 200 rad/s
    assert offline["rms_error_m"] != default["rms_error_m"]


def test_a_plugin_that_raises_mid_run_fails_the_run_naming_it_with_the_bag_complete(
    failing, tmp_path
):
    proc, metrics = _rig(tmp_path, "raises_later", "--lockstep")
    assert proc.returncode == 1, proc.stderr[-3000:]
    assert "controller plugin 'raises_later': step raised RuntimeError: the law broke" in (
        proc.stderr
    )
    health = metrics["health"]
    for topic, n in health["published"].items():
        assert health["recorded"].get(topic, 0) >= n, topic


def test_a_case_whose_plugin_raises_fails_alone_and_the_session_runs_the_next(failing, tmp_path):
    proc, rows = _rig(
        tmp_path, "raises_later,pid_ff", "--lockstep", "--scenario", "no_load_sine", duration=2.0
    )
    assert proc.returncode == 1, proc.stderr[-3000:]  # the first failed case's code
    assert "controller plugin 'raises_later': step raised RuntimeError" in proc.stderr
    assert [r["controller"] for r in rows] == ["raises_later", "pid_ff"]
    assert rows[0]["health"]["ticks"] < 2000  # cut short where the law broke
    assert rows[1]["health"]["ticks"] == 2000 and not rows[1]["problems"]


@pytest.mark.realtime
def test_a_plugin_too_slow_for_the_period_fails_a_real_time_run_naming_it(failing, tmp_path):
    proc, metrics = _rig(tmp_path, "slow", "--rt-priority", str(RT))
    assert proc.returncode == 1, proc.stderr[-3000:]
    assert "controller plugin 'slow' takes " in proc.stderr  # 5 ms + its overhead
    assert "ms per step, more than the 1 ms control period (50 steps in a row)" in proc.stderr
    health = metrics["health"]
    for topic, n in health["published"].items():
        assert health["recorded"].get(topic, 0) >= n, topic


@pytest.mark.realtime
def test_a_plugin_runs_on_the_real_time_rig_within_its_offline_error(pd, tmp_path):
    proc, metrics = _rig(
        tmp_path,
        "pd",
        "--scenario",
        "no_load_sine",
        "--rt-priority",
        str(RT),
        "--no-record",
        duration=4.0,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    offline = _offline(tmp_path, "no_load_sine", "pd", duration_s=4.0)
    assert metrics["max_abs_error_after_settle_m"] <= 1.2 * offline["max_abs_error_after_settle_m"]


def test_a_plugin_parameter_is_live_settable_and_a_bad_value_is_refused_naming_it(
    pd, tmp_path, domains
):
    rig = Rig("no_load_sine", "pd", domains(), log_dir=tmp_path, lockstep=True, duration_s=2.0)
    try:
        rig.start()
        rig.wait_ready()
        name = "controllers.pd.bandwidth_rad_s"
        set_ = rig.monitor.set_parameters
        assert set_(topics.CONTROLLER_NODE, {name: 150.0}) == [(True, "")]
        ((ok, reason),) = set_(topics.CONTROLLER_NODE, {name: -1.0})
        assert not ok and reason.startswith(f"{name}: must be > 0.0, got -1.0"), reason
        rig.run_for()
        codes = rig.stop()
        final = rig.monitor.final[topics.CONTROLLER_NODE]
    finally:
        rig.close()
    assert codes == {"plant": 0, "controller": 0}, codes
    assert int(final["rebuilds"]) == 1 and final["controller"] == "pd", final
