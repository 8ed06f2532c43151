"""Evaluate the merge server on a simulated city: overlaps, wrong merges, ATE, growth run.

    python bench/eval_sim.py --preset tiny --seed 0 --work /tmp/eval_tiny [--growth-chunk-m 300]
    python bench/eval_sim.py --preset demo --seed 1 --work /tmp/eval_demo1 --descriptor fused

Generates the preset (unless WORK already holds it), runs the agent pipeline on
every bag (keyframes cached in WORK/keyframes.pkl, or keyframes_<model id>.pkl
for an agent descriptor other than config/agent.yaml's), then the server offline
(all keyframes, one update) and, with --growth-chunk-m, a growth run: every
segment revealed in chunks of that length, an update after each stage, the
clusters of every stage printed; the final clusters must equal the offline
ones. Prints the figures and writes WORK/eval.json.
"""

from __future__ import annotations

import argparse
import json
import pickle
import subprocess
import sys
import time
from pathlib import Path


from automerge_core.eval.metrics import (cluster_ate, overlap_precision_recall, wrong_merges_from_poses)
from automerge_core.server.merge_server import MergeServer, ServerConfig


def keyframes_cache(work: Path, descriptor: str | None = None) -> Path:
    """Where the agent keyframes of ``work`` are cached: keyframes.pkl for the agent config's
    descriptor (what bench_place_lanes.py and wire_bytes.py read), keyframes_<model id>.pkl
    for another one named (other weights, other keyframes)."""
    if descriptor is None:
        return work / "keyframes.pkl"
    from automerge_core.descriptor import get_descriptor

    return work / f"keyframes_{get_descriptor(descriptor).model_id}.pkl"


def _keyframes(work: Path, preset: str, seed: int, descriptor: str | None = None) -> dict:
    cache = keyframes_cache(work, descriptor)
    if cache.exists():
        return pickle.loads(cache.read_bytes())
    if not (work / "ground_truth.json").exists():
        subprocess.run(["automerge", "sim", "--preset", preset, "--seed", str(seed), "--out", str(work)],
                       check=True)
    from automerge_core.agent.pipeline import AgentConfig, run_agent_on_bag

    config = AgentConfig()
    if descriptor is not None:
        config.descriptor.model = descriptor
    kfs = {}
    for bag in sorted(p for p in work.iterdir() if p.is_dir() and (p / "metadata.yaml").exists()):
        kfs[bag.name] = run_agent_on_bag(bag, config, progress=True)
    cache.write_bytes(pickle.dumps(kfs))
    return kfs


def _evaluate(r, gt) -> dict:
    found = sorted({(o.seg_a.split("#")[0], o.seg_b.split("#")[0]) for o in r.overlaps if o.accepted})
    pr = overlap_precision_recall(found, gt.overlaps, min_length_m=50.0)
    world = {s: gt.poses_at(s, r.stamps_ns[s]) for s in r.cluster_of}
    ate = cluster_ate(r.clusters, r.poses, world, {s: world[s][0] for s in world})  # unaligned uses poses
    return {"clusters": r.clusters, "precision": pr["precision"], "recall_50m": pr["recall"],
            "false_positives": pr["false_positives"], "missed": pr["missed"],
            "wrong_merges": wrong_merges_from_poses(r.clusters, r.poses, world),
            "ate_aligned_m": {",".join(a["segments"]): round(a["ate_rmse_aligned_m"], 3) for a in ate},
            "closures": {"accepted": r.stats["closures_accepted"], "rejected": r.stats["closures_rejected"]}}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--work", required=True, help="folder for the simulated bags and caches")
    ap.add_argument("--growth-chunk-m", type=float, default=0.0, help="growth run chunk length (0: none)")
    ap.add_argument("--max-optimized-segments", type=int, default=0,
                    help="growth run: ServerConfig.max_optimized_segments (default: the config's), to see "
                         "what freezing settled segments costs")
    ap.add_argument("--descriptor", default=None,
                    help="the agents' place descriptor (registry name; default: the agent config's)")
    args = ap.parse_args()
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    from automerge_core.sim import load_ground_truth

    kfs = _keyframes(work, args.preset, args.seed, args.descriptor)
    gt = load_ground_truth(work)
    srv = MergeServer(ServerConfig())
    for ks in kfs.values():
        for k in ks:
            srv.add_keyframe(k)
    t0 = time.perf_counter()
    offline = srv.update()
    out = {"offline": _evaluate(offline, gt), "offline_update_s": time.perf_counter() - t0}
    print(json.dumps(out["offline"], indent=1, default=str))
    if args.growth_chunk_m > 0:
        config = ServerConfig()
        if args.max_optimized_segments:
            config.max_optimized_segments = args.max_optimized_segments
        srv = MergeServer(config)
        stages = []
        allk = [k for ks in kfs.values() for k in ks]
        step = args.growth_chunk_m
        limit = step
        while True:
            batch = [k for k in allk if limit - step <= k.distance_m < limit]
            for k in batch:
                srv.add_keyframe(k)
            r = srv.update()
            stages.append({"revealed_m": limit, "clusters": r.clusters, "frozen": r.stats["segments_frozen"]})
            print(f"growth: segments revealed up to {limit:.0f} m -> clusters {r.clusters}, "
                  f"{r.stats['segments_frozen']} segments frozen")
            if all(k.distance_m < limit for k in allk):
                break
            limit += step
        r = srv.update()  # the last stage's freezes take effect
        out["growth"] = stages
        out["growth_final"] = _evaluate(r, gt)
        out["growth_final_equals_offline"] = r.clusters == offline.clusters
        print("growth final:", json.dumps(out["growth_final"]["ate_aligned_m"]), "frozen:",
              r.stats["segments_frozen"])
        print("growth final == offline:", out["growth_final_equals_offline"])
    out["descriptor"] = next(iter(k.model for ks in kfs.values() for k in ks), None)
    (work / "eval.json").write_text(json.dumps(out, indent=1, default=str) + "\n")
    print(f"offline update {out['offline_update_s']:.1f} s; wrote {work / 'eval.json'}")
    ok = out["offline"]["precision"] == 1.0 and not out["offline"]["wrong_merges"]
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
