"""Validated, frozen parameter dataclasses built from (nested) mappings.

Each dataclass field carries its unit and its admissible range in the field metadata, so
validation, documentation and the ROS parameter declarations all read the same source::

    mass_kg: float = spec(1500.0, "kg", low=0.0, low_open=True)
"""

from __future__ import annotations

import dataclasses
import functools
import math
import typing
from collections.abc import Mapping
from typing import Any, ClassVar, Protocol, TypeVar

from rollservo_core.errors import ParameterError


class DataclassInstance(Protocol):
    """What `dataclasses.fields` and `dataclasses.asdict` take: an instance of a dataclass
    (as typeshed's ``_typeshed.DataclassInstance``, which exists only in the stubs)."""

    __dataclass_fields__: ClassVar[dict[str, dataclasses.Field[Any]]]


T = TypeVar("T", bound=DataclassInstance)


def spec(
    default: Any = dataclasses.MISSING,
    unit: str = "",
    *,
    low: float | None = None,
    high: float | None = None,
    low_open: bool = False,
    high_open: bool = False,
    choices: tuple[str, ...] | None = None,
    off: float | None = None,
    doc: str = "",
) -> Any:
    """A dataclass field with a unit, a range or a set of choices.

    `off` is a non-finite marker value (inf or nan) accepted besides finite values, meaning
    "this option is off".
    """
    meta = {
        "off": off,
        "unit": unit,
        "low": low,
        "high": high,
        "low_open": low_open,
        "high_open": high_open,
        "choices": choices,
        "doc": doc,
    }
    return dataclasses.field(default=default, metadata=meta)


def _check_number(name: str, value: Any, meta: Mapping[str, Any], kind: type) -> float | int:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ParameterError(name, f"expected a number, got {value!r}")
    if kind is int:
        if isinstance(value, float) and not value.is_integer():
            raise ParameterError(name, f"expected an integer, got {value!r}")
        value = int(value)
    else:
        value = float(value)
        if not math.isfinite(value):
            off = meta.get("off")
            if off is not None and (value == off or (math.isnan(off) and math.isnan(value))):
                return value
            raise ParameterError(name, f"must be finite, got {value!r}")
    low, high = meta.get("low"), meta.get("high")
    if low is not None and (value < low or (meta.get("low_open") and value == low)):
        op = ">" if meta.get("low_open") else ">="
        raise ParameterError(name, f"must be {op} {low}, got {value!r}")
    if high is not None and (value > high or (meta.get("high_open") and value == high)):
        op = "<" if meta.get("high_open") else "<="
        raise ParameterError(name, f"must be {op} {high}, got {value!r}")
    return value


@functools.cache
def _field_types(cls: type) -> dict[str, tuple[Any, Mapping[str, Any]]]:
    """Field name -> (resolved type, metadata) of a parameter dataclass."""
    hints = typing.get_type_hints(cls)
    return {f.name: (hints[f.name], f.metadata) for f in dataclasses.fields(cls)}


def check_value(cls: type, name: str, value: Any) -> Any:
    """Validate one field value of `cls`; return it converted to the field's type."""
    fields = _field_types(cls)
    if name not in fields:
        raise ParameterError(name, f"unknown key; known keys: {', '.join(sorted(fields))}")
    kind, meta = fields[name]
    if kind is str:
        if not isinstance(value, str):
            raise ParameterError(name, f"expected a string, got {value!r}")
        choices = meta.get("choices")
        if choices and value not in choices:
            raise ParameterError(name, f"must be one of {', '.join(choices)}, got {value!r}")
        return value
    if kind is bool:
        if not isinstance(value, bool):
            raise ParameterError(name, f"expected true or false, got {value!r}")
        return value
    if typing.get_origin(kind) is tuple:
        if not isinstance(value, (list, tuple)):
            raise ParameterError(name, f"expected a list of numbers, got {value!r}")
        return tuple(_check_number(f"{name}[{i}]", v, meta, float) for i, v in enumerate(value))
    return _check_number(name, value, meta, int if kind is int else float)


def build(
    cls: type[T], values: Mapping[str, Any], *, source: str | None = None, prefix: str = ""
) -> T:
    """Build a validated `cls` from a flat mapping; errors name ``prefix + key`` and `source`.

    Missing keys take the field default; unknown keys and bad values raise `ParameterError`.
    """
    if not isinstance(values, Mapping):
        raise ParameterError(
            prefix.rstrip(".") or cls.__name__, f"expected a mapping, got {values!r}", source
        )
    kwargs = {}
    for key, value in values.items():
        try:
            kwargs[key] = check_value(cls, key, value)
        except ParameterError as exc:
            raise ParameterError(prefix + exc.key, exc.reason, source) from None
    for field in dataclasses.fields(cls):
        if field.name not in kwargs and field.default is dataclasses.MISSING:
            raise ParameterError(prefix + field.name, "required key is missing", source)
    obj = cls(**kwargs)
    validate = getattr(obj, "validate", None)
    if validate is not None:
        try:
            validate()
        except ParameterError as exc:
            raise ParameterError(prefix + exc.key, exc.reason, source) from None
    return obj


def replace(obj: T, **changes: Any) -> T:
    """Return a validated copy of the parameter object with `changes` applied."""
    merged = {**dataclasses.asdict(obj), **changes}
    return build(type(obj), merged)


def describe(cls: type) -> list[tuple[str, Any, str, str]]:
    """(name, default, unit, doc) of every field, for documentation and ROS declarations."""
    return [
        (f.name, f.default, f.metadata.get("unit", ""), f.metadata.get("doc", ""))
        for f in dataclasses.fields(cls)
    ]
