"""Recording the ROS 2 rig: ``python run_rig.py`` leaves a complete rosbag2 MCAP bag.

One module-scoped 5 s ``run_rig.py --lockstep`` subprocess run (its own reserved domain
id; simulated time, so the bag's contents do not depend on the host's load) is shared by
the read/replay/report tests; the kill -9 and unwritable-directory tests start their own
rigs. Every wait is on discovery or on data, never a fixed sleep.
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.highlevel import AnyReader

from rollservo_msgs_util.ros import topics
from rollservo_msgs_util.bag import BagReader, BagTruncatedWarning
from rollservo_msgs_util.rig.health import EXIT_RECORDING_FAILED
from rollservo_msgs_util.rig.rig import Rig
from rollservo_msgs_util.bag.report import build_report
from conftest import reserve_domain
from ros_helpers import RUN_TOKEN, RawSubscriber, run_rig

pytestmark = pytest.mark.ros  # starts ROS processes (tests/conftest.py)

DURATION_S = 5.0
RIG_TOPICS = (topics.POSITION, topics.TRUTH, topics.REFERENCE, topics.COMMAND, topics.ESTIMATE)


def _run_rig(tmp: Path, domain: int, *extra: str, duration: float = DURATION_S):
    return run_rig(tmp, domain, "--lockstep", "--duration", str(duration), *extra, cwd=tmp)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """One 5 s lockstep rig run with the default recording: (bag dir, live metrics,
    process)."""
    tmp = tmp_path_factory.mktemp("rig_bag")
    with reserve_domain() as domain:
        proc = _run_rig(
            tmp, domain, "--bag-dir", str(tmp / "bags"), "--metrics-json", str(tmp / "live.json")
        )
    assert proc.returncode == 0, proc.stderr[-3000:]
    line = [x for x in proc.stdout.splitlines() if x.startswith("bag: ")][-1]
    bag = Path(line.split()[1])
    assert bag.parent == tmp / "bags" and bag.name.startswith("no_load_sine-"), line
    return bag, json.loads((tmp / "live.json").read_text()), proc


def test_bag_opens_with_rosbags_every_message_deserialises_and_counts_match(run):
    bag, _, _ = run
    counts: dict[str, int] = {}
    with AnyReader([bag]) as reader:
        for conn, _, raw in reader.messages():
            reader.deserialize(raw, conn.msgtype)
            counts[conn.topic] = counts.get(conn.topic, 0) + 1
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    listed = {
        t["topic_metadata"]["name"]: t["message_count"] for t in meta["topics_with_message_count"]
    }
    with open(bag / meta["relative_file_paths"][0], "rb") as f:
        stats = make_reader(f).get_summary().statistics
        with open(bag / meta["relative_file_paths"][0], "rb") as g:
            channels = make_reader(g).get_summary().channels
    mcap_counts = {channels[cid].topic: n for cid, n in stats.channel_message_counts.items()}
    assert listed == mcap_counts == counts
    assert meta["message_count"] == sum(counts.values())
    for topic in (*RIG_TOPICS, topics.RUN_INFO, topics.DIAGNOSTICS, "/rosout"):
        assert counts.get(topic, 0) >= 1, topic


def _plain(value):
    """A decoded message as nested lists and dicts of its fields, whichever decoder made
    it (rosbags: dataclasses and numpy arrays; mcap-ros2-support: slotted objects, lists,
    bytes)."""
    if dataclasses.is_dataclass(value):  # rosbags also lists the type's constants
        return {
            f.name: _plain(getattr(value, f.name))  # (UPPER_CASE) and __msgtype__
            for f in dataclasses.fields(value)
            if not (f.name.isupper() or f.name.startswith("__"))
        }
    if hasattr(value, "__slots__") and not isinstance(value, (str, bytes)):
        return {name: _plain(getattr(value, name)) for name in value.__slots__}
    if isinstance(value, (list, tuple, np.ndarray, bytes, bytearray)):
        return [_plain(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def test_foxglove_decoder_reads_every_message_to_the_values_rosbags_reads(run):
    bag, _, _ = run
    with AnyReader([bag]) as reader:
        want = [
            (conn.topic, t, _plain(reader.deserialize(raw, conn.msgtype)))
            for conn, t, raw in reader.messages()
        ]
    with open(next(bag.glob("*.mcap")), "rb") as f:
        got = [
            (channel.topic, message.log_time, _plain(decoded))
            for _, channel, message, decoded in make_reader(
                f, decoder_factories=[DecoderFactory()]
            ).iter_decoded_messages(log_time_order=True)
        ]
    assert len(got) == len(want) > 5000
    # as repr: a NaN parameter (in /parameter_events when the recorder matched it early)
    # is not equal to itself
    assert sorted(map(repr, got)) == sorted(map(repr, want))
    position = next(m for topic, _, m in got if topic == topics.POSITION)
    assert position["name"][0] == topics.POSITION_JOINT and len(position["position"]) == 2


def test_position_holds_one_message_per_plant_tick_and_no_rig_topic_loses_any(run):
    bag, _, _ = run
    report = build_report(bag)
    ticks = report.loss[topics.TRUTH]["published"]  # the plant's own tick counter
    print({t: c for t, c in report.loss.items()})
    assert ticks >= DURATION_S / 1e-3
    for topic in RIG_TOPICS:
        assert report.loss[topic]["lost"] == 0, (topic, report.loss[topic])
        assert report.loss[topic]["duplicates"] == 0, (topic, report.loss[topic])
    assert report.loss[topics.POSITION]["received"] == ticks
    # every plant tick is in the bag; a command is missing only where the controller's
    # best-effort reader missed the sample (not a recording loss: its counter is complete)
    assert report.gaps["missing_position"] == report.gaps["missing_plant_truth"] == 0
    assert report.gaps["samples_aligned"] >= 0.99 * DURATION_S / 1e-3


def test_a_bag_without_the_last_samples_reports_them_lost_from_the_final_diagnostics(
    run, tmp_path
):
    """No counter in frame_id: the count comes from the publisher's last /diagnostics."""
    from rollservo_msgs_util.bag.writer import Rosbag2McapWriter

    bag, _, _ = run
    reader = BagReader(bag)
    positions = reader.topics[topics.POSITION].message_count
    with Rosbag2McapWriter(tmp_path / "cut") as out:
        for info in reader.topics.values():
            out.add_topic(
                info.name,
                info.type,
                info.offered_qos_profiles,
                info.type_description_hash,
                info.message_definition,
            )
        seen = 0
        for m in reader.messages():
            if m.topic == topics.POSITION:
                seen += 1
                if seen > positions - 25:  # the last 25 samples never reached the bag
                    continue
            out.write(m.topic, m.data, m.log_time_ns, m.publish_time_ns)
    loss = build_report(tmp_path / "cut").loss[topics.POSITION]
    assert loss["lost"] == 25 and loss["published"] == positions, loss


def test_a_report_in_windows_of_500_samples_equals_the_one_of_the_whole_bag(run, monkeypatch):
    """How an hours-long bag is read (window after window of stamps, memory bounded),
    shrunk to this 5 s bag: metrics, counts and every aligned sample bit for bit."""
    from rollservo_msgs_util.bag import report as report_module

    bag, _, _ = run
    whole = build_report(bag, keep_series=True)
    monkeypatch.setattr(report_module, "REPORT_WINDOW", 500)
    monkeypatch.setattr(report_module, "REPORT_LAG_S", 0.2)
    monkeypatch.setattr(report_module._TopicStream, "CHUNK", 700)
    windows = build_report(bag, keep_series=True)
    assert windows.metrics == whole.metrics
    assert windows.gaps == whole.gaps and windows.loss == whole.loss
    assert windows.loss.keys() == set(RIG_TOPICS)
    assert all(c["late"] == 0 for c in windows.loss.values())
    assert windows.series.columns.keys() == whole.series.columns.keys()
    assert whole.series.columns and len(whole.series) == whole.gaps["samples_aligned"] > 0
    assert all(np.array_equal(windows.series[c], whole.series[c]) for c in whole.series.columns)
    for name in ("periods", "round_trip_publish", "round_trip_log"):
        a, b = getattr(windows, name), getattr(whole, name)
        assert np.array_equal(a.counts, b.counts) and a.max_ns == b.max_ns, name
    assert len(whole.periods) == whole.loss[topics.POSITION]["received"] - 1


def test_bag_reads_with_mcap_reader_summary_schemas_and_channel_qos(run):
    bag, _, _ = run
    with open(next(bag.glob("*.mcap")), "rb") as f:
        reader = make_reader(f)
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        schemas = {s.name: s for s in summary.schemas.values()}
        assert schemas["sensor_msgs/msg/JointState"].encoding == "ros2msg"
        assert b"MSG: std_msgs/Header" in schemas["sensor_msgs/msg/JointState"].data
        channels = {c.topic: c for c in summary.channels.values()}
        for topic in (*RIG_TOPICS, topics.RUN_INFO):
            ch = channels[topic]
            assert ch.message_encoding == "cdr"
            qos = yaml.safe_load(ch.metadata["offered_qos_profiles"])
            assert qos and qos[0]["reliability"] == "reliable", (topic, qos)
            assert ch.metadata["topic_type_hash"].startswith("RIHS01_")
        latched = yaml.safe_load(channels[topics.RUN_INFO].metadata["offered_qos_profiles"])
        assert latched[0]["durability"] == "transient_local"
        n = sum(1 for _ in reader.iter_messages(topics=[topics.POSITION]))
        assert n == summary.statistics.channel_message_counts[channels[topics.POSITION].id]


def _replay_positions(bag: Path, domain: int, *extra: str) -> list[tuple[bytes, int]]:
    """The position messages a replay of `bag` delivered: (bytes, rmw receive time ns)."""
    recorded = BagReader(bag).topics[topics.POSITION].message_count
    sub = RawSubscriber(domain, {topics.POSITION: topics.TYPES[topics.POSITION]})
    try:
        proc = subprocess.run(
            [
                sys.executable,
                "-m",
                "rollservo_msgs_util",
                "replay",
                str(bag),
                "--domain-id",
                str(domain),
                "--wait-for-subscribers",
                "--topics",
                topics.POSITION,
                *extra,
            ],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert proc.returncode == 0, proc.stderr
        sub.wait_count(topics.POSITION, recorded)  # the Python executor may lag DDS
    finally:
        sub.close()
    return sub.got[topics.POSITION]


def test_replay_delivers_recorded_positions_with_identical_bytes(run, domain_id):
    """At 5x speed, its publisher's history holding the whole bag: nothing to lose."""
    bag, _, _ = run
    recorded = [m.data for m in BagReader(bag).messages([topics.POSITION])]
    got = _replay_positions(bag, domain_id, "--rate", "5", "--queue-depth", "10000")
    assert len(recorded) >= DURATION_S / 1e-3
    assert [d for d, _ in got] == recorded


@pytest.mark.realtime
def test_replay_delivers_recorded_positions_at_recorded_rate(run, domain_id):
    """The lockstep bag's time line is simulated time: replayed at 1 kHz of wall time."""
    bag, _, _ = run
    recorded = [m.log_time_ns for m in BagReader(bag).messages([topics.POSITION])]
    rec_hz = (len(recorded) - 1) / ((recorded[-1] - recorded[0]) / 1e9)
    times = [t for _, t in _replay_positions(bag, domain_id)]
    got_hz = (len(times) - 1) / ((times[-1] - times[0]) / 1e9)
    print(f"recorded {rec_hz:.1f} Hz, replayed {got_hz:.1f} Hz, {len(times)} messages")
    assert got_hz == pytest.approx(rec_hz, rel=0.1)


def test_report_metrics_are_the_ones_run_rig_wrote_and_its_table_the_one_run_rig_printed(
    run, tmp_path
):
    """Both are `build_report` of the same bag, written by `write_metrics_json`: equal."""
    bag, live, proc = run
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "rollservo_msgs_util",
            "report",
            str(bag),
            "--plots",
            str(tmp_path / "plots"),
            "--metrics-json",
            str(tmp_path / "report.json"),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    rep = json.loads((tmp_path / "report.json").read_text())
    run_counters = ("health", "problems")  # what run_rig.py adds to the report's metrics
    assert rep == {k: v for k, v in live.items() if k not in run_counters}
    assert sum(isinstance(v, float) for v in rep.values()) >= 8
    assert rep["samples"] >= 0.99 * DURATION_S / 1e-3
    assert "disturbance_estimate_rms_error" in rep  # ntsmc_adrc has an ESO
    # the printed table (stdout of run_rig.py) is the same table the report prints
    table = proc.stdout.splitlines()[:2]
    assert "\n".join(table) in out.stdout
    names = sorted(p.name for p in (tmp_path / "plots").glob("*.png"))
    assert names == sorted(
        f"no_load_sine_{n}.png"
        for n in ("tracking", "error", "control", "disturbance", "loop_period", "round_trip")
    )


def _plant_tick(rig: Rig) -> int:
    return int(rig.monitor.values(topics.PLANT_NODE).get("tick", 0))


@pytest.mark.realtime
def test_kill_9_of_the_recorder_leaves_bag_readable_to_within_1s_and_rig_runs_on(
    tmp_path, domain_id
):
    bag = tmp_path / "bag"
    with Rig(
        "no_load_sine",
        "pid_ff",
        domain_id,
        rt_priority=20,
        log_dir=tmp_path / "logs",
        record_dir=bag,
    ) as rig:
        rig.start()
        rig.wait_ready()
        rig.run_for(2.0)
        kill_ns = time.time_ns()
        rig.recorder.proc.kill()
        rig.recorder.proc.wait()
        at_kill = _plant_tick(rig)
        deadline = time.monotonic() + 30.0
        while _plant_tick(rig) < at_kill + 1000 and time.monotonic() < deadline:
            time.sleep(0.05)  # waiting on data (the plant's 1 Hz diagnostics)
        assert _plant_tick(rig) >= at_kill + 1000  # the loop kept running
        rig.stop()
        assert rig.recorder.result is not None and not rig.recorder.result.ok
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        reader = BagReader(bag)
        messages = list(reader.messages())
    assert any(issubclass(w.category, BagTruncatedWarning) for w in caught)
    last = max(m.log_time_ns for m in messages)
    gap_s = (kill_ns - last) / 1e9
    print(
        f"kill -9: last recorded message {gap_s * 1e3:.0f} ms before the kill, "
        f"{len(messages)} messages readable"
    )
    assert gap_s <= 1.0
    assert len(messages) >= 50
    assert all(reader.deserialize(m) is not None for m in messages[-50:])


@pytest.mark.realtime
def test_real_time_stamps_are_wall_time_of_tick_0_plus_k_periods(tmp_path, domain_id):
    from rclpy.serialization import deserialize_message

    bag = tmp_path / "bag"
    with Rig(
        "no_load_sine",
        "ntsmc_adrc",
        domain_id,
        rt_priority=20,
        log_dir=tmp_path / "logs",
        record_dir=bag,
        duration_s=2.0,
    ) as rig:
        rig.start()
        rig.wait_ready()
        rig.run_for(2.0)
        rig.stop()
    reader = BagReader(bag)
    plant_info = [
        json.loads(reader.deserialize(m).data) for m in reader.messages([topics.PLANT_INFO])
    ]
    assert len(plant_info) == 1 and plant_info[0]["control_period_s"] == 1e-3
    t0 = plant_info[0]["stamp_origin_ns"]
    infos = [json.loads(reader.deserialize(m).data) for m in reader.messages([topics.RUN_INFO])]
    assert infos[-1]["stamp_origin_ns"] == t0  # the controller repeats it in run_info
    answered = {}
    for topic in RIG_TOPICS:
        messages = list(reader.messages([topic]))
        headers = [deserialize_message(m.data, topics.TYPES[topic]).header for m in messages]
        stamps = np.array([h.stamp.sec * 10**9 + h.stamp.nanosec for h in headers])
        k = (stamps - t0) / 10**6
        assert np.array_equal(k, np.round(k)) and np.all(np.diff(k) > 0), topic  # on the grid
        if topic in (topics.POSITION, topics.TRUTH):  # the plant's: every sample, in order
            assert np.array_equal(k, np.arange(2000)), topic
        else:  # the controller's: the samples it answered (a loaded host makes it skip some)
            answered[topic] = len(messages)
        # on the bag's time line: received a fraction of a period after its stamp
        late_ms = (np.array([m.log_time_ns for m in messages]) - stamps) / 1e6
        assert 0.0 < np.median(late_ms) < 5.0, (topic, np.median(late_ms))
    report = build_report(bag, keep_series=True)
    assert len(report.series) == answered[topics.REFERENCE] and report.series.t[0] == 0.0
    assert report.loss.keys() == set(RIG_TOPICS)
    assert all(c["lost"] == 0 for c in report.loss.values()), report.loss


def test_frame_ids_hold_no_counter_only_the_valve_commands_carry_the_run_token(run):
    from rclpy.serialization import deserialize_message

    bag, _, _ = run
    reader = BagReader(bag)
    for topic in RIG_TOPICS:
        frame_ids = {
            deserialize_message(m.data, topics.TYPES[topic]).header.frame_id
            for m in reader.messages([topic])
        }
        assert frame_ids == ({RUN_TOKEN} if topic == topics.COMMAND else {""}), (
            topic,
            sorted(frame_ids)[:3],
        )


def test_unwritable_bag_dir_refuses_to_start_the_rig_with_one_error_line(tmp_path, domain_id):
    (tmp_path / "file").write_text("not a directory")
    proc = _run_rig(
        tmp_path,
        domain_id,
        "--bag-dir",
        str(tmp_path / "file" / "bags"),
        "--controller",
        "pid_ff",
        duration=1.0,
    )
    assert proc.returncode == EXIT_RECORDING_FAILED, proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr
    errors = [x for x in proc.stderr.splitlines() if x.startswith("run_rig.py:")]
    assert len(errors) == 1 and "recording failed" in errors[0], proc.stderr[-2000:]
    assert "error: cannot create bag" in errors[0] and "Not a directory" in errors[0]
    assert "rig not started" in errors[0]
    for node in ("plant", "controller"):  # held at the start gate: never joined, silent
        assert (tmp_path / "logs" / f"{node}.log").read_text() == "", node


def test_a_lockstep_bag_has_one_time_line_stamps_clock_and_log_times(run):
    bag, _, _ = run
    from rclpy.serialization import deserialize_message

    reader = BagReader(bag)
    clock = [
        deserialize_message(m.data, topics.TYPES[topics.CLOCK])
        for m in reader.messages([topics.CLOCK])
    ]
    clock_ns = [c.clock.sec * 10**9 + c.clock.nanosec for c in clock]
    positions = list(reader.messages([topics.POSITION]))
    position_stamps = [
        deserialize_message(m.data, topics.TYPES[topics.POSITION]).header.stamp for m in positions
    ]
    stamp_ns = [s.sec * 10**9 + s.nanosec for s in position_stamps]
    assert clock_ns == stamp_ns == [k * 10**6 for k in range(len(stamp_ns))]
    # recorded at the newest simulated time that arrived before it: /clock = t_k follows
    # sample k, so t_(k-1) or t_k. Measured with a CPU-heavy job beside, 4 runs: every
    # sample so (before the recorder's take-order fix: up to 31 ms late). Only a delivery
    # that lagged behind /clock's (a DDS repair) may be later: a few, by less than 0.1 s.
    late = np.array([m.log_time_ns - s for m, s in zip(positions, stamp_ns)])
    outside = late[(late != -(10**6)) & (late != 0)]
    assert len(outside) <= 5 and np.all((outside > 0) & (outside <= 100 * 10**6)), np.unique(
        late, return_counts=True
    )
    diag = [
        deserialize_message(m.data, topics.TYPES[topics.DIAGNOSTICS])
        for m in reader.messages([topics.DIAGNOSTICS])
    ]
    diag_ns = [d.header.stamp.sec * 10**9 + d.header.stamp.nanosec for d in diag]
    assert max(diag_ns) <= stamp_ns[-1] + 10**6  # diagnostics on simulated time too
    assert sum(1 for d in diag_ns if 0 < d) >= 2


def test_replay_of_a_lockstep_bag_with_clock_publishes_its_simulated_time(run, domain_id):
    bag, _, _ = run
    from rosgraph_msgs.msg import Clock

    sub = RawSubscriber(
        domain_id, {topics.CLOCK: Clock, topics.POSITION: topics.TYPES[topics.POSITION]}
    )
    try:
        proc = subprocess.run(
            [
                sys.executable,
                "-m",
                "rollservo_msgs_util",
                "replay",
                str(bag),
                "--domain-id",
                str(domain_id),
                "--wait-for-subscribers",
                "--clock",
                "--topics",
                topics.POSITION,
            ],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert proc.returncode == 0, proc.stderr
        sub.wait_count(topics.CLOCK, 100)
    finally:
        sub.close()
    from rclpy.serialization import deserialize_message

    times = [deserialize_message(d, Clock).clock for d, _ in sub.got[topics.CLOCK]]
    ns = [t.sec * 10**9 + t.nanosec for t in times]
    assert len(ns) >= 100 and ns == sorted(ns)
    assert 0 <= ns[0] and ns[-1] <= DURATION_S * 1e9
