"""player -> agent -> subscribers, as real processes: one descriptor per keyframe, then global poses."""

from __future__ import annotations

import json
import re
import time

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from geometry_msgs.msg import PoseStamped  # noqa: E402
from nav_msgs.msg import Odometry  # noqa: E402
from rclpy.qos import QoSProfile  # noqa: E402
from tf2_msgs.msg import TFMessage  # noqa: E402

from automerge_core.geometry import make_T, rot_z, xyz_quat_to_T  # noqa: E402
from automerge_msgs.msg import AgentCorrection, SubmapDescriptor  # noqa: E402
from automerge_ros import qos  # noqa: E402
from automerge_ros.conversions import T_to_pose, msg_to_keyframe, pose_to_T, stamp_to_ns  # noqa: E402
from ros.procs import spawn, stop_process, tail  # noqa: E402


def test_player_agent_descriptors_and_global_pose(tiny_dataset, ros_domain, repo_root, tmp_path) -> None:
    gt = json.loads((tiny_dataset / "ground_truth.json").read_text())
    seg = min(gt["segments"], key=lambda s: s["length_m"])["name"]
    T_map_odom = make_T(rot_z(1.0), [100.0, -20.0, 1.0])

    rclpy.init()
    node = rclpy.create_node("test_agent_listener")
    descriptors: list[SubmapDescriptor] = []
    odom: dict[int, np.ndarray] = {}
    global_poses: list[PoseStamped] = []
    flushed = [False]

    def on_diagnostics(msg: DiagnosticArray) -> None:
        values = {kv.key: kv.value for st in msg.status for kv in st.values}
        flushed[0] = values.get("stream_flushed") == "1"

    node.create_subscription(SubmapDescriptor, "/automerge/descriptors", descriptors.append, qos.DESCRIPTORS)
    node.create_subscription(DiagnosticArray, f"/{seg}/automerge/diagnostics", on_diagnostics, 10)
    node.create_subscription(Odometry, f"/{seg}/odom",
                             lambda m: odom.__setitem__(stamp_to_ns(m.header.stamp), pose_to_T(m.pose.pose)), 1000)
    node.create_subscription(PoseStamped, f"/{seg}/global_pose", global_poses.append, QoSProfile(depth=1000))
    tf_msgs: list[TFMessage] = []
    node.create_subscription(TFMessage, "/tf", tf_msgs.append, QoSProfile(depth=1000))
    corr_pub = node.create_publisher(AgentCorrection, f"/{seg}/automerge/correction", qos.CORRECTIONS)
    agent = player = None
    try:
        # Replay mode (reliable scans and IMU): best-effort VLP-16 clouds through Fast DDS's
        # default 512 kB shared-memory segments were lost by the dozen in CI (a gap of over
        # 1 s starts a new segment). Three times real time: the agent falls behind, and its
        # backlog of scans must not hold back the correction (it once did, to the end).
        agent = spawn(["automerge_agent", "--ros-args", "-r", f"__ns:=/{seg}",
                       "--params-file", str(repo_root / "config" / "agent.yaml"), "-p", "idle_flush_s:=2.0",
                       "-p", "sensors_reliable:=true"], tmp_path / "agent.log")
        time.sleep(3.0)
        player = spawn(["automerge_player", "--ros-args", "-r", f"__ns:=/{seg}", "-p", f"bag:={tiny_dataset / seg}",
                        "-p", "rate:=3.0"], tmp_path / "player.log")
        deadline = time.monotonic() + 300
        corrected_at = None  # odometry messages seen when the correction went out
        while time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.05)
            if corrected_at is None and len(odom) >= 20:
                # Mid-stream correction: the global poses from here on must follow it.
                corr_pub.publish(AgentCorrection(
                    agent_id=seg, segment_id=seg, map_frame_id="automerge/map_0", cluster_id=0,
                    t_map_odom=T_to_pose(T_map_odom), revision=1))
                corrected_at = len(odom)
            if player.poll() is not None and flushed[0]:
                # the agent worked through its backlog and sent every keyframe
                for _ in range(20):
                    rclpy.spin_once(node, timeout_sec=0.05)
                break
        assert player.returncode == 0, tail(tmp_path / "player.log")
        assert agent.poll() is None, tail(tmp_path / "agent.log")
    finally:
        stop_process(player)
        stop_process(agent)
        node.destroy_node()
        rclpy.try_shutdown()

    mine = sorted((m for m in descriptors if m.segment_id == seg), key=lambda m: m.keyframe_index)
    indices = [m.keyframe_index for m in mine]
    assert len(indices) >= 10, f"only {len(indices)} descriptors\n{tail(tmp_path / 'agent.log')}"
    assert indices == list(range(len(indices))), "each keyframe exactly once, none missing"
    spacing = np.diff([m.distance_m for m in mine])
    assert abs(spacing.mean() - 5.0) <= 0.5, spacing  # the 5 m +- 10%
    assert np.all((spacing > 2.5) & (spacing < 7.5)), spacing
    # the compact wire format by default (config/agent.yaml wire.*): int8 codes, decoded to unit float32
    assert all(m.descriptor_encoding == 2 and len(m.descriptor) == 0 and m.model for m in mine)
    assert all(m.dim == len(msg_to_keyframe(m).descriptor) > 0 for m in mine)

    assert global_poses, f"no global_pose after the correction\n{tail(tmp_path / 'agent.log')}"
    # one global pose per scan registered after the correction (but those already in flight)
    assert len(global_poses) >= 0.8 * (len(odom) - corrected_at), (len(global_poses), len(odom), corrected_at)
    assert {p.header.frame_id for p in global_poses} == {"automerge/map_0"}
    matched = 0
    for p in global_poses:
        T_odom = odom.get(stamp_to_ns(p.header.stamp))
        if T_odom is not None:
            np.testing.assert_allclose(pose_to_T(p.pose), T_map_odom @ T_odom, atol=1e-3)
            matched += 1
    assert matched >= 10

    # /tf: odom -> lidar for every scan, map -> odom with it once corrected; composed, the
    # global pose of the same stamp
    tf_at: dict[int, dict[tuple[str, str], np.ndarray]] = {}
    for m in tf_msgs:
        for tf in m.transforms:
            tr, r = tf.transform.translation, tf.transform.rotation
            T = xyz_quat_to_T(np.array([tr.x, tr.y, tr.z]), np.array([r.x, r.y, r.z, r.w]))
            tf_at.setdefault(stamp_to_ns(tf.header.stamp), {})[(tf.header.frame_id, tf.child_frame_id)] = T
    odom_lidar = (f"{seg}/odom", f"{seg}/lidar")
    assert sum(odom_lidar in v for v in tf_at.values()) >= 0.8 * len(odom), (len(tf_at), len(odom))
    composed = 0
    for p in global_poses:
        frames = tf_at.get(stamp_to_ns(p.header.stamp), {})
        if ("automerge/map_0", f"{seg}/odom") in frames and odom_lidar in frames:
            T = frames[("automerge/map_0", f"{seg}/odom")] @ frames[odom_lidar]
            np.testing.assert_allclose(T, pose_to_T(p.pose), atol=1e-6)
            composed += 1
    assert composed >= 0.8 * len(global_poses), (composed, len(global_poses))


def test_clean_stop_sends_the_unfinished_keyframes(tiny_dataset, ros_domain, repo_root, tmp_path) -> None:
    """SIGINT before the stream went idle: the keyframes whose sub-maps were still open are sent
    on the way out, so the server gets every keyframe the offline pipeline makes of the bag."""
    import signal

    from automerge_core.agent.pipeline import run_agent_on_bag

    gt = json.loads((tiny_dataset / "ground_truth.json").read_text())
    seg = min(gt["segments"], key=lambda s: s["length_m"])
    expected = len(run_agent_on_bag(tiny_dataset / seg["name"]))
    rclpy.init()
    node = rclpy.create_node("test_agent_stop")
    descriptors: list[SubmapDescriptor] = []
    odom: list[Odometry] = []
    node.create_subscription(SubmapDescriptor, "/automerge/descriptors", descriptors.append, qos.DESCRIPTORS)
    node.create_subscription(Odometry, f"/{seg['name']}/odom", odom.append, 1000)
    agent = player = None
    try:
        agent = spawn(["automerge_agent", "--ros-args", "-r", f"__ns:=/{seg['name']}",
                       "--params-file", str(repo_root / "config" / "agent.yaml"),
                       "-p", "idle_flush_s:=600.0", "-p", "sensors_reliable:=true"], tmp_path / "agent.log")
        time.sleep(3.0)
        player = spawn(["automerge_player", "--ros-args", "-r", f"__ns:=/{seg['name']}",
                        "-p", f"bag:={tiny_dataset / seg['name']}", "-p", "topics:=[/points, /imu]"],
                       tmp_path / "player.log")
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline and len(odom) < seg["num_scans"]:  # every scan registered
            rclpy.spin_once(node, timeout_sec=0.05)
        assert len(odom) == seg["num_scans"], f"{len(odom)} of {seg['num_scans']} scans"
        before = len(descriptors)
        assert before < expected, "the stream's end already flushed everything: nothing to test"
        agent.send_signal(signal.SIGINT)
        agent.wait(timeout=30)
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.05)
        assert agent.returncode == 0, tail(tmp_path / "agent.log")
    finally:
        stop_process(player)
        stop_process(agent)
        node.destroy_node()
        rclpy.try_shutdown()
    indices = sorted(m.keyframe_index for m in descriptors if m.segment_id == seg["name"])
    assert indices == list(range(expected)), (before, indices)


def test_a_backlog_is_not_an_idle_stream(tiny_dataset, ros_domain, repo_root, tmp_path) -> None:
    """A replay sent faster than the agent works (its scans wait in the subscription while one
    is processed) flushes once, at the end, and every keyframe, sub-map and descriptor equals
    the offline pipeline's. With idle_flush_s shorter than one scan's processing, the agent
    once took the time a scan took for silence of the stream: it flushed mid-drive, closing
    the open sub-maps early (a 5 s scan in a fast turn did that on the demo's seg_02)."""
    import dataclasses

    from automerge_core.agent.pipeline import run_agent_on_bag
    from automerge_core.node_config import load_node_parameters
    from automerge_ros.conversions import keyframe_to_msg

    gt = json.loads((tiny_dataset / "ground_truth.json").read_text())
    seg = min(gt["segments"], key=lambda s: s["length_m"])
    params = repo_root / "config" / "agent.yaml"
    config, node_params = load_node_parameters(params, "automerge_agent")
    config = dataclasses.replace(config, odometry=dataclasses.replace(config.odometry, max_num_threads=1))
    encoding = node_params.wire.descriptor_encoding
    rclpy.init()
    node = rclpy.create_node("test_agent_backlog")
    descriptors: dict[int, SubmapDescriptor] = {}
    flushed = [False]

    def on_diagnostics(msg: DiagnosticArray) -> None:
        values = {kv.key: kv.value for st in msg.status for kv in st.values}
        flushed[0] = values.get("stream_flushed") == "1"

    node.create_subscription(SubmapDescriptor, "/automerge/descriptors",
                             lambda m: descriptors.__setitem__(m.keyframe_index, m), qos.DESCRIPTORS)
    node.create_subscription(DiagnosticArray, f"/{seg['name']}/automerge/diagnostics", on_diagnostics, 10)
    agent = player = None
    try:
        # idle_flush_s 0.05 s: far below a scan's processing (0.05-0.3 s), so that every
        # tick of the agent's 1 Hz timer during the backlog would have flushed
        agent = spawn(["automerge_agent", "--ros-args", "-r", f"__ns:=/{seg['name']}", "--params-file", str(params),
                       "-p", "idle_flush_s:=0.05", "-p", "sensors_reliable:=true",
                       "-p", "odometry.max_num_threads:=1"], tmp_path / "agent.log")
        time.sleep(3.0)
        player = spawn(["automerge_player", "--ros-args", "-r", f"__ns:=/{seg['name']}",
                        "-p", f"bag:={tiny_dataset / seg['name']}", "-p", "rate:=0",  # as fast as it can
                        "-p", "topics:=[/points, /imu]"], tmp_path / "player.log")
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline and not (player.poll() is not None and flushed[0]):
            rclpy.spin_once(node, timeout_sec=0.05)
        for _ in range(20):
            rclpy.spin_once(node, timeout_sec=0.05)
        assert player.returncode == 0, tail(tmp_path / "player.log")
    finally:
        stop_process(player)
        stop_process(agent)
        node.destroy_node()
        rclpy.try_shutdown()
    log = (tmp_path / "agent.log").read_text()
    flushes = [line for line in log.splitlines() if "stream idle: flushed" in line]
    assert len(flushes) == 1 and f"{seg['num_scans']} scans received" in flushes[0], flushes

    offline = run_agent_on_bag(tiny_dataset / seg["name"], config)
    assert sorted(descriptors) == [kf.index for kf in offline], (sorted(descriptors), len(offline))
    for kf in offline:
        m = descriptors[kf.index]
        expected = msg_to_keyframe(keyframe_to_msg(kf, seg["name"], m.header.frame_id, encoding)).descriptor
        np.testing.assert_allclose(msg_to_keyframe(m).descriptor, expected, atol=1e-6,
                                   err_msg=f"keyframe {kf.index} ({encoding})")


def test_a_live_agent_behind_its_sensor_sheds_but_loses_nothing_in_dds(tiny_dataset, ros_domain, repo_root,
                                                                        tmp_path) -> None:
    """A live driver's scans (best effort) sent twice as fast as the agent registers them:
    the agent takes every one into its sync at once and sheds there, evenly, so its small
    DDS queue never overflows. With the scans taken only when the agent was ready, the
    queue dropped its oldest in blocks (the gap lost the odometry in the demo's seg_02): 124
    of 227 with a queue of 5, 32 with 10. The queue here is 10 (0.5 s at this rate; the default is
    50): with 5, a full CI run on the loaded machine lost 2. The IMU poll that takes the
    scans runs at 20 Hz, and 5 scans at this rate leave it 0.25 s."""
    gt = json.loads((tiny_dataset / "ground_truth.json").read_text())
    seg = max(gt["segments"], key=lambda s: s["length_m"])
    params = repo_root / "config" / "agent.yaml"
    agent = player = None
    try:
        agent = spawn(["automerge_agent", "--ros-args", "-r", f"__ns:=/{seg['name']}", "--params-file", str(params),
                       "-p", "idle_flush_s:=2.0", "-p", "sensors_reliable:=false", "-p", "points_queue_depth:=10",
                       "-p", "odometry.max_num_threads:=1"], tmp_path / "agent.log")
        deadline = time.monotonic() + 60
        while "descriptor" not in (tmp_path / "agent.log").read_text() and time.monotonic() < deadline:
            time.sleep(0.2)  # its start-up line: subscribed
        player = spawn(["automerge_player", "--ros-args", "-r", f"__ns:=/{seg['name']}",
                        "-p", f"bag:={tiny_dataset / seg['name']}", "-p", "rate:=2.0",
                        "-p", "topics:=[/points, /imu]"], tmp_path / "player.log")
        assert player.wait(timeout=300) == 0, tail(tmp_path / "player.log")
        deadline = time.monotonic() + 120
        while "stream idle: flushed" not in (tmp_path / "agent.log").read_text() and time.monotonic() < deadline:
            time.sleep(0.2)
    finally:
        stop_process(player)
        stop_process(agent)
    log = (tmp_path / "agent.log").read_text()
    found = re.search(r"stream idle: flushed; (\d+) scans received, \d+ used.*?(\d+) segment\(s\).*?(\d+) shed", log)
    assert found, tail(tmp_path / "agent.log")
    received, segments, shed = (int(g) for g in found.groups())
    assert received + shed == seg["num_scans"], (received, shed, seg["num_scans"])  # none lost in DDS
    assert shed > 0, "the agent kept up: nothing to test"
    assert segments == 1
