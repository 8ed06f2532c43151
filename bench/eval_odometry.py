"""Odometry tilt against gravity on a simulated folder: what blurs (or keeps crisp) the sub-maps.

    python bench/eval_odometry.py --work DIR [--segments seg_00,seg_02] [--max-scans 600]
    python bench/eval_odometry.py --work DIR --set gravity.imu_gyro_tilt=false --set gravity.imu_time_constant_s=1

Runs the agent's odometry (config/agent.yaml's `odometry` and `gravity`, with
`--set` overrides) over the bags of an `automerge sim` folder (simulated with
--preset/--seed if missing) and compares every scan's pose with the ground truth:

- absolute tilt: angle between the estimated and the true "up" in the sensor
  frame (the odometry frame is gravity-aligned when an IMU is used);
- over every 50 m of path: the relative rotation error, its tilt part and the
  vertical error of the relative translation (what a sub-map of +-50 m sees);
- end-point drift: the last position's error after aligning the first poses by
  position and yaw, in % of the path length;
- ATE: RMSE of all scan positions after one rigid alignment, and its vertical part.

The first `--skip` scans (the start's running mean, 10 s) are left out. Prints
per segment and the median over all.
"""

from __future__ import annotations

import argparse
import subprocess
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from automerge_core.config import with_overrides
from automerge_core.eval.metrics import rigid_align
from automerge_core.io.rosbag import iter_sensor_data
from automerge_core.agent.odometry import Odometry
from automerge_core.types import Scan

_UP = np.array([0.0, 0.0, 1.0])


def tilt_errors(P: np.ndarray, G: np.ndarray, skip: int, window_m: float = 50.0) -> dict[str, np.ndarray]:
    """Absolute tilt [deg] per scan and relative rotation / tilt [deg] and dz [m] per window."""
    up_est = np.einsum("nji,j->ni", P[:, :3, :3], _UP)
    up_gt = np.einsum("nji,j->ni", G[:, :3, :3], _UP)
    absolute = np.degrees(np.arccos(np.clip(np.sum(up_est * up_gt, axis=1), -1.0, 1.0)))[skip:]
    dist = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(G[:, :3, 3], axis=0), axis=1))]
    rot, tilt, dz = [], [], []
    for a in range(skip, len(P), 5):
        b = int(np.searchsorted(dist, dist[a] + window_m))
        if b >= len(P):
            break
        E = (G[a, :3, :3].T @ G[b, :3, :3]).T @ (P[a, :3, :3].T @ P[b, :3, :3])
        rot.append(np.degrees(np.linalg.norm(Rotation.from_matrix(E).as_rotvec())))
        tilt.append(np.degrees(np.arccos(np.clip((E @ _UP)[2], -1.0, 1.0))))
        te = P[a, :3, :3].T @ (P[b, :3, 3] - P[a, :3, 3])
        tg = G[a, :3, :3].T @ (G[b, :3, 3] - G[a, :3, 3])
        dz.append(abs(te[2] - tg[2]))
    return {"abs_tilt_deg": absolute, "rot_deg": np.array(rot), "tilt_deg": np.array(tilt), "dz_m": np.array(dz)}


def end_point_drift_pct(P: np.ndarray, G: np.ndarray) -> float:
    """Last position's error [% of the path] after aligning the first poses by position and yaw."""
    dyaw = np.arctan2(G[0, 1, 0], G[0, 0, 0]) - np.arctan2(P[0, 1, 0], P[0, 0, 0])
    Rz = Rotation.from_euler("z", dyaw).as_matrix()
    end = Rz @ (P[-1, :3, 3] - P[0, :3, 3]) + G[0, :3, 3]
    length = np.sum(np.linalg.norm(np.diff(G[:, :3, 3], axis=0), axis=1))
    return float(100.0 * np.linalg.norm(end - G[-1, :3, 3]) / length)


def ate_m(P: np.ndarray, G: np.ndarray) -> tuple[float, float]:
    """(ATE RMSE, its vertical RMSE) [m] of the positions after a rigid alignment."""
    p, q = P[:, :3, 3], G[:, :3, 3]
    A = rigid_align(p, q)
    err = p @ A[:3, :3].T + A[:3, 3] - q
    return float(np.sqrt(np.mean(np.sum(err**2, axis=1)))), float(np.sqrt(np.mean(err[:, 2] ** 2)))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 epilog=__doc__.split("\n", 2)[2], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, required=True, help="`automerge sim` folder (simulated if missing)")
    ap.add_argument("--preset", default="demo", help="preset to simulate if WORK is empty (default demo)")
    ap.add_argument("--seed", type=int, default=1, help="seed to simulate if WORK is empty (default 1)")
    ap.add_argument("--segments", help="comma-separated segment names (default: all)")
    ap.add_argument("--max-scans", type=int, default=0, help="scans per segment (default: all)")
    ap.add_argument("--skip", type=int, default=100, help="scans left out at each start (default 100)")
    ap.add_argument("--config", type=Path, default=Path(__file__).resolve().parents[1] / "config" / "agent.yaml")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.NAME=VALUE",
                    help="override an odometry/gravity parameter, e.g. gravity.imu_gyro_tilt=false")
    args = ap.parse_args()

    if not (args.work / "ground_truth.json").exists():
        subprocess.run(["automerge", "sim", "--preset", args.preset, "--seed", str(args.seed),
                        "--out", str(args.work)], check=True)
    from automerge_core.sim import load_ground_truth

    from automerge_core.node_config import load_node_parameters

    cfg = with_overrides(load_node_parameters(args.config, "automerge_agent")[0], args.set)
    gt = load_ground_truth(args.work)
    names = args.segments.split(",") if args.segments else sorted(gt.segments)
    total: dict[str, list[np.ndarray]] = {}
    print(f"{'segment':>10} {'scans':>6} {'tilt med':>9} {'p90':>6} {'50m rot':>8} {'tilt':>6} {'p90':>6} "
          f"{'dz m':>6} {'drift %':>8} {'ATE m':>6} {'ATE z':>6}")
    for name in names:
        st, T_gt = gt.poses(name)
        odo = Odometry(cfg.odometry, cfg.gravity)
        P, G = [], []
        for item in iter_sensor_data(args.work / name):
            if not isinstance(item, Scan):
                odo.add_imu(item)
                continue
            res = odo.register(item)
            if res.new_segment and P:
                break  # an odometry restart: a new frame, compare the first one only
            P.append(res.T_odom_sensor)
            G.append(T_gt[int(np.clip(np.searchsorted(st, item.stamp_ns), 0, len(st) - 1))])
            if args.max_scans and len(P) >= args.max_scans:
                break
        P, G = np.array(P), np.array(G)
        e = tilt_errors(P, G, args.skip)
        drift = end_point_drift_pct(P, G)
        ate, ate_z = ate_m(P, G)
        for k, v in e.items():
            total.setdefault(k, []).append(v)
        print(f"{name:>10} {len(P):6d} {np.median(e['abs_tilt_deg']):9.2f} {np.percentile(e['abs_tilt_deg'], 90):6.2f} "
              f"{np.median(e['rot_deg']):8.2f} {np.median(e['tilt_deg']):6.2f} {np.percentile(e['tilt_deg'], 90):6.2f} "
              f"{np.median(e['dz_m']):6.2f} {drift:8.2f} {ate:6.2f} {ate_z:6.2f}")
    a = {k: np.concatenate(v) for k, v in total.items()}
    print(f"{'all':>10} {'':6} {np.median(a['abs_tilt_deg']):9.2f} {np.percentile(a['abs_tilt_deg'], 90):6.2f} "
          f"{np.median(a['rot_deg']):8.2f} {np.median(a['tilt_deg']):6.2f} {np.percentile(a['tilt_deg'], 90):6.2f} "
          f"{np.median(a['dz_m']):6.2f}")
    print("(tilt: deg against gravity, after the first", args.skip, "scans; 50m: relative error over 50 m of path)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
