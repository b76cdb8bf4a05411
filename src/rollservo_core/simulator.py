"""Offline closed loop without middleware: plant and controller every control period."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from rollservo_controller.controllers import coast, make_controller
from rollservo_controller.reference import reference_position
from rollservo_core.faults import draw_timing_faults, newest_arrived
from rollservo_core.scenario import Scenario
from rollservo_core.timeseries import TimeSeries
from rollservo_plant.model import ServoCylinder
from rollservo_plant.params import PlantParams
from rollservo_plant.sensor import PositionSensor


def simulate(scenario: Scenario, controller: str, *, duration_s: float | None = None,
             plants: Sequence[PlantParams] | None = None) -> list[TimeSeries]:
    """Run `controller` on `scenario`; one `TimeSeries` per rig.

    At sample k (t_k = k T): y_k = sensor(x(t_k)), u_k = controller(y_k, x_d(t_k + d T)),
    and the plant integrates [t_k, t_k + T] with u_(k-d) held, d the scenario's
    ``command_delay_periods`` (the controller aims at the period its command acts in;
    u = 0 before the first command arrives). ``scenario.timing`` adds seeded late commands
    and missed samples (`rollservo_core.faults`): a command not there in time is replaced
    by the newest earlier one that is, as on the rig. `plants` runs a batch with those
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
    ctrl = make_controller(controller, scenario.controllers, T, batch, plant=scenario.plant,
                           loop_delay_samples=scenario.loop_delay_samples,
                           command_delay_periods=run.command_delay_periods)
    delay = run.command_delay_periods
    x0 = reference_position(scenario.reference, 0.0) if scenario.reference.kind != "step" \
        else scenario.reference.offset_m
    plant.reset(position_m=x0)
    ctrl.reset(position_m=x0)
    has_eso = ctrl.estimate is not None
    t = np.arange(n) * T
    x_d = np.array([reference_position(scenario.reference, tk) for tk in t])
    x_d_batch = np.repeat(x_d[:, None], batch, axis=1)
    aim = np.array([reference_position(scenario.reference, tk + delay * T) for tk in t])
    aim_batch = np.repeat(aim[:, None], batch, axis=1)
    truth = np.empty((n, len(plant.TRUTH_ROWS), batch))
    y_log = np.empty((n, batch))
    u_log = np.empty((n, batch))
    ref_log = np.empty((n, batch, 4))
    z_log = np.empty((n, batch, 4)) if has_eso else None
    late, missed = draw_timing_faults(scenario.timing, n, run.seed)
    applied_sample, u_applied = -1, np.zeros(batch)
    for k in range(n):
        plant.truth_array(truth[k])
        y = sensor.measure(plant.position_m)
        if missed[k]:  # the controller never sees y_k: nothing answers it; it predicts
            coast(ctrl, aim_batch[k])  # across the gap (the plant holds the last command)
            u_log[k] = ctrl.u
        else:
            u_log[k] = ctrl.step(y, aim_batch[k], u_applied)  # u_applied: [t_k-1, t_k]
        y_log[k] = y
        ref_log[k] = ctrl.reference
        if has_eso:
            z_log[k] = ctrl.estimate
        # the plant applies the answer to sample k - d over [t_k, t_k+1]; if it is not
        # here (late or never sent) it holds the newest earlier answer that is
        if k >= delay:
            j = newest_arrived(k - delay, applied_sample, late, missed)
            if j != applied_sample:
                applied_sample, u_applied = j, u_log[j]
        plant.step(u_applied, T)
    rows = {name: truth[:, j] for j, name in enumerate(plant.TRUTH_ROWS)}
    out = {"x_d": x_d_batch, "x": rows["position_m"], "y": y_log,
           "u": u_log, "p_l": rows["load_pressure_pa"]}
    for j in range(4):
        out[f"r{j + 1}"] = ref_log[:, :, j]
    if has_eso:
        for j in range(4):
            out[f"z{j + 1}"] = z_log[:, :, j]
        # what z4 estimates: the jerk minus b0 u (u held since t_{k-1}) and minus the model
        # terms the controller knows (z4 is the residual beyond them)
        a1, a2, a3, b0 = ctrl.known_model
        out["f"] = (rows["jerk_m_s3"] - b0 * rows["command"] - a1 * rows["position_m"]
                    - a2 * rows["velocity_m_s"] - a3 * rows["acceleration_m_s2"])
    meta = {"scenario": scenario.name, "controller": controller, "source": "offline",
            "settle_time_s": run.settle_time_s, "control_period_s": T,
            "reference_kind": scenario.reference.kind,
            "step_time_s": scenario.reference.step_time_s,
            "amplitude_m": 0.0 if scenario.reference.kind == "constant"
            else abs(scenario.reference.amplitude_m),
            "load_step_time_s": plant.schedule.load.step_time_s if plant.schedule.has_step
            else None}
    return [TimeSeries(t, {k: v[:, i] for k, v in out.items()},
                       {**meta, "rig": i, "rejected_commands": int(plant.rejected_commands[i])})
            for i in range(batch)]
