"""Synthetic worlds for the descriptor tests: box buildings along straight streets."""

from __future__ import annotations

import numpy as np

from automerge_core.descriptor.dataset import SegmentMap, SubmapSet
from automerge_core.geometry import make_T, rot_z


def town(seed: int, *, num_buildings: int = 30, extent_m: float = 60.0) -> np.ndarray:
    """A synthetic sub-map: a ground plane and random box buildings, sensor 1.8 m above ground."""
    rng = np.random.default_rng(seed)
    ground = np.column_stack([rng.uniform(-extent_m, extent_m, (2, 6000)).T, np.full(6000, -1.8)])
    parts = [ground]
    for _ in range(num_buildings):
        cx, cy = rng.uniform(-extent_m, extent_m, 2)
        parts.append(_box(rng, cx, cy, -1.8))
    return np.concatenate(parts)


def _box(rng: np.random.Generator, cx: float, cy: float, z0: float) -> np.ndarray:
    sx, sy = rng.uniform(3, 15, 2)
    h = rng.uniform(3, 25)
    n = int(40 * (sx + sy) * h / 10) + 50
    u = rng.uniform(0, 1, n)
    side = rng.integers(0, 4, n)
    x = np.where(side < 2, cx + (u - 0.5) * sx, cx + np.where(side == 2, -0.5, 0.5) * sx)
    y = np.where(side >= 2, cy + (u - 0.5) * sy, cy + np.where(side == 0, -0.5, 0.5) * sy)
    z = rng.uniform(z0, z0 + h, n)
    return np.column_stack([x, y, z])


def rotate(points: np.ndarray, yaw_rad: float) -> np.ndarray:
    return points @ rot_z(yaw_rad)[:3, :3].T


def synthetic_world(seed: int, size_m: float = 400.0, num_buildings: int = 260) -> np.ndarray:
    """A world cloud (float32): ground and buildings, streets along y = 0 and x = 0 kept free."""
    rng = np.random.default_rng(seed)
    g = np.mgrid[-size_m / 2 : size_m / 2 : 1.0, -size_m / 2 : size_m / 2 : 1.0].reshape(2, -1).T
    parts = [np.column_stack([g, np.zeros(len(g))])]
    placed = 0
    while placed < num_buildings:
        cx, cy = rng.uniform(-size_m / 2, size_m / 2, 2)
        if abs(cy) < 14 or abs(cx) < 14:
            continue
        parts.append(_box(rng, cx, cy, 0.0))
        placed += 1
    return np.concatenate(parts).astype(np.float32)


def _street(points: np.ndarray, start, end, spacing_m: float, name: str, lane_m: float) -> SegmentMap:
    start, end = np.asarray(start, float), np.asarray(end, float)
    d = end - start
    length = float(np.linalg.norm(d))
    yaw = float(np.arctan2(d[1], d[0]))
    normal = np.array([-d[1], d[0]]) / length
    s = np.arange(0.0, length, spacing_m)
    T = np.stack([make_T(rot_z(yaw)[:3, :3], [*(start + si * d / length + lane_m * normal), 1.8]) for si in s])
    return SegmentMap(name, points, T, 50.0)


def synthetic_set(seed: int, size_m: float = 400.0) -> SubmapSet:
    """Three segments: east along y=0, west along y=0 (3 m lane offset), north along x=0."""
    world = synthetic_world(seed, size_m)
    half = size_m / 2 - 60
    segs = [
        _street(world, (-half, 0), (half, 0), 5.0, "east", 0.0),
        _street(world, (half, 0), (-half, 0), 5.0, "west", 3.0),
        _street(world, (0, -half), (0, half), 5.0, "north", 0.0),
    ]
    return SubmapSet.from_segments(segs, lidar="synthetic", world=f"synthetic:{seed}")
