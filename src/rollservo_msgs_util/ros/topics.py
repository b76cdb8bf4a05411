"""Topic names, message types and QoS of the rig, in one place.

QoS choices (1 kHz loop on one host or a LAN):

* 1 kHz data topics (position, command, truth, reference, estimate) are *published*
  reliable, volatile, keep-last 1000. Reliable lets a recorder or monitor that asks for
  reliable get every sample (loss is provable from the tick counter / stamps); keep-last
  means a slow reader never blocks the 1 kHz writer (old samples are overwritten, not
  queued). ``ros2 topic echo`` (Jazzy) adapts its QoS to the publishers, so it matches.
* The control loop *subscribes* best effort, keep-last 20 (reliable in lockstep, where
  every sample is waited for anyway): in real time it must never stall on a
  retransmission, and 20 samples (the plant's command timeout) let a controller that was
  held up for up to that long still step its observer through every sample. Best effort readers
  match reliable writers.
* The setpoint subscription is reliable, volatile, depth 1: it matches ``ros2 topic pub``
  with its defaults (reliable; transient-local or volatile writers both match a volatile
  reader). Only the newest setpoint matters.
* /rollservo/run_info and /rollservo/plant_info are latched (reliable, transient-local,
  depth 1): a recorder, report or restarted controller that joins late still gets the
  configuration and the stamp origin in force.
* /diagnostics uses the ROS default (reliable, volatile, keep-last 10), like
  diagnostic_updater, so ``ros2 topic echo /diagnostics`` and rqt_robot_monitor match.
* /clock (lockstep only) is published reliable, volatile, keep-last 1000 (a recorder gets
  every one, as every sample); rclpy's time source subscribes best effort, depth 1.
"""

from __future__ import annotations

from diagnostic_msgs.msg import DiagnosticArray
from rclpy.clock import Clock, ClockType
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock as ClockMessage
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, String

NAMESPACE = "/rollservo"

POSITION = f"{NAMESPACE}/position"
"""sensor_msgs/JointState, 1 kHz: name ['cylinder', 'servo_valve'], position [measured
cylinder position y (m), valve command the plant applied over the period that ended at the
stamp (normalised, the spool's measurement)].

Every 1 kHz message of sample k is stamped t0 + k T on the ROS clock (`sample_stamp_ns`):
t0 is the wall time of tick 0 in real time (`PLANT_INFO`), 0 in lockstep (simulated time,
/clock), so the stamp names the sample exactly. header.frame_id is empty on every 1 kHz
topic but the valve command, where it carries the run's command token."""
COMMAND = f"{NAMESPACE}/valve_command"
"""sensor_msgs/JointState, 1 kHz: normalised valve spool command u in [-1, 1], name
['servo_valve']; header.stamp is the stamp of the position sample it answers;
header.frame_id = the run's command token (`rollservo_msgs_util.ros.lifeline`): the plant
applies only commands that carry it."""
TRUTH = f"{NAMESPACE}/analysis/plant_truth"
"""sensor_msgs/JointState, 1 kHz: TRUE plant signals for analysis only (never control);
named values (see `TRUTH_FIELDS`)."""
REFERENCE = f"{NAMESPACE}/reference"
"""sensor_msgs/JointState, 1 kHz: raw x_d and TD outputs (see `REFERENCE_FIELDS`)."""
ESTIMATE = f"{NAMESPACE}/eso_estimate"
"""sensor_msgs/JointState, 1 kHz: ESO estimates z1..z4 (see `ESTIMATE_FIELDS`);
not published by pid_ff (no observer)."""
SETPOINT = f"{NAMESPACE}/setpoint"
"""std_msgs/Float64, user driven: position setpoint in m, through the safety envelope
(`rollservo_controller.setpoint`), TD-smoothed; NaN releases it to the scenario reference."""
RUN_INFO = f"{NAMESPACE}/run_info"
"""std_msgs/String, latched: JSON run metadata published by the controller at start and on
every accepted live change (`rollservo_msgs_util.ros.run_info.run_info`): scenario, controller,
control period, settle time, duration, reference kind/step time/amplitude, known_model
(a1, a2, a3, b0), valid_from_stamp_ns. In an external run (``--controller external``) the
launcher's stand-in publishes it (`rollservo_msgs_util.rig.external.external_run_info`)."""
DIAGNOSTICS = "/diagnostics"
"""diagnostic_msgs/DiagnosticArray, 1 Hz of wall time (and on every fault transition);
header.stamp on the node's ROS clock (simulated time in lockstep)."""
PLANT_INFO = f"{NAMESPACE}/plant_info"
"""std_msgs/String, latched: JSON published by the plant before tick 0 of every run:
``stamp_origin_ns`` (t0, ns on the ROS clock: the stamp of sample 0) and
``control_period_s`` (T, s). The controller maps stamps to samples with it and repeats both
in run_info."""
CLOCK = "/clock"
"""rosgraph_msgs/Clock, lockstep only: simulated time t_k, published by the plant right
after sample k (every node runs with ``use_sim_time``)."""

POSITION_JOINT = "cylinder"
VALVE_JOINT = "servo_valve"
PACKET_JOINT = "servo_valve_predicted_{}"
"""Names of a valve command's packet entries: position[m] is the command the controller
predicts for the sample m periods after the one it answers (m = 1 .. H)."""


def command_names(horizon: int) -> tuple[str, ...]:
    """The names of a valve command with a packet of `horizon` predicted commands."""
    return (VALVE_JOINT, *(PACKET_JOINT.format(m) for m in range(1, horizon + 1)))


# "Named values" messages: JointState.name lists the quantities (unit in the name) and
# JointState.position holds their values in the same order.
TRUTH_FIELDS = (
    "true_position_m",
    "velocity_m_s",
    "acceleration_m_s2",
    "jerk_m_s3",
    "load_pressure_pa",
    "disturbance_m_s3",
    "applied_command",
    "command_age_periods",
)
REFERENCE_FIELDS = ("x_d_m", "r1_m", "r2_m_s", "r3_m_s2", "r4_m_s3")
ESTIMATE_FIELDS = ("z1_m", "z2_m_s", "z3_m_s2", "z4_m_s3")

TYPES = {
    POSITION: JointState,
    COMMAND: JointState,
    TRUTH: JointState,
    REFERENCE: JointState,
    ESTIMATE: JointState,
    SETPOINT: Float64,
    RUN_INFO: String,
    PLANT_INFO: String,
    DIAGNOSTICS: DiagnosticArray,
    CLOCK: ClockMessage,
}

DATA_PUB_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1000,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)
"""Writers of the 1 kHz topics."""
CONTROL_SUB_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=20,
    reliability=ReliabilityPolicy.BEST_EFFORT,
    durability=DurabilityPolicy.VOLATILE,
)
"""Control-loop readers (controller on position, plant on command)."""
SAMPLE_SUB_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1000,
    reliability=ReliabilityPolicy.BEST_EFFORT,
    durability=DurabilityPolicy.VOLATILE,
)
"""The real-time controller on position: best effort as `CONTROL_SUB_QOS`, but a second of
samples kept, so a controller that was stalled finds its whole backlog and catches up
through it (`rollservo_sim.loop.ControllerLoop.catch_up`) instead of resetting."""
LOCKSTEP_CONTROL_SUB_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=10,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)
"""Control-loop readers in lockstep: reliable, because each sample and each answer is
waited for (a best-effort sample dropped on a busy host, e.g. under a setpoint flood,
would stop the loop; reliable repairs it within a heartbeat)."""
LOCKSTEP_SAMPLE_SUB_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_ALL,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)
"""The lockstep controller on position: as `LOCKSTEP_CONTROL_SUB_QOS`, but every sample
kept: through a freeze fault the plant does not wait for answers and runs ahead, and a
depth of 10 lost 16 of a 100 ms freeze's samples before the catch-up (the plant's
acknowledgement pacing bounds how far ahead it gets)."""
RECORD_SUB_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=10000,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)
"""Analysis readers (tests' outside clients): reliable, 10 s deep, so a reader starved for
a while on a busy host still gets every sample."""
SETPOINT_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)
LATCHED_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)
LOCKSTEP_ACK_INTERVAL = 500
"""Lockstep: every this many samples a node waits until the reliable readers of its 1 kHz
topics (the recorder, a ``ros2 topic echo``) have acknowledged what it published, so no
writer history (keep-last 1000 >= this) ever overwrites a sample a reliable reader has not
got; simulated time then runs at the pace of the slowest reliable reader. (Readers
acknowledge when a heartbeat asks: ``config/dds/lockstep_fastdds.xml`` makes it 10 ms.)"""
UDP_ONLY_TRANSPORTS = "UDPv4?sockets_size=4194304"
"""``FASTDDS_BUILTIN_TRANSPORTS`` of a process that talks UDPv4 only (the recorder; every
process in lockstep and on two hosts): socket buffers of 4 MiB (this host's ``rmem_max``)
instead of the kernel's 208 KiB, which hold ~160 datagrams, 0.03 s of the rig. Measured:
a recorder stopped for 0.3 s dropped 1337 datagrams, for 1 s ~4840 and its bag lost up to
179 messages (3 of 4 trials); with 4 MiB none was dropped or lost (4 trials)."""
CLOCK_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1000,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)
DIAGNOSTICS_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=10,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)

PLANT_NODE = "rollservo_plant"
CONTROLLER_NODE = "rollservo_controller"


def wall_clock() -> Clock:
    """Steady clock for the nodes' housekeeping timers (diagnostics): they must run before
    and whatever /clock does (a lockstep rig is idle at simulated time 0 until it starts)."""
    return Clock(clock_type=ClockType.STEADY_TIME)


def sample_stamp_ns(origin_ns: int, k: int, period_ns: int) -> int:
    """header.stamp of sample k, ns: t0 + k T."""
    return origin_ns + k * period_ns


def sample_index(stamp_ns: int, origin_ns: int, period_ns: int) -> int | None:
    """The sample a stamp names, or None if it names none (before t0, or off the grid)."""
    k, rest = divmod(stamp_ns - origin_ns, period_ns)
    return k if k >= 0 and rest == 0 else None


def reaches_node(node, publisher, topic: str, node_name: str) -> bool:
    """True once `publisher` has matched every reader the graph shows on `topic` and
    `node_name` has one of them. A publisher matched to one reader may not yet reach the
    one it is meant for: the rig's recorder reads every topic too (``ros2 topic pub
    --once`` waits for one match)."""
    readers = node.get_subscriptions_info_by_topic(topic)
    return any(
        r.node_name == node_name for r in readers
    ) and publisher.get_subscription_count() >= len(readers)


def publisher(node, topic: str, qos: QoSProfile):
    """`node`'s publisher of `topic`, of its type in `TYPES`."""
    return node.create_publisher(TYPES[topic], topic, qos)


def subscription(node, topic: str, callback, qos: QoSProfile, *, raw: bool = False):
    """`node`'s subscription to `topic`, of its type in `TYPES` (`raw`: serialised bytes
    to `callback`)."""
    return node.create_subscription(TYPES[topic], topic, callback, qos, raw=raw)
