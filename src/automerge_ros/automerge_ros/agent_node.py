"""`automerge_agent`: one robot's LiDAR stream in, keyframe descriptors out, merged-map pose back.

    automerge_agent --ros-args -r __ns:=/robot1 --params-file config/agent.yaml

Subscribes  <ns>/points (PointCloud2, sensor QoS), <ns>/imu (sensor_msgs/Imu, optional),
            <ns>/automerge/correction (AgentCorrection), /automerge/geometry_requests,
            <ns>/automerge/acks (DescriptorAck: what the server holds of this agent),
            /automerge/status (MergeStatus: only as a sign that the server is up).
Publishes   <ns>/odom (nav_msgs/Odometry), /automerge/descriptors (SubmapDescriptor),
            /automerge/geometry (KeyframeGeometry, on request), <ns>/global_pose
            (PoseStamped in the merged map frame, once corrected), <ns>/global_path
            (Path of keyframes), /tf (<ns>/odom -> <ns>/lidar per scan, and
            map -> <ns>/odom once corrected), <ns>/automerge/diagnostics (DiagnosticArray:
            counters, lag behind the sensor, scans processed without their IMU samples).

The node is an adapter: scans and IMU samples go through
automerge_core.link.sync.SensorSync (the stamp order `automerge merge` uses, so
the keyframes equal the offline ones), then automerge_core.agent.AgentPipeline;
what is sent, acknowledged and re-sent is automerge_core.link.outbox.Outbox; descriptors
and geometry go out in the wire encoding of ``wire.*`` (automerge_core.link.wire).
Parameters: automerge_core.node_config.AgentNodeConfig (this node's own) and
automerge_core.agent.AgentConfig (the pipeline's), both in config/agent.yaml.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import sys
import threading
import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Odometry, Path
import rclpy
from rclpy.node import Node
from sensor_msgs.msg import Imu, PointCloud2
from tf2_msgs.msg import TFMessage  # ROS's, or msgs/tf2_msgs where the install has none

from automerge_core.agent.pipeline import AgentConfig, AgentPipeline
from automerge_core.errors import ConfigError, InputError
from automerge_core.link.auth import descriptor_tag, load_keys
from automerge_core.link.budget import DESCRIPTOR, GEOMETRY, SendBudget
from automerge_core.link.outbox import Outbox
from automerge_core.link.segment_ids import check_agent_id
from automerge_core.link.sync import SensorSync
from automerge_core.link.wire import GEOMETRY_ENCODINGS
from automerge_core.node_config import AgentNodeConfig
from automerge_core.types import Keyframe, Scan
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
    T_to_transform,
    cloud_to_scan,
    descriptor_fields,
    geometry_to_msg,
    imu_to_sample,
    keyframe_to_msg,
    ns_to_stamp,
    pose_to_T,
    serialized_size,
)
from automerge_ros.params import declare_config, reject_unknown_parameters
from automerge_ros.runtime import run_node



def _exclusive(callback):
    """Run a callback under the node's state lock, ahead of the scan thread's next scan:
    the scan thread takes the lock again at once after each scan, and a plain lock would
    let it keep the lock through a backlog while the server's messages wait (the scan
    thread lets go while ``_lock_wanted`` counts a waiting callback; see AgentNode)."""
    @functools.wraps(callback)
    def locked(self, *args):
        with self._lock_wanted_guard:
            self._lock_wanted += 1
        self._lock.acquire()
        with self._lock_wanted_guard:
            self._lock_wanted -= 1
        try:
            return callback(self, *args)
        finally:
            self._lock.release()
    return locked


class AgentNode(Node):
    def __init__(self) -> None:
        super().__init__("automerge_agent")
        self.params: AgentNodeConfig = declare_config(self, AgentNodeConfig)
        self.config: AgentConfig = declare_config(self, AgentConfig)
        reject_unknown_parameters(self)
        p = self.params
        ns = self.get_namespace().strip("/")
        self.agent_id = check_agent_id(p.agent_id or ns.replace("/", "_") or "agent", ros_name=True)
        self.pipeline = AgentPipeline(self.config, self.agent_id)
        self.outbox = Outbox(p.outbox, self.pipeline)
        # Everything for the server goes through the budget (at once when there is none).
        self.budget = SendBudget(p.budget, time.monotonic())
        # A replay (reliable) is never shed: every scan of the bag, as offline.
        self.sync = SensorSync(dataclasses.replace(p.sync, shed_load=p.sync.shed_load and not p.sensors_reliable))
        self.key: bytes | None = None
        if p.auth.keys_file:
            keys = load_keys(p.auth.keys_file)
            if self.agent_id not in keys:
                raise ConfigError(f"{p.auth.keys_file} has no key for agent {self.agent_id!r}")
            self.key = keys[self.agent_id]
        prefix = f"{ns}/" if ns else ""
        self.odom_frame, self.sensor_frame = f"{prefix}odom", f"{prefix}lidar"

        self.pub_odom = self.create_publisher(Odometry, "odom", 10)
        self.pub_desc = self.create_publisher(SubmapDescriptor, "/automerge/descriptors", qos.DESCRIPTORS)
        self.pub_geom = self.create_publisher(KeyframeGeometry, "/automerge/geometry", qos.GEOMETRY)
        self.pub_global = self.create_publisher(PoseStamped, "global_pose", 10)
        self.pub_path = self.create_publisher(Path, "global_path", qos.CORRECTIONS)
        self.pub_diag = self.create_publisher(DiagnosticArray, "automerge/diagnostics", 10)
        self.pub_tf = self.create_publisher(TFMessage, "/tf", qos.TF)

        # Two threads. The scan thread (``_scan_loop``, a plain thread) takes the scans
        # from their subscription and registers them, one at a time. The executor's one
        # thread runs everything else, all of it short: the IMU poll, the server's
        # messages and the timers. Scans used to be executor callbacks on a
        # MultiThreadedExecutor, whose Python wait loop (rclpy of Jazzy, before
        # ros2/rclpy#1547) re-offers a task that waits in its thread pool and returns at
        # once while any does: while a scan registered, that loop took about as much CPU as
        # the registration itself. The pipeline and outbox are shared by the two threads
        # (self._lock; the server's messages wait at most one scan, see _exclusive); the
        # sync is shared with the IMU poll (self._sync_lock, held briefly), so IMU samples
        # are taken while a scan registers.
        self._lock = threading.RLock()
        self._lock_wanted = 0  # executor callbacks waiting for self._lock (the scan thread yields to them)
        self._lock_wanted_guard = threading.Lock()
        self._sync_lock = threading.Lock()
        # Scans and IMU samples are taken from their queues, not delivered one callback each
        # (at 200-400 Hz every IMU delivery woke the executor, whose Python wait loop then took
        # a third of a core per agent). The subscriptions live on a helper node that no
        # executor spins (same context, same namespace and remappings). A 20 Hz timer takes
        # the IMU samples that queued (imu_poll_period_s). With a reliable replay the scan
        # thread takes the next scan when it is ready for one, so a backlog waits in the
        # subscription's queue and throttles the player. With a live driver (best effort,
        # shedding on) the timer also takes every queued scan into the sync at once: a
        # best-effort queue that overflows drops its oldest scans in a block, and that gap
        # lost the odometry in a fast turn, where the sync sheds evenly
        # (sync.max_waiting_scans) and never while the odometry recovers.
        self._input_node = rclpy.create_node(f"{self.get_name()}_input", namespace=self.get_namespace(),
                                             context=self.context, start_parameter_services=False)
        self._points_sub = self._input_node.create_subscription(
            PointCloud2, "points", lambda _msg: None,
            qos.PLAYBACK if p.sensors_reliable else qos.sensor(p.points_queue_depth))
        self._imu_sub = self._input_node.create_subscription(
            Imu, "imu", lambda _msg: None, qos.PLAYBACK if p.sensors_reliable else qos.sensor(p.imu_queue_depth))
        self.create_timer(p.imu_poll_period_s, self._poll_imu)
        self.create_subscription(AgentCorrection, "automerge/correction", self._on_correction, qos.CORRECTIONS)
        self.create_subscription(KeyframeGeometryRequest, "/automerge/geometry_requests", self._on_geometry_request,
                                 qos.GEOMETRY)
        self.create_subscription(DescriptorAck, "automerge/acks", self._on_ack, qos.CORRECTIONS)
        self.create_subscription(MergeStatus, "/automerge/status", self._on_server_alive, qos.STATUS)
        self.create_timer(1.0, self._on_timer)
        if p.budget.enabled:  # what waits for the budget goes out as the bucket refills
            self.create_timer(0.05, self._release)
        # Wakes the scan thread early (it looks for new scans every _SCAN_POLL_S anyway,
        # _IDLE_POLL_S when idle): the IMU poll once a waiting scan may have its samples, the
        # timer for wall-clock rules.
        self._take_lock = threading.Lock()  # one scan taken at a time (the scan thread, the IMU poll)
        self._take_eagerly = not p.sensors_reliable and self.sync.config.shed_load
        self._wake_scans = threading.Event()
        self._stop_scans = threading.Event()

        self.corrections: dict[str, tuple[int, str, np.ndarray]] = {}  # segment -> (revision, map frame, T)
        self.rejected: dict[str, int] = {}
        self.geometry_as_pointcloud2 = 0  # requested sub-maps the compact encoding could not hold
        self._last_warn: dict[str, float] = {}
        self._last_scan_wall: float | None = None  # when the scan thread last took a scan
        self._last_processed_wall = 0.0  # when it last finished processing one (under _lock)
        self._lag_s = 0.0
        self._flushed = True
        self._scan_thread = threading.Thread(target=self._scan_loop, name="scans", daemon=True)
        self._scan_thread.start()
        self.get_logger().info(
            f"agent {self.agent_id!r}: descriptor {self.config.descriptor.model}, "
            f"keyframes every {self.config.keyframe.spacing_m} m, sensors "
            f"{'reliable (replay)' if p.sensors_reliable else 'best effort (live driver)'}")
        if os.environ.get("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp") == "rmw_fastrtps_cpp" and \
                not os.environ.get("FASTRTPS_DEFAULT_PROFILES_FILE"):
            self.get_logger().info(
                "Fast DDS has its default 512 kB shared-memory segments: clouds from a driver on this host "
                "fall back to fragmented UDP and get lost or delayed; set FASTRTPS_DEFAULT_PROFILES_FILE to "
                "config/fastdds_large_data.xml (README, Deployment)")

    # -- input ---------------------------------------------------------------
    def _warn(self, reason: str, text: str) -> None:
        now = time.monotonic()
        if now - self._last_warn.get(reason, -1e9) >= self.params.warn_period_s:  # rate-limited
            self._last_warn[reason] = now
            self.get_logger().warn(text)

    def _reject(self, reason: str, detail: str) -> None:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1
        self._warn(reason, f"skipped input ({reason}, {self.rejected[reason]} so far): {detail}")

    # -- the scan thread ------------------------------------------------------
    # How often a waiting scan thread looks for a new scan [s]: often while scans come (a sweep
    # is 50-200 ms), seldom once none came for a second (a stopped robot, an ended replay: five
    # finished agents polling every 5 ms took a tenth of a core of the demo's two).
    _SCAN_POLL_S, _IDLE_POLL_S = 0.005, 0.05

    def _scan_loop(self) -> None:
        """Register the scans the sync releases, one at a time; take the next scan from the
        subscription only when none is ready (a replay's backlog waits in the subscription,
        as it did when scans were executor callbacks; a live driver's is taken by the IMU
        poll too). Never dies: an unexpected error is logged and the
        loop goes on (the pipeline restarts its segment on an internal error itself)."""
        while not self._stop_scans.is_set():
            try:
                while self._lock_wanted:  # a callback of the executor's waits for the lock: let it go first
                    time.sleep(0.0005)
                if self._drain() or self._take_scan():
                    continue
            except Exception as exc:  # noqa: BLE001 - the thread must outlive any one scan
                self._warn("scan_thread", f"scan thread: {type(exc).__name__}: {exc}")
            streaming = self._last_scan_wall is not None and time.monotonic() - self._last_scan_wall < 1.0
            self._wake_scans.wait(self._SCAN_POLL_S if streaming else self._IDLE_POLL_S)
            self._wake_scans.clear()

    def _take_scan(self) -> bool:
        """Take one scan from the subscription's queue into the sync; False when none queued."""
        sub = self._points_sub
        with self._take_lock:
            with sub.handle:
                try:
                    taken = sub.handle.take_message(sub.msg_type, sub.raw)
                except Exception as exc:  # a cloud that does not deserialize: skipped, counted
                    self._reject("malformed_cloud", str(exc))
                    return True
            if taken is None:
                return False
            self._on_points(taken[0])
        return True

    def _on_points(self, msg: PointCloud2) -> None:
        try:
            scan = cloud_to_scan(msg)
        except (InputError, ValueError, TypeError) as exc:
            self._reject("malformed_cloud", str(exc))
            return
        now = time.monotonic()
        with self._sync_lock:
            self.sync.add_scan(scan, now)
        self._last_scan_wall, self._flushed = now, False

    def _poll_imu(self) -> None:
        if self._take_eagerly:  # a live driver's scans, all into the sync (see __init__)
            for _ in range(self.params.points_queue_depth):
                if not self._take_scan():
                    break
        samples = []
        for m in self._take_queued_imu():
            try:
                samples.append(imu_to_sample(m))
            except (InputError, ValueError) as exc:
                self._reject("malformed_imu", str(exc))
        if not samples:
            return
        now = time.monotonic()
        with self._sync_lock:
            for sample in samples:
                self.sync.add_imu(sample, now)
            waiting = self.sync.waiting_scans
        if waiting:
            self._wake_scans.set()

    def _take_queued_imu(self, limit: int = 20_000) -> list[Imu]:
        """The IMU messages queued since the last poll (rclpy's own take, as its executor
        does it; only this timer takes from the subscription)."""
        out: list[Imu] = []
        sub = self._imu_sub
        with sub.handle:
            for _ in range(limit):
                try:
                    taken = sub.handle.take_message(sub.msg_type, sub.raw)
                except Exception as exc:  # a sample that does not deserialize: skipped, counted
                    self._reject("malformed_imu", str(exc))
                    continue
                if taken is None:
                    break
                out.append(taken[0])
        return out

    def _drain(self, force: bool = False) -> bool:
        """Process the next scan the sync releases (with the IMU samples before it); True
        when it processed one. One scan per call leaves the lock free in between for the
        server's messages. The pop and the processing hold the node's lock together, so
        the timer's forced flush and the scan thread never process scans out of order.
        Forced (the stream went idle, a stop): everything waiting."""
        with self._lock:
            now = time.monotonic()
            with self._sync_lock:
                self.sync.hold_shedding = not self.pipeline.odometry_steady  # no lag shedding in a recovery
                items = self.sync.flush() if force else self.sync.pop(now, max_scans=1)
                self._lag_s = self.sync.lag_s(now)
                events = self.sync.take_events()
            for event in events:
                self._report(event)
            for item in items:
                if isinstance(item, Scan):
                    self._process_scan(item)
                else:
                    self.pipeline.add_imu(item)
            processed = any(isinstance(item, Scan) for item in items)
            if processed:
                self._last_processed_wall = time.monotonic()
        return processed

    def _report(self, event) -> None:
        """A sync event, reported at once (warning and diagnostics), not only counted."""
        if event.kind == "scan_without_imu":
            self._warn("scan_without_imu", f"scan {event.stamp_ns} processed without its IMU samples "
                       f"({event.reason}; {event.count} so far): the IMU is silent")
            self._publish_diagnostics()
        elif event.kind == "shedding":
            self._warn("shedding", f"{event.lag_s:.1f} s behind the sensor: skipping every other scan "
                       f"until caught up ({event.count} shed so far)")
        elif event.kind == "caught_up":
            self.get_logger().info(f"caught up with the sensor ({event.count} scans shed)")

    def _process_scan(self, scan: Scan) -> None:
        try:
            keyframes = self.pipeline.add_scan(scan)
        except InputError as exc:  # the pipeline counts its own skips; this is a last guard
            self._reject("rejected_scan", str(exc))
            return
        if not self.pipeline.last_skip_reason:  # a skipped scan has no pose of its own
            self._publish_odometry(scan.stamp_ns)
        self._send(keyframes)

    # -- output --------------------------------------------------------------
    def _send(self, keyframes: list[Keyframe]) -> None:
        for kf in self.outbox.add(keyframes):
            self._publish_descriptor(kf)
        if keyframes:
            self._publish_path()

    def _publish_descriptor(self, kf: Keyframe) -> None:
        """Queue a keyframe's descriptor for the server (published when the budget allows)."""
        msg = keyframe_to_msg(kf, self.agent_id, self.odom_frame, self.params.wire.descriptor_encoding)
        if self.key is not None:
            msg.hmac = list(descriptor_tag(self.key, **descriptor_fields(msg)))
        now = time.monotonic()
        # the re-send clock starts when it is queued: a keyframe waiting for the budget is not
        # due again (and a copy queued twice is dropped by the budget)
        self.outbox.mark_sent(kf, now)
        self.budget.offer(DESCRIPTOR, (kf.segment_id, kf.index), (kf, msg), serialized_size(msg), now)
        self._release()

    @_exclusive
    def _release(self, everything: bool = False) -> None:
        """Publish what the budget lets go now (all that waits when stopping): descriptors
        first, then geometry."""
        now = time.monotonic()
        for kind, item in self.budget.release(now, everything):
            if kind == DESCRIPTOR:
                kf, msg = item
                self.pub_desc.publish(msg)
                self.outbox.mark_sent(kf, now)
            else:
                self.pub_geom.publish(item)

    def _publish_odometry(self, stamp_ns: int) -> None:
        """Odometry and /tf (odom -> lidar) for every registered scan; once the server has
        placed the segment, also its global pose and map -> odom."""
        T = self.pipeline.T_odom_sensor
        odom = Odometry()
        odom.header.stamp = ns_to_stamp(stamp_ns)
        odom.header.frame_id = self.odom_frame
        odom.child_frame_id = self.sensor_frame
        odom.pose.pose = T_to_pose(T)
        self.pub_odom.publish(odom)
        transforms = [T_to_transform(T, self.odom_frame, self.sensor_frame, odom.header.stamp)]
        correction = self.corrections.get(self.pipeline.segment_id)
        if correction is not None:
            _, map_frame, T_map_odom = correction
            pose = PoseStamped()
            pose.header.stamp = odom.header.stamp
            pose.header.frame_id = map_frame
            pose.pose = T_to_pose(T_map_odom @ T)
            self.pub_global.publish(pose)
            transforms.append(T_to_transform(T_map_odom, map_frame, self.odom_frame, odom.header.stamp))
        self.pub_tf.publish(TFMessage(transforms=transforms))

    def _publish_path(self) -> None:
        segment = self.pipeline.segment_id
        correction = self.corrections.get(segment)
        if correction is None:
            return
        _, map_frame, T_map_odom = correction
        path = Path()
        path.header.frame_id = map_frame
        path.header.stamp = self.get_clock().now().to_msg()
        for kf in self.outbox.keyframes.get(segment, []):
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
            kf = self.outbox.find(msg.segment_id, int(index))
            stamp_ns = kf.stamp_ns if kf else 0
            out = geometry_to_msg(points, self.agent_id, msg.segment_id, int(index), stamp_ns, self.sensor_frame,
                                  self.params.wire)
            if out.encoding != GEOMETRY_ENCODINGS[self.params.wire.geometry_encoding]:  # too wide for int16
                self.geometry_as_pointcloud2 += 1
                self._warn("geometry_as_pointcloud2", f"sub-map {msg.segment_id}:{index} does not fit "
                           f"{self.params.wire.geometry_encoding} at {self.params.wire.geometry_resolution_m} m: "
                           f"sent as PointCloud2 ({self.geometry_as_pointcloud2} so far)")
            self.budget.offer(GEOMETRY, (msg.segment_id, int(index)), out, serialized_size(out), time.monotonic())
        self._release()

    @_exclusive
    def _on_ack(self, msg: DescriptorAck) -> None:
        if msg.agent_id != self.agent_id:
            return
        n = min(len(msg.segment_ids), len(msg.contiguous_until), len(msg.first_stamp_ns))
        if n != len(msg.segment_ids):
            self._reject("malformed_ack", "array lengths differ")
        resend = self.outbox.on_ack(msg.segment_ids[:n], msg.contiguous_until[:n], msg.first_stamp_ns[:n],
                                    time.monotonic())
        for old, new in self.outbox.renamed:
            self.get_logger().warn(f"segment id {old!r} is held by the server from an earlier run: "
                                   f"this run's data moves to {new!r}")
            self.corrections.pop(old, None)
        self.outbox.renamed.clear()
        for kf in resend:
            self._publish_descriptor(kf)

    def _on_server_alive(self, msg: MergeStatus) -> None:
        del msg
        with self._lock:
            self.outbox.server_alive(time.monotonic())

    # -- housekeeping ----------------------------------------------------------
    @_exclusive
    def _on_timer(self) -> None:
        now = time.monotonic()
        # Idle: neither a scan nor an IMU sample for idle_flush_s (a player held back by a slow
        # IMU reader sends no scans meanwhile, but the stream has not ended), and no scan
        # processed meanwhile: a scan the odometry takes seconds over (a fast turn's
        # re-registrations, 5 s on the demo's seg_02) holds the next one in the subscription's
        # queue, which is a backlog, not an idle stream. (This timer runs under the lock the
        # scan thread holds while it processes, so it sees the end of a long scan.) Flushing
        # there closed the open sub-maps mid-drive, and the keyframes differed from offline.
        with self._sync_lock:
            last_input = max(self._last_scan_wall or 0.0, self.sync.last_imu_arrival_s or 0.0,
                             self._last_processed_wall)
        idle = self._last_scan_wall is not None and now - last_input > self.params.idle_flush_s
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
                f"{self.outbox.sent()} keyframes sent, {self.sync.stats['scans_without_imu']} scans without IMU, "
                f"{self.sync.stats['scans_shed']} shed")
        elif self.sync.waiting_scans:
            self._wake_scans.set()  # wall-clock rules (a silent IMU) are judged in the scan thread
        for kf in self.outbox.due(now):
            self._publish_descriptor(kf)
        self._publish_diagnostics()

    @_exclusive
    def _publish_diagnostics(self) -> None:
        now = time.monotonic()
        counters: dict[str, object] = dict(self.pipeline.stats)
        counters.update({f"node_{k}": v for k, v in self.rejected.items()})
        counters["keyframes_sent"] = self.outbox.sent()
        counters["geometry_sent_as_pointcloud2"] = self.geometry_as_pointcloud2
        counters["keyframes_unacked"] = self.outbox.unacked()
        counters.update({f"link_{k}": v for k, v in self.outbox.counters.items()})
        since_ack = self.outbox.since_ack_s(now)
        counters["link_since_ack_s"] = "none" if since_ack is None else f"{since_ack:.1f}"
        with self._sync_lock:
            counters.update(self.sync.stats)
            counters["scans_waiting_for_imu"] = self.sync.waiting_scans
        counters["imu_sync_timeouts"] = counters["scans_without_imu"]  # the name of earlier versions
        counters["lag_s"] = f"{self._lag_s:.2f}"  # seconds behind the sensor
        # what went to the server [bytes/s over the last 10 s; bytes in all], and what waits for the budget
        for kind, meter in self.budget.sent.items():
            counters[f"sent_{kind}_bytes_per_s"] = f"{meter.rate_bps(now):.0f}"
            counters[f"sent_{kind}_bytes"] = meter.total_b
            counters[f"budget_waiting_{kind}"] = self.budget.waiting(kind)
            counters[f"budget_max_wait_{kind}_s"] = f"{self.budget.max_wait_of(kind):.2f}"
        counters["budget_bytes_per_s"] = f"{self.params.budget.bytes_per_s:.0f}"  # 0: none
        counters["budget_waiting_bytes"] = self.budget.waiting_bytes()
        counters["budget_oldest_wait_s"] = f"{self.budget.oldest_wait_s(now):.1f}"
        counters["budget_max_wait_s"] = f"{self.budget.max_wait_s:.1f}"
        # 1 once the stream went idle and every pending keyframe was sent (a replay is done).
        counters["stream_flushed"] = int(self._flushed and self._last_scan_wall is not None)
        problems = [k for k, bad in (("skipped input", self.rejected),
                                     ("scans without IMU", counters["scans_without_imu"]),
                                     ("behind the sensor", self._lag_s > self.params.sync.max_lag_s)) if bad]
        status = DiagnosticStatus(name=f"automerge_agent/{self.agent_id}", hardware_id=self.agent_id)
        status.level = DiagnosticStatus.WARN if problems else DiagnosticStatus.OK
        status.message = ", ".join(problems) or "ok"
        status.values = [KeyValue(key=str(k), value=str(v)) for k, v in sorted(counters.items())]
        diag = DiagnosticArray()
        diag.header.stamp = self.get_clock().now().to_msg()
        diag.status = [status]
        self.pub_diag.publish(diag)

    def close(self) -> None:
        """Clean stop (SIGINT/SIGTERM): send the keyframes whose sub-maps were still open."""
        self._stop_scans.set()
        self._scan_thread.join(timeout=10.0)  # it finishes the scan it holds
        with self._lock:
            self._close_locked()

    def _close_locked(self) -> None:
        try:
            self._drain(force=True)
            pending = self.pipeline.flush()
            self._send(pending)
            waiting = self.budget.waiting(DESCRIPTOR) + self.budget.waiting(GEOMETRY)
            self._release(True)  # everything that waits
            if pending or waiting:
                self.get_logger().info(f"stopping: sent {len(pending)} unfinished keyframe(s)")
                # reliable delivery happens in the background: give it a moment before the history goes
                deadline = time.monotonic() + 2.0
                while time.monotonic() < deadline:
                    rclpy.spin_once(self, timeout_sec=0.1)
        except Exception as exc:  # stopping must never hang or trace back
            self.get_logger().error(f"could not send the unfinished keyframes: {exc}")

    def destroy_node(self) -> None:
        self._stop_scans.set()
        if self._scan_thread.is_alive() and self._scan_thread is not threading.current_thread():
            self._scan_thread.join(timeout=10.0)
        self._input_node.destroy_node()
        super().destroy_node()


def main(args: list[str] | None = None) -> int:
    return run_node(AgentNode, args)  # one executor thread; scans have their own (AgentNode._scan_loop)


if __name__ == "__main__":
    sys.exit(main())
