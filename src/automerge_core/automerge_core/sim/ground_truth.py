"""DIR/ground_truth.json and DIR/ground_truth/<segment>.tum: writing and loading."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from automerge_core.errors import InputError
from automerge_core.io.tum import read_tum, write_tum

__all__ = ["GroundTruth", "load_ground_truth", "write_tum", "read_tum"]


@dataclass
class GroundTruth:
    """A simulated dataset's ground truth.

    segments: name -> info dict (ground_truth.json's entry, with T_world_odom as a (4,4) ndarray).
    overlaps: list of {"a", "b", "length_m", "direction"}.
    """

    root: Path
    preset: str
    seed: int
    lidar: str
    params: dict[str, Any]
    segments: dict[str, dict[str, Any]]
    overlaps: list[dict[str, Any]]

    def poses(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """(stamps_ns, T_world_lidar (N,4,4)) of segment `name` at its scan stamps."""
        if name not in self.segments:
            raise InputError(f"unknown segment {name!r}")
        return read_tum(self.root / "ground_truth" / f"{name}.tum")

    def poses_at(self, segment_id: str, stamps_ns: np.ndarray) -> np.ndarray:
        """T_world_lidar (N, 4, 4) at the scans nearest (at or after) ``stamps_ns`` of a
        server segment: a piece "seg_02#1" of a split recording reads seg_02's truth."""
        st, T = self.poses(segment_id.split("#")[0])
        return T[np.clip(np.searchsorted(st, np.asarray(stamps_ns)), 0, len(st) - 1)]

    def bag_dir(self, name: str) -> Path:
        return self.root / name


def load_ground_truth(root: str | Path) -> GroundTruth:
    """Load DIR/ground_truth.json written by `automerge sim`."""
    root = Path(root)
    path = root / "ground_truth.json"
    if not path.is_file():
        raise InputError(f"{path} not found")
    data = json.loads(path.read_text())
    segs = {}
    for s in data["segments"]:
        info = dict(s)
        info["T_world_odom"] = np.asarray(s["T_world_odom"], dtype=np.float64)
        segs[s["name"]] = info
    return GroundTruth(root, data["preset"], int(data["seed"]), data["lidar"], data.get("params", {}),
                       segs, list(data["overlaps"]))
