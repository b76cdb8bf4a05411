"""The documents of the latched topics ``/rollservo/run_info`` and ``/rollservo/plant_info``
(JSON text in ``std_msgs/String``), and the hash of a ``header.frame_id`` by which a run
info names the controller's commands. Light to import: the nodes read and write these."""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from typing import Any

RUN_INFO_VERSION = 1
FNV_OFFSET, FNV_PRIME = -3750763034362895579, 1099511628211
"""FNV-1a 64 (the offset as an int64)."""


def frame_id_hash(frame_id: str) -> int:
    """FNV-1a (64 bit, as a signed int64) of a ``header.frame_id``, as `decode_joint_states`
    computes it per message."""
    h = FNV_OFFSET
    for byte in frame_id.encode():
        h = ((h ^ byte) * FNV_PRIME) & 0xFFFFFFFFFFFFFFFF
        h = h - (1 << 64) if h >= (1 << 63) else h
    return h


def run_info(
    metadata: Mapping[str, Any],
    *,
    known_model: Sequence[float],
    command_token: str = "",
    valid_from_stamp_ns: int = 0,
    stamp_origin_ns: int | None = None,
    revision: int = 0,
) -> dict[str, Any]:
    """The ``/rollservo/run_info`` document (JSON-ready) of one controller configuration.

    Parameters
    ----------
    metadata : mapping
        `rollservo_sim.loop.run_metadata` of the scenario and controller.
    known_model : (a1, a2, a3, b0)
        The plant model terms the controller compensates (``Controller.known_model``).
    command_token : str
        ``header.frame_id`` of the controller's valve commands; the document carries its
        `frame_id_hash` (``command_frame_id_hash``), by which a report keeps only them.
    valid_from_stamp_ns : int
        First sample stamp (ns, ROS clock) this configuration controls.
    stamp_origin_ns : int, optional
        t0: the stamp of sample 0 (ns, ROS clock; 0 in lockstep), once the plant announced
        it; sample k is stamped t0 + k T (T = ``control_period_s``).
    revision : int
        0 at start, +1 per accepted live change.
    """
    return {
        "version": RUN_INFO_VERSION,
        "revision": int(revision),
        "valid_from_stamp_ns": int(valid_from_stamp_ns),
        **({"stamp_origin_ns": int(stamp_origin_ns)} if stamp_origin_ns is not None else {}),
        **metadata,
        "known_model": [float(v) for v in known_model],
        "command_frame_id_hash": frame_id_hash(command_token),
    }


def parse_run_info(text: str) -> dict[str, Any]:
    """Parse a run-info JSON document; ValueError if it is not one."""
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as err:
        raise ValueError(f"run_info is not JSON: {err}") from None
    missing = [
        k
        for k in ("scenario", "controller", "control_period_s", "known_model")
        if not isinstance(doc, dict) or k not in doc
    ]
    if missing:
        raise ValueError(f"run_info lacks {', '.join(missing)}")
    return doc


def plant_info(stamp_origin_ns: int, control_period_s: float) -> str:
    """The ``/rollservo/plant_info`` document (JSON text): t0, the stamp of sample 0 (ns,
    ROS clock), and the plant's period T [s]; sample k is stamped t0 + k T."""
    return json.dumps(
        {"stamp_origin_ns": int(stamp_origin_ns), "control_period_s": float(control_period_s)}
    )


def parse_plant_info(text: str) -> tuple[int, float]:
    """(t0 ns, T s) of a plant-info document; ValueError if it is not one."""
    try:
        doc = json.loads(text)
        return int(doc["stamp_origin_ns"]), float(doc["control_period_s"])
    except (ValueError, TypeError, KeyError) as exc:
        raise ValueError(f"not a plant info ({exc!r}): {text[:200]!r}") from None


def read_plant_info(logger: Any, text: str, period_s: float) -> int | None:
    """t0 (ns) of a plant-info document, checked against this node's period `period_s`
    (s): a mismatch is logged as an error; a document that is not one is logged and gives
    None."""
    try:
        origin, plant_period_s = parse_plant_info(text)
    except ValueError as exc:
        logger.error(f"/rollservo/plant_info: {exc}")
        return None
    if plant_period_s != period_s:
        logger.error(
            f"/rollservo/plant_info: the plant runs at T = {plant_period_s:g} s, this node "
            f"at {period_s:g} s"
        )
    return origin
