"""The offline outputs of a merge, written the same way by `automerge merge` and the server node.

OUT/report.json, OUT/trajectories/<segment>.tum, OUT/loop_closures.csv,
OUT/map_<cluster>.ply and OUT/plots/*.png (contract in ARCHITECTURE.md), plus
OUT/odometry/<segment>.tum (the keyframes before merging, in their own odometry frame)
and the exports other tools read: OUT/map_<cluster>.pcd (PCL), OUT/kitti/<segment>.txt
(KITTI poses, with <segment>.times.txt), OUT/graph_<cluster>.g2o (the merged pose graph,
with graph_<cluster>_vertices.csv naming each vertex's segment and keyframe).
"""

from __future__ import annotations

import csv
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from automerge_core.geometry import inv_T
from automerge_core.io.g2o import information_from_sigmas, write_g2o
from automerge_core.io.kitti import write_kitti_poses
from automerge_core.io.ply import write_pcd, write_ply
from automerge_core.io.tum import write_tum

__all__ = ["MergeOutputs", "PoseGraphExport", "write_outputs", "write_pose_graphs", "CLOSURE_COLUMNS"]

log = logging.getLogger(__name__)

CLOSURE_COLUMNS = [
    "segment_a", "segment_b", "keyframe_a", "keyframe_b", "stamp_a_s", "stamp_b_s",
    "feature_distance", "direction", "zone", "registration_fitness", "registration_rmse_m",
    "accepted", "reason",
]


@dataclass
class PoseGraphExport:
    """What the merged pose graphs hold beyond the trajectories: the closure factors of the
    accepted overlaps, as the server builds them (at most ``max_factors_per_overlap`` per
    overlap), and the noise of both kinds of edges.

    closures: (segment_a, keyframe_a, segment_b, keyframe_b, T_ka_kb): keyframe b's pose
        in keyframe a's frame.
    odometry_sigmas, closure_sigmas: (per-axis translation [m], rotation [rad]) std-devs.
    """

    closures: list[tuple[str, int, str, int, np.ndarray]]
    odometry_sigmas: tuple[float, float]
    closure_sigmas: tuple[float, float]


@dataclass
class MergeOutputs:
    """Everything a merge produced, as plain arrays and dicts.

    segments: all segment names, sorted.
    clusters: lists of segment names (cluster k = clusters[k]).
    trajectories: segment -> (stamps_ns (N,), T_map_keyframe (N, 4, 4)) in its cluster's map frame.
    odometry: segment -> (stamps_ns (N,), T_odom_keyframe (N, 4, 4)): the same keyframes before
        merging, in the segment's own odometry frame.
    closures: one dict per candidate closure with the CLOSURE_COLUMNS keys.
    weights: (segment_a, segment_b) -> overlap weight.
    maps: cluster index -> (M, 3) merged, downsampled points in the map frame.
    difference: optional (segment_a, segment_b, D (n_a, n_b), accepted pairs (K, 2)) for the plot.
    timings_s: stage -> seconds.
    extra: further report fields (e.g. evaluation against ground truth).
    graph: the closures and noise of the merged pose graphs (the g2o export), or None.
    """

    segments: list[str]
    clusters: list[list[str]]
    trajectories: dict[str, tuple[np.ndarray, np.ndarray]]
    odometry: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    closures: list[dict[str, Any]] = field(default_factory=list)
    weights: dict[tuple[str, str], float] = field(default_factory=dict)
    maps: dict[int, np.ndarray] = field(default_factory=dict)
    difference: tuple[str, str, np.ndarray, np.ndarray] | None = None
    timings_s: dict[str, float] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)
    graph: PoseGraphExport | None = None

    def report(self) -> dict[str, Any]:
        accepted = sum(1 for c in self.closures if c.get("accepted"))
        return {
            "segments": list(self.segments),
            "clusters": [list(c) for c in self.clusters],
            "loop_closures": {"accepted": accepted, "rejected": len(self.closures) - accepted},
            "weights": [{"a": a, "b": b, "w": float(w)} for (a, b), w in sorted(self.weights.items())],
            "keyframes": {s: int(len(self.trajectories[s][0])) for s in self.segments if s in self.trajectories},
            "timings_s": {k: round(float(v), 3) for k, v in self.timings_s.items()},
            **self.extra,
        }


def write_outputs(outputs: MergeOutputs, out_dir: str | Path, plots: bool = True) -> Path:
    """Write every output file; returns out_dir."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "report.json").write_text(json.dumps(outputs.report(), indent=2) + "\n")
    for segment, (stamps_ns, T) in outputs.trajectories.items():
        write_tum(out / "trajectories" / f"{segment}.tum", stamps_ns, T)
    for segment, (stamps_ns, T) in outputs.odometry.items():
        write_tum(out / "odometry" / f"{segment}.tum", stamps_ns, T)
    with (out / "loop_closures.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=CLOSURE_COLUMNS, extrasaction="ignore")
        writer.writeheader()
        for c in outputs.closures:
            writer.writerow({k: c.get(k, "") for k in CLOSURE_COLUMNS})
    for cluster, points in outputs.maps.items():
        write_ply(out / f"map_{cluster}.ply", points)
        write_pcd(out / f"map_{cluster}.pcd", points)
    for segment, (stamps_ns, T) in outputs.trajectories.items():
        write_kitti_poses(out / "kitti" / f"{segment}.txt", T)
        np.savetxt(out / "kitti" / f"{segment}.times.txt", np.asarray(stamps_ns) * 1e-9, fmt="%.9f")
    if outputs.graph is not None:
        write_pose_graphs(outputs, out)
    if plots:
        from automerge_core.eval import plots as plotting

        plotting.plot_all(outputs, out / "plots")
    log.info("wrote %s", out)
    return out


def write_pose_graphs(outputs: MergeOutputs, out_dir: str | Path) -> list[Path]:
    """OUT/graph_<cluster>.g2o per cluster: a vertex per keyframe at its merged pose (ids in
    the order of graph_<cluster>_vertices.csv: segments sorted, keyframes in order), an
    odometry edge between consecutive keyframes of a segment (their odometry), and the
    closure factors of the accepted overlaps within the cluster."""
    assert outputs.graph is not None
    out, g = Path(out_dir), outputs.graph
    odom_info = information_from_sigmas(*g.odometry_sigmas)
    closure_info = information_from_sigmas(*g.closure_sigmas)
    written = []
    for k, members in enumerate(outputs.clusters):
        ids: dict[tuple[str, int], int] = {}
        vertices: dict[int, np.ndarray] = {}
        edges: list[tuple[int, int, np.ndarray, np.ndarray]] = []
        rows = ["id,segment,keyframe,stamp_s"]
        for seg in sorted(members):
            if seg not in outputs.trajectories:
                continue
            stamps, T_map = outputs.trajectories[seg]
            T_odom = outputs.odometry.get(seg, (stamps, T_map))[1]
            for i in range(len(T_map)):
                ids[(seg, i)] = vid = len(ids)
                vertices[vid] = T_map[i]
                rows.append(f"{vid},{seg},{i},{int(stamps[i]) * 1e-9:.9f}")
                if i:
                    edges.append((vid - 1, vid, inv_T(T_odom[i - 1]) @ T_odom[i], odom_info))
        for seg_a, ia, seg_b, ib, T_ab in g.closures:
            if (seg_a, ia) in ids and (seg_b, ib) in ids:
                edges.append((ids[(seg_a, ia)], ids[(seg_b, ib)], T_ab, closure_info))
        written.append(write_g2o(out / f"graph_{k}.g2o", vertices, edges))
        (out / f"graph_{k}_vertices.csv").write_text("\n".join(rows) + "\n")
    return written
