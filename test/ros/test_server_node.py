"""The server node over DDS: good descriptors are stored and acknowledged, bad ones rejected and
counted, never fatal; with the secure profile only descriptors signed with their agent's key count."""

from __future__ import annotations

import dataclasses
import subprocess
import time

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402

from automerge_core.geometry import make_T  # noqa: E402
from automerge_core.types import Keyframe  # noqa: E402
from automerge_core.link.auth import descriptor_tag, write_keys  # noqa: E402
from automerge_msgs.msg import DescriptorAck, MergeStatus, SubmapDescriptor  # noqa: E402
from automerge_ros import qos  # noqa: E402
from automerge_ros.conversions import descriptor_fields, keyframe_to_msg  # noqa: E402
from ros.procs import stop_process  # noqa: E402


def _kf(seg: str, i: int, dim: int = 64, model: str = "scancontext") -> Keyframe:
    v = np.random.default_rng(i).normal(size=dim).astype(np.float32)
    return Keyframe(seg, i, 10**18 + i * 500_000_000, make_T(t=[5.0 * i, 0, 0]), 5.0 * i, v / np.linalg.norm(v), model)


def _publish_until(node, pub, msgs, done, timeout_s: float = 60.0) -> None:
    """Publish ``msgs``, then spin until ``done()`` holds (or the timeout)."""
    for msg in msgs:
        pub.publish(msg)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not done():
        rclpy.spin_once(node, timeout_sec=0.1)


def test_server_node_rejects_bad_descriptors(ros_domain, repo_root, tmp_path) -> None:
    server = subprocess.Popen(
        ["automerge_server", "--ros-args", "--params-file", str(repo_root / "config" / "server.yaml"),
         "-p", f"store_path:={tmp_path / 'server.db'}", "-p", "update_period_s:=0.5"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    rclpy.init()
    node = rclpy.create_node("test_server_client")
    status: list[MergeStatus] = []
    node.create_subscription(MergeStatus, "/automerge/status", status.append, qos.STATUS)
    acks: list[DescriptorAck] = []
    node.create_subscription(DescriptorAck, "/robot1/automerge/acks", acks.append, qos.CORRECTIONS)
    diagnostics: list[DiagnosticArray] = []
    node.create_subscription(DiagnosticArray, "/automerge/diagnostics", diagnostics.append, 10)
    pub = node.create_publisher(SubmapDescriptor, "/automerge/descriptors", qos.DESCRIPTORS)
    good = [keyframe_to_msg(_kf("robot1", i), "robot1", "robot1/odom") for i in range(10)]
    bad = []
    m = keyframe_to_msg(_kf("robot1", 10), "robot1", "robot1/odom")
    m.dim = 65  # dim disagrees with the vector
    bad.append(m)
    m = keyframe_to_msg(_kf("robot2", 0), "robot2", "robot2/odom")
    m.descriptor = np.full(64, np.nan, np.float32)  # NaN vector
    bad.append(m)
    bad.append(keyframe_to_msg(_kf("robot3", 0, dim=32), "robot3", "robot3/odom"))  # other dimension
    bad.append(keyframe_to_msg(_kf("robot4", 0, model="other"), "robot4", "robot4/odom"))  # other model
    # a restarted robot reusing an id: same segment and index, other data
    bad.append(keyframe_to_msg(dataclasses.replace(_kf("robot1", 3), stamp_ns=7), "robot1", "robot1/odom"))
    bad.append(keyframe_to_msg(_kf("robot1", 11), "robot6", "robot6/odom"))  # speaks for another robot
    duplicate = keyframe_to_msg(_kf("robot1", 3), "robot1", "robot1/odom")  # a re-send: dropped, no error
    m = keyframe_to_msg(_kf("robot5", 0), "robot5", "robot5/odom")
    m.t_odom_keyframe.orientation.w = 0.0  # zero quaternion
    bad.append(m)
    try:
        _publish_until(node, pub, good + bad + [duplicate], lambda: status and "robot1" in status[-1].segments
                       and status[-1].messages_rejected >= len(bad)
                       # the ack of the same update may arrive after its status
                       and acks and list(acks[-1].contiguous_until) == list(status[-1].segment_keyframes))
        _publish_until(node, pub, [], lambda: any(int(_values(d, "").get("updates", 0)) for d in diagnostics))
        assert server.poll() is None, server.stdout.read()
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        stop_process(server)
    s = status[-1]
    assert list(s.segments) == ["robot1"]
    assert list(s.segment_keyframes) == [10]
    assert s.messages_rejected == len(bad)
    ack = acks[-1]
    assert ack.agent_id == "robot1" and list(ack.segment_ids) == ["robot1"]
    assert list(ack.contiguous_until) == [10] and list(ack.first_stamp_ns) == [_kf("robot1", 0).stamp_ns]
    # the operator's view: the robot's row, and the server's own one with its update times and budget
    last = diagnostics[-1]
    assert _values(last, "robot1")["keyframes_held"] == "10"
    updates = _values(last, "")
    assert int(updates["updates"]) >= 1 and float(updates["p95_update_s"]) >= 0.0
    assert updates["verifications_deferred"] == "0" and updates["verify_budget_s"] == "1.0"


def _values(diag: DiagnosticArray, hardware_id: str) -> dict[str, str]:
    """The key/values of the status of ``hardware_id`` in a DiagnosticArray ({} when absent)."""
    return next(({kv.key: kv.value for kv in st.values} for st in diag.status if st.hardware_id == hardware_id), {})


def _signed(kf: Keyframe, agent: str, key: bytes | None) -> SubmapDescriptor:
    msg = keyframe_to_msg(kf, agent, f"{agent}/odom")
    if key is not None:
        msg.hmac = list(descriptor_tag(key, **descriptor_fields(msg)))
    return msg


def test_secure_server_accepts_only_descriptors_signed_by_their_agent(ros_domain, repo_root, tmp_path) -> None:
    keys = write_keys(tmp_path / "keys.yaml", ["robot1", "robot2"])
    server = subprocess.Popen(
        ["automerge_server", "--ros-args", "--params-file", str(repo_root / "config" / "server.yaml"),
         "--params-file", str(repo_root / "config" / "secure" / "server.yaml"),
         "-p", f"auth.keys_file:={tmp_path / 'keys.yaml'}", "-p", "update_period_s:=0.5"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    good = [_signed(_kf("robot1", i), "robot1", keys["robot1"]) for i in range(8)]
    good += [_signed(_kf("robot2", i), "robot2", keys["robot2"]) for i in range(5)]
    bad = [
        _signed(_kf("robot2", 5), "robot2", keys["robot1"]),  # robot1's key for robot2's data
        _signed(_kf("robot1", 8), "robot1", None),  # unsigned
        _signed(_kf("robot3", 0), "robot3", keys["robot1"]),  # no key for robot3
        _signed(_kf("robot1", 8), "robot1", b"\x00" * 32),  # a guessed key
    ]
    tampered = _signed(_kf("robot2", 5), "robot2", keys["robot2"])
    tampered.t_odom_keyframe.position.x += 1.0  # one field changed after signing
    bad.append(tampered)
    rclpy.init()
    node = rclpy.create_node("test_secure_client")
    status: list[MergeStatus] = []
    node.create_subscription(MergeStatus, "/automerge/status", status.append, qos.STATUS)
    pub = node.create_publisher(SubmapDescriptor, "/automerge/descriptors", qos.DESCRIPTORS)
    try:
        _publish_until(node, pub, bad + good, lambda: status and list(status[-1].segment_keyframes) == [8, 5]
                       and status[-1].messages_rejected >= len(bad))
        assert server.poll() is None, server.stdout.read()
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        stop_process(server)
    s = status[-1]
    assert list(s.segments) == ["robot1", "robot2"]
    assert list(s.segment_keyframes) == [8, 5]  # the forged keyframes did not extend either robot
    assert s.messages_rejected == len(bad)
