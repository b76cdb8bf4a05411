"""Offline closed loop without middleware: plant and controller every control period."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from rollservo_controller.controllers import make_controller
from rollservo_controller.reference import reference_position
from rollservo_core.scenario import Scenario
from rollservo_core.timeseries import TimeSeries
from rollservo_plant.model import ServoCylinder
from rollservo_plant.params import PlantParams
from rollservo_plant.sensor import PositionSensor


def simulate(scenario: Scenario, controller: str, *, duration_s: float | None = None,
             plants: Sequence[PlantParams] | None = None) -> list[TimeSeries]:
    """Run `controller` on `scenario`; one `TimeSeries` per rig.

    At sample k (t_k = k T): y_k = sensor(x(t_k)), u_k = controller(y_k, x_d(t_k)), and the
    plant integrates [t_k, t_k + T] with u_k held. `plants` runs a batch with those
    parameter sets (the controllers keep the nominal gains); default one nominal rig.
    """
    run = scenario.run
    T = run.control_period_s
    n = int(round((duration_s if duration_s is not None else run.duration_s) / T))
    params = list(plants) if plants is not None else [scenario.plant]
    batch = len(params)
    plant = ServoCylinder(params, scenario.load, variant=run.plant_model,
                          substeps=run.plant_substeps)
    sensor = PositionSensor(scenario.sensor, run.seed)
    ctrl = make_controller(controller, scenario.controllers, T, batch, plant=scenario.plant)
    x0 = reference_position(scenario.reference, 0.0) if scenario.reference.kind != "step" \
        else scenario.reference.offset_m
    plant.reset(position_m=x0)
    ctrl.reset(position_m=x0)
    has_eso = ctrl.estimate is not None
    names = ["x_d", "x", "y", "u", "r1", "r2", "r3", "r4", "p_l"]
    if has_eso:
        names += ["z1", "z2", "z3", "z4", "f"]
    out = {name: np.empty((n, batch)) for name in names}
    a1, a2, a3, b0 = getattr(ctrl, "known_model", (0.0, 0.0, 0.0, 0.0))
    t = np.arange(n) * T
    for k in range(n):
        x_d = reference_position(scenario.reference, t[k])
        y = sensor.measure(plant.position_m)
        truth = plant.truth()
        u = ctrl.step(y, x_d)
        out["x_d"][k] = x_d
        out["x"][k] = truth.position_m
        out["y"][k] = y
        out["u"][k] = u
        out["p_l"][k] = truth.load_pressure_pa
        ref = ctrl.reference
        for j in range(4):
            out[f"r{j + 1}"][k] = ref[:, j]
        if has_eso:
            z = ctrl.estimate
            for j in range(4):
                out[f"z{j + 1}"][k] = z[:, j]
            # what z4 estimates: x''' - b0 u, with u the command held since t_{k-1}
            # minus the model terms the controller knows (z4 is the residual beyond them)
            out["f"][k] = (truth.jerk_m_s3 - b0 * truth.command - a1 * truth.position_m
                           - a2 * truth.velocity_m_s - a3 * truth.acceleration_m_s2)
        plant.step(u, T)
    meta = {"scenario": scenario.name, "controller": controller, "source": "offline",
            "settle_time_s": run.settle_time_s, "control_period_s": T,
            "reference_kind": scenario.reference.kind,
            "step_time_s": scenario.reference.step_time_s,
            "amplitude_m": abs(scenario.reference.amplitude_m)}
    return [TimeSeries(t, {k: v[:, i] for k, v in out.items()},
                       {**meta, "rig": i, "rejected_commands": int(plant.rejected_commands[i])})
            for i in range(batch)]
