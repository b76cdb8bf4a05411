"""``run_rig.py --foxglove``: a Foxglove WebSocket server relays every rig topic live.

One real-time rig with the live view on a free port and a WebSocket client as Foxglove
speaks it (subprotocol ``foxglove.sdk.v1``): the channels are advertised with the bag's
``ros2msg`` schemas, a subscription to the position topic gets every sample live, and
the relayed bytes are the CDR of the messages (they deserialise).
"""

from __future__ import annotations

import json
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import JointState
from websockets.sync.client import connect

from conftest import reserve_domain
from rollservo_msgs_util.ros import topics
from rollservo_msgs_util.bag.msgdefs import message_definition
from rollservo_msgs_util.bag.foxglove_live import SUBPROTOCOL

pytestmark = pytest.mark.ros  # starts ROS processes (tests/conftest.py)

ROOT = Path(__file__).resolve().parents[1]
RIG_TOPICS = (topics.POSITION, topics.TRUTH, topics.REFERENCE, topics.COMMAND, topics.ESTIMATE)
MESSAGE_DATA = 0x01
"""Opcode of a binary message frame: u8 opcode, u32 subscription id, u64 log time, data."""


def _wait_url(proc: subprocess.Popen, timeout_s: float = 90.0) -> str:
    deadline = time.monotonic() + timeout_s
    lines = []
    while time.monotonic() < deadline:
        line = proc.stderr.readline()
        if not line:
            break
        lines.append(line)
        if line.startswith("rig ready") and "Foxglove live view on " in line:
            return line.rsplit("Foxglove live view on ", 1)[1].split(",")[0].strip()
    raise AssertionError("no Foxglove live view announced:\n" + "".join(lines))


def _advertised(ws, wanted: set[str], timeout_s: float = 10.0) -> dict[str, dict]:
    """Channels by topic from the server's advertise messages, once `wanted` are in."""
    channels: dict[str, dict] = {}
    deadline = time.monotonic() + timeout_s
    while not wanted <= set(channels) and time.monotonic() < deadline:
        message = ws.recv(timeout=max(0.1, deadline - time.monotonic()))
        if isinstance(message, str):
            op = json.loads(message)
            if op.get("op") == "advertise":
                channels.update({c["topic"]: c for c in op["channels"]})
    return channels


@pytest.mark.realtime
def test_the_live_view_advertises_every_rig_topic_and_streams_position_at_1_khz(tmp_path):
    with reserve_domain() as domain:
        proc = subprocess.Popen(
            [
                sys.executable,
                str(ROOT / "run_rig.py"),
                "--duration",
                "12",
                "--foxglove",
                "0",
                "--no-record",
                "--domain-id",
                str(domain),
                "--log-dir",
                str(tmp_path / "logs"),
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            cwd=tmp_path,
        )
        try:
            url = _wait_url(proc)
            with connect(url, subprotocols=[SUBPROTOCOL], open_timeout=10) as ws:
                channels = _advertised(ws, set(RIG_TOPICS))
                for topic in RIG_TOPICS:
                    channel = channels[topic]
                    assert channel["encoding"] == "cdr"
                    assert channel["schemaEncoding"] == "ros2msg"
                    assert channel["schemaName"] == "sensor_msgs/msg/JointState"
                    assert channel["schema"] == message_definition(channel["schemaName"])
                position = channels[topics.POSITION]["id"]
                ws.send(
                    json.dumps(
                        {"op": "subscribe", "subscriptions": [{"id": 7, "channelId": position}]}
                    )
                )
                frames, received_ns, start = [], [], None
                while start is None or time.monotonic() - start < 3.0:
                    message = ws.recv(timeout=5)
                    if isinstance(message, bytes) and message[0] == MESSAGE_DATA:
                        start = start or time.monotonic()
                        frames.append(message)
                        received_ns.append(time.time_ns())  # stamps are wall time
                elapsed = time.monotonic() - start
        finally:
            proc.terminate()
            proc.communicate(timeout=60)
    stamps = []
    for frame in frames:
        subscription, log_time = struct.unpack_from("<IQ", frame, 1)
        assert subscription == 7 and log_time > 0
        msg = deserialize_message(frame[13:], JointState)
        assert msg.name[0] == topics.POSITION_JOINT
        stamps.append(msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec)
    steps = {b - a for a, b in zip(stamps, stamps[1:])}
    assert steps == {1_000_000}  # every sample, in order: nothing dropped, nothing doubled
    # live: each sample relayed a fraction of a period after its stamp, not queued up (the
    # rate is the plant's: on a loaded host it runs late and catches up, the view with it)
    lag_ms = np.median(np.subtract(received_ns, stamps)) / 1e6
    print(
        f"position over the live view: {len(frames)} messages in {elapsed:.2f} s "
        f"({(len(frames) - 1) / elapsed:.0f} msg/s), median {lag_ms:.2f} ms after its stamp"
    )
    assert len(frames) >= 1000 and 0.0 < lag_ms < 20.0


def test_the_layout_plots_only_fields_the_rig_publishes():
    layout = json.loads((ROOT / "docs" / "foxglove_layout.json").read_text())
    fields = {
        topics.POSITION: 2,
        topics.COMMAND: 1,
        topics.TRUTH: len(topics.TRUTH_FIELDS),
        topics.REFERENCE: len(topics.REFERENCE_FIELDS),
        topics.ESTIMATE: len(topics.ESTIMATE_FIELDS),
    }
    (script,) = layout["userNodes"].values()
    output = script["sourceCode"].split('export const output = "', 1)[1].split('"', 1)[0]
    inputs = script["sourceCode"].split("export const inputs = [", 1)[1].split("]", 1)[0]
    assert {t.strip(' "') for t in inputs.split(",")} <= set(fields)
    paths = [p["value"] for panel in layout["configById"].values() for p in panel.get("paths", [])]
    assert len(paths) >= 8
    for path in paths:
        topic, field = path.split(".", 1)
        if topic == output:
            continue
        assert topic in fields, path
        index = int(field.removeprefix("position[").removesuffix("]"))
        assert 0 <= index < fields[topic], path
    assert topics.TRUTH_FIELDS[5] == "disturbance_m_s3" and topics.ESTIMATE_FIELDS[3] == "z4_m_s3"
    diagnostics = [p for p in layout["configById"] if p.startswith("DiagnosticSummary")]
    assert layout["configById"][diagnostics[0]]["topicToRender"] == topics.DIAGNOSTICS
