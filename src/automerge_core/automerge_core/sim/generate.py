"""Scenario building (world + routes + trajectories) and dataset writing.

`build_scenario(preset, seed)` is pure computation (no files); `sweeps()`
yields the simulated scans of one segment; `generate_dataset()` writes the
per-segment bags, the ground truth and optionally a KITTI export.
"""

from __future__ import annotations

import json
import logging
import shutil
import time
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from automerge_core.errors import AutoMergeError, InputError
from automerge_core.geometry import inv_T
from automerge_core.sim.ground_truth import GroundTruth, load_ground_truth, write_tum
from automerge_core.sim.lidar import LidarModel, RayCaster, Sweep, get_lidar_model
from automerge_core.sim.motion import VehicleTrajectory, simulate_imu, true_imu
from automerge_core.sim.presets import SimPreset, get_preset
from automerge_core.sim.routes import (Route, measure_overlaps, overlap_route, random_walk, route_polyline,
                                       straight_route)
from automerge_core.sim.world import World, generate_world

__all__ = ["Scenario", "build_scenario", "sweeps", "cast_sweep", "generate_dataset", "START_EPOCH_NS"]

log = logging.getLogger(__name__)

START_EPOCH_NS = 1_700_000_000 * 1_000_000_000
_SEGMENT_GAP_NS = 3_600 * 1_000_000_000


@dataclass
class Scenario:
    """Everything but the sensor data: the world, each segment's route, path and trajectory."""

    preset: SimPreset
    seed: int
    world: World
    names: list[str]
    routes: list[Route]
    paths: dict[str, np.ndarray]  # name -> (K, 2) world xy, 1 m spacing
    trajectories: list[VehicleTrajectory]
    overlaps: list[dict]

    def scan_times(self, i: int, model: LidarModel) -> np.ndarray:
        """Sweep start times [s since the segment start] of segment i."""
        n = int(np.floor((self.trajectories[i].duration_s - model.period_s) / model.period_s)) + 1
        return np.arange(max(n, 0)) * model.period_s

    def start_stamp_ns(self, i: int) -> int:
        return START_EPOCH_NS + i * _SEGMENT_GAP_NS + int(np.random.default_rng([self.seed, 4, i]).integers(10**9))


def _overlap_length(paths: dict[str, np.ndarray], name: str) -> float:
    others = {k: v for k, v in paths.items() if k != name}
    if not others:
        return 0.0
    res = measure_overlaps({name: paths[name], **others}, min_length_m=0.0)
    return sum(o["length_m"] for o in res if name in (o["a"], o["b"]))


def build_scenario(preset: SimPreset | str, seed: int, max_tries: int = 40) -> Scenario:
    """World, routes and trajectories of `preset` for `seed` (deterministic)."""
    if isinstance(preset, str):
        preset = get_preset(preset)
    world = generate_world(preset.city, seed)
    graph = world.graph
    plan = preset.segment_plan(seed)
    names = [f"seg_{i:02d}" for i in range(len(plan))]
    routes: list[Route] = []
    paths: dict[str, np.ndarray] = {}
    isolated_edges: set[int] = set()
    lo, hi = preset.lane_offset_range_m
    for i, spec in enumerate(plan):
        rng = np.random.default_rng([seed, 2, i])
        lane = float(rng.uniform(lo, hi))
        kind = spec[0]
        if kind == "walk":
            route = random_walk(graph, spec[1], rng, lane, avoid=isolated_edges)
        elif kind == "overlap":
            _, ref, ov, before, after, direction = spec
            if ref >= i:
                raise AutoMergeError(f"segment {i} overlaps a later segment {ref}")
            route = overlap_route(graph, routes[ref], ov, before, after, direction == "reverse", rng, lane)
        elif kind == "straight":
            _, x_m, y_m, heading_deg, length, trim = spec
            route = straight_route(graph, (x_m, y_m), float(np.radians(heading_deg)), length, lane, trim)
        elif kind == "isolated":
            used = {e for r in routes for e, _ in r.steps}
            best, best_len = None, np.inf
            for _ in range(max_tries):
                cand = random_walk(graph, spec[1], rng, lane, avoid=used)
                length = _overlap_length({**paths, names[i]: route_polyline(graph, cand)}, names[i])
                if length < best_len:
                    best, best_len = cand, length
                if length == 0.0:
                    break
            if best_len > 0:
                log.warning("segment %s: no fully isolated route found (overlap %.0f m)", names[i], best_len)
            route = best  # type: ignore[assignment]
            isolated_edges |= {e for e, _ in route.steps}
        else:
            raise AutoMergeError(f"unknown segment spec {spec!r}")
        routes.append(route)
        paths[names[i]] = route_polyline(graph, route)
    trajectories = [VehicleTrajectory(paths[n], world.terrain, preset.motion, np.random.default_rng([seed, 5, i]))
                    for i, n in enumerate(names)]
    # Overlaps measured on the driven (smoothed) paths.
    driven = {}
    for n, tr in zip(names, trajectories):
        t = np.linspace(0, tr.duration_s, max(int(tr.length_m), 4))
        driven[n] = tr.poses(t)[:, :2, 3]
    overlaps = measure_overlaps(driven, spacing_m=float(np.mean([tr.length_m / max(int(tr.length_m) - 1, 1)
                                                                  for tr in trajectories])))
    return Scenario(preset, seed, world, names, routes, paths, trajectories, overlaps)


def sweeps(scenario: Scenario, i: int, model: LidarModel, caster: RayCaster | None = None,
           ) -> Iterator[tuple[float, Sweep, np.ndarray]]:
    """(t_s since segment start, sweep, T_world_lidar at the sweep start) for segment i."""
    caster = caster or RayCaster(scenario.world, model)
    for k, t in enumerate(scenario.scan_times(i, model)):
        sweep, T = cast_sweep(scenario, i, k, caster)
        yield float(t), sweep, T


def cast_sweep(scenario: Scenario, i: int, k: int, caster: RayCaster) -> tuple[Sweep, np.ndarray]:
    """Sweep k of segment i (deterministic: its own noise seed) and T_world_lidar at its start."""
    t = scenario.scan_times(i, caster.model)[k]
    T_cols = scenario.trajectories[i].poses(t + caster.col_times)
    return caster.cast(T_cols, np.random.default_rng([scenario.seed, 3, i, k])), T_cols[0]


def _params(preset: SimPreset, model: LidarModel, seed: int) -> dict:
    plan = [list(spec) for spec in preset.segment_plan(seed)]
    return {"city": asdict(preset.city), "motion": asdict(preset.motion), "imu": asdict(preset.imu),
            "lidar_model": asdict(model), "lane_offset_range_m": list(preset.lane_offset_range_m),
            "plan": plan,
            "conventions": {
                "scan_stamp": "sweep start; points in the lidar frame at their own firing time (not deskewed)",
                "point_time": "seconds since the sweep start (column firing time)",
                "scan_log_time": "stamp + sweep period (published when the sweep is complete)",
                "ground_truth_odom": "lidar pose at the scan stamp in the segment frame (identity at scan 0)",
                "imu": "lidar frame, specific force incl. gravity, no orientation (covariance[0] = -1)",
            }}


def generate_dataset(out_dir: str | Path, preset: SimPreset | str, seed: int, *, lidar: str | None = None,
                     storage: str = "sqlite3", kitti: bool = False, overwrite: bool = False,
                     progress: bool = True, segments: Sequence[str] | None = None) -> GroundTruth:
    """Write DIR/<segment>/ (rosbag2), DIR/ground_truth.json, DIR/ground_truth/<segment>.tum
    and, with `kitti`, DIR/kitti/<segment>/ (velodyne/*.bin + poses.txt).

    ``segments``: only these of the preset's segments (names as ``build_scenario`` gives
    them, seg_00, seg_01, ...), byte for byte as in the whole dataset (every segment's
    noise has its own seed); the ground truth then lists those segments and the overlaps
    among them. A part of a large preset (the city's 110 km) for the full agent pipeline.
    None: every segment.
    """
    from tqdm import tqdm

    from automerge_core.io.rosbag import BagWriter

    if isinstance(preset, str):
        preset = get_preset(preset)
    model = get_lidar_model(lidar or preset.lidar)
    t0 = time.perf_counter()
    scen = build_scenario(preset, seed)  # seconds, no ray casting: the names before any file is touched
    chosen = list(range(len(scen.names)))
    if segments is not None:
        wanted = set(segments)
        unknown = sorted(wanted - set(scen.names))
        if unknown or not wanted:
            raise InputError(f"segments {', '.join(unknown) or '(none)'} are not in preset {preset.name!r} "
                             f"(seed {seed}): it has {scen.names[0]}..{scen.names[-1]}")
        chosen = [i for i, name in enumerate(scen.names) if name in wanted]
    out = Path(out_dir)
    if out.exists() and any(out.iterdir()):
        if not overwrite:
            raise InputError(f"{out} exists and is not empty (use overwrite)")
        if not (out / "ground_truth.json").is_file():
            raise InputError(f"{out} is not a simulator output (no ground_truth.json): not overwriting it")
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "ground_truth").mkdir()
    log.info("scenario %s seed %d: %d segments, %.1f km, %d objects (%.1fs)", preset.name, seed,
             len(scen.names), sum(t.length_m for t in scen.trajectories) / 1000, len(scen.world.objects),
             time.perf_counter() - t0)
    caster = RayCaster(scen.world, model)
    total = sum(len(scen.scan_times(i, model)) for i in chosen)
    bar = tqdm(total=total, unit="scan", desc=f"sim {preset.name}", disable=not progress)
    seg_entries = []
    plan = preset.segment_plan(seed)
    period_ns = int(round(model.period_s * 1e9))
    for i in chosen:
        name = scen.names[i]
        traj = scen.trajectories[i]
        times = scen.scan_times(i, model)
        start_ns = scen.start_stamp_ns(i)
        T_world_odom = traj.poses(np.array([0.0]))[0]
        T_odom_world = inv_T(T_world_odom)
        imu_dt = 1.0 / preset.imu.rate_hz
        imu_t = np.arange(0.0, times[-1] + model.period_s + 1e-9, imu_dt)
        if not preset.with_imu:  # (simulated all the same: the other channels' noise stays as it was)
            imu_t = imu_t[:0]
        acc, gyr = simulate_imu(traj, imu_t, preset.imu, np.random.default_rng([seed, 6, i])) if len(imu_t) \
            else (np.zeros((0, 3)), np.zeros((0, 3)))
        imu_ns = start_ns + np.round(imu_t * 1e9).astype(np.int64)
        # Body-frame velocities for the odometry twist.
        h = 1e-3
        Tm, Tp = traj.poses(times - h), traj.poses(times + h)
        v_w = (Tp[:, :3, 3] - Tm[:, :3, 3]) / (2 * h)
        _, w_b = true_imu(traj, times)
        stamps, poses = [], []
        j = 0
        kitti_points: list[np.ndarray] = []
        kitti_refl: list[np.ndarray] = []
        kitti_poses: list[np.ndarray] = []
        with BagWriter(out / name, storage=storage) as bag:
            for k, (t, sweep, T_wl) in enumerate(sweeps(scen, i, model, caster)):
                stamp = start_ns + int(round(t * 1e9))
                log_ns = stamp + period_ns  # published when the sweep is complete
                while j < len(imu_t) and imu_ns[j] <= log_ns:
                    bag.write_imu("/imu", int(imu_ns[j]), "lidar", acc[j], gyr[j],
                                  accel_var=preset.imu.accel_noise_mps2**2, gyro_var=preset.imu.gyro_noise_radps**2)
                    j += 1
                bag.write_pointcloud("/points", stamp, "lidar", sweep.points,
                                     {"intensity": sweep.intensity, "time": sweep.time, "ring": sweep.ring},
                                     log_ns=log_ns)
                T_ol = T_odom_world @ T_wl
                bag.write_odometry("/ground_truth/odom", stamp, "odom", "lidar", T_ol,
                                   T_wl[:3, :3].T @ v_w[k], w_b[k], log_ns=log_ns)
                stamps.append(stamp)
                poses.append(T_wl)
                if kitti:
                    kitti_points.append(sweep.points)
                    kitti_refl.append(sweep.intensity / 255.0)
                    kitti_poses.append(T_ol)
                bar.update(1)
            while j < len(imu_t):
                bag.write_imu("/imu", int(imu_ns[j]), "lidar", acc[j], gyr[j],
                              accel_var=preset.imu.accel_noise_mps2**2, gyro_var=preset.imu.gyro_noise_radps**2)
                j += 1
        poses_a = np.stack(poses)
        write_tum(out / "ground_truth" / f"{name}.tum", np.asarray(stamps), poses_a)
        if kitti:
            from automerge_core.io.kitti import write_kitti_sequence

            # KITTI convention: poses in the sequence's own frame (identity at the first scan).
            write_kitti_sequence(out / "kitti" / name, kitti_points, np.stack(kitti_poses),
                                 stamps_ns=np.asarray(stamps) - stamps[0], intensity_list=kitti_refl)
        seg_entries.append({
            "name": name,
            "T_world_odom": T_world_odom.tolist(),
            "length_m": round(float(traj.length_m), 2),
            "num_scans": len(stamps),
            "start_stamp_ns": int(stamps[0]),
            "end_stamp_ns": int(stamps[-1]),
            "lane_offset_m": round(scen.routes[i].lane_offset_m, 3),
            "plan": list(plan[i]),
        })
    bar.close()
    written = {scen.names[i] for i in chosen}
    gt = {"preset": preset.name, "seed": int(seed), "lidar": model.name, "params": _params(preset, model, seed),
          "segments": seg_entries,
          "overlaps": [o for o in scen.overlaps if {o["a"], o["b"]} <= written]}
    (out / "ground_truth.json").write_text(json.dumps(gt, indent=1))
    log.info("wrote %s: %d scans in %.1fs", out, total, time.perf_counter() - t0)
    return load_ground_truth(out)
