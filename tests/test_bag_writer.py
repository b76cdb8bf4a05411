"""Rosbag2McapWriter: format checks against rosbags, the mcap reader and rclpy (no ROS graph).

Test messages are CDR built by hand below (XCDR1, little endian). They are checked to
deserialise with rclpy; ``rclpy.serialization.serialize_message`` is not used because it
returns trailing garbage for some types (60 bytes for a JointState whose CDR is 52), which
rosbags rejects with "CDR message size mismatch".
"""

from __future__ import annotations

import shutil
import struct
from pathlib import Path

import pytest
import yaml
from mcap.reader import make_reader
from rclpy.serialization import deserialize_message
from rosbags.highlevel import AnyReader

from rollservo_msgs_util.bag import (
    BagError,
    BagReader,
    BagTruncatedWarning,
    QosProfile,
    Rosbag2McapWriter,
)
from rollservo_msgs_util.bag.msgdefs import DELIMITER, message_definition, type_description_hash

T0 = 1_700_000_000_000_000_000  # ns
RECORDED_QOS = QosProfile(history="unknown", depth=0)


class Cdr:
    """Minimal CDR (XCDR1 LE) encoder for the test messages."""

    def __init__(self) -> None:
        self.buf = bytearray()

    def _align(self, n: int) -> None:
        self.buf += b"\0" * (-len(self.buf) % n)

    def u8(self, v: int) -> None:
        self.buf += struct.pack("<B", v)

    def i32(self, v: int) -> None:
        self._align(4)
        self.buf += struct.pack("<i", v)

    def u32(self, v: int) -> None:
        self._align(4)
        self.buf += struct.pack("<I", v)

    def f64(self, v: float) -> None:
        self._align(8)
        self.buf += struct.pack("<d", v)

    def string(self, s: str) -> None:
        raw = s.encode() + b"\0"
        self.u32(len(raw))
        self.buf += raw

    def header(self, sec: int, nanosec: int, frame_id: str) -> None:
        self.i32(sec)
        self.u32(nanosec)
        self.string(frame_id)

    def data(self) -> bytes:
        return b"\x00\x01\x00\x00" + bytes(self.buf)


def float64_cdr(value: float) -> bytes:
    c = Cdr()
    c.f64(value)
    return c.data()


def joint_state_cdr(i: int) -> bytes:
    c = Cdr()
    c.header(i, 1000 * i, "base")
    for array in (["gap", "force"], [0.1 * i, 2.0], [1.5, -0.5], [10.0 * i, 0.0]):
        c.u32(len(array))
        for item in array:
            c.string(item) if isinstance(item, str) else c.f64(item)
    return c.data()


def diagnostic_array_cdr(i: int) -> bytes:
    c = Cdr()
    c.header(i, 0, "")
    c.u32(1)
    c.u8(i % 3)
    for text in ("servo", f"status {i}", "hw0"):
        c.string(text)
    c.u32(1)
    c.string("pressure")
    c.string(f"{i}.5")
    return c.data()


TOPICS = {
    "/joint_states": ("sensor_msgs/msg/JointState", joint_state_cdr, 50),
    "/gap_setpoint": ("std_msgs/msg/Float64", lambda i: float64_cdr(0.25 * i), 30),
    "/diagnostics": ("diagnostic_msgs/msg/DiagnosticArray", diagnostic_array_cdr, 7),
}


def write_bag(bag_dir: Path, **kwargs) -> dict[str, list[bytes]]:
    """Write the TOPICS messages 1 ms apart; return the payloads per topic."""
    sent: dict[str, list[bytes]] = {t: [] for t in TOPICS}
    with Rosbag2McapWriter(bag_dir, **kwargs) as bag:
        for topic, (type_name, _, _) in TOPICS.items():
            bag.add_topic(topic, type_name, [RECORDED_QOS])
        k = 0
        for i in range(max(n for _, _, n in TOPICS.values())):
            for topic, (_, make, n) in TOPICS.items():
                if i < n:
                    data = make(i)
                    bag.write(
                        topic,
                        data,
                        log_time_ns=T0 + k * 1_000_000,
                        publish_time_ns=T0 + k * 1_000_000 - 500,
                    )
                    sent[topic].append(data)
                    k += 1
    return sent


def test_hand_built_cdr_deserialises_with_rclpy():
    from diagnostic_msgs.msg import DiagnosticArray
    from sensor_msgs.msg import JointState

    js = deserialize_message(joint_state_cdr(3), JointState)
    assert (js.header.stamp.sec, js.name, list(js.effort)) == (3, ["gap", "force"], [30.0, 0.0])
    diag = deserialize_message(diagnostic_array_cdr(4), DiagnosticArray)
    assert diag.status[0].values[0].value == "4.5"


def test_rosbags_deserialises_every_message(tmp_path):
    sent = write_bag(tmp_path / "bag")
    got: dict[str, list[bytes]] = {t: [] for t in TOPICS}
    with AnyReader([tmp_path / "bag"]) as reader:  # also checks RIHS01 hashes vs schemas
        for connection, _, raw in reader.messages():
            reader.deserialize(raw, connection.msgtype)
            got[connection.topic].append(bytes(raw))
    assert got == sent


def test_rosbags_sees_recorded_qos_and_type(tmp_path):
    write_bag(tmp_path / "bag")
    with AnyReader([tmp_path / "bag"]) as reader:
        connection = next(c for c in reader.connections if c.topic == "/joint_states")
        assert connection.msgtype == "sensor_msgs/msg/JointState"
        qos = connection.ext.offered_qos_profiles[0]
        assert (qos.reliability.name, qos.durability.name, qos.history.name) == (
            "RELIABLE",
            "VOLATILE",
            "UNKNOWN",
        )


def test_metadata_yaml_counts_equal_mcap_statistics(tmp_path):
    write_bag(tmp_path / "bag")
    info = yaml.safe_load((tmp_path / "bag" / "metadata.yaml").read_text())
    info = info["rosbag2_bagfile_information"]
    with open(tmp_path / "bag" / "bag_0.mcap", "rb") as f:
        summary = make_reader(f).get_summary()
    by_topic = {
        c.topic: summary.statistics.channel_message_counts.get(c.id, 0)
        for c in summary.channels.values()
    }
    yaml_counts = {
        t["topic_metadata"]["name"]: t["message_count"] for t in info["topics_with_message_count"]
    }
    assert yaml_counts == by_topic == {t: n for t, (_, _, n) in TOPICS.items()}
    assert info["message_count"] == summary.statistics.message_count == 87
    assert info["files"][0]["message_count"] == 87
    start = summary.statistics.message_start_time
    assert info["starting_time"]["nanoseconds_since_epoch"] == start
    assert info["duration"]["nanoseconds"] == (
        summary.statistics.message_end_time - summary.statistics.message_start_time
    )


def test_a_split_bag_is_complete_files_that_together_hold_every_message(tmp_path):
    sent = write_bag(tmp_path / "bag", max_file_duration_s=0.02)  # 87 messages, 1 ms apart
    info = yaml.safe_load((tmp_path / "bag" / "metadata.yaml").read_text())
    info = info["rosbag2_bagfile_information"]
    names = [f"bag_{i}.mcap" for i in range(5)]  # 0-19, 20-39, 40-59, 60-79, 80-86 ms
    assert info["relative_file_paths"] == names == [f["path"] for f in info["files"]]
    for entry in info["files"]:  # each file is finished: its own summary and statistics
        with open(tmp_path / "bag" / entry["path"], "rb") as f:
            summary = make_reader(f).get_summary()
        assert sorted(c.topic for c in summary.channels.values()) == sorted(TOPICS)
        assert summary.statistics.message_count == entry["message_count"]
        assert (
            summary.statistics.message_start_time
            == entry["starting_time"]["nanoseconds_since_epoch"]
        )
    assert [f["message_count"] for f in info["files"]] == [20, 20, 20, 20, 7]
    assert info["message_count"] == 87
    got: dict[str, list[bytes]] = {t: [] for t in TOPICS}
    with AnyReader([tmp_path / "bag"]) as reader:
        for connection, _, raw in reader.messages():
            got[connection.topic].append(bytes(raw))
    assert got == sent
    ours: dict[str, list[bytes]] = {t: [] for t in TOPICS}
    for message in BagReader(tmp_path / "bag").messages():
        ours[message.topic].append(message.data)
    assert ours == sent


def test_a_negative_file_duration_is_refused(tmp_path):
    with pytest.raises(BagError, match="max_file_duration_s must be >= 0"):
        Rosbag2McapWriter(tmp_path / "bag", max_file_duration_s=-1.0)


def test_mcap_header_schemas_and_channels(tmp_path):
    write_bag(tmp_path / "bag")
    with open(tmp_path / "bag" / "bag_0.mcap", "rb") as f:
        reader = make_reader(f)
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
    schemas = {s.name: s for s in summary.schemas.values()}
    assert set(schemas) == {t for t, _, _ in TOPICS.values()}
    assert all(s.encoding == "ros2msg" for s in schemas.values())
    for channel in summary.channels.values():
        type_name = summary.schemas[channel.schema_id].name
        assert channel.message_encoding == "cdr"
        assert channel.metadata["topic_type_hash"] == type_description_hash(type_name)
        assert (
            yaml.safe_load(channel.metadata["offered_qos_profiles"])[0]["reliability"]
            == "reliable"
        )
    assert all(
        ci.compression == "zstd" and ci.message_index_length > 0 for ci in summary.chunk_indexes
    )


def test_channel_qos_string_layout(tmp_path):
    write_bag(tmp_path / "bag")
    with open(tmp_path / "bag" / "bag_0.mcap", "rb") as f:
        channel = next(iter(make_reader(f).get_summary().channels.values()))
    assert channel.metadata["offered_qos_profiles"] == (
        "- history: unknown\n  depth: 0\n  reliability: reliable\n  durability: volatile\n"
        "  deadline:\n    sec: 9223372036\n    nsec: 854775807\n"
        "  lifespan:\n    sec: 9223372036\n    nsec: 854775807\n"
        "  liveliness: automatic\n"
        "  liveliness_lease_duration:\n    sec: 9223372036\n    nsec: 854775807\n"
        "  avoid_ros_namespace_conventions: false"
    )


def test_ros2msg_schema_has_each_dependency_once_depth_first():
    text = message_definition("diagnostic_msgs/msg/DiagnosticArray")
    headers = [block.split("\n", 1)[0] for block in text.split("\n" + DELIMITER)[1:]]
    assert headers == [
        "MSG: diagnostic_msgs/DiagnosticStatus",
        "MSG: diagnostic_msgs/KeyValue",
        "MSG: std_msgs/Header",
        "MSG: builtin_interfaces/Time",
    ]
    main = Path(__import__("sys").prefix, "share/diagnostic_msgs/msg/DiagnosticArray.msg")
    assert text.startswith(main.read_text())


def test_metadata_yaml_is_rosbag2_jazzy_layout(tmp_path):
    bag_dir = tmp_path / "demo"
    with Rosbag2McapWriter(bag_dir) as bag:
        bag.add_topic("/x", "std_msgs/msg/Float64", [RECORDED_QOS])
        bag.add_topic("/unused", "std_msgs/msg/Float64")
        bag.write("/x", float64_cdr(1.0), log_time_ns=T0)
        bag.write("/x", float64_cdr(2.0), log_time_ns=T0 + 2_500)
    qos = "\n".join(
        "          " + line
        for line in [
            "- history: unknown",
            "  depth: 0",
            "  reliability: reliable",
            "  durability: volatile",
            "  deadline:",
            "    sec: 9223372036",
            "    nsec: 854775807",
            "  lifespan:",
            "    sec: 9223372036",
            "    nsec: 854775807",
            "  liveliness: automatic",
            "  liveliness_lease_duration:",
            "    sec: 9223372036",
            "    nsec: 854775807",
            "  avoid_ros_namespace_conventions: false",
        ]
    )
    h = type_description_hash("std_msgs/msg/Float64")
    expected = f"""rosbag2_bagfile_information:
  version: 9
  storage_identifier: mcap
  duration:
    nanoseconds: 2500
  starting_time:
    nanoseconds_since_epoch: {T0}
  message_count: 2
  topics_with_message_count:
    - topic_metadata:
        name: /x
        type: std_msgs/msg/Float64
        serialization_format: cdr
        offered_qos_profiles:
{qos}
        type_description_hash: {h}
      message_count: 2
    - topic_metadata:
        name: /unused
        type: std_msgs/msg/Float64
        serialization_format: cdr
        offered_qos_profiles: []
        type_description_hash: {h}
      message_count: 0
  compression_format: ""
  compression_mode: ""
  relative_file_paths:
    - demo_0.mcap
  files:
    - path: demo_0.mcap
      starting_time:
        nanoseconds_since_epoch: {T0}
      duration:
        nanoseconds: 2500
      message_count: 2
  custom_data: ~
  ros_distro: jazzy"""
    assert (bag_dir / "metadata.yaml").read_text() == expected


def test_rosbag2_metadata_record_matches_metadata_yaml(tmp_path):
    write_bag(tmp_path / "bag")
    with open(tmp_path / "bag" / "bag_0.mcap", "rb") as f:
        records = [m for m in make_reader(f).iter_metadata() if m.name == "rosbag2"]
    assert len(records) == 1
    serialized = yaml.safe_load(records[0].metadata["serialized_metadata"])
    on_disk = yaml.safe_load((tmp_path / "bag" / "metadata.yaml").read_text())
    assert serialized == on_disk["rosbag2_bagfile_information"]


@pytest.mark.parametrize("compression", ["lz4", "none"])
def test_other_compressions_read_back(tmp_path, compression):
    sent = write_bag(tmp_path / "bag", compression=compression)
    got = [m.data for m in BagReader(tmp_path / "bag").messages(["/diagnostics"])]
    assert got == sent["/diagnostics"]


def test_flushed_messages_are_readable_while_open(tmp_path):
    bag = Rosbag2McapWriter(tmp_path / "bag").open()
    bag.add_topic("/x", "std_msgs/msg/Float64")
    for i in range(20):
        bag.write("/x", float64_cdr(i), log_time_ns=T0 + i)
    bag.flush()
    bag.write("/x", float64_cdr(99.0), log_time_ns=T0 + 99)  # pending, not flushed
    with pytest.warns(BagTruncatedWarning):
        reader = BagReader(tmp_path / "bag")
    assert [m.data for m in reader.messages()] == [float64_cdr(i) for i in range(20)]
    assert reader.metadata["message_count"] == 20
    bag.close()


def test_truncated_file_reads_up_to_last_complete_chunk(tmp_path):
    bag = Rosbag2McapWriter(tmp_path / "bag", compression="none").open()
    bag.add_topic("/x", "std_msgs/msg/Float64")
    for chunk in range(3):
        for i in range(10):
            bag.write("/x", float64_cdr(chunk * 10 + i), log_time_ns=T0 + chunk * 10 + i)
        bag.flush()
    bag.close()
    mcap = tmp_path / "bag" / "bag_0.mcap"
    cut = tmp_path / "cut.mcap"
    with open(mcap, "rb") as f:
        third_chunk = make_reader(f).get_summary().chunk_indexes[2]
    data = mcap.read_bytes()
    cut.write_bytes(data[: third_chunk.chunk_start_offset + third_chunk.chunk_length // 2])
    with pytest.warns(BagTruncatedWarning, match="truncated"):
        reader = BagReader(cut)
    assert reader.truncated
    assert [m.data for m in reader.messages()] == [float64_cdr(i) for i in range(20)]


def test_existing_non_empty_directory_is_refused(tmp_path):
    (tmp_path / "bag").mkdir()
    (tmp_path / "bag" / "other.txt").write_text("x")
    with pytest.raises(BagError, match="already exists"):
        Rosbag2McapWriter(tmp_path / "bag").open()


def test_uncreatable_directory_is_one_line_error(tmp_path):
    (tmp_path / "file").write_text("x")
    with pytest.raises(BagError) as err:
        Rosbag2McapWriter(tmp_path / "file" / "bag").open()
    assert "cannot create bag" in str(err.value) and "\n" not in str(err.value)


def test_unknown_topic_write_is_refused(tmp_path):
    with Rosbag2McapWriter(tmp_path / "bag") as bag:
        with pytest.raises(BagError, match="'/nope'"):
            bag.write("/nope", b"", log_time_ns=T0)


def test_uninstalled_type_is_refused(tmp_path):
    with Rosbag2McapWriter(tmp_path / "bag") as bag:
        with pytest.raises(BagError, match="no_such_pkg"):
            bag.add_topic("/x", "no_such_pkg/msg/Thing")


def test_bag_copy_is_self_contained(tmp_path):
    sent = write_bag(tmp_path / "bag")
    shutil.copytree(tmp_path / "bag", tmp_path / "copy")
    got = [m.data for m in BagReader(tmp_path / "copy").messages(["/gap_setpoint"])]
    assert got == sent["/gap_setpoint"]


FULL_DISK_SCRIPT = """
import resource, signal, sys
from rollservo_msgs_util.bag import BagError, Rosbag2McapWriter
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # then writes past the limit fail with EFBIG
resource.setrlimit(resource.RLIMIT_FSIZE, (64 * 1024, 64 * 1024))
bag = Rosbag2McapWriter(sys.argv[1], compression="none", flush_interval_s=0.0).open()
bag.add_topic("/x", "std_msgs/msg/Float64")
try:
    for i in range(100_000):
        bag.write("/x", bytes(4) + bytes(8), log_time_ns=i)
except BagError as err:
    print(err)
    sys.exit(3)
"""


def test_write_failure_is_one_line_bag_error(tmp_path):
    import subprocess
    import sys

    proc = subprocess.run(
        [sys.executable, "-c", FULL_DISK_SCRIPT, str(tmp_path / "bag")],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 3, proc.stderr
    assert proc.stdout.strip().startswith(f"writing bag {tmp_path / 'bag'} failed: File too large")
    assert proc.stdout.count("\n") == 1
