"""An agent SIGKILLed mid-drive and restarted under the same namespace: what it sent before is
kept as it was, what comes after goes to a new segment of the same robot, nothing is mixed or
held twice."""

from __future__ import annotations

import json
import signal
import subprocess
import time
from pathlib import Path

import pytest

rclpy = pytest.importorskip("rclpy")

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402

from automerge_core.io.tum import read_tum  # noqa: E402
from automerge_msgs.msg import MergeStatus, SubmapDescriptor  # noqa: E402
from automerge_msgs.srv import SaveResults  # noqa: E402
from automerge_ros import qos  # noqa: E402
from automerge_ros.conversions import stamp_to_ns  # noqa: E402
from ros.procs import spawn, stop_process, tail  # noqa: E402


def _agent(seg: str, repo_root, log: Path) -> subprocess.Popen:
    return spawn(["automerge_agent", "--ros-args", "-r", f"__ns:=/{seg}",
                  "--params-file", str(repo_root / "config" / "agent.yaml"),
                  "-p", "idle_flush_s:=3.0", "-p", "sensors_reliable:=true", "-p", "outbox.resend_after_s:=3.0"], log)


def test_agent_restart_keeps_both_lives_apart(tiny_dataset, ros_domain, repo_root, tmp_path) -> None:
    gt = json.loads((tiny_dataset / "ground_truth.json").read_text())
    seg = max(gt["segments"], key=lambda s: s["length_m"])["name"]
    rclpy.init()
    node = rclpy.create_node("test_agent_restart")
    published: dict[tuple[str, int], set[int]] = {}
    node.create_subscription(
        SubmapDescriptor, "/automerge/descriptors",
        lambda m: published.setdefault((m.segment_id, m.keyframe_index), set()).add(stamp_to_ns(m.header.stamp)),
        qos.DESCRIPTORS)
    agent_diag: dict[str, str] = {}  # the latest counters of the agent (the living one)
    node.create_subscription(
        DiagnosticArray, f"/{seg}/automerge/diagnostics",
        lambda m: agent_diag.update({kv.key: kv.value for st in m.status for kv in st.values}), 10)
    status: list[MergeStatus] = []
    node.create_subscription(MergeStatus, "/automerge/status", status.append, qos.STATUS)
    save = node.create_client(SaveResults, "/automerge/save_results")

    def held() -> dict[str, int]:
        return dict(zip(status[-1].segments, status[-1].segment_keyframes)) if status else {}

    def spin_until(cond, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.1)
            if cond():
                return True
        return False

    server = spawn(["automerge_server", "--ros-args", "--params-file", str(repo_root / "config" / "server.yaml"),
                    "-p", f"store_path:={tmp_path / 'server.db'}", "-p", "update_period_s:=0.5"],
                   tmp_path / "server.log")
    first = _agent(seg, repo_root, tmp_path / "agent1.log")
    second = player = None
    try:
        time.sleep(3.0)
        # a slow replay, and the kill as soon as the first life has keyframes at the server:
        # however far a loaded agent lags, the player still has most of the drive to play
        # to the second life (a sub-map is final only 50 m after its keyframe)
        player = spawn(["automerge_player", "--ros-args", "-r", f"__ns:=/{seg}", "-p", f"bag:={tiny_dataset / seg}",
                        "-p", "topics:=[/points, /imu]", "-p", "rate:=0.3"], tmp_path / "player.log")
        assert spin_until(lambda: held().get(seg, 0) >= 2, 240), "the first life never got 2 keyframes through"
        first.send_signal(signal.SIGKILL)
        first.wait()
        second = _agent(seg, repo_root, tmp_path / "agent2.log")
        agent_diag.clear()
        assert spin_until(lambda: player.poll() is not None, 300), "the player did not finish"

        def settled() -> bool:
            # the second life sent everything, the server acknowledged it, and its status shows it
            # (a quiet status is no sign: one update with geometry requests can take long)
            new = [s for s in held() if s != seg]
            return (agent_diag.get("stream_flushed") == "1" and agent_diag.get("keyframes_unacked") == "0"
                    and len(new) == 1 and held()[new[0]] == len({k for k in published if k[0] == new[0]}))
        assert spin_until(settled, 240), \
            f"no settled second segment: {held()}, agent {agent_diag}\n{tail(tmp_path / 'agent2.log')}"
        assert save.wait_for_service(timeout_sec=10.0)
        future = save.call_async(SaveResults.Request(out_dir=str(tmp_path / "out")))
        rclpy.spin_until_future_complete(node, future, timeout_sec=120.0)
        assert future.result() is not None and future.result().success
        assert server.poll() is None and second.poll() is None
    finally:
        for proc in (player, second, first, server):
            stop_process(proc)
        node.destroy_node()
        rclpy.try_shutdown()

    h = held()
    new = [s for s in h if s != seg]
    assert len(new) == 1 and new[0].startswith(f"{seg}#"), h  # the robot's second life: a new segment
    stamps_new, _ = read_tum(tmp_path / "out" / "odometry" / f"{new[0]}.tum")
    assert h[new[0]] == len({k for k in published if k[0] == new[0]}) > 0
    # the first life's keyframes are all held, untouched; nothing of the second life joined them
    # (a second life that published under the old id before it learned better is later in time)
    first_stamps = {min(v) for k, v in published.items() if k[0] == seg and min(v) < stamps_new.min()}
    stamps_seg, _ = read_tum(tmp_path / "out" / "odometry" / f"{seg}.tum")
    assert h[seg] == len(first_stamps) and set(stamps_seg.tolist()) == first_stamps
    assert stamps_new.min() > stamps_seg.max()  # it continues the drive, later in time
    assert status[-1].messages_rejected == 0
