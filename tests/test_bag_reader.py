"""BagReader and the ``info`` CLI: good bags, bare files, and one-line errors on bad input."""

from __future__ import annotations

import os
import struct
import subprocess
import sys
from pathlib import Path

import pytest
from mcap.reader import make_reader

from rollservo_msgs_util.bag import BagError, BagReader, Rosbag2McapWriter

T0 = 1_700_000_000_000_000_000  # ns


def float64_cdr(value: float) -> bytes:
    return b"\x00\x01\x00\x00" + struct.pack("<d", value)


def make_bag(bag_dir: Path, n: int = 100) -> Path:
    with Rosbag2McapWriter(bag_dir) as bag:
        bag.add_topic("/a", "std_msgs/msg/Float64")
        bag.add_topic("/b", "std_msgs/msg/Float64")
        for i in range(n):
            bag.write("/a" if i % 2 else "/b", float64_cdr(i), log_time_ns=T0 + i * 1000)
            if i == n // 2:
                bag.flush()
    return bag_dir


def cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "rollservo_msgs_util", *args],
        capture_output=True,
        text=True,
        timeout=60,
    )


def test_reads_in_log_time_order_with_deserialisation(tmp_path):
    reader = BagReader(make_bag(tmp_path / "bag"))
    messages = list(reader.messages())
    assert [reader.deserialize(m).data for m in messages] == [float(i) for i in range(100)]
    assert [m.log_time_ns for m in messages] == sorted(m.log_time_ns for m in messages)
    assert (reader.start_time_ns, reader.end_time_ns) == (T0, T0 + 99_000)


def test_topic_filter(tmp_path):
    reader = BagReader(make_bag(tmp_path / "bag"))
    assert {m.topic for m in reader.messages(["/a"])} == {"/a"}
    assert reader.topics["/a"].message_count == 50


def test_bare_mcap_file(tmp_path):
    make_bag(tmp_path / "bag")
    reader = BagReader(tmp_path / "bag" / "bag_0.mcap")
    assert reader.metadata is None and reader.message_count == 100


def test_directory_without_metadata_yaml(tmp_path):
    make_bag(tmp_path / "bag")
    os.remove(tmp_path / "bag" / "metadata.yaml")
    assert BagReader(tmp_path / "bag").message_count == 100


def test_missing_topic_names_topic_and_bag(tmp_path):
    reader = BagReader(make_bag(tmp_path / "bag"))
    with pytest.raises(BagError, match=r"topic '/nope' is not in bag .*bag \(topics: /a, /b\)"):
        list(reader.messages(["/nope"]))


def test_nonexistent_path(tmp_path):
    with pytest.raises(BagError, match="no such bag"):
        BagReader(tmp_path / "missing")


def test_directory_that_is_not_a_bag(tmp_path):
    (tmp_path / "notes.txt").write_text("hello")
    with pytest.raises(BagError, match="not a rosbag2 bag"):
        BagReader(tmp_path)


def test_random_bytes_file(tmp_path):
    path = tmp_path / "junk.mcap"
    path.write_bytes(os.urandom(4096))
    with pytest.raises(BagError, match="not an MCAP file: .*junk.mcap"):
        BagReader(path)


def test_corrupt_chunk_in_complete_file(tmp_path):
    make_bag(tmp_path / "bag")
    path = tmp_path / "bag" / "bag_0.mcap"
    with open(path, "rb") as f:
        chunk = make_reader(f).get_summary().chunk_indexes[0]
    data = bytearray(path.read_bytes())
    middle = chunk.chunk_start_offset + chunk.chunk_length - 20
    data[middle : middle + 8] = b"\xff" * 8
    path.write_bytes(bytes(data))
    reader = BagReader(tmp_path / "bag")
    with pytest.raises(BagError, match="corrupt MCAP file .*bag_0.mcap"):
        list(reader.messages())


def test_other_storage_is_refused(tmp_path):
    make_bag(tmp_path / "bag")
    meta = tmp_path / "bag" / "metadata.yaml"
    meta.write_text(
        meta.read_text().replace("storage_identifier: mcap", "storage_identifier: sqlite3")
    )
    with pytest.raises(BagError, match="uses storage 'sqlite3'"):
        BagReader(tmp_path / "bag")


def test_info_prints_summary(tmp_path):
    proc = cli("info", str(make_bag(tmp_path / "bag")))
    assert proc.returncode == 0, proc.stderr
    assert "Messages:          100" in proc.stdout
    assert (
        "Topic: /a | Type: std_msgs/msg/Float64 | Count: 50 | Serialization Format: cdr"
        in proc.stdout
    )


@pytest.mark.parametrize("kind", ["junk", "not_a_bag", "missing"])
def test_info_bad_input_is_one_line_exit_2(tmp_path, kind):
    target = tmp_path / kind
    if kind == "junk":
        target.write_bytes(b"\x89MCAP0\r\n" + os.urandom(100))
    elif kind == "not_a_bag":
        target.mkdir()
    proc = cli("info", str(target))
    assert proc.returncode == 2
    assert proc.stderr.startswith("error: ") and proc.stderr.count("\n") == 1, proc.stderr
    assert str(target) in proc.stderr and "Traceback" not in proc.stderr


def test_info_on_truncated_bag_warns_in_one_line(tmp_path):
    make_bag(tmp_path / "bag")
    path = tmp_path / "bag" / "bag_0.mcap"
    path.write_bytes(path.read_bytes()[:-200])
    proc = cli("info", str(tmp_path / "bag"))
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr.startswith("warning: ") and proc.stderr.count("\n") == 1
    assert "Truncated:         yes" in proc.stdout


def test_mcap_of_other_profile_is_refused(tmp_path):
    from mcap.writer import Writer

    path = tmp_path / "proto.mcap"
    with open(path, "wb") as f:
        writer = Writer(f)
        writer.start(profile="", library="test")
        writer.finish()
    with pytest.raises(BagError, match="not of profile ros2"):
        BagReader(path)
