"""What scans lost or shed cost the agent's keyframes: one bag with its scans dropped at random.

    python bench/odometry_drops.py --bag DIR/seg_00 --seeds 0 1 2 3
    python bench/odometry_drops.py --bag DIR/seg_02 --seeds 0 1 --drop 0.2

A live agent behind its sensor sheds scans and a driver loses some, so the odometry sees
irregular intervals. This runs the agent pipeline (config/agent.yaml, one KISS-ICP thread as
the demo's agents) in this process over the whole bag and then, per seed, with every scan
after the first ``--keep-first`` dropped with probability ``--drop`` (IMU samples all kept),
and prints per run the segments the drive came out as and each one's keyframe ATE against
the simulator's truth (DIR/ground_truth.json), after one rigid alignment. Figures:
docs/results.md, Demo.
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bag", type=Path, required=True, help="rosbag2 directory of a simulated segment")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0], help="one run per seed of the drop pattern")
    ap.add_argument("--drop", type=float, default=0.4, help="probability that a scan is dropped (default 0.4)")
    ap.add_argument("--keep-first", type=int, default=20, help="scans kept at the start (default 20: the IMU's "
                                                                "start-up)")
    ap.add_argument("--threads", type=int, default=1, help="KISS-ICP threads (default 1)")
    args = ap.parse_args()
    if not 0.0 <= args.drop < 1.0:
        ap.error("--drop must be in [0, 1)")
    logging.basicConfig(level=logging.ERROR)

    from automerge_core.agent.pipeline import run_agent_on_scans
    from automerge_core.eval.metrics import ate_rmse
    from automerge_core.io.rosbag import iter_sensor_data
    from automerge_core.link.sync import SyncConfig
    from automerge_core.node_config import load_node_parameters
    from automerge_core.sim.ground_truth import load_ground_truth
    from automerge_core.types import Scan

    bag = args.bag.resolve()
    gt = load_ground_truth(bag.parent)
    cfg, _ = load_node_parameters(ROOT / "config" / "agent.yaml", "automerge_agent")
    cfg.odometry.max_num_threads = args.threads
    reader = iter_sensor_data(bag)
    items = list(reader)
    num_scans = sum(isinstance(it, Scan) for it in items)
    print(f"bag {bag}: {num_scans} scans; drop probability {args.drop:g} after the first {args.keep_first}")
    for seed in [None, *args.seeds]:
        rng = np.random.default_rng(seed)
        kept, k = [], -1
        for it in items:
            if isinstance(it, Scan):
                k += 1
                if seed is not None and k >= args.keep_first and rng.random() < args.drop:
                    continue
            kept.append(it)
        t0 = time.perf_counter()
        keyframes = run_agent_on_scans(kept, agent_id=bag.name, config=cfg,
                                       sync=SyncConfig(expect_imu=reader.imu_topic is not None))
        by_segment: dict[str, list] = {}
        for kf in keyframes:
            by_segment.setdefault(kf.segment_id, []).append(kf)
        parts = []
        for seg, kfs in by_segment.items():
            stamps = np.array([kf.stamp_ns for kf in kfs], np.int64)
            T = np.array([kf.T_odom_keyframe for kf in kfs])
            ate = ate_rmse(T, gt.poses_at(bag.name, stamps), align=True) if len(kfs) >= 3 else float("nan")
            parts.append(f"{seg} {ate:.2f} m ({len(kfs)} keyframes)")
        scans = sum(isinstance(it, Scan) for it in kept)
        label = "whole bag" if seed is None else f"seed {seed}"
        print(f"{label}: {scans} scans, {len(by_segment)} segment(s): {', '.join(parts)} "
              f"[{time.perf_counter() - t0:.0f} s]")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
