"""Rig timing with both nodes running (and the recorder): plant wake-up periods and the
position -> command round trip, measured in the plant process (``timing_dump``).

    python bench/rig_timing.py                  # 30 s, EventsExecutor, SCHED_FIFO 20,
                                                # recorder and one echo-like reader beside
    python bench/rig_timing.py --duration 5 --executor single --rt-priority 0 --echo 0
    python bench/rig_timing.py --foxglove       # and a Foxglove live-view client on
                                                # every channel (run_rig.py --foxglove)

Targets: >= 99.9 % of periods within 1 ms +/- 0.2 ms, round trip p99 <= 500 us (the bare
rclpy ping-pong between two processes here: p99 364 us).
"""

from __future__ import annotations

import argparse
import json
import random
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from rollservo_msgs_util import DEFAULT_EXECUTOR, EXECUTORS
from rollservo_msgs_util.ros import topics
from rollservo_msgs_util.bag.foxglove_live import SUBPROTOCOL
from rollservo_msgs_util.rig.rig import Rig

import _page


def foxglove_client(url: str, stop: threading.Event, counts: dict[str, int]) -> None:
    """Subscribe to every advertised channel and count the message frames received."""
    from websockets.sync.client import connect

    with connect(url, subprotocols=[SUBPROTOCOL], open_timeout=10) as ws:
        subscribed: set[int] = set()
        while not stop.is_set():
            try:
                message = ws.recv(timeout=0.5)
            except TimeoutError:
                continue
            if isinstance(message, bytes):
                counts["messages"] += 1
                continue
            op = json.loads(message)
            if op.get("op") == "advertise":
                new = [c["id"] for c in op["channels"] if c["id"] not in subscribed]
                ws.send(
                    json.dumps(
                        {
                            "op": "subscribe",
                            "subscriptions": [{"id": cid, "channelId": cid} for cid in new],
                        }
                    )
                )
                subscribed.update(new)
        counts["channels"] = len(subscribed)


def render(args, f: dict, steal: float | None) -> str:
    """The figures printed above as the page's section (`_page`); `f` holds them."""
    client = (
        f"; a Foxglove live-view client on every channel: {f['client']['channels']} "
        f"channels, {f['client']['rate']:.0f} msg/s"
        if args.foxglove
        else ""
    )
    return "\n\n".join(
        [
            _page.header(steal),
            f"{args.duration:g} s, executor {args.executor}, rt priority {args.rt_priority}, "
            f"controller `{args.controller}`, recorder on, {args.echo} echo-like reader(s) of "
            f"`{topics.POSITION}`{client}. Targets: ≥ 99.9 % of periods within 1 ms ± 0.2 ms, "
            f"round trip p99 ≤ 500 µs (the bare rclpy ping-pong between two processes here: "
            f"p99 364 µs). A stale command: the answer to sample k − 2 not back by tick k.",
            _page.table(
                [
                    "periods within 1 ms ± 0.2 ms",
                    "round trip p50 / p99 / max",
                    "in the controller p50 / p99",
                    "stale commands",
                    "late ticks",
                    "plant period p50 / p99 / max",
                ],
                [
                    [
                        f"{f['band']:.3f} % of {f['periods']}",
                        f"{f['rtt'][0]:.0f} / {f['rtt'][1]:.0f} / {f['rtt'][2]:.0f} µs",
                        f"{f['ctrl'][0]} / {f['ctrl'][1]} µs",
                        f"{f['stale']} ({100.0 * f['stale'] / max(f['ticks'], 1):.2f} %)",
                        f"{f['late']} of {f['ticks']}",
                        f"{f['period'][0]:.1f} / {f['period'][1]:.1f} / {f['period'][2]:.1f} µs",
                    ]
                ],
            ),
            f"Published {f['counts']}; exit codes {f['codes']}.",
        ]
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=30.0, help="simulated seconds")
    p.add_argument("--scenario", default="no_load_sine")
    p.add_argument("--controller", default="ntsmc_adrc")
    p.add_argument("--executor", choices=EXECUTORS, default=DEFAULT_EXECUTOR)
    p.add_argument("--rt-priority", type=int, default=20)
    p.add_argument("--domain-id", type=int, default=None)
    p.add_argument(
        "--echo",
        type=int,
        default=1,
        metavar="N",
        help="outside readers like `ros2 topic echo` of the position topic "
        "(bench/echo_like.py) beside the rig",
    )
    p.add_argument(
        "--foxglove",
        action="store_true",
        help="run the Foxglove live view and keep a client subscribed to every "
        "channel during the run",
    )
    _page.add_flag(p)
    args = p.parse_args(argv)
    steal0 = _page.steal_s()
    domain = args.domain_id if args.domain_id is not None else random.randint(1, 101)
    ctrl: dict[str, str] = {}
    with tempfile.TemporaryDirectory() as tmp:
        dump = Path(tmp) / "timing.npz"
        echo = [
            sys.executable,
            str(Path(__file__).with_name("echo_like.py")),
            "--domain-id",
            str(domain),
            "--duration",
            str(args.duration + 30.0),
        ]
        rig = Rig(
            args.scenario,
            args.controller,
            domain,
            executor=args.executor,
            rt_priority=args.rt_priority,
            log_dir=tmp,
            plant_params={"timing_dump": str(dump)},
            extra_commands=[echo] * args.echo,
            foxglove_port=0 if args.foxglove else None,
        )
        stop = threading.Event()
        client = {"messages": 0, "channels": 0}
        try:
            rig.start()
            rig.wait_ready()
            if args.foxglove:
                thread = threading.Thread(
                    target=foxglove_client,
                    args=(rig.recorder.foxglove_url, stop, client),
                    daemon=True,
                )
                thread.start()
                started = time.monotonic()
            rig.run_for(args.duration)
            if args.foxglove:
                stop.set()
                thread.join(5.0)
                client["rate"] = client["messages"] / (time.monotonic() - started)
            entry = rig.monitor.diagnostics.get(topics.CONTROLLER_NODE)
            ctrl = entry[2] if entry else {}  # its last 1 s window while running
        finally:
            codes = rig.stop()
            counts = rig.published_counts()
            rig.close()
        d = np.load(dump)
        periods = d["periods_ns"] * 1e-3
        rtt = d["round_trip_ns"] * 1e-3
        ticks, late, stale = int(d["ticks"]), int(d["late_ticks"]), int(d["stale_commands"])
    band = float(np.mean(np.abs(periods - 1000.0) <= 200.0)) * 100.0
    print(
        f"rig timing: {args.duration:g} s, executor {args.executor}, "
        f"rt priority {args.rt_priority}, controller {args.controller}, recorder on, "
        f"{args.echo} echo-like reader(s) of {topics.POSITION}"
        + (", a Foxglove live-view client on every channel" if args.foxglove else "")
    )
    if args.foxglove:
        print(
            f"foxglove client: {client['channels']} channels, {client['messages']} "
            f"messages, {client['rate']:.0f} msg/s"
        )
    print(
        f"plant period   p50 {np.percentile(periods, 50):8.1f} us  p99 "
        f"{np.percentile(periods, 99):8.1f} us  max {periods.max():8.1f} us"
    )
    print(f"within 1 ms +/- 0.2 ms: {band:.3f} % of {len(periods)} periods (target >= 99.9 %)")
    print(
        f"late ticks {late} of {ticks}; stale commands (the answer to sample k - 2 not "
        f"back by tick k) {stale} ({100.0 * stale / max(ticks, 1):.2f} %)"
    )
    print(
        f"position -> command round trip p50 {np.percentile(rtt, 50):7.1f} us  p99 "
        f"{np.percentile(rtt, 99):7.1f} us  max {rtt.max():7.1f} us (target p99 <= 500 us; "
        f"the bare rclpy ping-pong here: 364 us)"
    )
    print(
        f"  of which in the controller, sample received -> command published (its last "
        f"1 s window): p50 {ctrl.get('sample_to_command_us_p50', 'n/a')} us, p99 "
        f"{ctrl.get('sample_to_command_us_p99', 'n/a')} us"
    )
    print(f"published {counts}; exit codes {codes}")
    if args.write_docs is not None:
        figures = {
            "client": client,
            "band": band,
            "periods": len(periods),
            "ticks": ticks,
            "late": late,
            "stale": stale,
            "counts": counts,
            "codes": codes,
            "rtt": [np.percentile(rtt, 50), np.percentile(rtt, 99), rtt.max()],
            "ctrl": [
                ctrl.get("sample_to_command_us_p50", "n/a"),
                ctrl.get("sample_to_command_us_p99", "n/a"),
            ],
            "period": [np.percentile(periods, 50), np.percentile(periods, 99), periods.max()],
        }
        _page.write_section(
            _page.section_name(__file__, args.write_docs),
            render(args, figures, _page.steal_since(steal0)),
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
