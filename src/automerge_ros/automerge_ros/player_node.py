"""`automerge_player`: publish a rosbag2 directory into ROS topics (ros2 bag play is not on PyPI).

Messages are published as the bag stores them (serialized CDR, no decoding),
on topic names made relative, so the node's namespace remaps them:

    automerge_player --ros-args -r __ns:=/robot1 -p bag:=data/demo/seg_00 -p rate:=2.0

publishes the bag's /points as /robot1/points. The node exits when the bag is done
and every reliable reader has it. Parameters: automerge_core.node_config.PlayerNodeConfig.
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

from automerge_core.errors import AutoMergeError
from automerge_core.io.rosbag import iter_raw_messages, not_a_rosbag2_reason, topic_types
from automerge_core.node_config import PlayerNodeConfig
from automerge_ros import qos
from automerge_ros.params import declare_config, reject_unknown_parameters


def _message_class(msgtype: str) -> type:
    """'sensor_msgs/msg/PointCloud2' -> sensor_msgs.msg.PointCloud2."""
    package, kind, name = msgtype.split("/")
    return getattr(importlib.import_module(f"{package}.{kind}"), name)


class BagPlayer(Node):
    def __init__(self) -> None:
        super().__init__("automerge_player")
        self.params: PlayerNodeConfig = declare_config(self, PlayerNodeConfig)
        reject_unknown_parameters(self)
        self.bag = Path(self.params.bag)
        self.topics = list(self.params.topics) or None
        if reason := not_a_rosbag2_reason(self.bag):
            raise SystemExit(f"automerge_player: {reason} (-p bag:=DIR)")
        self._pubs: dict[str, Publisher | None] = {}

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
        pubs = [p for t in sorted(types) if self.topics is None or t in self.topics
                if (p := self._publisher(t, types[t])) is not None]
        deadline = time.monotonic() + self.params.wait_for_subscribers_s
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
        if self.params.wait_for_subscribers_s > 0:
            self._wait_for_subscribers()
        time.sleep(self.params.start_delay_s)  # let the matched readers settle
        rate = self.params.rate
        t0_wall: float | None = None
        t0_bag, count = 0, 0
        for topic, msgtype, stamp_ns, raw in iter_raw_messages(self.bag, self.topics):
            if not rclpy.ok():
                break
            pub = self._publisher(topic, msgtype)
            if pub is None:
                continue
            if rate > 0:
                if t0_wall is None:
                    t0_wall, t0_bag = time.monotonic(), stamp_ns
                due = t0_wall + (stamp_ns - t0_bag) * 1e-9 / rate
                delay = due - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            self._publish(pub, bytes(raw))
            count += 1
        self.get_logger().info(f"played {count} messages from {self.bag}")
        self._drain()
        return 0

    def _drain(self) -> None:
        """Wait until every reliable reader has every message (best-effort readers do not ack),
        as long as it is there: a slow reader (an agent behind its sensors) gets the whole bag."""
        deadline = time.monotonic() + self.params.drain_timeout_s
        for pub in (p for p in self._pubs.values() if p is not None):
            while not pub.wait_for_all_acked(Duration(seconds=5)):
                if pub.get_subscription_count() == 0:
                    self.get_logger().warn(f"{pub.topic_name}: its reader left before acknowledging the bag")
                    break
                if time.monotonic() > deadline:
                    self.get_logger().warn(f"{pub.topic_name}: not every reader acknowledged "
                                           f"the bag within {self.params.drain_timeout_s:.0f} s")
                    break


def main(args: list[str] | None = None) -> int:
    rclpy.init(args=args if args is not None else sys.argv)
    rc = 0
    node = None
    try:
        node = BagPlayer()
        rc = node.play()
    except KeyboardInterrupt:
        rc = 130
    except AutoMergeError as exc:  # a bad parameter: say so, no traceback
        print(f"automerge_player: {exc}", file=sys.stderr)
        rc = 1
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return rc


if __name__ == "__main__":
    sys.exit(main())
