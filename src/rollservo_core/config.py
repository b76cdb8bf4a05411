"""Reading ROS 2 params-file YAML (``node: ros__parameters: {...}``) without ROS.

The files in ``config/`` are real params files, so ``--ros-args --params-file`` accepts them
as they are; this module reads the same files for the offline simulator and the tests.
"""

from __future__ import annotations

import importlib.resources
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import yaml

from rollservo_core.errors import ConfigError


class _ParamsLoader(yaml.SafeLoader):
    """Safe loader that reads ``1e-3`` and ``2.25e6`` as floats, as ROS 2's parser does."""


_ParamsLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:\d+\.?\d*|\.\d+)[eE][-+]?\d+$"),
    list("-+0123456789."),
)

CONFIG_DIR = Path(str(importlib.resources.files("rollservo_config")))
"""The shipped configuration (``config/`` of the source tree, installed as the package
``rollservo_config``): plant.yaml, controllers.yaml, scenarios/, dds/."""


def read_params_file(path: str | Path, node_name: str | None = None) -> dict[str, Any]:
    """Merged ``ros__parameters`` of `path` that apply to `node_name`.

    Sections for ``/**`` apply to every node; a section named after the node (with or without a
    leading slash) overrides them. With ``node_name=None`` every section is merged in file
    order.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read ({exc.strerror})") from None
    try:
        doc = yaml.load(text, Loader=_ParamsLoader)  # noqa: S506 (safe loader subclass)
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML ({exc})") from None
    if not isinstance(doc, Mapping):
        raise ConfigError(f"{path}: expected a params file (node: ros__parameters: ...)")
    merged: dict[str, Any] = {}
    for section, body in doc.items():
        if not isinstance(body, Mapping) or "ros__parameters" not in body:
            raise ConfigError(f"{path}: section {section!r} has no ros__parameters")
        applies = node_name is None or section in ("/**", node_name, "/" + node_name)
        if applies:
            params = body["ros__parameters"]
            if not isinstance(params, Mapping):
                raise ConfigError(f"{path}: {section}.ros__parameters must be a mapping")
            deep_merge(merged, params)
    return merged


def deep_merge(target: dict[str, Any], update: Mapping[str, Any]) -> dict[str, Any]:
    """Merge nested mapping `update` into `target` in place and return it."""
    for key, value in update.items():
        if isinstance(value, Mapping) and isinstance(target.get(key), dict):
            deep_merge(target[key], value)
        elif isinstance(value, Mapping):
            target[key] = deep_merge({}, value)
        else:
            target[key] = value
    return target


def flatten(params: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested mapping to ROS-style dotted names: ``{"plant": {"mass_kg": 1}}`` ->
    ``plant.mass_kg``."""
    flat: dict[str, Any] = {}
    for key, value in params.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            flat.update(flatten(value, name + "."))
        else:
            flat[name] = value
    return flat
