"""`automerge_fault_relay`: a bad wireless link between agents and server, on purpose.

Forwards the agents' descriptors and geometry answers to the server, and the
server's geometry requests back, dropping, duplicating and reordering messages
with seeded probabilities. For testing a deployment's loss handling end to end
(the agents re-send what the server does not acknowledge; the server re-asks
for geometry it did not get):

    automerge_fault_relay --ros-args -p drop_prob:=0.2 -p duplicate_prob:=0.1 -p reorder_window:=8
    automerge_agent --ros-args -r __ns:=/robot1 \\
        -r /automerge/descriptors:=/lossy/descriptors -r /automerge/geometry:=/lossy/geometry \\
        -r /automerge/geometry_requests:=/lossy/geometry_requests

Channels (agent side -> server side): /lossy/descriptors -> /automerge/descriptors,
/lossy/geometry -> /automerge/geometry, and /automerge/geometry_requests ->
/lossy/geometry_requests. Counters per channel on ~/diagnostics (DiagnosticArray).
"""

from __future__ import annotations

import functools
import sys
import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.node import Node

from automerge_core.errors import ConfigError
from automerge_msgs.msg import KeyframeGeometry, KeyframeGeometryRequest, SubmapDescriptor
from automerge_ros import qos
from automerge_ros.params import reject_unknown_parameters
from automerge_ros.runtime import run_node

_CHANNELS = (  # name, type, agent-side topic, server-side topic, upstream (agent -> server), QoS
    ("descriptors", SubmapDescriptor, "/lossy/descriptors", "/automerge/descriptors", True, qos.DESCRIPTORS),
    ("geometry", KeyframeGeometry, "/lossy/geometry", "/automerge/geometry", True, qos.GEOMETRY),
    ("geometry_requests", KeyframeGeometryRequest, "/lossy/geometry_requests", "/automerge/geometry_requests",
     False, qos.GEOMETRY),
)


class _Channel:
    """One direction of the link: a reorder buffer and its counters."""

    def __init__(self, publish) -> None:
        self.publish = publish
        self.buffer: list = []
        self.counts = {"received": 0, "dropped": 0, "duplicated": 0, "forwarded": 0}
        self.last_rx = time.monotonic()


class FaultRelay(Node):
    def __init__(self) -> None:
        super().__init__("automerge_fault_relay")
        self.drop_prob = float(self.declare_parameter("drop_prob", 0.2).value)
        self.duplicate_prob = float(self.declare_parameter("duplicate_prob", 0.1).value)
        self.reorder_window = int(self.declare_parameter("reorder_window", 8).value)
        self.hold_s = float(self.declare_parameter("hold_s", 1.0).value)  # an idle buffer is released after this
        seed = int(self.declare_parameter("seed", 0).value)
        reject_unknown_parameters(self)
        if not (0.0 <= self.drop_prob < 1.0 and 0.0 <= self.duplicate_prob <= 1.0 and self.reorder_window >= 1):
            raise ConfigError("drop_prob in [0, 1), duplicate_prob in [0, 1] and reorder_window >= 1 required")
        self.rng = np.random.default_rng(seed)
        self.channels: dict[str, _Channel] = {}
        for name, msg_type, agent_side, server_side, upstream, profile in _CHANNELS:
            src, dst = (agent_side, server_side) if upstream else (server_side, agent_side)
            ch = self.channels[name] = _Channel(self.create_publisher(msg_type, dst, profile).publish)
            self.create_subscription(msg_type, src, functools.partial(self._on_msg, ch), profile)
        self.pub_diag = self.create_publisher(DiagnosticArray, "~/diagnostics", 10)
        self.create_timer(0.25, self._on_timer)
        self.get_logger().info(f"relaying with drop {self.drop_prob:.0%}, duplicates {self.duplicate_prob:.0%}, "
                               f"reordering within {self.reorder_window} messages (seed {seed})")

    def _on_msg(self, ch: _Channel, msg) -> None:
        ch.counts["received"] += 1
        ch.last_rx = time.monotonic()
        if self.rng.random() < self.drop_prob:
            ch.counts["dropped"] += 1
            return
        ch.buffer.append(msg)
        if self.rng.random() < self.duplicate_prob:
            ch.counts["duplicated"] += 1
            ch.buffer.append(msg)
        while len(ch.buffer) >= self.reorder_window:
            self._release(ch)

    def _release(self, ch: _Channel) -> None:
        ch.publish(ch.buffer.pop(int(self.rng.integers(len(ch.buffer)))))
        ch.counts["forwarded"] += 1

    def _on_timer(self) -> None:
        now = time.monotonic()
        for ch in self.channels.values():
            if ch.buffer and now - ch.last_rx > self.hold_s:
                while ch.buffer:
                    self._release(ch)
        status = DiagnosticStatus(name="automerge_fault_relay", level=DiagnosticStatus.OK, message="relaying")
        status.values = [KeyValue(key=f"{name}_{k}", value=str(v))
                         for name, ch in self.channels.items() for k, v in ch.counts.items()]
        diag = DiagnosticArray()
        diag.header.stamp = self.get_clock().now().to_msg()
        diag.status = [status]
        self.pub_diag.publish(diag)

    def close(self) -> None:
        self.get_logger().info("link: " + "; ".join(
            f"{name} " + ", ".join(f"{v} {k}" for k, v in ch.counts.items()) for name, ch in self.channels.items()))


def main(args: list[str] | None = None) -> int:
    return run_node(FaultRelay, args)


if __name__ == "__main__":
    sys.exit(main())
