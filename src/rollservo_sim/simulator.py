"""Offline closed loop without middleware: the two halves of `rollservo_sim.loop`
connected directly, one control period per iteration, as fast as the host allows."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from rollservo_sim.loop import (COMMAND_ROW, ControllerLoop, PlantLoop,
                                disturbance_residual, run_metadata, sample_time)
from rollservo_sim.scenario import Scenario
from rollservo_core.timeseries import TimeSeries
from rollservo_plant.model import ServoCylinder
from rollservo_plant.params import PlantParams


def simulate(scenario: Scenario, controller: str, *, duration_s: float | None = None,
             plants: Sequence[PlantParams] | None = None) -> list[TimeSeries]:
    """Run `controller` on `scenario`; one `TimeSeries` per rig.

    Per sample k: `PlantLoop.measure`, `ControllerLoop.answer` (the answer goes straight
    back with `PlantLoop.deliver`), `PlantLoop.advance` — the loop the ROS nodes run over
    topics (`rollservo_sim.loop`). `plants` runs a batch with those parameter sets (the
    controllers keep the nominal gains); default one nominal rig. Columns: x_d (raw
    reference), x, y, u (the controller's command in force: the held one on a missed
    sample), p_l, r1..r4 (TD), and with an observer z1..z4 and f (what z4 estimates).
    """
    run = scenario.run
    T = run.control_period_s
    n = int(round((duration_s if duration_s is not None else run.duration_s) / T))
    plant = PlantLoop(scenario, plants)
    loop = ControllerLoop(scenario, controller, plant.batch)
    ctrl = loop.ctrl
    batch = plant.batch
    has_eso = ctrl.estimate is not None
    truth = np.empty((n, len(ServoCylinder.TRUTH_ROWS), batch))
    x_d = np.empty(n)
    y_log = np.empty((n, batch))
    u_log = np.empty((n, batch))
    ref_log = np.empty((n, batch, 4))
    z_log = np.empty((n, batch, 4)) if has_eso else None
    for k in range(n):
        _, y = plant.measure(truth[k])
        u = loop.answer(k, y, truth[k, COMMAND_ROW])
        if u is not None:
            plant.deliver(k, u)
        x_d[k] = loop.reference(k)
        y_log[k] = y
        u_log[k] = ctrl.u
        ref_log[k] = ctrl.reference
        if has_eso:
            z_log[k] = ctrl.estimate
        plant.advance()
    rows = {name: truth[:, j] for j, name in enumerate(ServoCylinder.TRUTH_ROWS)}
    out = {"x_d": np.repeat(x_d[:, None], batch, axis=1), "x": rows["position_m"],
           "y": y_log, "u": u_log, "p_l": rows["load_pressure_pa"]}
    for j in range(4):
        out[f"r{j + 1}"] = ref_log[:, :, j]
    if has_eso:
        for j in range(4):
            out[f"z{j + 1}"] = z_log[:, :, j]
        out["f"] = disturbance_residual(
            ctrl.known_model, jerk=rows["jerk_m_s3"], command=rows["command"],
            position=rows["position_m"], velocity=rows["velocity_m_s"],
            acceleration=rows["acceleration_m_s2"])
    t = sample_time(np.arange(n), T)
    meta = {**run_metadata(scenario, controller, duration_s=n * T), "source": "offline",
            "stale_commands": plant.stale_commands}
    return [TimeSeries(t, {k: v[:, i] for k, v in out.items()},
                       {**meta, "rig": i,
                        "rejected_commands": int(plant.model.rejected_commands[i])})
            for i in range(batch)]
