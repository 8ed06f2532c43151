"""`automerge_agent`: one robot's LiDAR stream in, keyframe descriptors out, merged-map pose back.

    automerge_agent --ros-args -r __ns:=/robot1 --params-file config/agent.yaml

Subscribes  <ns>/points (PointCloud2, sensor QoS), <ns>/imu (sensor_msgs/Imu, optional),
            <ns>/automerge/correction (AgentCorrection), /automerge/geometry_requests,
            <ns>/automerge/acks (DescriptorAck: what the server holds of this agent),
            /automerge/status (MergeStatus: only as a sign that the server is up).
Publishes   <ns>/odom (nav_msgs/Odometry), /automerge/descriptors (SubmapDescriptor),
            /automerge/geometry (KeyframeGeometry, on request), <ns>/global_pose
            (PoseStamped in the merged map frame, once corrected), <ns>/global_path
            (Path of keyframes), <ns>/automerge/diagnostics (DiagnosticArray: counters).

The node is an adapter: all processing is automerge_core.agent.pipeline.AgentPipeline.

Nothing is lost on a lossy link: descriptors the server has not acknowledged
``resend_after_s`` before its latest sign of life (an ack, or a status: a server
that holds nothing of this agent sends it no ack) are published again (the
server drops duplicates); while the server is silent nothing is re-sent (it gets
the transient-local history when it comes back). A restarted robot never writes
into a segment the server holds from its earlier run: the acks name those ids,
the pipeline skips them, and a segment already sent under such an id is moved to
a fresh one and re-sent. With ``auth_keys_file`` every descriptor carries an
HMAC (automerge_core.link.auth) under this agent's key.
"""

from __future__ import annotations

import bisect
import dataclasses
import functools
import os
import sys
import threading
import time
from collections import deque

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Odometry, Path
import rclpy
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.node import Node
from sensor_msgs.msg import Imu, PointCloud2

from automerge_core.agent.pipeline import AgentConfig, AgentPipeline
from automerge_core.link.auth import descriptor_tag, load_keys
from automerge_core.errors import ConfigError, InputError
from automerge_core.types import ImuSample, Keyframe, Scan
from automerge_msgs.msg import (
    AgentCorrection,
    DescriptorAck,
    KeyframeGeometry,
    KeyframeGeometryRequest,
    MergeStatus,
    SubmapDescriptor,
)
from automerge_ros import qos
from automerge_ros.conversions import (
    T_to_pose,
    cloud_to_scan,
    descriptor_fields,
    imu_to_sample,
    keyframe_to_msg,
    ns_to_stamp,
    points_to_cloud,
    pose_to_T,
)
from automerge_ros.params import declare_config, reject_unknown_parameters
from automerge_ros.runtime import run_node

try:  # tf2_msgs ships with a full ROS install, not with the PyPI wheels
    from geometry_msgs.msg import TransformStamped
    from tf2_msgs.msg import TFMessage
except ImportError:  # pragma: no cover - depends on the install
    TFMessage = None


def _exclusive(callback):
    """Run a callback under the node's state lock (see the callback groups in AgentNode)."""
    @functools.wraps(callback)
    def locked(self, *args):
        with self._lock:
            return callback(self, *args)
    return locked


class AgentNode(Node):
    def __init__(self) -> None:
        super().__init__("automerge_agent")
        ns = self.get_namespace().strip("/")
        self.agent_id: str = self.declare_parameter("agent_id", ns.replace("/", "_") or "agent").value
        self.idle_flush_s = float(self.declare_parameter("idle_flush_s", 3.0).value)
        self.warn_period_s = float(self.declare_parameter("warn_period_s", 5.0).value)
        # Sensor-data QoS (best effort) with a deep queue: a momentarily slow agent
        # catches up instead of losing scans (KISS-ICP wants consecutive sweeps).
        points_depth = int(self.declare_parameter("points_queue_depth", 50).value)
        # Reliable only when the publisher is (a bag player); drivers publish best effort.
        # Scans and IMU both: a best-effort IMU reader of a fast replay lost 2/3 of the
        # samples on a loaded machine, and with them the tilt the offline run gets.
        sensors_reliable = bool(self.declare_parameter("sensors_reliable", False).value)
        imu_depth = int(self.declare_parameter("imu_queue_depth", 1000).value)
        # Scans wait (up to this long) for the IMU samples of their sweep: the two topics
        # arrive in any order, and a scan processed before its IMU gets a worse tilt.
        self.imu_sync_wait_s = float(self.declare_parameter("imu_sync_wait_s", 0.5).value)
        self.resend_after_s = float(self.declare_parameter("resend_after_s", 5.0).value)
        self.resend_batch = int(self.declare_parameter("resend_batch", 200).value)
        keys_file = self.declare_parameter("auth_keys_file", "").value
        self.config: AgentConfig = declare_config(self, AgentConfig)
        reject_unknown_parameters(self)
        self.pipeline = AgentPipeline(self.config, self.agent_id)
        self.key: bytes | None = None
        if keys_file:
            keys = load_keys(keys_file)
            if self.agent_id not in keys:
                raise ConfigError(f"{keys_file} has no key for agent {self.agent_id!r}")
            self.key = keys[self.agent_id]
        prefix = f"{ns}/" if ns else ""
        self.odom_frame, self.sensor_frame = f"{prefix}odom", f"{prefix}lidar"

        self.pub_odom = self.create_publisher(Odometry, "odom", 10)
        self.pub_desc = self.create_publisher(SubmapDescriptor, "/automerge/descriptors", qos.DESCRIPTORS)
        self.pub_geom = self.create_publisher(KeyframeGeometry, "/automerge/geometry", qos.GEOMETRY)
        self.pub_global = self.create_publisher(PoseStamped, "global_pose", 10)
        self.pub_path = self.create_publisher(Path, "global_path", qos.CORRECTIONS)
        self.pub_diag = self.create_publisher(DiagnosticArray, "automerge/diagnostics", 10)
        self.pub_tf = self.create_publisher(TFMessage, "/tf", 100) if TFMessage else None

        # Three callback groups, each its own executor thread. Scans and the server's
        # messages must not share one: rclpy's executor offers a busy mutually exclusive
        # group's entities in a fixed order, so a scan backlog (an agent behind its sensor)
        # starved corrections, acks and geometry requests until the stream ended. The
        # pipeline is shared by the two, hence the lock; waits are at most one scan.
        self._lock = threading.RLock()
        scans, control = MutuallyExclusiveCallbackGroup(), MutuallyExclusiveCallbackGroup()
        self.create_subscription(PointCloud2, "points", self._on_points,
                                 qos.PLAYBACK if sensors_reliable else qos.sensor(points_depth), callback_group=scans)
        # The IMU only queues its samples: rclpy takes one message per subscription per
        # executor round, so behind a scan's 75 ms registration 200 Hz of IMU would fall
        # ever further behind.
        self.create_subscription(Imu, "imu", self._on_imu, qos.PLAYBACK if sensors_reliable else qos.sensor(imu_depth),
                                 callback_group=MutuallyExclusiveCallbackGroup())
        self.create_subscription(AgentCorrection, "automerge/correction", self._on_correction, qos.CORRECTIONS,
                                 callback_group=control)
        self.create_subscription(KeyframeGeometryRequest, "/automerge/geometry_requests", self._on_geometry_request,
                                 qos.GEOMETRY, callback_group=control)
        self.create_subscription(DescriptorAck, "automerge/acks", self._on_ack, qos.CORRECTIONS, callback_group=control)
        self.create_subscription(MergeStatus, "/automerge/status", self._on_server_alive, qos.STATUS,
                                 callback_group=control)
        self.create_timer(1.0, self._on_timer, callback_group=control)
        # Woken by the IMU thread once the first waiting scan has its samples (no polling),
        # and by the scan thread itself while scans wait.
        self._wake_scans = self.create_guard_condition(self._drain, callback_group=scans)

        self.corrections: dict[str, tuple[int, str, np.ndarray]] = {}  # segment -> (revision, map frame, T)
        # Sent keyframes per segment, without their sub-maps (those live in the bounded
        # pipeline store): poses for the Path, descriptors for re-sending.
        self.keyframes: dict[str, list[Keyframe]] = {}
        self._sent_at: dict[tuple[str, int], float] = {}  # last publication of the unacknowledged (monotonic s)
        self._acked: dict[str, int] = {}  # segment -> contiguous keyframes the server holds
        self._server_seen: float | None = None  # last ack or status received (monotonic s)
        self.link = {"resent": 0, "segments_renamed": 0}
        self.imu_sync_timeouts = 0
        self.rejected: dict[str, int] = {}
        self._last_warn: dict[str, float] = {}
        self._last_scan_wall = None
        self._flushed = True
        self._waiting: deque[Scan] = deque()  # scans waiting for their IMU samples
        self._head_since = 0.0  # when the first waiting scan started to wait (monotonic s)
        self._last_imu_ns: int | None = None
        # IMU samples reach the pipeline merged in stamp order with the scans, as a bag is
        # read offline: a node lagging behind its sensors would otherwise push the IMU
        # window tens of seconds ahead of the scan it processes (bounded: 100,000 samples).
        self._imu_queue: deque[ImuSample] = deque(maxlen=100_000)
        self.get_logger().info(
            f"agent {self.agent_id!r}: descriptor {self.config.descriptor.model}, "
            f"keyframes every {self.config.keyframe.spacing_m} m"
        )
        if os.environ.get("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp") == "rmw_fastrtps_cpp" and \
                not os.environ.get("FASTRTPS_DEFAULT_PROFILES_FILE"):
            self.get_logger().info(
                "Fast DDS has its default 512 kB shared-memory segments: clouds from a driver on this host "
                "fall back to fragmented UDP and get lost or delayed; set FASTRTPS_DEFAULT_PROFILES_FILE to "
                "config/fastdds_large_data.xml (README, Deployment)")

    # -- input ---------------------------------------------------------------
    def _reject(self, reason: str, detail: str) -> None:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1
        now = time.monotonic()
        if now - self._last_warn.get(reason, -1e9) >= self.warn_period_s:  # rate-limited
            self._last_warn[reason] = now
            self.get_logger().warn(f"skipped input ({reason}, {self.rejected[reason]} so far): {detail}")

    def _on_points(self, msg: PointCloud2) -> None:
        try:
            scan = cloud_to_scan(msg)
        except (InputError, ValueError, TypeError) as exc:
            self._reject("malformed_cloud", str(exc))
            return
        with self._lock:
            self._last_scan_wall, self._flushed = time.monotonic(), False
            if not self._waiting:
                self._head_since = self._last_scan_wall
            self._waiting.append(scan)
        self._drain()

    def _imu_pending(self, scan: Scan) -> bool:
        """True while the scan should wait for IMU samples up to its stamp (as a bag is read offline)."""
        last = self._last_imu_ns  # written by the IMU thread
        if last is None or last >= scan.stamp_ns:
            return False  # no IMU on this robot, or it caught up
        if last < scan.stamp_ns - 1_000_000_000:
            return False  # the IMU went silent
        return time.monotonic() - self._head_since < self.imu_sync_wait_s and len(self._waiting) < 100

    def _drain(self, force: bool = False) -> None:
        """Process the first waiting scan once its IMU samples are in, and wake the scan
        thread for the next: one scan per callback leaves the lock free in between for
        the server's messages. Forced (the stream went idle, a stop): every waiting scan."""
        while True:
            with self._lock:
                if not self._waiting or (not force and self._imu_pending(self._waiting[0])):
                    return
                scan = self._waiting.popleft()
                self._head_since = time.monotonic()
                if self._last_imu_ns is not None and self._last_imu_ns < scan.stamp_ns:
                    self.imu_sync_timeouts += 1  # processed without all of its IMU samples
                self._process_scan(scan)
                if not force:
                    if self._waiting:
                        self._wake_scans.trigger()
                    return

    def _process_scan(self, scan: Scan) -> None:
        while self._imu_queue and self._imu_queue[0].stamp_ns <= scan.stamp_ns:
            self.pipeline.add_imu(self._imu_queue.popleft())
        while self._imu_queue and self._imu_queue[0].stamp_ns > scan.stamp_ns + 60_000_000_000:
            self.pipeline.add_imu(self._imu_queue.popleft())  # a stray far-future stamp must not block the rest
        try:
            keyframes = self.pipeline.add_scan(scan)
        except InputError as exc:  # the pipeline counts its own skips; this is a last guard
            self._reject("rejected_scan", str(exc))
            return
        if not self.pipeline.last_skip_reason:  # a skipped scan has no pose of its own
            self._publish_odometry(scan.stamp_ns)
        self._send(keyframes)

    def _on_imu(self, msg: Imu) -> None:
        try:
            sample = imu_to_sample(msg)
        except (InputError, ValueError) as exc:
            self._reject("malformed_imu", str(exc))
            return
        # Only queued here (deque appends are thread-safe); the scan side feeds the pipeline.
        self._imu_queue.append(sample)
        self._last_imu_ns = int(sample.stamp_ns)
        try:
            if sample.stamp_ns >= self._waiting[0].stamp_ns:
                self._wake_scans.trigger()
        except IndexError:  # no scan waiting (or the scan thread just took it)
            pass

    # -- output --------------------------------------------------------------
    def _send(self, keyframes: list[Keyframe]) -> None:
        for kf in keyframes:
            kf = dataclasses.replace(kf, submap=None)
            self.keyframes.setdefault(kf.segment_id, []).append(kf)
            self._publish_descriptor(kf)
        if keyframes:
            self._publish_path()

    def _publish_descriptor(self, kf: Keyframe) -> None:
        msg = keyframe_to_msg(kf, self.agent_id, self.odom_frame)
        if self.key is not None:
            msg.hmac = list(descriptor_tag(self.key, **descriptor_fields(msg)))
        self.pub_desc.publish(msg)
        self._sent_at[(kf.segment_id, kf.index)] = time.monotonic()

    def _publish_odometry(self, stamp_ns: int) -> None:
        T = self.pipeline.T_odom_sensor
        odom = Odometry()
        odom.header.stamp = ns_to_stamp(stamp_ns)
        odom.header.frame_id = self.odom_frame
        odom.child_frame_id = self.sensor_frame
        odom.pose.pose = T_to_pose(T)
        self.pub_odom.publish(odom)
        correction = self.corrections.get(self.pipeline.segment_id)
        if correction is None:
            return
        _, map_frame, T_map_odom = correction
        pose = PoseStamped()
        pose.header.stamp = odom.header.stamp
        pose.header.frame_id = map_frame
        pose.pose = T_to_pose(T_map_odom @ T)
        self.pub_global.publish(pose)
        if self.pub_tf is not None:
            self._broadcast_tf(odom.header.stamp, map_frame, T_map_odom, T)

    def _broadcast_tf(self, stamp, map_frame: str, T_map_odom: np.ndarray, T_odom_sensor: np.ndarray) -> None:
        msg = TFMessage()
        for parent, child, T in ((map_frame, self.odom_frame, T_map_odom), (self.odom_frame, self.sensor_frame, T_odom_sensor)):
            tf = TransformStamped()
            tf.header.stamp, tf.header.frame_id, tf.child_frame_id = stamp, parent, child
            pose = T_to_pose(T)
            tf.transform.translation.x, tf.transform.translation.y, tf.transform.translation.z = (
                pose.position.x, pose.position.y, pose.position.z)
            tf.transform.rotation = pose.orientation
            msg.transforms.append(tf)
        self.pub_tf.publish(msg)

    def _publish_path(self) -> None:
        segment = self.pipeline.segment_id
        correction = self.corrections.get(segment)
        if correction is None:
            return
        _, map_frame, T_map_odom = correction
        path = Path()
        path.header.frame_id = map_frame
        path.header.stamp = self.get_clock().now().to_msg()
        for kf in self.keyframes.get(segment, []):
            pose = PoseStamped()
            pose.header.frame_id = map_frame
            pose.header.stamp = ns_to_stamp(kf.stamp_ns)
            pose.pose = T_to_pose(T_map_odom @ kf.T_odom_keyframe)
            path.poses.append(pose)
        self.pub_path.publish(path)

    # -- server interaction ----------------------------------------------------
    @_exclusive
    def _on_correction(self, msg: AgentCorrection) -> None:
        if msg.agent_id != self.agent_id:
            return
        try:
            T = pose_to_T(msg.t_map_odom)
        except ValueError as exc:
            self._reject("malformed_correction", str(exc))
            return
        known = self.corrections.get(msg.segment_id)
        if known is not None and msg.revision <= known[0]:
            return  # stale or repeated
        self.corrections[msg.segment_id] = (int(msg.revision), msg.map_frame_id, T)
        if msg.segment_id == self.pipeline.segment_id:
            self._publish_path()

    @_exclusive
    def _on_geometry_request(self, msg: KeyframeGeometryRequest) -> None:
        if msg.agent_id != self.agent_id:
            return
        for index in msg.keyframe_indices:
            points = self.pipeline.get_submap(msg.segment_id, int(index))
            if points is None:
                continue
            kf = next((k for k in self.keyframes.get(msg.segment_id, []) if k.index == index), None)
            out = KeyframeGeometry()
            out.header.stamp = ns_to_stamp(kf.stamp_ns if kf else 0)
            out.header.frame_id = self.sensor_frame
            out.agent_id, out.segment_id, out.keyframe_index = self.agent_id, msg.segment_id, int(index)
            out.points = points_to_cloud(points, self.sensor_frame, kf.stamp_ns if kf else 0)
            self.pub_geom.publish(out)

    @_exclusive
    def _on_ack(self, msg: DescriptorAck) -> None:
        if msg.agent_id != self.agent_id:
            return
        n = min(len(msg.segment_ids), len(msg.contiguous_until), len(msg.first_stamp_ns))
        if n != len(msg.segment_ids):
            self._reject("malformed_ack", "array lengths differ")
        self._server_seen = time.monotonic()
        # The latest ack is the whole truth: a segment it leaves out is not held (a server
        # that lost its store gets everything again).
        before, self._acked = self._acked, {}
        for seg, held, first_stamp in zip(msg.segment_ids[:n], msg.contiguous_until[:n], msg.first_stamp_ns[:n]):
            if self.pipeline.segment_index(seg) is None:
                continue  # not one of this agent's ids
            mine = self.keyframes.get(seg)
            if mine:
                if first_stamp and mine[0].index == 0 and mine[0].stamp_ns != int(first_stamp):
                    self._move_segment(seg)  # the server holds this id from an earlier run
                else:
                    self._acked[seg] = int(held)
                    for kf in mine[bisect.bisect_left(mine, before.get(seg, 0), key=lambda k: k.index):
                                   self._first_unacked(seg)]:
                        self._sent_at.pop((seg, kf.index), None)  # newly acknowledged: no more re-sends
                continue
            self.pipeline.reserve_segment_ids([seg])  # an earlier run's: never start it again
            if seg in self.pipeline.segments:  # started under it, nothing sent yet
                self._move_segment(seg)

    def _on_server_alive(self, msg: MergeStatus) -> None:
        del msg
        self._server_seen = time.monotonic()

    def _move_segment(self, seg: str) -> None:
        new = self.pipeline.rename_segment(seg)
        self.link["segments_renamed"] += 1
        self.get_logger().warn(f"segment id {seg!r} is held by the server from an earlier run: "
                               f"this run's data moves to {new!r}")
        moved = [dataclasses.replace(kf, segment_id=new) for kf in self.keyframes.pop(seg, [])]
        for kf in moved:
            self._sent_at.pop((seg, kf.index), None)  # the old id is never acknowledged: no entry may stay
        self.corrections.pop(seg, None)
        self._acked.pop(seg, None)
        if moved:
            self.keyframes[new] = moved
            for kf in moved:
                self._publish_descriptor(kf)

    def _first_unacked(self, seg: str) -> int:
        """Position in ``keyframes[seg]`` (sorted by index) of the first keyframe the server lacks."""
        return bisect.bisect_left(self.keyframes.get(seg, []), self._acked.get(seg, 0), key=lambda kf: kf.index)

    def _resend_unacked(self) -> None:
        """Re-publish what the server had time to receive before it last spoke but does not hold."""
        if self._server_seen is None:
            return  # no server heard from yet: the transient-local history serves it when it comes
        horizon = self._server_seen - self.resend_after_s
        budget = self.resend_batch
        for seg, kfs in self.keyframes.items():
            for kf in kfs[self._first_unacked(seg):]:
                if budget <= 0:
                    return
                if self._sent_at.get((seg, kf.index), 0.0) < horizon:
                    self._publish_descriptor(kf)
                    self.link["resent"] += 1
                    budget -= 1

    # -- housekeeping ----------------------------------------------------------
    @_exclusive
    def _on_timer(self) -> None:
        self._drain()
        idle = self._last_scan_wall is not None and time.monotonic() - self._last_scan_wall > self.idle_flush_s
        if idle and not self._flushed:
            self._drain(force=True)
            # The stream paused (bag ended, link stalled, driver died): send the pending
            # sub-maps now; the segment stays open in case the scans resume.
            self._send(self.pipeline.flush())
            self._flushed = True
            st = self.pipeline.stats
            skipped = {k: v for k, v in st.items() if k.startswith("skipped_")}
            self.get_logger().info(
                f"stream idle: flushed; {st.get('scans', 0)} scans received, {st.get('scans_used', 0)} used, "
                f"skipped {skipped or 'none'}, {len(self.pipeline.segments)} segment(s), "
                f"{sum(map(len, self.keyframes.values()))} keyframes sent")
        self._resend_unacked()
        self._publish_diagnostics()

    def _publish_diagnostics(self) -> None:
        counters = dict(self.pipeline.stats)
        counters.update({f"node_{k}": v for k, v in self.rejected.items()})
        counters["keyframes_sent"] = sum(map(len, self.keyframes.values()))
        counters["keyframes_unacked"] = sum(len(kfs) - self._first_unacked(seg) for seg, kfs in self.keyframes.items())
        counters.update({f"link_{k}": v for k, v in self.link.items()})
        counters["imu_sync_timeouts"] = self.imu_sync_timeouts
        # 1 once the stream went idle and every pending keyframe was sent (a replay is done).
        counters["stream_flushed"] = int(self._flushed and self._last_scan_wall is not None)
        status = DiagnosticStatus(name=f"automerge_agent/{self.agent_id}", hardware_id=self.agent_id)
        status.level = DiagnosticStatus.WARN if self.rejected else DiagnosticStatus.OK
        status.message = "skipped input" if self.rejected else "ok"
        status.values = [KeyValue(key=str(k), value=str(v)) for k, v in sorted(counters.items())]
        diag = DiagnosticArray()
        diag.header.stamp = self.get_clock().now().to_msg()
        diag.status = [status]
        self.pub_diag.publish(diag)

    @_exclusive
    def close(self) -> None:
        """Clean stop (SIGINT/SIGTERM): send the keyframes whose sub-maps were still open."""
        try:
            self._drain(force=True)
            pending = self.pipeline.flush()
            self._send(pending)
            if pending:
                self.get_logger().info(f"stopping: sent {len(pending)} unfinished keyframe(s)")
                # reliable delivery happens in the background: give it a moment before the history goes
                deadline = time.monotonic() + 2.0
                while time.monotonic() < deadline:
                    rclpy.spin_once(self, timeout_sec=0.1)
        except Exception as exc:  # stopping must never hang or trace back
            self.get_logger().error(f"could not send the unfinished keyframes: {exc}")


def main(args: list[str] | None = None) -> int:
    return run_node(AgentNode, args, threads=3)


if __name__ == "__main__":
    sys.exit(main())
