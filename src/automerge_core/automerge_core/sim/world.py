"""Procedural city: street graph, terrain, buildings, trees, poles, cars, walls.

The world is a street graph (jittered, partly pruned grid with curved streets)
plus a list of primitive objects (boxes, prisms, crowns) standing on a gentle
terrain. Meshes are built per square tile so that the ray caster only loads the
tiles around the vehicle; everything is deterministic given the seed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from automerge_core.errors import ConfigError

__all__ = ["CityConfig", "StreetGraph", "World", "generate_world"]

# Material reflectivities (0..1), turned into intensities by the LiDAR model.
REFL = {"road": 0.12, "grass": 0.35, "building": 0.5, "tree": 0.3, "pole": 0.7,
        "car": 0.8, "wall": 0.45}


@dataclass
class CityConfig:
    """Parameters of the procedural city.

    grid_nx: intersections along x.
    grid_ny: intersections along y.
    block_m: mean distance between neighbouring intersections [m].
    block_spread: relative spread of the row/column spacing (0: uniform).
    jitter_m: std of the random displacement of each intersection [m].
    curve_rel: std of the sideways bulge of a street, relative to its length.
    prune_fraction: fraction of grid streets removed (connectivity is kept).
    road_half_width_m: half width of the carriageway [m].
    sidewalk_m: width between the carriageway and the building line [m].
    building_prob: probability that a frontage slot holds a building.
    wall_prob: probability that an empty frontage slot holds a wall or fence.
    tree_spacing_m: mean spacing of street trees [m] (0: none).
    pole_spacing_m: mean spacing of poles [m] (0: none).
    car_prob: probability of a parked car per 7 m of kerb.
    height_range_m: (min, max) building height [m].
    terrain_amplitude_m: amplitudes of the terrain's sinusoids [m].
    terrain_wavelength_m: wavelengths of the terrain's sinusoids [m].
    ground_cell_m: cell size of the terrain mesh [m].
    tile_m: side of a mesh tile [m].
    aliasing_templates: 0: every block different; k>0: every street side (one block
        long) is a near-copy of one of k templates (perceptual aliasing); 1: one
        template everywhere, a look-alike city whose streets repeat every block.
    template_dropout: with templates, the fraction of a template's objects dropped
        independently on each street side [0, 1): how far a near-copy is from a copy
        (its buildings, walls, trees, poles and parked cars).
    template_height_jitter: with templates, every kept object's height is scaled by
        a factor drawn uniformly in 1 +- this [relative].
    template_reheight: with templates, the fraction of buildings whose height is
        drawn afresh from ``height_range_m`` on each street side [0, 1].
    degenerate_fraction: share of the streets (drawn per street) that are degenerate
        for LiDAR odometry: one flat, uniform facade per side (``degenerate_height_m``
        high, from crossing to crossing) and no clutter (no trees, poles, cars):
        nothing fixes the position along the street but its ends.
    degenerate_height_m: height of those facades [m].
    """

    grid_nx: int = 6
    grid_ny: int = 6
    block_m: float = 90.0
    block_spread: float = 0.25
    jitter_m: float = 7.0
    curve_rel: float = 0.06
    prune_fraction: float = 0.12
    road_half_width_m: float = 7.0
    sidewalk_m: float = 4.0
    building_prob: float = 0.8
    wall_prob: float = 0.6
    tree_spacing_m: float = 14.0
    pole_spacing_m: float = 30.0
    car_prob: float = 0.35
    height_range_m: tuple[float, float] = (4.0, 30.0)
    terrain_amplitude_m: tuple[float, ...] = (1.2, 0.5, 0.12)
    terrain_wavelength_m: tuple[float, ...] = (420.0, 190.0, 45.0)
    ground_cell_m: float = 4.0
    tile_m: float = 200.0
    aliasing_templates: int = 0
    degenerate_fraction: float = 0.0
    degenerate_height_m: float = 12.0
    template_dropout: float = 0.08
    template_height_jitter: float = 0.05
    template_reheight: float = 0.0

    def validate(self) -> None:
        if self.grid_nx < 2 or self.grid_ny < 2:
            raise ConfigError("grid_nx and grid_ny must be >= 2")
        if self.block_m <= 4 * (self.road_half_width_m + self.sidewalk_m) / 2:
            raise ConfigError("block_m too small for the road width")
        if len(self.terrain_amplitude_m) != len(self.terrain_wavelength_m):
            raise ConfigError("terrain_amplitude_m and terrain_wavelength_m differ in length")
        if not 0.0 <= self.degenerate_fraction <= 1.0 or self.degenerate_height_m <= 0:
            raise ConfigError("degenerate_fraction must be in [0, 1] and degenerate_height_m > 0")
        if self.ground_cell_m <= 0 or self.tile_m <= 0:
            raise ConfigError("ground_cell_m and tile_m must be > 0")
        if not (0.0 <= self.template_dropout < 1.0 and 0.0 <= self.template_reheight <= 1.0
                and 0.0 <= self.template_height_jitter < 1.0):
            raise ConfigError("template_dropout and template_height_jitter in [0, 1), template_reheight in [0, 1]")


class Terrain:
    """Smooth height field h(x, y): a sum of sinusoids in random directions."""

    def __init__(self, amplitudes: tuple[float, ...], wavelengths: tuple[float, ...],
                 rng: np.random.Generator) -> None:
        n = len(amplitudes)
        ang = rng.uniform(0, 2 * np.pi, n)
        self.k = np.stack([np.cos(ang), np.sin(ang)], 1) * (2 * np.pi / np.asarray(wavelengths))[:, None]
        self.amp = np.asarray(amplitudes, dtype=np.float64)
        self.phase = rng.uniform(0, 2 * np.pi, n)

    def height(self, xy: np.ndarray) -> np.ndarray:
        arg = np.asarray(xy, dtype=np.float64) @ self.k.T + self.phase
        return np.sin(arg) @ self.amp

    def gradient(self, xy: np.ndarray) -> np.ndarray:
        arg = np.asarray(xy, dtype=np.float64) @ self.k.T + self.phase
        return (np.cos(arg) * self.amp) @ self.k


@dataclass
class StreetGraph:
    """Intersections and streets. edges[i] = (u, v); polylines[i] runs u -> v."""

    nodes: np.ndarray  # (N, 2)
    edges: list[tuple[int, int]]
    polylines: list[np.ndarray]  # (K, 2) each, ~2 m spacing
    lengths: np.ndarray  # (E,)
    adjacency: dict[int, list[tuple[int, int]]] = field(default_factory=dict)  # node -> [(edge, other)]

    def directed(self, edge: int, from_node: int) -> np.ndarray:
        """The polyline of `edge` oriented to start at `from_node`."""
        u, _ = self.edges[edge]
        return self.polylines[edge] if u == from_node else self.polylines[edge][::-1]


@dataclass
class Primitive:
    kind: str  # "box" | "prism" | "crown"
    center: np.ndarray  # (3,) base centre (x, y, z_base)
    size: np.ndarray  # box: (lx, ly, h); prism: (r, r, h); crown: (r, r, h) (h: crown height)
    yaw: float
    material: str


@dataclass
class World:
    """The generated city: graph, terrain, objects; meshes per tile on demand."""

    config: CityConfig
    graph: StreetGraph
    terrain: Terrain
    objects: list[Primitive]
    extent: tuple[float, float, float, float]  # xmin, ymin, xmax, ymax
    degenerate_edges: set[int] = field(default_factory=set)  # streets with uniform facades, no clutter
    _tile_objects: dict[tuple[int, int], list[int]] = field(default_factory=dict, repr=False)
    _road_tree: Any = field(default=None, repr=False)  # scipy cKDTree of the street centrelines

    def tile_of(self, xy: np.ndarray) -> tuple[int, int]:
        t = self.config.tile_m
        return int(math.floor(xy[0] / t)), int(math.floor(xy[1] / t))

    def tile_mesh(self, key: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(vertices (V,3) f32, triangles (T,3) u32, reflectivity (T,) f32) of one tile."""
        t = self.config.tile_m
        x0, y0 = key[0] * t, key[1] * t
        parts = [_ground_mesh(self, x0, y0, t)]
        for i in self._tile_objects.get(key, []):
            parts.append(_primitive_mesh(self.objects[i]))
        verts, tris, refl, off = [], [], [], 0
        for v, f, r in parts:
            verts.append(v)
            tris.append(f + off)
            refl.append(r)
            off += len(v)
        return (np.concatenate(verts).astype(np.float32), np.concatenate(tris).astype(np.uint32),
                np.concatenate(refl).astype(np.float32))

    def num_triangles(self) -> int:
        """Triangles of the whole city (ground of the extent plus all objects)."""
        per = {"box": 12, "prism": 4 * 6, "crown": 20}
        cells = ((self.extent[2] - self.extent[0]) / self.config.ground_cell_m + 1) * (
            (self.extent[3] - self.extent[1]) / self.config.ground_cell_m + 1)
        return int(2 * cells + sum(per[o.kind] for o in self.objects))


# ----------------------------------------------------------------------------- graph

def _street_graph(cfg: CityConfig, rng: np.random.Generator) -> StreetGraph:
    def spacing(n: int) -> np.ndarray:
        if cfg.aliasing_templates:
            d = np.full(n - 1, cfg.block_m)
        else:
            d = cfg.block_m * rng.uniform(1 - cfg.block_spread, 1 + cfg.block_spread, n - 1)
        c = np.concatenate([[0.0], np.cumsum(d)])
        return c - c[-1] / 2

    xs, ys = spacing(cfg.grid_nx), spacing(cfg.grid_ny)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    nodes = np.stack([gx.ravel(), gy.ravel()], 1)
    nodes = nodes + rng.normal(0, cfg.jitter_m, nodes.shape)
    idx = np.arange(cfg.grid_nx * cfg.grid_ny).reshape(cfg.grid_nx, cfg.grid_ny)
    cand = [(int(idx[i, j]), int(idx[i + 1, j])) for i in range(cfg.grid_nx - 1) for j in range(cfg.grid_ny)]
    cand += [(int(idx[i, j]), int(idx[i, j + 1])) for i in range(cfg.grid_nx) for j in range(cfg.grid_ny - 1)]
    # Prune streets at random while the graph stays connected and every node keeps degree >= 2.
    keep = set(range(len(cand)))
    order = rng.permutation(len(cand))
    n_remove = int(round(cfg.prune_fraction * len(cand)))
    removed = 0
    for e in order:
        if removed >= n_remove:
            break
        trial = keep - {int(e)}
        deg = np.zeros(len(nodes), int)
        for k in trial:
            deg[cand[k][0]] += 1
            deg[cand[k][1]] += 1
        if deg.min() < 2 or not _connected(len(nodes), [cand[k] for k in trial]):
            continue
        keep = trial
        removed += 1
    edges = [cand[k] for k in sorted(keep)]
    polylines, lengths = [], []
    for u, v in edges:
        a, b = nodes[u], nodes[v]
        d = b - a
        length = float(np.linalg.norm(d))
        normal = np.array([-d[1], d[0]]) / length
        bulge = 0.0 if cfg.aliasing_templates else rng.normal(0, cfg.curve_rel) * length
        ctrl = (a + b) / 2 + normal * bulge
        n = max(3, int(length / 2.0) + 1)
        s = np.linspace(0, 1, n)[:, None]
        pts = (1 - s) ** 2 * a + 2 * (1 - s) * s * ctrl + s**2 * b
        polylines.append(pts)
        lengths.append(float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum()))
    adjacency: dict[int, list[tuple[int, int]]] = {i: [] for i in range(len(nodes))}
    for k, (u, v) in enumerate(edges):
        adjacency[u].append((k, v))
        adjacency[v].append((k, u))
    return StreetGraph(nodes, edges, polylines, np.asarray(lengths), adjacency)


def _connected(n: int, edges: list[tuple[int, int]]) -> bool:
    parent = list(range(n))

    def find(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for u, v in edges:
        parent[find(u)] = find(v)
    return len({find(i) for i in range(n)}) == 1


# ----------------------------------------------------------------------------- objects

def _frontage(cfg: CityConfig, rng: np.random.Generator, length: float) -> list[tuple]:
    """One street side's objects in (along, lateral, ...) coordinates of the street."""
    out: list[tuple] = []
    rh, sw = cfg.road_half_width_m, cfg.sidewalk_m
    s = rng.uniform(0, 6)
    while s < length:
        w = rng.uniform(8, 26)
        if rng.random() < cfg.building_prob:
            depth = rng.uniform(9, 22)
            h = rng.uniform(*cfg.height_range_m) * (1.0 if rng.random() < 0.7 else 0.5)
            setback = rng.uniform(0, 3)
            out.append(("box", s + w / 2, rh + sw + setback + depth / 2, (w, depth, h), "building"))
            if rng.random() < 0.35:  # an annex: L-shaped or stepped footprint
                w2, d2 = w * rng.uniform(0.3, 0.7), rng.uniform(5, 12)
                out.append(("box", s + rng.uniform(w2 / 2, w - w2 / 2), rh + sw + setback + depth + d2 / 2 - 1,
                            (w2, d2, h * rng.uniform(0.4, 1.3)), "building"))
        elif rng.random() < cfg.wall_prob:
            hw = rng.uniform(1.0, 2.6)
            out.append(("box", s + w / 2, rh + sw + rng.uniform(0, 1.5), (w, rng.uniform(0.2, 0.4), hw), "wall"))
        s += w + (rng.uniform(0, 8) if rng.random() < 0.6 else rng.uniform(0, 1.5))
    if cfg.tree_spacing_m > 0:
        s = rng.uniform(0, cfg.tree_spacing_m)
        while s < length:
            if rng.random() < 0.75:
                trunk_h = rng.uniform(1.8, 3.0)
                r_crown = rng.uniform(1.5, 3.2)
                lat = rh + rng.uniform(1.5, 2.8)
                out.append(("prism", s, lat, (0.18, 0.18, trunk_h + r_crown), "tree"))
                out.append(("crown", s, lat, (r_crown, r_crown, trunk_h, 2 * r_crown * rng.uniform(0.9, 1.4)), "tree"))
            s += cfg.tree_spacing_m * rng.uniform(0.6, 1.4)
    if cfg.pole_spacing_m > 0:
        s = rng.uniform(0, cfg.pole_spacing_m)
        while s < length:
            out.append(("prism", s, rh + 0.7, (0.12, 0.12, rng.uniform(5, 9)), "pole"))
            s += cfg.pole_spacing_m * rng.uniform(0.8, 1.2)
    s = rng.uniform(0, 7)
    while s < length:
        if rng.random() < cfg.car_prob:
            lc = rng.uniform(3.8, 4.9)
            out.append(("box", s, rh - 1.1 + rng.uniform(-0.2, 0.2), (lc, 1.8, rng.uniform(1.4, 1.9)), "car"))
        s += 7.0
    return out


def _near_copy(cfg: CityConfig, template: list[tuple], rng: np.random.Generator) -> list[tuple]:
    """One street side's near-copy of a template: each object dropped with probability
    ``template_dropout``, every height scaled by 1 +- ``template_height_jitter`` and a
    fraction ``template_reheight`` of the buildings re-heighted (no extra draw when 0,
    so that the cities of the other presets stay what they were)."""
    jit = cfg.template_height_jitter
    out: list[tuple] = []
    for kind, along, lat, size, material in template:
        if not rng.random() > cfg.template_dropout:
            continue
        h = size[2] * rng.uniform(1.0 - jit, 1.0 + jit)
        if cfg.template_reheight > 0 and material == "building" and rng.random() < cfg.template_reheight:
            h = float(rng.uniform(*cfg.height_range_m))
        out.append((kind, along, lat, (*size[:2], h, *size[3:]), material))
    return out


def _place_objects(cfg: CityConfig, graph: StreetGraph, terrain: Terrain,
                   rng: np.random.Generator) -> tuple[list[Primitive], set[int]]:
    from scipy.spatial import cKDTree

    road_pts = np.concatenate(graph.polylines)
    tree = cKDTree(road_pts)
    clear = 2 * cfg.road_half_width_m + 2.0  # keep intersections free
    templates: list[list[tuple]] = []
    if cfg.aliasing_templates:
        trng = np.random.default_rng(rng.integers(1 << 31))
        templates = [_frontage(cfg, trng, 400.0) for _ in range(cfg.aliasing_templates)]
    objects: list[Primitive] = []
    degenerate: set[int] = set()
    for e, pl in enumerate(graph.polylines):
        seg = np.diff(pl, axis=0)
        seglen = np.linalg.norm(seg, axis=1)
        cum = np.concatenate([[0.0], np.cumsum(seglen)])
        length = cum[-1]
        # (the draw only where the option is on: other cities keep their bytes)
        if cfg.degenerate_fraction > 0 and rng.random() < cfg.degenerate_fraction:
            degenerate.add(e)
        for side in (1.0, -1.0):
            if e in degenerate:  # one flat facade from crossing to crossing
                run = length - 2 * clear
                depth = 10.0
                items: list[tuple] = [("box", run / 2, cfg.road_half_width_m + cfg.sidewalk_m + depth / 2,
                                       (run, depth, cfg.degenerate_height_m), "building")] if run > 0 else []
            elif templates:
                items = _near_copy(cfg, templates[int(rng.integers(len(templates)))], rng)
            else:
                items = _frontage(cfg, rng, length - 2 * clear)
            for kind, along, lat, size, material in items:
                along = along + clear
                if along > length - clear:
                    continue
                k = int(np.clip(np.searchsorted(cum, along) - 1, 0, len(seg) - 1))
                tang = seg[k] / seglen[k]
                nrm = np.array([-tang[1], tang[0]]) * side
                p = pl[k] + tang * (along - cum[k]) + nrm * lat
                yaw = math.atan2(tang[1], tang[0])
                lx, ly = size[0], size[1]
                if kind == "box":
                    c, s_ = math.cos(yaw), math.sin(yaw)
                    corners = p + np.array([[c * dx - s_ * dy, s_ * dx + c * dy]
                                            for dx in (-lx / 2, lx / 2) for dy in (-ly / 2, ly / 2)])
                    probe = np.vstack([corners, p])
                else:
                    probe = p[None] + 0.0
                d, _ = tree.query(probe)
                if material == "car":
                    # parked cars stand in the parking lane, never inside another street or a crossing
                    if np.any(d < cfg.road_half_width_m - 2.5):
                        continue
                else:
                    margin = cfg.road_half_width_m + (0.5 if material in ("tree", "pole") else 1.5)
                    rad = size[0] if kind == "prism" else 0.0  # crowns may overhang the kerb
                    if np.any(d < margin + rad):
                        continue
                z = float(terrain.height(p[None])[0])
                if kind == "crown":
                    center = np.array([p[0], p[1], z + size[2]])
                    sz = np.array([size[0], size[1], size[3]])
                else:
                    center = np.array([p[0], p[1], z - 0.3])
                    sz = np.array([lx, ly, size[2] + 0.3])
                objects.append(Primitive(kind, center, sz, yaw, material))
    return objects, degenerate


# ----------------------------------------------------------------------------- meshes

_BOX_V = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (0.0, 1.0)])
_BOX_F = np.array([[0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3], [0, 1, 3], [0, 3, 2],
                   [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1], [2, 3, 7], [2, 7, 6]])


def _prism(n: int) -> tuple[np.ndarray, np.ndarray]:
    a = np.arange(n) * 2 * np.pi / n
    ring = np.stack([np.cos(a), np.sin(a)], 1)
    v = np.vstack([np.c_[ring, np.zeros(n)], np.c_[ring, np.ones(n)], [[0, 0, 0], [0, 0, 1]]])
    f = []
    for i in range(n):
        j = (i + 1) % n
        f += [[i, j, n + j], [i, n + j, n + i], [2 * n, j, i], [2 * n + 1, n + i, n + j]]
    return v, np.asarray(f)


_PRISM_V, _PRISM_F = _prism(6)
# Icosahedron (unit radius) for tree crowns, centred at z=0.5 of a unit-height box.
_phi = (1 + 5**0.5) / 2
_ICO_V = np.array([[-1, _phi, 0], [1, _phi, 0], [-1, -_phi, 0], [1, -_phi, 0], [0, -1, _phi], [0, 1, _phi],
                   [0, -1, -_phi], [0, 1, -_phi], [_phi, 0, -1], [_phi, 0, 1], [-_phi, 0, -1], [-_phi, 0, 1]])
_ICO_V = _ICO_V / np.linalg.norm(_ICO_V[0])
_ICO_F = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
                   [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8],
                   [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]])


def _primitive_mesh(o: Primitive) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    if o.kind == "box":
        v = _BOX_V * o.size
        f = _BOX_F
    elif o.kind == "prism":
        v = _PRISM_V * o.size
        f = _PRISM_F
    else:
        v = _ICO_V * np.array([o.size[0], o.size[1], o.size[2] / 2]) + np.array([0, 0, o.size[2] / 2])
        f = _ICO_F
    c, s = math.cos(o.yaw), math.sin(o.yaw)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    v = v @ R.T + o.center
    return v, f, np.full(len(f), REFL[o.material])


def _ground_mesh(world: World, x0: float, y0: float, size: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    cell = world.config.ground_cell_m
    n = int(math.ceil(size / cell))
    g = np.linspace(0, n * cell, n + 1)
    gx, gy = np.meshgrid(x0 + g, y0 + g, indexing="ij")
    xy = np.stack([gx.ravel(), gy.ravel()], 1)
    v = np.c_[xy, world.terrain.height(xy)]
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    a = (i * (n + 1) + j).ravel()
    b, c, d = a + (n + 1), a + 1, a + n + 2
    f = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    # Road or grass, from the distance of each triangle's centroid to the street centrelines.
    cent = v[f].mean(axis=1)[:, :2]
    dist = world._road_tree.query(cent)[0]
    refl = np.where(dist < world.config.road_half_width_m, REFL["road"], REFL["grass"])
    refl = np.where((dist >= world.config.road_half_width_m) & (dist < world.config.road_half_width_m
                                                               + world.config.sidewalk_m), 0.25, refl)
    return v, f, refl


def generate_world(config: CityConfig, seed: int) -> World:
    """Build the city for `seed` (deterministic)."""
    from scipy.spatial import cKDTree

    config.validate()
    rng = np.random.default_rng([seed, 1])
    graph = _street_graph(config, rng)
    terrain = Terrain(config.terrain_amplitude_m, config.terrain_wavelength_m, rng)
    objects, degenerate = _place_objects(config, graph, terrain, rng)
    margin = 130.0
    lo = graph.nodes.min(0) - margin
    hi = graph.nodes.max(0) + margin
    world = World(config, graph, terrain, objects, (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])),
                  degenerate)
    world._road_tree = cKDTree(np.concatenate(graph.polylines))
    t = config.tile_m
    for i, o in enumerate(objects):
        key = (int(math.floor(o.center[0] / t)), int(math.floor(o.center[1] / t)))
        world._tile_objects.setdefault(key, []).append(i)
    return world
