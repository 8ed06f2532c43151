"""The `automerge` console script: the offline subcommands of automerge_core.cli plus
the ones that start ROS 2 processes (each node a process of its own)."""

from __future__ import annotations

import sys

from automerge_core.cli import SUBCOMMANDS as OFFLINE
from automerge_core.cli import main as _main

__all__ = ["SUBCOMMANDS", "main"]

SUBCOMMANDS: dict[str, tuple[str, str]] = {
    **OFFLINE,
    "demo": ("automerge_ros.launch.demo",
             "run the end-to-end demo: simulated city, agents and server as ROS 2 processes"),
    "launch": ("automerge_ros.launch.command", "start the ROS 2 processes of a scenario file and stop them cleanly"),
}


def main(argv: list[str] | None = None) -> int:
    return _main(argv, SUBCOMMANDS)


if __name__ == "__main__":
    sys.exit(main())
