"""A look-alike street world with known answers: parallel streets whose blocks are
near-copies of one template, then distinct blocks, for the distinctiveness tests.

Streets run along x at ``y = row * row_spacing_m``; every ``block_m`` a cross street
leaves a gap. Over ``x < periodic_end_m`` every block side is the template's boxes,
each dropped with probability ``dropout`` (a near-copy, drawn once per block, so two
visits of one block see the same copy); beyond it every block is drawn afresh (a
distinct street). Keyframes carry sub-maps cut from the world and the agents' BEV
spectrum descriptor of those sub-maps (in the travel frame, as the agent computes it),
so descriptors and geometry repeat together, as they do on a real look-alike street.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from automerge_core.eval.synthetic import SyntheticSegment
from automerge_core.geometry import inv_T, make_T, rot_z
from automerge_core.types import Keyframe

__all__ = ["LookalikeStreets", "street_segment"]


@dataclass(frozen=True)
class _Box:
    x0: float
    x1: float
    y0: float
    y1: float
    h: float


def _block_boxes(rng: np.random.Generator, block_m: float,
                 gap_m: float) -> list[tuple[float, float, float, float, float]]:
    """One block's boxes in (along from the block start, lateral from the centreline) coordinates,
    both sides of the street: (x0, x1, lateral near, depth, height)."""
    out = []
    for side in (1.0, -1.0):
        s = gap_m / 2 + rng.uniform(0, 3)
        while s < block_m - gap_m / 2 - 4:
            w = min(rng.uniform(5, 16), block_m - gap_m / 2 - s)
            near = rng.uniform(8, 13)
            out.append((s, s + w, side * near, side * rng.uniform(6, 14), rng.uniform(4, 20)))
            s += w + rng.uniform(1, 6)
        s = gap_m / 2 + rng.uniform(0, 4)
        while s < block_m - gap_m / 2 - 1:  # street furniture: poles, trees, parked cars
            if rng.random() < 0.5:
                out.append((s, s + 0.4, side * 6.5, side * 0.4, rng.uniform(3, 8)))
            else:
                out.append((s, s + rng.uniform(3.8, 4.8), side * 4.0, side * 1.8, rng.uniform(1.4, 1.9)))
            s += rng.uniform(5, 9)
    return out


class LookalikeStreets:
    """The world's boxes as points (walls every ``point_spacing_m``) and a flat ground."""

    def __init__(self, seed: int = 0, *, rows: int = 2, row_spacing_m: float = 110.0, block_m: float = 60.0,
                 x_range_m: tuple[float, float] = (-60.0, 600.0), periodic_end_m: float = 300.0,
                 dropout: float = 0.15, gap_m: float = 14.0, point_spacing_m: float = 0.7):
        from scipy.spatial import cKDTree

        rng = np.random.default_rng([seed, 11])
        template = _block_boxes(rng, block_m, gap_m)
        boxes: list[_Box] = []
        first = int(np.floor(x_range_m[0] / block_m))
        last = int(np.ceil(x_range_m[1] / block_m))
        for row in range(rows):
            yc = row * row_spacing_m
            for b in range(first, last):
                xb = b * block_m
                brng = np.random.default_rng([seed, 12, row, b - first])
                if xb + block_m <= periodic_end_m and xb >= 0:
                    items = [t for t in template if brng.random() >= dropout]
                else:
                    items = _block_boxes(brng, block_m, gap_m)
                for s0, s1, near, depth, h in items:
                    y0, y1 = sorted((yc + near, yc + near + depth))
                    boxes.append(_Box(xb + s0, xb + s1, y0, y1, h))
        pts = [self._box_points(bx, point_spacing_m) for bx in boxes]
        self.points = np.concatenate(pts)
        self.tree = cKDTree(self.points[:, :2])
        self.block_m = block_m
        self.row_spacing_m = row_spacing_m

    @staticmethod
    def _box_points(b: _Box, step: float) -> np.ndarray:
        z = np.arange(0.2, b.h, step)
        walls = []
        for xa, ya, xb, yb in ((b.x0, b.y0, b.x1, b.y0), (b.x1, b.y0, b.x1, b.y1),
                               (b.x1, b.y1, b.x0, b.y1), (b.x0, b.y1, b.x0, b.y0)):
            n = max(2, int(np.hypot(xb - xa, yb - ya) / step))
            t = np.linspace(0, 1, n, endpoint=False)
            X, Z = np.meshgrid(xa + t * (xb - xa), z)
            Y, _ = np.meshgrid(ya + t * (yb - ya), z)
            walls.append(np.column_stack([X.ravel(), Y.ravel(), Z.ravel()]))
        return np.concatenate(walls)

    def submap(self, T_world_kf: np.ndarray, radius_m: float, rng: np.random.Generator) -> np.ndarray:
        """(M, 3) float32 world points within radius_m of the keyframe plus the ground, in its frame."""
        c = T_world_kf[:2, 3]
        pts = self.points[np.sort(np.asarray(self.tree.query_ball_point(c, radius_m), dtype=int))]
        g = np.arange(-radius_m, radius_m, 1.0)
        GX, GY = np.meshgrid(g + c[0], g + c[1])
        ground = np.column_stack([GX.ravel(), GY.ravel(), np.zeros(GX.size)])
        ground = ground[np.linalg.norm(ground[:, :2] - c, axis=1) <= radius_m]
        world = np.concatenate([pts, ground])
        local = (world - T_world_kf[:3, 3]) @ T_world_kf[:3, :3]
        return (local + rng.normal(0, 0.02, size=local.shape)).astype(np.float32)


def street_segment(world: LookalikeStreets, name: str, row: int, x_start_m: float, x_end_m: float,
                   rng: np.random.Generator, *, lane_m: float = 0.0, spacing_m: float = 5.0,
                   radius_m: float = 40.0, stamp0_ns: int = 0) -> SyntheticSegment:
    """Keyframes every ``spacing_m`` along street ``row`` from x_start_m to x_end_m (either way),
    ``lane_m`` to the left of the centreline; odometry frame: the first keyframe's."""
    from automerge_core.descriptor import get_descriptor

    bev = get_descriptor("bev_spectrum")
    sign = 1.0 if x_end_m >= x_start_m else -1.0
    xs = np.arange(x_start_m, x_end_m, sign * spacing_m)
    yaw = 0.0 if sign > 0 else np.pi
    y = row * world.row_spacing_m + sign * lane_m
    T_world_kf = np.array([make_T(rot_z(yaw), np.array([x, y, 1.8])) for x in xs])
    T_world_odom = T_world_kf[0].copy()
    T_odom = inv_T(T_world_odom)[None] @ T_world_kf
    kfs = []
    for i in range(len(xs)):
        sub = world.submap(T_world_kf[i], radius_m, rng)
        desc = bev.compute(sub).astype(np.float32)
        kfs.append(Keyframe(name, i, stamp0_ns + i * 500_000_000, T_odom[i], float(i * spacing_m), desc,
                            "bev_spectrum", submap=sub))
    return SyntheticSegment(name, kfs, T_world_odom, T_world_kf)
