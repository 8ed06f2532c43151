"""Whole trajectories: how many pieces an odometry failure leaves, and whether they end in one cluster.

    python bench/odometry_breaks.py --preset demo --seed 1 --work /tmp/breaks_demo
    python bench/odometry_breaks.py --preset degenerate --seed 0 --work /tmp/breaks_deg

Generates the preset (unless WORK holds it), runs the agent on every bag twice,
"before" (``odometry.keep_chain: false`` and no links: every implausible
registration restarts KISS-ICP and starts an unlinked piece) and "after" (the
defaults: the chain is kept, a restart the motion model bridges is linked), then
the server offline on each. Prints per mode:

- pieces per recording (segments the agent made of each bag);
- per connected group of recordings (joined by true overlaps of 50 m or more, and
  every recording on its own otherwise) the share of its keyframes in its largest
  cluster (target: 0.95 or more);
- overlap precision / recall (50 m or more), wrong merges, merged keyframe ATE.

Keyframes are cached in WORK/keyframes_<mode>.pkl; figures go to WORK/breaks.json.
"""

from __future__ import annotations

import argparse
import json
import pickle
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))

from eval_sim import _evaluate  # noqa: E402  (bench/ is not a package)

from automerge_core.agent.pipeline import AgentConfig, run_agent_on_bag  # noqa: E402
from automerge_core.server.clustering import connected_components  # noqa: E402
from automerge_core.server.merge_server import MergeServer, ServerConfig  # noqa: E402
from automerge_core.sim import load_ground_truth  # noqa: E402


def _config(mode: str) -> AgentConfig:
    cfg = AgentConfig()
    if mode == "before":
        cfg.odometry.keep_chain = False
        cfg.odometry.link_max_gap_s = 1e-9  # no link bridges anything
    return cfg


def _keyframes(work: Path, mode: str) -> tuple[dict, dict]:
    cache = work / f"keyframes_{mode}.pkl"
    if cache.exists():
        return pickle.loads(cache.read_bytes())
    kfs, stats = {}, {}
    from automerge_core.agent.pipeline import AgentPipeline

    for bag in sorted(p for p in work.iterdir() if p.is_dir() and (p / "metadata.yaml").exists()):
        pipe = AgentPipeline(_config(mode), bag.name)
        kfs[bag.name] = run_agent_on_bag(bag, pipeline=pipe, progress=True)
        stats[bag.name] = {k: v for k, v in pipe.stats.items() if k.startswith(("odometry_", "segments"))}
    cache.write_bytes(pickle.dumps((kfs, stats)))
    return kfs, stats


def _shares(result, gt, kfs: dict) -> list[dict]:
    """Per connected group of recordings: its keyframes' share in its largest cluster."""
    recordings = sorted(kfs)
    true = {(o["a"], o["b"]): 1.0 for o in gt.overlaps if o["length_m"] >= 50.0}
    out = []
    for group in connected_components(recordings, true):
        members = {s for s in result.cluster_of if s.split("#")[0] in group}
        total = sum(len(result.stamps_ns[s]) for s in members)
        per_cluster: dict[int, int] = {}
        for s in members:
            c = result.cluster_of[s]
            per_cluster[c] = per_cluster.get(c, 0) + len(result.stamps_ns[s])
        out.append({"recordings": group, "pieces": len(members), "clusters": len(per_cluster),
                    "largest_share": round(max(per_cluster.values()) / total, 3) if total else 0.0})
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="demo")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--work", required=True, help="folder for the simulated bags and caches")
    ap.add_argument("--modes", default="before,after")
    args = ap.parse_args()
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    if not (work / "ground_truth.json").exists():
        subprocess.run(["automerge", "sim", "--preset", args.preset, "--seed", str(args.seed), "--out", str(work)],
                       check=True)
    gt = load_ground_truth(work)
    report = {}
    for mode in args.modes.split(","):
        kfs, stats = _keyframes(work, mode)
        srv = MergeServer(ServerConfig())
        for ks in kfs.values():
            for k in ks:
                srv.add_keyframe(k)
        r = srv.update()
        ev = _evaluate(r, gt)
        shares = _shares(r, gt, kfs)
        pieces = {rec: len({k.segment_id for k in ks}) for rec, ks in kfs.items()}
        report[mode] = {"pieces": pieces, "groups": shares, "agent": stats, "links": r.links, **ev}
        print(f"\n== {args.preset} seed {args.seed}: {mode}")
        print("pieces per recording:", pieces)
        for g in shares:
            print(f"  group {'+'.join(g['recordings'])}: {g['pieces']} pieces in {g['clusters']} clusters, "
                  f"largest cluster holds {g['largest_share']:.1%} of its keyframes")
        print(f"links: {sum(ln['accepted'] for ln in r.links)} accepted of {len(r.links)}")
        print(f"overlap precision {ev['precision']}, recall (>= 50 m) {ev['recall_50m']}, "
              f"wrong merges {ev['wrong_merges']}")
        print("merged ATE [m]:", ev["ate_aligned_m"])
    (work / "breaks.json").write_text(json.dumps(report, indent=1, default=str) + "\n")
    print(f"\nwrote {work / 'breaks.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
