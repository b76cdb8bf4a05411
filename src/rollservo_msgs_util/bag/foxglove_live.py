"""Live view in Foxglove: a Foxglove WebSocket server (``foxglove-sdk``) that relays every
topic the recorder records, as it is received.

The recorder (`rollservo_msgs_util.bag.recorder`) already takes every message of the
domain as raw CDR; with a relay it also hands each one to the server unchanged — the same
bytes, on a channel with the same ``ros2msg`` schema the bag writer stores
(`rollservo_msgs_util.bag.msgdefs.message_definition`), logged at its receive time. No
message is deserialised or re-serialised, and no extra DDS reader joins the rig. The
server listens on localhost only. Foxglove: "Open connection" → "Foxglove WebSocket" →
``ws://localhost:<port>``; ``docs/foxglove_layout.json`` is a layout for the rig.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:  # foxglove itself is imported lazily, by FoxgloveRelay
    from foxglove import Channel

DEFAULT_PORT = 8765
"""Foxglove's default WebSocket port."""
SUBPROTOCOL = "foxglove.sdk.v1"
"""WebSocket subprotocol of the server (what a client asks for)."""


class FoxgloveRelay:
    """A Foxglove WebSocket server on ``127.0.0.1:port`` with one channel per topic.

    Parameters
    ----------
    port : int
        TCP port (0: any free one, see `port`).
    """

    def __init__(self, port: int = DEFAULT_PORT) -> None:
        import foxglove

        self._foxglove = foxglove
        self._server = foxglove.start_server(name="rollservo", host="127.0.0.1", port=port)
        self._channels: dict[str, Channel] = {}

    @property
    def port(self) -> int:
        """The port the server listens on."""
        return int(self._server.port)

    def add_topic(self, topic: str, type_name: str, definition: str) -> None:
        """Advertise `topic` (``pkg/msg/Name`` `type_name`, its ``ros2msg`` `definition`)."""
        schema = self._foxglove.Schema(
            name=type_name, encoding="ros2msg", data=definition.encode()
        )
        self._channels[topic] = self._foxglove.Channel(
            topic, schema=schema, message_encoding="cdr"
        )

    def log(self, topic: str, data: bytes, log_time_ns: int) -> None:
        """Relay one message's raw CDR bytes (a topic not added is ignored)."""
        channel = self._channels.get(topic)
        if channel is not None:
            channel.log(data, log_time=log_time_ns)

    def close(self) -> None:
        """Stop the server (clients are disconnected)."""
        self._server.stop()
