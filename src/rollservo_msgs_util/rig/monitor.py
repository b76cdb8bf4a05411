"""The launcher's own rclpy node (`RigMonitor`): /diagnostics of the rig nodes,
the ROS graph (another rig on the domain?) and their parameters.
"""

from __future__ import annotations

import threading
from typing import Any

from rollservo_msgs_util.rig.external import STAND_IN_NODE
from rollservo_msgs_util.ros import topics


LAUNCHER_NODE = "rollservo_rig_launcher"
RIG_NODE_NAMES = (topics.PLANT_NODE, topics.CONTROLLER_NODE, STAND_IN_NODE, LAUNCHER_NODE)
"""Nodes that belong to a rig: one of each per domain (the stand-in replaces the controller
in an external run, `rollservo_msgs_util.rig.stand_in`)."""


class RigMonitor:
    """In-process rclpy node of the launcher: /diagnostics, the ROS graph, parameters.

    It reads no 1 kHz topic (the recorder does; the metrics come from the bag), so its
    memory and CPU do not grow with the run. It keeps the newest /diagnostics status of
    each node and the final one a node publishes when it shuts down.
    """

    def __init__(self, domain_id: int) -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.node import Node
        from rclpy.signals import SignalHandlerOptions

        self.context = Context()
        rclpy.init(
            context=self.context,
            domain_id=domain_id,
            signal_handler_options=SignalHandlerOptions.NO,
        )
        self.node = Node(LAUNCHER_NODE, context=self.context)
        self.diagnostics: dict[str, Any] = {}
        self.final: dict[str, dict[str, str]] = {}
        self.sub_diag = topics.subscription(
            self.node, topics.DIAGNOSTICS, self._on_diag, topics.DIAGNOSTICS_QOS
        )
        from rcl_interfaces.srv import SetParameters

        self._param_clients = {
            n: self.node.create_client(SetParameters, f"/{n}/set_parameters")
            for n in (topics.PLANT_NODE, topics.CONTROLLER_NODE)
        }
        self._stop = threading.Event()
        from rclpy.executors import SingleThreadedExecutor

        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._thread = threading.Thread(target=self._spin, name="rig-monitor", daemon=True)
        self._thread.start()

    def _on_diag(self, msg) -> None:
        from rollservo_msgs_util.ros.diagnostics import status_values

        for st in msg.status:
            values = status_values(st)
            self.diagnostics[st.hardware_id] = (st.level, st.message, values)
            if values.get("final") == "true":
                self.final[st.hardware_id] = values

    def forget(self) -> None:
        """Drop what the nodes reported so far (a new case of a session begins)."""
        self.diagnostics.clear()
        self.final.clear()

    def values(self, node_name: str) -> dict[str, str]:
        """Newest /diagnostics values of a node ({} if none yet)."""
        entry = self.diagnostics.get(node_name)
        return entry[2] if entry is not None else {}

    def _spin(self) -> None:
        while not self._stop.is_set() and self.context.ok():
            self.executor.spin_once(timeout_sec=0.05)

    def rig_nodes(self) -> dict[str, int]:
        """How many nodes of each rig name are in the graph (this launcher counts too)."""
        names = [n for n, _ in self.node.get_node_names_and_namespaces()]
        return {n: names.count(n) for n in RIG_NODE_NAMES if n in names}

    def endpoints(self, topic: str, *, publishers: bool) -> list[tuple[str, str]]:
        """(node name, reliability: ``reliable`` or ``best_effort``) of every publisher
        (or subscription) the graph shows on `topic`."""
        info = (
            self.node.get_publishers_info_by_topic(topic)
            if publishers
            else self.node.get_subscriptions_info_by_topic(topic)
        )
        return [(i.node_name, i.qos_profile.reliability.name.lower()) for i in info]

    def set_parameters(
        self, node_name: str, values: dict[str, Any], timeout_s: float = 2.0
    ) -> list[tuple[bool, str]]:
        """SetParameters service call; [(successful, reason)] per value."""
        from rcl_interfaces.srv import SetParameters
        from rclpy.parameter import Parameter

        client = self._param_clients[node_name]
        if not client.wait_for_service(timeout_sec=timeout_s):
            return [(False, "service not available")] * len(values)
        req = SetParameters.Request()
        req.parameters = [Parameter(k, value=v).to_parameter_msg() for k, v in values.items()]
        done = threading.Event()
        future = client.call_async(req)
        future.add_done_callback(lambda _f: done.set())
        if not done.wait(timeout_s):
            return [(False, "timeout")] * len(values)
        return [(r.successful, r.reason) for r in future.result().results]

    def close(self) -> None:
        import rclpy

        self._stop.set()
        self._thread.join(2.0)
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)
