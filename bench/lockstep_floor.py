"""The transport's floor for lockstep: bare rclpy processes with the rig's message pattern.

    python bench/lockstep_floor.py                 # every pattern, UDPv4 and shared memory
    python bench/lockstep_floor.py --steps 20000 --write-docs

No rollservo code runs in the loop: a "plant" process publishes its sample (serialised
``sensor_msgs/JointState`` bytes, as the rig's nodes publish them) and waits for the answer,
a "controller" process answers every sample, and a "recorder" process takes every message
of every topic (raw, as the rig's recorder does). The patterns:

* ``pingpong``: one sample and one answer per step, two processes (the bare round trip);
* ``rig``: the lockstep rig's messages per step, three processes — position, truth and
  /clock from the plant, command, reference and estimate from the controller, all six
  taken by the recorder;
* ``rig+mcap``: the same, and the recorder writes every message to an MCAP file with the
  ``mcap`` library (zstd chunks of 1 MiB, as the rig's bags): the least a recorder does.

Every topic reliable, keep-last 1000, EventsExecutor, the lockstep Fast DDS profile
(``config/dds/lockstep_fastdds.xml``). Simulated time is 1 ms per step, so the step rate
in kHz is the × real time a lockstep rig could reach with that pattern on this machine.
Each process's CPU time is its own, over its loop (first to last message). Nothing else
should run beside it (a wall-clock figure).
"""

from __future__ import annotations

import argparse
import os
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import _page

ROOT = Path(__file__).resolve().parents[1]
PROFILE = ROOT / "config" / "dds" / "lockstep_fastdds.xml"
TRANSPORTS = {"UDPv4": "UDPv4?sockets_size=4194304", "shared memory + UDPv4": "DEFAULT"}
RIG_PLANT = {"position": 2, "truth": 7, "clock": 0}
RIG_CONTROLLER = {"command": 1, "reference": 5, "estimate": 4}
PLANT_TOPICS = {"pingpong": {"position": 2}, "rig": RIG_PLANT, "rig+mcap": RIG_PLANT}
CONTROLLER_TOPICS = {"pingpong": {"command": 1}, "rig": RIG_CONTROLLER, "rig+mcap": RIG_CONTROLLER}
"""Topic -> number of JointState positions (0: a rosgraph_msgs/Clock)."""


def _joint_state(values: int) -> bytes:
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import JointState

    return serialize_message(
        JointState(name=[f"j{i}" for i in range(values)], position=[0.0] * values)
    )


def _role(role: str, pattern: str, steps: int, out: str | None) -> None:
    """Run one process of the pattern; print ``ready`` once its endpoints exist, and at
    its end its CPU time over the loop (the plant: and the loop's wall time)."""
    import rclpy
    from rclpy.experimental import EventsExecutor
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState

    qos = QoSProfile(
        depth=1000, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE
    )
    rclpy.init()
    node = rclpy.create_node(f"floor_{role}")
    executor = EventsExecutor()
    executor.add_node(node)
    plant_topics = list(PLANT_TOPICS[pattern].items())
    ctrl_topics = list(CONTROLLER_TOPICS[pattern].items())
    templates = {v: _joint_state(v) for _, v in plant_topics + ctrl_topics if v}
    clock = Clock()

    def msg_type(values):
        return Clock if values == 0 else JointState

    def publishers(topics):
        return [(node.create_publisher(msg_type(v), f"/floor/{t}", qos), v) for t, v in topics]

    def publish_all(pubs, k):
        for pub, values in pubs:
            if values == 0:
                clock.clock.sec, clock.clock.nanosec = divmod(k * 1_000_000, 1_000_000_000)
                pub.publish(clock)
            else:  # the stamp changes per step, as in the rig's pre-serialised messages
                data = bytearray(templates[values])
                struct.pack_into("<i", data, 4, k)
                pub.publish(bytes(data))

    def step_of(data) -> int:
        return struct.unpack_from("<i", data, 4)[0]

    if role == "recorder":
        count, cpu0 = [0], [0.0]
        writer = stream = None
        if out is not None:
            from mcap.writer import CompressionType, Writer

            stream = open(out, "wb")  # noqa: SIM115 - closed below
            writer = Writer(stream, chunk_size=1024 * 1024, compression=CompressionType.ZSTD)
            writer.start(profile="ros2", library="lockstep_floor")
        for topic, values in plant_topics + ctrl_topics:
            channel = None
            if writer is not None:
                name = "rosgraph_msgs/msg/Clock" if values == 0 else "sensor_msgs/msg/JointState"
                schema = writer.register_schema(name=name, encoding="ros2msg", data=b"")
                channel = writer.register_channel(f"/floor/{topic}", "cdr", schema)

            def take(data, channel=channel):
                if count[0] == 0:
                    cpu0[0] = time.process_time()
                count[0] += 1
                if writer is not None:
                    now = time.time_ns()
                    writer.add_message(channel, log_time=now, data=data, publish_time=now)

            node.create_subscription(msg_type(values), f"/floor/{topic}", take, qos, raw=True)
        print("ready", flush=True)
        expected = steps * (len(plant_topics) + len(ctrl_topics))
        deadline = time.monotonic() + 600
        while count[0] < expected and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.1)
        cpu_s = time.process_time() - cpu0[0]
        if writer is not None and stream is not None:
            writer.finish()
            stream.close()
        print(f"cpu {cpu_s:.6f} recorded {count[0]} of {expected}", flush=True)
    elif role == "controller":
        pubs = publishers(ctrl_topics)
        answered, cpu0 = [0], [0.0]

        def answer(data):
            if answered[0] == 0:
                cpu0[0] = time.process_time()
            answered[0] += 1
            publish_all(pubs, step_of(data))

        node.create_subscription(JointState, "/floor/position", answer, qos, raw=True)
        print("ready", flush=True)
        while answered[0] < steps:
            executor.spin_once(timeout_sec=0.1)
        print(f"cpu {time.process_time() - cpu0[0]:.6f}", flush=True)
        time.sleep(0.5)  # the last answers reach their readers
    else:  # the plant
        pubs = publishers(plant_topics)
        got = [-1]
        node.create_subscription(
            JointState, "/floor/command", lambda d: got.__setitem__(0, step_of(d)), qos, raw=True
        )
        readers = 1 if pattern == "pingpong" else 2
        while (
            pubs[0][0].get_subscription_count() < readers
            or node.count_publishers("/floor/command") < 1
        ):
            executor.spin_once(timeout_sec=0.05)
        time.sleep(1.0)  # the other endpoints match too
        t0, cpu0 = time.monotonic(), time.process_time()
        for k in range(steps):
            publish_all(pubs, k)
            while got[0] < k:
                executor.spin_once(timeout_sec=1.0)
        wall = time.monotonic() - t0
        print(f"cpu {time.process_time() - cpu0:.6f} wall {wall:.6f}", flush=True)
        time.sleep(0.5)
    executor.shutdown()
    node.destroy_node()
    rclpy.try_shutdown()


def measure(pattern: str, transports: str, steps: int, domain: int) -> dict:
    """Run one pattern: × real time, wall and CPU µs per step (each process's own)."""
    env = {
        **os.environ,
        "ROS_DOMAIN_ID": str(domain),
        "FASTRTPS_DEFAULT_PROFILES_FILE": str(PROFILE),
        "FASTDDS_BUILTIN_TRANSPORTS": transports,
    }
    roles = ["controller"] if pattern == "pingpong" else ["recorder", "controller"]
    procs: dict[str, subprocess.Popen] = {}
    with tempfile.TemporaryDirectory() as tmp:
        base = [sys.executable, __file__, "--pattern", pattern, "--steps", str(steps)]
        mcap = ["--mcap", str(Path(tmp) / "floor.mcap")] if pattern == "rig+mcap" else []
        try:
            for role in roles:
                argv = [*base, "--role", role, *(mcap if role == "recorder" else [])]
                procs[role] = subprocess.Popen(argv, env=env, stdout=subprocess.PIPE, text=True)
                assert procs[role].stdout.readline().strip() == "ready"
            procs["plant"] = subprocess.Popen(
                [*base, "--role", "plant"], env=env, stdout=subprocess.PIPE, text=True
            )
            lines = {r: p.communicate(timeout=900)[0].split() for r, p in procs.items()}
        finally:
            for p in procs.values():
                p.kill()
                p.wait()
    wall = float(lines["plant"][3])
    return {
        "speed": steps * 1e-3 / wall,
        "step_us": wall / steps * 1e6,
        "cpu_us": {r: float(words[1]) / steps * 1e6 for r, words in lines.items()},
        "recorded": " ".join(lines.get("recorder", [])[2:]),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=10000)
    p.add_argument("--domain-id", type=int, default=78)
    p.add_argument("--role", choices=("plant", "controller", "recorder"), help=argparse.SUPPRESS)
    p.add_argument("--pattern", choices=tuple(PLANT_TOPICS), help=argparse.SUPPRESS)
    p.add_argument("--mcap", help=argparse.SUPPRESS)
    _page.add_flag(p)
    args = p.parse_args(argv)
    if args.role:
        _role(args.role, args.pattern, args.steps, args.mcap)
        return 0
    steal0 = _page.steal_s()
    rows = []
    for name, transports in TRANSPORTS.items():
        for pattern in PLANT_TOPICS:
            r = measure(pattern, transports, args.steps, args.domain_id)
            cpu = ", ".join(f"{role} {us:.0f}" for role, us in r["cpu_us"].items())
            total = sum(r["cpu_us"].values())
            print(
                f"{pattern:9} {name:22} {r['speed']:5.2f}x real time {r['step_us']:5.0f} us/step"
                f"  CPU us/step: {cpu} (total {total:.0f})  {r['recorded']}"
            )
            rows.append(
                [
                    f"`{pattern}`",
                    name,
                    f"{r['speed']:.2f}×",
                    f"{r['step_us']:.0f}",
                    cpu,
                    f"{total:.0f}",
                ]
            )
    if args.write_docs is not None:
        body = "\n\n".join(
            [
                _page.header(_page.steal_since(steal0)),
                f"{args.steps} steps per run; bare rclpy processes, no rollservo code in the "
                "loop (`pingpong`: one sample and one answer; `rig`: plant, controller and "
                "recorder with the rig's six topics per step; `rig+mcap`: and the recorder "
                "writes them with the `mcap` library).",
                _page.table(
                    [
                        "pattern",
                        "transports",
                        "× real time",
                        "wall µs per step",
                        "CPU µs per step, by process",
                        "CPU µs per step, total",
                    ],
                    rows,
                ),
            ]
        )
        _page.write_section(_page.section_name(__file__, args.write_docs), body)
    return 0


if __name__ == "__main__":
    sys.exit(main())
