"""`automerge sim`: generate a synthetic multi-segment LiDAR dataset."""

from __future__ import annotations

import argparse
import logging

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from automerge_core.sim.lidar import LIDAR_MODELS
    from automerge_core.sim.presets import PRESETS

    parser.add_argument("--preset", default="tiny", choices=sorted(PRESETS), help="scenario (default: tiny)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (same seed, same bytes)")
    parser.add_argument("--out", required=True, help="output directory (one rosbag2 folder per segment)")
    parser.add_argument("--lidar", choices=sorted(LIDAR_MODELS), default=None,
                        help="LiDAR model (default: the preset's, vlp16)")
    parser.add_argument("--storage", choices=("sqlite3", "mcap"), default="sqlite3", help="rosbag2 storage")
    parser.add_argument("--kitti", action="store_true", help="also export DIR/kitti/<segment>/ (KITTI format)")
    parser.add_argument("--plot", action="store_true", help="also write DIR/plots/world.png and scan.png")
    parser.add_argument("--plot-only", action="store_true", help="only write the plots (no bags)")
    parser.add_argument("--overwrite", action="store_true", help="replace a non-empty output directory")


def run(args: argparse.Namespace) -> int:
    from automerge_core.sim.plots import plot_dataset

    if not args.plot_only:
        from automerge_core.sim.generate import generate_dataset

        gt = generate_dataset(args.out, args.preset, args.seed, lidar=args.lidar, storage=args.storage,
                              kitti=args.kitti, overwrite=args.overwrite)
        km = sum(s["length_m"] for s in gt.segments.values()) / 1000
        print(f"{args.out}: {len(gt.segments)} segments, {km:.2f} km, {len(gt.overlaps)} overlaps")
    if args.plot or args.plot_only:
        for p in plot_dataset(args.out, args.preset, args.seed, lidar=args.lidar):
            print(f"wrote {p}")
    return 0
