"""ROS shells of rollservo (the top layer), one subpackage per job, lowest first (a
subpackage imports only those below it, `tests/test_layering.py`):

* `ros`: the ROS plumbing every process shares: topics and QoS, message conversion,
  /diagnostics, ROS parameters, real-time threads, the launcher lifeline.
* `bag`: rosbag2 bags: writer, reader, recorder, replay, the Foxglove relay, the report of a
  bag (and the alignment of its topics, `bag.series`), the bag command line (`bag.cli`).
* `nodes`: the plant and controller node shells and their ``main`` (`nodes.node_main`).
* `rig`: the launcher (`rig.launcher`, `rig.rig`): its monitor node, the recorder process,
  the judgement of a run (`rig.health`). Starts the nodes as processes, imports none.

The package itself holds only the constants below (shared by the command lines).
"""

MAX_DOMAIN_ID = 232
"""Highest ROS_DOMAIN_ID Fast DDS's default port mapping allows (7400 + 250 d + ...)."""
EXECUTORS = ("events", "single")
DEFAULT_EXECUTOR = "events"
"""EventsExecutor: measured lower loop latency, jitter and CPU than SingleThreadedExecutor on
this rig (see docs/guide/rig.md "Executor choice", the figures in docs/benchmarks.md, and
bench/rig_timing.py). Its ``spin()`` busy-loops at 100 % CPU in the rclpy 7.1.x wheel used
here and does not return on shutdown, so the nodes drive it with ``spin_once(timeout)`` in
`rollservo_msgs_util.nodes.node_main.spin_until_stopped`, which idles at < 1 % CPU."""
