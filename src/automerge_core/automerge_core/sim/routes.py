"""Routes on the street graph: segments, planned overlaps, measured overlaps.

A segment is a walk on the street graph that starts part-way along a street.
Overlapping segments are built around a shared run of streets (driven in the
same or the reverse direction) with their own walks before and after it;
isolated segments are drawn until they overlap nothing. The overlap lengths
written to the ground truth are measured on the final paths, not assumed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from automerge_core.errors import AutoMergeError
from automerge_core.sim.world import StreetGraph

__all__ = ["Route", "random_walk", "overlap_route", "straight_route", "route_polyline", "measure_overlaps",
           "OVERLAP_LATERAL_M"]

OVERLAP_LATERAL_M = 10.0


@dataclass
class Route:
    """Directed edges [(edge, from_node)], the start/end trim [m], the lane offset [m, to the right]."""

    steps: list[tuple[int, int]]
    trim_start_m: float
    trim_end_m: float
    lane_offset_m: float


def _next_edges(graph: StreetGraph, node: int, came_by: int | None, heading: np.ndarray | None,
                avoid: set[int], used: set[int], rng: np.random.Generator) -> tuple[int, int] | None:
    opts = [(e, o) for e, o in graph.adjacency[node] if e != came_by]
    if not opts:
        return None
    w = []
    for e, _ in opts:
        pl = graph.directed(e, node)
        d = pl[min(4, len(pl) - 1)] - pl[0]
        d = d / max(np.linalg.norm(d), 1e-9)
        straight = 1.0 if heading is None else float(d @ heading)
        weight = 1.0 + 1.5 * max(straight, 0.0)
        if e in avoid:
            weight *= 0.02
        if e in used:
            weight *= 0.05
        w.append(weight)
    p = np.asarray(w) / sum(w)
    k = int(rng.choice(len(opts), p=p))
    return opts[k]


def _end_heading(pl: np.ndarray) -> np.ndarray:
    d = pl[-1] - pl[-min(5, len(pl))]
    return d / max(float(np.linalg.norm(d)), 1e-9)


def _walk(graph: StreetGraph, node: int, came_by: int | None, length_m: float, avoid: set[int],
          rng: np.random.Generator) -> list[tuple[int, int]]:
    """Walk from `node` until `length_m` is covered; returns directed steps."""
    steps: list[tuple[int, int]] = []
    used: set[int] = set()
    heading = None
    if came_by is not None:
        heading = _end_heading(graph.directed(came_by, [n for n in graph.edges[came_by] if n != node][0]))
    total = 0.0
    while total < length_m:
        nxt = _next_edges(graph, node, came_by, heading, avoid, used, rng)
        if nxt is None:
            break
        e, other = nxt
        steps.append((e, node))
        used.add(e)
        heading = _end_heading(graph.directed(e, node))
        total += float(graph.lengths[e])
        came_by, node = e, other
    return steps


def _end_node(graph: StreetGraph, step: tuple[int, int]) -> int:
    e, frm = step
    u, v = graph.edges[e]
    return v if frm == u else u


def random_walk(graph: StreetGraph, length_m: float, rng: np.random.Generator,
                lane_offset_m: float, avoid: set[int] = frozenset()) -> Route:  # type: ignore[assignment]
    """A segment of about `length_m` starting part-way along a random street."""
    e = int(rng.integers(len(graph.edges)))
    frm = graph.edges[e][int(rng.integers(2))]
    trim = float(rng.uniform(0.1, 0.6) * graph.lengths[e])
    first = (e, frm)
    rest = _walk(graph, _end_node(graph, first), e, length_m - (graph.lengths[e] - trim), set(avoid), rng)
    steps = [first] + rest
    return _trimmed(graph, steps, trim, length_m, lane_offset_m)


def straight_route(graph: StreetGraph, start_xy: tuple[float, float], heading_rad: float, length_m: float,
                   lane_offset_m: float, trim_start_m: float = 0.0) -> Route:
    """A segment that drives straight on from the intersection nearest ``start_xy``: at every
    intersection the street closest to ``heading_rad`` (within 30 deg; it stops where none
    is), ``trim_start_m`` into the first street, about ``length_m`` long. On a regular grid
    two such routes on parallel streets share no road (the look-alike preset's bait pair)."""
    want = np.array([np.cos(heading_rad), np.sin(heading_rad)])
    node = int(np.argmin(np.linalg.norm(graph.nodes - np.asarray(start_xy, float), axis=1)))
    steps: list[tuple[int, int]] = []
    total = -trim_start_m
    while total < length_m:
        best, best_cos = None, np.cos(np.radians(30.0))
        for e, other in graph.adjacency[node]:
            d = graph.nodes[other] - graph.nodes[node]
            c = float(d @ want) / max(float(np.linalg.norm(d)), 1e-9)
            if c > best_cos and all(e != s for s, _ in steps):
                best, best_cos = (e, other), c
        if best is None:
            break
        steps.append((best[0], node))
        total += float(graph.lengths[best[0]])
        node = best[1]
    if not steps:
        raise AutoMergeError(f"no street from {start_xy} towards {heading_rad:.2f} rad")
    return _trimmed(graph, steps, trim_start_m, length_m, lane_offset_m)


def _trimmed(graph: StreetGraph, steps: list[tuple[int, int]], trim_start: float, length_m: float,
             lane_offset_m: float) -> Route:
    total = float(sum(graph.lengths[e] for e, _ in steps)) - trim_start
    trim_end = max(0.0, min(total - length_m, graph.lengths[steps[-1][0]] * 0.9))
    return Route(steps, trim_start, trim_end, lane_offset_m)


def overlap_route(graph: StreetGraph, ref: Route, overlap_m: float, before_m: float, after_m: float,
                  reverse: bool, rng: np.random.Generator, lane_offset_m: float) -> Route:
    """A segment that drives `overlap_m` of `ref`'s streets (same or reverse direction)."""
    ref_steps = ref.steps if not reverse else [(e, _end_node(graph, (e, f))) for e, f in ref.steps[::-1]]
    n = len(ref_steps)
    # Choose a contiguous run of whole streets whose length is closest to overlap_m.
    # The first and last streets of ref are only partly driven: avoid them when possible.
    lo, hi = (1, n - 1) if n >= 3 else (0, n)
    best, best_err = (lo, lo + 1), np.inf
    for i in range(lo, hi):
        acc = 0.0
        for j in range(i, hi):
            acc += float(graph.lengths[ref_steps[j][0]])
            err = abs(acc - overlap_m) + rng.uniform(0, 5)
            if err < best_err:
                best, best_err = (i, j + 1), err
    run = ref_steps[best[0]:best[1]]
    ref_edges = {e for e, _ in ref.steps}
    start_node = run[0][1]
    # Walk backwards from the run's first node, then reverse that walk.
    back = _walk(graph, start_node, run[0][0], before_m, ref_edges, rng)
    before = [(e, _end_node(graph, (e, f))) for e, f in back[::-1]]
    after = _walk(graph, _end_node(graph, run[-1]), run[-1][0], after_m, ref_edges, rng)
    steps = before + run + after
    first_len = float(graph.lengths[steps[0][0]])
    # Trim the start so that about before_m precede the run.
    pre = float(sum(graph.lengths[e] for e, _ in before))
    trim = float(np.clip(pre - before_m, 0.0, first_len * 0.9)) if before else 0.0
    total = before_m + sum(graph.lengths[e] for e, _ in run) + after_m
    return _trimmed(graph, steps, trim, float(total), lane_offset_m)


def route_polyline(graph: StreetGraph, route: Route, spacing_m: float = 1.0) -> np.ndarray:
    """The route's centreline shifted by its lane offset, resampled every `spacing_m`."""
    pts = [graph.directed(e, f) for e, f in route.steps]
    pl = np.concatenate([pts[0]] + [p[1:] for p in pts[1:]])
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pl, axis=0), axis=1))])
    s = np.arange(route.trim_start_m, cum[-1] - route.trim_end_m, spacing_m)
    if len(s) < 4:
        raise AutoMergeError("route shorter than its trims")
    xy = np.stack([np.interp(s, cum, pl[:, 0]), np.interp(s, cum, pl[:, 1])], 1)
    tang = np.gradient(xy, axis=0)
    tang /= np.maximum(np.linalg.norm(tang, axis=1, keepdims=True), 1e-9)
    right = np.stack([tang[:, 1], -tang[:, 0]], 1)
    return xy + right * route.lane_offset_m


def measure_overlaps(paths: dict[str, np.ndarray], spacing_m: float = 1.0, lateral_m: float = OVERLAP_LATERAL_M,
                     min_length_m: float = 20.0) -> list[dict]:
    """Overlaps between world-frame paths (dense, ~spacing_m): stretches within
    `lateral_m` of each other with parallel headings, per direction."""
    from scipy.spatial import cKDTree

    names = list(paths)
    tang = {}
    for n in names:
        t = np.gradient(paths[n], axis=0)
        tang[n] = t / np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-9)
    trees = {n: cKDTree(paths[n]) for n in names}
    lo = {n: paths[n].min(0) - lateral_m for n in names}
    hi = {n: paths[n].max(0) + lateral_m for n in names}
    out = []
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            if np.any(lo[a] > hi[b]) or np.any(lo[b] > hi[a]):
                continue  # bounding boxes apart: no overlap
            lengths = {}
            for direction, sign in (("same", 1.0), ("reverse", -1.0)):
                per = []
                for p, q in ((a, b), (b, a)):
                    d, k = trees[q].query(paths[p], distance_upper_bound=lateral_m)
                    ok = np.isfinite(d)
                    cos = np.zeros(len(d))
                    cos[ok] = np.einsum("ij,ij->i", tang[p][ok], tang[q][k[ok]])
                    per.append(float(np.count_nonzero(ok & (sign * cos > 0.7))) * spacing_m)
                lengths[direction] = min(per)
            for direction, length in lengths.items():
                if length >= min_length_m:
                    out.append({"a": a, "b": b, "length_m": round(length, 1), "direction": direction})
    return out
