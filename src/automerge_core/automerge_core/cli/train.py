"""`automerge train`: train the fused place descriptor on simulator outputs."""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

from automerge_core.errors import ConfigError

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("data", nargs="*", type=Path,
                        help="simulator output directories (`automerge sim --out DIR`); several "
                             "LiDAR models of one city are matched as the same world")
    parser.add_argument("--simulate", action="append", default=[], metavar="PRESET:SEED:LIDAR[:drift]",
                        help="simulate sub-maps directly (no bags; every scan_stride-th sweep), "
                             "e.g. demo:1:vlp16 (repeatable); ':drift' accumulates the sweeps with "
                             "odometry-like pose errors, as the agent's sub-maps are")
    parser.add_argument("--cache", type=Path, default=None,
                        help="directory keeping simulated sub-map sets (.npz) between runs")
    parser.add_argument("--out", type=Path, required=True,
                        help="training directory (checkpoint.pt, history.json); resumed if present")
    parser.add_argument("--config", type=Path, default=None,
                        help="YAML with TrainConfig fields (network: NetworkConfig fields)")
    parser.add_argument("--steps", type=int, default=None, help="optimizer steps (overrides the config)")
    parser.add_argument("--max-minutes", type=float, default=None,
                        help="wall-clock budget of the optimizer steps (overrides the config)")
    parser.add_argument("--seed", type=int, default=None, help="seed (overrides the config)")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (overrides the config)")
    parser.add_argument("--no-resume", action="store_true", help="start over even if a checkpoint exists")
    parser.add_argument("--export", type=Path, default=None,
                        help="also write the weights-only file for get_descriptor(weights=...)")


def run(args: argparse.Namespace) -> int:
    from automerge_core.config import from_dict, load_yaml, to_dict
    from automerge_core.descriptor.dataset import load_sim_submaps
    from automerge_core.descriptor.training import TrainConfig, export_weights, train

    cfg = load_yaml(TrainConfig, args.config) if args.config else TrainConfig()
    overrides = {k: v for k, v in (("steps", args.steps), ("seed", args.seed), ("threads", args.threads),
                                          ("max_minutes", args.max_minutes))
                 if v is not None}
    if overrides:
        cfg = from_dict(TrainConfig, {**to_dict(cfg), **overrides})
    for d in args.data:
        if not (d / "ground_truth.json").is_file():
            raise ConfigError(f"{d}: not a simulator output (no ground_truth.json)")
    if not args.data and not args.simulate:
        raise ConfigError("no training data: give simulator directories and/or --simulate specs")
    t0 = time.perf_counter()
    sets = [load_sim_submaps(d) for d in args.data]
    sets += [simulated_set(spec, args.cache) for spec in args.simulate]
    load_s = time.perf_counter() - t0
    result = train(sets, cfg, args.out, resume=not args.no_resume)
    summary = {"data": [str(d) for d in args.data] + list(args.simulate), "lidars": [s.lidar for s in sets],
               "keyframes": [len(s) for s in sets], "steps": result["step"],
               "final_loss_mean_50": float(sum(result["history"][-50:]) / max(len(result["history"][-50:]), 1)),
               "wall_s": {"submaps": load_s, "inputs": result["prep_s"], "train": result["train_s"],
                          "total": time.perf_counter() - t0},
               "config": to_dict(cfg)}
    (args.out / "summary.json").write_text(json.dumps(summary, indent=1))
    (args.out / "history.json").write_text(json.dumps(result["history"]))
    if args.export:
        export_weights(args.out / "checkpoint.pt", args.export,
                       {"data": summary["data"], "lidars": summary["lidars"], "seed": cfg.seed})
        log.info("weights written to %s", args.export)
    log.info("done: %d steps, %.0f s", result["step"], summary["wall_s"]["total"])
    return 0


def simulated_set(spec: str, cache: Path | None):
    """The sub-map set of a PRESET:SEED:LIDAR[:drift] spec, simulated or read from the cache
    (``drift``: sweeps accumulated with odometry-like pose errors, dataset.ODOMETRY_DRIFT)."""
    from automerge_core.descriptor.dataset import ODOMETRY_DRIFT, TrainingSubmapConfig, SubmapSet, simulate_submaps

    try:
        preset, seed, lidar, *rest = spec.split(":")
        seed_i = int(seed)
        if rest not in ([], ["drift"]):
            raise ValueError
    except ValueError:
        raise ConfigError(f"bad --simulate spec {spec!r}; expected PRESET:SEED:LIDAR[:drift]") from None
    suffix = "_drift" if rest else ""
    path = cache / f"{preset}_{seed_i}_{lidar}{suffix}.npz" if cache else None
    if path is not None and path.is_file():
        return SubmapSet.load(path)
    data = simulate_submaps(preset, seed_i, lidar, TrainingSubmapConfig(**ODOMETRY_DRIFT) if rest else None)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        data.save(path)
    return data
