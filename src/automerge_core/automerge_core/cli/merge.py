"""`automerge merge`: merge a folder of bags offline (no ROS in the loop)."""

from __future__ import annotations

import argparse
import logging
import os
from pathlib import Path

from automerge_core.errors import ConfigError

log = logging.getLogger("automerge.merge")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.description = (
        "Merge rosbag2 recordings (one trajectory segment per bag directory, sqlite3 or MCAP, "
        "in any order, no initial guess, no GPS). Runs the agent pipeline (KISS-ICP, sub-maps, "
        "descriptors) on every bag, then the merge server, and writes OUT/report.json, "
        "OUT/trajectories/<segment>.tum, OUT/loop_closures.csv, OUT/map_<cluster>.ply and OUT/plots/."
    )
    parser.add_argument("bags", nargs="+", type=Path, metavar="BAG",
                        help="rosbag2 directories; each directory's name is its segment's name")
    parser.add_argument("--out", type=Path, required=True, help="output directory (created)")
    parser.add_argument("--config", type=Path, default=None,
                        help="YAML with 'agent' and/or 'server' sections (AgentConfig / ServerConfig keys), "
                             "or the ROS parameter files' layout (/**/automerge_agent:, /**/automerge_server:); "
                             "default: built-in defaults (= config/agent.yaml, config/server.yaml). The "
                             "agent section's wire.* encodes descriptors and sub-maps as live agents send "
                             "them, so the server merges what a live server would receive")
    parser.add_argument("--points-topic", default=None,
                        help="PointCloud2 topic to use when a bag has several (default: the only one)")
    parser.add_argument("--imu-topic", default=None,
                        help="sensor_msgs/Imu topic (default: the bag's only IMU topic, if any)")
    parser.add_argument("--jobs", type=int, default=max(1, min(2, os.cpu_count() or 1)),
                        help="bags processed in parallel (default: %(default)s)")
    parser.add_argument("--no-plots", action="store_true", help="skip OUT/plots/")
    parser.add_argument("--ground-truth", type=Path, default=None,
                        help="simulator ground_truth.json: adds an evaluation section to the report")


def run(args: argparse.Namespace) -> int:
    from automerge_core.io.rosbag import not_a_rosbag2_reason
    from automerge_core.offline.merge import MergeJob, load_merge_config, load_wire_config

    for bag in args.bags:
        if reason := not_a_rosbag2_reason(bag):
            raise ConfigError(reason)
    names = [b.resolve().name for b in args.bags]
    if len(set(names)) != len(names):
        raise ConfigError("two bags have the same directory name; segment names must be unique")
    agent_config, server_config = load_merge_config(args.config)
    job = MergeJob(agent_config, server_config, points_topic=args.points_topic,
                   imu_topic=args.imu_topic, jobs=args.jobs, wire=load_wire_config(args.config))
    args.out.mkdir(parents=True, exist_ok=True)
    outputs = job.run(args.bags, ground_truth=args.ground_truth, record=args.out / "results.mcap")
    job.write(outputs, args.out, plots=not args.no_plots)
    report = outputs.report()
    print(f"segments: {len(report['segments'])}, clusters: {report['clusters']}")
    print(f"loop closures: {report['loop_closures']}")
    print(f"written: {args.out}/report.json, trajectories/, loop_closures.csv, map_*.ply, plots/, "
          "results.mcap (open it in Foxglove)")
    return 0
