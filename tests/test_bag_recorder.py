"""Recorder end to end: CLI recorder and rclpy publisher as separate processes.

Every test uses its own ROS domain id. Synchronisation is by discovery (the publisher
waits for the recorder's subscription, then for all messages to be acknowledged), never
by fixed sleeps.
"""

from __future__ import annotations

import json
import queue
import resource
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import yaml
from rosbags.highlevel import AnyReader

from rollservo_msgs_util.bag import BagReader, BagTruncatedWarning
from rollservo_msgs_util.bag.msgdefs import type_description_hash

pytestmark = pytest.mark.ros  # starts ROS processes (tests/conftest.py)

PUBLISHER = r'''
"""Publish JointState at RATE Hz for DURATION s once a subscriber matched; a topic
/late_value (Float64, every 10th tick) appears after a third of the run."""
import json, sys, time
import rclpy
from rclpy.duration import Duration
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64

domain, rate, duration = int(sys.argv[1]), float(sys.argv[2]), float(sys.argv[3])
rclpy.init(domain_id=domain)
node = rclpy.create_node("bag_test_publisher")
qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
js_pub = node.create_publisher(JointState, "/joint_states", qos)
deadline = time.monotonic() + 30
while js_pub.get_subscription_count() == 0:
    if time.monotonic() > deadline:
        sys.exit("no subscriber within 30 s")
    time.sleep(0.002)
n = int(rate * duration)
late_pub, late_sent = None, 0
msg = JointState(name=["gap"], position=[0.0], velocity=[0.0], effort=[0.0])
t0 = time.monotonic()
for i in range(n):
    due = t0 + i / rate
    while (now := time.monotonic()) < due:
        time.sleep(min(due - now, 0.0005))
    msg.header.stamp = node.get_clock().now().to_msg()
    msg.position[0] = float(i)
    js_pub.publish(msg)
    if i == n // 3:
        late_pub = node.create_publisher(Float64, "/late_value", qos)
    if late_pub is not None and i % 10 == 0 and (late_sent or late_pub.get_subscription_count()):
        late_pub.publish(Float64(data=float(i)))
        late_sent += 1
    if i % 250 == 0:
        print(json.dumps({"progress": i, "time_ns": time.time_ns()}), flush=True)
acked = all(p.wait_for_all_acked(Duration(seconds=5)) for p in (js_pub, late_pub) if p)
print(json.dumps({"sent": {"/joint_states": n, "/late_value": late_sent}, "acked": acked,
                  "elapsed_s": time.monotonic() - t0}), flush=True)
node.destroy_node()
rclpy.shutdown()
'''


class Proc:
    """A subprocess whose stdout lines are collected by a thread."""

    def __init__(self, args: list[str], **kwargs) -> None:
        self.popen = subprocess.Popen(
            args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kwargs
        )
        self.lines: queue.Queue[str] = queue.Queue()
        self.stdout: list[str] = []
        self._stderr: list[str] = []
        self._thread = threading.Thread(target=self._pump, daemon=True)
        self._err_thread = threading.Thread(target=self._pump_stderr, daemon=True)
        self._thread.start()
        self._err_thread.start()

    def _pump(self) -> None:
        for line in self.popen.stdout:
            self.stdout.append(line.rstrip("\n"))
            self.lines.put(line.rstrip("\n"))

    def _pump_stderr(self) -> None:
        self._stderr.extend(self.popen.stderr)

    def wait_line(self, predicate, timeout: float = 30.0) -> str:
        end = time.monotonic() + timeout
        while True:
            try:
                line = self.lines.get(timeout=max(0.0, end - time.monotonic()))
            except queue.Empty:
                raise AssertionError(f"no expected line within {timeout} s; got {self.stdout}")
            if predicate(line):
                return line

    def finish(self, timeout: float = 30.0) -> tuple[int, str]:
        """Wait for exit; return (exit code, stderr). Only the pump threads read the pipes."""
        self.popen.wait(timeout=timeout)
        self._thread.join(timeout)
        self._err_thread.join(timeout)
        return self.popen.returncode, "".join(self._stderr)

    def kill(self) -> None:
        if self.popen.poll() is None:
            self.popen.kill()
            self.popen.communicate()


@pytest.fixture
def procs():
    started: list[Proc] = []
    yield started
    for proc in started:
        proc.kill()


def start_recorder(procs, bag: Path, domain: int, *extra: str, **kwargs) -> Proc:
    """Start the CLI recorder; its summary JSON goes to ``<tmp dir>/summary.json``."""
    summary = next(p for p in bag.parents if p.is_dir()) / "summary.json"
    rec = Proc(
        [
            sys.executable,
            "-m",
            "rollservo_msgs_util",
            "record",
            "--output",
            str(bag),
            "--domain-id",
            str(domain),
            "--summary-json",
            str(summary),
            *extra,
        ],
        **kwargs,
    )
    procs.append(rec)
    return rec


def start_publisher(procs, tmp_path: Path, domain: int, rate: float, duration: float) -> Proc:
    script = tmp_path / "publisher.py"
    script.write_text(PUBLISHER)
    pub = Proc([sys.executable, str(script), str(domain), str(rate), str(duration)])
    procs.append(pub)
    return pub


def sent_counts(pub: Proc) -> dict:
    line = pub.wait_line(lambda s: s.startswith('{"sent"'), timeout=60)
    code, err = pub.finish()
    assert code == 0, err
    report = json.loads(line)
    assert report["acked"]
    return report["sent"]


def test_records_every_message_of_1khz_stream_and_late_topic(tmp_path, domain_id, procs):
    bag = tmp_path / "bag"
    rec = start_recorder(procs, bag, domain_id)
    assert rec.wait_line(lambda s: s.startswith("READY")) == f"READY {bag}"
    sent = sent_counts(start_publisher(procs, tmp_path, domain_id, 1000, 3.0))
    rec.popen.send_signal(signal.SIGINT)
    code, err = rec.finish()
    assert code == 0 and "Traceback" not in err, err
    assert rec.stdout[-1].startswith(f"SAVED {bag} ")
    summary = json.loads((tmp_path / "summary.json").read_text())
    recorded = {t: summary["topics"][t]["message_count"] for t in sent}
    assert recorded == sent and sent["/joint_states"] == 3000 and sent["/late_value"] > 0
    positions = []
    with AnyReader([bag]) as reader:
        for connection, _, raw in reader.messages():
            msg = reader.deserialize(raw, connection.msgtype)
            if connection.topic == "/joint_states":
                positions.append(msg.position[0])
    assert positions == [float(i) for i in range(3000)]


def record_stream(
    procs, tmp_path: Path, domain: int, rate: float, duration: float
) -> tuple[Path, dict]:
    """Record the publisher's stream, stop the recorder with SIGINT: (bag, sent counts)."""
    bag = tmp_path / "bag"
    rec = start_recorder(procs, bag, domain)
    rec.wait_line(lambda s: s.startswith("READY"))
    sent = sent_counts(start_publisher(procs, tmp_path, domain, rate, duration))
    rec.popen.send_signal(signal.SIGINT)
    assert rec.finish()[0] == 0
    return bag, sent


def test_records_graph_type_hash_qos_and_send_time(tmp_path, domain_id, procs):
    bag, sent = record_stream(procs, tmp_path, domain_id, 200, 0.5)
    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    topic = next(
        t["topic_metadata"]
        for t in info["topics_with_message_count"]
        if t["topic_metadata"]["name"] == "/joint_states"
    )
    assert topic["type_description_hash"] == type_description_hash("sensor_msgs/msg/JointState")
    assert topic["offered_qos_profiles"][0]["reliability"] == "reliable"
    reader = BagReader(bag)
    messages = list(reader.messages(["/joint_states"]))
    assert len(messages) == sent["/joint_states"] == 100
    # the send time: after the publisher stamped the message, before the recorder got it
    stamps = [(h := reader.deserialize(m).header.stamp).sec * 10**9 + h.nanosec for m in messages]
    assert all(s <= m.publish_time_ns < m.log_time_ns for s, m in zip(stamps, messages))
    assert [m.sequence for m in messages] == list(range(1, len(messages) + 1))


@pytest.mark.realtime
def test_a_message_is_recorded_within_1_s_of_its_send_time(tmp_path, domain_id, procs):
    """Measured here: 1.8 ms at most."""
    bag, sent = record_stream(procs, tmp_path, domain_id, 200, 0.5)
    messages = list(BagReader(bag).messages(["/joint_states"]))
    assert len(messages) == sent["/joint_states"] == 100
    latency_ns = [m.log_time_ns - m.publish_time_ns for m in messages]
    print(f"send to record: at most {max(latency_ns) / 1e6:.2f} ms")
    assert max(latency_ns) < 1_000_000_000


def kill_9_mid_stream(procs, tmp_path: Path, domain: int) -> tuple[Path, int]:
    """Kill -9 the recorder 2 s into a 4 s 1 kHz stream: (bag, time of the kill, ns)."""
    bag = tmp_path / "bag"
    rec = start_recorder(procs, bag, domain)
    rec.wait_line(lambda s: s.startswith("READY"))
    pub = start_publisher(procs, tmp_path, domain, 1000, 4.0)
    pub.wait_line(lambda s: json.loads(s).get("progress", 0) >= 2000)
    kill_ns = time.time_ns()
    rec.popen.kill()
    rec.finish()
    pub.kill()
    return bag, kill_ns


def test_kill_9_leaves_bag_readable_with_every_message_up_to_its_last(tmp_path, domain_id, procs):
    bag, _ = kill_9_mid_stream(procs, tmp_path, domain_id)
    with pytest.warns(BagTruncatedWarning):
        reader = BagReader(bag)
    messages = list(reader.messages(["/joint_states"]))
    positions = [reader.deserialize(m).position[0] for m in messages]
    assert positions and positions == [float(i) for i in range(len(positions))]
    assert reader.metadata["message_count"] <= reader.message_count


@pytest.mark.realtime
@pytest.mark.filterwarnings("ignore::rollservo_msgs_util.bag.BagTruncatedWarning")
def test_kill_9_loses_at_most_the_last_second_of_messages(tmp_path, domain_id, procs):
    """What the recorder had not flushed (every 0.5 s) is lost: here the last readable
    message was received 484 ms before the kill."""
    bag, kill_ns = kill_9_mid_stream(procs, tmp_path, domain_id)
    messages = list(BagReader(bag).messages(["/joint_states"]))
    assert messages
    print(
        f"kill -9: last recorded message {(kill_ns - messages[-1].log_time_ns) / 1e6:.0f} "
        f"ms before the kill"
    )
    assert kill_ns - messages[-1].log_time_ns < 1_000_000_000


def test_sigterm_finalises_and_exclude_skips_topics(tmp_path, domain_id, procs):
    bag = tmp_path / "bag"
    rec = start_recorder(procs, bag, domain_id, "--exclude", "^/rosout$|late")
    rec.wait_line(lambda s: s.startswith("READY"))
    sent = sent_counts(start_publisher(procs, tmp_path, domain_id, 500, 1.0))
    rec.popen.send_signal(signal.SIGTERM)
    code, err = rec.finish()
    assert code == 0 and "Traceback" not in err, err
    reader = BagReader(bag)
    assert not reader.truncated
    assert "/rosout" not in reader.topics and "/late_value" not in reader.topics
    assert reader.topics["/joint_states"].message_count == sent["/joint_states"]
    assert "/parameter_events" in reader.topics


def _limit_file_size() -> None:
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # writes past the limit then fail (EFBIG)
    resource.setrlimit(resource.RLIMIT_FSIZE, (64 * 1024, 64 * 1024))


def test_write_failure_stops_with_one_line_error(tmp_path, domain_id, procs):
    bag = tmp_path / "bag"
    rec = start_recorder(
        procs, bag, domain_id, "--compression", "none", preexec_fn=_limit_file_size
    )
    rec.wait_line(lambda s: s.startswith("READY"))
    start_publisher(procs, tmp_path, domain_id, 1000, 3.0)
    code, err = rec.finish(timeout=60)
    assert code == 2
    assert err.strip().splitlines()[-1] == f"error: writing bag {bag} failed: File too large"
    assert "Traceback" not in err
    assert json.loads((tmp_path / "summary.json").read_text())["status"] == "error"


def test_uncreatable_bag_dir_is_one_line_error(tmp_path, domain_id, procs):
    (tmp_path / "file").write_text("x")
    rec = start_recorder(procs, tmp_path / "file" / "bag", domain_id)
    code, err = rec.finish()
    assert code == 2 and "Traceback" not in err
    assert (
        err.strip()
        .splitlines()[-1]
        .startswith(f"error: cannot create bag {tmp_path / 'file' / 'bag'}: Not a directory")
    )


def test_sim_time_log_times_stay_right_after_a_recorder_stall_longer_than_its_take(
    tmp_path, domain_id, monkeypatch
):
    """A recorder that falls more than one take (`_TAKE_BATCH`) behind still gives each
    message the newest /clock that arrived before it (seen in CI: 102 ms late in lockstep;
    with a CPU-heavy job beside, a topic taken before /clock arrived was 1-3 ms late)."""
    import rclpy
    from rclpy.context import Context
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rosgraph_msgs.msg import Clock
    from std_msgs.msg import Header

    from rollservo_msgs_util.bag import recorder as recorder_module
    from rollservo_msgs_util.nodes.node_main import wait_acknowledged

    stalled = threading.Event()
    write = recorder_module.Rosbag2McapWriter.write

    def write_stalling_once(self, topic, *args, **kwargs):
        if topic == "/x" and not stalled.is_set():
            stalled.set()
            time.sleep(0.5)  # meanwhile ~500 pairs queue, more than one take of /x
        return write(self, topic, *args, **kwargs)

    monkeypatch.setattr(recorder_module.Rosbag2McapWriter, "write", write_stalling_once)
    bag = tmp_path / "bag"
    rec = recorder_module.Recorder(
        bag, domain_id=domain_id, use_sim_time=True, discovery_interval_s=0.05
    )
    context = Context()
    rclpy.init(context=context, domain_id=domain_id)
    node = rclpy.create_node("sim_time_publisher", context=context)
    qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    clock_pub = node.create_publisher(Clock, "/clock", qos)
    x_pub = node.create_publisher(Header, "/x", qos)
    thread = threading.Thread(target=rec.run, daemon=True)
    try:
        thread.start()
        deadline = time.monotonic() + 30
        while clock_pub.get_subscription_count() == 0 or x_pub.get_subscription_count() == 0:
            assert time.monotonic() < deadline, "the recorder did not subscribe"
            time.sleep(0.01)
        n = 1000
        for k in range(n):  # sample k follows /clock = k ms, as the lockstep plant sends it
            stamp = Clock().clock
            stamp.sec, stamp.nanosec = divmod(k * 10**6, 10**9)
            clock_pub.publish(Clock(clock=stamp))
            x_pub.publish(Header(stamp=stamp))
            time.sleep(0.001)
        assert wait_acknowledged([clock_pub, x_pub], 10.0) is None
        assert stalled.is_set()
    finally:
        rec.request_stop()
        thread.join(30)
        node.destroy_node()
        context.try_shutdown()
    assert not thread.is_alive()
    reader = BagReader(bag)
    late = [
        m.log_time_ns - (h := reader.deserialize(m).stamp).sec * 10**9 - h.nanosec
        for m in reader.messages(["/x"])
    ]
    assert len(late) == n
    # /clock = t_k arrived before sample k, /clock = t_(k+1) after it; equal receive times
    # put sample k first (t_(k-1))
    assert set(late) <= {-(10**6), 0}, sorted(set(late))[-5:]
