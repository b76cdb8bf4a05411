"""Compile (or load) every kernel of the shipped scenarios and the available controllers
into the numba disk cache ahead of use (`rollservo_core.compiled_cache_dir`).

``python -m rollservo_sim.warm [offline|nodes ...]``: ``offline`` is the compiled closed
loop (`rollservo_sim.simulator.simulate`, one short run of each scenario and controller),
``nodes`` the halves the ROS nodes step (`PlantLoop.warm_up`, `ControllerLoop.warm_up`).
On a cold cache each part takes a minute or more of one core; the two run well side by
side (the test suite starts both at once, ``tests/conftest.py``). On a warm cache it only
loads. Prints each part's time; exit 0.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence

from rollservo_controller.controllers import available_controllers
from rollservo_sim.scenario import list_scenarios, load_scenario

PARTS = ("offline", "nodes")


def warm_offline(controllers: Sequence[str]) -> None:
    """A two-rig run of 10 periods of every scenario with every controller."""
    from rollservo_sim.simulator import simulate

    for name in list_scenarios():
        scenario = load_scenario(name)
        for controller in controllers:
            duration = 10 * scenario.run.control_period_s
            simulate(scenario, controller, duration_s=duration, plants=[scenario.plant] * 2)


def warm_nodes(controllers: Sequence[str]) -> None:
    """The warm-up a plant and a controller node run before they announce readiness."""
    from rollservo_sim.loop import ControllerLoop, PlantLoop

    for name in list_scenarios():
        scenario = load_scenario(name)
        PlantLoop(scenario).warm_up()
        for controller in controllers:
            ControllerLoop(scenario, controller).warm_up()


def parse_parts(argv: Sequence[str] | None = None) -> tuple[str, ...]:
    """The parts named on the command line, in order; all of them if none is named."""
    parser = argparse.ArgumentParser(prog="python -m rollservo_sim.warm", description=__doc__)
    # not `choices=`: Python 3.11's argparse checks an empty list against the choices and fails
    parser.add_argument("parts", nargs="*", metavar="{offline,nodes}", help="default: both")
    parts = parser.parse_args(argv).parts
    unknown = [part for part in parts if part not in PARTS]
    if unknown:
        parser.error(f"unknown part {unknown[0]!r} (choose from {', '.join(PARTS)})")
    return tuple(parts) or PARTS


def main(argv: Sequence[str] | None = None) -> int:
    controllers = available_controllers()
    for part in parse_parts(argv):
        start = time.perf_counter()
        (warm_offline if part == "offline" else warm_nodes)(controllers)
        print(f"warm {part}: {len(controllers)} controllers, {time.perf_counter() - start:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
