"""Sub-maps for training and evaluating place descriptors, built from ground truth.

The agent pipeline builds its sub-maps from odometry; for training and
evaluation the descriptor needs the same kind of cloud at known places, without
waiting for (or depending on) odometry. So here each segment's scans are put in
the world frame with the simulator's ground-truth poses (de-skewed with the
per-point times), accumulated and voxelized; a keyframe is taken every
``spacing_m`` of path, and its sub-map is the segment's points within
``radius_m`` (horizontally) of the keyframe, in the keyframe frame. The same
crop at any other pose gives the rotated/translated queries of the evaluation
protocol and the augmentations of training.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, TypedDict

import numpy as np

from automerge_core.errors import InputError
from automerge_core.geometry import inv_T

if TYPE_CHECKING:
    from scipy.spatial import cKDTree
    from tqdm import tqdm

    from automerge_core.sim.generate import Scenario
    from automerge_core.sim.lidar import RayCaster

__all__ = [
    "TrainingSubmapConfig",
    "SegmentMap",
    "SubmapSet",
    "voxel_downsample",
    "keyframe_indices",
    "build_segment_map",
    "load_sim_submaps",
    "simulate_submaps",
    "simulate_segment_map",
]

log = logging.getLogger(__name__)


@dataclass
class TrainingSubmapConfig:
    """How sub-maps are cut from ground-truth-aligned scans.

    spacing_m: path length between keyframes [m].
    radius_m: horizontal radius of a sub-map around its keyframe [m].
    voxel_m: voxel size of the accumulated map and of the sub-maps [m].
    scan_stride: use every n-th scan of a segment.
    max_scan_range_m: points of a scan farther than this are dropped [m].
    drift_tilt_deg, drift_yaw_deg, drift_z_m: odometry-like pose errors of the
        sweeps (:func:`simulate_submaps` only; 0: exact poses). Each sweep is
        accumulated with a roll/pitch, yaw and vertical error drawn from a
        stationary random process (Ornstein-Uhlenbeck along the path) of these
        standard deviations and correlation length ``drift_length_m``, as an
        odometry held level by gravity drifts, so sub-maps are blurred the way
        the agent's are (the keyframe poses stay exact).
    """

    spacing_m: float = 5.0
    radius_m: float = 50.0
    voxel_m: float = 0.5
    scan_stride: int = 4
    max_scan_range_m: float = 80.0
    drift_tilt_deg: float = 0.0
    drift_yaw_deg: float = 0.0
    drift_z_m: float = 0.0
    drift_length_m: float = 30.0


# About the drift of an agent's odometry whose roll and pitch come from KISS-ICP (an agent
# without an IMU) on the simulated VLP-16 drives: its sub-maps are blurred the way the
# agent's were before the gyro carried the tilt (bench/eval_place_agent.py; the measured
# drift: docs/results.md, "Place recognition on the agent's sub-maps").
class DriftFields(TypedDict):
    """The drift fields of :class:`TrainingSubmapConfig` (``TrainingSubmapConfig(**drift)``)."""

    drift_tilt_deg: float
    drift_yaw_deg: float
    drift_z_m: float


ODOMETRY_DRIFT: DriftFields = {"drift_tilt_deg": 1.0, "drift_yaw_deg": 0.5, "drift_z_m": 0.4}


def _drift_poses(path_m: np.ndarray, cfg: TrainingSubmapConfig,
                 rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(n, 4, 4) rotation errors (right-multiplied: about the sensor) and (n,) vertical
    errors [m] at the sweeps' path distances: an Ornstein-Uhlenbeck process per axis."""
    from scipy.spatial.transform import Rotation

    sig = np.array([np.deg2rad(cfg.drift_tilt_deg)] * 2 + [np.deg2rad(cfg.drift_yaw_deg), cfg.drift_z_m])
    x = rng.normal(size=4) * sig
    out = np.zeros((len(path_m), 4))
    for k in range(len(path_m)):
        if k:
            a = np.exp(-max(path_m[k] - path_m[k - 1], 0.0) / cfg.drift_length_m)
            x = a * x + np.sqrt(1 - a * a) * sig * rng.normal(size=4)
        out[k] = x
    D = np.tile(np.eye(4), (len(path_m), 1, 1))
    D[:, :3, :3] = Rotation.from_euler("xyz", out[:, :3]).as_matrix()
    return D, out[:, 3]


def voxel_downsample(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """One point (the first) per occupied voxel, float32."""
    pts = np.asarray(points, dtype=np.float32)
    if len(pts) == 0:
        return pts.reshape(0, 3)
    keys = np.floor(pts[:, :3] / voxel_m).astype(np.int64)
    keys -= keys.min(axis=0)
    span = keys.max(axis=0) + 1
    flat = (keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2]
    _, first = np.unique(flat, return_index=True)
    return pts[np.sort(first), :3]


def keyframe_indices(T_world_lidar: np.ndarray, spacing_m: float) -> np.ndarray:
    """Indices of the poses where the path length crosses multiples of spacing_m (first pose included)."""
    xyz = T_world_lidar[:, :3, 3]
    dist = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xyz, axis=0), axis=1))])
    marks = np.floor(dist / spacing_m).astype(np.int64)
    return np.flatnonzero(np.concatenate([[True], marks[1:] != marks[:-1]]))


@dataclass
class SegmentMap:
    """One segment's accumulated map (world frame) and its keyframes."""

    name: str
    points_world: np.ndarray  # (M, 3) float32
    T_world_keyframe: np.ndarray  # (K, 4, 4)
    radius_m: float
    _tree: cKDTree = field(init=False, repr=False)  # of the points' x, y: built by __post_init__

    def __post_init__(self) -> None:
        from scipy.spatial import cKDTree

        self._tree = cKDTree(self.points_world[:, :2].astype(np.float64))

    def crop(self, T_world_center: np.ndarray) -> np.ndarray:
        """Points within radius_m (horizontally) of the pose, in that pose's frame, float32."""
        idx = self._tree.query_ball_point(T_world_center[:2, 3], self.radius_m)
        pts = self.points_world[np.asarray(idx, dtype=np.int64)].astype(np.float64)
        T = inv_T(T_world_center)
        return (pts @ T[:3, :3].T + T[:3, 3]).astype(np.float32)


@dataclass
class SubmapSet:
    """All keyframes of several segments: keyframe i belongs to segments[segment[i]].

    lidar: the sensor model the scans came from; world: an id of the world whose
    coordinates the keyframe poses are in (sets of the same world may be compared).
    """

    segments: list[SegmentMap]
    segment: np.ndarray  # (K,) int
    T_world_keyframe: np.ndarray  # (K, 4, 4)
    lidar: str = ""
    world: str = ""

    @classmethod
    def from_segments(cls, segments: list[SegmentMap], lidar: str = "", world: str = "") -> SubmapSet:
        seg = np.concatenate([np.full(len(s.T_world_keyframe), i) for i, s in enumerate(segments)])
        T = np.concatenate([s.T_world_keyframe for s in segments]) if segments else np.zeros((0, 4, 4))
        return cls(segments, seg.astype(np.int64), T, lidar, world)

    def __len__(self) -> int:
        return len(self.segment)

    def save(self, path: str | Path) -> None:
        """Write the set (segment maps and keyframe poses) to an .npz file."""
        arrays: dict[str, np.ndarray] = {
            "meta": np.array([self.lidar, self.world, str(self.segments[0].radius_m if self.segments else 50.0)]),
            "names": np.array([s.name for s in self.segments]),
        }
        for i, s in enumerate(self.segments):
            arrays[f"points_{i}"] = s.points_world
            arrays[f"T_{i}"] = s.T_world_keyframe
        np.savez(path, allow_pickle=True, **arrays)  # numpy's default, named: no array of **arrays can be it

    @classmethod
    def load(cls, path: str | Path) -> SubmapSet:
        """Read a set written by :meth:`save`."""
        with np.load(path) as z:
            lidar, world, radius = (str(x) for x in z["meta"])
            segs = [SegmentMap(str(n), z[f"points_{i}"], z[f"T_{i}"], float(radius))
                    for i, n in enumerate(z["names"])]
        return cls.from_segments(segs, lidar, world)

    @property
    def positions(self) -> np.ndarray:
        return self.T_world_keyframe[:, :3, 3]

    def cloud(self, i: int, T_keyframe_query: np.ndarray | None = None) -> np.ndarray:
        """Sub-map of keyframe i, or of the pose T_world_keyframe[i] @ T_keyframe_query."""
        T = self.T_world_keyframe[i]
        if T_keyframe_query is not None:
            T = T @ T_keyframe_query
        return self.segments[self.segment[i]].crop(T)



def _deskew(points: np.ndarray, times_s: np.ndarray | None, T_rel: np.ndarray, dt_s: float) -> np.ndarray:
    """Points of a sweep moved to the sweep-start frame (first-order motion over the sweep)."""
    if times_s is None or dt_s <= 0:
        return points
    from scipy.spatial.transform import Rotation

    f = (np.asarray(times_s, dtype=np.float64) / dt_s)[:, None]
    w = Rotation.from_matrix(T_rel[:3, :3]).as_rotvec()
    return points + f * (np.cross(w, points) + T_rel[:3, 3])


def build_segment_map(
    name: str,
    T_world_lidar: np.ndarray,
    stamps_s: np.ndarray,
    scans: Iterable[tuple[int, np.ndarray, np.ndarray | None]],
    cfg: TrainingSubmapConfig,
) -> SegmentMap:
    """Accumulate a segment: scans are (pose index, points (N, 3) sensor frame, times_s or None)."""
    chunks: list[np.ndarray] = []
    merged = np.zeros((0, 3), dtype=np.float32)
    for count, (k, pts, times) in enumerate(scans):
        pts = np.asarray(pts, dtype=np.float64)[:, :3]
        r = np.linalg.norm(pts, axis=1)
        keep = np.isfinite(r) & (r < cfg.max_scan_range_m)
        pts = pts[keep]
        times = None if times is None else np.asarray(times)[keep]
        if k + 1 < len(T_world_lidar):
            T_rel = inv_T(T_world_lidar[k]) @ T_world_lidar[k + 1]
            pts = _deskew(pts, times, T_rel, float(stamps_s[k + 1] - stamps_s[k]))
        T = T_world_lidar[k]
        chunks.append(voxel_downsample(pts @ T[:3, :3].T + T[:3, 3], cfg.voxel_m))
        if count % 50 == 49:
            merged = voxel_downsample(np.concatenate([merged, *chunks]), cfg.voxel_m)
            chunks = []
    merged = voxel_downsample(np.concatenate([merged, *chunks]), cfg.voxel_m)
    kf = keyframe_indices(T_world_lidar, cfg.spacing_m)
    return SegmentMap(name, merged, T_world_lidar[kf].copy(), cfg.radius_m)


def load_sim_submaps(
    sim_dir: str | Path,
    cfg: TrainingSubmapConfig | None = None,
    *,
    segments: list[str] | None = None,
    progress: bool = True,
) -> SubmapSet:
    """Sub-maps of a simulator output directory (``automerge sim --out DIR``)."""
    from automerge_core.io.rosbag import iter_sensor_data
    from automerge_core.sim import load_ground_truth
    from automerge_core.types import Scan

    cfg = cfg or TrainingSubmapConfig()
    sim_dir = Path(sim_dir)
    gt = load_ground_truth(sim_dir)
    names = segments if segments is not None else list(gt.segments)
    maps = []
    iterator: Iterable[str] = names
    if progress:
        from tqdm import tqdm

        iterator = tqdm(names, desc=f"sub-maps {sim_dir.name}", unit="segment")
    for name in iterator:
        stamps_ns, T_world_lidar = gt.poses(name)
        index = {int(s): i for i, s in enumerate(stamps_ns)}

        def scans(name: str = name, index: dict = index):
            n = 0
            for item in iter_sensor_data(sim_dir / name):
                if not isinstance(item, Scan):
                    continue
                k = index.get(int(item.stamp_ns))
                if k is None:
                    continue
                if n % cfg.scan_stride == 0:
                    yield k, item.points, item.times_s
                n += 1

        seg = build_segment_map(name, T_world_lidar, np.asarray(stamps_ns) * 1e-9, scans(), cfg)
        if len(seg.points_world) == 0:
            raise InputError(f"segment {name}: no points")
        maps.append(seg)
    return SubmapSet.from_segments(maps, str(getattr(gt, "lidar", "")), _world_id(gt))


def _world_id(gt: object) -> str:
    """Same preset and seed -> same world (whatever the LiDAR)."""
    return f"{getattr(gt, 'preset', '')}:{getattr(gt, 'seed', '')}"


def simulate_submaps(
    preset: str,
    seed: int,
    lidar: str,
    cfg: TrainingSubmapConfig | None = None,
    *,
    segments: list[str] | None = None,
    progress: bool = True,
) -> SubmapSet:
    """Sub-maps straight from the simulator, without writing bags.

    Same data as ``automerge sim --preset PRESET --seed SEED`` with that LiDAR model
    followed by :func:`load_sim_submaps`, but only every ``scan_stride``-th sweep is
    ray cast, and every point is put in the world frame with the exact pose of its
    azimuth column (no de-skew approximation). This is what training and the
    evaluation use: a few km of sub-maps in minutes on a CPU.
    """
    from automerge_core.sim.generate import build_scenario
    from automerge_core.sim.lidar import RayCaster, get_lidar_model
    from automerge_core.sim.presets import get_preset

    cfg = cfg or TrainingSubmapConfig()
    scen = build_scenario(get_preset(preset), seed)
    model = get_lidar_model(lidar)
    caster = RayCaster(scen.world, model)
    chosen = [i for i, n in enumerate(scen.names) if segments is None or n in segments]
    total = sum(len(scen.scan_times(i, model)[:: cfg.scan_stride]) for i in chosen)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=total, desc=f"sim {preset}:{seed} {lidar}", unit="sweep")
    maps = [simulate_segment_map(scen, i, caster, cfg, bar=bar) for i in chosen]
    if bar is not None:
        bar.close()
    return SubmapSet.from_segments(maps, lidar, f"{preset}:{seed}")


def simulate_segment_map(scen: Scenario, i: int, caster: RayCaster, cfg: TrainingSubmapConfig, *,
                         bar: tqdm | None = None) -> SegmentMap:
    """Segment ``i`` of a scenario accumulated in the world frame from every ``scan_stride``-th
    sweep (see :func:`simulate_submaps`; the same noise and drift seeds), with keyframes at
    :func:`keyframe_indices`. ``bar``: a progress bar advanced by one per sweep cast.

    Also what :mod:`automerge_core.sim.keyframes` cuts the agents' keyframe-level output from
    (one scenario, many segments: the scenario is built once)."""
    seed = scen.seed
    col_times = np.asarray(caster.col_times, dtype=np.float64)
    traj = scen.trajectories[i]
    times = scen.scan_times(i, caster.model)
    chunks: list[np.ndarray] = []
    merged = np.zeros((0, 3), dtype=np.float32)
    sweeps = range(0, len(times), cfg.scan_stride)
    drifting = cfg.drift_tilt_deg > 0 or cfg.drift_yaw_deg > 0 or cfg.drift_z_m > 0
    if drifting:
        xyz = traj.poses(times[list(sweeps)])[:, :3, 3]
        path = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xyz, axis=0), axis=1))])
        D, dz = _drift_poses(path, cfg, np.random.default_rng([seed, 5, i]))
    for n, k in enumerate(sweeps):
        T_cols = traj.poses(times[k] + col_times)
        sweep = caster.cast(T_cols, np.random.default_rng([seed, 3, i, k]))
        if drifting:  # cast from the true poses, accumulated with the erring ones
            T_cols = T_cols @ D[n]
            T_cols[:, 2, 3] += dz[n]
        pts = np.asarray(sweep.points, dtype=np.float64)
        t = np.asarray(sweep.time, dtype=np.float64)
        keep = np.linalg.norm(pts, axis=1) < cfg.max_scan_range_m
        pts, t = pts[keep], t[keep]
        col = np.clip(np.searchsorted(col_times, t), 1, len(col_times) - 1)
        col -= (t - col_times[col - 1]) < (col_times[col] - t)
        world = np.einsum("nij,nj->ni", T_cols[col, :3, :3], pts) + T_cols[col, :3, 3]
        chunks.append(voxel_downsample(world, cfg.voxel_m))
        if len(chunks) >= 50:
            merged = voxel_downsample(np.concatenate([merged, *chunks]), cfg.voxel_m)
            chunks = []
        if bar is not None:
            bar.update(1)
    merged = voxel_downsample(np.concatenate([merged, *chunks]), cfg.voxel_m)
    T_scans = traj.poses(times)
    kf = keyframe_indices(T_scans, cfg.spacing_m)
    return SegmentMap(scen.names[i], merged, T_scans[kf].copy(), cfg.radius_m)
