"""Measure the bag recorder and replay on this machine.

Record: a publisher process sends K JointState topics at R Hz each for D s (reliable,
depth 1000, after the recorder matched); the CLI recorder records them. Reports per-topic
sent vs recorded (loss), the recorder's CPU use during the run (utime+stime from
/proc, % of one core) and bag size.

Replay: the recorded bag is replayed (``--wait-for-subscribers``) into a raw subscriber;
reports the received rate from rmw receive timestamps and whether all bytes are identical.

Usage: ``python bench/bag_bench.py [--topics K] [--rate R] [--duration D] [--domain-id N]``
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import _page

PUBLISHER = r"""
import json, sys, time
import rclpy
from rclpy.duration import Duration
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
domain, k = int(sys.argv[1]), int(sys.argv[2])
rate, duration = float(sys.argv[3]), float(sys.argv[4])
rclpy.init(domain_id=domain)
node = rclpy.create_node("bag_bench_publisher")
qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
pubs = [node.create_publisher(JointState, f"/bench_{j}", qos) for j in range(k)]
while any(p.get_subscription_count() == 0 for p in pubs):
    time.sleep(0.002)
msg = JointState(name=["a", "b"], position=[0.0, 0.0], velocity=[0.0, 0.0], effort=[0.0, 0.0])
print(json.dumps({"start": True}), flush=True)
n = int(rate * duration)
t0 = time.monotonic()
for i in range(n):
    due = t0 + i / rate
    while (now := time.monotonic()) < due:
        time.sleep(min(due - now, 0.0005))
    msg.header.stamp = node.get_clock().now().to_msg()
    msg.position[0] = float(i)
    for p in pubs:
        p.publish(msg)
elapsed = time.monotonic() - t0
print(json.dumps({"loop_done": True}), flush=True)
acked = all(p.wait_for_all_acked(Duration(seconds=10)) for p in pubs)
print(json.dumps({"sent_per_topic": n, "elapsed_s": elapsed, "acked": acked}), flush=True)
"""


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def bench_record(
    tmp: Path, domain: int, k: int, rate: float, duration: float, figures: dict | None = None
) -> Path:
    bag = tmp / "bench_bag"
    rec = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "rollservo_msgs_util",
            "record",
            "-o",
            str(bag),
            "--domain-id",
            str(domain),
            "--summary-json",
            str(tmp / "s.json"),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    assert rec.stdout.readline().startswith("READY")
    script = tmp / "pub.py"
    script.write_text(PUBLISHER)
    pub = subprocess.Popen(
        [sys.executable, str(script), str(domain), str(k), str(rate), str(duration)],
        stdout=subprocess.PIPE,
        text=True,
    )
    pub.stdout.readline()
    cpu0, wall0 = cpu_seconds(rec.pid), time.monotonic()
    pub.stdout.readline()
    cpu1, wall1 = cpu_seconds(rec.pid), time.monotonic()
    report = json.loads(pub.stdout.readline())
    pub.wait()
    rec.send_signal(signal.SIGINT)
    rec.communicate(timeout=30)
    summary = json.loads((tmp / "s.json").read_text())
    sent = report["sent_per_topic"]
    bag_kib = sum(os.path.getsize(path) for path in summary["mcap"]) / 1024  # every split
    print(
        f"record: {k} topics x {rate:g} Hz x {duration:g} s (publisher loop "
        f"{report['elapsed_s']:.2f} s, acked={report['acked']})"
    )
    for j in range(k):
        got = summary["topics"][f"/bench_{j}"]["message_count"]
        print(f"  /bench_{j}: sent {sent}, recorded {got}, lost {sent - got}")
    print(
        f"  recorder CPU {100 * (cpu1 - cpu0) / (wall1 - wall0):.0f} % of one core "
        f"while publishing ({wall1 - wall0:.2f} s); "
        f"bag {bag_kib:.0f} KiB"
    )
    if figures is not None:
        figures.update(
            topics=k,
            rate=rate,
            duration=duration,
            elapsed_s=report["elapsed_s"],
            acked=report["acked"],
            sent=sent,
            wall_s=wall1 - wall0,
            cpu_pct=100 * (cpu1 - cpu0) / (wall1 - wall0),
            bag_kib=bag_kib,
            recorded=[summary["topics"][f"/bench_{j}"]["message_count"] for j in range(k)],
        )
    return bag


def bench_replay(bag: Path, domain: int, rate: float, figures: dict | None = None) -> None:
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState

    from rollservo_msgs_util.bag import BagReader

    expected = [m.data for m in BagReader(bag).messages(["/bench_0"])]
    context = Context()
    rclpy.init(context=context, domain_id=domain)
    node = rclpy.create_node("bag_bench_subscriber", context=context)
    got: list[tuple[bytes, int]] = []
    node.create_subscription(
        JointState,
        "/bench_0",
        lambda d, info: got.append((d, info["received_timestamp"])),
        QoSProfile(depth=5000, reliability=ReliabilityPolicy.RELIABLE),
        raw=True,
    )
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    done = threading.Event()
    thread = threading.Thread(
        target=lambda: [executor.spin_once(timeout_sec=0.05) for _ in iter(done.is_set, True)],
        daemon=True,
    )
    thread.start()
    subprocess.run(
        [
            sys.executable,
            "-m",
            "rollservo_msgs_util",
            "replay",
            str(bag),
            "--topics",
            "/bench_0",
            "--rate",
            str(rate),
            "--wait-for-subscribers",
            "--domain-id",
            str(domain),
        ],
        check=True,
        capture_output=True,
        timeout=120,
    )
    end = time.monotonic() + 10
    while len(got) < len(expected) and time.monotonic() < end:
        time.sleep(0.01)
    done.set()
    thread.join()
    recorded = [m.log_time_ns for m in BagReader(bag).messages(["/bench_0"])]
    bag_hz = (len(recorded) - 1) / ((recorded[-1] - recorded[0]) / 1e9)
    hz = (len(got) - 1) / ((got[-1][1] - got[0][1]) / 1e9)
    print(
        f"replay --rate {rate:g}: received {len(got)}/{len(expected)}, bytes identical "
        f"{[d for d, _ in got] == expected}, {hz:.1f} Hz (bag {bag_hz:.1f} Hz x {rate:g} = "
        f"{bag_hz * rate:.1f} Hz)"
    )
    if figures is not None:
        figures.setdefault("replay", []).append(
            dict(
                rate=rate,
                received=len(got),
                expected=len(expected),
                hz=hz,
                bag_hz=bag_hz,
                identical=[d for d, _ in got] == expected,
            )
        )
    node.destroy_node()
    context.try_shutdown()


def render(f: dict, steal: float | None) -> str:
    """The figures printed above as the page's section (`_page`)."""
    k, sent = f["topics"], f["sent"]
    rows = [[f"`/bench_{j}`", sent, got, sent - got] for j, got in enumerate(f["recorded"])]
    rows.append([f"all {k}", k * sent, sum(f["recorded"]), k * sent - sum(f["recorded"])])
    per_topic = f["bag_kib"] / (k * f["duration"])
    return "\n\n".join(
        [
            _page.header(steal),
            f"Record: {k} JointState topics × {f['rate']:g} Hz × {f['duration']:g} s (reliable, "
            f"depth 1000) from one publisher process, recorded by the CLI recorder. Replay: the "
            f"bag's `/bench_0` replayed (`--wait-for-subscribers`) into a raw subscriber; the "
            f"rate from rmw receive timestamps.",
            _page.table(["topic", "sent", "recorded", "lost"], rows),
            _page.table(
                ["recorder CPU while publishing", "bag (zstd)", "publisher loop"],
                [
                    [
                        f"{f['cpu_pct']:.0f} % of one core ({f['wall_s']:.2f} s)",
                        f"{f['bag_kib']:.0f} KiB ({per_topic:.1f} KiB/s per topic)",
                        f"{f['elapsed_s']:.2f} s, acked {f['acked']}",
                    ]
                ],
            ),
            _page.table(
                ["replay", "received", "bytes identical", "rate"],
                [
                    [
                        f"`--rate {r['rate']:g}`",
                        f"{r['received']}/{r['expected']}",
                        "yes" if r["identical"] else "**no**",
                        f"{r['hz']:.1f} Hz (bag {r['bag_hz']:.1f} Hz × {r['rate']:g} = "
                        f"{r['bag_hz'] * r['rate']:.1f} Hz)",
                    ]
                    for r in f["replay"]
                ],
            ),
        ]
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--topics", type=int, default=4)
    parser.add_argument("--rate", type=float, default=1000.0)
    parser.add_argument("--duration", type=float, default=10.0)
    parser.add_argument("--domain-id", type=int, default=201)
    _page.add_flag(parser)
    args = parser.parse_args()
    steal0 = _page.steal_s()
    figures: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        bag = bench_record(
            Path(tmp), args.domain_id, args.topics, args.rate, args.duration, figures
        )
        for rate in (1.0, 2.0):
            bench_replay(bag, args.domain_id, rate, figures)
    if args.write_docs is not None:
        _page.write_section(
            _page.section_name(__file__, args.write_docs),
            render(figures, _page.steal_since(steal0)),
        )


if __name__ == "__main__":
    main()
