"""The agents' output at keyframe level, straight from the simulator (no bags, no KISS-ICP).

The full agent pipeline (KISS-ICP on every scan) runs at about 2x real time on a CPU core,
too slow for the city preset's 110 km on a small machine. What the merge server sees of an
agent is only its keyframes: pose in the segment's odometry frame, path length, descriptor,
yaw hint, and the downsampled sub-maps it asks for. This module makes those directly:

- sub-maps: the segment's sweeps ray cast with the preset's LiDAR model, accumulated
  (:func:`automerge_core.descriptor.dataset.simulate_segment_map`, every ``scan_stride``-th
  sweep, with the odometry-like blur of the drift fields of
  :class:`~automerge_core.descriptor.dataset.TrainingSubmapConfig`) and cut at each keyframe
  with the agent's radius, range limit and voxel size (``AgentConfig().submap``: 50 m,
  100 m, 0.5 m voxel centroids ordered by voxel key, as the agent's dense map gives them);
  the wire copy is the agent's own (:meth:`~automerge_core.agent.submap.SubmapBuilder.wire_copy`:
  1 m voxels, at most 8,000 points);
- keyframes: the agent's selector (:class:`~automerge_core.agent.submap.KeyframeSelector`,
  the scan closest to every 5 m of path), the descriptor of the agent's config (registry
  name ``AgentConfig().descriptor.model``, computed in the travel frame as the agent does),
  the principal-direction yaw hint;
- poses: the true keyframe poses made to drift like the agent's odometry
  (:class:`OdometryDriftConfig`, calibrated on the agent's measured drift) and put in a
  random odometry frame per segment (an unknown start, as a robot has);
- sending time: a keyframe goes out once the vehicle is ``submap.extract_after_m`` past it
  (or at the segment's end), as the agent's sub-map extraction releases it.

Pure (no rclpy), deterministic per (preset, seed, segment, config).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from automerge_core.agent.pipeline import AgentConfig
from automerge_core.agent.submap import KeyframeSelector, SubmapBuilder, voxel_downsample
from automerge_core.descriptor.dataset import TrainingSubmapConfig, simulate_segment_map
from automerge_core.geometry import principal_yaw, rot_z
from automerge_core.types import Keyframe

if TYPE_CHECKING:
    from tqdm import tqdm

    from automerge_core.descriptor import Descriptor
    from automerge_core.sim.generate import Scenario
    from automerge_core.sim.lidar import RayCaster

__all__ = ["OdometryDriftConfig", "KeyframeSimConfig", "SegmentKeyframes", "drift_poses", "odometry_poses",
           "simulate_segment_keyframes"]


@dataclass
class OdometryDriftConfig:
    """Odometry drift of an agent (KISS-ICP with the gyro-carried, gravity-held tilt).

    Integrated along the true keyframe path: the estimated pose is
    ``Rz(yaw_err) @ R_true @ R_tilt_err`` and every step's body-frame translation is scaled
    by ``1 + scale`` and integrated with the estimated orientation, so yaw errors bend the
    path sideways and tilt errors lift it, as an odometry's do.

    yaw_rw_deg_per_sqrt_m: yaw error random walk [deg / sqrt(m)].
    yaw_white_deg: per-keyframe yaw jitter, not integrated [deg].
    tilt_deg, tilt_length_m: roll and pitch errors, each an Ornstein-Uhlenbeck process
        along the path of this standard deviation [deg] and correlation length [m] (the
        accelerometer holds the tilt to gravity with a 10 s constant: about 100 m).
    scale_mean, scale_std: per-segment relative path-length error (drawn once) [-].
    position_rw_m_per_sqrt_m: translation random walk per axis [m / sqrt(m)].
    position_white_m: per-keyframe position jitter per axis, not integrated [m].

    Calibration (2026-12-17): the full agent pipeline's keyframe poses on demo seed 1
    (the offline merge of bench/live_vs_offline.py, /tmp/lvo/offline/odometry/*.tum, VLP-16
    + IMU, 5 segments, 2.9 km) against the ground truth: over pairs of keyframes d metres
    apart, the relative pose error's std of yaw 0.07 / 0.10 / 0.16 / 0.20 deg, along-track
    mean +0.11 / +0.20 / +0.37 / +0.70 m (a +0.17 % path-length bias) and std 0.11 / 0.13 /
    0.14 / 0.24 m, lateral std 0.10 / 0.15 / 0.30 / 0.49 m, vertical std 0.36 / 0.66 / 0.87 /
    1.85 m, median relative tilt 0.36 / 0.47 / 0.50 / 0.56 deg at d = 50 / 100 / 200 / 400 m
    (0.07 deg, 0.06 m lateral, 0.08 m along and vertical at 10 m: the white parts). This
    model, on the same five trajectories (four draws each), gives yaw 0.09 / 0.10 / 0.12 /
    0.16 deg, along-track mean +0.12 / +0.21 / +0.34 / +0.50 m (the bias is set a little
    above the measured 0.17 %, since on curved paths a chord is shorter than the path) and
    std 0.09 / 0.11 / 0.16 / 0.27 m, lateral 0.10 / 0.14 / 0.25 / 0.45 m, vertical 0.23 /
    0.55 / 1.13 / 1.92 m, tilt 0.48 / 0.61 / 0.63 / 0.63 deg. The yaw walk is set from the
    lateral growth rather than the yaw std (which alone would want 0.010 deg/sqrt(m) and
    0.8 m lateral at 400 m); the vertical growth, near linear beyond 100 m, is the integral
    of the tilt process. ``python bench/city_scale.py --calibration`` prints both sides.
    """

    yaw_rw_deg_per_sqrt_m: float = 0.008
    yaw_white_deg: float = 0.05
    tilt_deg: float = 0.4
    tilt_length_m: float = 100.0
    scale_mean: float = 0.0022
    scale_std: float = 0.0005
    position_rw_m_per_sqrt_m: float = 0.005
    position_white_m: float = 0.05


@dataclass
class KeyframeSimConfig:
    """Keyframe-level simulation of an agent.

    agent: the agent's config (keyframe spacing, sub-map radius, voxel, range limit, wire
        copy, descriptor): what the generated keyframes match.
    lidar: LiDAR model name ("": the preset's).
    scan_stride: every n-th sweep is ray cast into the sub-maps (the agent maps every one;
        4 keeps 0.5 m voxels of a VLP-16 at 6-12 m/s filled, at a quarter of the cost).
    blur_tilt_deg, blur_yaw_deg, blur_z_m, blur_length_m: the odometry-like errors with
        which sweeps are accumulated (TrainingSubmapConfig's drift fields), from the same
        calibration over 50 m (the sub-map's extent): tilt 0.36 deg (median relative at
        50 m; 0.3 as a process std), yaw 0.10 deg, vertical 0.36 m between ends 50 m apart
        (0.2 m std of the process).
    drift: the keyframe poses' drift (:class:`OdometryDriftConfig`).
    start_offset_m: each segment's odometry frame is the world moved by a random rigid
        transform: a uniform yaw, x and y uniform within +-this [m], z within +-1 % of it.
    """

    agent: AgentConfig = field(default_factory=AgentConfig)
    lidar: str = ""
    scan_stride: int = 4
    blur_tilt_deg: float = 0.3
    blur_yaw_deg: float = 0.1
    blur_z_m: float = 0.2
    blur_length_m: float = 30.0
    drift: OdometryDriftConfig = field(default_factory=OdometryDriftConfig)
    start_offset_m: float = 1000.0

    def training(self) -> TrainingSubmapConfig:
        """The accumulation's config, with the agent's spacing, radius, voxel and range."""
        a = self.agent
        return TrainingSubmapConfig(spacing_m=a.keyframe.spacing_m, radius_m=a.submap.radius_m,
                                    voxel_m=a.submap.voxel_m, scan_stride=self.scan_stride,
                                    max_scan_range_m=a.submap.max_scan_range_m, drift_tilt_deg=self.blur_tilt_deg,
                                    drift_yaw_deg=self.blur_yaw_deg, drift_z_m=self.blur_z_m,
                                    drift_length_m=self.blur_length_m)

    def digest(self) -> str:
        """12 hex digits of the config (names caches: another config, other keyframes)."""
        return hashlib.sha256(json.dumps(asdict(self), sort_keys=True, default=str).encode()).hexdigest()[:12]


@dataclass
class SegmentKeyframes:
    """One segment's keyframes as its agent would send them (arrays, K keyframes).

    stamps_ns: scan stamps of the keyframes. T_odom_keyframe: drifted poses in the
    segment's odometry frame. T_world_keyframe: true poses (for scoring only).
    distance_m: path length at the keyframe (true). send_s: seconds after the segment's
    first scan at which the agent sends the keyframe. descriptors: (K, dim) float32.
    yaw_hint_rad: (K,). wire_points, wire_offsets: every keyframe's wire sub-map (float32,
    keyframe frame), keyframe k's rows wire_offsets[k]:wire_offsets[k + 1].
    submap_points: (K,) points of each full (0.5 m) sub-map. length_m, duration_s: the
    segment's true path length [m] and duration [s]. model: the descriptor's model id.
    """

    name: str
    model: str
    stamps_ns: np.ndarray
    T_odom_keyframe: np.ndarray
    T_world_keyframe: np.ndarray
    distance_m: np.ndarray
    send_s: np.ndarray
    descriptors: np.ndarray
    yaw_hint_rad: np.ndarray
    wire_points: np.ndarray
    wire_offsets: np.ndarray
    submap_points: np.ndarray
    length_m: float
    duration_s: float

    def __len__(self) -> int:
        return len(self.stamps_ns)

    def wire_submap(self, k: int) -> np.ndarray:
        """Keyframe k's wire sub-map (what the agent sends when the server asks)."""
        return np.asarray(self.wire_points[self.wire_offsets[k]: self.wire_offsets[k + 1]], dtype=np.float32)

    def keyframe(self, k: int) -> Keyframe:
        """Keyframe k as the server receives it (descriptor message: no sub-map)."""
        return Keyframe(segment_id=self.name, index=int(k), stamp_ns=int(self.stamps_ns[k]),
                        T_odom_keyframe=self.T_odom_keyframe[k].copy(), distance_m=float(self.distance_m[k]),
                        descriptor=self.descriptors[k].copy(), model=self.model,
                        yaw_hint_rad=float(self.yaw_hint_rad[k]))

    def save(self, path: str | Path) -> None:
        """PATH (.npz: everything but the wire sub-maps) and PATH with suffix .wire.npy (the
        wire sub-maps' points, read back memory-mapped: only the sub-maps asked for are read)."""
        path = Path(path)
        arrays = {k: getattr(self, k) for k in ("stamps_ns", "T_odom_keyframe", "T_world_keyframe", "distance_m",
                                                 "send_s", "descriptors", "yaw_hint_rad", "wire_offsets",
                                                 "submap_points")}
        meta = np.array([self.name, self.model, repr(self.length_m), repr(self.duration_s)])
        np.save(path.with_suffix(".wire.tmp.npy"), np.asarray(self.wire_points, dtype=np.float32))
        np.savez(path.with_suffix(".tmp.npz"), meta=meta, **arrays)
        path.with_suffix(".wire.tmp.npy").replace(path.with_suffix(".wire.npy"))
        path.with_suffix(".tmp.npz").replace(path)  # last: a killed run leaves no cache that looks whole

    @classmethod
    def load(cls, path: str | Path) -> SegmentKeyframes:
        """Read :meth:`save`'s files (the wire points memory-mapped)."""
        path = Path(path)
        with np.load(path) as z:
            name, model, length, duration = (str(x) for x in z["meta"])
            arrays = {k: z[k] for k in z.files if k != "meta"}
        wire = np.load(path.with_suffix(".wire.npy"), mmap_mode="r")
        return cls(name=name, model=model, length_m=float(length), duration_s=float(duration), wire_points=wire,
                   **arrays)


def _ou(n: int, steps_m: np.ndarray, sigma: float, length_m: float, rng: np.random.Generator) -> np.ndarray:
    """An Ornstein-Uhlenbeck process of std sigma and correlation length length_m, sampled
    after each of the steps (the first sample stationary)."""
    x = np.zeros(n)
    x[0] = rng.normal() * sigma
    for k in range(1, n):
        a = np.exp(-max(float(steps_m[k]), 0.0) / length_m)
        x[k] = a * x[k - 1] + np.sqrt(1 - a * a) * sigma * rng.normal()
    return x


def drift_poses(T_world: np.ndarray, cfg: OdometryDriftConfig, rng: np.random.Generator) -> np.ndarray:
    """(K, 4, 4) odometry-estimated poses of true poses ``T_world`` (K, 4, 4), in the world
    frame, equal to the truth at the first keyframe's position (its orientation carries the
    first tilt error). See :class:`OdometryDriftConfig`."""
    from scipy.spatial.transform import Rotation

    K = len(T_world)
    out = np.tile(np.eye(4), (K, 1, 1))
    if K == 0:
        return out
    p = T_world[:, :3, 3]
    steps = np.r_[0.0, np.linalg.norm(np.diff(p, axis=0), axis=1)]
    yaw = np.cumsum(np.deg2rad(cfg.yaw_rw_deg_per_sqrt_m) * np.sqrt(steps) * rng.normal(size=K))
    roll = _ou(K, steps, np.deg2rad(cfg.tilt_deg), cfg.tilt_length_m, rng)
    pitch = _ou(K, steps, np.deg2rad(cfg.tilt_deg), cfg.tilt_length_m, rng)
    scale = 1.0 + cfg.scale_mean + cfg.scale_std * rng.normal()
    Rz = Rotation.from_euler("z", yaw[:, None]).as_matrix()
    Rt = Rotation.from_euler("xy", np.stack([roll, pitch], axis=1)).as_matrix()
    R_est = Rz @ T_world[:, :3, :3] @ Rt
    walk = cfg.position_rw_m_per_sqrt_m * np.sqrt(steps)[:, None] * rng.normal(size=(K, 3))
    pos = np.zeros((K, 3))
    pos[0] = p[0]
    for k in range(1, K):
        body = T_world[k - 1, :3, :3].T @ (p[k] - p[k - 1])  # the true step in the sensor frame
        pos[k] = pos[k - 1] + R_est[k - 1] @ (scale * body + walk[k])
    white_yaw = Rotation.from_euler("z", np.deg2rad(cfg.yaw_white_deg) * rng.normal(size=(K, 1))).as_matrix()
    out[:, :3, :3] = white_yaw @ R_est
    out[:, :3, 3] = pos + cfg.position_white_m * rng.normal(size=(K, 3))
    return out


def _random_frame(rng: np.random.Generator, offset_m: float) -> np.ndarray:
    """T_odom_world: a random rigid offset (uniform yaw, +-offset_m in x and y)."""
    T = np.eye(4)
    T[:3, :3] = rot_z(float(rng.uniform(-np.pi, np.pi)))
    T[:2, 3] = rng.uniform(-offset_m, offset_m, size=2)
    T[2, 3] = rng.uniform(-0.01, 0.01) * offset_m
    return T


def odometry_poses(T_world_keyframe: np.ndarray, cfg: KeyframeSimConfig, rng: np.random.Generator) -> np.ndarray:
    """(K, 4, 4) T_odom_keyframe of true poses: drifted (:func:`drift_poses`, ``cfg.drift``) and
    put in a random odometry frame (``cfg.start_offset_m``). Cheap: another draw of the drift
    (another ``rng``) needs no ray casting."""
    T_est_world = drift_poses(T_world_keyframe, cfg.drift, rng)
    return _random_frame(rng, cfg.start_offset_m)[None] @ T_est_world


def _travel_yaw(T_kf: np.ndarray, dist_kf: float, dist: np.ndarray, xyz: np.ndarray, chord_m: float) -> float:
    """Direction of travel in the keyframe frame, from the centred chord of the path
    (as :meth:`automerge_core.agent.submap.SubmapBuilder.travel_yaw`)."""
    half = 0.5 * chord_m
    ends = np.clip([dist_kf - half, dist_kf + half], dist[0], dist[-1])
    p0, p1 = (np.array([np.interp(e, dist, xyz[:, i]) for i in range(3)]) for e in ends)
    chord = T_kf[:3, :3].T @ (p1 - p0)
    if np.hypot(chord[0], chord[1]) < 0.1 * half:
        return 0.0
    return float(np.arctan2(chord[1], chord[0]))


def simulate_segment_keyframes(scen: Scenario, i: int, caster: RayCaster, cfg: KeyframeSimConfig,
                               descriptor: Descriptor, *, bar: tqdm | None = None) -> SegmentKeyframes:
    """Segment ``i`` of a scenario as its agent's keyframes (see the module docstring).

    caster: a RayCaster of the scenario's world with the LiDAR model to use; descriptor:
    the agents' (``get_descriptor(cfg.agent.descriptor.model)``); bar: advanced per sweep cast.
    """
    agent = cfg.agent
    seg_map = simulate_segment_map(scen, i, caster, cfg.training(), bar=bar)
    traj = scen.trajectories[i]
    times = scen.scan_times(i, caster.model)
    T_scans = traj.poses(times)
    xyz = T_scans[:, :3, 3]
    dist = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(xyz, axis=0), axis=1))]
    start_ns = scen.start_stamp_ns(i)
    stamps = start_ns + np.round(times * 1e9).astype(np.int64)
    selector = KeyframeSelector(agent.keyframe)
    picks = []
    by_stamp = {int(s): k for k, s in enumerate(stamps)}
    for k in range(len(times)):
        pk = selector.update(int(stamps[k]), T_scans[k], float(dist[k]))
        if pk is not None:
            picks.append(by_stamp[pk.stamp_ns])
    idx = np.asarray(picks, dtype=np.int64)
    T_world = T_scans[idx]
    builder = SubmapBuilder(agent.keyframe, agent.submap)  # for its wire copy only
    descs, hints, wires, sizes = [], [], [], []
    for n, k in enumerate(idx):
        local = seg_map.crop(T_world[n])
        r2 = np.einsum("ij,ij->i", local, local)
        local = local[r2 <= agent.submap.radius_m ** 2]  # crop() is horizontal; the agent's radius is 3-D
        submap = voxel_downsample(local.astype(np.float64), agent.submap.voxel_m).astype(np.float32)
        travel = _travel_yaw(T_world[n], float(dist[k]), dist, xyz, agent.keyframe.travel_chord_m)
        descs.append(np.asarray(descriptor.compute(submap @ rot_z(travel).astype(np.float32)), dtype=np.float32))
        hints.append(principal_yaw(submap))
        wires.append(builder.wire_copy(submap, seed=n))
        sizes.append(len(submap))
    T_odom = odometry_poses(T_world, cfg, np.random.default_rng([scen.seed, 23, i]))
    period = caster.model.period_s
    send = np.interp(dist[idx] + agent.submap.extract_after_m, dist, times, right=times[-1]) + period
    offsets = np.r_[0, np.cumsum([len(w) for w in wires])].astype(np.int64)
    return SegmentKeyframes(
        name=scen.names[i], model=descriptor.model_id, stamps_ns=stamps[idx], T_odom_keyframe=T_odom,
        T_world_keyframe=T_world, distance_m=dist[idx], send_s=send,
        descriptors=np.stack(descs) if descs else np.zeros((0, descriptor.dim), np.float32),
        yaw_hint_rad=np.asarray(hints, dtype=np.float64),
        wire_points=np.concatenate(wires) if wires else np.zeros((0, 3), np.float32), wire_offsets=offsets,
        submap_points=np.asarray(sizes, dtype=np.int64), length_m=float(traj.length_m),
        duration_s=float(times[-1] + period))

