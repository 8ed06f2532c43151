"""The merge on Foxglove channels, one snapshot per server update.

Channels (Foxglove's own schemas, protobuf; the status as JSON), every map frame being
a cluster's (``automerge/map_<anchor>``, the frames the robots' global poses use):

    /automerge/trajectories          foxglove.SceneUpdate   a line strip per segment, coloured by cluster
    /automerge/loop_closures         foxglove.SceneUpdate   accepted (green) and rejected (red) closures
                                                            within each cluster, as lines
    /automerge/robots/<agent>/pose   foxglove.PoseInFrame   each robot's latest keyframe in its map frame
    /automerge/map/<anchor>          foxglove.PointCloud    a cluster's merged map, downsampled
                                                            (at most every ``map_period_s``)
    /automerge/status                automerge.MergeStatus  JSON: revision, clusters, keyframes, closures

A :class:`MergeView` writes to a ``foxglove.Context``: :func:`record` puts an MCAP file on a
context, :func:`serve_live` a WebSocket server (with a view of its own, which sends a client
that subscribes the channel's latest message: the file gets each message once).
"""

from __future__ import annotations

import json
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from automerge_core.errors import ConfigError
from automerge_core.geometry import T_to_xyz_quat

__all__ = ["ViewConfig", "MergeView", "record", "serve_live", "STATUS_SCHEMA"]

# ten distinguishable colours (Tableau 10), cluster k gets COLOURS[k % 10]
COLOURS = [(0.12, 0.47, 0.71), (1.0, 0.5, 0.05), (0.17, 0.63, 0.17), (0.84, 0.15, 0.16), (0.58, 0.4, 0.74),
           (0.55, 0.34, 0.29), (0.89, 0.47, 0.76), (0.5, 0.5, 0.5), (0.74, 0.74, 0.13), (0.09, 0.75, 0.81)]

STATUS_SCHEMA = {
    "title": "automerge.MergeStatus", "type": "object",
    "properties": {
        "revision": {"type": "integer"},
        "segments": {"type": "integer"},
        "keyframes": {"type": "integer"},
        "clusters": {"type": "array", "items": {"type": "array", "items": {"type": "string"}}},
        "closures_accepted": {"type": "integer"},
        "closures_rejected": {"type": "integer"},
        "geometry_pending": {"type": "integer"},
    },
}


@dataclass
class ViewConfig:
    """The Foxglove live view of the server node.

    enabled: start a Foxglove WebSocket server (off by default; open it in Foxglove with
        "Open connection", ws://HOST:PORT).
    host: address it binds: 127.0.0.1 serves this machine only; 0.0.0.0 every interface
        (anyone on the network sees the map).
    port: its TCP port (Foxglove's default 8765).
    map_voxel_m: voxel of the maps shown [m] (a browser draws them: coarser than the
        merge's map_*.ply).
    map_period_s: the maps, the heaviest channel, are sent at most this often [s] (and
        with the last update); trajectories, closures, poses and status every update.
    max_closure_lines: at most this many closure lines of each kind per snapshot.
    """

    enabled: bool = False
    host: str = "127.0.0.1"
    port: int = 8765
    map_voxel_m: float = 2.0
    map_period_s: float = 10.0
    max_closure_lines: int = 5000

    def validate(self) -> None:
        if not 0 <= self.port <= 65535:
            raise ConfigError("view.port must be in [0, 65535]")
        if self.map_voxel_m <= 0 or self.map_period_s < 0 or self.max_closure_lines < 0:
            raise ConfigError("view: map_voxel_m > 0, map_period_s >= 0, max_closure_lines >= 0 required")


def record(path: str | Path, context: Any) -> Any:
    """An MCAP file receiving every channel of ``context`` (close it with ``.close()``)."""
    import foxglove

    Path(path).parent.mkdir(parents=True, exist_ok=True)
    return foxglove.open_mcap(str(path), allow_overwrite=True, context=context)


def serve_live(config: ViewConfig, context: Any) -> tuple[Any, MergeView]:
    """A Foxglove WebSocket server on ``context`` (stop it with ``.stop()``) and the view that
    feeds it. A client that subscribes gets the channel's latest message at once: the map and
    the trajectories change only when the merge does, and a viewer opened on a settled merge
    would otherwise wait for the next update."""
    import foxglove
    from foxglove.websocket import ServerListener

    class Resend(ServerListener):
        view: MergeView | None = None

        def on_subscribe(self, client: Any, channel: Any) -> None:
            if self.view is not None:
                self.view.resend(channel.topic)

    listener = Resend()
    server = foxglove.start_server(name="automerge", host=config.host, port=config.port, context=context,
                                   server_listener=listener)
    listener.view = MergeView(context, config)
    return server, listener.view


class MergeView:
    """Writes snapshots of the merge to a Foxglove context (see the module docstring)."""

    def __init__(self, context: Any, config: ViewConfig | None = None, frame_prefix: str = "automerge/map_"):
        import foxglove
        import foxglove.channels as fc

        self.config = config or ViewConfig()
        self.config.validate()
        self.frame_prefix = frame_prefix
        self._fg, self._fc, self._ctx = foxglove, fc, context
        self._trajectories = fc.SceneUpdateChannel("/automerge/trajectories", context=context)
        self._closures = fc.SceneUpdateChannel("/automerge/loop_closures", context=context)
        self._status = foxglove.Channel(
            "/automerge/status", context=context, message_encoding="json",
            schema=foxglove.Schema(name="automerge.MergeStatus", encoding="jsonschema",
                                   data=json.dumps(STATUS_SCHEMA).encode()))
        self._maps: dict[str, Any] = {}
        self._poses: dict[str, Any] = {}
        self._last_map_ns: int | None = None
        self._latest: dict[str, tuple[Any, Any]] = {}  # topic -> (channel, its latest message)
        self._lock = threading.Lock()
        self.snapshots = 0

    def _log(self, channel: Any, msg: Any, log_time_ns: int) -> None:
        channel.log(msg, log_time=log_time_ns)
        with self._lock:
            self._latest[channel.topic()] = (channel, msg)

    def resend(self, topic: str) -> None:
        """Log a channel's latest message again (for a client that just subscribed)."""
        with self._lock:
            latest = self._latest.get(topic)
        if latest is not None:
            latest[0].log(latest[1])

    # ------------------------------------------------------------------ helpers
    def _msgs(self) -> Any:
        import foxglove.messages as m

        return m

    def _pose(self, T: np.ndarray) -> Any:
        m = self._msgs()
        xyz, q = T_to_xyz_quat(np.asarray(T, dtype=np.float64))
        return m.Pose(position=m.Vector3(x=float(xyz[0]), y=float(xyz[1]), z=float(xyz[2])),
                      orientation=m.Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])))

    def _frame(self, result: Any, cluster: int) -> str:
        return f"{self.frame_prefix}{result.clusters[cluster][0]}"

    # ------------------------------------------------------------------ snapshot
    def snapshot(self, result: Any, submap_of: Callable[[str, int], np.ndarray | None] | None,
                 log_time_ns: int, *, final: bool = False) -> None:
        """One snapshot of a MergeResult at ``log_time_ns``; the maps too when their period
        has passed or ``final`` (``submap_of``: (segment, index) -> sub-map, or None)."""
        m = self._msgs()
        stamp = m.Timestamp(sec=int(log_time_ns // 1_000_000_000), nsec=int(log_time_ns % 1_000_000_000))
        identity = self._pose(np.eye(4))
        entities = []
        for seg in sorted(result.cluster_of):
            c = result.cluster_of[seg]
            r, g, b = COLOURS[c % len(COLOURS)]
            P = np.asarray(result.poses[seg])[:, :3, 3]
            line = m.LinePrimitive(type=m.LinePrimitiveLineType.LineStrip, pose=identity, thickness=4.0,
                                   scale_invariant=True, points=[m.Point3(x=float(x), y=float(y), z=float(z))
                                                                 for x, y, z in P],
                                   color=m.Color(r=r, g=g, b=b, a=1.0))
            entities.append(m.SceneEntity(timestamp=stamp, frame_id=self._frame(result, c), id=f"segment/{seg}",
                                          frame_locked=True, lines=[line]))
        self._log(self._trajectories, m.SceneUpdate(entities=entities), log_time_ns)
        self._log(self._closures, m.SceneUpdate(entities=self._closure_entities(result, stamp, identity)), log_time_ns)
        for seg in sorted(result.cluster_of):
            agent = seg.partition("#")[0]
            latest = max((s for s in result.cluster_of if s.partition("#")[0] == agent),
                         key=lambda s: int(result.stamps_ns[s][-1]) if len(result.stamps_ns[s]) else -1)
            if seg != latest or not len(result.poses[seg]):
                continue
            ch = self._poses.get(agent)
            if ch is None:
                ch = self._poses[agent] = self._fc.PoseInFrameChannel(f"/automerge/robots/{agent}/pose",
                                                                      context=self._ctx)
            self._log(ch, m.PoseInFrame(timestamp=stamp, frame_id=self._frame(result, result.cluster_of[seg]),
                                        pose=self._pose(result.poses[seg][-1])), log_time_ns)
        stats = result.stats
        self._log(self._status, {"revision": int(result.revision), "segments": len(result.cluster_of),
                          "keyframes": int(sum(len(v) for v in result.stamps_ns.values())),
                          "clusters": [list(c) for c in result.clusters],
                          "closures_accepted": int(stats.get("closures_accepted", 0)),
                          "closures_rejected": int(stats.get("closures_rejected", 0)),
                          "geometry_pending": len(result.needed_geometry)}, log_time_ns)
        due = self._last_map_ns is None or (log_time_ns - self._last_map_ns) * 1e-9 >= self.config.map_period_s
        if submap_of is not None and (final or due):
            self._log_maps(result, submap_of, stamp, identity, log_time_ns)
            self._last_map_ns = log_time_ns
        self.snapshots += 1

    def _closure_entities(self, result: Any, stamp: Any, identity: Any) -> list[Any]:
        m = self._msgs()
        cap = self.config.max_closure_lines
        lines: dict[tuple[int, bool], list[Any]] = {}
        for o, h in zip(result.overlaps, result.matches):
            ca, cb = result.cluster_of.get(o.seg_a), result.cluster_of.get(o.seg_b)
            if ca is None or ca != cb:
                continue  # different map frames: no line between them
            pts = lines.setdefault((ca, bool(o.accepted)), [])
            if len(pts) >= 2 * cap:
                continue
            Pa, Pb = result.poses[o.seg_a][h.idx_a, :3, 3], result.poses[o.seg_b][h.idx_b, :3, 3]
            for a, b in zip(Pa, Pb):
                pts += [m.Point3(x=float(a[0]), y=float(a[1]), z=float(a[2])),
                        m.Point3(x=float(b[0]), y=float(b[1]), z=float(b[2]))]
        entities = []
        for (c, accepted), pts in sorted(lines.items(), key=lambda kv: kv[0]):
            colour = m.Color(r=0.1, g=0.8, b=0.2, a=0.8) if accepted else m.Color(r=0.9, g=0.1, b=0.1, a=0.6)
            line = m.LinePrimitive(type=m.LinePrimitiveLineType.LineList, pose=identity, thickness=2.0,
                                   scale_invariant=True, points=pts[: 2 * cap], color=colour)
            kind = "accepted" if accepted else "rejected"
            entities.append(m.SceneEntity(timestamp=stamp, frame_id=self._frame(result, c), frame_locked=True,
                                          id=f"closures/{result.clusters[c][0]}/{kind}", lines=[line]))
        return entities

    def _log_maps(self, result: Any, submap_of: Callable[[str, int], np.ndarray | None], stamp: Any,
                  identity: Any, log_time_ns: int) -> None:
        from automerge_core.offline.merge import cluster_map

        m = self._msgs()
        fields = [m.PackedElementField(name=n, offset=4 * i, type=m.PackedElementFieldNumericType.Float32)
                  for i, n in enumerate("xyz")]
        for k, members in enumerate(result.clusters):
            points = cluster_map(result, k, submap_of, self.config.map_voxel_m)
            if not len(points):
                continue
            anchor = members[0]
            ch = self._maps.get(anchor)
            if ch is None:
                ch = self._maps[anchor] = self._fc.PointCloudChannel(f"/automerge/map/{anchor}", context=self._ctx)
            self._log(ch, m.PointCloud(timestamp=stamp, frame_id=self._frame(result, k), pose=identity,
                                       point_stride=12, fields=fields,
                                       data=np.ascontiguousarray(points, dtype="<f4").tobytes()), log_time_ns)
