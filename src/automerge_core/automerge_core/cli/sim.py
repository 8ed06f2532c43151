"""`automerge sim`: generate a synthetic multi-segment LiDAR dataset."""

from __future__ import annotations

import argparse
import logging
from typing import Any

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
    parser.add_argument("--segments", default=None, metavar="NAMES",
                        help="comma-separated segments to write (seg_00,seg_03,...), each exactly as in the "
                             "whole dataset; the ground truth lists them and their overlaps (default: all). "
                             "A part of the 110 km city preset for the full agent pipeline")
    parser.add_argument("--city", action="append", default=[], metavar="FIELD=VALUE",
                        help="override a field of the preset's city (automerge_core.sim.world.CityConfig), "
                             "repeatable: --city template_dropout=0.1 --city jitter_m=2 (the look-alike "
                             "preset's dropout and intersection jitter)")


def preset_with_city(name: str, overrides: list[str]):
    """The preset ``name`` with its CityConfig fields overridden by ``FIELD=VALUE`` strings
    (a field of another type than the value's, or an unknown field, fails naming it)."""
    import dataclasses

    from automerge_core.errors import ConfigError
    from automerge_core.sim.presets import get_preset

    preset = get_preset(name)
    if not overrides:
        return preset
    fields = {f.name: f for f in dataclasses.fields(preset.city)}
    values: dict[str, Any] = {}
    for item in overrides:
        key, sep, text = item.partition("=")
        if not sep or key not in fields:
            raise ConfigError(f"--city {item!r}: expected FIELD=VALUE with FIELD one of {sorted(fields)}")
        current = getattr(preset.city, key)
        try:
            if isinstance(current, tuple):
                values[key] = tuple(float(v) for v in text.split(","))
            else:
                values[key] = type(current)(text)
        except ValueError:
            raise ConfigError(f"--city {item!r}: {key} takes a {type(current).__name__}") from None
    city = dataclasses.replace(preset.city, **values)
    city.validate()
    return dataclasses.replace(preset, city=city)


def run(args: argparse.Namespace) -> int:
    from automerge_core.sim.plots import plot_dataset

    if not args.plot_only:
        from automerge_core.sim.generate import generate_dataset

        gt = generate_dataset(args.out, preset_with_city(args.preset, args.city), args.seed, lidar=args.lidar,
                              storage=args.storage, kitti=args.kitti, overwrite=args.overwrite,
                              segments=[n.strip() for n in args.segments.split(",") if n.strip()]
                              if args.segments is not None else None)
        km = sum(s["length_m"] for s in gt.segments.values()) / 1000
        print(f"{args.out}: {len(gt.segments)} segments, {km:.2f} km, {len(gt.overlaps)} overlaps")
    if args.plot or args.plot_only:
        for p in plot_dataset(args.out, preset_with_city(args.preset, args.city), args.seed,
                              lidar=args.lidar):
            print(f"wrote {p}")
    return 0
