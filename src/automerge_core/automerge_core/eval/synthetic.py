"""Synthetic keyframes with known answers, for the server's tests and benches.

A world frame holds a random "city" of boxes standing on flat ground.  A
place descriptor is a deterministic function of the world position (random
Fourier features of x, y: nearby places have similar descriptors, distant
ones nearly orthogonal) plus noise; a keyframe's sub-map is the world's
points within a radius, in the keyframe frame.  Segments are paths sampled
every ``spacing_m`` with their own odometry frame (random T_world_odom), so
the ground truth of every merge is known.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from automerge_core.geometry import inv_T, make_T, rot_z
from automerge_core.types import Keyframe

__all__ = ["SyntheticWorld", "random_walk", "follow_path", "make_segment"]


class SyntheticWorld:
    """Boxes on a ground plane over ``extent_m`` (square centred on the origin)."""

    def __init__(self, seed: int = 0, extent_m: float = 800.0, box_spacing_m: float = 18.0,
                 dim: int = 128, length_scale_m: float = 8.0, point_spacing_m: float = 0.5):
        from scipy.spatial import cKDTree

        rng = np.random.default_rng(seed)
        self.dim = dim
        self.freq = rng.normal(0.0, 1.0 / length_scale_m, size=(dim, 2))
        self.phase = rng.uniform(0, 2 * np.pi, size=dim)
        n_boxes = int((extent_m / box_spacing_m) ** 2)
        centres = rng.uniform(-extent_m / 2, extent_m / 2, size=(n_boxes, 2))
        sizes = rng.uniform(2.0, 9.0, size=(n_boxes, 2))
        heights = rng.uniform(2.0, 12.0, size=n_boxes)
        yaws = rng.uniform(0, np.pi, size=n_boxes)
        pts = []
        for c, (sx, sy), h, yaw in zip(centres, sizes, heights, yaws):
            R = rot_z(yaw)[:2, :2]
            per = 2 * (sx + sy)
            s = np.arange(0, per, point_spacing_m)
            z = np.arange(0.25, h, point_spacing_m)
            S, Z = (g.ravel() for g in np.meshgrid(s, z))
            x = np.where(S < sx, S, np.where(S < sx + sy, sx, np.where(S < 2 * sx + sy, 2 * sx + sy - S, 0)))
            y = np.where(S < sx, 0, np.where(S < sx + sy, S - sx, np.where(S < 2 * sx + sy, sy, per - S)))
            xy = (np.stack([x - sx / 2, y - sy / 2], 1) @ R.T) + c
            pts.append(np.column_stack([xy, Z]))
        self.points = np.concatenate(pts)
        self.tree = cKDTree(self.points[:, :2])
        self.ground_spacing_m = 1.0

    def descriptor(self, xy: np.ndarray, noise: float = 0.0, rng: np.random.Generator | None = None) -> np.ndarray:
        """(n, dim) float32 unit descriptors of world positions (n, 2)."""
        f = np.cos(np.asarray(xy)[:, :2] @ self.freq.T + self.phase)
        f /= np.linalg.norm(f, axis=1, keepdims=True)
        if noise > 0:
            rng = rng or np.random.default_rng(0)
            f = f + rng.normal(0, noise / np.sqrt(self.dim), size=f.shape)
            f /= np.linalg.norm(f, axis=1, keepdims=True)
        return f.astype(np.float32)

    def submap(self, T_world_kf: np.ndarray, radius_m: float = 30.0, noise_m: float = 0.02,
               rng: np.random.Generator | None = None) -> np.ndarray:
        """(M, 3) float32 world points within radius_m of the keyframe, in its frame."""
        c = T_world_kf[:2, 3]
        idx = self.tree.query_ball_point(c, radius_m)
        pts = self.points[np.sort(np.asarray(idx, dtype=int))]
        g = self.ground_spacing_m
        gx = np.arange(np.floor((c[0] - radius_m) / g), np.ceil((c[0] + radius_m) / g)) * g
        gy = np.arange(np.floor((c[1] - radius_m) / g), np.ceil((c[1] + radius_m) / g)) * g
        GX, GY = np.meshgrid(gx, gy)
        ground = np.column_stack([GX.ravel(), GY.ravel(), np.zeros(GX.size)])
        ground = ground[np.linalg.norm(ground[:, :2] - c, axis=1) <= radius_m]
        world = np.concatenate([pts, ground])
        rng = rng or np.random.default_rng(0)
        local = (world - T_world_kf[:3, 3]) @ T_world_kf[:3, :3]
        return (local + rng.normal(0, noise_m, size=local.shape)).astype(np.float32)


def random_walk(rng: np.random.Generator, n: int, start_xy=(0.0, 0.0), heading_rad: float = 0.0,
                spacing_m: float = 5.0, turn_std_rad: float = 0.08) -> np.ndarray:
    """(n, 3) path [x, y, heading] with equally spaced points and a smoothly turning heading."""
    turns = rng.normal(0, turn_std_rad, size=n)
    turns[0] = 0.0
    heading = heading_rad + np.cumsum(turns)
    steps = spacing_m * np.column_stack([np.cos(heading), np.sin(heading)])
    steps[0] = 0.0
    xy = np.asarray(start_xy, float) + np.cumsum(steps, axis=0)
    return np.column_stack([xy, heading])


def follow_path(path: np.ndarray, start: int, end: int, *, reverse: bool = False, lateral_m: float = 0.0,
                phase_m: float = 0.0, spacing_m: float = 5.0) -> np.ndarray:
    """A path that drives along ``path[start:end]`` (optionally backwards), offset sideways
    by ``lateral_m`` and along the path by ``phase_m``, resampled every spacing_m."""
    seg = path[start:end]
    if reverse:
        seg = seg[::-1].copy()
        seg[:, 2] = seg[:, 2] + np.pi
    d = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(seg[:, :2], axis=0), axis=1))])
    s = np.arange(phase_m, d[-1], spacing_m)
    x = np.interp(s, d, seg[:, 0])
    y = np.interp(s, d, seg[:, 1])
    h = np.interp(s, d, np.unwrap(seg[:, 2]))
    x = x - lateral_m * np.sin(h)
    y = y + lateral_m * np.cos(h)
    return np.column_stack([x, y, h])


def continue_walk(rng: np.random.Generator, path: np.ndarray, n: int, **kw) -> np.ndarray:
    """Append ``n`` random-walk points to ``path`` (continuing from its end)."""
    tail = random_walk(rng, n + 1, start_xy=path[-1, :2], heading_rad=path[-1, 2], **kw)
    return np.concatenate([path, tail[1:]])


@dataclass
class SyntheticSegment:
    """Keyframes of one segment and its ground truth."""

    name: str
    keyframes: list[Keyframe]
    T_world_odom: np.ndarray
    T_world_kf: np.ndarray  # (n, 4, 4)


def make_segment(world: SyntheticWorld, name: str, path: np.ndarray, rng: np.random.Generator, *,
                 model: str = "synthetic", descriptor_noise: float = 0.2, with_submaps: bool = True,
                 radius_m: float = 30.0, stamp0_ns: int = 0, yaw_drift_rad: float = 0.0) -> SyntheticSegment:
    """Keyframes along ``path`` (n, 3: x, y, heading); the odometry frame is the first keyframe's.

    yaw_drift_rad: odometry heading error added per keyframe (accumulates), so the
    odometry poses drift from the truth.
    """
    n = len(path)
    T_world_kf = np.array([make_T(rot_z(h), np.array([x, y, 1.8])) for x, y, h in path])
    T_world_odom = T_world_kf[0].copy()  # odometry starts at identity on the first keyframe
    T_odom_true = inv_T(T_world_odom)[None] @ T_world_kf
    # odometry with drift: integrate relative motions with a heading error
    T_odom = T_odom_true.copy()
    if yaw_drift_rad:
        for i in range(1, n):
            rel = inv_T(T_odom_true[i - 1]) @ T_odom_true[i]
            T_odom[i] = T_odom[i - 1] @ make_T(rot_z(yaw_drift_rad), None) @ rel
    desc = world.descriptor(path[:, :2], descriptor_noise, rng)
    dist = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path[:, :2], axis=0), axis=1))])
    kfs = []
    for i in range(n):
        sub = world.submap(T_world_kf[i], radius_m, rng=rng) if with_submaps else None
        kfs.append(Keyframe(name, i, stamp0_ns + i * 500_000_000, T_odom[i], float(dist[i]), desc[i], model,
                            submap=sub))
    return SyntheticSegment(name, kfs, T_world_odom, T_world_kf)
