"""City scale (issue 23): the simulator's `city` preset merged end to end by the merge server.

    python bench/city_scale.py --work /tmp/city                      # the whole city (55 segments, ~107 km)
    python bench/city_scale.py --work /tmp/city --max-km 20          # the plan's first segments, up to 20 km
    python bench/city_scale.py --work /tmp/city --segments seg_00,seg_03 --live-rate
    python bench/city_scale.py --work /tmp/demo1 --preset demo --seed 1 --compare-full /tmp/lvo/offline/report.json
    python bench/city_scale.py --calibration                         # the drift model against the agent's
    python bench/city_scale.py --calibration --calibration-bags /tmp/city10/bags --calibration-merged /tmp/city10/full

The agents' output is generated at keyframe level (automerge_core.sim.keyframes: sub-maps
ray cast with the preset's LiDAR and accumulated like the agent's, keyframes every 5 m with
the agent's selector, the agents' default descriptor, poses drifting like the agent's
odometry in a random odometry frame per segment) and cached in WORK/keyframes/<preset>_<seed>_
<lidar>_<config digest>/, so a second run skips the generation.

A fleet delivers it: ``--robots`` robots each drive one segment at a time (segments in a
random order, ``--order-seed``; a robot takes the next segment as soon as it is free), every
keyframe sent when its agent would send it (once the vehicle is 50 m past it). The server
(automerge_core.server.merge_server.MergeServer with config/server.yaml's ServerConfig)
gets the keyframes in that order without sub-maps, ``update()`` runs every
``--update-every`` keyframes (default) or, with ``--live-rate``, the keyframes arrive at
the fleet's real-time rate (times ``--rate``) on the wall clock and the server updates
every ``--update-period-s`` as the server node's timer does (back to back when it falls
behind), each update with the node's registration budget (update_verify_budget_s,
``--verify-budget-s``: what it defers is taken up by the next update, at once; the final
updates have none, so the result is the one-shot merge's); after each update the sub-maps
it asks for (needed_geometry) are answered from the agents' wire copies. At the end,
updates until it asks for none. Every update: its wall time, keyframes held, anonymous RSS
(RssAnon: not the file pages of the memory-mapped keyframe cache, see rss_mb).

Prints a markdown table: overlap precision / recall (ground-truth overlaps of 50 m or more,
automerge_core.eval.evaluate), wrong merges, clusters expected / found, merged keyframe ATE
per cluster, update time per 1,000-keyframe bin (p50 / p95 / max), RSS, bytes received per
robot per km (compact wire format payloads: int8 descriptors, int16_zstd geometry at
config/agent.yaml's step, wire.geometry_resolution_m; the CDR message headers not
counted), generation and merge wall time. Plots: ``--plots PREFIX`` (default docs/city_scale): PREFIX_updates.png,
PREFIX_memory.png, PREFIX_map.png. WORK/city_scale.json holds everything.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import json
import multiprocessing
import pstats
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent


def rss_mb() -> float:
    """Resident anonymous memory [MiB] (RssAnon: the heap, what the server holds). Not VmRSS:
    that also counts the file pages of this bench's memory-mapped keyframe cache, which
    every sub-map the server asks for pulls in (96 kB each; 880 MiB over the whole city,
    and a deployed server has no such cache)."""
    return _rss_anon_mb("self")


def _rss_anon_mb(pid: int | str) -> float:
    try:
        lines = Path(f"/proc/{pid}/status").read_text().splitlines()
    except OSError:  # the process is gone
        return 0.0
    for line in lines:
        if line.startswith("RssAnon:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def workers_rss_mb() -> float:
    """Resident anonymous memory [MiB] of this process's live child processes: the server's
    registration workers (server/background.py) while the merge runs, whose memory is the
    server's too."""
    return sum(_rss_anon_mb(p.pid) for p in multiprocessing.active_children() if p.pid is not None)


# -- generation ---------------------------------------------------------------------------------------------
def _generate_job(preset: str, seed: int, lidar: str, names: list[str], out_dir: str, progress: bool,
                  cfg: Any = None) -> dict[str, float]:
    """Generate and cache the named segments; {name: seconds}. Runs in a worker process too."""
    from tqdm import tqdm

    from automerge_core.descriptor import get_descriptor
    from automerge_core.sim.generate import build_scenario
    from automerge_core.sim.keyframes import KeyframeSimConfig, simulate_segment_keyframes
    from automerge_core.sim.lidar import RayCaster, get_lidar_model

    cfg = cfg or KeyframeSimConfig(lidar=lidar)
    scen = build_scenario(preset, seed)
    model = get_lidar_model(lidar or scen.preset.lidar)
    caster = RayCaster(scen.world, model)
    descriptor = get_descriptor(cfg.agent.descriptor.model)
    chosen = [scen.names.index(n) for n in names]
    total = sum(len(scen.scan_times(i, model)[:: cfg.scan_stride]) for i in chosen)
    km = sum(scen.trajectories[i].length_m for i in chosen) / 1000
    bar = tqdm(total=total, desc=f"generate {len(chosen)} segments, {km:.1f} km", unit="sweep",
               disable=not progress, smoothing=0.05)
    took = {}
    for i in chosen:
        t0 = time.perf_counter()
        seg = simulate_segment_keyframes(scen, i, caster, cfg, descriptor, bar=bar)
        seg.save(Path(out_dir) / f"{seg.name}.npz")
        took[seg.name] = time.perf_counter() - t0
    bar.close()
    return took


@dataclass
class Dataset:
    """A preset's keyframe-level agents' output and its truth (a subset of the segments)."""

    preset: str
    seed: int
    names: list[str]
    segments: dict[str, Any]  # name -> SegmentKeyframes
    overlaps: list[dict]  # ground-truth overlaps among names
    generation_s: float  # this run's (0: all cached)
    generation_s_per_segment: dict[str, float] = field(default_factory=dict)

    @property
    def length_m(self) -> float:
        return float(sum(s.length_m for s in self.segments.values()))

    @property
    def num_keyframes(self) -> int:
        return int(sum(len(s) for s in self.segments.values()))


def load_dataset(preset: str, seed: int, work: Path, *, lidar: str = "", segments: list[str] | None = None,
                 max_km: float = 0.0, jobs: int = 1, drift_seed: int = -1, drift_scale: float = 1.0,
                 progress: bool = True) -> Dataset:
    """The keyframes of ``segments`` (default: the plan's first segments up to ``max_km``, all
    when 0) of preset/seed, generated unless cached in WORK/keyframes/. ``drift_seed`` >= 0:
    the odometry poses drawn again (another drift and start frame per segment, same sub-maps);
    ``drift_scale`` != 1: drawn again (seed max(drift_seed, 0)) with every drift figure of
    OdometryDriftConfig times this (0: exact odometry in a random frame; a diagnostic)."""
    from automerge_core.sim.generate import build_scenario
    from automerge_core.sim.keyframes import KeyframeSimConfig, SegmentKeyframes

    cfg = KeyframeSimConfig(lidar=lidar)
    t0 = time.perf_counter()
    scen = build_scenario(preset, seed)  # the plan, lengths and true overlaps (seconds: no ray casting)
    t_scen = time.perf_counter() - t0
    names = list(scen.names)
    if segments:
        unknown = sorted(set(segments) - set(names))
        if unknown:
            raise SystemExit(f"unknown segments {unknown}; the preset has {names[0]}..{names[-1]}")
        names = [n for n in names if n in segments]
    elif max_km > 0:  # a prefix of the plan: an overlap's reference segment comes before it
        lengths = np.cumsum([t.length_m for t in scen.trajectories]) / 1000
        names = names[: max(1, int(np.searchsorted(lengths, max_km, side="right")))]
    out_dir = work / "keyframes" / f"{preset}_{seed}_{lidar or scen.preset.lidar}_{cfg.digest()}"
    out_dir.mkdir(parents=True, exist_ok=True)
    missing = [n for n in names if not (out_dir / f"{n}.npz").is_file()]
    took: dict[str, float] = {}
    t1 = time.perf_counter()
    if missing and jobs > 1 and len(missing) > 1:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        parts = [missing[k::jobs] for k in range(jobs)]
        with ProcessPoolExecutor(jobs, mp_context=mp.get_context("spawn")) as pool:
            futs = [pool.submit(_generate_job, preset, seed, lidar, p, str(out_dir), progress and k == 0)
                    for k, p in enumerate(parts) if p]
            for f in futs:
                took.update(f.result())
    elif missing:
        took = _generate_job(preset, seed, lidar, missing, str(out_dir), progress, cfg)
    gen_s = (time.perf_counter() - t1 + t_scen) if missing else 0.0
    segs = {n: SegmentKeyframes.load(out_dir / f"{n}.npz") for n in names}
    if drift_seed >= 0 or drift_scale != 1.0:
        import dataclasses

        from automerge_core.sim.keyframes import odometry_poses

        d = cfg.drift
        scaled = dataclasses.replace(
            cfg, drift=dataclasses.replace(d, **{f.name: getattr(d, f.name) * drift_scale
                                                 for f in dataclasses.fields(d) if f.name != "tilt_length_m"}))
        for n, s in segs.items():
            rng = np.random.default_rng([seed, 23, scen.names.index(n), max(drift_seed, 0)])
            s.T_odom_keyframe = odometry_poses(s.T_world_keyframe, scaled, rng)
    chosen = set(names)
    overlaps = [o for o in scen.overlaps if o["a"] in chosen and o["b"] in chosen]
    return Dataset(preset, seed, names, segs, overlaps, gen_s, took)


# -- the fleet's delivery -----------------------------------------------------------------------------------
def fleet_schedule(data: Dataset, robots: int, order_seed: int) -> tuple[list[tuple[float, str, int]],
                                                                         dict[str, int]]:
    """(arrival s, segment, index) of every keyframe, in arrival order, and each segment's
    robot: segments in a random order, each to the robot free first (all start at 0)."""
    order = [data.names[k] for k in np.random.default_rng(order_seed).permutation(len(data.names))]
    free = [0.0] * max(1, robots)
    robot_of: dict[str, int] = {}
    events = []
    for name in order:
        r = int(np.argmin(free))
        seg = data.segments[name]
        start = free[r]
        robot_of[name] = r
        events += [(start + float(seg.send_s[k]), name, k) for k in range(len(seg))]
        free[r] = start + seg.duration_s
    events.sort(key=lambda e: (e[0], e[1], e[2]))
    return events, robot_of


class _Truth:
    """The ground truth automerge_core.eval.evaluate expects, from the keyframes' true poses."""

    def __init__(self, data: Dataset):
        self.segments = {n: {"length_m": s.length_m} for n, s in data.segments.items()}
        self.overlaps = data.overlaps
        self._data = data

    def poses(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        s = self._data.segments[name]
        return s.stamps_ns, s.T_world_keyframe


# -- the merge ----------------------------------------------------------------------------------------------
def _percentiles(v: list[float]) -> dict[str, float]:
    a = np.asarray(v, dtype=float)
    if not len(a):
        return {"n": 0, "p50": float("nan"), "p95": float("nan"), "max": float("nan")}
    return {"n": int(len(a)), "p50": float(np.percentile(a, 50)), "p95": float(np.percentile(a, 95)),
            "max": float(a.max())}


def run_city(data: Dataset, *, robots: int = 10, order_seed: int = 0, update_every: int = 200,
             live_rate: bool = False, rate: float = 1.0, update_period_s: float = 1.0, profile_at: int = 0,
             progress: bool = True, server_config: Any = None, progress_file: Path | None = None,
             verify_budget_s: float = 0.0, store_path: Path | None = None) -> dict[str, Any]:
    """Stream ``data`` through a MergeServer as the fleet delivers it and score the result
    (see the module docstring). Returns the figures (JSON-able). ``progress_file``: the
    updates so far are written there after every update (what a run cut short leaves).
    ``verify_budget_s``: the registration budget of each update but the final ones
    (MergeServer.update(verify_budget_s); 0: none), as the server node's
    update_verify_budget_s; what an update defers is taken up by the next, at once in
    ``live_rate`` mode, as the node does at its next tick. The final updates are unbudgeted,
    so the result is the one-shot merge's. ``store_path``: the server's SQLite store (a new
    one: the file is removed first), as a deployed server's ``store_path``; the sub-maps
    it receives then live on disk, not in its RSS. None: in memory."""
    from tqdm import tqdm

    from automerge_core.eval.evaluate import evaluate_outputs
    from automerge_core.link.wire import encode_descriptor, encode_geometry
    from automerge_core.node_config import AgentNodeConfig
    from automerge_core.offline.merge import build_outputs
    from automerge_core.server.merge_server import MergeServer, ServerConfig

    wire = AgentNodeConfig().wire
    events, robot_of = fleet_schedule(data, robots, order_seed)
    if store_path is not None:
        for suffix in ("", "-wal", "-shm"):
            Path(f"{store_path}{suffix}").unlink(missing_ok=True)
    server = MergeServer(server_config or ServerConfig(), store_path=store_path)
    bytes_in: dict[str, dict[str, int]] = {n: {"descriptor": 0, "geometry": 0, "geometry_messages": 0}
                                           for n in data.names}
    updates: list[dict[str, float]] = []
    profile: str = ""
    held = 0
    rss_start = rss_mb()  # the bench's own (dataset, imports) before the server holds anything
    t_start = time.perf_counter()

    def answer() -> None:
        for seg, idx in server.needed_geometry():
            pts = data.segments[seg].wire_submap(idx)
            server.add_geometry(seg, idx, pts)
            bytes_in[seg]["geometry"] += len(encode_geometry(pts, wire.geometry_resolution_m, wire.zstd_level))
            bytes_in[seg]["geometry_messages"] += 1

    def update(sim_s: float, budget_s: float = 0.0, final: bool = False) -> Any:
        nonlocal profile
        prof = None
        if profile_at and not profile and held >= profile_at:
            prof = cProfile.Profile()
            prof.enable()
        t0 = time.perf_counter()
        result = server.update(verify_budget_s=budget_s)
        dt = time.perf_counter() - t0
        if prof is not None:
            prof.disable()
            s = io.StringIO()
            pstats.Stats(prof, stream=s).sort_stats("cumulative").print_stats(25)
            profile = f"update() at {held} keyframes, {dt:.2f} s\n" + s.getvalue()
        updates.append({"keyframes": held, "update_s": dt, "rss_mb": rss_mb(), "workers_rss_mb": workers_rss_mb(),
                        "wall_s": time.perf_counter() - t_start,
                        "sim_s": sim_s, "clusters": int(result.stats.get("clusters", 0)),
                        "deferred": int(result.verifications_deferred), "final": final,
                        **{f"t_{k}": round(float(v), 4) for k, v in result.timings_s.items()},
                        "graph_solves": result.graph_solves, "needed_geometry": len(server.needed_geometry())})
        if progress_file is not None:
            progress_file.write_text(json.dumps({"updates": updates, "profile": profile}))
        return result

    def deliver(k: int) -> None:
        nonlocal held
        _, name, idx = events[k]
        kf = data.segments[name].keyframe(idx)
        if server.add_keyframe(kf):
            held += 1
        _, values, payload = encode_descriptor(kf.descriptor, wire.descriptor_encoding)
        bytes_in[name]["descriptor"] += len(payload) + 4 * len(values)

    bar = tqdm(total=len(events), desc="merge", unit="kf", disable=not progress, smoothing=0.05)
    if not live_rate:
        for k in range(len(events)):
            deliver(k)
            bar.update(1)
            if update_every and (k + 1) % update_every == 0:
                update(events[k][0], verify_budget_s)
                answer()
                bar.set_postfix(update_s=f"{updates[-1]['update_s']:.2f}", rss=f"{updates[-1]['rss_mb']:.0f}MB")
    else:
        k = 0
        t0 = time.perf_counter()
        next_update = update_period_s
        deferred = False  # the last update left verifications to the next: update again at once
        while k < len(events):
            now = (time.perf_counter() - t0) * rate  # fleet seconds
            while k < len(events) and events[k][0] <= now:
                deliver(k)
                bar.update(1)
                k += 1
            if (time.perf_counter() - t0) >= next_update or deferred:
                deferred = update(now, verify_budget_s).verifications_deferred > 0
                answer()
                next_update = max(next_update + update_period_s, time.perf_counter() - t0)
                bar.set_postfix(update_s=f"{updates[-1]['update_s']:.2f}", rss=f"{updates[-1]['rss_mb']:.0f}MB")
                continue
            wake = min(next_update, events[k][0] / rate if k < len(events) else next_update)
            time.sleep(max(0.0, min(0.2, wake - (time.perf_counter() - t0))))
    bar.close()
    result = update(events[-1][0] if events else 0.0, final=True)
    for _ in range(10):
        if not server.needed_geometry():
            break
        answer()
        result = update(events[-1][0] if events else 0.0, final=True)
    merge_s = time.perf_counter() - t_start

    outputs = build_outputs(server, result, lambda s, i: None)  # no merged maps: not needed for scoring
    ev = evaluate_outputs(outputs, _Truth(data))
    ev.pop("_gt_in_map", None)
    server.close()

    streaming = [u for u in updates if not u["final"]]  # the final ones: after the last keyframe, unbudgeted
    bins: dict[int, list[float]] = {}
    for u in streaming:
        bins.setdefault(int(u["keyframes"] // 1000), []).append(u["update_s"])
    per_robot: dict[int, dict[str, float]] = {}
    for name, r in robot_of.items():
        d = per_robot.setdefault(r, {"bytes": 0.0, "m": 0.0})
        d["bytes"] += bytes_in[name]["descriptor"] + bytes_in[name]["geometry"]
        d["m"] += data.segments[name].length_m
    robot_kb_per_km = {r: d["bytes"] / 1000 / max(d["m"] / 1000, 1e-9) for r, d in sorted(per_robot.items())}
    km = data.length_m / 1000
    late = [u["update_s"] for u in streaming if u["keyframes"] >= 20000]
    sys.path.insert(0, str(HERE))
    from bench_server_memory import array_bytes_per_keyframe, slope_per_1000

    # RSS growth past a quarter of the keyframes against what the keyframes' own arrays take
    # (issue 23's memory target: 2 times or less, sub-maps on disk not counted)
    grown = [u for u in updates if u["keyframes"] >= 0.25 * held]
    growth = slope_per_1000([u["keyframes"] for u in grown], [u["rss_mb"] for u in grown])
    growth_with_workers = slope_per_1000([u["keyframes"] for u in grown],
                                         [u["rss_mb"] + u["workers_rss_mb"] for u in grown])
    own = array_bytes_per_keyframe(int(next(iter(data.segments.values())).descriptors.shape[1])) * 1000 / 1e6
    return {
        "preset": data.preset, "seed": data.seed, "segments": len(data.names), "km": round(km, 2),
        "keyframes": data.num_keyframes, "keyframes_held": held, "robots": robots, "order_seed": order_seed,
        "verify_budget_s": verify_budget_s, "store": str(store_path) if store_path is not None else "in memory",
        "verifications_deferred": max((u["deferred"] for u in updates), default=0),  # the largest backlog
        "mode": (f"live, x{rate:g}, every {update_period_s:g} s" if live_rate else
                 f"every {update_every} keyframes" if update_every else "one after all keyframes (offline)"),
        "overlaps": {k: ev["overlaps"][k] for k in ("precision", "recall", "false_positives", "missed")},
        # recall is over pairs of segments (a pair may overlap in several stretches)
        "true_overlaps_50m": len({tuple(sorted((o["a"], o["b"]))) for o in data.overlaps
                                  if float(o["length_m"]) >= 50}),
        "clusters_expected": ev["clusters_expected"], "clusters_found": outputs.clusters,
        "clusters_match": ev["clusters_match"], "wrong_merges": ev["wrong_merges"],
        # found clusters that join segments of different expected clusters (a wrong merge of
        # segments that share no road); the wrong_merges above are placements off by more than
        # 3 m within a cluster (automerge_core.eval.metrics.wrong_merges_from_poses)
        "clusters_joining_unrelated": sum(not any(set(c) <= set(e) for e in ev["clusters_expected"])
                                          for c in outputs.clusters),
        "clusters_ate": ev["clusters_ate"], "segments_before_merging": ev["segments_before_merging"],
        "overlap_misalignment": ev["overlap_misalignment"],
        "updates": updates, "update_s": _percentiles([u["update_s"] for u in streaming]),
        "final_update_s": [u["update_s"] for u in updates if u["final"]],
        "update_s_by_1000": {f"{b * 1000}-{b * 1000 + 999}": _percentiles(v) for b, v in sorted(bins.items())},
        "update_s_at_20000_plus": _percentiles(late),
        "rss_mb_start": rss_start, "rss_mb_final": rss_mb(),
        "rss_growth_mb_per_1000": growth, "own_arrays_mb_per_1000": own,
        "rss_mb_peak": max((u["rss_mb"] for u in updates), default=float("nan")),
        "workers_rss_mb_peak": max((u["workers_rss_mb"] for u in updates), default=0.0),
        "rss_growth_with_workers_mb_per_1000": growth_with_workers,
        "bytes_received": bytes_in, "robot_kb_per_km": robot_kb_per_km,
        "descriptor_kb_per_km": sum(b["descriptor"] for b in bytes_in.values()) / 1000 / max(km, 1e-9),
        "geometry_kb_per_km": sum(b["geometry"] for b in bytes_in.values()) / 1000 / max(km, 1e-9),
        "geometry_messages": sum(b["geometry_messages"] for b in bytes_in.values()),
        "merge_s": merge_s, "generation_s": data.generation_s,
        "generation_s_per_km": (sum(data.generation_s_per_segment.values())
                                / max(sum(data.segments[n].length_m for n in data.generation_s_per_segment) / 1000,
                                      1e-9)) if data.generation_s_per_segment else None,
        "server_stats": dict(result.stats), "profile": profile,
        "overlap_records": outputs.extra.get("overlaps", []),
        "true_overlaps": [{"a": o["a"], "b": o["b"], "length_m": round(float(o["length_m"]), 1)}
                          for o in data.overlaps],
        "submap_points_median": float(np.median(np.concatenate([s.submap_points for s in data.segments.values()]))),
        "wire_points_median": float(np.median(np.concatenate([np.diff(s.wire_offsets)
                                                              for s in data.segments.values()]))),
    }


# -- reporting ----------------------------------------------------------------------------------------------
def max_cluster_ate(res: dict[str, Any]) -> float:
    """The largest merged keyframe ATE over the clusters of two or more segments [m] (0: none)."""
    return max((c["ate_rmse_m"] for c in res["clusters_ate"].values() if len(c["segments"]) > 1), default=0.0)


def _misalignment(res: dict[str, Any]) -> str:
    """automerge_core.eval.metrics.overlap_misalignment over the run's merged overlaps."""
    med = np.array([r["median_m"] for r in res.get("overlap_misalignment", [])])
    if not len(med):
        return "no merged overlap"
    return (f"median {np.median(med):.2f} m, p95 {np.percentile(med, 95):.2f} m, max {med.max():.2f} m over "
            f"{len(med)} overlaps; {(med > 1).sum()} over 1 m, {(med > 3).sum()} over 3 m")


def missed_by_verdict(res: dict[str, Any]) -> dict[str, int]:
    """The missed overlaps (of 50 m or more) by the server's verdict on the pair: the first of
    contradicted, rejected_registration, ambiguous among its records, else "no verdict" (no
    hypothesis, or one left unverified and forgotten because both segments hold
    max_verified_overlaps_per_segment heavier accepted overlaps)."""
    statuses = _statuses_by_pair(res)
    out: dict[str, int] = {}
    for a, b in res["overlaps"]["missed"]:
        verdict = _verdict(statuses.get(frozenset((a, b)), set()))
        out[verdict] = out.get(verdict, 0) + 1
    return out


def _statuses_by_pair(res: dict[str, Any]) -> dict[frozenset[str], set[str]]:
    """The server's statuses of each pair's overlap records (both orders, every direction)."""
    statuses: dict[frozenset[str], set[str]] = {}
    for r in res.get("overlap_records", []):
        statuses.setdefault(frozenset((r["a"], r["b"])), set()).add(r["status"])
    return statuses


MISSED_VERDICTS = ("contradicted", "rejected_registration", "ambiguous")


def _verdict(statuses: set[str], order: tuple[str, ...] = MISSED_VERDICTS) -> str:
    """The first status of ``order`` among a pair's, else "no verdict"."""
    return next((v for v in order if v in statuses), "no verdict")


def links_between_parts(res: dict[str, Any]) -> list[dict[str, Any]]:
    """Why an expected cluster came out in several parts: the true overlaps of 50 m or more
    between segments of one expected cluster that the server put in different clusters, each
    with the server's verdict on the pair ("accepted": verified, but the spectral clustering
    keeps the link cut, ``clustering.merge_back_ratio``; else the missed overlap's verdict, as
    :func:`missed_by_verdict` names it), longest first."""
    cluster_of = {s: i for i, c in enumerate(res["clusters_found"]) for s in c}
    statuses = _statuses_by_pair(res)
    longest: dict[frozenset[str], float] = {}
    for o in res.get("true_overlaps", []):
        pair = frozenset((o["a"], o["b"]))
        if o["length_m"] >= 50 and cluster_of.get(o["a"]) != cluster_of.get(o["b"]):
            longest[pair] = max(longest.get(pair, 0.0), float(o["length_m"]))
    out = []
    for pair, length in sorted(longest.items(), key=lambda kv: (-kv[1], sorted(kv[0]))):
        verdict = _verdict(statuses.get(pair, set()), ("accepted", *MISSED_VERDICTS))
        a, b = sorted(pair)
        out.append({"a": a, "b": b, "length_m": length, "verdict": verdict})
    return out


def markdown(res: dict[str, Any], full: dict[str, Any] | None = None) -> str:
    ov = res["overlaps"]
    multi = [c for c in res["clusters_ate"].values() if len(c["segments"]) > 1]
    rk = list(res["robot_kb_per_km"].values())
    rows = [
        ("scenario", f"{res['preset']} seed {res['seed']}: {res['segments']} segments, {res['km']} km, "
                     f"{res['keyframes']} keyframes, {res['robots']} robots, order seed {res['order_seed']}"),
        ("updates", f"{res['mode']}: {res['update_s']['n']} updates; registration budget "
                    + (f"{res['verify_budget_s']:g} s per update (backlog up to {res['verifications_deferred']})"
                       if res.get("verify_budget_s") else "none")),
        ("overlap precision / recall (>= 50 m)",
         f"{ov['precision']:.3f} / {ov['recall']:.3f} of {res['true_overlaps_50m']} pairs "
         f"(false {len(ov['false_positives'])}, missed {len(ov['missed'])})"),
        ("missed overlaps by the server's verdict", ", ".join(
            f"{k} {v}" for k, v in sorted(missed_by_verdict(res).items())) or "none"),
        ("wrong merges: clusters joining unrelated segments", f"{res.get('clusters_joining_unrelated', '-')}"),
        ("wrong merges: segments placed > 3 m off in their cluster", f"{len(res['wrong_merges'])}" + (
            " ({:.1f} / {:.1f} / {:.1f} m min / median / max)".format(
                *np.percentile([w["error_m"] for w in res["wrong_merges"]], [0, 50, 100]))
            if res["wrong_merges"] else "")),
        ("misalignment where two merged segments share a road (overlaps >= 50 m)", _misalignment(res)),
        ("clusters expected / found", f"{len(res['clusters_expected'])} / {len(res['clusters_found'])} "
                                      f"({'match' if res['clusters_match'] else 'DIFFERENT'})"),
        ("true overlaps (>= 50 m) between the found parts of an expected cluster, the server's verdict",
         "; ".join(f"{x['a']}-{x['b']} {x['length_m']:.0f} m {x['verdict']}" for x in links_between_parts(res))
         or "none"),
        ("merged keyframe ATE (clusters of >= 2)",
         f"max {max_cluster_ate(res):.3f} m, median {np.median([c['ate_rmse_m'] for c in multi]):.3f} m over "
         f"{len(multi)} clusters" if multi else "no cluster of two segments"),
        ("update time p50 / p95 / max (while keyframes stream in)",
         "{p50:.3f} / {p95:.3f} / {max:.3f} s".format(**res["update_s"])),
        ("the final updates (unbudgeted: the one-shot result)",
         " + ".join(f"{t:.1f}" for t in res.get("final_update_s", [])) + " s"),
        ("update time p95 at >= 20,000 keyframes", "{p95:.3f} s ({n} updates)".format(**res["update_s_at_20000_plus"])
         if res["update_s_at_20000_plus"]["n"] else "not reached"),
        ("anonymous RSS (RssAnon) before the merge / peak / final",
         f"{res['rss_mb_start']:.0f} / {res['rss_mb_peak']:.0f} / {res['rss_mb_final']:.0f} MiB (store: "
         f"{'in memory, the sub-maps included' if res.get('store', 'in memory') == 'in memory' else 'on disk'})"),
        ("anonymous RSS growth per 1,000 keyframes (past a quarter of them)",
         f"{res['rss_growth_mb_per_1000']:.2f} MB: {res['rss_growth_mb_per_1000'] / res['own_arrays_mb_per_1000']:.1f} "
         f"times the keyframes' own arrays ({res['own_arrays_mb_per_1000']:.2f} MB)"
         if "rss_growth_mb_per_1000" in res else "-"),
        ("registration workers: anonymous RSS peak; growth of the server with them",
         f"{res['workers_rss_mb_peak']:.0f} MiB; {res['rss_growth_with_workers_mb_per_1000']:.2f} MB per 1,000 "
         f"keyframes, {res['rss_growth_with_workers_mb_per_1000'] / res['own_arrays_mb_per_1000']:.1f} times the "
         f"arrays" if "rss_growth_with_workers_mb_per_1000" in res else "-"),
        ("bytes per robot per km", f"{min(rk):.0f}-{max(rk):.0f} kB/km (median {np.median(rk):.0f}); descriptors "
                                   f"{res['descriptor_kb_per_km']:.0f}, geometry {res['geometry_kb_per_km']:.0f} kB/km "
                                   f"({res['geometry_messages']} sub-maps)" if rk else "-"),
        ("generation", f"{res['generation_s']:.0f} s" + (f" ({res['generation_s_per_km']:.0f} s/km)"
                                                         if res.get("generation_s_per_km") else " (cached)")),
        ("merge wall time", f"{res['merge_s']:.0f} s ({res['merge_s'] / max(res['km'], 1e-9):.1f} s/km)"),
        ("sub-map points (median): full / wire",
         f"{res['submap_points_median']:.0f} / {res['wire_points_median']:.0f}"),
    ]
    if res.get("overrides"):
        rows.insert(1, ("server parameters overridden (--set)", ", ".join(res["overrides"])))
    lines = ["| figure | value |", "|---|---|"] + [f"| {a} | {b} |" for a, b in rows]
    lines += ["", "| keyframes held | updates | p50 s | p95 s | max s |", "|---|---|---|---|---|"]
    for b, p in res["update_s_by_1000"].items():
        lines.append(f"| {b} | {p['n']} | {p['p50']:.3f} | {p['p95']:.3f} | {p['max']:.3f} |")
    if full is not None:
        lines += ["", "| same scenario | overlap precision / recall | merged ATE per cluster [m] | clusters match |",
                  "|---|---|---|---|",
                  f"| full agent pipeline ({full['source']}) | {full['precision']:.3f} / {full['recall']:.3f} | "
                  f"{full['ate']} | {full['clusters_match']} |",
                  f"| keyframe-level generator (this run) | {ov['precision']:.3f} / {ov['recall']:.3f} | "
                  f"{[c['ate_rmse_m'] for c in res['clusters_ate'].values()]} | {res['clusters_match']} |"]
    return "\n".join(lines)


def full_pipeline_figures(report: Path) -> dict[str, Any]:
    """Overlaps, per-cluster ATE and clusters of an `automerge merge --ground-truth` report.json."""
    ev = json.loads(Path(report).read_text())["evaluation"]
    return {"source": str(report), "precision": ev["overlaps"]["precision"], "recall": ev["overlaps"]["recall"],
            "ate": [c["ate_rmse_m"] for c in ev["clusters_ate"].values()], "clusters_match": ev["clusters_match"],
            "odometry_ate_m": {s: b["odometry_ate_rmse_m"] for s, b in ev["segments_before_merging"].items()}}


def plot(res: dict[str, Any], prefix: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    prefix.parent.mkdir(parents=True, exist_ok=True)
    u = res["updates"]
    kf = np.array([x["keyframes"] for x in u], float)
    dt = np.array([x["update_s"] for x in u], float)
    rss = np.array([x["rss_mb"] for x in u], float)
    wall = np.array([x["wall_s"] for x in u], float)
    title = f"{res['preset']} seed {res['seed']}, {res['km']} km, {res['mode']}"
    out = []
    fig, ax = plt.subplots(figsize=(8, 4.5))
    ax.plot(kf, dt, ".", ms=3, alpha=0.5, label="update")
    centers, p50, p95 = [], [], []
    for b, p in res["update_s_by_1000"].items():
        lo = int(b.split("-")[0])
        centers.append(lo + 500)
        p50.append(p["p50"])
        p95.append(p["p95"])
    ax.plot(centers, p50, "-o", label="p50 per 1,000 keyframes")
    ax.plot(centers, p95, "-s", label="p95 per 1,000 keyframes")
    ax.set_xlabel("keyframes held")
    ax.set_ylabel("update() wall time [s]")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    out.append(prefix.with_name(prefix.name + "_updates.png"))
    fig.savefig(out[-1], dpi=120)
    plt.close(fig)
    workers = np.array([x.get("workers_rss_mb", 0.0) for x in u], float)
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.5))
    a1.plot(kf, rss, ".-", ms=3, label="server process")
    if workers.any():
        a1.plot(kf, rss + workers, ".-", ms=3, label="with its registration workers")
        a1.legend()
    a1.set_xlabel("keyframes held")
    a1.set_ylabel("anonymous RSS [MiB]")
    a1.grid(alpha=0.3)
    a2.plot(wall / 60, rss, ".-", ms=3)
    if workers.any():
        a2.plot(wall / 60, rss + workers, ".-", ms=3)
    a2.set_xlabel("merge wall time [min]")
    a2.set_ylabel("anonymous RSS [MiB]")
    a2.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    out.append(prefix.with_name(prefix.name + "_memory.png"))
    fig.savefig(out[-1], dpi=120)
    plt.close(fig)
    return out


def plot_map(data: Dataset, res: dict[str, Any], prefix: Path) -> Path:
    """The segments' true paths, coloured by the cluster the server put them in (grey: alone)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 8))
    cmap = plt.get_cmap("tab20")
    multi = [c for c in res["clusters_found"] if len(c) > 1]
    for k, members in enumerate(multi):
        for s in members:
            p = data.segments[s].T_world_keyframe[:, :3, 3]
            ax.plot(p[:, 0], p[:, 1], "-", color=cmap(k % 20), lw=1.2)
    for c in res["clusters_found"]:
        if len(c) == 1:
            p = data.segments[c[0]].T_world_keyframe[:, :3, 3]
            ax.plot(p[:, 0], p[:, 1], "--", color="0.6", lw=1.0)
    wrong = {w["segment"] for w in res["wrong_merges"]}
    for s in wrong:
        p = data.segments[s].T_world_keyframe[:, :3, 3]
        ax.plot(p[:, 0], p[:, 1], "-", color="red", lw=2.5)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"{res['preset']} seed {res['seed']}: {len(multi)} merged clusters (colours), "
                 f"{sum(len(c) == 1 for c in res['clusters_found'])} alone (grey), {len(wrong)} wrong (red)")
    fig.tight_layout()
    out = prefix.with_name(prefix.name + "_map.png")
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


def calibration(bags: Path = Path("/tmp/lvo/data/demo_seed1"), merged: Path = Path("/tmp/lvo/offline"),
                distances_m: tuple[float, ...] = (10, 50, 100, 200, 400, 800, 1600)) -> str:
    """The drift model (automerge_core.sim.keyframes.OdometryDriftConfig) against the full
    agent pipeline's odometry: relative pose errors of keyframe pairs d apart.

    ``bags``: an `automerge sim` output (its ground truth names the preset and seed);
    ``merged``: the `automerge merge` output of those bags (odometry/<segment>.tum). The model
    side drifts the same segments' true keyframe paths, four draws each. A distance longer
    than every segment prints no row."""
    from scipy.spatial.transform import Rotation

    from automerge_core.descriptor.dataset import keyframe_indices
    from automerge_core.geometry import inv_T
    from automerge_core.io.tum import read_tum
    from automerge_core.sim import load_ground_truth
    from automerge_core.sim.generate import build_scenario
    from automerge_core.sim.keyframes import OdometryDriftConfig, drift_poses
    from automerge_core.sim.lidar import get_lidar_model

    def stats(pairs: list[tuple[np.ndarray, np.ndarray]]) -> dict[float, dict[str, float]]:
        out = {}
        for d in distances_m:
            r: dict[str, list[float]] = {k: [] for k in ("yaw", "along", "lat", "z", "tilt")}
            for T, G in pairs:
                dist = np.r_[0, np.cumsum(np.linalg.norm(np.diff(G[:, :3, 3], axis=0), axis=1))]
                for i in range(len(T)):
                    j = int(np.searchsorted(dist, dist[i] + d))
                    if j >= len(T):
                        break
                    Re, Rg = inv_T(T[i]) @ T[j], inv_T(G[i]) @ G[j]
                    eul = Rotation.from_matrix((inv_T(Rg) @ Re)[:3, :3]).as_euler("xyz")
                    r["yaw"].append(np.degrees(eul[2]))
                    r["tilt"].append(np.degrees(np.hypot(eul[0], eul[1])))
                    dt = Re[:3, 3] - Rg[:3, 3]
                    u = Rg[:2, 3] / max(np.linalg.norm(Rg[:2, 3]), 1e-9)
                    r["along"].append(dt[0] * u[0] + dt[1] * u[1])
                    r["lat"].append(-dt[0] * u[1] + dt[1] * u[0])
                    r["z"].append(dt[2])
            if r["yaw"]:
                out[d] = {"pairs": float(len(r["yaw"])), "yaw_std_deg": float(np.std(r["yaw"])),
                          "along_mean_m": float(np.mean(r["along"])), "along_std_m": float(np.std(r["along"])),
                          "lateral_std_m": float(np.std(r["lat"])), "vertical_std_m": float(np.std(r["z"])),
                          "tilt_median_deg": float(np.median(r["tilt"]))}
        return out

    gt = load_ground_truth(bags)
    agent, names = [], []
    for f in sorted((merged / "odometry").glob("*.tum")):
        if f.stem.split("#")[0] not in gt.segments:  # (a piece "seg_02#1" reads seg_02's truth)
            continue
        st, T = read_tum(f)
        agent.append((T, gt.poses_at(f.stem, st)))
        names.append(f.stem)
    if not agent:
        raise SystemExit(f"{merged / 'odometry'}: no odometry of {bags}'s segments")
    scen = build_scenario(gt.preset, gt.seed)
    model = get_lidar_model(gt.lidar)
    model_pairs = []
    for rep in range(4):
        for i, name in enumerate(scen.names):
            if name not in {n.split("#")[0] for n in names}:
                continue
            T = scen.trajectories[i].poses(scen.scan_times(i, model))
            G = T[keyframe_indices(T, 5.0)]
            model_pairs.append((drift_poses(G, OdometryDriftConfig(), np.random.default_rng([rep, i])), G))
    a, m = stats(agent), stats(model_pairs)
    keys = [k for k in next(iter(a.values())) if k != "pairs"]
    lines = [f"{gt.preset} seed {gt.seed}, {len(names)} segments ({', '.join(names)}): the agent's odometry "
             f"({merged}) against the model's (four draws)", "",
             "| d [m] | pairs | " + " | ".join(f"{k} agent / model" for k in keys) + " |",
             "|---" * (len(keys) + 2) + "|"]
    for d in a:
        lines.append(f"| {d:g} | {a[d]['pairs']:.0f} | "
                     + " | ".join(f"{a[d][k]:.3f} / {m[d][k]:.3f}" for k in keys) + " |")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="city")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--lidar", default="", help="LiDAR model (default: the preset's)")
    ap.add_argument("--work", type=Path, help="folder of the keyframe cache and city_scale.json")
    ap.add_argument("--segments", default="", help="comma-separated segment names (default: all, or --max-km)")
    ap.add_argument("--max-km", type=float, default=0.0, help="the plan's first segments up to this many km")
    ap.add_argument("--jobs", type=int, default=1, help="generation processes")
    ap.add_argument("--generate-only", action="store_true", help="generate (and cache) the keyframes, no merge")
    ap.add_argument("--drift-seed", type=int, default=-1,
                    help=">= 0: draw the odometry drift and start frames again with this seed (no ray casting)")
    ap.add_argument("--drift-scale", type=float, default=1.0,
                    help="every odometry drift figure times this (0: exact odometry; a diagnostic)")
    ap.add_argument("--robots", type=int, default=10)
    ap.add_argument("--order-seed", type=int, default=0)
    ap.add_argument("--update-every", type=int, default=200, help="keyframes between updates (not --live-rate)")
    ap.add_argument("--live-rate", action="store_true", help="keyframes at the fleet's real-time rate (wall clock)")
    ap.add_argument("--rate", type=float, default=1.0, help="--live-rate: fleet seconds per wall second")
    ap.add_argument("--update-period-s", type=float, default=1.0, help="--live-rate: update period (wall)")
    ap.add_argument("--verify-budget-s", type=float, default=None,
                    help="registration budget per update but the final ones (default: config/server.yaml's "
                         "update_verify_budget_s with --live-rate, else 0 = none)")
    ap.add_argument("--store", default="WORK/server.sqlite",
                    help="the server's SQLite store, made afresh (sub-maps on disk, as a deployed server's "
                         "store_path); '': in memory, the sub-maps in its RSS")
    ap.add_argument("--profile-at", type=int, default=0, help="cProfile the first update at this many keyframes")
    ap.add_argument("--compare-full", type=Path, default=None,
                    help="report.json of the full pipeline on the same preset/seed (automerge merge --ground-truth)")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.NAME=VALUE",
                    help="override a server parameter of config/server.yaml, repeatable "
                         "(clustering.merge_back_ratio=0.1; a diagnostic, printed with the table)")
    ap.add_argument("--plots", default=str(ROOT / "docs" / "city_scale"), help="plot file prefix ('': none)")
    ap.add_argument("--calibration", action="store_true",
                    help="print the drift model against the agent's odometry (--calibration-bags, "
                         "--calibration-merged), exit")
    ap.add_argument("--calibration-bags", type=Path, default=Path("/tmp/lvo/data/demo_seed1"),
                    help="--calibration: an `automerge sim` output (default /tmp/lvo/data/demo_seed1)")
    ap.add_argument("--calibration-merged", type=Path, default=Path("/tmp/lvo/offline"),
                    help="--calibration: `automerge merge --out` of those bags (default /tmp/lvo/offline)")
    args = ap.parse_args()
    if args.calibration:
        print(calibration(args.calibration_bags, args.calibration_merged))
        return 0
    if args.work is None:
        ap.error("--work is required")
    args.work.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    data = load_dataset(args.preset, args.seed, args.work, lidar=args.lidar,
                        segments=[s for s in args.segments.split(",") if s], max_km=args.max_km, jobs=args.jobs,
                        drift_seed=args.drift_seed, drift_scale=args.drift_scale)
    print(f"{len(data.names)} segments, {data.length_m / 1000:.1f} km, {data.num_keyframes} keyframes; "
          f"generation {data.generation_s:.0f} s", flush=True)
    if args.generate_only:
        return 0
    from automerge_core.config import with_overrides
    from automerge_core.node_config import load_node_parameters

    server_config, server_node_config = load_node_parameters(ROOT / "config" / "server.yaml", "automerge_server")
    server_config = with_overrides(server_config, args.set)
    budget_s = args.verify_budget_s
    if budget_s is None:
        budget_s = server_node_config.update_verify_budget_s if args.live_rate else 0.0
    res = run_city(data, robots=args.robots, order_seed=args.order_seed, update_every=args.update_every,
                   live_rate=args.live_rate, rate=args.rate, update_period_s=args.update_period_s,
                   profile_at=args.profile_at, verify_budget_s=budget_s, server_config=server_config,
                   store_path=Path(args.store.replace("WORK", str(args.work))) if args.store else None,
                   progress_file=args.work / ("city_scale" + ("_live" if args.live_rate else "") + "_progress.json"))
    res["total_s"] = time.perf_counter() - t0
    res["command"] = " ".join(sys.argv)
    res["overrides"] = list(args.set)
    full = full_pipeline_figures(args.compare_full) if args.compare_full else None
    res["full_pipeline"] = full
    print(markdown(res, full))
    print(f"\ntotal wall time {res['total_s']:.0f} s")
    if res["profile"]:
        print("\n" + res["profile"])
    if args.plots:
        prefix = Path(args.plots)
        for p in [*plot(res, prefix), plot_map(data, res, prefix)]:
            print(f"wrote {p}")
    name = "city_scale" + ("_live" if args.live_rate else "") + ".json"
    (args.work / name).write_text(json.dumps(res, indent=1, default=lambda o: o if not isinstance(o, np.generic)
                                             else o.item()))
    print(f"wrote {args.work / name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
