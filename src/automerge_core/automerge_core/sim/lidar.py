"""Spinning LiDAR models and the ray caster (open3d RaycastingScene per region).

Each azimuth column is cast from the sensor pose at its own firing time, so a
moving sensor produces the motion distortion of a real sweep; points are
returned in the sensor frame at their firing time, as real drivers do.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any

import numpy as np

from automerge_core.errors import ConfigError
from automerge_core.sim.world import World

__all__ = ["LidarModel", "LIDAR_MODELS", "get_lidar_model", "Sweep", "RayCaster"]


@dataclass(frozen=True)
class LidarModel:
    """A spinning multi-beam LiDAR.

    name: model name.
    elevations_deg: (B,) beam elevations [deg], ring i = i-th entry.
    columns: azimuth columns per revolution.
    rate_hz: revolutions per second.
    max_range_m / min_range_m: valid returns [m].
    range_noise_m: std of the Gaussian range noise [m].
    dropout: probability that a return is lost.
    """

    name: str
    elevations_deg: tuple[float, ...]
    columns: int
    rate_hz: float = 10.0
    max_range_m: float = 100.0
    min_range_m: float = 0.8
    range_noise_m: float = 0.02
    dropout: float = 0.03

    @property
    def beams(self) -> int:
        return len(self.elevations_deg)

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz


def _hdl64_elevations() -> tuple[float, ...]:
    upper = np.linspace(2.0, -8.33, 32)
    lower = np.linspace(-8.83, -24.8, 32)
    return tuple(float(x) for x in np.sort(np.concatenate([upper, lower])))


LIDAR_MODELS: dict[str, LidarModel] = {
    "vlp16": LidarModel("vlp16", tuple(float(x) for x in np.linspace(-15, 15, 16)), 1800,
                        max_range_m=100.0, range_noise_m=0.02),
    "hdl32": LidarModel("hdl32", tuple(float(x) for x in np.linspace(-30.67, 10.67, 32)), 1800,
                        max_range_m=100.0, range_noise_m=0.02),
    "hdl64": LidarModel("hdl64", _hdl64_elevations(), 1800, max_range_m=120.0, range_noise_m=0.015),
    "os128": LidarModel("os128", tuple(float(x) for x in np.linspace(-22.5, 22.5, 128)), 1024,
                        max_range_m=120.0, range_noise_m=0.02),
}


def get_lidar_model(name: str) -> LidarModel:
    try:
        return LIDAR_MODELS[name]
    except KeyError:
        raise ConfigError(f"unknown lidar model {name!r}; known: {sorted(LIDAR_MODELS)}") from None


@dataclass
class Sweep:
    """One simulated sweep in the sensor frame (points at their firing times).

    points: (N, 3) float32; intensity (N,) float32 in [0, 255]; time (N,) float32
    seconds since the sweep start; ring (N,) uint16.
    """

    points: np.ndarray
    intensity: np.ndarray
    time: np.ndarray
    ring: np.ndarray


class RayCaster:
    """Casts sweeps against the world, loading the tiles around the sensor.

    One RaycastingScene per region (the 3x3 tiles around the sensor's tile, or
    more when the range exceeds a tile); a few regions are cached.
    """

    def __init__(self, world: World, model: LidarModel, cache_regions: int = 3) -> None:
        self.world = world
        self.model = model
        el = np.radians(np.asarray(model.elevations_deg))
        az = 2 * np.pi * np.arange(model.columns) / model.columns
        ce, se = np.cos(el), np.sin(el)
        # (C, B, 3) unit directions in the sensor frame, column-major firing order.
        self.dirs = np.stack([np.cos(az)[:, None] * ce[None], np.sin(az)[:, None] * ce[None],
                              np.broadcast_to(se[None], (model.columns, len(el)))], -1)
        self._dirs32 = self.dirs.astype(np.float32)
        self.col_times = np.arange(model.columns) / model.columns * model.period_s
        self.ring = np.broadcast_to(np.arange(len(el), dtype=np.uint16)[None], (model.columns, len(el)))
        self._reach = int(math.ceil(model.max_range_m / world.config.tile_m))
        self._cache: OrderedDict[tuple[int, int], tuple[Any, np.ndarray]] = OrderedDict()
        self._cache_size = cache_regions

    def _scene(self, xy: np.ndarray) -> tuple[Any, np.ndarray]:
        key = self.world.tile_of(xy)
        if key in self._cache:
            self._cache.move_to_end(key)
            return self._cache[key]
        import open3d as o3d

        r = self._reach
        verts, tris, refl, off = [], [], [], 0
        for i in range(key[0] - r, key[0] + r + 1):
            for j in range(key[1] - r, key[1] + r + 1):
                v, f, rf = self.world.tile_mesh((i, j))
                verts.append(v)
                tris.append(f + off)
                refl.append(rf)
                off += len(v)
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(np.concatenate(verts)), o3d.core.Tensor(np.concatenate(tris)))
        entry = (scene, np.concatenate(refl))
        self._cache[key] = entry
        if len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
        return entry

    def cast(self, T_world_lidar_cols: np.ndarray, rng: np.random.Generator) -> Sweep:
        """Cast one sweep. T_world_lidar_cols: (C, 4, 4) sensor pose at each column's time."""
        import open3d as o3d

        m = self.model
        scene, refl = self._scene(T_world_lidar_cols[0, :2, 3])
        R = T_world_lidar_cols[:, :3, :3].astype(np.float32)
        C, B = m.columns, m.beams
        rays = np.empty((C, B, 6), dtype=np.float32)
        d_world = np.matmul(self._dirs32, R.transpose(0, 2, 1))  # (C, B, 3)
        rays[:, :, 3:] = d_world
        rays[:, :, :3] = T_world_lidar_cols[:, None, :3, 3]
        ans = scene.cast_rays(o3d.core.Tensor(rays.reshape(-1, 6)))
        t_hit = ans["t_hit"].numpy()
        prim = ans["primitive_ids"].numpy()
        normals = ans["primitive_normals"].numpy()
        n = len(t_hit)
        rng_noise = rng.normal(0.0, m.range_noise_m, n)
        keep_rand = rng.random(n) >= m.dropout
        speckle = rng.normal(0.0, 4.0, n)
        r = t_hit + rng_noise
        valid = np.isfinite(t_hit) & (r >= m.min_range_m) & (r <= m.max_range_m) & keep_rand
        idx = np.nonzero(valid)[0]
        dirs = self.dirs.reshape(-1, 3)[idx]
        pts = dirs * r[idx, None]
        cos_inc = np.abs((normals[idx] * d_world.reshape(-1, 3)[idx]).sum(1))
        inten = 255.0 * refl[prim[idx]] * (0.3 + 0.7 * cos_inc) * np.clip(1.0 - r[idx] / (2 * m.max_range_m), 0, 1)
        inten = np.clip(inten + speckle[idx], 0, 255)
        times = np.repeat(self.col_times, m.beams)[idx]
        return Sweep(pts.astype(np.float32), inten.astype(np.float32), times.astype(np.float32),
                     self.ring.reshape(-1)[idx].copy())
