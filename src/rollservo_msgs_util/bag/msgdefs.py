"""Message definitions, type hashes and Python classes of installed ROS 2 message types.

The ``ros2msg`` schema text follows what rosbag2's MCAP storage plugin writes (and the
MCAP well-known-encodings registry describes): the main ``.msg`` text, then for every
dependency, depth first and each once, a line of 80 ``=``, a line ``MSG: pkg/Name`` and
that dependency's ``.msg`` text. Comments are kept, as rosbag2 keeps them.

Interface files are looked up under ``<prefix>/share/<pkg>/msg/`` for every prefix in
``AMENT_PREFIX_PATH`` and then ``sys.prefix`` (the venv, where the ROS wheels install
them), so ``AMENT_PREFIX_PATH`` need not be set.
"""

from __future__ import annotations

import functools
import importlib
import json
import os
import re
import sys
from pathlib import Path

from rollservo_msgs_util.bag.errors import BagError

DELIMITER = "=" * 80 + "\n"

PRIMITIVE_TYPES = frozenset(
    {
        "bool",
        "byte",
        "char",
        "float32",
        "float64",
        "int8",
        "uint8",
        "int16",
        "uint16",
        "int32",
        "uint32",
        "int64",
        "uint64",
        "string",
        "wstring",
    }
)

_TYPE_NAME = re.compile(r"^([A-Za-z][A-Za-z0-9_]*)/(?:(msg|srv|action)/)?([A-Za-z][A-Za-z0-9_]*)$")


def split_type_name(type_name: str) -> tuple[str, str, str]:
    """Split ``pkg/msg/Name`` or ``pkg/Name`` into ``(pkg, namespace, Name)``.

    Raises
    ------
    BagError
        If ``type_name`` is not of either form.
    """
    match = _TYPE_NAME.match(type_name)
    if match is None:
        raise BagError(f"not a ROS 2 message type name: {type_name!r}")
    return match.group(1), match.group(2) or "msg", match.group(3)


def full_type_name(type_name: str) -> str:
    """Return the ``pkg/msg/Name`` form of ``type_name``."""
    pkg, namespace, name = split_type_name(type_name)
    return f"{pkg}/{namespace}/{name}"


def _prefixes() -> list[Path]:
    entries = [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    entries.append(sys.prefix)
    unique: list[Path] = []
    for entry in entries:
        path = Path(entry)
        if path not in unique:
            unique.append(path)
    return unique


def interface_file(type_name: str, suffix: str) -> Path:
    """Find the installed interface file of ``type_name`` with ``suffix`` (``.msg``/``.json``).

    Raises
    ------
    BagError
        If no prefix holds the file; the message lists the prefixes searched.
    """
    pkg, namespace, name = split_type_name(type_name)
    relative = Path("share", pkg, namespace, name + suffix)
    prefixes = _prefixes()
    for prefix in prefixes:
        candidate = prefix / relative
        if candidate.is_file():
            return candidate
    searched = ", ".join(str(p) for p in prefixes)
    raise BagError(f"no {relative} for message type {type_name!r} under {searched}")


def _dependencies(text: str, package: str) -> list[str]:
    """Return the non-primitive field types of a ``.msg`` text, sorted, as written."""
    found: set[str] = set()
    for raw_line in text.splitlines():
        line = raw_line.strip()
        if not line or line.startswith("#"):
            continue
        field_type = line.split()[0]
        field_type = field_type.split("[", 1)[0].split("<=", 1)[0]
        if field_type in PRIMITIVE_TYPES:
            continue
        found.add(field_type if "/" in field_type else f"{package}/{field_type}")
    return sorted(found)


@functools.lru_cache(maxsize=None)
def _msg_text(type_name: str) -> str:
    return interface_file(type_name, ".msg").read_text(encoding="utf-8")


@functools.lru_cache(maxsize=None)
def message_definition(type_name: str) -> str:
    """Return the concatenated ``ros2msg`` definition of ``type_name``.

    Parameters
    ----------
    type_name : str
        ``pkg/msg/Name`` (or ``pkg/Name``).

    Returns
    -------
    str
        Schema data for an MCAP schema with encoding ``ros2msg``.

    Raises
    ------
    BagError
        If the ``.msg`` file of the type or of one of its dependencies is not installed.
    """
    seen: set[str] = set()

    def append(name: str, depth: int) -> str:
        if depth > 50:
            raise BagError(f"message type {type_name!r} nests deeper than 50 levels")
        text = _msg_text(name)
        pkg, _, _ = split_type_name(name)
        out = text
        for dependency in _dependencies(text, pkg):
            if dependency in seen:
                continue
            seen.add(dependency)
            out += "\n" + DELIMITER + f"MSG: {dependency}\n" + append(dependency, depth + 1)
        return out

    return append(type_name, 0)


@functools.lru_cache(maxsize=None)
def type_description_hash(type_name: str) -> str:
    """Return the ``RIHS01_<hex>`` type-description hash of ``type_name``.

    The hash is read from the ``.json`` type description that rosidl generated and
    installed next to the ``.msg`` file; it is the same hash the type support advertises.

    Raises
    ------
    BagError
        If the ``.json`` file is missing or holds no hash for the type.
    """
    full = full_type_name(type_name)
    path = interface_file(full, ".json")
    try:
        hashes = json.loads(path.read_text(encoding="utf-8"))["type_hashes"]
    except (OSError, ValueError, KeyError) as err:
        raise BagError(f"cannot read type hashes from {path}: {err}") from None
    for entry in hashes:
        if entry.get("type_name") == full:
            return str(entry["hash_string"])
    raise BagError(f"{path} holds no type hash for {full!r}")


def get_message_class(type_name: str) -> type:
    """Import the generated Python class of ``type_name`` (``pkg/msg/Name``).

    Raises
    ------
    BagError
        If the package's Python module or the class is not installed.
    """
    pkg, namespace, name = split_type_name(type_name)
    try:
        module = importlib.import_module(f"{pkg}.{namespace}")
        return getattr(module, name)
    except (ImportError, AttributeError):
        raise BagError(
            f"message type {type_name!r} is not installed as Python module {pkg}.{namespace}"
        ) from None
