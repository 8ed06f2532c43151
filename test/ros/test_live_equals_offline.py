"""Live equals offline under load: four agents and their players (faster than real time) and
a busy process on the test machine's cores; every live keyframe must equal the one
`automerge merge`'s agent pipeline makes of the same bag.

Before the sensor sync (automerge_core.link.sync), an agent that fell behind stopped
waiting for its IMU after a wall-clock timeout or 100 waiting scans and processed
hundreds of scans without their samples: its odometry, and every keyframe after it,
differed from the offline run by metres on the demo preset.
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing as mp
import time

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402

from automerge_core.agent.pipeline import run_agent_on_bag  # noqa: E402
from automerge_core.node_config import load_node_parameters  # noqa: E402
from automerge_msgs.msg import SubmapDescriptor  # noqa: E402
from automerge_ros import qos  # noqa: E402
from automerge_ros.conversions import pose_to_T, stamp_to_ns  # noqa: E402
from ros.procs import spawn, stop_process, tail  # noqa: E402

RATE = 2.0  # playback: twice real time
POSE_TOL_M = 0.01
ROT_TOL_RAD = 1e-3


def _busy(stop_at: float) -> None:
    while time.monotonic() < stop_at:
        sum(i * i for i in range(10_000))


@pytest.mark.slow
def test_live_keyframes_equal_offline_under_cpu_contention(tiny_dataset, ros_domain, repo_root, tmp_path) -> None:
    gt = json.loads((tiny_dataset / "ground_truth.json").read_text())
    segments = sorted(s["name"] for s in gt["segments"])
    params = repo_root / "config" / "agent.yaml"
    config, _ = load_node_parameters(params, "automerge_agent")
    # as live: one KISS-ICP thread per agent
    config = dataclasses.replace(config, odometry=dataclasses.replace(config.odometry, max_num_threads=1))

    rclpy.init()
    node = rclpy.create_node("test_live_equals_offline")
    live: dict[str, dict[int, SubmapDescriptor]] = {}
    diag: dict[str, dict[str, str]] = {}
    node.create_subscription(SubmapDescriptor, "/automerge/descriptors",
                             lambda m: live.setdefault(m.segment_id, {}).__setitem__(m.keyframe_index, m),
                             qos.DESCRIPTORS)
    for seg in segments:
        node.create_subscription(DiagnosticArray, f"/{seg}/automerge/diagnostics",
                                 lambda m, s=seg: diag.__setitem__(s, {kv.key: kv.value for st in m.status
                                                                       for kv in st.values}), 10)
    procs = []
    busy = mp.get_context("spawn").Process(target=_busy, args=(time.monotonic() + 600,), daemon=True)
    try:
        for seg in segments:
            procs.append(spawn(["automerge_agent", "--ros-args", "-r", f"__ns:=/{seg}", "--params-file", str(params),
                                "-p", "sensors_reliable:=true", "-p", "idle_flush_s:=3.0",
                                "-p", "odometry.max_num_threads:=1"], tmp_path / f"{seg}_agent.log"))
        time.sleep(3.0)
        busy.start()
        for seg in segments:  # all at once: four agents, four players and a busy loop on two cores
            procs.append(spawn(["automerge_player", "--ros-args", "-r", f"__ns:=/{seg}",
                                "-p", f"bag:={tiny_dataset / seg}", "-p", f"rate:={RATE}",
                                "-p", "topics:=[/points, /imu]"], tmp_path / f"{seg}_player.log"))
        deadline = time.monotonic() + 600
        while time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.1)
            if all(diag.get(s, {}).get("stream_flushed") == "1" for s in segments) and \
                    all(p.poll() is not None for p in procs[len(segments):]):
                break
        for _ in range(30):
            rclpy.spin_once(node, timeout_sec=0.1)
        lags = {s: diag.get(s, {}).get("lag_s") for s in segments}
    finally:
        busy.kill()
        for p in procs:
            stop_process(p)
        node.destroy_node()
        rclpy.try_shutdown()
    assert all(diag.get(s, {}).get("stream_flushed") == "1" for s in segments), \
        {s: tail(tmp_path / f"{s}_agent.log", 1500) for s in segments}

    for seg in segments:
        offline = run_agent_on_bag(tiny_dataset / seg, config)
        mine = {i: m for (s, kfs) in live.items() if s.split("#")[0] == seg for i, m in kfs.items()}
        live_ids = sorted({s for s in live if s.split("#")[0] == seg})
        assert live_ids == sorted({kf.segment_id for kf in offline}), seg
        assert len(mine) == len(offline) > 10, (seg, len(mine), len(offline))
        for kf in offline:
            m = live[kf.segment_id][kf.index]
            assert stamp_to_ns(m.header.stamp) == kf.stamp_ns, (seg, kf.index)
            T = pose_to_T(m.t_odom_keyframe)
            dp = float(np.linalg.norm(T[:3, 3] - kf.T_odom_keyframe[:3, 3]))
            cos = np.clip((np.trace(T[:3, :3].T @ kf.T_odom_keyframe[:3, :3]) - 1) / 2, -1, 1)
            assert dp <= POSE_TOL_M and np.arccos(cos) <= ROT_TOL_RAD, (seg, kf.index, dp, lags)
    for seg in segments:  # and none of them was processed without its IMU samples
        counters = diag[seg]
        assert counters.get("scans_without_imu", counters.get("imu_sync_timeouts")) == "0", (seg, counters)
