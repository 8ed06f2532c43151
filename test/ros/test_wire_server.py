"""The server node over DDS reads both wire formats: compact descriptors (int8, float16) and
compressed geometry merge like the old float32 descriptors and PointCloud2 sub-maps, store
the same keyframes within the quantization's tolerance, and malformed payloads are counted."""

from __future__ import annotations

import dataclasses
import subprocess
import time

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")

from automerge_core.link.wire import WireConfig  # noqa: E402
from automerge_core.server.store import KeyframeStore  # noqa: E402
from automerge_core.testing.server_synth import scenario  # noqa: E402
from automerge_msgs.msg import KeyframeGeometry, KeyframeGeometryRequest, MergeStatus, SubmapDescriptor  # noqa: E402
from automerge_ros import qos  # noqa: E402
from automerge_ros.conversions import geometry_to_msg, keyframe_to_msg  # noqa: E402
from ros.procs import stop_process  # noqa: E402

# per segment: the agent's descriptor encoding and geometry wire config (None: PointCloud2)
FORMATS = {"A": ("int8", WireConfig()), "B": ("float16", WireConfig()), "C": ("float32", None), "D": ("int8", None)}


@pytest.mark.slow
def test_server_node_merges_compact_and_old_formats(ros_domain, repo_root, tmp_path) -> None:
    segs = scenario()
    db = tmp_path / "server.db"
    server = subprocess.Popen(
        ["automerge_server", "--ros-args", "--params-file", str(repo_root / "config" / "server.yaml"),
         "-p", f"store_path:={db}", "-p", "update_period_s:=0.5", "-p", "geometry_request_timeout_s:=2.0"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    rclpy.init()
    node = rclpy.create_node("test_wire_server")
    status: list[MergeStatus] = []
    node.create_subscription(MergeStatus, "/automerge/status", status.append, qos.STATUS)
    geom_pub = node.create_publisher(KeyframeGeometry, "/automerge/geometry", qos.GEOMETRY)
    keyframes = {(kf.segment_id, kf.index): kf for s in segs.values() for kf in s.keyframes}
    answered: dict[str, int] = {}
    spoiled: list[str] = []

    def answer(req: KeyframeGeometryRequest) -> None:  # the agents' side, in each segment's format
        for i in req.keyframe_indices:
            kf = keyframes[(req.segment_id, int(i))]
            out = geometry_to_msg(kf.submap, req.agent_id, req.segment_id, int(i), kf.stamp_ns,
                                  f"{req.agent_id}/lidar", FORMATS[req.segment_id][1])
            if out.encoding and not spoiled:  # the first compact answer arrives truncated first
                bad = geometry_to_msg(kf.submap, req.agent_id, req.segment_id, int(i), kf.stamp_ns,
                                      f"{req.agent_id}/lidar", FORMATS[req.segment_id][1])
                bad.payload = bytes(bad.payload)[:-9]
                geom_pub.publish(bad)
                spoiled.append(req.segment_id)
            geom_pub.publish(out)
            answered[req.segment_id] = answered.get(req.segment_id, 0) + 1

    node.create_subscription(KeyframeGeometryRequest, "/automerge/geometry_requests", answer, qos.GEOMETRY)
    pub = node.create_publisher(SubmapDescriptor, "/automerge/descriptors", qos.DESCRIPTORS)
    bad_desc = keyframe_to_msg(dataclasses.replace(segs["D"].keyframes[0], submap=None), "D", "D/odom", "int8")
    bad_desc.keyframe_index, bad_desc.descriptor_payload = 999, bytes(bad_desc.descriptor_payload)[:-1]
    try:
        pub.publish(bad_desc)
        for kf in (k for s in segs.values() for k in s.keyframes):
            msg = keyframe_to_msg(dataclasses.replace(kf, submap=None), kf.segment_id, f"{kf.segment_id}/odom",
                                  FORMATS[kf.segment_id][0])
            pub.publish(msg)
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline and server.poll() is None:
            rclpy.spin_once(node, timeout_sec=0.1)
            if (status and [list(c) for c in _clusters(status[-1])] == [["A", "B", "C"], ["D"]]
                    and status[-1].geometry_pending == 0 and status[-1].messages_rejected >= 2
                    and list(status[-1].segment_keyframes) == [len(segs[n].keyframes) for n in "ABCD"]):
                break
        assert server.poll() is None, server.stdout.read()
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        stop_process(server)
    s = status[-1]
    assert _clusters(s) == [["A", "B", "C"], ["D"]], _clusters(s)
    assert s.closures_accepted > 0
    assert s.messages_rejected == 2  # the truncated descriptor payload and the truncated geometry
    assert list(s.segment_keyframes) == [len(segs[n].keyframes) for n in "ABCD"]
    assert spoiled and {"A", "B"} & set(answered) and "C" in answered  # both geometry formats were asked for
    store = KeyframeStore(db)
    tol = {"int8": 2e-3, "float16": 2e-4, "float32": 1e-6}  # the server divides by the norm
    for stored in store.keyframes():
        sent = keyframes[(stored.segment_id, stored.index)]
        assert np.max(np.abs(stored.descriptor - sent.descriptor)) <= tol[FORMATS[stored.segment_id][0]]
        np.testing.assert_allclose(stored.T_odom_keyframe, sent.T_odom_keyframe, atol=1e-9)
    for seg, index in store.geometry_keys():
        points, sent = store.get_geometry(seg, index), keyframes[(seg, index)].submap
        compact = FORMATS[seg][1] is not None
        assert points.shape == sent.shape
        assert np.max(np.abs(points - sent)) <= (WireConfig().geometry_resolution_m / 2 + 1e-5 if compact else 0.0)


def _clusters(s: MergeStatus) -> list[list[str]]:
    out: dict[int, list[str]] = {}
    for seg, k in zip(s.segments, s.segment_cluster):
        out.setdefault(int(k), []).append(seg)
    return sorted(sorted(v) for v in out.values())
