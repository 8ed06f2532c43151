"""`automerge eval-place`: place-recognition protocol (rotation x translation grid) for descriptors."""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

from automerge_core.errors import ConfigError

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--sim", type=Path, action="append", default=[],
                        help="simulator output directory to evaluate on (repeatable)")
    parser.add_argument("--simulate", action="append", default=[], metavar="PRESET:SEED:LIDAR[:drift]",
                        help="simulate the evaluation sub-maps directly, e.g. demo:99:hdl64 (repeatable; "
                             "':drift': with odometry-like pose errors)")
    parser.add_argument("--cache", type=Path, default=None, help="cache of simulated sub-map sets")
    parser.add_argument("--kitti", type=Path, default=None,
                        help="KITTI root with <seq>/velodyne/*.bin (e.g. ../shared/data/kitti_mini)")
    parser.add_argument("--out", type=Path, required=True, help="output directory (JSON and plots)")
    parser.add_argument("--descriptors", default="fused,point,projection,scancontext",
                        help="comma-separated registry names")
    parser.add_argument("--weights", type=Path, default=None, help="network weights (default: shipped)")
    parser.add_argument("--max-queries", type=int, default=0, help="query keyframes at most (0: all)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the query perturbations")
    parser.add_argument("--yaws-deg", default=None, metavar="LIST",
                        help="query yaw rotations, comma-separated (default: the paper's 0,15,30,90,180); "
                             "0,180 evaluates descriptors that need the travel frame (bev_spectrum)")
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads")


def run(args: argparse.Namespace) -> int:
    from automerge_core.descriptor import available_descriptors
    from automerge_core.descriptor.dataset import load_sim_submaps
    from automerge_core.descriptor.evaluation import (
        EvalConfig,
        evaluate_kitti,
        evaluate_submaps,
        make_embedders,
        write_report,
    )

    names = [n.strip() for n in args.descriptors.split(",") if n.strip()]
    unknown = [n for n in names if n not in available_descriptors()]
    if unknown:
        raise ConfigError(f"unknown descriptors {unknown}; available: {available_descriptors()}")
    if not args.sim and not args.simulate and args.kitti is None:
        raise ConfigError("nothing to evaluate: give --sim DIR, --simulate SPEC and/or --kitti DIR")
    if any(n in ("fused", "point", "projection") for n in names):
        import torch

        torch.set_num_threads(args.threads)
    embedders = make_embedders(names, args.weights)
    cfg = EvalConfig(max_queries=args.max_queries, seed=args.seed)
    if args.yaws_deg:
        try:
            cfg.yaws_deg = tuple(float(y) for y in args.yaws_deg.split(","))
        except ValueError:
            raise ConfigError(f"bad --yaws-deg {args.yaws_deg!r}; expected e.g. 0,180") from None
    summary = {}
    for d in args.sim:
        res = evaluate_submaps(load_sim_submaps(d), embedders, cfg)
        write_report(res, args.out / d.name, title=f"{d.name} ({res['dataset']['lidar']})")
        summary[d.name] = _brief(res)
    for spec in args.simulate:
        from automerge_core.cli.train import simulated_set

        res = evaluate_submaps(simulated_set(spec, args.cache), embedders, cfg)
        name = spec.replace(":", "_")
        write_report(res, args.out / name, title=f"{spec}")
        summary[name] = _brief(res)
    if args.kitti is not None:
        res = evaluate_kitti(args.kitti, embedders, cfg)
        write_report(res, args.out / "kitti", title="KITTI (single scans)")
        summary["kitti"] = _brief(res)
    (args.out / "summary.json").write_text(json.dumps(summary, indent=1))
    for where, per in summary.items():
        for name, r in per.items():
            log.info("%s %-12s R@1 %.3f (yaw0 %.3f, yaw180 %.3f) maxF1 %.3f", where, name,
                     r["mean_recall_at_1"], r["recall_at_1_yaw_0"], r["recall_at_1_yaw_180"], r["mean_max_f1"])
    return 0


def _brief(res: dict) -> dict:
    out = {}
    for name, r in res["descriptors"].items():
        by_yaw = r["recall_at_1_by_yaw"]
        out[name] = {"mean_recall_at_1": r["mean_recall_at_1"], "mean_max_f1": r["mean_max_f1"],
                     "recall_at_1_yaw_0": by_yaw.get("0.0", float("nan")),
                     "recall_at_1_yaw_180": by_yaw.get("180.0", float("nan")),
                     "mean_recall_at_25": r["mean_recall_at_n"][-1]}
    return out
