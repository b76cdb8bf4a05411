"""Core parameter dataclasses <-> ROS 2 parameters.

Every field of the core dataclasses becomes one ROS parameter with a dotted name, the same
name the ``config/`` params files use (``plant.mass_kg``, ``controllers.eso.bandwidth_rad_s``,
``scenario.reference.amplitude_m``). Declarations carry the unit and doc from
`rollservo_core.params.describe`; values from ``--params-file`` override the defaults;
``ros2 param set`` is validated with `rollservo_core.params.check_value` plus the whole-
section check of `rollservo_core.params.build`, so an invalid value is rejected with the
core's reason and never stored.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Collection, Iterable, Mapping
from pathlib import Path
from typing import Any

from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.node import Node
from rclpy.parameter import Parameter

from rollservo_controller.controllers import ControllerConfig
from rollservo_controller.reference import ReferenceParams
from rollservo_core.errors import ParameterError
from rollservo_sim.faults import TimingFaultParams
from rollservo_core.params import build, check_value, describe
from rollservo_sim.scenario import RunParams, Scenario
from rollservo_plant.loading import LoadParams
from rollservo_plant.params import PlantParams
from rollservo_plant.sensor import SensorParams

SCENARIO_SECTIONS: dict[str, type] = {
    "scenario.": RunParams,
    "scenario.reference.": ReferenceParams,
    "scenario.load.": LoadParams,
    "scenario.sensor.": SensorParams,
    "scenario.timing.": TimingFaultParams,
}
PLANT_SECTIONS: dict[str, type] = {"plant.": PlantParams}


def controller_sections() -> dict[str, type]:
    """``controllers.<section>.`` -> dataclass, the built-in sections and those of the
    installed controller plugins (`ControllerConfig.sections`)."""
    return {f"controllers.{name}.": kind for name, kind in ControllerConfig.sections().items()}


def packaged_plugin_sections() -> dict[str, Any]:
    """``controllers.<plugin>.`` -> the installed plugins' packaged parameters
    (`rollservo_controller.plugins.packaged_params`): what their parameters start at on a
    node, before the params files."""
    return {
        f"controllers.{name}.": ControllerConfig().section(name)
        for name in ControllerConfig.sections()
        if name not in ControllerConfig.SECTIONS
    }


def params_files(scenario: str | Path, plant_file: str | Path | None = None) -> list[Path]:
    """The params files a node needs for `scenario`, in override order; `plant_file`
    replaces config/plant.yaml (an identified plant, ``rollservo-bag identify``)."""
    from rollservo_core.config import CONFIG_DIR
    from rollservo_sim.scenario import resolve_scenario_path

    return [
        Path(plant_file).resolve() if plant_file else CONFIG_DIR / "plant.yaml",
        CONFIG_DIR / "controllers.yaml",
        resolve_scenario_path(scenario),
    ]


class SectionParameters:
    """Declares dataclass sections on a node and keeps validated section objects.

    Parameters
    ----------
    node : Node
        Node to declare on.
    sections : mapping of prefix -> dataclass
        E.g. ``{"plant.": PlantParams}``.
    read_only : bool or collection of str
        Declare read-only (the plant: physics does not change mid-run); a collection:
        only the parameters of these (full) names.
    initial : mapping of prefix -> section object, optional
        Declare these sections at its values rather than the dataclass defaults (a
        controller plugin's packaged parameters); params files override both.
    """

    def __init__(
        self,
        node: Node,
        sections: Mapping[str, type],
        *,
        read_only: bool | Collection[str] = False,
        initial: Mapping[str, Any] | None = None,
    ) -> None:
        self.node = node
        self.sections = dict(sections)
        self._fields: dict[str, tuple[str, str]] = {}
        for prefix, cls in self.sections.items():
            start = (initial or {}).get(prefix)
            for name, default, unit, doc in describe(cls):
                if start is not None:
                    default = getattr(start, name)
                full = prefix + name
                self._fields[full] = (prefix, name)
                text = f"{doc} [{unit}]" if unit else doc
                fixed = read_only if isinstance(read_only, bool) else full in read_only
                node.declare_parameter(
                    full,
                    default,
                    ParameterDescriptor(
                        name=full, description=text.strip(), dynamic_typing=True, read_only=fixed
                    ),
                )
        self.values: dict[str, Any] = {}
        for prefix, cls in self.sections.items():
            raw = {
                name: node.get_parameter(prefix + name).value for name, _, _, _ in describe(cls)
            }
            self.values[prefix] = build(
                cls, _explicit(cls, raw), source=f"node {node.get_name()}", prefix=prefix
            )

    def owns(self, name: str) -> bool:
        return name in self._fields

    def candidate(self, params: Iterable[Parameter]) -> dict[str, Any]:
        """Validated section objects with `params` applied; raises ParameterError."""
        changes: dict[str, dict[str, Any]] = {}
        for p in params:
            if p.name not in self._fields:
                continue
            prefix, field = self._fields[p.name]
            cls = self.sections[prefix]
            try:
                changes.setdefault(prefix, {})[field] = check_value(cls, field, p.value)
            except ParameterError as exc:
                raise ParameterError(p.name, exc.reason) from None
        out = dict(self.values)
        for prefix, fields in changes.items():
            cls = self.sections[prefix]
            merged = _explicit(cls, dataclasses.asdict(self.values[prefix]))
            merged.update(fields)
            out[prefix] = build(cls, merged, prefix=prefix)
        return out


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return type(a) is type(b) and a == b


def _explicit(cls: type, values: Mapping[str, Any]) -> dict[str, Any]:
    """`values` without entries equal to the field default.

    Defaults may be markers the validators do not accept as input (``nan`` = no step,
    ``inf`` = never); the core's `build` fills them in itself when a key is missing.
    """
    defaults = {f.name: f.default for f in dataclasses.fields(cls)}
    return {k: v for k, v in values.items() if not _same(v, defaults.get(k))}


def rejection(exc: Exception) -> SetParametersResult:
    return SetParametersResult(successful=False, reason=str(exc))


def scenario_from(values: Mapping[str, Any], source: str) -> Scenario:
    """A core `Scenario` from validated section objects (missing parts take defaults)."""
    given = {
        name: values[f"controllers.{name}."]
        for name in ControllerConfig.sections()
        if f"controllers.{name}." in values
    }
    controllers = ControllerConfig().replace_sections(given)
    return Scenario(
        values["scenario."],
        values["scenario.reference."],
        values.get("scenario.load.", LoadParams()),
        values.get("scenario.sensor.", SensorParams()),
        values.get("plant.", PlantParams()),
        controllers,
        source,
        values.get("scenario.timing.", TimingFaultParams()),
    )
