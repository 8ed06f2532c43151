"""`automerge_server`: the merge server as a ROS 2 node.

    automerge_server --ros-args --params-file config/server.yaml -p store_path:=/var/lib/automerge/server.db

Subscribes  /automerge/descriptors (SubmapDescriptor, reliable transient-local),
            /automerge/geometry (KeyframeGeometry answers).
Publishes   /automerge/geometry_requests (only for keyframes it must verify),
            /<agent>/automerge/correction (AgentCorrection, one per segment),
            /<agent>/automerge/acks (DescriptorAck: what it holds of the agent, every update),
            /automerge/status (MergeStatus),
            /automerge/merged_map (PointCloud2: the largest cluster's verified sub-maps),
            /automerge/diagnostics (DiagnosticArray: per robot bytes per second received,
            keyframes held, sub-maps asked and waited for, seconds since it was heard),
            /automerge/loop_closures (std_msgs/String, JSON ledger of closures; only while
            someone subscribes: at city scale it is large).
Service     /automerge/save_results (SaveResults): write the offline outputs.

The node is an adapter around automerge_core.server.merge_server.MergeServer; the store file
makes it restartable with nothing lost. Each descriptor's agent_id must be its
segment's agent; with ``auth.require_hmac`` its HMAC must verify with that
agent's key (automerge_core.link.auth). Descriptors and geometry arrive in any wire
encoding (automerge_core.link.wire: float32 or compact descriptors, PointCloud2 or
compressed points); the server compares the decoded float32 values. What fails is
dropped and counted by reason.
"""

from __future__ import annotations

import json
import sys
import time
from collections import deque
from pathlib import Path

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.node import Node
from rclpy.exceptions import InvalidTopicNameException
from rclpy.publisher import Publisher
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import String

from automerge_core.link.auth import load_keys, verify_tag
from automerge_core.link.budget import RateMeter
from automerge_core.link.segment_ids import agent_of as _agent_of
from automerge_core.link.validate import Rejection
from automerge_core.errors import InputError
from automerge_core.eval.report import write_outputs
from automerge_core.offline.merge import build_outputs, cluster_map
from automerge_core.node_config import ServerNodeConfig
from automerge_core.server.merge_server import MergeResult, MergeServer, ServerConfig
from automerge_core.view.foxglove import MergeView
from automerge_msgs.msg import (
    AgentCorrection,
    DescriptorAck,
    KeyframeGeometry,
    KeyframeGeometryRequest,
    MergeStatus,
    SubmapDescriptor,
)
from automerge_msgs.srv import SaveResults
from automerge_ros import qos
from automerge_ros.conversions import (
    T_to_pose,
    descriptor_fields,
    msg_to_geometry,
    msg_to_keyframe,
    points_to_cloud,
    serialized_size,
)
from automerge_ros.params import declare_config, reject_unknown_parameters
from automerge_ros.runtime import run_node


class ServerNode(Node):
    def __init__(self) -> None:
        super().__init__("automerge_server")
        self.params: ServerNodeConfig = declare_config(self, ServerNodeConfig)
        self.config: ServerConfig = declare_config(self, ServerConfig)
        reject_unknown_parameters(self)
        p = self.params
        self.store_path = p.store_path or None
        self.out_dir = p.out_dir
        self.request_timeout_s = p.geometry_request_timeout_s
        self.map_frame_prefix = p.map_frame_prefix
        self.server = MergeServer(self.config, store_path=self.store_path)
        self._views: list[MergeView] = []  # the MCAP file's and the live view's, each on its own context
        self._live_view: MergeView | None = None
        self._live_view_ns = 0  # when the live view last got a snapshot [ns, node clock]
        self._view_s: deque[float] = deque(maxlen=10_000)  # durations of the Foxglove snapshots [s]
        self._sinks: list = []
        if p.record_mcap or p.view.enabled:
            import foxglove

            from automerge_core.view.foxglove import record, serve_live

            if p.record_mcap:
                ctx = foxglove.Context()
                self._sinks.append(record(p.record_mcap, ctx))
                self._views.append(MergeView(ctx, p.view, p.map_frame_prefix))
            if p.view.enabled:
                live, view = serve_live(p.view, foxglove.Context())
                view.frame_prefix = p.map_frame_prefix
                self._sinks.append(live)
                self._views.append(view)
                self.get_logger().info(f"Foxglove live view on ws://{p.view.host}:{live.port}")
                # A client that connects (or subscribes to a new cluster's map) after the merge
                # settled would see nothing until the next change: the live view repeats the
                # latest snapshot while nothing changes (not the MCAP file: it keeps each once).
                self._live_view = view
                self.create_timer(max(2.0, p.view.map_period_s), self._refresh_live_view)
        auth = self.config.auth
        self.keys = load_keys(auth.keys_file) if auth.require_hmac else None

        self.pub_status = self.create_publisher(MergeStatus, "/automerge/status", qos.STATUS)
        self.pub_requests = self.create_publisher(KeyframeGeometryRequest, "/automerge/geometry_requests", qos.GEOMETRY)
        self.pub_ledger = self.create_publisher(String, "/automerge/loop_closures", qos.STATUS)
        self.pub_map = self.create_publisher(PointCloud2, "/automerge/merged_map", qos.STATUS)
        self.pub_diag = self.create_publisher(DiagnosticArray, "/automerge/diagnostics", 10)
        self.create_subscription(SubmapDescriptor, "/automerge/descriptors", self._on_descriptor, qos.DESCRIPTORS)
        self.create_subscription(KeyframeGeometry, "/automerge/geometry", self._on_geometry, qos.GEOMETRY)
        self.create_service(SaveResults, "/automerge/save_results", self._on_save)
        self.create_timer(p.update_period_s, self._on_timer)
        if p.map_period_s > 0:
            self.create_timer(p.map_period_s, self._publish_map)
        if p.diagnostics_period_s > 0:
            self.create_timer(p.diagnostics_period_s, self._publish_diagnostics)

        self._correction_pubs: dict[str, Publisher | None] = {}
        self._ack_pubs: dict[str, Publisher | None] = {}
        self._requested: dict[tuple[str, int], float] = {}
        self._dirty = True
        self._rejected: dict[str, int] = {}  # node-level rejections by reason
        self._bytes: dict[str, dict[str, int]] = {}  # segment -> serialized bytes received per kind
        self._rates: dict[str, dict[str, RateMeter]] = {}  # agent -> kind -> bytes per second received
        self._heard: dict[str, float] = {}  # agent -> monotonic time of its last message
        # for the report's timeline (bounded: one float per keyframe, the last 10,000 updates)
        self._arrived: dict[str, dict[int, float]] = {}
        self._overlap_events: dict[str, dict] = {}
        self._update_s: deque[float] = deque(maxlen=10_000)
        self.result: MergeResult | None = None
        self.get_logger().info(
            f"merge server up (store: {self.store_path or 'in memory'}; "
            f"descriptor HMAC {'required, ' + str(len(self.keys)) + ' agent keys' if self.keys else 'off'})")

    def _reject(self, reason: str, detail: str, what: str = "descriptor") -> None:
        self._rejected[reason] = self._rejected.get(reason, 0) + 1
        self._dirty = True  # the status reports the count
        self.get_logger().warn(f"rejected {what} ({reason}): {detail}", throttle_duration_sec=5.0)

    def _on_descriptor(self, msg: SubmapDescriptor) -> None:
        try:
            kf = msg_to_keyframe(msg, self.server.limits)
        except Rejection as exc:  # a compact descriptor that does not decode: counted by its reason
            self._reject(exc.reason, f"from {msg.agent_id!r}: {exc}")
            return
        except (ValueError, InputError) as exc:
            self._reject("malformed", f"from {msg.agent_id!r}: {exc}")
            return
        # A segment belongs to the agent named before its '#': nobody speaks for another robot.
        if msg.agent_id != _agent_of(kf.segment_id):
            self._reject("agent_mismatch", f"agent {msg.agent_id!r} sent segment {kf.segment_id!r}")
            return
        if self.keys is not None:
            key = self.keys.get(msg.agent_id)
            if key is None:
                self._reject("no_key", f"agent {msg.agent_id!r} has no key")
                return
            if not verify_tag(key, bytes(msg.hmac), **descriptor_fields(msg)):
                self._reject("bad_hmac", f"{kf.segment_id}:{kf.index} from {msg.agent_id!r}")
                return
        before = self.server.stats.get("duplicates", 0)
        if self.server.add_keyframe(kf):
            self._count_bytes(kf.segment_id, "descriptor", serialized_size(msg))
            self._arrived.setdefault(kf.segment_id, {})[int(kf.index)] = time.time()
            self._dirty = True
        elif self.server.stats.get("duplicates", 0) == before:  # a duplicate is a re-send, not an error
            self.get_logger().warn(f"rejected keyframe {kf.segment_id}:{kf.index} from {msg.agent_id!r}",
                                   throttle_duration_sec=5.0)
            self._dirty = True

    def _on_geometry(self, msg: KeyframeGeometry) -> None:
        key = (msg.segment_id, int(msg.keyframe_index))
        if key not in self._requested:
            return
        try:
            points = msg_to_geometry(msg, self.server.limits)
        except Rejection as exc:  # asked again after the request timeout
            self._reject(exc.reason, f"{key}: {exc}", "geometry")
            return
        except (InputError, ValueError) as exc:
            self._reject("malformed_geometry", f"{key}: {exc}", "geometry")
            return
        self.server.add_geometry(msg.segment_id, int(msg.keyframe_index), points)
        self._count_bytes(msg.segment_id, "geometry", serialized_size(msg))
        del self._requested[key]
        self._dirty = True
        if not self._requested:
            # everything asked for is here: verify now rather than at the next period (a robot
            # waits for its first correction through this round trip)
            self._on_timer()
        elif self.params.geometry_max_outstanding:
            self._request_geometry()  # a slot of this robot is free: ask for the next one

    def _count_bytes(self, segment: str, kind: str, n: int) -> None:
        """Serialized bytes and messages per segment and kind (the report's bytes_received)."""
        per = self._bytes.setdefault(segment, {"descriptor": 0, "geometry": 0, "descriptor_messages": 0,
                                                "geometry_messages": 0})
        per[kind] += int(n)
        per[f"{kind}_messages"] += 1
        agent, now = _agent_of(segment), time.monotonic()
        meters = self._rates.setdefault(agent, {"descriptor": RateMeter(), "geometry": RateMeter()})
        meters[kind].add(n, now)
        self._heard[agent] = now

    def _request_geometry(self) -> None:
        """Ask the agents for the sub-maps the verifications wait for, the most valuable
        first, at most ``geometry_max_outstanding`` per robot at a time (the others are asked
        as answers come in; a request unanswered for ``geometry_request_timeout_s`` is asked
        again and still counts as outstanding)."""
        now = time.monotonic()
        cap = self.params.geometry_max_outstanding
        needed = self.server.needed_geometry()  # the most valuable first
        # what no verification waits for any more is not outstanding (its answer is not used)
        keep = set(needed)
        self._requested = {k: t for k, t in self._requested.items() if k in keep}
        wanted: dict[str, list[int]] = {}
        outstanding = self._outstanding_by_agent()
        for segment, index in needed:
            asked = self._requested.get((segment, index))
            agent = _agent_of(segment)
            if asked is None:
                if cap and outstanding.get(agent, 0) >= cap:
                    continue  # this robot is still busy with more valuable ones
                outstanding[agent] = outstanding.get(agent, 0) + 1
            elif now - asked <= self.request_timeout_s:
                continue
            # new, or a lost request or answer: ask (again)
            wanted.setdefault(segment, []).append(int(index))
            self._requested[(segment, index)] = now
        for segment, indices in wanted.items():
            req = KeyframeGeometryRequest()
            req.header.stamp = self.get_clock().now().to_msg()
            req.agent_id = _agent_of(segment)
            req.segment_id = segment
            req.keyframe_indices = indices
            self.pub_requests.publish(req)

    def _on_timer(self) -> None:
        if self._dirty:
            self._dirty = False
            t0 = time.perf_counter()
            self.result = r = self.server.update(self.params.update_verify_budget_s)
            self._update_s.append(time.perf_counter() - t0)
            # the deferred rest at the next tick, and the overlaps that waited for growth: when
            # the robots stop nothing else triggers an update, the status looked settled and
            # a save's one-shot update kept stand-ins (demo seed 1, order 22: 30 cm off)
            self._dirty = self._dirty or r.needs_update
            self._note_overlaps(r)
            self._publish_corrections(r)
            self._publish_status(r)
            if self._views:  # after the corrections: the robots never wait for the view
                t1 = time.perf_counter()
                now_ns = self.get_clock().now().nanoseconds
                for view in self._views:
                    view.snapshot(r, self.server.geometry, now_ns)
                self._live_view_ns = now_ns
                self._view_s.append(time.perf_counter() - t1)
        self._request_geometry()  # after the update: it names what is needed (also right after a restart)
        self._publish_acks()  # every tick, also unchanged: an agent re-sends only against a fresh ack

    def _refresh_live_view(self) -> None:
        now_ns = self.get_clock().now().nanoseconds
        if self._live_view is not None and self.result is not None and (now_ns - self._live_view_ns) * 1e-9 >= 2.0:
            self._live_view.snapshot(self.result, self.server.geometry, now_ns)
            self._live_view_ns = now_ns

    def _note_overlaps(self, r: MergeResult) -> None:
        """When each overlap was first hypothesised and first accepted (wall s), and with how
        many matches: where a robot's time to merge goes (the demo's report)."""
        now = time.time()
        for o, h in zip(r.overlaps, r.matches):
            ev = self._overlap_events.setdefault(f"{o.seg_a}|{o.seg_b}|{o.direction}", {"seen_wall_s": now})
            if o.accepted and "accepted_wall_s" not in ev:
                ev.update(accepted_wall_s=now, accepted_matches=o.num_matches, accepted_length_m=round(o.length_m, 1),
                          last_keyframe=[int(h.idx_a.max()), int(h.idx_b.max())])

    def timeline(self) -> dict:
        """Keyframe arrivals, overlap events and update durations, for the report."""
        def summary(durations) -> dict:
            d = np.array(durations) if durations else np.zeros(1)
            return {"count": len(durations or []), "p50_s": round(float(np.median(d)), 3),
                    "p95_s": round(float(np.percentile(d, 95)), 3), "max_s": round(float(d.max()), 3)}

        out = {"keyframe_arrival_wall_s": {s: [a[i] for i in sorted(a)] for s, a in self._arrived.items()},
               "overlaps": self._overlap_events, "updates": summary(self._update_s)}
        if self._views:
            out["view_snapshots"] = summary(self._view_s)  # the Foxglove snapshots after each update
        return out

    def _outstanding_by_agent(self) -> dict[str, int]:
        """Sub-maps asked of each robot and not yet received."""
        out: dict[str, int] = {}
        for segment, _ in self._requested:
            out[_agent_of(segment)] = out.get(_agent_of(segment), 0) + 1
        return out

    def _publish_diagnostics(self) -> None:
        """Per robot, for an operator on any host: bytes per second received (last 10 s) and in
        all, keyframes held, sub-maps asked and not yet in, seconds since it was last heard."""
        now = time.monotonic()
        agents = sorted(set(self._rates) | {_agent_of(s) for s in self.server.known_segments()})
        asked = self._outstanding_by_agent()
        held: dict[str, int] = {}
        for segment in self.server.known_segments():
            held[_agent_of(segment)] = held.get(_agent_of(segment), 0) + int(self.server.num_keyframes(segment))
        diag = DiagnosticArray()
        diag.header.stamp = self.get_clock().now().to_msg()
        for agent in agents:
            meters = self._rates.get(agent, {})
            values: dict[str, object] = {"keyframes_held": held.get(agent, 0),
                                         "geometry_outstanding": asked.get(agent, 0)}
            for kind in ("descriptor", "geometry"):
                meter = meters.get(kind)
                values[f"received_{kind}_bytes_per_s"] = f"{meter.rate_bps(now):.0f}" if meter else "0"
                values[f"received_{kind}_bytes"] = meter.total_b if meter else 0
            heard = self._heard.get(agent)
            values["since_heard_s"] = "none" if heard is None else f"{now - heard:.1f}"
            status = DiagnosticStatus(name=f"automerge_server/{agent}", hardware_id=agent)
            # asked for sub-maps and silent for two request timeouts: its link (or the robot) is down
            waiting = bool(asked.get(agent)) and (heard is None or now - heard > 2 * self.request_timeout_s)
            status.level = DiagnosticStatus.WARN if waiting else DiagnosticStatus.OK
            status.message = "asked for sub-maps, not heard" if waiting else "ok"
            status.values = [KeyValue(key=k, value=str(v)) for k, v in sorted(values.items())]
            diag.status.append(status)
        diag.status.append(self._update_status())
        self.pub_diag.publish(diag)

    def _update_status(self) -> DiagnosticStatus:
        """The server's own row (no hardware id): how long its updates take (the last, and the
        95th percentile of the last 100) and what the last deferred to the next (its
        registration budget, update_verify_budget_s)."""
        status = DiagnosticStatus(name="automerge_server/updates", hardware_id="")
        recent = list(self._update_s)[-100:]
        r = self.result
        values = {"updates": len(self._update_s),
                  "last_update_s": f"{recent[-1]:.3f}" if recent else "none",
                  "p95_update_s": f"{np.percentile(recent, 95):.3f}" if recent else "none",
                  "verifications_deferred": r.verifications_deferred if r is not None else 0,
                  "last_icp_s": f"{r.timings_s.get('icp', 0.0):.3f}" if r is not None else "none",
                  "verify_budget_s": self.params.update_verify_budget_s}
        status.level = DiagnosticStatus.OK
        status.message = "verifications deferred to the next update" if values["verifications_deferred"] else "ok"
        status.values = [KeyValue(key=k, value=str(v)) for k, v in sorted(values.items())]
        return status

    def _publish_acks(self) -> None:
        by_agent: dict[str, list[str]] = {}
        for segment in self.server.known_segments():
            by_agent.setdefault(_agent_of(segment), []).append(segment)
        stamp = self.get_clock().now().to_msg()
        for agent, segments in by_agent.items():
            pub = self._agent_pub(self._ack_pubs, DescriptorAck, agent, "acks")
            if pub is None:
                continue
            msg = DescriptorAck()
            msg.header.stamp = stamp
            msg.agent_id = agent
            msg.segment_ids = segments
            msg.contiguous_until = [int(self.server.num_keyframes(s)) for s in segments]
            msg.first_stamp_ns = [int(self.server.first_stamp_ns(s)) for s in segments]
            pub.publish(msg)

    def _agent_pub(self, pubs: dict[str, Publisher | None], msg_type, agent: str, topic: str) -> Publisher | None:
        """The per-agent publisher, or None for an id that makes no valid topic name (never fatal:
        such ids are rejected on arrival, but a store written by an older version may hold one)."""
        if agent not in pubs:
            try:
                pubs[agent] = self.create_publisher(msg_type, f"/{agent}/automerge/{topic}", qos.CORRECTIONS)
            except (InvalidTopicNameException, ValueError) as exc:
                self.get_logger().error(f"no {topic} topic for agent {agent!r}: {exc}")
                pubs[agent] = None
        return pubs[agent]

    def _publish_corrections(self, r: MergeResult) -> None:
        stamp = self.get_clock().now().to_msg()
        for segment, T in r.T_map_odom.items():
            cluster = r.cluster_of[segment]
            msg = AgentCorrection()
            msg.header.stamp = stamp
            # Named after the cluster's anchor (its smallest segment id), which stays the
            # same while the cluster grows, unlike the cluster's index.
            msg.map_frame_id = f"{self.map_frame_prefix}{r.clusters[cluster][0]}"
            msg.header.frame_id = msg.map_frame_id
            msg.agent_id = _agent_of(segment)
            msg.segment_id = segment
            msg.cluster_id = int(cluster)
            msg.t_map_odom = T_to_pose(T)
            msg.revision = int(r.revision)
            msg.merged_with = len(r.clusters[cluster]) - 1
            pub = self._agent_pub(self._correction_pubs, AgentCorrection, msg.agent_id, "correction")
            if pub is not None:
                pub.publish(msg)

    def _publish_status(self, r: MergeResult) -> None:
        segments = sorted(r.cluster_of)
        index = {s: i for i, s in enumerate(segments)}
        msg = MergeStatus()
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.segments = segments
        msg.segment_cluster = [int(r.cluster_of[s]) for s in segments]
        msg.segment_keyframes = [int(self.server.num_keyframes(s)) for s in segments]
        edges = [(a, b, w) for (a, b), w in sorted(r.weights.items()) if a in index and b in index]
        msg.edge_from = [index[a] for a, _, _ in edges]
        msg.edge_to = [index[b] for _, b, _ in edges]
        msg.edge_weight = [float(w) for _, _, w in edges]
        overlap = getattr(r, "overlap_m", {})
        msg.edge_overlap_m = [float(overlap.get((a, b), 0.0)) for a, b, _ in edges]
        msg.closures_accepted = r.stats["closures_accepted"]
        msg.closures_rejected = r.stats["closures_rejected"]
        msg.messages_rejected = int(sum(self._rejected.values()) + sum(self.server.rejected.values()))
        msg.num_clusters = len(r.clusters)
        msg.geometry_pending = len(r.needed_geometry)
        msg.revision = int(r.revision)
        self.pub_status.publish(msg)
        if self.pub_ledger.get_subscription_count():  # at city scale a large message: only when heard
            self.pub_ledger.publish(String(data=json.dumps([c.to_dict() for c in r.closures])))

    def _publish_map(self) -> None:
        """The largest cluster's map, from the sub-maps the server holds (those it verified)."""
        r = self.result
        if r is None or not r.clusters or self.pub_map.get_subscription_count() == 0:
            return
        k = max(range(len(r.clusters)), key=lambda c: (len(r.clusters[c]), -c))
        points = cluster_map(r, k, self.server.geometry)
        stamp_ns = self.get_clock().now().nanoseconds
        self.pub_map.publish(points_to_cloud(points, f"{self.map_frame_prefix}{r.clusters[k][0]}", stamp_ns))

    def _on_save(self, request: SaveResults.Request, response: SaveResults.Response) -> SaveResults.Response:
        out = Path(request.out_dir or self.out_dir)
        try:
            self.result = r = self.server.update()
            outputs = build_outputs(self.server, r)
            outputs.extra["bytes_received"] = self._bytes
            outputs.extra["timeline"] = self.timeline()
            outputs.extra["descriptors_rejected_by_node"] = dict(self._rejected)
            write_outputs(outputs, out)
            response.success, response.message, response.out_dir = True, "written", str(out)
        except Exception as exc:  # a failed save must not take the server down
            self.get_logger().error(f"save_results failed: {exc}")
            response.success, response.message, response.out_dir = False, str(exc), str(out)
        return response

    def close(self) -> None:
        for view in self._views if self.result is not None else []:
            try:  # the last snapshot with the maps, then the file is complete
                view.snapshot(self.result, self.server.geometry, self.get_clock().now().nanoseconds, final=True)
            except Exception as exc:  # closing must not fail
                self.get_logger().error(f"last Foxglove snapshot failed: {exc}")
        for sink in self._sinks:
            (sink.close if hasattr(sink, "close") else sink.stop)()
        self.server.close()


def main(args: list[str] | None = None) -> int:
    return run_node(ServerNode, args)


if __name__ == "__main__":
    sys.exit(main())
