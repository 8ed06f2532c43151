"""Live against offline on the same bags: `automerge demo` with several start orders beside
`automerge merge`, on one simulated city.

    python bench/live_vs_offline.py --preset demo --seed 1 --order-seeds 11 22 33 --work /tmp/lvo

For every run: clusters (and whether they are the expected ones), wrong merges, the merged
keyframe ATE per cluster (this project's, and evo's `evo_ape -a` on the same poses: one
rigid alignment per cluster), the agents' live global_pose ATE, scans processed without
their IMU samples, time to merge per robot, and the largest difference between a live
keyframe pose and the offline one (odometry frame: the agents' own output) and between a
live merged pose and the offline one (the map frame: the server's output). The offline
run uses the demo's agent settings (config/agent.yaml, one KISS-ICP thread per agent).
Writes WORK/live_vs_offline.json.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def evo_cluster_ate(run_dir: Path, gt, clusters: list[list[str]]) -> dict[str, float]:
    """evo's APE (translation, SE(3) Umeyama alignment without scale) per cluster of a run's
    trajectories/*.tum against the ground truth at the same stamps."""
    from evo.core import metrics, sync
    from evo.core.trajectory import PoseTrajectory3D
    from evo.tools import file_interface

    out = {}
    for k, members in enumerate(clusters):
        est_xyz, est_q, ref_xyz, ref_q, stamps = [], [], [], [], []
        for seg in members:
            path = run_dir / "trajectories" / f"{seg}.tum"
            if not path.is_file():
                continue
            est = file_interface.read_tum_trajectory_file(str(path))
            ref = file_interface.read_tum_trajectory_file(str(gt.root / "ground_truth" / f"{seg.split('#')[0]}.tum"))
            ref, est = sync.associate_trajectories(ref, est, max_diff=1e-3)
            est_xyz.append(est.positions_xyz)
            est_q.append(est.orientations_quat_wxyz)
            ref_xyz.append(ref.positions_xyz)
            ref_q.append(ref.orientations_quat_wxyz)
            stamps.append(est.timestamps)
        if not est_xyz:
            continue
        t = np.arange(sum(len(s) for s in stamps), dtype=float)  # one trajectory per cluster
        est = PoseTrajectory3D(np.concatenate(est_xyz), np.concatenate(est_q), t)
        ref = PoseTrajectory3D(np.concatenate(ref_xyz), np.concatenate(ref_q), t)
        est.align(ref)
        ape = metrics.APE(metrics.PoseRelation.translation_part)
        ape.process_data((ref, est))
        out[str(k)] = round(float(ape.get_statistic(metrics.StatisticsType.rmse)), 3)
    return out


def summarize(name: str, run_dir: Path, gt, offline_dir: Path | None) -> dict:
    report = json.loads((run_dir / "report.json").read_text())
    ev = report.get("evaluation", {})
    row = {
        "run": name,
        "clusters": report["clusters"],
        "clusters_match": ev.get("clusters_match"),
        "wrong_merges": ev.get("wrong_merges"),
        "ate_m": {k: c["ate_rmse_m"] for k, c in ev.get("clusters_ate", {}).items()},
        "evo_ate_m": evo_cluster_ate(run_dir, gt, report["clusters"]),
        "live_global_pose_ate_m": {k: c.get("global_pose_live_ate_rmse_m")
                                   for k, c in ev.get("clusters_ate", {}).items()},
        "scans_without_imu": ev.get("scans_without_imu"),
        "time_to_merge_s": ev.get("time_to_merge_s"),
        "failures": ev.get("failures"),
        # what each robot sent, per km of its drive (the compact wire format's sizes)
        "bytes_per_km": ev.get("bytes_per_km"),
        "geometry_messages": {s: v.get("geometry_messages") for s, v in (report.get("bytes_received") or {}).items()},
    }
    if offline_dir is not None:
        from automerge_core.eval.metrics import max_tum_difference_m

        row["max_keyframe_difference_m"] = max_tum_difference_m(run_dir, offline_dir, "odometry")
        row["max_merged_difference_m"] = max_tum_difference_m(run_dir, offline_dir, "trajectories")
    return row


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="demo")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--order-seeds", type=int, nargs="+", default=[11, 22, 33])
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--stagger-s", type=float, default=None, help="passed to automerge demo (default: its own)")
    ap.add_argument("--config-dir", type=Path, default=None,
                    help="passed to automerge demo: agent.yaml and server.yaml of the live runs (default: config/)."
                         " The offline run keeps config/: settings that only shape a live server's schedule"
                         " (reverify_growth, the verification budget) must leave its result as it is")
    args = ap.parse_args()

    from automerge_core.sim import load_ground_truth
    from automerge_ros.launch.demo import ensure_dataset

    args.work.mkdir(parents=True, exist_ok=True)
    data = args.work / "data"
    dataset = ensure_dataset(data, args.preset, args.seed)
    gt = load_ground_truth(dataset)
    offline = args.work / "offline"
    if not (offline / "report.json").is_file():
        with tempfile.NamedTemporaryFile("w", suffix=".yaml", delete=False) as f:
            # the demo's agents: config/agent.yaml with one KISS-ICP thread each
            f.write("automerge_agent:\n  ros__parameters:\n    odometry.max_num_threads: 1\n")
        subprocess.run(["automerge", "merge", "--out", str(offline), "--config", f.name, "--jobs", "1",
                        "--ground-truth", str(dataset / "ground_truth.json"),
                        *[str(dataset / s) for s in sorted(gt.segments)]], check=True)
    rows = [summarize("offline (automerge merge)", offline, gt, None)]
    for k in args.order_seeds:
        run = args.work / f"live_order{k}"
        cmd = ["automerge", "demo", "--preset", args.preset, "--seed", str(args.seed), "--data", str(data),
               "--out", str(run), "--order-seed", str(k)]
        if args.stagger_s is not None:
            cmd += ["--stagger-s", str(args.stagger_s)]
        if args.config_dir is not None:
            cmd += ["--config-dir", str(args.config_dir)]
        rc = subprocess.run(cmd).returncode
        row = summarize(f"live, --order-seed {k}", run, gt, offline)
        row["demo_exit_status"] = rc
        rows.append(row)
    (args.work / "live_vs_offline.json").write_text(json.dumps(rows, indent=2) + "\n")
    print(f"\n{args.preset} seed {args.seed}: live (automerge demo) beside offline (automerge merge)")
    print("| run | clusters as expected | wrong merges | merged ATE m (ours / evo) | live global_pose ATE m |"
          " scans without IMU | time to merge s | max keyframe diff to offline m |"
          " max merged pose diff to offline m | MB per km per robot (sub-maps sent) | exit |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        ate = ", ".join(f"{r['ate_m'][k]} / {r['evo_ate_m'].get(k)}" for k in r["ate_m"])
        live = ", ".join(str(v) for v in r["live_global_pose_ate_m"].values())
        wrong = ", ".join(f"{w['segment']} {w['error_m']:.1f} m" for w in r["wrong_merges"] or []) or "none"
        imu = sum((r["scans_without_imu"] or {}).values()) if r["scans_without_imu"] is not None else "-"
        ttm = ", ".join(f"{a} {v}" for a, v in (r["time_to_merge_s"] or {}).items()) or "-"
        diff, merged = r.get("max_keyframe_difference_m", "-"), r.get("max_merged_difference_m", "-")
        sent = ", ".join(f"{a} {v / 1e6:.2f} ({r['geometry_messages'].get(a)})"
                         for a, v in sorted((r.get("bytes_per_km") or {}).items())) or "-"
        print(f"| {r['run']} | {r['clusters_match']} | {wrong} | {ate} | {live or '-'} | {imu} | {ttm} |"
              f" {diff if isinstance(diff, str) else f'{diff:.4f}'} |"
              f" {merged if isinstance(merged, str) else f'{merged:.4f}'} | {sent} |"
              f" {r.get('demo_exit_status', '-')} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
