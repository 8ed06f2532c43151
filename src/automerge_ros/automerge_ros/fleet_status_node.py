"""`automerge_fleet_status`: the operator's view of every robot's link, from any host.

    automerge_fleet_status                                  # a table every 2 s
    automerge_fleet_status --ros-args -p count:=1 -p json:=true

Reads the server's /automerge/diagnostics (one status per robot: what it received) and
every agent's /<ns>/automerge/diagnostics (what it sent, what waits for its byte budget,
when the server last acknowledged, how far behind its sensor it is), and prints one row
per robot. The agents are those the server reports and those topic discovery finds: a
client of a Fast DDS discovery server learns only of the topics it subscribes to, so
behind one the server's list is what finds them.

    robot    sent B/s   recv B/s   waiting B   since ack s   since heard s   re-sent   lag s   status

``sent`` is the agent's own count (descriptors + geometry, last 10 s), ``recv`` the
server's for the same robot: a robot whose ``sent`` stays well above ``recv`` loses data
on the link (``re-sent`` grows with it). A robot the server has not heard from shows
``since heard`` growing; an agent whose acks stopped shows ``since ack`` growing.
Parameters: automerge_core.node_config.FleetStatusNodeConfig.
"""

from __future__ import annotations

import json
import sys

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.node import Node

from automerge_core.node_config import FleetStatusNodeConfig
from automerge_ros.params import declare_config, reject_unknown_parameters
from automerge_ros.runtime import run_node

_LEVELS = {0: "ok", 1: "warn", 2: "error", 3: "stale"}


def _f(values: dict[str, str], *keys: str) -> float | None:
    """The sum of numeric values at ``keys`` (None when none is there or numeric)."""
    out = None
    for k in keys:
        try:
            out = (out or 0.0) + float(values[k])
        except (KeyError, ValueError):
            pass
    return out


class FleetStatus(Node):
    def __init__(self) -> None:
        super().__init__("automerge_fleet_status")
        self.params: FleetStatusNodeConfig = declare_config(self, FleetStatusNodeConfig)
        reject_unknown_parameters(self)
        self.agents: dict[str, dict[str, str]] = {}  # robot -> its agent's latest values
        self.server: dict[str, dict[str, str]] = {}  # robot -> the server's latest values about it
        self.levels: dict[str, int] = {}
        self._subscribed: set[str] = set()
        self._printed = 0
        self.create_subscription(DiagnosticArray, "/automerge/diagnostics", self._on_server, 10)
        self.create_timer(self.params.period_s, self._on_timer)

    def _on_server(self, msg: DiagnosticArray) -> None:
        for st in msg.status:
            if not st.hardware_id:  # the server's own row (its updates), not a robot's
                continue
            self.server[st.hardware_id] = {kv.key: kv.value for kv in st.values}
            self._subscribe(f"/{st.hardware_id}/automerge/diagnostics")

    def _subscribe(self, topic: str) -> None:
        if topic not in self._subscribed:
            try:
                self.create_subscription(DiagnosticArray, topic, self._on_agent, 10)
            except Exception as exc:  # an id that makes no topic name: never fatal
                self.get_logger().warn(f"cannot subscribe to {topic!r}: {exc}", throttle_duration_sec=10.0)
            self._subscribed.add(topic)

    def _on_agent(self, msg: DiagnosticArray) -> None:
        for st in msg.status:
            self.agents[st.hardware_id] = {kv.key: kv.value for kv in st.values}
            self.levels[st.hardware_id] = max(self.levels.get(st.hardware_id, 0), int.from_bytes(st.level, "little")
                                              if isinstance(st.level, bytes) else int(st.level))

    def _discover(self) -> None:
        for name, types in self.get_topic_names_and_types():
            if name.endswith("/automerge/diagnostics") and name != "/automerge/diagnostics" and \
                    "diagnostic_msgs/msg/DiagnosticArray" in types:
                self._subscribe(name)

    def rows(self) -> list[dict[str, object]]:
        out: list[dict[str, object]] = []
        for robot in sorted(set(self.agents) | set(self.server)):
            a, s = self.agents.get(robot, {}), self.server.get(robot, {})
            out.append({
                "robot": robot,
                "sent_bytes_per_s": _f(a, "sent_descriptor_bytes_per_s", "sent_geometry_bytes_per_s"),
                "received_bytes_per_s": _f(s, "received_descriptor_bytes_per_s", "received_geometry_bytes_per_s"),
                "sent_bytes": _f(a, "sent_descriptor_bytes", "sent_geometry_bytes"),
                "received_bytes": _f(s, "received_descriptor_bytes", "received_geometry_bytes"),
                "budget_waiting_bytes": _f(a, "budget_waiting_bytes"),
                "since_ack_s": _f(a, "link_since_ack_s"),
                "since_heard_s": _f(s, "since_heard_s"),
                "resent": _f(a, "link_resent"),
                "lag_s": _f(a, "lag_s"),
                "keyframes_sent": _f(a, "keyframes_sent"),
                "keyframes_held": _f(s, "keyframes_held"),
                "status": _LEVELS.get(self.levels.get(robot, 0), "?") if a else "no agent diagnostics",
            })
        return out

    def _on_timer(self) -> None:
        self._discover()
        rows = self.rows()
        if self.params.json:
            print(json.dumps({"robots": rows}), flush=True)
        else:
            def cell(v: object) -> str:
                return "-" if v is None else (f"{v:.0f}" if isinstance(v, float) and abs(v) >= 10 else
                                              f"{v:.1f}" if isinstance(v, float) else str(v))
            head = ("robot", "sent B/s", "recv B/s", "waiting B", "since ack s", "since heard s", "re-sent",
                    "lag s", "status")
            keys = ("robot", "sent_bytes_per_s", "received_bytes_per_s", "budget_waiting_bytes", "since_ack_s",
                    "since_heard_s", "resent", "lag_s", "status")
            lines = [head] + [tuple(cell(r[k]) for k in keys) for r in rows]
            widths = [max(len(line[i]) for line in lines) for i in range(len(head))]
            print("\n".join("  ".join(c.ljust(w) for c, w in zip(line, widths)) for line in lines) + "\n", flush=True)
        self.levels = {}
        self._printed += 1
        if self.params.count and self._printed >= self.params.count:
            rclpy.try_shutdown(context=self.context)  # ends the spin; run_node cleans up


def main(args: list[str] | None = None) -> int:
    return run_node(FleetStatus, args)


if __name__ == "__main__":
    sys.exit(main())
