"""Metrics of a merge against ground truth: ATE, overlap precision/recall, wrong merges.

Frames: ground truth is given per segment as T_world_odom (4x4) and/or
world-frame keyframe poses; the server's estimates are in each cluster's map
frame (= its anchor segment's odometry frame), so the ground-truth map frame
of a cluster is T_world_map = T_world_odom[anchor].
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from pathlib import Path

import numpy as np

from automerge_core.server.backend import fit_T_map_odom
from automerge_core.geometry import inv_T

__all__ = ["rigid_align", "ate_rmse", "cluster_ate", "overlap_precision_recall", "wrong_merges",
           "wrong_merges_from_poses", "overlap_misalignment"]


def rigid_align(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """4x4 rigid transform (no scale) minimizing ||dst - T src||^2 for (n, 3) point sets."""
    from automerge_core.geometry import make_T

    mu_s, mu_d = src.mean(0), dst.mean(0)
    H = (src - mu_s).T @ (dst - mu_d)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return make_T(R, mu_d - R @ mu_s)


def ate_rmse(T_est: np.ndarray, T_gt: np.ndarray, *, align: bool = False) -> float:
    """RMSE [m] of keyframe positions (n, 4, 4 each); ``align``: after a rigid fit est -> gt."""
    p = np.asarray(T_est)[:, :3, 3]
    q = np.asarray(T_gt)[:, :3, 3]
    if align and len(p) >= 3:
        A = rigid_align(p, q)
        p = p @ A[:3, :3].T + A[:3, 3]
    return float(np.sqrt(np.mean(np.sum((p - q) ** 2, axis=1))))


def cluster_ate(clusters: list[list[str]], poses_map: Mapping[str, np.ndarray],
                poses_world: Mapping[str, np.ndarray], T_world_odom: Mapping[str, np.ndarray]) -> list[dict]:
    """Per cluster: ATE RMSE of all its keyframes, without and with rigid alignment.

    poses_map: segment -> (n, 4, 4) estimated T_map_keyframe; poses_world: segment ->
    (n, 4, 4) true T_world_keyframe (same keyframes); T_world_odom: true odometry frames.
    """
    out = []
    for members in clusters:
        T_map_world = inv_T(np.asarray(T_world_odom[members[0]]))
        est = np.concatenate([poses_map[s] for s in members])
        gt = np.concatenate([T_map_world[None] @ poses_world[s] for s in members])
        out.append({"segments": list(members), "keyframes": int(len(est)),
                    "ate_rmse_m": ate_rmse(est, gt), "ate_rmse_aligned_m": ate_rmse(est, gt, align=True)})
    return out


def _pair(a: str, b: str) -> tuple[str, str]:
    return (a, b) if a <= b else (b, a)


def overlap_precision_recall(found: Iterable[tuple[str, str]], truth: Iterable[Mapping],
                             *, min_length_m: float = 50.0) -> dict:
    """Precision of the found overlapping pairs (against every true overlap) and recall of
    the true overlaps of at least ``min_length_m`` (ground_truth.json "overlaps" records:
    {"a", "b", "length_m", ...})."""
    found_set = {_pair(a, b) for a, b in found}
    truth = list(truth)
    true_any = {_pair(t["a"], t["b"]) for t in truth}
    true_long = {_pair(t["a"], t["b"]) for t in truth if float(t.get("length_m", np.inf)) >= min_length_m}
    tp = found_set & true_any
    fp = found_set - true_any
    fn = true_long - found_set
    precision = len(tp) / len(found_set) if found_set else 1.0
    recall = len(true_long & found_set) / len(true_long) if true_long else 1.0
    return {"precision": precision, "recall": recall, "true_positives": sorted(tp),
            "false_positives": sorted(fp), "missed": sorted(fn)}


def wrong_merges(clusters: list[list[str]], T_map_odom: Mapping[str, np.ndarray],
                 T_world_odom: Mapping[str, np.ndarray], *, tolerance_m: float = 3.0,
                 positions_odom: Mapping[str, np.ndarray] | None = None) -> list[dict]:
    """Segments placed in their cluster's map by a transform wrong by more than tolerance_m.

    The error is the largest displacement, over the segment's keyframe positions
    (``positions_odom``: segment -> (n, 3) in its odometry frame; default: its
    origin), between the estimated and the true T_map_odom.
    """
    bad = []
    for c, members in enumerate(clusters):
        T_map_world = inv_T(np.asarray(T_world_odom[members[0]]))
        for s in members:
            T_true = T_map_world @ np.asarray(T_world_odom[s])
            P = np.zeros((1, 3)) if positions_odom is None else np.asarray(positions_odom[s])
            e = (P @ T_map_odom[s][:3, :3].T + T_map_odom[s][:3, 3]) - (P @ T_true[:3, :3].T + T_true[:3, 3])
            err = float(np.max(np.linalg.norm(e, axis=1)))
            if err > tolerance_m:
                bad.append({"cluster": c, "segment": s, "anchor": members[0], "error_m": err})
    return bad


def wrong_merges_from_poses(clusters: list[list[str]], poses_map: Mapping[str, np.ndarray],
                            poses_world: Mapping[str, np.ndarray], *, tolerance_m: float = 3.0) -> list[dict]:
    """Wrong merges judged from keyframe poses only (no assumption on the odometry frames).

    For every segment, A_s is the rigid transform that best maps its estimated
    keyframe poses (map frame) onto the true ones (world frame), fitted on that
    segment alone, so that its own odometry drift does not count. If the
    cluster placed the segment correctly relative to its anchor, A_s equals
    the anchor's A_anchor; the error is the RMS distance, over the segment's
    keyframes, between A_anchor(p) and A_s(p). Above ``tolerance_m`` the
    segment joins the cluster with a wrong transform. Use this when the agents'
    odometry frames differ from the ground truth's T_world_odom.
    """
    bad = []
    for c, members in enumerate(clusters):
        if len(members) < 2:
            continue
        # full poses (orientations too), so that a straight segment is well defined
        fits = {s: fit_T_map_odom(np.asarray(poses_map[s]), np.asarray(poses_world[s])) for s in members}
        A = fits[members[0]]
        for s in members[1:]:
            P = np.asarray(poses_map[s])[:, :3, 3]
            d = (P @ A[:3, :3].T + A[:3, 3]) - (P @ fits[s][:3, :3].T + fits[s][:3, 3])
            err = float(np.sqrt(np.mean(np.sum(d ** 2, axis=1))))
            if err > tolerance_m:
                bad.append({"cluster": c, "segment": s, "anchor": members[0], "error_m": err})
    return bad


def overlap_misalignment(clusters: list[list[str]], poses_map: Mapping[str, np.ndarray],
                         poses_world: Mapping[str, np.ndarray], overlaps: Iterable[Mapping], *,
                         min_length_m: float = 50.0, near_m: float = 5.0) -> list[dict]:
    """How far apart the map puts two segments where they drive the same road [m].

    For every true overlap of ``min_length_m`` or more whose two segments share a cluster:
    each keyframe i of ``a`` paired with the keyframe j of ``b`` nearest to it in truth
    (within ``near_m``), the error is ||(p_a,i - p_b,j)_map - R (p_a,i - p_b,j)_world||,
    R the rotation of the cluster's one rigid fit (world -> map). The true offset is a few
    metres at most, so R's error hardly counts: this is the doubled wall a user would see
    in the merged map, local to the overlap, free of the lever arm that makes
    wrong_merges_from_poses (a segment's fit against its anchor's, compared kilometres
    away) sensitive to either segment's tilt drift. Returns one record per overlap:
    {"a", "b", "length_m", "pairs", "median_m", "max_m"}.
    """
    cluster_of = {s: k for k, members in enumerate(clusters) for s in members}
    R_map_world: dict[int, np.ndarray] = {}
    for k, members in enumerate(clusters):
        members = [s for s in members if s in poses_map]
        if len(members) < 2:
            continue
        est = np.concatenate([np.asarray(poses_map[s])[:, :3, 3] for s in members])
        ref = np.concatenate([np.asarray(poses_world[s])[:, :3, 3] for s in members])
        R_map_world[k] = rigid_align(ref, est)[:3, :3]
    from scipy.spatial import cKDTree

    out = []
    for o in overlaps:
        a, b = str(o["a"]), str(o["b"])
        if float(o["length_m"]) < min_length_m or a not in cluster_of or cluster_of.get(b) != cluster_of[a]:
            continue
        R = R_map_world.get(cluster_of[a])
        if R is None:
            continue
        pa_w, pb_w = np.asarray(poses_world[a])[:, :3, 3], np.asarray(poses_world[b])[:, :3, 3]
        pa_m, pb_m = np.asarray(poses_map[a])[:, :3, 3], np.asarray(poses_map[b])[:, :3, 3]
        dist, j = cKDTree(pb_w).query(pa_w, distance_upper_bound=near_m)
        i = np.flatnonzero(np.isfinite(dist))
        if not len(i):
            continue
        j = j[i]
        err = np.linalg.norm((pa_m[i] - pb_m[j]) - (pa_w[i] - pb_w[j]) @ R.T, axis=1)
        out.append({"a": a, "b": b, "length_m": round(float(o["length_m"]), 1), "pairs": int(len(i)),
                    "median_m": round(float(np.median(err)), 3), "max_m": round(float(err.max()), 3)})
    return out


def max_tum_difference_m(run_a: Path | str, run_b: Path | str, folder: str = "trajectories") -> float:
    """Largest distance [m] between the poses of two runs' ``folder/*.tum`` (the outputs'
    ``trajectories``: merged keyframe poses in their cluster's map; ``odometry``: the
    agents' own), pose by pose; inf when the runs differ in files, keyframe counts or stamps.
    Live against offline on the same bags: 0 where the live server merged exactly what
    `automerge merge` merges."""
    from automerge_core.io.tum import read_tum

    a, b = Path(run_a) / folder, Path(run_b) / folder
    names = sorted(p.name for p in a.glob("*.tum"))
    if not names or names != sorted(p.name for p in b.glob("*.tum")):
        return float("inf")
    worst = 0.0
    for name in names:
        s_a, T_a = read_tum(a / name)
        s_b, T_b = read_tum(b / name)
        if len(s_a) != len(s_b) or np.any(s_a != s_b):
            return float("inf")
        if len(s_a):
            worst = max(worst, float(np.max(np.linalg.norm(T_a[:, :3, 3] - T_b[:, :3, 3], axis=1))))
    return worst
