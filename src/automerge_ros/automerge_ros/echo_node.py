"""`automerge_descriptor_echo`: print received SubmapDescriptor messages as JSON lines.

A stand-in for `ros2 topic echo` (ros2cli is not on PyPI): handy to check that
an agent publishes, and used by the integration tests.

    automerge_descriptor_echo --ros-args -p topic:=/automerge/descriptors -p count:=5
"""

from __future__ import annotations

import json
import sys

import numpy as np
import rclpy
from rclpy.node import Node

from automerge_core.errors import InputError
from automerge_msgs.msg import SubmapDescriptor
from automerge_ros import qos
from automerge_ros.conversions import msg_to_keyframe


class DescriptorEcho(Node):
    def __init__(self) -> None:
        super().__init__("automerge_descriptor_echo")
        self._topic = self.declare_parameter("topic", "/automerge/descriptors").value
        self._count = int(self.declare_parameter("count", 0).value)  # 0: forever
        self._received = 0
        self.create_subscription(SubmapDescriptor, self._topic, self._on_msg, qos.DESCRIPTORS)
        self.get_logger().info(f"echoing {self._topic}")

    def _on_msg(self, msg: SubmapDescriptor) -> None:
        try:
            kf = msg_to_keyframe(msg)
        except (ValueError, InputError) as exc:  # InputError: a compact payload that does not decode
            self.get_logger().warn(f"malformed descriptor: {exc}")
            return
        line = {
            "agent_id": msg.agent_id,
            "segment_id": kf.segment_id,
            "keyframe_index": kf.index,
            "stamp_ns": kf.stamp_ns,
            "frame_id": msg.header.frame_id,
            "T_odom_keyframe": np.round(kf.T_odom_keyframe, 9).tolist(),
            "distance_m": kf.distance_m,
            "model": kf.model,
            "dim": int(msg.dim),
            "descriptor_sum": float(np.sum(kf.descriptor, dtype=np.float64)),
            "descriptor_head": [float(v) for v in kf.descriptor[:4]],
        }
        sys.stdout.write(json.dumps(line) + "\n")
        sys.stdout.flush()
        self._received += 1
        if self._count and self._received >= self._count:
            raise SystemExit(0)


def main(args: list[str] | None = None) -> int:
    rclpy.init(args=args if args is not None else sys.argv)
    node = DescriptorEcho()
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, SystemExit):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
