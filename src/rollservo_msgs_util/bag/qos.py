"""QoS profiles as rosbag2 Jazzy (bag metadata version 9) stores them.

Policies are lower-case strings (``keep_last``, ``reliable``, ``transient_local``,
``automatic``, ``unknown`` ...), durations are ``{sec, nsec}`` maps with
``sec = ns // 10**9`` and ``nsec = ns % 10**9`` (infinite = 2**63 - 1 ns, i.e.
``sec: 9223372036, nsec: 854775807``). The same list is written as a YAML string into
each MCAP channel's ``offered_qos_profiles`` metadata and as a YAML sequence into
``metadata.yaml``. This module is pure Python (no rclpy).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import yaml

from rollservo_msgs_util.bag.errors import BagError

INFINITE_NS = 2**63 - 1
"""rmw's infinite duration (``RMW_DURATION_INFINITE``) in ns."""

# rmw enum values, used by bags of metadata version <= 8 that store policies as integers.
_LEGACY = {
    "history": {0: "system_default", 1: "keep_last", 2: "keep_all", 3: "unknown"},
    "reliability": {
        0: "system_default",
        1: "reliable",
        2: "best_effort",
        3: "unknown",
        4: "best_available",
    },
    "durability": {
        0: "system_default",
        1: "transient_local",
        2: "volatile",
        3: "unknown",
        4: "best_available",
    },
    "liveliness": {
        0: "system_default",
        1: "automatic",
        3: "manual_by_topic",
        4: "unknown",
        5: "best_available",
    },
}


@dataclass(frozen=True)
class QosProfile:
    """One offered QoS profile of a topic endpoint.

    Attributes
    ----------
    history, reliability, durability, liveliness : str
        Policy names as rosbag2 writes them (``keep_last``, ``reliable``, ``volatile``,
        ``automatic``, ``unknown`` ...).
    depth : int
        History depth in messages (0 when the history is unknown, as DDS does not
        propagate it to remote endpoints).
    deadline_ns, lifespan_ns, liveliness_lease_duration_ns : int
        Durations in ns; ``INFINITE_NS`` means unset/infinite.
    avoid_ros_namespace_conventions : bool
        rmw flag, normally False.
    """

    history: str = "keep_last"
    depth: int = 10
    reliability: str = "reliable"
    durability: str = "volatile"
    deadline_ns: int = INFINITE_NS
    lifespan_ns: int = INFINITE_NS
    liveliness: str = "automatic"
    liveliness_lease_duration_ns: int = INFINITE_NS
    avoid_ros_namespace_conventions: bool = False


def _duration_lines(key: str, ns: int, pad: str) -> list[str]:
    sec, nsec = divmod(int(ns), 10**9)
    return [f"{pad}{key}:", f"{pad}  sec: {sec}", f"{pad}  nsec: {nsec}"]


def qos_yaml_lines(profiles: Sequence[QosProfile], indent: int) -> list[str]:
    """Render profiles as a block YAML sequence, laid out as yaml-cpp emits it.

    Parameters
    ----------
    profiles : sequence of QosProfile
        Must be non-empty (an empty list is rendered inline as ``[]`` by the caller).
    indent : int
        Number of spaces before each ``-``.
    """
    pad = " " * indent
    inner = pad + "  "
    lines: list[str] = []
    for p in profiles:
        lines.append(f"{pad}- history: {p.history}")
        lines.append(f"{inner}depth: {int(p.depth)}")
        lines.append(f"{inner}reliability: {p.reliability}")
        lines.append(f"{inner}durability: {p.durability}")
        lines += _duration_lines("deadline", p.deadline_ns, inner)
        lines += _duration_lines("lifespan", p.lifespan_ns, inner)
        lines.append(f"{inner}liveliness: {p.liveliness}")
        lines += _duration_lines(
            "liveliness_lease_duration", p.liveliness_lease_duration_ns, inner
        )
        lines.append(
            f"{inner}avoid_ros_namespace_conventions: "
            f"{'true' if p.avoid_ros_namespace_conventions else 'false'}"
        )
    return lines


def dump_qos_profiles(profiles: Sequence[QosProfile]) -> str:
    """Return the channel-metadata string ``offered_qos_profiles`` (``YAML::Dump`` layout)."""
    if not profiles:
        return "[]"
    return "\n".join(qos_yaml_lines(profiles, 0))


def _policy(item: dict[str, Any], key: str) -> str:
    value = item.get(key, "unknown")
    if isinstance(value, int):
        return _LEGACY[key].get(value, "unknown")
    return str(value).lower()


def _duration_ns(item: dict[str, Any], key: str) -> int:
    value = item.get(key) or {}
    ns = int(value.get("sec", 0)) * 10**9 + int(value.get("nsec", 0))
    return min(ns, INFINITE_NS)


def parse_qos_profiles(value: str | Iterable[dict[str, Any]] | None) -> list[QosProfile]:
    """Parse ``offered_qos_profiles`` from a YAML string or an already loaded list.

    Accepts the version-9 string policies and the integer policies of older bags.

    Raises
    ------
    BagError
        If the value is not YAML or not a list of maps.
    """
    if value is None or value == "":
        return []
    if isinstance(value, str):
        try:
            items = yaml.safe_load(value)
        except yaml.YAMLError as err:
            raise BagError(f"offered_qos_profiles is not YAML: {err}".splitlines()[0]) from None
    else:
        items = list(value)
    if items is None:
        return []
    if not isinstance(items, list) or not all(isinstance(i, dict) for i in items):
        raise BagError("offered_qos_profiles is not a list of QoS maps")
    return [
        QosProfile(
            history=_policy(item, "history"),
            depth=int(item.get("depth", 0)),
            reliability=_policy(item, "reliability"),
            durability=_policy(item, "durability"),
            deadline_ns=_duration_ns(item, "deadline"),
            lifespan_ns=_duration_ns(item, "lifespan"),
            liveliness=_policy(item, "liveliness"),
            liveliness_lease_duration_ns=_duration_ns(item, "liveliness_lease_duration"),
            avoid_ros_namespace_conventions=bool(
                item.get("avoid_ros_namespace_conventions", False)
            ),
        )
        for item in items
    ]
