"""The packaged YAML is the one source of defaults: a parameter dataclass built without
arguments equals the one built from config/plant.yaml and config/controllers.yaml, so a
default changed in one place alone fails here (`ros_params.scenario_from` and direct
construction fall back to the dataclass defaults)."""

from __future__ import annotations

import dataclasses

from rollservo_controller.controllers import ControllerConfig
from rollservo_core.config import CONFIG_DIR, read_params_file
from rollservo_core.params import build
from rollservo_plant.params import PlantParams


def _differences(default, packaged, prefix: str) -> list[str]:
    """`prefix.key: default != packaged` for every leaf field that differs."""
    out = []
    for field in dataclasses.fields(default):
        mine, theirs = getattr(default, field.name), getattr(packaged, field.name)
        if dataclasses.is_dataclass(mine):
            out += _differences(mine, theirs, f"{prefix}{field.name}.")
        elif mine != theirs:
            out.append(f"{prefix}{field.name}: default {mine!r} != packaged {theirs!r}")
    return out


def test_the_controller_defaults_are_the_packaged_gains():
    path = CONFIG_DIR / "controllers.yaml"
    packaged = ControllerConfig.from_mapping(
        read_params_file(path)["controllers"], source=str(path), prefix="controllers."
    )
    assert _differences(ControllerConfig(), packaged, "controllers.") == []


def test_the_plant_defaults_are_table_1():
    path = CONFIG_DIR / "plant.yaml"
    packaged = build(PlantParams, read_params_file(path)["plant"], source=str(path))
    assert _differences(PlantParams(), packaged, "plant.") == []
