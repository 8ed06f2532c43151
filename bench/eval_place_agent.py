"""Place recognition on the agent's own sub-maps (built from odometry), not ground-truth crops.

    python bench/eval_place_agent.py --work /tmp/eval_demo1 [--descriptors fused,bev_spectrum,...]

`automerge eval-place` cuts its sub-maps from scans placed with the simulator's
ground truth. The agent builds them from KISS-ICP odometry instead, whose small
vertical drift over a sub-map's 100 m blurs the ground and the walls' lower
edges. This bench runs the agent pipeline over every bag of an `automerge sim`
folder (the one bench/eval_sim.py uses; simulated if missing), keeps every
keyframe's sub-map as the descriptor sees it (travel frame; cached in
WORK/agent_submaps.npz), places it with ground truth, and scores each
descriptor with eval-place's metrics: every keyframe queries the keyframes of
the other segments; a retrieval within 10 m is correct (Recall@1 over the
queries that have one, Recall@25, max F1 of the top-1 retrievals). Also prints
how far the agent's ground is from a plane (residual std) next to the
ground-truth crops' (from a cached `automerge train` set, when given).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from automerge_core.descriptor.evaluation import make_embedders, retrieval_metrics


def _record(work: Path, preset: str, seed: int) -> dict[str, np.ndarray]:
    """Every keyframe's sub-map (travel frame), segment and ground-truth position."""
    cache = work / "agent_submaps.npz"
    if cache.exists():
        return dict(np.load(cache))
    if not (work / "ground_truth.json").exists():
        subprocess.run(["automerge", "sim", "--preset", preset, "--seed", str(seed), "--out", str(work)],
                       check=True)
    from automerge_core.agent.pipeline import AgentConfig, AgentPipeline, run_agent_on_bag
    from automerge_core.sim import load_ground_truth

    gt = load_ground_truth(work)
    clouds, seg_ids, xy = [], [], []
    for bag in sorted(p for p in work.iterdir() if p.is_dir() and (p / "metadata.yaml").exists()):
        pipe = AgentPipeline(AgentConfig(), bag.name)
        seen: list[np.ndarray] = []
        real = pipe.descriptor.compute
        pipe.descriptor.compute = lambda pts, real=real, seen=seen: (seen.append(np.array(pts)), real(pts))[1]
        kfs = run_agent_on_bag(bag, pipeline=pipe, progress=True)
        for kf, cloud in zip(kfs, seen):
            st, T = gt.poses(kf.segment_id.split("#")[0])
            i = int(np.clip(np.searchsorted(st, kf.stamp_ns), 0, len(st) - 1))
            clouds.append(cloud.astype(np.float32))
            seg_ids.append(kf.segment_id)
            xy.append(T[i][:2, 3])
    out = {"points": np.concatenate(clouds), "offsets": np.cumsum([0] + [len(c) for c in clouds]),
           "segments": np.array(seg_ids), "xy": np.array(xy)}
    np.savez(cache, **out)
    return out


def ground_residual_m(points: np.ndarray) -> float:
    """Std [m] of the lowest point per 2 m cell about a robustly fitted plane."""
    cell = np.floor(points[:, :2] / 2.0).astype(np.int64)
    key = cell[:, 0] * 1_000_003 + cell[:, 1]
    order = np.lexsort((points[:, 2], key))
    first = np.r_[True, key[order][1:] != key[order][:-1]]
    g = points[order][first].astype(np.float64)
    res = np.zeros(1)
    for _ in range(3):
        A = np.c_[g[:, :2], np.ones(len(g))]
        sol = np.linalg.lstsq(A, g[:, 2], rcond=None)[0]
        res = g[:, 2] - A @ sol
        g = g[np.abs(res) < max(0.3, 2 * res.std())]
    return float(res.std())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", required=True, help="an `automerge sim` folder (simulated there if empty)")
    ap.add_argument("--preset", default="demo")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--descriptors", default="fused,projection,point,scancontext,bev_spectrum")
    ap.add_argument("--weights", help="network weights (default: the shipped ones)")
    ap.add_argument("--gt-set", help="an `automerge train` cache .npz of the same city, for the ground figure")
    ap.add_argument("--radius-m", type=float, default=10.0)
    args = ap.parse_args()
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    rec = _record(work, args.preset, args.seed)
    off = rec["offsets"]
    clouds = [rec["points"][off[i]:off[i + 1]] for i in range(len(off) - 1)]
    seg, xy = rec["segments"], rec["xy"]
    other = seg[:, None] != seg[None, :]
    near = np.linalg.norm(xy[:, None] - xy[None], axis=2) < args.radius_m
    correct = other & near
    every = max(1, len(clouds) // 60)
    ground = {"agent": float(np.median([ground_residual_m(c) for c in clouds[::every]]))}
    if args.gt_set:
        from automerge_core.descriptor.dataset import SubmapSet

        data = SubmapSet.load(args.gt_set)
        crops = [data.cloud(i) for i in range(0, len(data), max(1, len(data) // 60))]
        ground["ground_truth_crops"] = float(np.median([ground_residual_m(c) for c in crops]))
    print(f"{len(clouds)} keyframes of {len(set(seg.tolist()))} segments, "
          f"{int(correct.any(1).sum())} with a keyframe of another segment within {args.radius_m:g} m; "
          f"ground residual std (median) {json.dumps({k: round(v, 3) for k, v in ground.items()})}")
    results = {"ground_residual_std_m": ground}
    for emb in make_embedders(args.descriptors.split(","), args.weights):
        codes = emb.encode(clouds)
        scores = np.stack([emb.score(codes[i], codes) for i in range(len(clouds))])
        scores[~other] = -np.inf  # the query's own segment is not searched
        m = retrieval_metrics(scores, correct, 25)
        results[emb.name] = {k: m[k] for k in ("recall_at_1", "max_f1", "num_with_positive")}
        results[emb.name]["recall_at_25"] = m["recall_at_n"][-1]
        print(f"{emb.name:>13}: Recall@1 {m['recall_at_1']:.3f}  Recall@25 {m['recall_at_n'][-1]:.3f}  "
              f"max F1 {m['max_f1']:.3f}")
    (work / "place_agent.json").write_text(json.dumps(results, indent=1) + "\n")
    print(f"wrote {work / 'place_agent.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
