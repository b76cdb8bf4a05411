#!/usr/bin/env python3
"""Offline simulator speed: simulated seconds per wall second, single rig and batch.

Prints measured figures (no pass/fail): one 10 s scenario per controller, a batch of N rigs
(the sweep path), the robustness sweep of every controller (``--sweep``), and a
profile of where the time of one single-rig run goes. Take the figures with nothing else
running on the machine.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import pstats
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from rollservo_controller.controllers import CONTROLLERS  # noqa: E402
from rollservo_sim.scenario import load_scenario  # noqa: E402
from rollservo_sim.simulator import simulate  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--scenario", default="no_load_sine")
    parser.add_argument("--duration", type=float, default=10.0, help="simulated s per run")
    parser.add_argument("--batch", type=int, default=200, help="rigs in the batch run")
    parser.add_argument("--sweep", type=int, default=200, metavar="N",
                        help="draws of the --controller all sweep on load_noise (0: skip)")
    args = parser.parse_args()
    scenario = load_scenario(args.scenario)
    simulate(scenario, "ntsmc_adrc", duration_s=0.01)  # compile / load the numba cache

    print(f"scenario {scenario.name}, {args.duration:g} s simulated, T = "
          f"{scenario.run.control_period_s * 1e3:g} ms, {scenario.run.plant_substeps} RK4 "
          "sub-steps per period")
    for name in CONTROLLERS:
        start = time.perf_counter()
        simulate(scenario, name, duration_s=args.duration)
        wall = time.perf_counter() - start
        print(f"single rig  {name:11s} {wall:7.3f} s wall  {args.duration / wall:8.1f}x real time"
              f"  {wall / args.duration * 1e3:6.1f} us per control period")
    plants = [scenario.plant] * args.batch
    start = time.perf_counter()
    simulate(scenario, "ntsmc_adrc", duration_s=args.duration, plants=plants)
    wall = time.perf_counter() - start
    print(f"batch {args.batch:4d}  ntsmc_adrc  {wall:7.3f} s wall  "
          f"{args.batch * args.duration / wall:8.1f} rig-seconds per wall second (one process)")
    if args.sweep:
        from rollservo_sim.sweep import run_sweep

        result = run_sweep(load_scenario("load_noise"), CONTROLLERS, draws=args.sweep)
        rig_s = args.sweep * result.duration_s * len(CONTROLLERS)
        print(f"sweep {args.sweep} draws x {len(CONTROLLERS)} controllers on load_noise: "
              f"{result.wall_time_s:.1f} s wall, {rig_s / result.wall_time_s:.0f} rig-s per "
              f"wall s ({result.workers} worker processes)")

    profile = cProfile.Profile()
    profile.enable()
    simulate(scenario, "ntsmc_adrc", duration_s=min(args.duration, 2.0))
    profile.disable()
    text = io.StringIO()
    pstats.Stats(profile, stream=text).sort_stats("tottime").print_stats(8)
    print("\nwhere the time goes (single rig, ntsmc_adrc, tottime):")
    print("\n".join(line for line in text.getvalue().splitlines()[6:] if line.strip()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
