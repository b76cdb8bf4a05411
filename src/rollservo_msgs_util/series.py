"""Rig topics -> `TimeSeries`: one conversion for the live monitor and for recorded bags.

`rollservo_msgs_util.launcher` (messages the monitor received) and
`rollservo_msgs_util.report` (messages read from a bag) both hand the raw CDR bytes of the
rig topics and the ``/rollservo/run_info`` documents to `timeseries_from_topics`, so a
live run and its bag give the same metrics by construction.

Alignment: a sample exists at stamp t_k when the truth, reference, command and position
topics all carry t_k (x from the truth topic, x_d from the reference topic, u from the
command topic). The ``f`` column (what the ESO's z4 estimates) subtracts the model terms
the controller knows, as the offline simulator does:
f = x''' - b0 u - a1 x - a2 x' - a3 x'' with (a1, a2, a3, b0) = ``known_model`` from the
run info in force at that stamp (a live controller switch publishes a new one).
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from rollservo_core.timeseries import TimeSeries
from rollservo_msgs_util import topics

RUN_INFO_VERSION = 1

REQUIRED_TOPICS = (topics.TRUTH, topics.REFERENCE, topics.COMMAND, topics.POSITION)
"""Topics without which no sample can be aligned."""


@dataclass
class TopicData:
    """Decoded named-value JointStates of one topic.

    Attributes
    ----------
    stamps_ns : ndarray of int64
        ``header.stamp`` (simulated time) in ns.
    values : ndarray, shape (n, m)
        ``position[]`` of each message.
    frame_ids : list of str
        ``header.frame_id`` (the publisher's message counter on the rig topics).
    """

    stamps_ns: np.ndarray
    values: np.ndarray
    frame_ids: list[str]

    def __len__(self) -> int:
        return len(self.stamps_ns)


def decode_joint_states(raw: Iterable[bytes]) -> TopicData:
    """Deserialise raw ``sensor_msgs/JointState`` CDR messages (rclpy)."""
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import JointState

    stamps, rows, frames = [], [], []
    for data in raw:
        msg = deserialize_message(data, JointState)
        stamps.append(msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec)
        rows.append(tuple(msg.position))
        frames.append(msg.header.frame_id)
    if not rows:
        return TopicData(np.zeros(0, dtype=np.int64), np.zeros((0, 0)), [])
    return TopicData(np.asarray(stamps, dtype=np.int64), np.asarray(rows, dtype=float), frames)


# -- run info -----------------------------------------------------------------------------

def run_info(*, scenario: str, controller: str, control_period_s: float,
             settle_time_s: float, duration_s: float, reference: Any,
             known_model: Sequence[float], valid_from_stamp_ns: int = 0,
             revision: int = 0) -> dict[str, Any]:
    """The ``/rollservo/run_info`` document (JSON-ready) of one controller configuration.

    Parameters
    ----------
    reference : ReferenceParams
        Scenario reference; its kind, step time and amplitude go into the document
        (amplitude 0 for a constant reference, as in the offline simulator).
    known_model : (a1, a2, a3, b0)
        The plant model terms the controller compensates (``Controller.known_model``).
    valid_from_stamp_ns : int
        First sample stamp (simulated time, ns) this configuration controls.
    revision : int
        0 at start, +1 per accepted live change.
    """
    kind = str(reference.kind)
    return {
        "version": RUN_INFO_VERSION, "revision": int(revision),
        "valid_from_stamp_ns": int(valid_from_stamp_ns),
        "scenario": str(scenario), "controller": str(controller),
        "control_period_s": float(control_period_s), "settle_time_s": float(settle_time_s),
        "duration_s": float(duration_s), "reference_kind": kind,
        "step_time_s": float(reference.step_time_s),
        "amplitude_m": 0.0 if kind == "constant" else abs(float(reference.amplitude_m)),
        "known_model": [float(v) for v in known_model],
    }


def parse_run_info(text: str) -> dict[str, Any]:
    """Parse a run-info JSON document; ValueError if it is not one."""
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as err:
        raise ValueError(f"run_info is not JSON: {err}") from None
    missing = [k for k in ("scenario", "controller", "control_period_s", "known_model")
               if not isinstance(doc, dict) or k not in doc]
    if missing:
        raise ValueError(f"run_info lacks {', '.join(missing)}")
    return doc


# -- conversion ---------------------------------------------------------------------------

def _column(data: TopicData, stamps: np.ndarray, index: int) -> np.ndarray:
    order = np.argsort(data.stamps_ns, kind="stable")
    pos = np.searchsorted(data.stamps_ns[order], stamps)
    return data.values[order[pos], index]


def timeseries_from_topics(data: Mapping[str, TopicData], infos: Sequence[Mapping[str, Any]],
                           *, source: str, duration_s: float | None = None
                           ) -> tuple[TimeSeries, dict[str, int]]:
    """Align the rig topics by stamp into a `TimeSeries`; also count gaps.

    Parameters
    ----------
    data : mapping topic -> TopicData
        At least `REQUIRED_TOPICS`; ``topics.ESTIMATE`` adds z1..z4 and f.
    infos : sequence of run-info documents
        At least one; the one with the largest ``valid_from_stamp_ns`` <= t_k applies
        to sample k. Metadata (scenario, settle time, ...) comes from the first.
    source : str
        ``meta["source"]`` (e.g. ``ros2_rig``, ``bag``).
    duration_s : float, optional
        Keep t < duration_s - T/2 (default: the run info's ``duration_s``; None there or
        here keeps everything).

    Returns
    -------
    (TimeSeries, gaps)
        gaps: ``samples_aligned`` and ``missing_<topic>`` (stamps absent in [0, last]).
    """
    if not infos:
        raise ValueError("no run_info: cannot tell scenario, controller and model terms")
    infos = sorted(infos, key=lambda d: int(d.get("valid_from_stamp_ns", 0)))
    first = infos[0]
    period_s = float(first["control_period_s"])
    period_ns = int(round(period_s * 1e9))
    if duration_s is None:
        duration_s = first.get("duration_s")
    common = None
    for name in REQUIRED_TOPICS:
        st = data[name].stamps_ns
        common = st if common is None else np.intersect1d(common, st)
    stamps = np.unique(common) if common is not None else np.zeros(0, dtype=np.int64)
    if duration_s is not None:
        stamps = stamps[stamps * 1e-9 < float(duration_s) - 0.5 * period_s]
    gaps = {"samples_aligned": int(len(stamps))}
    for name in REQUIRED_TOPICS:  # samples absent within the span [0, last aligned stamp]
        seen = np.unique(data[name].stamps_ns)
        seen = seen[seen <= stamps[-1]] if len(stamps) else seen[:0]
        expected = int(stamps[-1] // period_ns + 1) if len(stamps) else 0
        gaps[f"missing_{name.rsplit('/', 1)[-1]}"] = max(0, expected - len(seen))

    tr = {f: i for i, f in enumerate(topics.TRUTH_FIELDS)}
    truth = data[topics.TRUTH]
    cols = {
        "x_d": _column(data[topics.REFERENCE], stamps, 0),
        "x": _column(truth, stamps, tr["true_position_m"]),
        "y": _column(data[topics.POSITION], stamps, 0),
        "u": _column(data[topics.COMMAND], stamps, 0),
        "p_l": _column(truth, stamps, tr["load_pressure_pa"]),
    }
    for j in range(4):
        cols[f"r{j + 1}"] = _column(data[topics.REFERENCE], stamps, j + 1)
    est = data.get(topics.ESTIMATE)
    if est is not None and len(est) and len(stamps) and np.all(np.isin(stamps, est.stamps_ns)):
        for j in range(4):
            cols[f"z{j + 1}"] = _column(est, stamps, j)
        starts = np.array([int(d.get("valid_from_stamp_ns", 0)) for d in infos])
        which = np.clip(np.searchsorted(starts, stamps, side="right") - 1, 0, len(infos) - 1)
        model = np.array([list(d["known_model"]) for d in infos], dtype=float)[which]
        a1, a2, a3, b0 = model.T
        cols["f"] = (_column(truth, stamps, tr["jerk_m_s3"])
                     - b0 * _column(truth, stamps, tr["applied_command"])
                     - a1 * cols["x"] - a2 * _column(truth, stamps, tr["velocity_m_s"])
                     - a3 * _column(truth, stamps, tr["acceleration_m_s2"]))
    names = []
    for d in infos:
        if not names or names[-1] != d["controller"]:
            names.append(str(d["controller"]))
    meta = {"scenario": first["scenario"], "controller": "->".join(names), "source": source,
            "settle_time_s": float(first.get("settle_time_s", 2.0)),
            "control_period_s": period_s,
            "reference_kind": first.get("reference_kind", ""),
            "step_time_s": float(first.get("step_time_s", 0.0)),
            "amplitude_m": float(first.get("amplitude_m", 0.0)),
            "known_model": list(first["known_model"]), "run_info_revisions": len(infos)}
    return TimeSeries.from_mapping(stamps * 1e-9, cols, meta), gaps


def counter_loss(data: TopicData) -> dict[str, int]:
    """Loss check from the publisher's ``header.frame_id`` counter (0, 1, 2, ...).

    Returns ``received``, ``published`` (last counter + 1, the publisher's own count up to
    its last message received), ``lost`` and ``duplicates``. Non-numeric ids count as lost.
    """
    ids = []
    for f in data.frame_ids:
        try:
            ids.append(int(f))
        except ValueError:
            continue
    if not ids:
        return {"received": len(data), "published": 0, "lost": 0, "duplicates": 0}
    unique = len(set(ids))
    published = max(ids) + 1
    return {"received": len(data), "published": published, "lost": published - unique,
            "duplicates": len(ids) - unique}
