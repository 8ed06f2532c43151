"""`automerge_recorder`: record every agent's global pose and save the server's results once it settles.

Used by the demo and the integration tests, and handy on a live system:

    automerge_recorder --ros-args -p agents:=[robot1,robot2] -p out_dir:=results/run1 \
        -p expect_segments:=2 -p settle_s:=10.0

Writes OUT/global_poses/<agent>/<map frame>.tum (every PoseStamped received on
/<agent>/global_pose, one file per map frame, '/' written as '__'), OUT/global_paths/<agent>.tum
(the agent's latest keyframe Path in the map frame, i.e. after the last
correction it received), OUT/status.json (the last MergeStatus, each agent's
last diagnostics counters under "agents", and the timeline the demo's time to
merge is judged from: the wall time and stamp of each agent's first scan, every
change of the clusters, and when each agent's global poses arrived), asks the server's
/automerge/save_results to write into OUT, and exits 0. Settled: every agent
reports its stream flushed (diagnostics ``stream_flushed``: its bag ended) and
nothing unacknowledged (``keyframes_unacked`` 0: the server holds all it sent),
at least ``expect_segments`` segments known, no geometry pending, and the status
unchanged for ``settle_s`` seconds. Exits 1 when not settled after ``timeout_s``.
"""

from __future__ import annotations

import functools
import json
import struct
import sys
import time
from pathlib import Path

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Path as PathMsg
from rclpy.node import Node
from rclpy.subscription import Subscription
from sensor_msgs.msg import PointCloud2

from automerge_core.io.tum import write_tum
from automerge_core.node_config import RecorderNodeConfig
from automerge_msgs.msg import MergeStatus
from automerge_msgs.srv import SaveResults
from automerge_ros import qos
from automerge_ros.conversions import pose_to_T, stamp_to_ns
from automerge_ros.params import declare_config, reject_unknown_parameters


class Recorder(Node):
    def __init__(self) -> None:
        super().__init__("automerge_recorder")
        p: RecorderNodeConfig = declare_config(self, RecorderNodeConfig)
        reject_unknown_parameters(self)
        self.agents = list(p.agents)
        self.out_dir = Path(p.out_dir)
        self.expect_segments, self.settle_s, self.timeout_s = p.expect_segments, p.settle_s, p.timeout_s
        # agent -> (stamp ns, T_map_sensor, map frame, wall s) of every global pose received
        self.poses: dict[str, list[tuple[int, np.ndarray, str, float]]] = {a: [] for a in self.agents}
        self.flushed: dict[str, bool] = {a: False for a in self.agents}
        self.counters: dict[str, dict[str, str]] = {}
        self.paths: dict[str, PathMsg] = {}
        self.first_scan: dict[str, tuple[float, int]] = {}  # agent -> (wall s, stamp ns) of its first scan
        self.clusters_seen: list[tuple[float, dict[str, int]]] = []  # (wall s, segment -> cluster) on change
        self._scan_subs: dict[str, Subscription] = {}
        for agent in self.agents:
            # Raw and dropped after the first message: only its stamp and arrival are wanted.
            self._scan_subs[agent] = self.create_subscription(
                PointCloud2, f"/{agent}/points", functools.partial(self._on_first_scan, agent), qos.sensor(1), raw=True)
            self.create_subscription(PoseStamped, f"/{agent}/global_pose", functools.partial(self._on_pose, agent), 100)
            self.create_subscription(PathMsg, f"/{agent}/global_path", functools.partial(self._on_path, agent),
                                     qos.CORRECTIONS)
            self.create_subscription(DiagnosticArray, f"/{agent}/automerge/diagnostics",
                                     functools.partial(self._on_diagnostics, agent), 10)
        self.create_subscription(MergeStatus, "/automerge/status", self._on_status, qos.STATUS)
        self.save_client = self.create_client(SaveResults, "/automerge/save_results")
        self.status: MergeStatus | None = None
        self._signature: tuple | None = None
        self._changed_at = time.monotonic()
        self._t0 = time.monotonic()

    def _on_first_scan(self, agent: str, raw: bytes) -> None:
        if agent in self.first_scan:
            return
        # CDR: 4 bytes of encapsulation, then header.stamp (int32 sec, uint32 nanosec), little endian
        sec, nanosec = struct.unpack_from("<iI", raw, 4)
        self.first_scan[agent] = (time.time(), sec * 1_000_000_000 + nanosec)

    def drop_scan_subscriptions(self) -> None:
        """After their first message (from the spin loop: not inside a callback of theirs)."""
        for agent in [a for a in self._scan_subs if a in self.first_scan]:
            self.destroy_subscription(self._scan_subs.pop(agent))

    def _on_pose(self, agent: str, msg: PoseStamped) -> None:
        try:
            self.poses[agent].append((stamp_to_ns(msg.header.stamp), pose_to_T(msg.pose), msg.header.frame_id,
                                      time.time()))
        except ValueError:
            pass

    def _on_path(self, agent: str, msg: PathMsg) -> None:
        self.paths[agent] = msg

    def _on_diagnostics(self, agent: str, msg: DiagnosticArray) -> None:
        for status in msg.status:
            values = {kv.key: kv.value for kv in status.values}
            self.counters[agent] = values
            was = self.flushed[agent]
            self.flushed[agent] = values.get("stream_flushed") == "1" and values.get("keyframes_unacked", "0") == "0"
            if self.flushed[agent] != was:
                self._changed_at = time.monotonic()

    def _on_status(self, msg: MergeStatus) -> None:
        signature = (tuple(msg.segments), tuple(msg.segment_keyframes), tuple(msg.segment_cluster),
                     msg.closures_accepted, msg.closures_rejected, msg.geometry_pending)
        if signature != self._signature:
            self._signature, self._changed_at = signature, time.monotonic()
        clusters = dict(zip(msg.segments, (int(c) for c in msg.segment_cluster)))
        if not self.clusters_seen or self.clusters_seen[-1][1] != clusters:
            self.clusters_seen.append((time.time(), clusters))
        self.status = msg

    def settled(self) -> bool:
        s = self.status
        return (s is not None and len(s.segments) >= self.expect_segments and s.geometry_pending == 0
                and all(self.flushed.values()) and time.monotonic() - self._changed_at >= self.settle_s)

    def timed_out(self) -> bool:
        return time.monotonic() - self._t0 > self.timeout_s

    def save(self) -> bool:
        self.out_dir.mkdir(parents=True, exist_ok=True)
        ok = True
        if self.save_client.wait_for_service(timeout_sec=10.0):
            future = self.save_client.call_async(SaveResults.Request(out_dir=str(self.out_dir.resolve())))
            rclpy.spin_until_future_complete(self, future, timeout_sec=120.0)
            result = future.result()
            ok = bool(result and result.success)
            self.get_logger().info(f"save_results: {result.message if result else 'no answer'}")
        else:
            self.get_logger().error("no /automerge/save_results service")
            ok = False
        for agent, rows in self.poses.items():
            for frame in sorted({r[2] for r in rows}):  # one file per map frame the agent used
                sel = [r for r in rows if r[2] == frame]
                stamps = np.array([r[0] for r in sel], dtype=np.int64)
                write_tum(self.out_dir / "global_poses" / agent / f"{frame.replace('/', '__')}.tum", stamps,
                          np.stack([r[1] for r in sel]))
        for agent, path in self.paths.items():
            if path.poses:
                stamps = np.array([stamp_to_ns(p.header.stamp) for p in path.poses], dtype=np.int64)
                write_tum(self.out_dir / "global_paths" / f"{agent}.tum", stamps,
                          np.stack([pose_to_T(p.pose) for p in path.poses]))
        s = self.status
        status = {} if s is None else {
            "segments": list(s.segments), "segment_cluster": [int(c) for c in s.segment_cluster],
            "segment_keyframes": [int(k) for k in s.segment_keyframes],
            "closures_accepted": int(s.closures_accepted), "closures_rejected": int(s.closures_rejected),
            "messages_rejected": int(s.messages_rejected), "num_clusters": int(s.num_clusters),
            "global_pose_frames": {a: sorted({r[2] for r in rows}) for a, rows in self.poses.items()},
            "global_path_frames": {a: p.header.frame_id for a, p in self.paths.items()},
        }
        status["timeline"] = {
            "first_scan": {a: {"wall_s": w, "stamp_ns": s} for a, (w, s) in self.first_scan.items()},
            "clusters": [{"wall_s": w, "segment_cluster": c} for w, c in self.clusters_seen],
            # wall s, stamp ns, frame of every global pose
            "global_poses": {a: [[r[3], r[0], r[2]] for r in rows] for a, rows in self.poses.items()},
        }
        status["agents"] = {a: {k: int(v) if v.lstrip("-").isdigit() else v for k, v in c.items()}
                            for a, c in self.counters.items()}
        (self.out_dir / "status.json").write_text(json.dumps(status, indent=2) + "\n")
        return ok


def main(args: list[str] | None = None) -> int:
    rclpy.init(args=args if args is not None else sys.argv)
    node = Recorder()
    rc = 1
    try:
        while rclpy.ok() and not node.settled() and not node.timed_out():
            rclpy.spin_once(node, timeout_sec=0.2)
            node.drop_scan_subscriptions()
        if node.settled():
            rc = 0 if node.save() else 1
        else:
            node.get_logger().error(f"server did not settle within {node.timeout_s:.0f} s")
            node.save()
    except KeyboardInterrupt:
        rc = 130
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return rc


if __name__ == "__main__":
    sys.exit(main())
