"""The tiny demo with the server and every robot on a host of its own (Linux network
namespaces joined by a bridge, test/ros/netns.py), over UDP only: once with DDS's
default multicast discovery, once with multicast dropped by the switch and discovery
through a Fast DDS discovery server on the server's host (the set-up of a Wi-Fi fleet,
README "Deployment on several machines").

Its results must equal `automerge merge` on the same bags on one host (the accepted
overlaps, the clusters, every keyframe), which test_live_equals_offline shows a one-host
live run gives. On one host Fast DDS uses shared memory; here every byte crosses veth
interfaces as UDP, which the server host's interface counters show. An operator on a
host of its own reads every robot's link from the diagnostics (automerge_fleet_status).
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest

pytest.importorskip("rclpy")

from automerge_core.eval.metrics import max_tum_difference_m  # noqa: E402
from automerge_core.io.tum import read_tum  # noqa: E402
from ros import netns  # noqa: E402

DISCOVERY_PORT = 11811


@pytest.fixture(scope="module")
def offline_tiny(tiny_dataset, tmp_path_factory) -> Path:
    """`automerge merge` on the tiny bags with the demo's agent settings, on this host."""
    out = tmp_path_factory.mktemp("offline") / "merge"
    config = out.parent / "one_thread.yaml"
    config.write_text("automerge_agent:\n  ros__parameters:\n    odometry.max_num_threads: 1\n")
    segments = sorted(s["name"] for s in json.loads((tiny_dataset / "ground_truth.json").read_text())["segments"])
    subprocess.run(["automerge", "merge", "--out", str(out), "--config", str(config), "--jobs", "1",
                    "--ground-truth", str(tiny_dataset / "ground_truth.json"),
                    *[str(tiny_dataset / s) for s in segments]], check=True, capture_output=True, timeout=900)
    return out


def _accepted_pairs(report: dict) -> set[frozenset[str]]:
    return {frozenset((o["a"].split("#")[0], o["b"].split("#")[0])) for o in report["overlaps"] if o["accepted"]}


def _clusters(report: dict) -> set[frozenset[str]]:
    return {frozenset(s.split("#")[0] for s in c) for c in report["clusters"]}


@pytest.mark.slow
@pytest.mark.parametrize("discovery", ["multicast", "discovery_server"])
def test_tiny_demo_across_network_namespaces_equals_one_host(discovery, tiny_dataset, offline_tiny, ros_domain,
                                                            repo_root, tmp_path) -> None:
    reason = netns.unavailable_reason()
    if reason is not None:
        pytest.skip(f"network namespaces cannot be made on this machine: {reason}")
    from automerge_core.eval.evaluate import evaluate_run
    from automerge_core.sim import load_ground_truth
    from automerge_ros.launch.demo import build_scenario
    from automerge_ros.launch.launcher import Launcher, ProcessSpec

    gt = load_ground_truth(tiny_dataset)
    segments = sorted(gt.segments)
    out = tmp_path / "demo"
    out.mkdir()
    scenario = build_scenario(tiny_dataset, segments, out, repo_root / "config", rate=1.0, stagger_s=4.0,
                              order_seed=5, timeout_s=400.0)
    scenario.processes.append(ProcessSpec(name="operator", command="automerge_fleet_status", role="service",
                                          params={"json": True, "period_s": 1.0}))
    hosts = {"server": "server", "recorder": "server", "link": "server", "discovery": "server",
             "operator": "operator"}
    for k, seg in enumerate(segments):  # a robot's computer runs its agent and its sensors (the player)
        hosts[seg] = hosts[f"{seg}_player"] = f"r{k}"
    with netns.Fleet(["server", "operator", *[f"r{k}" for k in range(len(segments))]],
                     multicast=discovery == "multicast") as fleet:
        scenario.env.update({
            "FASTRTPS_DEFAULT_PROFILES_FILE": str(repo_root / "config" / "fastdds_udp.xml"),
            "ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET",
        })
        if discovery == "discovery_server":
            address = fleet.addresses["server"]
            scenario.env["ROS_DISCOVERY_SERVER"] = f"{address}:{DISCOVERY_PORT}"
            scenario.processes.insert(0, ProcessSpec(
                name="discovery", command="fast-discovery-server", role="service", ros=False,
                args=["-i", "0", "-l", address, "-p", str(DISCOVERY_PORT)]))
            for spec in scenario.processes[1:]:
                spec.start_after_s += 1.0  # after the discovery server is up
        for spec in scenario.processes:
            prefix = fleet.exec_prefix(hosts[spec.name])
            spec.command, spec.args = prefix[0], [*prefix[1:], spec.command, *spec.args]
        rx_before = fleet.bytes_received("server")
        Launcher(scenario, log_dir=out / "logs").run()
        rx_server = fleet.bytes_received("server") - rx_before
    evaluation = evaluate_run(out, gt, rate=1.0)

    live = json.loads((out / "report.json").read_text())
    offline = json.loads((offline_tiny / "report.json").read_text())
    assert _clusters(live) == _clusters(offline), (live["clusters"], offline["clusters"])
    assert _accepted_pairs(live) == _accepted_pairs(offline), (live["overlaps"], offline["overlaps"])
    assert evaluation["wrong_merges"] == [], evaluation["wrong_merges"]
    assert evaluation["delivery"]["_total"]["lost"] == 0, evaluation["delivery"]
    # every keyframe: the same segments, stamps and odometry poses as offline
    off_files = sorted(p.name for p in (offline_tiny / "odometry").glob("*.tum"))
    assert sorted(p.name for p in (out / "odometry").glob("*.tum")) == off_files
    for name in off_files:
        s_off, _ = read_tum(offline_tiny / "odometry" / name)
        assert len(s_off) > 10, name
    assert max_tum_difference_m(out, offline_tiny, "odometry") <= 0.01
    # and the merged poses: offline merges what the wire delivered (int8 descriptors, sub-maps
    # at the default step), so the live server's map is the offline one, not millimetres beside it
    assert max_tum_difference_m(out, offline_tiny, "trajectories") <= 1e-3
    # the data crossed the switch: at least every descriptor's float32 values reached the server host
    n_keyframes = sum(live["keyframes"].values())
    assert rx_server > n_keyframes * 4 * 64, (rx_server, n_keyframes)
    # the operator's host saw every robot's link: what it sent, what the server received
    tables = [json.loads(line) for line in (out / "logs" / "operator.log").read_text().splitlines()
              if line.startswith('{"robots"')]
    assert tables, "the operator's host printed no table"
    last = {r["robot"]: r for r in tables[-1]["robots"]}
    assert set(last) == set(segments), last
    for seg in segments:
        r = last[seg]
        assert r["keyframes_sent"] == r["keyframes_held"] == live["keyframes"][seg], r
        assert r["sent_bytes"] > 0 and r["received_bytes"] > 0 and r["since_ack_s"] is not None, r
