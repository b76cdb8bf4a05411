"""`warm_up` leaves no kernel for a run to call the first time.

A numba kernel's first call with a new signature loads it from the disk cache, or compiles
it: in a 10-minute real-time run here the controller's first coast across a missed sample
compiled `coast_batch` at SCHED_FIFO, 1.5 s of a core; the real-time watchdog demoted the
thread, the plant went fail-safe and the run failed. So the nodes warm every path up
before they announce readiness. Run in a fresh interpreter: the dispatchers of this test
process have long been called by other tests.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import pytest

from rollservo_sim.scenario import list_scenarios
from rollservo_sim.warm import parse_parts

SCRIPT = textwrap.dedent("""
    import json, sys
    from rollservo_controller.controllers import CONTROLLERS
    from rollservo_sim.loop import ControllerLoop, KernelFirstCalls, PlantLoop
    from rollservo_sim.scenario import load_scenario

    scenario = load_scenario(sys.argv[1])
    plant = PlantLoop(scenario)
    controllers = [ControllerLoop(scenario, name) for name in CONTROLLERS]
    if sys.argv[2] == "warm":
        plant.warm_up()
        for loop in controllers:
            loop.warm_up()
    watch = KernelFirstCalls()
    before = watch.signatures()
    for loop in controllers:  # a run as the nodes drive it, with every rare path
        plant.reset()
        loop.reset()
        for k in range(300):
            _, y = plant.measure()
            aim = loop.aim(k)
            if 100 <= k < 104:  # samples that never reached the controller: it coasts,
                loop.coast(aim)  # the plant holds a stale command
            elif k == 150:  # a gap beyond resync_gap_s: restart at the measured position
                loop.reset(float(y[0]))
            elif k == 250:  # a stalled controller's backlog: the catch-up
                u = loop.catch_up([(j, float(y[0]), 0.0, aim) for j in (248, 249, 250)])
                plant.deliver(k, float(u[0]))
            else:
                u = loop.answer(k, float(y[0]), None if k % 2 else 0.0, aim)
                if u is not None:
                    plant.deliver(k - (k == 120), float(u[0]))  # one answer late
            plant.advance(de_energised=200 <= k < 230)  # the fail-safe
    after = watch.signatures()
    print(json.dumps({name: [before[name], after[name]] for name in watch.since()}))
""")


def _first_calls(scenario: str, warm: bool) -> dict[str, list[int]]:
    """Kernels a run called with a signature not seen before: name -> [before, after]."""
    proc = subprocess.run(
        [sys.executable, "-c", SCRIPT, scenario, "warm" if warm else "cold"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("scenario", list_scenarios())  # references, loads, faults
def test_after_warm_up_a_run_with_every_rare_path_calls_no_kernel_the_first_time(scenario):
    assert _first_calls(scenario, warm=True) == {}


def test_without_warm_up_the_same_run_does_call_kernels_the_first_time():
    first = _first_calls("no_load_sine", warm=False)
    assert "rollservo_controller.kernels.coast_batch" in first, first


class _Logger:
    def __init__(self) -> None:
        self.errors: list[str] = []

    def error(self, text: str) -> None:
        self.errors.append(text)


def test_a_node_names_a_kernel_first_called_after_ready_and_logs_it_once():
    import numba
    import numpy as np
    from rollservo_controller.reference import reference_at
    from rollservo_msgs_util.nodes.first_calls import FirstCallReport

    zeros = np.zeros(5, dtype=np.float32)  # a signature no run uses
    args = (np.int16(0), *zeros[:4], np.zeros((3, 0), dtype=np.float32), zeros[4])
    assert tuple(map(numba.typeof, args)) not in reference_at.signatures
    logger = _Logger()
    report = FirstCallReport(logger)
    assert report.values() == {"kernel_first_calls": 0, "kernel_first_called": "none"}
    reference_at(*args)
    name = "rollservo_controller.reference.reference_at"
    assert report.values() == {"kernel_first_calls": 1, "kernel_first_called": name}
    report.values()
    assert len(logger.errors) == 1 and name in logger.errors[0], logger.errors


def test_the_warm_command_without_arguments_warms_both_parts():
    assert parse_parts([]) == ("offline", "nodes")
    assert parse_parts(["nodes"]) == ("nodes",)


def test_the_warm_command_rejects_an_unknown_part_naming_the_choices(capsys):
    with pytest.raises(SystemExit) as exit_info:
        parse_parts(["offline", "plant"])
    assert exit_info.value.code == 2
    assert "unknown part 'plant' (choose from offline, nodes)" in capsys.readouterr().err
