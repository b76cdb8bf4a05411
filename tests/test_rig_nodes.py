"""ROS 2 rig: plant and controller processes on their own reserved domain per test.

Each test starts the real node processes through `rollservo_msgs_util.rig.rig.Rig`, waits
on discovery (matched endpoints, never a fixed sleep) and checks one behaviour. Outside
clients are separate rclpy processes. The wiring runs in lockstep (simulated time: what
happens does not depend on how busy the host is); the tests marked ``realtime`` check what
only the wall clock shows (rates, the watchdog's real timing, tracking on the wall clock).
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from rollservo_sim.metrics import compute_metrics
from rollservo_sim.scenario import load_scenario
from rollservo_sim.simulator import simulate
from rollservo_msgs_util.ros import topics
from rollservo_msgs_util.rig.rig import Rig

pytestmark = pytest.mark.ros  # starts ROS processes (tests/conftest.py)

RT = 20  # SCHED_FIFO priority; falls back to the normal scheduler when not permitted


@pytest.fixture
def rig(tmp_path, domains):
    rigs = []

    def factory(scenario="no_load_sine", controller="pid_ff", *, lockstep=True, **kw):
        r = Rig(
            scenario,
            controller,
            domains(),
            rt_priority=0 if lockstep else RT,
            log_dir=tmp_path,
            lockstep=lockstep,
            **kw,
        )
        rigs.append(r)
        r.start()
        r.wait_ready()
        return r

    yield factory
    for r in rigs:
        codes = r.stop()
        r.close()
        assert all(c in (0, None, -signal.SIGKILL) for c in codes.values()), codes


def _wait_diag(r: Rig, node: str, predicate, timeout_s: float = 10.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        entry = r.monitor.diagnostics.get(node)
        if entry is not None and predicate(entry[2]):
            return entry
        time.sleep(0.01)
    raise AssertionError(
        f"{node} diagnostics never satisfied the condition: {r.monitor.diagnostics.get(node)}"
    )


CLIENT = textwrap.dedent("""
    import json, math, sys, time
    import rclpy
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from rcl_interfaces.srv import SetParameters, GetParameters
    from std_msgs.msg import Float64
    from rollservo_msgs_util.ros import topics

    rclpy.init(domain_id=int(sys.argv[1]))
    node = Node("outside_client")
    state = {"n": 0, "y": math.nan, "x": math.nan, "stamps": []}
    def on_pos(msg):
        state["n"] += 1
        state["y"] = msg.position[0]
        state["stamps"].append(msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec)
    # reliable with a deep queue: a client at normal priority on a busy host may fall a
    # few ms behind; it must still count every sample
    node.create_subscription(topics.TYPES[topics.POSITION], topics.POSITION, on_pos,
                             topics.RECORD_SUB_QOS)
    pub = node.create_publisher(Float64, topics.SETPOINT, topics.SETPOINT_QOS)
    out = {}
    from rclpy.experimental import EventsExecutor
    ex = EventsExecutor()  # the default executor cannot keep up with 1 kHz in Python here
    ex.add_node(node)
    def spin_once(timeout_sec):
        ex.spin_once(timeout_sec=timeout_sec)
    def spin_for(seconds):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            spin_once(0.01)
    while node.count_publishers(topics.POSITION) < 1 or state["n"] == 0:
        spin_once(0.05)
    n0 = state["n"]
    spin_for(2.0)
    out["window_stamps_ns"] = state["stamps"][n0:]
    while not topics.reaches_node(node, pub, topics.SETPOINT, topics.CONTROLLER_NODE):
        spin_once(0.05)
    target = float(sys.argv[2])
    pub.publish(Float64(data=target))
    end = time.monotonic() + 10.0
    while time.monotonic() < end and abs(state["y"] - target) > 5e-6:
        spin_once(0.01)
    spin_for(0.5)
    out["final_position_m"] = state["y"]
    client = node.create_client(SetParameters, "/rollservo_controller/set_parameters")
    client.wait_for_service(timeout_sec=10.0)
    def set_param(name, value):
        req = SetParameters.Request()
        req.parameters = [Parameter(name, value=value).to_parameter_msg()]
        fut = client.call_async(req)
        ex.spin_until_future_complete(fut, timeout_sec=5.0)
        r = fut.result().results[0]
        return {"successful": r.successful, "reason": r.reason}
    out["valid"] = set_param("controllers.pid_ff.bandwidth_rad_s", 80.0)
    out["invalid"] = set_param("controllers.eso.bandwidth_rad_s", -5.0)
    get = node.create_client(GetParameters, "/rollservo_controller/get_parameters")
    get.wait_for_service(timeout_sec=10.0)
    req = GetParameters.Request(names=["controllers.pid_ff.bandwidth_rad_s",
                                       "controllers.eso.bandwidth_rad_s"])
    fut = get.call_async(req)
    ex.spin_until_future_complete(fut, timeout_sec=5.0)
    vals = fut.result().values
    out["after"] = [vals[0].double_value or float(vals[0].integer_value),
                    vals[1].double_value or float(vals[1].integer_value)]
    print(json.dumps(out))
    ex.shutdown()
    node.destroy_node()
    rclpy.try_shutdown()
""")


def _client(r: Rig, tmp_path, target: float) -> dict:
    script = tmp_path / "client.py"
    script.write_text(CLIENT)
    proc = subprocess.run(
        [sys.executable, str(script), str(r.domain_id), str(target)],
        capture_output=True,
        text=True,
        timeout=120,
        env=r.env,
    )
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _every_sample_in_order(stamps_ns: list[int], period_ns: int, *, repeats: bool = False) -> bool:
    """Consecutive stamps one period apart (`repeats`: a sample may also come twice, as a
    lockstep plant sends a sample again that was not answered in time)."""
    steps = {period_ns, 0} if repeats else {period_ns}
    return all(b - a in steps for a, b in zip(stamps_ns, stamps_ns[1:]))


def test_outside_client_gets_every_sample_drives_setpoint_and_sets_parameters(rig, tmp_path):
    r = rig(controller="pid_ff")
    target = 0.4e-3
    out = _client(r, tmp_path, target)
    window = out["window_stamps_ns"]
    assert len(window) > 10, window
    assert _every_sample_in_order(window, int(r.period_s * 1e9), repeats=True), window
    assert out["final_position_m"] == pytest.approx(target, abs=5e-6), out
    assert out["valid"]["successful"], out
    assert not out["invalid"]["successful"], out
    assert "controllers.eso.bandwidth_rad_s" in out["invalid"]["reason"], out
    assert "> 0" in out["invalid"]["reason"], out
    assert out["after"][0] == 80.0  # applied
    assert out["after"][1] == load_scenario("no_load_sine").controllers.eso.bandwidth_rad_s


@pytest.mark.realtime
def test_an_outside_client_gets_the_samples_of_the_wall_clock_loop(rig, tmp_path):
    """2 s of a real-time rig: at least half the 2000 samples (measured: all), every one in
    order with none skipped."""
    r = rig(controller="pid_ff", lockstep=False)
    window = _client(r, tmp_path, 0.4e-3)["window_stamps_ns"]
    assert len(window) >= 1000
    assert _every_sample_in_order(window, int(r.period_s * 1e9))


def test_a_live_controller_switch_is_bumpless_and_the_bag_names_both(rig):
    """pid_ff -> ntsmc_adrc mid-run (``ros2 param set /rollservo_controller controller``):
    the new controller starts from the measured position and the report splits the run at
    the new run info. Simulated time is paused for the switch (the lockstep plant stopped
    with SIGSTOP once past 2.5 s), so it lands at the next sample wherever the host is.
    Measured: max |e| after the switch 1.04-1.43 um while the new observer settles, for
    switches between 2.5 and 3.9 s (ntsmc_adrc alone: 0.006 um); the bound is 2 um."""
    duration = 6.0
    r = rig(controller="pid_ff", duration_s=duration)
    _wait_diag(r, topics.PLANT_NODE, lambda v: int(v.get("tick", 0)) > 2500)
    plant = r.procs["plant"]
    plant.send_signal(signal.SIGSTOP)
    try:
        assert r.monitor.set_parameters(topics.CONTROLLER_NODE, {"controller": "ntsmc_adrc"}) == [
            (True, "")
        ]
    finally:
        plant.send_signal(signal.SIGCONT)
    r.run_for(duration)
    report = r.report()
    ctrl = r.monitor.final[topics.CONTROLLER_NODE]
    assert int(ctrl["rebuilds"]) == 1 and ctrl["controller"] == "ntsmc_adrc", ctrl
    assert report.series.meta["controller"] == "pid_ff->ntsmc_adrc"
    assert [d["controller"] for d in report.info] == ["pid_ff", "ntsmc_adrc"]
    switched = report.info[1]["valid_from_stamp_ns"] * 1e-9
    assert 2.5 <= switched < duration
    ts = report.series
    e = np.abs(ts["x"] - ts["x_d"])[ts.t >= switched]
    print(f"max |e| after the switch at {switched:.3f} s: {e.max() * 1e6:.3f} um")
    assert len(e) > 100 and e.max() < 2e-6


def test_a_lockstep_plant_whose_controller_dies_fails_the_run_with_a_clear_error(rig):
    """The plant finds the dead controller within its 1 s timeout one of two ways: no
    answer to a sample, or (killed just before an acknowledgement point, every 500
    samples) its reliable position reader never acknowledging (seen in a fresh-clone CI
    run); both name the controller and fail the run."""
    r = rig(controller="pid_ff", plant_params={"lockstep_answer_timeout_s": 1.0})
    _wait_diag(r, topics.PLANT_NODE, lambda v: int(v.get("tick", 0)) > 100)
    r.procs["controller"].kill()
    r.procs["controller"].wait()
    deadline = time.monotonic() + 15.0
    while time.monotonic() < deadline:
        level, message, _ = r.monitor.diagnostics[topics.PLANT_NODE]
        if "no answer to sample" in message or "did not acknowledge" in message:
            break
        time.sleep(0.02)
    assert message.startswith("lockstep: ") and "within 1 s" in message, message
    assert "controller" in message and "command writers matched" in message, message
    assert level == b"\x02"  # DiagnosticStatus.ERROR
    assert r.procs["plant"].wait(10) == 1  # the plant ends the run: exit code 1
    r.procs.pop("plant")  # (the fixture checks the others' exit codes)


@pytest.mark.realtime
def test_killing_the_controller_puts_the_plant_in_fail_safe_and_restart_resumes(rig):
    """The watchdog's timing in a running rig, and a restarted controller taken back
    (the rule itself, on a fake clock: tests/test_plant_node_clock.py)."""
    r = rig(controller="pid_ff", lockstep=False)
    _wait_diag(r, topics.PLANT_NODE, lambda v: v.get("running") == "true")
    r.procs["controller"].kill()  # no goodbye: the plant only sees commands stop
    r.procs["controller"].wait()
    entry = _wait_diag(r, topics.PLANT_NODE, lambda v: v.get("fail_safe") == "true")
    values = entry[2]
    assert entry[0] == b"\x02"  # DiagnosticStatus.ERROR
    timeout_ms = float(values["command_timeout_ms"])
    # detected after the timeout expired (on the first tick after it on a quiet host)
    assert timeout_ms <= float(values["fail_safe_detect_age_ms"]) <= timeout_ms + 50.0, values
    r.start_controller()
    _wait_diag(r, topics.PLANT_NODE, lambda v: v.get("fail_safe") == "false", 30.0)
    _wait_diag(r, topics.CONTROLLER_NODE, lambda v: int(v.get("samples", 0)) > 500, 30.0)


@pytest.mark.realtime
@pytest.mark.parametrize("controller", ["pid_ff", "ntsmc_adrc"])
def test_tracking_over_dds_in_real_time_is_close_to_offline(rig, controller):
    """4 s on the wall clock track as offline: measured here, 4 runs, rig / offline max
    error after settle 0.040-0.041 / 0.040 um (pid_ff), 0.005 / 0.005 um (ntsmc_adrc),
    with 1-9 answers late (the packet covers them). Lockstep equals offline exactly:
    tests/test_lockstep.py."""
    duration = 4.0
    r = rig(controller=controller, lockstep=False)
    r.run_for(duration)
    ts, gaps = r.timeseries(duration)
    rig_m = compute_metrics(ts)
    off = compute_metrics(simulate(r.scenario, controller, duration_s=duration)[0])
    e_rig, e_off = rig_m["max_abs_error_after_settle_m"], off["max_abs_error_after_settle_m"]
    print(f"{controller}: rig {e_rig * 1e6:.3f} um, offline {e_off * 1e6:.3f} um, {gaps}")
    assert gaps["samples_aligned"] >= 0.99 * duration / r.scenario.run.control_period_s
    assert e_rig <= 1.25 * e_off
