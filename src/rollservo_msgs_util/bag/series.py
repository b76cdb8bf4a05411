"""Rig topics -> `TimeSeries`: how the rig topics of a recorded bag become one result.

`rollservo_msgs_util.bag.report` hands the decoded rig topics of a bag and its
``/rollservo/run_info`` documents to `SeriesAligner`, window of stamps after window, so the
metrics of a run of any length are computed in bounded memory.

Alignment: a sample exists at stamp t_k when the truth, reference and position topics all
carry t_k (x from the truth topic, x_d from the reference topic); u is the newest command
answering a sample at or before t_k (0 before the first), as in the offline simulator,
where a sample the controller misses keeps the held command. Stamps are t0 + k T on the
ROS clock (t0: the run info's ``stamp_origin_ns``, 0 for lockstep runs and for bags recorded
before stamps moved to the ROS clock); t_k = k T from the sample index
(`rollservo_sim.loop.sample_time`), and the ``f`` column (what the ESO's z4
estimates) is `rollservo_sim.loop.disturbance_residual` with ``known_model`` from the run
info in force at that stamp (a live controller switch publishes a new one), so a run and
its offline twin give the same numbers.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numba import njit

from rollservo_sim.loop import disturbance_residual, sample_time
from rollservo_core.timeseries import TimeSeries
from rollservo_msgs_util.ros import topics
from rollservo_msgs_util.ros.run_info import FNV_OFFSET, FNV_PRIME

REQUIRED_TOPICS = (topics.TRUTH, topics.REFERENCE, topics.COMMAND, topics.POSITION)
"""Topics without which no sample can be aligned."""
ALIGNED_TOPICS = (topics.TRUTH, topics.REFERENCE, topics.POSITION)
"""A sample exists where all of these carry its stamp (the command may be missing: a
sample the controller predicted across has none; the command in force is held)."""


@dataclass
class TopicData:
    """Decoded named-value JointStates of one topic.

    Attributes
    ----------
    stamps_ns : ndarray of int64
        ``header.stamp`` in ns (t0 + k T on the ROS clock).
    values : ndarray, shape (n, m)
        ``position[]`` of each message.
    frame_hashes : ndarray of int64
        `frame_id_hash` of each ``header.frame_id`` (tells the paired controller's valve
        commands, which carry the run's token, from anyone else's).
    """

    stamps_ns: np.ndarray
    values: np.ndarray
    frame_hashes: np.ndarray

    def select(self, keep: np.ndarray) -> TopicData:
        return TopicData(self.stamps_ns[keep], self.values[keep], self.frame_hashes[keep])

    def shifted(self, origin_ns: int) -> TopicData:
        """Stamps relative to t0 (sample k at k T); messages stamped before it dropped."""
        keep = self.stamps_ns >= origin_ns
        return TopicData(
            self.stamps_ns[keep] - origin_ns, self.values[keep], self.frame_hashes[keep]
        )

    def __len__(self) -> int:
        return len(self.stamps_ns)

    @staticmethod
    def concat(parts: Sequence[TopicData]) -> TopicData:
        """The messages of `parts` one after the other (empty parts left out)."""
        parts = [p for p in parts if len(p)]
        if not parts:
            return TopicData(
                np.zeros(0, dtype=np.int64), np.zeros((0, 0)), np.zeros(0, dtype=np.int64)
            )
        return TopicData(
            np.concatenate([p.stamps_ns for p in parts]),
            np.concatenate([p.values for p in parts]),
            np.concatenate([p.frame_hashes for p in parts]),
        )


@njit(cache=True)
def _u32(buf: np.ndarray, o: int) -> int:
    return (
        np.int64(buf[o])
        | (np.int64(buf[o + 1]) << 8)
        | (np.int64(buf[o + 2]) << 16)
        | (np.int64(buf[o + 3]) << 24)
    )


@njit(cache=True)
def _position_offset(buf: np.ndarray, start: int) -> tuple[int, int, int, int]:
    """(stamp ns, offset of position[0], len(position), frame_id hash) of the message at
    `start`."""
    body = start + 4  # after the CDR encapsulation header; alignment is relative to it
    sec = _u32(buf, body)
    if sec >= 2**31:
        sec -= 2**32
    stamp = sec * 1_000_000_000 + _u32(buf, body + 4)
    o = body + 8
    size = _u32(buf, o)  # frame_id, with its NUL
    o += 4
    h = np.int64(FNV_OFFSET)
    for j in range(size - 1):
        h = (h ^ np.int64(buf[o + j])) * np.int64(FNV_PRIME)
    o = body + ((o + size - body + 3) & ~3)
    names = _u32(buf, o)
    o += 4
    for _ in range(names):
        o += 4 + _u32(buf, o)
        o = body + ((o - body + 3) & ~3)
    count = _u32(buf, o)
    o += 4
    o = body + ((o - body + 7) & ~7)
    return stamp, o, count, h


@njit(cache=True)
def _decode(
    buf: np.ndarray,
    starts: np.ndarray,
    width: int,
    stamps: np.ndarray,
    values: np.ndarray,
    hashes: np.ndarray,
) -> None:
    """Fill the arrays: the first `width` values of each ``position`` (nan where a message
    has fewer)."""
    for i in range(len(starts)):
        stamp, o, count, h = _position_offset(buf, starts[i])
        stamps[i] = stamp
        hashes[i] = h
        n = min(count, width)
        values[i, :n] = buf[o : o + 8 * n].view(np.float64)
        values[i, n:] = np.nan


def decode_joint_states(raw: Sequence[bytes], width: int | None = None) -> TopicData:
    """Decode raw little-endian CDR ``sensor_msgs/JointState`` messages (as rmw publishes
    them) into arrays, in one compiled pass: stamp, ``header.frame_id`` hash and the first
    `width` values of ``position[]`` (default: as many as the first message has; nan where
    a message has fewer: a valve command without a packet beside commands with one, or
    another writer's).

    rclpy's ``deserialize_message`` took ~25 us a message (an hour of the rig: 18 M).
    """
    if not raw:
        return TopicData.concat(())
    if any(data[:2] != b"\x00\x01" for data in raw[:1]):
        raise ValueError("JointState messages are not little-endian CDR")
    lengths = np.fromiter(map(len, raw), dtype=np.int64, count=len(raw))
    starts = np.zeros(len(raw), dtype=np.int64)
    np.cumsum(lengths[:-1], out=starts[1:])
    buf = np.frombuffer(b"".join(raw), dtype=np.uint8)
    if width is None:
        width = _position_offset(buf, 0)[2]
    stamps = np.empty(len(raw), dtype=np.int64)
    hashes = np.empty(len(raw), dtype=np.int64)
    values = np.empty((len(raw), width))
    _decode(buf, starts, width, stamps, values, hashes)
    return TopicData(stamps, values, hashes)


# -- conversion ---------------------------------------------------------------------------


def _column(data: TopicData, stamps: np.ndarray, index: int) -> np.ndarray:
    order = np.argsort(data.stamps_ns, kind="stable")
    pos = np.searchsorted(data.stamps_ns[order], stamps)
    return data.values[order[pos], index]


class SeriesAligner:
    """Align the rig topics by stamp into `TimeSeries` pieces, window after window of
    stamps, in memory that does not grow with the run; also count gaps.

    Parameters
    ----------
    infos : sequence of run-info documents
        At least one; the one with the largest ``valid_from_stamp_ns`` <= t_k applies
        to sample k. Metadata (scenario, settle time, ...) comes from the first; stamps
        count from `stamp_origin_ns` (earlier ones are another run's and dropped).
    source : str
        ``meta["source"]`` (e.g. ``ros2_rig``, ``bag``).
    duration_s : float, optional
        Keep t < duration_s - T/2 (default: the run info's ``duration_s``; None there or
        here keeps everything).
    """

    def __init__(
        self, infos: Sequence[Mapping[str, Any]], *, source: str, duration_s: float | None = None
    ) -> None:
        if not infos:
            raise ValueError("no run_info: cannot tell scenario, controller and model terms")
        self.origin_ns = stamp_origin_ns(infos)
        self.infos = sorted(
            (
                {
                    **d,
                    "valid_from_stamp_ns": max(
                        0, int(d.get("valid_from_stamp_ns", 0)) - self.origin_ns
                    ),
                }
                for d in infos
            ),
            key=lambda d: d["valid_from_stamp_ns"],
        )
        first = self.infos[0]
        self.period_s = float(first["control_period_s"])
        self.period_ns = int(round(self.period_s * 1e9))
        self.duration_s = first.get("duration_s") if duration_s is None else duration_s
        self._starts = np.array([int(d["valid_from_stamp_ns"]) for d in self.infos])
        self._models = np.array([list(d["known_model"]) for d in self.infos], dtype=float)
        self._command: TopicData | None = None  # the newest command of earlier windows
        self._seen = dict.fromkeys(REQUIRED_TOPICS, 0)  # distinct stamps in earlier windows
        self._seen_to_last = dict(self._seen)  # ... up to the last aligned sample
        self.samples = 0
        self.last_stamp_ns: int | None = None
        names: list[str] = []
        for d in self.infos:
            if not names or names[-1] != d["controller"]:
                names.append(str(d["controller"]))
        self.meta = {
            "scenario": first["scenario"],
            "controller": "->".join(names),
            "source": source,
            "settle_time_s": float(first.get("settle_time_s", 2.0)),
            "control_period_s": self.period_s,
            "reference_kind": first.get("reference_kind", ""),
            "step_time_s": float(first.get("step_time_s", 0.0)),
            "amplitude_m": float(first.get("amplitude_m", 0.0)),
            "load_step_time_s": first.get("load_step_time_s"),
            "known_model": list(first["known_model"]),
            "run_info_revisions": len(self.infos),
        }

    def add(self, data: Mapping[str, TopicData]) -> TimeSeries:
        """The aligned samples of the next window: `data` (topic -> TopicData, stamps
        relative to t0, at least `REQUIRED_TOPICS`; ``topics.ESTIMATE`` adds z1..z4 and f)
        holds every message stamped in it, and none stamped in an earlier window.

        A sample exists at stamp t_k when the truth, reference and position topics all
        carry it; u is the newest paired command stamped at or before t_k, also from an
        earlier window (0 before the first).
        """
        common: np.ndarray | None = None
        for name in ALIGNED_TOPICS:
            st = data[name].stamps_ns
            common = st if common is None else np.intersect1d(common, st)
        assert common is not None  # ALIGNED_TOPICS is not empty
        stamps = np.unique(common)
        if self.duration_s is not None:
            stamps = stamps[stamps * 1e-9 < float(self.duration_s) - 0.5 * self.period_s]
        commands = data[topics.COMMAND]
        commands = commands.select(paired_commands(commands, self.infos))
        if self._command is not None:
            commands = TopicData.concat((self._command, commands))
        for name in REQUIRED_TOPICS:
            seen = np.unique(data[name].stamps_ns)
            if len(stamps):
                self._seen_to_last[name] = self._seen[name] + int(
                    np.count_nonzero(seen <= stamps[-1])
                )
            self._seen[name] += len(seen)
        if len(commands):
            newest = np.argsort(commands.stamps_ns, kind="stable")[-1:]
            self._command = commands.select(newest)
        if len(stamps):
            self.samples += len(stamps)
            self.last_stamp_ns = int(stamps[-1])
        return self._series(data, commands, stamps)

    def _series(
        self, data: Mapping[str, TopicData], commands: TopicData, stamps: np.ndarray
    ) -> TimeSeries:
        if not len(stamps):
            return TimeSeries.from_mapping(stamps * 0.0, {}, self.meta)
        tr = {f: i for i, f in enumerate(topics.TRUTH_FIELDS)}
        truth, reference = data[topics.TRUTH], data[topics.REFERENCE]
        cols = {
            "x_d": _column(reference, stamps, 0),
            "x": _column(truth, stamps, tr["true_position_m"]),
            "y": _column(data[topics.POSITION], stamps, 0),
            "u": _held(commands, stamps),
            "u_applied": _column(truth, stamps, tr["applied_command"]),
            "p_l": _column(truth, stamps, tr["load_pressure_pa"]),
        }
        for j in range(4):
            cols[f"r{j + 1}"] = _column(reference, stamps, j + 1)
        est = data.get(topics.ESTIMATE)
        if est is not None and len(est) and np.all(np.isin(stamps, est.stamps_ns)):
            for j in range(4):
                cols[f"z{j + 1}"] = _column(est, stamps, j)
            which = np.clip(
                np.searchsorted(self._starts, stamps, side="right") - 1, 0, len(self.infos) - 1
            )
            cols["f"] = disturbance_residual(
                self._models[which].T,
                jerk=_column(truth, stamps, tr["jerk_m_s3"]),
                command=_column(truth, stamps, tr["applied_command"]),
                position=cols["x"],
                velocity=_column(truth, stamps, tr["velocity_m_s"]),
                acceleration=_column(truth, stamps, tr["acceleration_m_s2"]),
            )
        t = sample_time(stamps // self.period_ns, self.period_s)
        return TimeSeries.from_mapping(t, cols, self.meta)

    @property
    def gaps(self) -> dict[str, int]:
        """``samples_aligned`` and ``missing_<topic>`` (stamps absent in [0, last aligned
        stamp]) of the windows so far."""
        gaps = {"samples_aligned": self.samples}
        expected = 0
        if self.samples:
            assert self.last_stamp_ns is not None  # set with the first sample
            expected = self.last_stamp_ns // self.period_ns + 1
        for name in REQUIRED_TOPICS:
            seen = self._seen_to_last[name] if self.samples else 0
            gaps[f"missing_{name.rsplit('/', 1)[-1]}"] = max(0, expected - seen)
        return gaps


def _held(data: TopicData, stamps: np.ndarray) -> np.ndarray:
    """Value of the newest message stamped at or before each of `stamps` (0 before any)."""
    if not len(data):
        return np.zeros(len(stamps))
    order = np.argsort(data.stamps_ns, kind="stable")
    pos = np.searchsorted(data.stamps_ns[order], stamps, side="right") - 1
    out = np.zeros(len(stamps))
    have = pos >= 0
    out[have] = data.values[order[pos[have]], 0]
    return out


def paired_commands(commands: TopicData, infos: Sequence[Mapping[str, Any]]) -> np.ndarray:
    """Mask of the valve commands of the run's controller: those whose ``frame_id``
    carries the token named by the run info (bags recorded before run info named it:
    all)."""
    wanted = [d["command_frame_id_hash"] for d in infos if "command_frame_id_hash" in d]
    if not wanted:
        return np.ones(len(commands), dtype=bool)
    return np.isin(commands.frame_hashes, wanted)


def stamp_origin_ns(infos: Sequence[Mapping[str, Any]]) -> int:
    """t0 of the run (the newest ``stamp_origin_ns`` the run info announced); 0 if none did:
    a lockstep run, or a bag recorded when stamps were simulated time from 0."""
    origins = [int(d["stamp_origin_ns"]) for d in infos if d.get("stamp_origin_ns") is not None]
    return max(origins, default=0)


def sample_loss(
    received: int, distinct: int, published: int | None, span: int | None = None
) -> dict[str, int]:
    """Loss check of one 1 kHz topic: `received` messages carrying `distinct` stamps,
    against `published`, how many distinct samples the publisher reported on its last
    /diagnostics in the bag. Without it (None: the node's diagnostics are not in the bag),
    `span` (samples from the first stamp to the last, for a topic that carries every
    sample) stands in for it; loss after the last message received cannot be seen then.
    Returns ``received``, ``published``, ``lost`` (published samples no message carries)
    and ``duplicates`` (repeats of a resent sample).
    """
    count = published or 0
    if published is None and span:
        count = span
    return {
        "received": received,
        "published": count,
        "lost": max(0, count - distinct),
        "duplicates": received - distinct,
    }
