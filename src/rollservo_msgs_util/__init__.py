"""ROS shells of rollservo (the top layer): node shells (`nodes`), topics, nodes' main,
launcher (`rig`), bags, reports."""

MAX_DOMAIN_ID = 232
"""Highest ROS_DOMAIN_ID Fast DDS's default port mapping allows (7400 + 250 d + ...)."""
EXECUTORS = ("events", "single")
DEFAULT_EXECUTOR = "events"
"""EventsExecutor: measured lower loop latency, jitter and CPU than SingleThreadedExecutor on
this rig (see docs/guide/rig.md "Executor choice", the figures in docs/benchmarks.md, and
bench/rig_timing.py). Its ``spin()`` busy-loops at 100 % CPU in the rclpy 7.1.x wheel used
here and does not return on shutdown, so the nodes drive it with ``spin_once(timeout)`` in
`rollservo_msgs_util.node_main.spin_until_stopped`, which idles at < 1 % CPU."""
