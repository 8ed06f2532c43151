"""Synthetic multi-segment scenarios with known answers for the server tests."""

from __future__ import annotations

import dataclasses
import random
from functools import lru_cache

import numpy as np

from automerge_core.eval.synthetic import (SyntheticWorld, continue_walk, follow_path, make_segment,
                                           random_walk)
from automerge_core.geometry import inv_T


@lru_cache(maxsize=2)
def world(seed: int = 1) -> SyntheticWorld:
    return SyntheticWorld(seed=seed, extent_m=600.0)


@lru_cache(maxsize=4)
def scenario(seed: int = 0, n_a: int = 50):
    """A; B follows A (same direction, 2 m lateral); C drives A backwards (3 m lateral);
    D is elsewhere. Returns {name: SyntheticSegment}."""
    w = world()
    rng = np.random.default_rng(seed)
    pA = random_walk(rng, n_a, start_xy=(-120, -60), heading_rad=0.3)
    pB = continue_walk(rng, follow_path(pA, 8, n_a - 10, lateral_m=2.0, phase_m=2.5), 12)
    pC = continue_walk(rng, follow_path(pA, 15, n_a, reverse=True, lateral_m=-3.0, phase_m=1.0), 10)
    pD = random_walk(rng, 35, start_xy=(180, 150), heading_rad=2.0)
    return {n: make_segment(w, n, p, rng, stamp0_ns=(k + 1) * 10**12)
            for k, (n, p) in enumerate(zip("ABCD", [pA, pB, pC, pD]))}


def true_T_map_odom(segs, anchor: str, name: str) -> np.ndarray:
    return inv_T(segs[anchor].T_world_odom) @ segs[name].T_world_odom


def placement_error_m(segs, anchor: str, name: str, T_map_odom: np.ndarray) -> float:
    """Largest displacement of the segment's keyframes between estimated and true placement."""
    P = np.array([kf.T_odom_keyframe[:3, 3] for kf in segs[name].keyframes])
    T = true_T_map_odom(segs, anchor, name)
    e = (P @ T_map_odom[:3, :3].T + T_map_odom[:3, 3]) - (P @ T[:3, :3].T + T[:3, 3])
    return float(np.max(np.linalg.norm(e, axis=1)))


def interleaved_stream(segs, seed: int) -> list:
    """The agents' keyframes interleaved at random, as a server receives them (each agent's
    in order), with their sub-maps stripped (they travel on request)."""
    rng = random.Random(seed)
    queues = {n: list(s.keyframes) for n, s in segs.items()}
    out = []
    while any(queues.values()):
        n = rng.choice(sorted(k for k, q in queues.items() if q))
        out.append(dataclasses.replace(queues[n].pop(0), submap=None))
    return out
