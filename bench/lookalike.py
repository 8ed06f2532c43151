"""Look-alike streets: overlaps found and wrong merges on one-template cities, by dropout.

    python bench/lookalike.py --work /tmp/lookalike [--dropouts 0.05,0.10,0.15,0.25] [--seed 0]
        [--presets tiny:0,aliasing:0] [--plot docs/lookalike_recall.png]

For every dropout level it simulates the look-alike preset (``automerge sim --preset
lookalike --city template_dropout=D``: one template everywhere, a regular grid, two
parallel streets that share no road, two true overlaps; bags in WORK/d<D>), runs the
agent pipeline with --descriptor on every bag (keyframes cached as bench/eval_sim.py
names them: WORK/d<D>/keyframes.pkl, or keyframes_<model id>.pkl for --descriptor), then
the server offline twice: with the
distinctiveness test (the default) and without it (``distinct.enabled: false``, the
server before it). For each preset:seed in --presets
(the existing cities, in WORK/<preset>_<seed>) it does the same, to show that their
recall does not change. Prints one row per city and server, writes WORK/lookalike.json
and the plot of recall against dropout.
"""

from __future__ import annotations

import argparse
import json
import pickle
import sys
from pathlib import Path


from automerge_core.eval.metrics import overlap_precision_recall, wrong_merges_from_poses
from automerge_core.server.merge_server import MergeServer, ServerConfig
from eval_sim import keyframes_cache  # bench/: the same cache names as eval_sim's folders


def _keyframes(work: Path, preset, descriptor: str | None) -> dict:
    cache = keyframes_cache(work, descriptor)
    if cache.exists():
        return pickle.loads(cache.read_bytes())
    from automerge_core.agent.pipeline import AgentConfig, run_agent_on_bag
    from automerge_core.sim.generate import generate_dataset

    if not (work / "ground_truth.json").exists():
        generate_dataset(work, preset, preset_seed(work), overwrite=True, progress=False)
    config = AgentConfig()
    if descriptor is not None:
        config.descriptor.model = descriptor
    kfs = {bag.name: run_agent_on_bag(bag, config, progress=False)
           for bag in sorted(p for p in work.iterdir() if p.is_dir() and (p / "metadata.yaml").exists())}
    cache.write_bytes(pickle.dumps(kfs))
    return kfs


_SEEDS: dict[Path, int] = {}


def preset_seed(work: Path) -> int:
    return _SEEDS[work]


def _merge(kfs: dict, gt, enabled: bool) -> dict:
    config = ServerConfig()
    config.distinct.enabled = enabled
    srv = MergeServer(config)
    for ks in kfs.values():
        for k in ks:
            srv.add_keyframe(k)
    r = srv.update()
    found = sorted({(o.seg_a, o.seg_b) for o in r.overlaps if o.accepted})
    pr = overlap_precision_recall(found, gt.overlaps, min_length_m=50.0)
    world = {s: gt.poses_at(s, r.stamps_ns[s]) for s in r.cluster_of}
    wrong = wrong_merges_from_poses(r.clusters, r.poses, world)
    held = [f"{o.seg_a}-{o.seg_b} {o.direction} {o.length_m:.0f} m" for o in r.overlaps if o.status == "ambiguous"]
    return {"clusters": r.clusters, "precision": pr["precision"], "recall_50m": pr["recall"],
            "false_positives": pr["false_positives"], "missed": pr["missed"], "wrong_merges": wrong,
            "ambiguous": held, "closures_accepted": r.stats["closures_accepted"]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", required=True, help="folder for the simulated bags and caches")
    ap.add_argument("--dropouts", default="0.05,0.10,0.15,0.25", help="template_dropout levels")
    ap.add_argument("--seed", type=int, default=0, help="seed of the look-alike cities")
    ap.add_argument("--presets", default="tiny:0,aliasing:0", help="existing cities, preset:seed,... ('' none)")
    ap.add_argument("--plot", default="", help="write recall against dropout here (PNG)")
    ap.add_argument("--descriptor", default=None,
                    help="the agents' place descriptor (registry name; default: the agent config's)")
    args = ap.parse_args()
    from automerge_core.agent.pipeline import DescriptorConfig
    from automerge_core.sim import load_ground_truth
    from automerge_core.sim.presets import get_preset, lookalike_preset

    descriptor = args.descriptor or DescriptorConfig().model  # for the plot's title
    work = Path(args.work)
    cities = [(f"lookalike d={d}", work / f"d{d}", lookalike_preset(dropout=float(d)), args.seed, float(d))
              for d in args.dropouts.split(",") if d]
    cities += [(p, work / f"{p.split(':')[0]}_{p.split(':')[1]}", get_preset(p.split(":")[0]),
                int(p.split(":")[1]), None) for p in args.presets.split(",") if p]
    rows = []
    print(f"{'city':<22} {'server':<14} {'recall':>6} {'precision':>9} {'wrong':>5}  held as ambiguous")
    for label, folder, preset, seed, dropout in cities:
        folder.mkdir(parents=True, exist_ok=True)
        _SEEDS[folder] = seed
        kfs = _keyframes(folder, preset, args.descriptor)
        gt = load_ground_truth(folder)
        for enabled in (True, False):
            res = _merge(kfs, gt, enabled)
            res.update(city=label, dropout=dropout, distinct=enabled)
            rows.append(res)
            print(f"{label:<22} {'distinct test' if enabled else 'without it':<14} {res['recall_50m']:>6.2f} "
                  f"{res['precision']:>9.2f} {len(res['wrong_merges']):>5}  {'; '.join(res['ambiguous'])}",
                  flush=True)
    (work / "lookalike.json").write_text(json.dumps(rows, indent=1, default=str) + "\n")
    if args.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(5.5, 3.6))
        for enabled, style in ((True, "o-"), (False, "s--")):
            pts = sorted((r["dropout"], r["recall_50m"], r["precision"]) for r in rows
                         if r["dropout"] is not None and r["distinct"] == enabled)
            name = "distinctiveness test" if enabled else "without it"
            ax.plot([p[0] for p in pts], [p[1] for p in pts], style, label=f"recall, {name}")
            ax.plot([p[0] for p in pts], [p[2] for p in pts], style, alpha=0.4, label=f"precision, {name}")
        ax.set_xlabel("template dropout (fraction of a block's objects missing)")
        ax.set_ylabel("overlaps of 50 m+")
        ax.set_ylim(-0.05, 1.05)
        ax.set_title(f"one-template city (look-alike preset, seed {args.seed}), {descriptor}")
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(args.plot, dpi=120)
        print(f"wrote {args.plot}")
    ok = all(r["precision"] == 1.0 and not r["wrong_merges"] for r in rows
             if r["distinct"] and (r["dropout"] is None or r["dropout"] >= 0.10))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
