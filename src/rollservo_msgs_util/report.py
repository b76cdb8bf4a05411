"""Metrics and figures from a recorded rig bag (``python -m rollservo_msgs_util report``).

The bag's rig topics go through `rollservo_msgs_util.series.timeseries_from_topics`, the
same conversion the live monitor of ``run_rig.py`` uses, and then through
`rollservo_sim.metrics.compute_metrics`, so a report and the live run agree. Run metadata
(scenario, controller, timing, reference, the controller's model terms) comes from the
latched ``/rollservo/run_info`` topic that every rig bag carries.

Timing figures, from the bag's own time stamps (ns, system clock of one host):

* loop period: differences of the position topic's ``publish_time`` (the plant's send
  times, rmw source timestamps);
* round trip: for each sample stamp, the command's ``publish_time`` minus the position's
  ``publish_time`` (plant sends y_k -> controller sends u_k), and the same on the
  recorder's receive times (``log_time``), which adds the recorder's own delivery delay.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rollservo_sim.metrics import compute_metrics
from rollservo_core.timeseries import TimeSeries
from rollservo_msgs_util import topics
from rollservo_msgs_util.bag.errors import BagError
from rollservo_msgs_util.bag.reader import BagReader
from rollservo_msgs_util.health import counter
from rollservo_msgs_util.series import (REQUIRED_TOPICS, TopicData, decode_joint_states,
                                        paired_commands, parse_run_info, sample_loss,
                                        stamp_origin_ns, timeseries_from_topics)

SAMPLES_PUBLISHED = {
    topics.POSITION: (topics.PLANT_NODE, "published_truth", True),
    topics.TRUTH: (topics.PLANT_NODE, "published_truth", True),
    topics.COMMAND: (topics.CONTROLLER_NODE, "published_command", False),
    topics.REFERENCE: (topics.CONTROLLER_NODE, "published_reference", True),
    topics.ESTIMATE: (topics.CONTROLLER_NODE, "published_estimate", True),
}
"""Rig topic -> (node, /diagnostics key of the distinct samples its publisher sent, whether
it carries every sample from its first to its last when that count is not in the bag: the
valve command skips the samples the controller predicted across)."""


@dataclass
class BagReport:
    """What `build_report` computed.

    Attributes
    ----------
    series : TimeSeries
        The aligned rig samples (same as the live monitor's for the run).
    metrics : dict
        `compute_metrics` of `series`, plus ``bag``.
    gaps : dict
        ``samples_aligned`` and ``missing_<topic>``.
    loss : dict
        Per rig topic: received/published/lost/duplicates (`series.sample_loss`; published
        from the node's last /diagnostics in the bag and the span of the stamps).
    periods_ns, round_trip_publish_ns, round_trip_log_ns : ndarray
        Loop periods and position -> command delays.
    truncated : bool
        The bag ended inside a chunk (recorder killed); read up to the last complete one.
    """

    series: TimeSeries
    metrics: dict[str, Any]
    gaps: dict[str, int]
    loss: dict[str, dict[str, int]]
    periods_ns: np.ndarray
    round_trip_publish_ns: np.ndarray
    round_trip_log_ns: np.ndarray
    truncated: bool = False
    info: list[dict[str, Any]] = field(default_factory=list)


class _TopicStream:
    """One rig topic read from a bag, decoded every `CHUNK` messages (an hour of the rig is
    18 M messages: the raw bytes are never all held at once)."""

    CHUNK = 100_000

    def __init__(self) -> None:
        self._raw: list[bytes] = []
        self._times: list[tuple[int, int]] = []
        self._parts: list[TopicData] = []
        self._time_parts: list[np.ndarray] = []

    def add(self, msg) -> None:
        self._raw.append(msg.data)
        self._times.append((msg.publish_time_ns, msg.log_time_ns))
        if len(self._raw) >= self.CHUNK:
            self._flush()

    def _flush(self) -> None:
        if self._raw:
            self._parts.append(decode_joint_states(self._raw))
            self._time_parts.append(np.asarray(self._times, dtype=np.int64))
            self._raw, self._times = [], []

    def topic_data(self) -> TopicData:
        self._flush()
        parts = self._parts or [decode_joint_states([])]
        return TopicData(np.concatenate([p.stamps_ns for p in parts]),
                         np.concatenate([p.values for p in parts]),
                         np.concatenate([p.frame_hashes for p in parts]))

    def times(self, column: int) -> np.ndarray:
        """publish (0) or log (1) times, ns, in the order read."""
        self._flush()
        if not self._time_parts:
            return np.zeros(0, dtype=np.int64)
        return np.concatenate([t[:, column] for t in self._time_parts])


def _round_trip(pos: TopicData, pos_t: np.ndarray, cmd: TopicData,
                cmd_t: np.ndarray) -> np.ndarray:
    """cmd time - position time for stamps present in both (first occurrence each)."""
    p_st, p_i = np.unique(pos.stamps_ns, return_index=True)
    c_st, c_i = np.unique(cmd.stamps_ns, return_index=True)
    common, pi, ci = np.intersect1d(p_st, c_st, return_indices=True)
    return cmd_t[c_i[ci]] - pos_t[p_i[pi]]


def build_report(bag: str | Path, *, duration_s: float | None = None) -> BagReport:
    """Read the rig topics of `bag` and compute metrics, loss counts and timing.

    Raises
    ------
    BagError
        Not a bag, a corrupt file, a missing rig topic or run_info, no aligned sample.
    """
    reader = BagReader(bag)
    needed = (*REQUIRED_TOPICS, topics.RUN_INFO)
    missing = [t for t in needed if t not in reader.topics]
    if missing:
        raise BagError(f"topic {missing[0]!r} is not in bag {reader.path} (not a rig bag? "
                       f"topics: {', '.join(sorted(reader.topics)) or 'none'})")
    from rclpy.serialization import deserialize_message

    optional = [t for t in (topics.ESTIMATE, topics.DIAGNOSTICS) if t in reader.topics]
    wanted = [*needed, *optional]
    streams = {t: _TopicStream() for t in wanted
               if t not in (topics.RUN_INFO, topics.DIAGNOSTICS)}
    infos = []
    counts: dict[str, dict[str, str]] = {}  # node -> its newest /diagnostics values
    for msg in reader.messages(wanted, log_time_order=False):
        if msg.topic in streams:
            streams[msg.topic].add(msg)
            continue
        if msg.topic == topics.DIAGNOSTICS:
            for st in deserialize_message(msg.data, topics.TYPES[msg.topic]).status:
                counts[st.hardware_id] = {v.key: v.value for v in st.values}
            continue
        text = deserialize_message(msg.data, topics.TYPES[topics.RUN_INFO]).data
        try:
            doc = parse_run_info(text)
        except ValueError as err:
            raise BagError(f"bag {reader.path}: {err}") from None
        if doc not in infos:
            infos.append(doc)
    try:
        data = {t: st.topic_data() for t, st in streams.items()}
    except ValueError as err:
        raise BagError(f"bag {reader.path}: {err}") from None
    publish = {t: st.times(0) for t, st in streams.items()}
    log = {t: st.times(1) for t, st in streams.items()}
    paired = paired_commands(data[topics.COMMAND], infos)  # not a rogue writer's
    other_writers = int(np.count_nonzero(~paired))
    data[topics.COMMAND] = data[topics.COMMAND].select(paired)
    publish[topics.COMMAND] = publish[topics.COMMAND][paired]
    log[topics.COMMAND] = log[topics.COMMAND][paired]
    try:
        ts, gaps = timeseries_from_topics(data, infos, source="bag", duration_s=duration_s)
    except ValueError as err:
        raise BagError(f"bag {reader.path}: {err}") from None
    if len(ts) < 2:
        raise BagError(f"bag {reader.path}: fewer than 2 aligned samples of "
                       f"{', '.join(REQUIRED_TOPICS)}")
    metrics = {**compute_metrics(ts), "bag": str(reader.path)}
    origin = stamp_origin_ns(infos)
    period_ns = int(round(float(infos[0]["control_period_s"]) * 1e9))
    loss = {}
    for topic, (node, key, every_sample) in SAMPLES_PUBLISHED.items():
        if topic in data:
            loss[topic] = sample_loss(data[topic].shifted(origin),
                                      counter(counts.get(node, {}), key),
                                      period_ns if every_sample else None)
    loss[topics.COMMAND]["other_writers"] = other_writers
    pos_pub = publish[topics.POSITION]
    order = np.argsort(data[topics.POSITION].stamps_ns, kind="stable")
    periods = np.diff(pos_pub[order])
    rt_pub = _round_trip(data[topics.POSITION], pos_pub, data[topics.COMMAND],
                         publish[topics.COMMAND])
    rt_log = _round_trip(data[topics.POSITION], log[topics.POSITION], data[topics.COMMAND],
                         log[topics.COMMAND])
    return BagReport(ts, metrics, gaps, loss, periods, rt_pub, rt_log, reader.truncated,
                     infos)


def _percentiles_us(values_ns: np.ndarray) -> str:
    if not len(values_ns):
        return "n/a"
    p50, p99, top = np.percentile(values_ns, [50, 99, 100]) / 1e3
    return f"p50 {p50:.0f} / p99 {p99:.0f} / max {top:.0f} us"


def plot_timing(report: BagReport, out_dir: str | Path, *, prefix: str) -> list[Path]:
    """Loop-period and round-trip histograms (PNG); returns the paths."""
    from rollservo_sim.plots import plt, save_png

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    period_s = float(report.series.meta.get("control_period_s", 1e-3))
    paths = []

    fig, ax = plt.subplots(figsize=(8, 4))
    per = report.periods_ns / 1e6
    if len(per):
        ax.hist(np.clip(per, 0.0, 5.0 * period_s * 1e3), bins=200, color="C0")
    ax.axvline(period_s * 1e3, color="k", ls="--", lw=1, label=f"T = {period_s * 1e3:g} ms")
    ax.set(xlabel="position publish period [ms] (clipped at 5 T)", ylabel="count",
           title=f"{prefix}: loop period ({_percentiles_us(report.periods_ns)})", yscale="log")
    ax.legend()
    ax.grid(alpha=0.3)
    paths.append(save_png(fig, out_dir / f"{prefix}_loop_period.png"))

    fig, ax = plt.subplots(figsize=(8, 4))
    for values, label in ((report.round_trip_publish_ns, "controller send - plant send"),
                          (report.round_trip_log_ns, "as received by the recorder")):
        if len(values):
            ax.hist(np.clip(values / 1e6, 0.0, 10.0 * period_s * 1e3), bins=200, alpha=0.6,
                    label=f"{label} ({_percentiles_us(values)})")
    ax.set(xlabel="position -> command round trip [ms] (clipped at 10 T)", ylabel="count",
           title=f"{prefix}: round-trip latency", yscale="log")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    paths.append(save_png(fig, out_dir / f"{prefix}_round_trip.png"))
    return paths


def summary_lines(report: BagReport) -> list[str]:
    """Human-readable lines: loss per topic, timing percentiles."""
    lines = []
    for topic, c in report.loss.items():
        lines.append(f"{topic}: {c['received']} messages, publisher count {c['published']}, "
                     f"lost {c['lost']}, duplicates {c['duplicates']}")
    lines.append(f"loop period: {_percentiles_us(report.periods_ns)}")
    lines.append(f"round trip (send -> send): {_percentiles_us(report.round_trip_publish_ns)}")
    lines.append(f"aligned: {report.gaps}")
    return lines
