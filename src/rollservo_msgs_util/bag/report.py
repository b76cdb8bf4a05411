"""Metrics and figures from a recorded rig bag (``python -m rollservo_msgs_util report``).

The bag is read once in file order (after a short pass for the run info); its rig topics
are aligned window of stamps after window (`rollservo_msgs_util.bag.series.SeriesAligner`) into
`rollservo_sim.metrics.MetricsAccumulator`, the same sums as `compute_metrics` of an
offline run, so a report equals the offline figures bit for bit and needs the same memory
for a minute as for a night. Run metadata (scenario, controller, timing, reference, the
controller's model terms) comes from the latched ``/rollservo/run_info`` topic that every
rig bag carries (read first, in a short pass).

Timing figures, from the bag's own time stamps (ns, system clock of one host), counted in
1 us bins (`LatencyHistogram`):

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

from rollservo_sim.metrics import SUM_BLOCK, MetricsAccumulator
from rollservo_core.timeseries import TimeSeries
from rollservo_msgs_util.ros import topics
from rollservo_msgs_util.bag.errors import BagError
from rollservo_msgs_util.bag.reader import BagReader
from rollservo_msgs_util.ros.diagnostics import counter, status_values
from rollservo_msgs_util.bag.series import (
    REQUIRED_TOPICS,
    SeriesAligner,
    TopicData,
    decode_joint_states,
    paired_commands,
    sample_loss,
)
from rollservo_msgs_util.ros.run_info import parse_run_info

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
class LatencyHistogram:
    """Durations (ns) counted in 1 us bins up to 1 s (longer ones in the last bin; the
    largest is kept exactly): percentiles of an hours-long run in fixed memory."""

    BIN_NS = 1000
    BINS = 1_000_000
    counts: np.ndarray = field(
        default_factory=lambda: np.zeros(LatencyHistogram.BINS, dtype=np.int64)
    )
    max_ns: int | None = None

    def add(self, values_ns: np.ndarray) -> None:
        if len(values_ns):
            bins = np.clip(values_ns // self.BIN_NS, 0, self.BINS - 1)
            self.counts += np.bincount(bins, minlength=self.BINS)
            top = int(np.max(values_ns))
            self.max_ns = top if self.max_ns is None else max(self.max_ns, top)

    def __len__(self) -> int:
        return int(self.counts.sum())

    def percentile_us(self, q: float) -> float:
        """The q-th percentile (0-100), us, to the bin (the lower edge of the bin that
        holds it; below 0 counts as 0)."""
        cumulative = np.cumsum(self.counts)
        rank = q / 100.0 * (cumulative[-1] - 1)
        return float(np.searchsorted(cumulative, rank, side="right")) * self.BIN_NS / 1e3

    def fraction_between(self, low_ns: int, high_ns: int) -> float:
        """Share of the durations in [low_ns, high_ns] (to the bin)."""
        total = len(self)
        inside = self.counts[low_ns // self.BIN_NS : high_ns // self.BIN_NS + 1].sum()
        return float(inside) / total if total else float("nan")

    def binned_ms(self, top_ms: float, bins: int = 200) -> tuple[np.ndarray, np.ndarray]:
        """(edges ms, counts) of `bins` equal bins over [0, top_ms]; longer ones in the last."""
        width = max(1, int(round(top_ms * 1e6 / self.BIN_NS / bins)))
        kept = self.counts[: width * bins].reshape(bins, width).sum(axis=1)
        kept[-1] += self.counts[width * bins :].sum()
        return np.arange(bins + 1) * width * self.BIN_NS / 1e6, kept


@dataclass
class BagReport:
    """What `build_report` computed.

    Attributes
    ----------
    meta : dict
        The run's metadata (`SeriesAligner.meta`).
    metrics : dict
        `compute_metrics` of the aligned samples, plus ``bag``.
    gaps : dict
        ``samples_aligned`` and ``missing_<topic>``.
    loss : dict
        Per rig topic: received/published/lost/duplicates (`series.sample_loss`; published
        from the node's last /diagnostics in the bag and the span of the stamps), and
        ``late``: messages that came more than `REPORT_LAG_S` after their sample's window
        was aligned (counted, not aligned; none in any run seen).
    periods, round_trip_publish, round_trip_log : LatencyHistogram
        Loop periods and position -> command delays.
    series : TimeSeries or None
        The aligned rig samples, if `build_report` was asked to keep them.
    truncated : bool
        The bag ended inside a chunk (recorder killed); read up to the last complete one.
    """

    meta: dict[str, Any]
    metrics: dict[str, Any]
    gaps: dict[str, int]
    loss: dict[str, dict[str, int]]
    periods: LatencyHistogram
    round_trip_publish: LatencyHistogram
    round_trip_log: LatencyHistogram
    series: TimeSeries | None = None
    truncated: bool = False
    info: list[dict[str, Any]] = field(default_factory=list)


REPORT_WINDOW = SUM_BLOCK
"""Samples aligned at a time (windows start at multiples of it)."""
REPORT_LAG_S = 10.0
"""A window is aligned once the bag holds positions stamped this long after its end."""


class _TopicStream:
    """One rig topic read from a bag: its messages of the windows not aligned yet, decoded
    every `CHUNK` messages (an hour of the rig is 18 M messages: neither the raw bytes nor
    the decoded values of a whole run are ever held)."""

    CHUNK = 20_000

    def __init__(self, origin_ns: int) -> None:
        self.origin_ns = origin_ns
        self._raw: list[bytes] = []
        self._times: list[tuple[int, int]] = []
        self._data: list[TopicData] = []
        self._time_parts: list[np.ndarray] = []
        self.received = self.late = 0
        self.newest_ns = -1  # the newest stamp read (relative to t0)
        self.width: int | None = None  # position values kept: the first message's count

    def add(self, msg) -> None:
        self._raw.append(msg.data)
        self._times.append((msg.publish_time_ns, msg.log_time_ns))
        if len(self._raw) >= self.CHUNK:
            self.decode()

    def decode(self) -> None:
        if self._raw:
            data = decode_joint_states(self._raw, self.width)
            self.width = data.values.shape[1]
            kept = data.stamps_ns >= self.origin_ns  # earlier: another run's
            part = data.shifted(self.origin_ns)
            self._data.append(part)
            self._time_parts.append(np.asarray(self._times, dtype=np.int64)[kept])
            self._raw, self._times = [], []
            self.received += len(part)
            if len(part):
                self.newest_ns = max(self.newest_ns, int(np.max(part.stamps_ns)))

    def take(self, start_ns: int, end_ns: int | None) -> tuple[TopicData, np.ndarray]:
        """The messages stamped in [start_ns, end_ns) (None: to the end), with their
        (publish, log) times; those stamped before `start_ns` (an earlier window's) are
        counted as ``late`` and dropped."""
        self.decode()
        data = TopicData.concat(self._data)
        times = (
            np.concatenate(self._time_parts)
            if self._time_parts
            else np.zeros((0, 2), dtype=np.int64)
        )
        early = data.stamps_ns < start_ns
        self.late += int(np.count_nonzero(early))
        inside = ~early if end_ns is None else ~early & (data.stamps_ns < end_ns)
        rest = ~early & ~inside
        self._data, self._time_parts = [data.select(rest)], [times[rest]]
        return data.select(inside), times[inside]


def _round_trip(
    pos: TopicData, pos_t: np.ndarray, cmd: TopicData, cmd_t: np.ndarray
) -> np.ndarray:
    """cmd time - position time for stamps present in both (first occurrence each)."""
    p_st, p_i = np.unique(pos.stamps_ns, return_index=True)
    c_st, c_i = np.unique(cmd.stamps_ns, return_index=True)
    common, pi, ci = np.intersect1d(p_st, c_st, return_indices=True)
    return cmd_t[c_i[ci]] - pos_t[p_i[pi]]


def _run_infos(reader: BagReader) -> list[dict[str, Any]]:
    """Every distinct run-info document of the bag (a first, short pass: the topic is
    latched and changes only with a live controller switch)."""
    from rclpy.serialization import deserialize_message

    infos: list[dict[str, Any]] = []
    for msg in reader.messages([topics.RUN_INFO]):
        text = deserialize_message(msg.data, topics.TYPES[topics.RUN_INFO]).data
        try:
            doc = parse_run_info(text)
        except ValueError as err:
            raise BagError(f"bag {reader.path}: {err}") from None
        if doc not in infos:
            infos.append(doc)
    return infos


def plant_statuses(reader: BagReader) -> list[tuple[int, dict[str, str]]]:
    """(stamp ns, key -> value) of each plant status on the bag's /diagnostics, in log
    order; the stamp is the plant's clock when it published (wall time in real time)."""
    out: list[tuple[int, dict[str, str]]] = []
    for msg in reader.messages([topics.DIAGNOSTICS]):
        array = reader.deserialize(msg)
        stamp_ns = array.header.stamp.sec * 10**9 + array.header.stamp.nanosec
        out.extend(
            (stamp_ns, status_values(st))
            for st in array.status
            if st.hardware_id == topics.PLANT_NODE
        )
    return out


def fail_safe_onsets(statuses: list[tuple[int, dict[str, str]]]) -> list[tuple[int, float]]:
    """(stamp ns, command age ms) of each of `statuses` where the plant's fail-safe switched
    on (the plant publishes at once on a change, with the age the watchdog saw)."""
    onsets, was_on = [], False
    for stamp_ns, values in statuses:
        on = values.get("fail_safe") == "true"
        if on and not was_on:
            onsets.append((stamp_ns, float(values.get("fail_safe_detect_age_ms", "nan"))))
        was_on = on
    return onsets


class _Report:
    """`build_report`'s state while it reads the bag window after window."""

    def __init__(
        self, infos: list[dict[str, Any]], duration_s: float | None, keep_series: bool
    ) -> None:
        self.aligner = SeriesAligner(infos, source="bag", duration_s=duration_s)
        self.metrics = MetricsAccumulator(self.aligner.meta)
        self.pieces: list[TimeSeries] | None = [] if keep_series else None
        self.periods, self.rt_publish, self.rt_log = (
            LatencyHistogram(),
            LatencyHistogram(),
            LatencyHistogram(),
        )
        self.other_writers = 0
        self.distinct: dict[str, int] = {}
        self.first_stamp: dict[str, int] = {}
        self.last_stamp: dict[str, int] = {}
        self.window_start_ns = 0
        self._last_position_publish: int | None = None

    def align(self, streams: dict[str, _TopicStream], end_ns: int | None) -> None:
        """Align every message stamped before `end_ns` (None: all that is left)."""
        data, times = {}, {}
        for topic, stream in streams.items():
            data[topic], times[topic] = stream.take(self.window_start_ns, end_ns)
            unique = np.unique(data[topic].stamps_ns)
            self.distinct[topic] = self.distinct.get(topic, 0) + len(unique)
            if len(unique):
                self.first_stamp.setdefault(topic, int(unique[0]))
                self.last_stamp[topic] = int(unique[-1])
        if end_ns is not None:
            self.window_start_ns = end_ns
        command = data[topics.COMMAND]
        paired = paired_commands(command, self.aligner.infos)  # not a rogue writer's
        self.other_writers += int(np.count_nonzero(~paired))
        data[topics.COMMAND] = command.select(paired)
        times[topics.COMMAND] = times[topics.COMMAND][paired]
        piece = self.aligner.add(data)
        self.metrics.add(piece)
        if self.pieces is not None and len(piece):
            self.pieces.append(piece)
        pos, pos_times = data[topics.POSITION], times[topics.POSITION]
        order = np.argsort(pos.stamps_ns, kind="stable")
        publish = pos_times[order, 0]
        if self._last_position_publish is not None:
            publish = np.concatenate(([self._last_position_publish], publish))
        self.periods.add(np.diff(publish))
        if len(publish):
            self._last_position_publish = int(publish[-1])
        cmd, cmd_times = data[topics.COMMAND], times[topics.COMMAND]
        self.rt_publish.add(_round_trip(pos, pos_times[:, 0], cmd, cmd_times[:, 0]))
        self.rt_log.add(_round_trip(pos, pos_times[:, 1], cmd, cmd_times[:, 1]))

    def series(self) -> TimeSeries | None:
        if self.pieces is None:
            return None
        pieces = self.pieces or [TimeSeries.from_mapping(np.zeros(0), {}, self.aligner.meta)]
        names = [c for c in pieces[0].columns if all(c in p for p in pieces)]
        return TimeSeries.from_mapping(
            np.concatenate([p.t for p in pieces]),
            {c: np.concatenate([p[c] for p in pieces]) for c in names},
            self.aligner.meta,
        )


def build_report(
    bag: str | Path, *, duration_s: float | None = None, keep_series: bool = False
) -> BagReport:
    """Read the rig topics of `bag` and compute metrics, loss counts and timing, window of
    `REPORT_WINDOW` samples after window (memory does not grow with the bag's length;
    `keep_series` also keeps the aligned samples, which does).

    Raises
    ------
    BagError
        Not a bag, a corrupt file, a missing rig topic or run_info, no aligned sample.
    """
    reader = _open_rig_bag(bag)
    infos = _run_infos(reader)
    try:
        report = _Report(infos, duration_s, keep_series)
    except ValueError as err:
        raise BagError(f"bag {reader.path}: {err}") from None
    streams, counts = _read_and_align(reader, report)
    silent = [t for t in REQUIRED_TOPICS if not streams[t].received]
    if silent:
        raise BagError(f"bag {reader.path}: no {silent[0]} messages")
    gaps = report.aligner.gaps
    if gaps["samples_aligned"] < 2:
        raise BagError(
            f"bag {reader.path}: fewer than 2 aligned samples of {', '.join(REQUIRED_TOPICS)}"
        )
    metrics = {**report.metrics.result(), "bag": str(reader.path)}
    loss = _loss(report, streams, counts)
    return BagReport(
        report.aligner.meta,
        metrics,
        gaps,
        loss,
        report.periods,
        report.rt_publish,
        report.rt_log,
        report.series(),
        reader.truncated,
        infos,
    )


def _open_rig_bag(bag: str | Path) -> BagReader:
    """A reader of `bag`; BagError if it lacks a rig topic or the run info."""
    reader = BagReader(bag)
    needed = (*REQUIRED_TOPICS, topics.RUN_INFO)
    missing = [t for t in needed if t not in reader.topics]
    if missing:
        raise BagError(
            f"topic {missing[0]!r} is not in bag {reader.path} (not a rig bag? "
            f"topics: {', '.join(sorted(reader.topics)) or 'none'})"
        )
    return reader


def _read_and_align(
    reader: BagReader, report: _Report
) -> tuple[dict[str, _TopicStream], dict[str, dict[str, str]]]:
    """Read the bag once in file order, aligning each window into `report` once the bag
    holds positions `REPORT_LAG_S` past it: (the rig topics' streams, node -> its newest
    /diagnostics values)."""
    from rclpy.serialization import deserialize_message

    window_ns = REPORT_WINDOW * report.aligner.period_ns
    lag_ns = int(REPORT_LAG_S * 1e9)
    optional = [t for t in (topics.ESTIMATE, topics.DIAGNOSTICS) if t in reader.topics]
    streams = {
        t: _TopicStream(report.aligner.origin_ns)
        for t in (*REQUIRED_TOPICS, *optional)
        if t != topics.DIAGNOSTICS
    }
    position = streams[topics.POSITION]
    counts: dict[str, dict[str, str]] = {}  # node -> its newest /diagnostics values
    read = 0
    try:
        for msg in reader.messages([*streams, *optional], log_time_order=False):
            if msg.topic == topics.DIAGNOSTICS:
                for st in deserialize_message(msg.data, topics.TYPES[msg.topic]).status:
                    counts[st.hardware_id] = status_values(st)
                continue
            streams[msg.topic].add(msg)
            read += 1
            if read % _TopicStream.CHUNK == 0:
                position.decode()
                ready = (position.newest_ns - lag_ns) // window_ns * window_ns
                if ready > report.window_start_ns:
                    report.align(streams, ready)
        report.align(streams, None)
    except ValueError as err:
        raise BagError(f"bag {reader.path}: {err}") from None
    return streams, counts


def _loss(
    report: _Report, streams: dict[str, _TopicStream], counts: dict[str, dict[str, str]]
) -> dict[str, dict[str, int]]:
    """`BagReport.loss`: per rig topic, its samples received against those published."""
    period_ns = report.aligner.period_ns
    loss = {}
    for topic, (node, key, every_sample) in SAMPLES_PUBLISHED.items():
        if topic in streams:
            stream = streams[topic]
            span = (
                (report.last_stamp[topic] - report.first_stamp[topic]) // period_ns + 1
                if every_sample and topic in report.first_stamp
                else None
            )
            loss[topic] = {
                **sample_loss(
                    stream.received,
                    report.distinct[topic],
                    counter(counts.get(node, {}), key),
                    span,
                ),
                "late": stream.late,
            }
    loss[topics.COMMAND]["other_writers"] = report.other_writers
    return loss


def _percentiles_us(hist: LatencyHistogram) -> str:
    if not len(hist):
        return "n/a"
    assert hist.max_ns is not None  # set by the add that counted the first duration
    return (
        f"p50 {hist.percentile_us(50):.0f} / p99 {hist.percentile_us(99):.0f} / "
        f"max {hist.max_ns / 1e3:.0f} us"
    )


def plot_timing(report: BagReport, out_dir: str | Path, *, prefix: str) -> list[Path]:
    """Loop-period and round-trip histograms (PNG); returns the paths."""
    from rollservo_sim.plots import plt, save_png

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    period_ms = float(report.meta.get("control_period_s", 1e-3)) * 1e3
    paths = []

    fig, ax = plt.subplots(figsize=(8, 4))
    if len(report.periods):
        ax.stairs(*report.periods.binned_ms(5.0 * period_ms)[::-1], color="C0", fill=True)
    ax.axvline(period_ms, color="k", ls="--", lw=1, label=f"T = {period_ms:g} ms")
    ax.set(
        xlabel="position publish period [ms] (clipped at 5 T)",
        ylabel="count",
        title=f"{prefix}: loop period ({_percentiles_us(report.periods)})",
        yscale="log",
    )
    ax.legend()
    ax.grid(alpha=0.3)
    paths.append(save_png(fig, out_dir / f"{prefix}_loop_period.png"))

    fig, ax = plt.subplots(figsize=(8, 4))
    for hist, label in (
        (report.round_trip_publish, "controller send - plant send"),
        (report.round_trip_log, "as received by the recorder"),
    ):
        if len(hist):
            ax.stairs(
                *hist.binned_ms(10.0 * period_ms)[::-1],
                alpha=0.6,
                fill=True,
                label=f"{label} ({_percentiles_us(hist)})",
            )
    ax.set(
        xlabel="position -> command round trip [ms] (clipped at 10 T)",
        ylabel="count",
        title=f"{prefix}: round-trip latency",
        yscale="log",
    )
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    paths.append(save_png(fig, out_dir / f"{prefix}_round_trip.png"))
    return paths


def summary_lines(report: BagReport) -> list[str]:
    """Human-readable lines: loss per topic, timing percentiles."""
    lines = []
    for topic, c in report.loss.items():
        lines.append(
            f"{topic}: {c['received']} messages, publisher count {c['published']}, "
            f"lost {c['lost']}, duplicates {c['duplicates']}"
        )
    lines.append(f"loop period: {_percentiles_us(report.periods)}")
    lines.append(f"round trip (send -> send): {_percentiles_us(report.round_trip_publish)}")
    lines.append(f"aligned: {report.gaps}")
    return lines
