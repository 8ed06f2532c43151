"""Evaluation of a merge against the simulator's ground truth, and the demo's report.md."""

from __future__ import annotations

import bisect
import json
from pathlib import Path
from typing import Any

import numpy as np

from automerge_core.server.clustering import connected_components
from automerge_core.eval.metrics import (ate_rmse, cluster_ate, overlap_misalignment, overlap_precision_recall,
                                         rigid_align, wrong_merges_from_poses)
from automerge_core.eval.report import MergeOutputs
from automerge_core.io.tum import read_tum
from automerge_core.link.segment_ids import agent_of

__all__ = ["evaluate_outputs", "evaluate_run", "load_outputs", "write_markdown_report", "expected_clusters",
           "clusters_match", "judge", "time_to_merge", "plot_against_ground_truth", "bytes_per_km"]


_base = agent_of  # the recording a (sub-)segment comes from: "seg", "seg#1", ... -> "seg"


def _gt_at(gt: Any, segment: str, stamps_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """True T_world_lidar at the given stamps (exact scan stamps); returns (mask, poses of the matched)."""
    gt_stamps, gt_T = gt.poses(_base(segment))
    idx = np.clip(np.searchsorted(gt_stamps, stamps_ns), 0, len(gt_stamps) - 1)
    ok = np.abs(gt_stamps[idx] - stamps_ns) <= 1_000_000  # within 1 ms: the same scan
    return ok, gt_T[idx[ok]]


def expected_clusters(segments: list[str], overlaps: list[dict], min_length_m: float = 50.0) -> list[list[str]]:
    """Connected components of the ground-truth overlaps of at least min_length_m."""
    links = {(o["a"], o["b"]): 1.0 for o in overlaps if float(o["length_m"]) >= min_length_m}
    return connected_components(sorted(segments), links)


def clusters_match(found: list[list[str]], expected: list[list[str]]) -> bool:
    """Found clusters equal the expected ones, the pieces of a recording split by its agent
    ("seg", "seg#1") counting as that recording when they all ended up in one cluster."""
    recordings = [sorted({_base(s) for s in c}) for c in found]
    bases = [b for c in recordings for b in c]
    return len(bases) == len(set(bases)) and sorted(recordings) == sorted(sorted(c) for c in expected)


def evaluate_outputs(outputs: MergeOutputs, gt: Any) -> dict[str, Any]:
    """Overlaps, clusters, wrong merges and ATE before/after merging, against ground truth."""
    segments = [s for s in outputs.segments if _base(s) in gt.segments]
    found = [(_base(a), _base(b)) for a, b in outputs.weights if _base(a) != _base(b)]
    result: dict[str, Any] = {"overlaps": overlap_precision_recall(found, gt.overlaps)}
    expected = expected_clusters(sorted(gt.segments), gt.overlaps)
    result["clusters_expected"] = expected
    result["clusters_match"] = clusters_match(outputs.clusters, expected)
    result["segments_split"] = sorted(s for s in outputs.segments if "#" in s)

    poses_map: dict[str, np.ndarray] = {}
    poses_world: dict[str, np.ndarray] = {}
    T_world_odom: dict[str, np.ndarray] = {}
    before: dict[str, Any] = {}
    for s in segments:
        stamps, T_map = outputs.trajectories[s]
        ok, G = _gt_at(gt, s, stamps)
        poses_map[s], poses_world[s] = T_map[ok], G
        stamps_o, T_odom = outputs.odometry.get(s, (stamps, T_map))
        ok_o, G_o = _gt_at(gt, s, stamps_o)
        # True pose of this segment's odometry frame: its first keyframe's true pose
        # composed with the inverse of its odometry pose (exact for the sim's own frames).
        T_world_odom[s] = G_o[0] @ np.linalg.inv(T_odom[ok_o][0]) if ok_o.any() else np.eye(4)
        length = float(np.sum(np.linalg.norm(np.diff(G_o[:, :3, 3], axis=0), axis=1)))  # true, keyframe to keyframe
        ate = ate_rmse(T_odom[ok_o], G_o, align=True) if ok_o.sum() >= 3 else float("nan")
        before[s] = {"keyframes": int(ok_o.sum()), "length_m": round(length, 1), "odometry_ate_rmse_m": round(ate, 3),
                     "odometry_ate_percent_of_length": round(100 * ate / length, 2) if length > 0 else None}
    result["segments_before_merging"] = before
    clusters = [[s for s in c if s in poses_map] for c in outputs.clusters]
    clusters = [c for c in clusters if c]
    per_cluster = cluster_ate(clusters, poses_map, poses_world, T_world_odom)
    result["clusters_ate"] = {str(k): {"segments": c["segments"], "keyframes": c["keyframes"],
                                       "ate_rmse_m": round(c["ate_rmse_aligned_m"], 3),
                                       "ate_rmse_unaligned_m": round(c["ate_rmse_m"], 3)}
                              for k, c in enumerate(per_cluster)}
    # Judged from keyframe poses: the agents' odometry frames are gravity-aligned, not the
    # simulator's first-scan frames, so T_world_odom comparisons would blame the odometry.
    result["wrong_merges"] = wrong_merges_from_poses(clusters, poses_map, poses_world)
    result["no_wrong_merge"] = not result["wrong_merges"]
    # Local to where robots drive the same road: what doubles the walls of the merged map.
    # A recording split by its agent ("seg", "seg#1"): every pair of pieces of the two.
    pieces: dict[str, list[str]] = {}
    for s in poses_map:
        pieces.setdefault(_base(s), []).append(s)
    result["overlap_misalignment"] = overlap_misalignment(
        clusters, poses_map, poses_world,
        [{**o, "a": pa, "b": pb} for o in gt.overlaps
         for pa in pieces.get(o["a"], []) for pb in pieces.get(o["b"], [])])
    result["_gt_in_map"] = _ground_truth_in_map(clusters, poses_map, poses_world)
    return result


def _ground_truth_in_map(clusters: list[list[str]], poses_map: dict, poses_world: dict) -> dict[str, np.ndarray]:
    """True keyframe poses moved into each cluster's map frame by one rigid fit per cluster (for plots)."""
    out = {}
    for members in clusters:
        est = np.concatenate([poses_map[s][:, :3, 3] for s in members])
        ref = np.concatenate([poses_world[s][:, :3, 3] for s in members])
        if len(est) < 3:
            continue
        A = rigid_align(ref, est)
        for s in members:
            out[s] = A[None] @ poses_world[s]
    return out


def plot_against_ground_truth(outputs: MergeOutputs, evaluation: dict[str, Any], path: Path) -> Path:
    from automerge_core.eval.plots import plot_trajectories

    path.parent.mkdir(parents=True, exist_ok=True)
    return plot_trajectories(outputs, path, ground_truth=evaluation.get("_gt_in_map"))


def load_outputs(out_dir: Path) -> MergeOutputs:
    """Read back what write_outputs wrote (trajectories, odometry, clusters, weights)."""
    report = json.loads((out_dir / "report.json").read_text())
    traj = {p.stem: read_tum(p) for p in sorted((out_dir / "trajectories").glob("*.tum"))}
    odom = {p.stem: read_tum(p) for p in sorted((out_dir / "odometry").glob("*.tum"))}
    weights = {(w["a"], w["b"]): w["w"] for w in report.get("weights", [])}
    return MergeOutputs(segments=report["segments"], clusters=report["clusters"], trajectories=traj,
                        odometry=odom, weights=weights, extra=report)


def _ate_per_cluster(outputs: MergeOutputs, gt: Any, files: dict[str, tuple[np.ndarray, np.ndarray]]) -> dict:
    """ATE of the agents' own map-frame poses, per cluster.

    Each cluster gets one rigid alignment of all its agents' poses to the ground truth
    (the map frame is arbitrary); errors between agents of a cluster are not aligned away.
    """
    out: dict[str, Any] = {}
    for k, members in enumerate(outputs.clusters):
        est, ref = [], []
        for s in members:
            if s in files and _base(s) in gt.segments:
                stamps, T = files[s]
                ok, G = _gt_at(gt, s, stamps)
                est.append(T[ok])
                ref.append(G)
        if est and sum(len(e) for e in est) >= 3:
            E, R = np.concatenate(est), np.concatenate(ref)
            out[str(k)] = {"poses": int(len(E)), "ate_rmse_m": round(ate_rmse(E, R, align=True), 3)}
    return out


def _global_path_files(out_dir: Path, outputs: MergeOutputs) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Each agent's final global path, keyed by the segment it shows: the agent's segment in
    the cluster whose anchor names the path's map frame (after a split, its latest one)."""
    status_file = out_dir / "status.json"
    frames = json.loads(status_file.read_text()).get("global_path_frames", {}) if status_file.is_file() else {}
    files = {}
    for path in sorted((out_dir / "global_paths").glob("*.tum")):
        agent, segment = path.stem, path.stem
        anchor = frames.get(agent, "").rpartition("map_")[2]
        for members in outputs.clusters:
            if anchor in members:
                mine = [m for m in members if _base(m) == agent]
                segment = mine[-1] if mine else agent
        files[segment] = read_tum(path)
    return files


def _delivery(out_dir: Path) -> dict[str, Any]:
    """Per agent: keyframes it sent against those the server holds (status.json); lost = the difference."""
    status_file = out_dir / "status.json"
    status = json.loads(status_file.read_text()) if status_file.is_file() else {}
    held: dict[str, int] = {}
    for seg, n in zip(status.get("segments", []), status.get("segment_keyframes", [])):
        held[_base(seg)] = held.get(_base(seg), 0) + int(n)
    out = {}
    for agent, c in sorted(status.get("agents", {}).items()):
        sent = int(c.get("keyframes_sent", 0))
        out[agent] = {"sent": sent, "held_by_server": held.get(agent, 0), "lost": sent - held.get(agent, 0),
                      "resent": int(c.get("link_resent", 0)),
                      "segments_renamed": int(c.get("link_segments_renamed", 0))}
    if out:
        out["_total"] = {k: sum(v[k] for v in out.values()) for k in ("sent", "held_by_server", "lost", "resent")}
    return out


def _live_pose_files(out_dir: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Each agent's live global_pose stream in the map frame of its final global path."""
    status_file = out_dir / "status.json"
    frames = json.loads(status_file.read_text()).get("global_path_frames", {}) if status_file.is_file() else {}
    files = {}
    for agent, frame in frames.items():
        path = out_dir / "global_poses" / agent / f"{frame.replace('/', '__')}.tum"
        if path.is_file():
            files[agent] = read_tum(path)
    return files


def time_to_merge(timeline: dict[str, Any], gt: Any, *, rate: float = 1.0, road_m: float = 50.0,
                  near_m: float = 10.0, server: dict[str, Any] | None = None,
                  breakdown: dict[str, dict[str, float | None]] | None = None) -> dict[str, float | None]:
    """Per robot: seconds of its sensor time from having driven ``road_m`` of road another
    robot had already mapped (its true positions within ``near_m`` of that robot's, passed
    earlier in wall time) to its first global_pose in a map frame it shares with another
    robot (per the clusters the server reported at the pose's arrival); None if that never
    came while it drove. Negative: merged before ``road_m`` of shared road. Robots that
    never drive ``road_m`` of mapped road are left out. ``timeline``: the recorder's
    (status.json); the replay ``rate`` maps wall to sensor time.

    With the server's timeline (report.json "timeline") and a ``breakdown`` dict, where the
    time went is filled in per robot, in seconds: until the server held the last keyframe
    of the overlap that merged it first (sub-map extraction, sequence window, matches
    needed), until it accepted it (update period, geometry round trip, verification),
    until the robot's first shared pose (correction delivery)."""
    from scipy.spatial import cKDTree

    first = timeline.get("first_scan", {})
    tracks = {}
    for robot, f in first.items():
        if robot not in gt.segments:
            continue
        stamps, T = gt.poses(robot)
        tracks[robot] = (T[:, :3, 3], f["wall_s"] + (stamps - f["stamp_ns"]) * 1e-9 / rate)
    snapshots = [(c["wall_s"], c["segment_cluster"]) for c in timeline.get("clusters", [])]
    snapshot_walls = [w for w, _ in snapshots]
    out: dict[str, float | None] = {}
    for r, (P, wall) in tracks.items():
        mapped = np.zeros(len(P), bool)
        for q, (Q, wall_q) in tracks.items():
            if q == r:
                continue
            for i, near in enumerate(cKDTree(Q).query_ball_point(P, near_m)):
                if near and not mapped[i]:
                    mapped[i] = bool(np.min(wall_q[near]) < wall[i])
        shared = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(P, axis=0), axis=1) * mapped[1:])])
        reached = np.flatnonzero(shared >= road_m)
        if not len(reached):
            continue
        t50 = float(wall[reached[0]])
        merged_at = None
        for w, _stamp, frame in timeline.get("global_poses", {}).get(r, []):
            k = bisect.bisect_right(snapshot_walls, w) - 1  # the clusters reported last before the pose
            if k < 0:
                continue
            clusters = snapshots[k][1]
            anchor = frame.rpartition("map_")[2]  # a cluster's frame is named after its smallest segment
            members = [s for s, c in clusters.items() if c == clusters.get(anchor)]
            if members and min(members) == anchor and any(_base(s) == r for s in members) and \
                    any(_base(s) != r for s in members):
                merged_at = w
                break
        drove_until = float(wall[-1])
        out[r] = None if merged_at is None or merged_at > drove_until else round((merged_at - t50) * rate, 1)
        if server is not None and breakdown is not None:
            breakdown[r] = _merge_breakdown(r, t50, merged_at, server, rate)
    return out


def _merge_breakdown(robot: str, t50: float, merged_at: float | None, server: dict[str, Any],
                     rate: float) -> dict[str, float | None]:
    """Where a robot's time to merge went (see time_to_merge), from the first accepted overlap
    between one of its segments and another robot's."""
    events = [(ev["accepted_wall_s"], key, ev) for key, ev in server.get("overlaps", {}).items()
              if "accepted_wall_s" in ev and (_base(key.split("|")[0]) == robot) != (_base(key.split("|")[1]) == robot)]
    if not events:
        return {}
    accepted, key, ev = min(events)
    a, b, _ = key.split("|")
    arrivals = server.get("keyframe_arrival_wall_s", {})
    last = ev.get("last_keyframe", [None, None])
    held = [arrivals.get(s, [])[i] for s, i in ((a, last[0]), (b, last[1]))
            if i is not None and i < len(arrivals.get(s, []))]
    held_at = max(held) if held else None

    def span(t0: float | None, t1: float | None) -> float | None:
        return None if t0 is None or t1 is None else round((t1 - t0) * rate, 1)

    return {"overlap": key, "matches": ev.get("accepted_matches"),
            "until_keyframes_held_s": span(t50, held_at), "until_accepted_s": span(held_at, accepted),
            "until_shared_pose_s": span(accepted, merged_at)}


def judge(evaluation: dict[str, Any], *, max_ate_m: float = 1.0) -> list[str]:
    """What misses the demo's targets, one line each (empty: all met): the expected clusters,
    no wrong merge, merged keyframe ATE within ``max_ate_m``, no keyframe lost, no scan
    processed without its IMU samples, every overlapping robot merged while it drove."""
    failures = []
    if evaluation.get("error"):
        return [evaluation["error"]]
    if not evaluation.get("clusters_match"):
        failures.append(f"clusters differ from the expected {evaluation.get('clusters_expected')}")
    for w in evaluation.get("wrong_merges", []):
        failures.append(f"wrong merge: {w.get('segment')} placed {w.get('error_m', 0.0):.1f} m off")
    for k, c in evaluation.get("clusters_ate", {}).items():
        if c.get("ate_rmse_m") is not None and c["ate_rmse_m"] > max_ate_m:
            failures.append(f"cluster {k} {c.get('segments')}: merged keyframe ATE {c['ate_rmse_m']} m > {max_ate_m} m")
    lost = evaluation.get("delivery", {}).get("_total", {}).get("lost", 0)
    if lost:
        failures.append(f"{lost} keyframes sent but not held by the server")
    for agent, n in evaluation.get("scans_without_imu", {}).items():
        if n:
            failures.append(f"{agent}: {n} scans processed without their IMU samples")
    for robot, t in evaluation.get("time_to_merge_s", {}).items():
        if t is None:
            failures.append(f"{robot}: no pose in the shared map frame while it drove")
    return failures


def evaluate_run(out_dir: Path, gt: Any, *, rate: float = 1.0) -> dict[str, Any]:
    """Evaluate a demo/online run directory (server outputs + the recorder's files)."""
    out_dir = Path(out_dir)
    if not (out_dir / "report.json").is_file():
        return {"error": "the server wrote no report.json"}
    outputs = load_outputs(out_dir)
    result = evaluate_outputs(outputs, gt)
    paths = _ate_per_cluster(outputs, gt, _global_path_files(out_dir, outputs))
    live = _ate_per_cluster(outputs, gt, _live_pose_files(out_dir))
    for k, c in result["clusters_ate"].items():
        c["global_path_ate_rmse_m"] = paths.get(k, {}).get("ate_rmse_m")
        c["global_pose_live_ate_rmse_m"] = live.get(k, {}).get("ate_rmse_m")
        c["global_pose_ate_rmse_m"] = c["global_path_ate_rmse_m"]
    plot_against_ground_truth(outputs, result, out_dir / "plots" / "merged_vs_ground_truth.png")
    result.pop("_gt_in_map", None)
    delivery = _delivery(out_dir)
    if delivery:
        result["delivery"] = delivery
    status_file = out_dir / "status.json"
    status = json.loads(status_file.read_text()) if status_file.is_file() else {}
    agents = status.get("agents", {})
    result["scans_without_imu"] = {a: int(c.get("scans_without_imu", c.get("imu_sync_timeouts", 0)))
                                   for a, c in sorted(agents.items())}
    result["lag_s_final"] = {a: c.get("lag_s") for a, c in sorted(agents.items())}
    breakdown: dict[str, dict[str, float | None]] = {}
    result["time_to_merge_s"] = time_to_merge(status.get("timeline", {}), gt, rate=rate,
                                              server=outputs.extra.get("timeline"), breakdown=breakdown)
    result["time_to_merge_breakdown_s"] = breakdown
    result["server_updates"] = (outputs.extra.get("timeline") or {}).get("updates")
    sent = outputs.extra.get("bytes_received", {})
    if sent:
        lengths = {s: gt.segments[s]["length_m"] for s in sent if s in gt.segments}  # whole recordings only
        split = bytes_per_km(sent, lengths)
        result["bytes_per_km"] = {s: v["total"] for s, v in split.items()}
        result["bytes_per_km_split"] = split
    return result


def bytes_per_km(received: dict[str, dict[str, int]], lengths_m: dict[str, float]) -> dict[str, dict[str, int]]:
    """Bytes per km driven of each segment in ``lengths_m``, by kind: ``{segment: {"descriptor",
    "geometry", "total", "geometry_messages"}}`` (the last one a count, not per km).

    received: the server node's ``bytes_received`` (report.json: per segment the serialized
    bytes of every descriptor it stored and of every sub-map it asked for and got, and how
    many of each); lengths_m: each segment's length driven [m] (ground truth).
    """
    out = {}
    for s, length in lengths_m.items():
        v = received.get(s, {})
        km = max(1e-9, float(length) / 1000.0)
        d, g = int(v.get("descriptor", 0)), int(v.get("geometry", 0))
        out[s] = {"descriptor": round(d / km), "geometry": round(g / km), "total": round((d + g) / km),
                  "geometry_messages": int(v.get("geometry_messages", 0))}
    return out


def write_markdown_report(path: Path, report: dict[str, Any], dataset: Path) -> None:
    ev = report.get("evaluation", {})
    ov = ev.get("overlaps", {})
    lines = [
        "# AutoMerge demo report", "",
        f"Dataset: `{dataset}` ({len(report.get('segments', []))} segments). "
        "Agents, server, players and recorder ran as separate ROS 2 processes over DDS.", "",
        "## Merge", "",
        f"- Clusters found: {report.get('clusters')}",
        f"- Clusters expected (ground-truth overlaps of 50 m or more): {ev.get('clusters_expected')}"
        f" -> {'match' if ev.get('clusters_match') else 'DIFFERENT'}",
        f"- Overlaps: precision {ov.get('precision')}, recall {ov.get('recall')} "
        f"(false positives {ov.get('false_positives')}, missed {ov.get('missed')})",
        f"- Loop closures: {report.get('loop_closures')}",
        f"- Wrong merges (a segment off by more than 3 m): {ev.get('wrong_merges')}", "",
        "## Accuracy (ATE RMSE, metres; one rigid alignment per cluster)", "",
        "| cluster | segments | keyframes after merging | agents' global paths |"
        " agents' live global_pose (final frame) |",
        "|---|---|---|---|---|",
    ]
    for k, c in ev.get("clusters_ate", {}).items():
        lines.append(f"| {k} | {', '.join(c['segments'])} | {c['ate_rmse_m']} | {c.get('global_path_ate_rmse_m')} |"
                     f" {c.get('global_pose_live_ate_rmse_m')} |")
    lines += ["", "Before merging (each segment's own odometry, aligned on its own):", "",
              "| segment | length [m] | keyframes | odometry ATE [m] | % of length |", "|---|---|---|---|---|"]
    for s, b in ev.get("segments_before_merging", {}).items():
        lines.append(f"| {s} | {b['length_m']} | {b['keyframes']} | {b['odometry_ate_rmse_m']} |"
                     f" {b['odometry_ate_percent_of_length']} |")
    if ev.get("time_to_merge_s"):
        lines += ["", "## Time to merge (sensor seconds from 50 m of road another robot mapped to the first",
                  "global_pose in the shared map frame; none: not while the robot drove)", ""]
        lines += [f"- {r}: {'none' if v is None else f'{v} s'}" for r, v in ev["time_to_merge_s"].items()]
    if ev.get("scans_without_imu"):
        lines += ["", f"Scans processed without their IMU samples: {ev['scans_without_imu']}"]
    if "failures" in ev:
        lines += ["", "## Verdict", ""]
        lines += [f"- MISSED: {f}" for f in ev["failures"]] or ["- every target met"]
    if ev.get("delivery"):
        t = ev["delivery"]["_total"]
        lines += ["", f"Delivery: agents sent {t['sent']} keyframes, the server holds {t['held_by_server']} "
                  f"(lost {t['lost']}; {t['resent']} re-sent after missing acknowledgements).", ""]
    if ev.get("bytes_per_km"):
        lines += ["", "## Bandwidth (descriptors + requested geometry, per km driven)", ""]
        split = ev.get("bytes_per_km_split", {})
        lines += [f"- {s}: {v / 1000:.1f} kB/km" + (f" (descriptors {split[s]['descriptor'] / 1000:.1f}, geometry "
                                                   f"{split[s]['geometry'] / 1000:.1f})" if s in split else "")
                  for s, v in ev["bytes_per_km"].items()]
    lines += ["", "## Timings", "", f"- {ev.get('timings_s')}", f"- server: {report.get('timings_s')}", "",
              "## Files", "", "- `report.json`, `trajectories/*.tum` (merged keyframes, map frame of the cluster),",
              "  `odometry/*.tum` (before merging), `global_paths/*.tum` and `global_poses/<agent>/<frame>.tum`"
              " (what the agents",
              "  published), `loop_closures.csv`, `map_*.ply`, `plots/*.png`, `logs/*.log`", ""]
    path.write_text("\n".join(lines))
