"""The server node's Foxglove live view: a WebSocket client (the Foxglove protocol, as the
app speaks it) subscribes and receives a map, trajectories and the status of a real merge
that the node does over DDS."""

from __future__ import annotations

import asyncio
import dataclasses
import json
import socket
import struct
import subprocess
import threading
import time

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")
websockets = pytest.importorskip("websockets")

from automerge_msgs.msg import KeyframeGeometry, KeyframeGeometryRequest, MergeStatus, SubmapDescriptor  # noqa: E402
from automerge_ros import qos  # noqa: E402
from automerge_ros.conversions import keyframe_to_msg, points_to_cloud  # noqa: E402
from automerge_core.testing.server_synth import scenario  # noqa: E402
from ros.procs import stop_process  # noqa: E402


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _Client(threading.Thread):
    """Subscribes to every channel the view advertises and keeps the messages by topic."""

    def __init__(self, port: int):
        super().__init__(daemon=True)
        self.port, self.topics, self.received, self.error = port, {}, {}, None
        self.stop_at = time.monotonic() + 240

    def run(self) -> None:
        try:
            asyncio.run(self._run())
        except Exception as exc:  # reported by the test
            self.error = exc

    async def _run(self) -> None:
        for _ in range(100):  # the node takes a moment to start its server
            try:
                ws = await websockets.connect(f"ws://127.0.0.1:{self.port}", subprotocols=["foxglove.sdk.v1"])
                break
            except OSError:
                await asyncio.sleep(0.2)
        else:
            raise RuntimeError("no live view")
        async with ws:
            sub_topic: dict[int, str] = {}
            while time.monotonic() < self.stop_at:
                try:
                    frame = await asyncio.wait_for(ws.recv(), 1.0)
                except asyncio.TimeoutError:
                    continue
                if isinstance(frame, str):
                    msg = json.loads(frame)
                    if msg.get("op") == "advertise":
                        subs = []
                        for ch in msg["channels"]:
                            self.topics[ch["topic"]] = (ch["schemaName"], ch["encoding"])
                            sub_topic[ch["id"]] = ch["topic"]
                            subs.append({"id": ch["id"], "channelId": ch["id"]})
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                elif frame[0] == 0x01:  # message data: opcode, subscription id, log time, payload
                    sub_id, _log_time = struct.unpack_from("<IQ", frame, 1)
                    self.received.setdefault(sub_topic[sub_id], []).append(bytes(frame[13:]))


@pytest.mark.slow
def test_live_view_streams_the_merge(ros_domain, repo_root, tmp_path) -> None:
    segs = scenario()
    port = _free_port()
    server = subprocess.Popen(
        ["automerge_server", "--ros-args", "--params-file", str(repo_root / "config" / "server.yaml"),
         "-p", "update_period_s:=0.5", "-p", "view.enabled:=true", "-p", f"view.port:={port}",
         "-p", "view.map_period_s:=0.0"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    client = _Client(port)
    client.start()
    rclpy.init()
    node = rclpy.create_node("test_live_view")
    status: list[MergeStatus] = []
    node.create_subscription(MergeStatus, "/automerge/status", status.append, qos.STATUS)
    geom_pub = node.create_publisher(KeyframeGeometry, "/automerge/geometry", qos.GEOMETRY)
    submaps = {(kf.segment_id, kf.index): kf for s in segs.values() for kf in s.keyframes}

    def answer(req: KeyframeGeometryRequest) -> None:  # the agents' side: the requested sub-maps
        for i in req.keyframe_indices:
            kf = submaps[(req.segment_id, int(i))]
            out = KeyframeGeometry(agent_id=req.agent_id, segment_id=req.segment_id, keyframe_index=int(i))
            out.points = points_to_cloud(kf.submap, f"{req.agent_id}/lidar", kf.stamp_ns)
            geom_pub.publish(out)

    node.create_subscription(KeyframeGeometryRequest, "/automerge/geometry_requests", answer, qos.GEOMETRY)
    pub = node.create_publisher(SubmapDescriptor, "/automerge/descriptors", qos.DESCRIPTORS)
    try:
        for kf in (k for s in segs.values() for k in s.keyframes):
            pub.publish(keyframe_to_msg(dataclasses.replace(kf, submap=None), kf.segment_id, f"{kf.segment_id}/odom"))
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline and server.poll() is None:
            rclpy.spin_once(node, timeout_sec=0.1)
            got = client.received
            merged = [json.loads(m) for m in got.get("/automerge/status", [])]
            if merged and merged[-1]["clusters"] == [["A", "B", "C"], ["D"]] and got.get("/automerge/map/A"):
                break
        assert server.poll() is None, server.stdout.read()
    finally:
        client.stop_at = 0.0
        node.destroy_node()
        rclpy.try_shutdown()
        stop_process(server)
    client.join(timeout=10)
    assert client.error is None, client.error
    topics, got = client.topics, client.received
    assert topics["/automerge/status"] == ("automerge.MergeStatus", "json")
    assert topics["/automerge/trajectories"] == ("foxglove.SceneUpdate", "protobuf")
    assert topics["/automerge/map/A"] == ("foxglove.PointCloud", "protobuf")
    last = json.loads(got["/automerge/status"][-1])
    assert last["clusters"] == [["A", "B", "C"], ["D"]] and last["closures_accepted"] > 0
    # protobuf payloads (no protobuf library here): the entities and the points are in them
    trajectories = got["/automerge/trajectories"][-1]
    assert all(f"segment/{s}".encode() in trajectories for s in "ABCD")
    assert b"automerge/map_A" in trajectories and b"automerge/map_D" in trajectories
    cloud = got["/automerge/map/A"][-1]
    assert b"automerge/map_A" in cloud and len(cloud) > 12 * 500  # float32 x, y, z per point
    xs = np.frombuffer(cloud[-12 * 100:], "<f4").reshape(-1, 3)  # the last points of the data field
    assert np.all(np.isfinite(xs)) and np.abs(xs).max() < 1000.0
