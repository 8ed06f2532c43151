"""Cross-segment place retrieval by driving direction: what the merge server needs of a descriptor.

    python bench/bench_place_lanes.py --work /tmp/eval_demo7 [--work DIR ...]

WORK is a folder of bench/eval_sim.py (simulated bags, ground truth and the
agents' keyframes cached in keyframes.pkl). Every keyframe that has a keyframe
of another segment within 8 m (ground truth) is a query; it retrieves the most
similar keyframe among the other segments' (cosine of the vectors, as the
server compares them), and is correct within 10 m. Queries are split by the
direction of that other traversal: "same" or "reverse" (another lane, a few
metres to the side, facing the other way). Descriptors are recomputed from the
keyframes' wire sub-maps (what the server receives: 1 m voxels, at most 8,000
points, in the travel frame), so the figures compare descriptors on equal
footing but are not those of the agents' dense sub-maps. Prints a table;
asserts nothing.
"""

from __future__ import annotations

import argparse
import pickle
import time
from pathlib import Path

import numpy as np

from automerge_core.descriptor import get_descriptor
from automerge_core.geometry import rot_z
from automerge_core.sim import load_ground_truth


def _load(work: Path):
    kfs = pickle.loads((work / "keyframes.pkl").read_bytes())
    gt = load_ground_truth(work)
    seg, keyframes, T_world = [], [], []
    for name, ks in kfs.items():
        stamps, T = gt.poses(name.split("#")[0])
        at = np.clip(np.searchsorted(stamps, [k.stamp_ns for k in ks]), 0, len(stamps) - 1)
        for k, i in zip(ks, at):
            if k.submap is not None:
                seg.append(name)
                keyframes.append(k)
                T_world.append(T[i])
    return np.array(seg), keyframes, np.stack(T_world)


def _travel_frame(kfs: list, seg: np.ndarray) -> list[np.ndarray]:
    """Wire sub-maps rotated into the travel frame (centred chord of the keyframe positions)."""
    out = []
    for n, k in enumerate(kfs):
        prev = n - 1 if n > 0 and seg[n - 1] == seg[n] else n
        nxt = n + 1 if n + 1 < len(kfs) and seg[n + 1] == seg[n] else n
        chord = kfs[nxt].T_odom_keyframe[:3, 3] - kfs[prev].T_odom_keyframe[:3, 3]
        local = k.T_odom_keyframe[:3, :3].T @ chord
        yaw = float(np.arctan2(local[1], local[0])) if np.hypot(local[0], local[1]) > 0.5 else 0.0
        out.append(k.submap.astype(np.float64) @ rot_z(yaw))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, action="append", required=True)
    ap.add_argument("--descriptors", default="scancontext,bev_spectrum",
                    help="registry names (the networks expect dense sub-maps, not wire copies)")
    args = ap.parse_args()
    names = [n.strip() for n in args.descriptors.split(",") if n.strip()]
    descs = {n: get_descriptor(n) for n in names}
    print(f"{'dataset':14s} {'descriptor':13s} {'R@1 all':>8s} {'same':>12s} {'reverse':>12s} {'ms':>6s}")
    for work in args.work:
        seg, kfs, T_world = _load(work)
        clouds = _travel_frame(kfs, seg)
        pos = T_world[:, :2, 3]
        dist = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
        other = seg[:, None] != seg[None]
        near = np.where(other, dist, np.inf)
        has = near.min(axis=1) < 8.0
        nn = near.argmin(axis=1)
        heading = np.arctan2(T_world[:, 1, 0], T_world[:, 0, 0])
        rel = np.abs(np.angle(np.exp(1j * (heading - heading[nn]))))
        reverse = rel > np.pi / 2
        for name, d in descs.items():
            t0 = time.perf_counter()
            V = np.stack([d.compute(c) for c in clouds])
            ms = (time.perf_counter() - t0) / len(clouds) * 1000
            S = np.where(other, V @ V.T, -np.inf)
            ok = dist[np.arange(len(S)), S.argmax(axis=1)] < 10.0
            cell = [f"{ok[has & m].mean():.3f} ({int((has & m).sum()):3d})" for m in (~reverse, reverse)]
            print(f"{work.name:14s} {name:13s} {ok[has].mean():8.3f} {cell[0]:>12s} {cell[1]:>12s} {ms:6.1f}")


if __name__ == "__main__":
    main()
