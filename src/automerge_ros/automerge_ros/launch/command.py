"""`automerge launch SCENARIO.yaml`: start the scenario's nodes, stop them cleanly."""

from __future__ import annotations

import argparse
from pathlib import Path

from automerge_ros.launch.launcher import Launcher, load_scenario


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scenario", type=Path, help="scenario YAML file (see config/scenarios/)")
    parser.add_argument("--log-dir", type=Path, default=None, help="also write each process's output to DIR/<name>.log")
    parser.add_argument("--base-dir", type=Path, default=Path.cwd(),
                        help="directory that relative params_file paths are resolved against "
                             "(default: the current one)")


def run(args: argparse.Namespace) -> int:
    scenario = load_scenario(args.scenario)
    codes = Launcher(scenario, base_dir=args.base_dir, log_dir=args.log_dir).run()
    print(f"scenario {scenario.name!r} done: " + ", ".join(f"{k}={v}" for k, v in codes.items()))
    return 0
