#!/usr/bin/env python3
"""Offline simulator speed: simulated seconds per wall second, single rig and batch.

Prints measured figures (no pass/fail): one 10 s scenario per controller, installed
controller plugins included (after a first run that compiles or loads the kernels; a
plugin without a compiled form runs in a Python loop), a batch of N rigs on one thread and on every
usable CPU, the robustness sweep of every controller (``--sweep``), and a breakdown of one
control period of the compiled loop (``ntsmc_adrc``): the plant's RK4 sub-steps, the
controller's row kernel, the inputs prepared per block, and the rest (truth, sensor,
command choice, logging). Take the figures with nothing else running on the machine.
"""

from __future__ import annotations

import argparse
import sys
import time

import numba
import numpy as np

from rollservo_controller.controllers import CONTROLLERS, available_controllers
from rollservo_controller import plugins
from rollservo_controller.kernels import controller_row
from rollservo_controller.reference import reference_data
from rollservo_plant.model import integrate_rigs, stage_forces
from rollservo_sim import simulator
from rollservo_sim.loop import ControllerLoop, PlantLoop
from rollservo_sim.scenario import load_scenario
from rollservo_sim.simulator import simulate, usable_cpus

import _page


@numba.njit(_nrt=False)  # as the compiled loop runs it (`simulator._run_block`)
def _plant_periods(n, variant, coeffs, state, command, f, fr, spring, h, substeps):
    for k in range(n):
        integrate_rigs(variant, coeffs, state, command, f, fr, spring, h, substeps, 0, 1)


@numba.njit(_nrt=False)
def _controller_periods(n, kernel, y, x_d):
    for k in range(n):
        controller_row(kernel, 0, y[k], x_d[k], 0.0, True)


def best_of(runs: int, fn) -> float:
    """Shortest wall time of `runs` calls of `fn`, s."""
    best = float("inf")
    for _ in range(runs):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


def breakdown(scenario, controller: str, periods: int) -> dict[str, float]:
    """Microseconds per control period of each part of the compiled loop (one rig)."""
    T = scenario.run.control_period_s
    plant = PlantLoop(scenario)
    model = plant.model
    substeps = model.substeps
    f = np.zeros((substeps, 3))
    fr = np.zeros((substeps, 3))
    stage_forces(0.0, T / substeps, substeps, 0.0, *model.harmonics, f, fr)
    state = model.state[:, :1].copy()
    command, spring = np.zeros(1), np.zeros(1)
    args = (model.variant_id, model.coeffs, state, command, f, fr, spring, T / substeps, substeps)
    _plant_periods(2, *args)
    plant_s = best_of(3, lambda: _plant_periods(periods, *args))
    loop = ControllerLoop(scenario, controller)
    t = np.arange(periods) * T
    x_d = 1e-3 * np.sin(t)
    y = x_d + 1e-7 * np.cos(50.0 * t)
    _controller_periods(2, loop.ctrl.kernel, y, x_d)
    ctrl_s = best_of(3, lambda: _controller_periods(periods, loop.ctrl.kernel, y, x_d))
    step_time, before, after, _, _ = model.schedule.stepped()
    m = simulator.BLOCK
    out = [
        np.empty(m),
        np.empty(m, dtype=np.bool_),
        np.empty((m, substeps, 3)),
        np.empty((m, substeps, 3)),
    ]  # x_d, spring_after, force, force_rate

    def prepare():
        for k0 in range(0, periods, m):
            simulator._prepare(
                0.0,
                m,
                T,
                substeps,
                step_time,
                before,
                after,
                *model.harmonics,
                reference_data(scenario.reference),
                k0,
                *out,
            )

    prepare()
    prep_s = best_of(3, prepare) * periods / (m * -(-periods // m))
    total_s = best_of(3, lambda: simulate(scenario, controller, duration_s=periods * T))
    us = 1e6 / periods
    return {
        "plant RK4": plant_s * us,
        "controller row": ctrl_s * us,
        "inputs per block": prep_s * us,
        "rest (truth, sensor, choice, logs, Python)": (total_s - plant_s - ctrl_s - prep_s) * us,
        "total": total_s * us,
    }


def _kind(name: str) -> str:
    """What a controller is, for the table: built-in, or a plugin and how it runs."""
    if name in CONTROLLERS:
        return ""
    plugin = plugins.find(name, CONTROLLERS)
    return " (plugin, compiled)" if plugin and plugin.kernel else " (plugin, Python loop)"


def render(args, scenario, startup_s, single, batch, sweep, parts) -> str:
    """The figures printed above as the page's section (`_page`)."""
    T_ms = scenario.run.control_period_s * 1e3
    rows = [
        [
            f"single rig, `{name}`" + _kind(name),
            f"{wall:.3f}",
            f"{args.duration / wall:.0f}× real time, "
            f"{wall / args.duration * 1e3:.2f} µs per control period",
            "",
        ]
        for name, wall in single
    ]
    for i, (threads, wall) in enumerate(batch):  # the target: on every CPU
        target = "1500 rig-s per wall s (200 rigs)" if i == len(batch) - 1 else ""
        rows.append(
            [
                f"batch of {args.batch} rigs, `ntsmc_adrc`, {threads} thread(s)",
                f"{wall:.3f}",
                f"{args.batch * args.duration / wall:.0f} rig-s per wall s",
                target,
            ]
        )
    if sweep is not None:
        result, n = sweep
        rig_s = args.sweep * result.duration_s * n
        rows.append(
            [
                f"sweep {n} controllers × {args.sweep} draws × {result.duration_s:g} s, "
                f"`load_noise`, {result.workers} worker processes",
                f"{result.wall_time_s:.1f}",
                f"{rig_s / result.wall_time_s:.0f} rig-s per wall s",
                "5 s wall (200 draws)",
            ]
        )
    return "\n\n".join(
        [
            _page.header(_page.steal_since(args.steal0)),
            f"Scenario `{scenario.name}`, {args.duration:g} s simulated per run, T = {T_ms:g} "
            f"ms, {scenario.run.plant_substeps} RK4 sub-steps per period, best of {args.runs}; "
            f"startup (compile or load the kernels) {startup_s:.1f} s, not in the figures.",
            _page.table(["run", "wall [s]", "figure", "target"], rows),
            "One control period of the compiled loop (single rig, `ntsmc_adrc`), µs:",
            _page.table(list(parts), [[f"{us:.2f}" for us in parts.values()]]),
        ]
    )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--scenario", default="no_load_sine")
    parser.add_argument("--duration", type=float, default=10.0, help="simulated s per run")
    parser.add_argument("--batch", type=int, default=200, help="rigs in the batch run")
    parser.add_argument("--runs", type=int, default=3, help="best of this many runs")
    parser.add_argument(
        "--sweep",
        type=int,
        default=200,
        metavar="N",
        help="draws of the --controller all sweep on load_noise (0: skip)",
    )
    _page.add_flag(parser)
    args = parser.parse_args()
    args.steal0 = _page.steal_s()
    scenario = load_scenario(args.scenario)
    start = time.perf_counter()
    controllers = available_controllers()
    for name in controllers:  # compile or load every kernel once
        simulate(scenario, name, duration_s=0.01, plants=[scenario.plant] * 2)
    startup_s = time.perf_counter() - start
    print(f"startup (compile or load the kernels): {startup_s:.1f} s")
    print(
        f"scenario {scenario.name}, {args.duration:g} s simulated, T = "
        f"{scenario.run.control_period_s * 1e3:g} ms, {scenario.run.plant_substeps} RK4 "
        f"sub-steps per period, best of {args.runs}"
    )
    single, batch, sweep = [], [], None
    for name in controllers:
        wall = best_of(args.runs, lambda: simulate(scenario, name, duration_s=args.duration))
        single.append((name, wall))
        print(
            f"single rig  {name:16s} {wall:7.3f} s wall  {args.duration / wall:7.0f}x "
            f"real time  {wall / args.duration * 1e3:5.2f} us per control period{_kind(name)}"
        )
    plants = [scenario.plant] * args.batch
    for threads in sorted({1, usable_cpus()}):
        wall = best_of(
            args.runs,
            lambda: simulate(
                scenario, "ntsmc_adrc", duration_s=args.duration, plants=plants, threads=threads
            ),
        )
        batch.append((threads, wall))
        print(
            f"batch {args.batch:4d}  ntsmc_adrc  {threads} thread(s) {wall:7.3f} s wall  "
            f"{args.batch * args.duration / wall:6.0f} rig-seconds per wall second"
        )
    if args.sweep:
        from rollservo_sim.sweep import run_sweep

        result = run_sweep(load_scenario("load_noise"), CONTROLLERS, draws=args.sweep)
        sweep = (result, len(CONTROLLERS))
        rig_s = args.sweep * result.duration_s * len(CONTROLLERS)
        print(
            f"sweep {args.sweep} draws x {len(CONTROLLERS)} controllers on load_noise: "
            f"{result.wall_time_s:.1f} s wall, {rig_s / result.wall_time_s:.0f} rig-s per "
            f"wall s ({result.workers} worker processes)"
        )
    print("\none control period of the compiled loop (single rig, ntsmc_adrc), us:")
    parts = breakdown(
        scenario, "ntsmc_adrc", int(round(args.duration / scenario.run.control_period_s))
    )
    for part, us in parts.items():
        print(f"  {part:42s} {us:6.2f}")
    if args.write_docs is not None:
        _page.write_section(
            _page.section_name(__file__, args.write_docs),
            render(args, scenario, startup_s, single, batch, sweep, parts),
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
