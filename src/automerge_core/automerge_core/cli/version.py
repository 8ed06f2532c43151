"""`automerge version`: the version and the versions of the main dependencies."""

from __future__ import annotations

import argparse
import importlib.metadata as md

import automerge_core


def add_arguments(parser: argparse.ArgumentParser) -> None:
    del parser  # no options


def run(args: argparse.Namespace) -> int:
    del args
    print(f"automerge {automerge_core.__version__}")
    for dist in ("ros-rclpy", "torch", "gtsam", "kiss-icp", "open3d-cpu", "rosbags", "numpy"):
        try:
            print(f"  {dist} {md.version(dist)}")
        except md.PackageNotFoundError:
            print(f"  {dist} (not installed)")
    return 0
