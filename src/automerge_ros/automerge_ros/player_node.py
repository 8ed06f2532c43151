"""`automerge_player`: publish a rosbag2 directory into ROS topics (ros2 bag play is not on PyPI).

Messages are published as the bag stores them (serialized CDR, no decoding),
on topic names made relative, so the node's namespace remaps them:

    automerge_player --ros-args -r __ns:=/robot1 -p bag:=data/demo/seg_00 -p rate:=2.0

publishes the bag's /points as /robot1/points. The node exits when the bag is done.
"""

from __future__ import annotations

import importlib
import sys
import time
from pathlib import Path

import rclpy
from rclpy._rclpy_pybind11 import RCLError
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.publisher import Publisher

from automerge_core.io.rosbag import iter_raw_messages, topic_types
from automerge_ros import qos


def _message_class(msgtype: str) -> type:
    """'sensor_msgs/msg/PointCloud2' -> sensor_msgs.msg.PointCloud2."""
    package, kind, name = msgtype.split("/")
    return getattr(importlib.import_module(f"{package}.{kind}"), name)


class BagPlayer(Node):
    def __init__(self) -> None:
        super().__init__("automerge_player")
        self.bag = Path(self.declare_parameter("bag", "").value)
        self.rate = float(self.declare_parameter("rate", 1.0).value)  # 0: as fast as possible
        topics = list(self.declare_parameter("topics", [""]).value)
        self.topics = [t for t in topics if t] or None
        self.start_delay_s = float(self.declare_parameter("start_delay_s", 0.5).value)
        # Wait (up to this long) until every topic has a subscriber: volatile messages
        # published before discovery completes are lost. 0: do not wait.
        self.wait_for_subscribers_s = float(self.declare_parameter("wait_for_subscribers_s", 15.0).value)
        # At the end, wait (up to this long) until every reliable reader acknowledged every
        # message: a reader that needed repairs (Fast DDS re-sends after heartbeats, seconds
        # apart) would otherwise lose the tail of the bag when the player exits.
        self.drain_timeout_s = float(self.declare_parameter("drain_timeout_s", 60.0).value)
        if not self.bag.is_dir():
            raise SystemExit(f"automerge_player: bag directory {str(self.bag)!r} not found (-p bag:=DIR)")
        self._pubs: dict[str, Publisher] = {}

    def _publisher(self, topic: str, msgtype: str) -> Publisher | None:
        if topic not in self._pubs:
            try:
                cls = _message_class(msgtype)
            except (ImportError, AttributeError, ValueError):
                self.get_logger().warn(f"skipping {topic}: message type {msgtype} not available")
                self._pubs[topic] = None
                return None
            # Relative name: the node's namespace applies (/points -> /<ns>/points).
            # Reliable writer: it serves best-effort (sensor QoS) and reliable readers alike.
            self._pubs[topic] = self.create_publisher(cls, topic.lstrip("/"), qos.PLAYBACK)
        return self._pubs[topic]

    def _wait_for_subscribers(self) -> None:
        types = topic_types(self.bag)
        pubs = [self._publisher(t, types[t]) for t in sorted(types) if self.topics is None or t in self.topics]
        pubs = [p for p in pubs if p is not None]
        deadline = time.monotonic() + self.wait_for_subscribers_s
        while time.monotonic() < deadline and not all(p.get_subscription_count() > 0 for p in pubs):
            time.sleep(0.1)
        missing = [p.topic_name for p in pubs if p.get_subscription_count() == 0]
        if missing:
            self.get_logger().warn(f"no subscriber for {missing}; playing anyway")

    @staticmethod
    def _publish(pub: Publisher, data: bytes) -> None:
        """Publish, waiting while a reliable keep-all reader is behind (Fast DDS gives up
        after its max_blocking_time and raises): backpressure instead of a lost scan."""
        while True:
            try:
                pub.publish(data)
                return
            except RCLError:
                if not rclpy.ok():
                    raise
                time.sleep(0.05)

    def play(self) -> int:
        if self.wait_for_subscribers_s > 0:
            self._wait_for_subscribers()
        time.sleep(self.start_delay_s)  # let the matched readers settle
        t0_wall, t0_bag, count = None, None, 0
        for topic, msgtype, stamp_ns, raw in iter_raw_messages(self.bag, self.topics):
            if not rclpy.ok():
                break
            pub = self._publisher(topic, msgtype)
            if pub is None:
                continue
            if self.rate > 0:
                if t0_wall is None:
                    t0_wall, t0_bag = time.monotonic(), stamp_ns
                due = t0_wall + (stamp_ns - t0_bag) * 1e-9 / self.rate
                delay = due - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            self._publish(pub, bytes(raw))
            count += 1
        self.get_logger().info(f"played {count} messages from {self.bag}")
        self._drain()
        return 0

    def _drain(self) -> None:
        """Wait until every reliable reader has every message (best-effort readers do not ack)."""
        deadline = time.monotonic() + self.drain_timeout_s
        for pub in (p for p in self._pubs.values() if p is not None):
            left = max(0.0, deadline - time.monotonic())
            if not pub.wait_for_all_acked(Duration(nanoseconds=int(left * 1e9))):
                self.get_logger().warn(f"{pub.topic_name}: not every reader acknowledged "
                                       f"the bag within {self.drain_timeout_s:.0f} s")


def main(args: list[str] | None = None) -> int:
    rclpy.init(args=args if args is not None else sys.argv)
    rc = 0
    node = None
    try:
        node = BagPlayer()
        rc = node.play()
    except KeyboardInterrupt:
        rc = 130
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return rc


if __name__ == "__main__":
    sys.exit(main())
