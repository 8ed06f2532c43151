"""The `automerge` command: one entry point, one subcommand per job.

This package holds the offline subcommands (no ROS needed); the console script
``automerge`` is installed by automerge_ros, whose ``automerge_ros.cli`` adds the
ones that start ROS 2 processes (demo, launch). ``python -m automerge_core.cli``
runs the offline ones alone. Heavy imports (torch, open3d, gtsam) load only for
the job that needs them.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from automerge_core.errors import AutoMergeError

__all__ = ["SUBCOMMANDS", "build_parser", "main"]

# name -> (module, one-line help). Each module defines add_arguments(parser) and run(args) -> int.
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "merge": ("automerge_core.cli.merge", "merge a folder of rosbag2 recordings offline: clusters, trajectories, maps"),
    "train": ("automerge_core.cli.train", "train the fused place descriptor on simulated sub-maps"),
    "eval-place": ("automerge_core.cli.eval_place", "evaluate place descriptors: rotation x translation grid, KITTI"),
    "sim": ("automerge_core.cli.sim", "generate a synthetic city dataset: one rosbag2 per segment plus ground truth"),
    "keygen": ("automerge_core.cli.keygen", "write per-agent keys for descriptor authentication (secure profile)"),
    "version": ("automerge_core.cli.version", "print the version and the environment"),
}


def build_parser(subcommands: dict[str, tuple[str, str]] | None = None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="automerge",
        description=(
            "AutoMerge: city-scale LiDAR map merging for many robots, with no GPS and "
            "no shared starting point. Offline jobs on rosbag2 folders; the ROS 2 nodes "
            "are separate entry points (automerge_agent, automerge_server, automerge_player)."
        ),
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_text) in (subcommands or SUBCOMMANDS).items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.set_defaults(_module=module)
        importlib.import_module(module).add_arguments(p)
    return parser


def main(argv: list[str] | None = None, subcommands: dict[str, tuple[str, str]] | None = None) -> int:
    parser = build_parser(subcommands)
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    if not getattr(args, "command", None):
        parser.print_help()
        return 2
    try:
        return int(importlib.import_module(args._module).run(args) or 0)
    except AutoMergeError as exc:
        logging.getLogger("automerge").error("%s", exc)
        return 1
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
