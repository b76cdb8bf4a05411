"""Scenarios: plant, load, sensor, reference and controller gains, loaded from ``config/``.

A scenario file is a ROS 2 params file. Its ``scenario`` section describes the run, its
``plant`` section overrides keys of ``config/plant.yaml`` and its optional ``controllers``
section overrides keys of ``config/controllers.yaml``::

    /**:
      ros__parameters:
        scenario: {duration_s: 10.0, reference: {kind: sine, amplitude_m: 1.0e-3}, ...}
        plant: {spring_stiffness_n_per_m: 0.0}
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rollservo_controller.controllers import ControllerConfig
from rollservo_controller.reference import ReferenceParams
from rollservo_core.config import CONFIG_DIR, deep_merge, read_params_file
from rollservo_core.errors import ConfigError, ParameterError
from rollservo_sim.faults import TimingFaultParams
from rollservo_core.params import build, spec
from rollservo_plant.loading import LoadParams
from rollservo_plant.params import PlantParams
from rollservo_plant.sensor import SensorParams

SCENARIO_DIR = CONFIG_DIR / "scenarios"
DEFAULT_SCENARIO = "no_load_sine"
MAX_DURATION_S = 86400.0
"""Longest run, s (a day: longer soaks are chained runs; offline memory grows with it)."""


@dataclass(frozen=True)
class RunParams:
    """Timing and bookkeeping of one scenario run."""

    name: str = spec("", doc="scenario name (defaults to the file stem)")
    description: str = spec("")
    duration_s: float = spec(10.0, "s", low=0.0, low_open=True, high=MAX_DURATION_S)
    control_period_s: float = spec(1.0e-3, "s", low=0.0, low_open=True)
    plant_substeps: int = spec(10, "1", low=1, doc="RK4 sub-steps per control period")
    plant_model: str = spec("physical", choices=("physical", "third_order"))
    seed: int = spec(1, "1", low=0, doc="measurement-noise seed")
    settle_time_s: float = spec(2.0, "s", low=0.0, doc="metrics '_after_settle' start")
    command_delay_periods: int = spec(
        0,
        "1",
        low=0,
        high=10,
        doc="the command computed from the sample at t_k acts from "
        "t_(k+d); d = 1 is the digital loop with one period for transport and computation",
    )
    max_command_age_periods: int = spec(
        20,
        "1",
        low=0,
        high=200,
        doc="an answer that would first act when its sample is "
        "older than this many periods is refused (counted), as a servo amplifier refuses "
        "a stale timestamp; 0: only answers on time",
    )
    command_timeout_periods: int = spec(
        20,
        "1",
        low=1,
        high=200,
        doc="the valve is de-energised (u = 0, spool at null) "
        "while the command it holds answers a sample more than this many periods older "
        "than the one due: no fresh command for that long",
    )
    command_packet_periods: int = spec(
        10,
        "1",
        low=0,
        high=64,
        doc="packetized predictive control: each answer carries "
        "the controller's prediction of its next this many commands, which the plant plays "
        "out while the answers after it are missing (then it holds the last); 0: off",
    )
    stale_command_fit_periods: int = spec(
        0,
        "1",
        low=0,
        high=100,
        doc="NOT hardware, off by default: a period whose "
        "command has not arrived gets the line fitted to the newest this many answers, "
        "extended to it; 0 or 1: the newest answer is held, as a servo amplifier does",
    )


@dataclass(frozen=True)
class Scenario:
    """Everything one run needs; built by `load_scenario`."""

    run: RunParams
    reference: ReferenceParams
    load: LoadParams
    sensor: SensorParams
    plant: PlantParams
    controllers: ControllerConfig
    source: str
    timing: TimingFaultParams = TimingFaultParams()

    @property
    def name(self) -> str:
        return self.run.name

    @property
    def loop_delay_samples(self) -> int:
        """Delay of the loop in periods: transducer delay plus command delay."""
        return self.sensor.delay_samples + self.run.command_delay_periods


_SCENARIO_SECTIONS = {
    "reference": ReferenceParams,
    "load": LoadParams,
    "sensor": SensorParams,
    "timing": TimingFaultParams,
}


def resolve_scenario_path(name_or_path: str | Path) -> Path:
    """A scenario name in ``config/scenarios/`` or a path to a YAML file."""
    path = Path(name_or_path)
    if path.suffix in (".yaml", ".yml"):
        if not path.is_file():
            raise ConfigError(f"{path}: scenario file not found")
        return path
    candidate = SCENARIO_DIR / f"{name_or_path}.yaml"
    if not candidate.is_file():
        known = ", ".join(sorted(p.stem for p in SCENARIO_DIR.glob("*.yaml")))
        raise ConfigError(f"unknown scenario {name_or_path!r}; known: {known}")
    return candidate


def _section(params: Mapping[str, Any], key: str, source: str) -> dict[str, Any]:
    value = params.get(key, {}) or {}
    if not isinstance(value, Mapping):
        raise ParameterError(key, f"expected a mapping, got {value!r}", source)
    return dict(value)


def load_scenario(
    name_or_path: str | Path = DEFAULT_SCENARIO,
    *,
    plant_file: str | Path | None = None,
    controllers_file: str | Path | None = None,
) -> Scenario:
    """Load and validate a scenario; any error names the key and the file."""
    path = resolve_scenario_path(name_or_path)
    plant_file = Path(plant_file) if plant_file else CONFIG_DIR / "plant.yaml"
    controllers_file = (
        Path(controllers_file) if controllers_file else CONFIG_DIR / "controllers.yaml"
    )
    scenario_params = read_params_file(path)
    src = str(path)
    unknown = set(scenario_params) - {"scenario", "plant", "controllers"}
    if unknown:
        raise ParameterError(
            sorted(unknown)[0], "unknown section; expected scenario, plant, controllers", src
        )
    body = _section(scenario_params, "scenario", src)
    parts: dict[str, Any] = {
        key: build(kind, _section(body, key, src), source=src, prefix=f"scenario.{key}.")
        for key, kind in _SCENARIO_SECTIONS.items()
    }
    run_values = {k: v for k, v in body.items() if k not in _SCENARIO_SECTIONS}
    run_values.setdefault("name", path.stem)
    run = build(RunParams, run_values, source=src, prefix="scenario.")

    plant = build(
        PlantParams,
        _section(read_params_file(plant_file), "plant", str(plant_file)),
        source=str(plant_file),
        prefix="plant.",
    )
    overrides = _section(scenario_params, "plant", src)
    if overrides:
        plant = build(PlantParams, {**plant.__dict__, **overrides}, source=src, prefix="plant.")

    gains = _section(read_params_file(controllers_file), "controllers", str(controllers_file))
    controllers = ControllerConfig.from_mapping(
        gains, source=str(controllers_file), prefix="controllers."
    )
    gain_overrides = _section(scenario_params, "controllers", src)
    if gain_overrides:
        merged = deep_merge(deep_merge({}, gains), gain_overrides)
        controllers = ControllerConfig.from_mapping(merged, source=src, prefix="controllers.")
    return Scenario(
        run,
        parts["reference"],
        parts["load"],
        parts["sensor"],
        plant,
        controllers,
        src,
        parts["timing"],
    )


def list_scenarios() -> list[str]:
    """Names of the scenarios shipped in ``config/scenarios/``."""
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.yaml"))
