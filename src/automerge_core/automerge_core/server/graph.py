"""The clusters' pose graphs: which overlaps enter them, the solve, and the frozen segments.

Per cluster of more than one segment (automerge_core.server.backend does the GTSAM
work):

    accepted overlaps of the cluster  ->  maximum-weight spanning tree (initial T_map_odom)
                                      ->  graph overlaps: the tree's and each segment's heaviest
                                      ->  closure factors, at most max_factors_per_overlap each
                                      ->  solve, with the frozen segments as constants
                                      ->  median closure residual of every overlap, also of
                                          those left out of the graph (the consistency checks)

After an update, :meth:`ClusterGraphs.freeze_settled` freezes the oldest settled
segments of clusters that optimize more than max_optimized_segments, so a large
cluster's graph stays the size of that many; the frozen poses are stored.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import numpy as np

from automerge_core.geometry import inv_T
from automerge_core.server.backend import BackendConfig, ClosureFactor, PoseGraphBackend, closure_residuals_m
from automerge_core.server.clustering import ClusteringConfig, overlap_weight
from automerge_core.server.lcd import OverlapHypothesis
from automerge_core.server.segments import SegmentArrays
from automerge_core.server.store import KeyframeStore
from automerge_core.server.verify import Candidate

__all__ = ["ClusterGraphs", "GraphSolution", "Frozen", "LinkEdge"]

log = logging.getLogger(__name__)

# anchor (map frame) -> frozen segment -> (T_map_odom, (n, 4, 4) T_map_keyframe)
Frozen = dict[str, dict[str, tuple[np.ndarray, np.ndarray]]]
_Edge = tuple[OverlapHypothesis, np.ndarray, int]  # hypothesis, T_a_b, candidate index


@dataclass(frozen=True)
class LinkEdge:
    """A segment link the server holds (automerge_core.types.SegmentLink): seg_b continues
    seg_a; T_a_b: T_odomA_odomB, the motion model's; sigmas: (6,) [rx, ry, rz, x, y, z].

    In a cluster's graph it is one between-factor from seg_a's last keyframe to seg_b's
    first, with the link's own (weak) sigmas; the spanning tree uses it only where no
    overlap places seg_b.
    """

    seg_a: str
    seg_b: str
    T_a_b: np.ndarray
    sigmas: np.ndarray


@dataclass
class GraphSolution:
    """The solved pose graphs of all clusters.

    T_map_odom: segment -> (4, 4) pose of its odometry frame in its cluster's map;
    poses: segment -> (n, 4, 4) T_map_keyframe; residuals_m: candidate index -> median
    closure residual [m] of the overlaps within a cluster; frozen: anchor -> the
    segments the solve held frozen, in its frame.
    """

    T_map_odom: dict[str, np.ndarray]
    poses: dict[str, np.ndarray]
    residuals_m: dict[int, float]
    frozen: Frozen
    link_residuals_m: dict[int, float] = field(default_factory=dict)  # link index -> residual [m]


class ClusterGraphs:
    """Pose graphs of the clusters over the server's keyframe arrays, and the frozen segments."""

    def __init__(self, store: KeyframeStore, segments: dict[str, SegmentArrays], backend: BackendConfig,
                 clustering: ClusteringConfig, *, max_factors_per_overlap: int,
                 max_graph_overlaps_per_segment: int, max_optimized_segments: int):
        self.store, self.segments, self.clustering = store, segments, clustering
        self.backend = PoseGraphBackend(backend)
        self.max_factors_per_overlap = max_factors_per_overlap
        self.max_graph_overlaps_per_segment = max_graph_overlaps_per_segment
        self.max_optimized_segments = max_optimized_segments
        self.frozen: Frozen = store.frozen()
        # inside rounds(): anchor -> (the inputs of its cluster's last solve, that solve's solution)
        self._rounds: dict[str, tuple[tuple, GraphSolution]] | None = None

    def _odometry(self, seg: str) -> np.ndarray:
        s = self.segments[seg]
        return s.T[: s.n]

    def solve(self, clusters: list[list[str]], live: list[int], candidates: list[Candidate],
              links: dict[int, LinkEdge] | None = None, *, live_update: bool = False,
              judged: list[int] | tuple[int, ...] = ()) -> GraphSolution:
        """Pose graphs of the clusters from the ``live`` candidates (accepted, not contradicted)
        and the live segment links (index -> link). ``live_update``: a live (budgeted)
        update's, whose clusters drop the closures of overlaps that left incrementally
        (PoseGraphBackend.solve). ``judged``: candidates kept out of the graphs whose
        residuals (``residuals_m``) are taken from the poses the graphs settle on, where
        both segments share a cluster (the consistency rounds' probation)."""
        T_map_odom: dict[str, np.ndarray] = {}
        frozen_out: Frozen = {}
        poses: dict[str, np.ndarray] = {}
        residuals: dict[int, float] = {}
        link_residuals: dict[int, float] = {}
        cluster_of = {s: c for c, members in enumerate(clusters) for s in members}
        per_cluster: dict[int, list[int]] = {}
        for k in live:
            h = candidates[k].hypothesis
            if cluster_of[h.seg_a] == cluster_of[h.seg_b]:
                per_cluster.setdefault(cluster_of[h.seg_a], []).append(k)
        judged_of: dict[int, list[int]] = {}
        for k in judged:
            h = candidates[k].hypothesis
            if cluster_of[h.seg_a] == cluster_of[h.seg_b]:
                judged_of.setdefault(cluster_of[h.seg_a], []).append(k)
        links_of: dict[int, dict[int, LinkEdge]] = {}
        for j, ln in (links or {}).items():
            if ln.seg_a in cluster_of and cluster_of[ln.seg_a] == cluster_of.get(ln.seg_b):
                links_of.setdefault(cluster_of[ln.seg_a], {})[j] = ln
        anchors = set()
        for c, members in enumerate(clusters):
            if len(members) == 1 or (c not in per_cluster and c not in links_of):
                for s in members:
                    T_map_odom[s] = np.eye(4)
                    poses[s] = self._odometry(s).copy()
                continue
            anchor = members[0]
            anchors.add(anchor)
            inputs = (tuple(members), tuple(per_cluster.get(c, [])), tuple(judged_of.get(c, [])),
                      tuple(links_of.get(c, {})), live_update)
            kept = self._rounds.get(anchor) if self._rounds is not None else None
            if kept is not None and kept[0] == inputs:
                out = kept[1]
                self.backend.rebuilds["reused"] += 1  # (counted with the backend's solves)
            else:
                edges = [(candidates[k].hypothesis, candidates[k].T_a_b, k) for k in per_cluster.get(c, [])]
                only_judged = [(candidates[k].hypothesis, candidates[k].T_a_b, k) for k in judged_of.get(c, [])]
                out = self._solve_cluster(members, edges, links_of.get(c, {}), live_update, only_judged)
                if self._rounds is not None:
                    self._rounds[anchor] = (inputs, out)
            T_map_odom.update(out.T_map_odom)
            poses.update(out.poses)
            residuals.update(out.residuals_m)
            link_residuals.update(out.link_residuals_m)
            frozen_out.update(out.frozen)
        self.backend.keep_only(anchors)
        if self._rounds is not None:
            self._rounds = {a: v for a, v in self._rounds.items() if a in anchors}
        return GraphSolution(T_map_odom, poses, residuals, frozen_out, link_residuals)

    @contextlib.contextmanager
    def rounds(self) -> Iterator[None]:
        """A scope of solves over one list of candidates and links (one update's
        consistency rounds): inside it, a cluster whose inputs are those of its previous
        solve (the same members, candidate, judged and link indices, and kind of update)
        takes that solve's solution instead of solving again. That is exact: the cluster's
        iSAM2 has not changed since (only its own solves change it, and its state is
        dropped with the reuse when a round leaves the cluster out), and a solve with
        nothing new only reads it (its one mark, a live update's, the previous solve in
        the scope has set). The caller promises that the candidates, the links,
        the segments' keyframes and the frozen segments do not change inside the scope.
        Past 20,000 keyframes of the city's live run it took 6.4 of a live update's 17.5
        cluster solves; those had nothing new, so the time saved did not show
        (docs/results.md)."""
        self._rounds = {}
        try:
            yield
        finally:
            self._rounds = None

    def _link_factor(self, ln: LinkEdge) -> ClosureFactor:
        """The link as a between-factor of seg_a's last keyframe and seg_b's first."""
        Ta, Tb = self._odometry(ln.seg_a), self._odometry(ln.seg_b)
        return ClosureFactor(ln.seg_a, len(Ta) - 1, ln.seg_b, 0, inv_T(Ta[-1]) @ ln.T_a_b @ Tb[0], ln.sigmas)

    def _solve_cluster(self, members: list[str], edges: list[_Edge], links: dict[int, LinkEdge],
                       live_update: bool = False, judged: list[_Edge] | None = None) -> GraphSolution:
        """One cluster's pose graph (its part of :meth:`solve`'s GraphSolution)."""
        anchor = members[0]
        T_map_odom: dict[str, np.ndarray] = {}
        residuals: dict[int, float] = {}
        link_residuals: dict[int, float] = {}
        frozen_out: Frozen = {}
        init, tree = _spanning_tree(anchor, members, edges, self.clustering, list(links.values()))
        in_graph = _graph_edges(edges, tree, self.max_graph_overlaps_per_segment, self.clustering)
        own, others = self._frozen_in(anchor, members)
        frozen = dict(own)
        for segs in others.values():
            frozen.update(segs)
        odom = {s: self._odometry(s) for s in members if s not in frozen}
        # the tree places members relative to the anchor; the map frame has it at its frozen pose
        C = own[anchor][0] if anchor in own else np.eye(4)
        init = {s: C @ T for s, T in init.items()}
        init_group = {}
        for frame, segs in others.items():  # warm start: the tree's place of one member
            ref = next((s for s in sorted(segs) if s in init), None)
            if ref is not None:
                init_group[frame] = init[ref] @ inv_T(segs[ref][0])
        factors: list[ClosureFactor] = []
        owner: dict[tuple, int] = {}
        left_out: list[tuple[int, list[ClosureFactor]]] = []
        for h, T_a_b, k in edges:
            mine = self._overlap_factors(h, T_a_b)
            if k not in in_graph:
                left_out.append((k, mine))
                continue
            factors += mine
            owner.update((f.key(), k) for f in mine)
        left_out += [(k, self._overlap_factors(h, T_a_b)) for h, T_a_b, k in judged or []]  # evaluated only
        link_factors = {j: self._link_factor(ln) for j, ln in links.items()}
        factors += link_factors.values()
        sol = self.backend.solve(anchor, odom, factors, init, {s: P for s, (_, P) in own.items()},
                                 {f: {s: P for s, (_, P) in segs.items()} for f, segs in others.items()},
                                 init_group, live_update=live_update)
        T_map_odom.update(sol.T_map_odom)
        held = dict(own)
        for frame, segs in others.items():  # re-expressed in this cluster's frame
            G = sol.T_map_group[frame]
            held.update((s, (G @ T, sol.poses[s])) for s, (T, _) in segs.items())
        T_map_odom.update((s, T) for s, (T, _) in held.items())
        if held:
            frozen_out[anchor] = held
        by_overlap: dict[int, list[float]] = {}
        for key, r in sol.residuals_m.items():
            if key in owner:
                by_overlap.setdefault(owner[key], []).append(r)
        for j, f in link_factors.items():
            link_residuals[j] = sol.residuals_m[f.key()]  # (the backend gives every closure's)
        if left_out:  # judged by the poses the graph settled on
            out_f = [f for _, mine in left_out for f in mine]
            judged_r = closure_residuals_m(sol.poses, out_f, self.backend.z_weights(out_f)).tolist()
            at = 0
            for k, mine in left_out:
                by_overlap[k], at = judged_r[at: at + len(mine)], at + len(mine)
        for k, rs in by_overlap.items():
            residuals[k] = float(np.median(rs))
        return GraphSolution(T_map_odom, sol.poses, residuals, frozen_out, link_residuals)

    def _overlap_factors(self, h: OverlapHypothesis, T_a_b: np.ndarray) -> list[ClosureFactor]:
        """An overlap's closures: its factor_rows' matches, each T_kfA_kfB implied by T_a_b."""
        rows = factor_rows(len(h.idx_a), self.max_factors_per_overlap)
        ia, ib = h.idx_a[rows], h.idx_b[rows]
        rel = inv_T(self._odometry(h.seg_a)[ia]) @ T_a_b @ self._odometry(h.seg_b)[ib]
        return [ClosureFactor(h.seg_a, int(i), h.seg_b, int(j), T) for i, j, T in zip(ia, ib, rel)]

    def _frozen_in(self, anchor: str, members: list[str]) -> tuple[dict[str, tuple[np.ndarray, np.ndarray]], Frozen]:
        """The cluster's frozen segments, less those that grew or left: those in its
        anchor's frame, and the others by the frame (a former anchor) they froze in.
        A former anchor's frame that holds the anchor becomes the anchor's (moved so
        that the anchor's T_map_odom is the identity)."""
        member = set(members)
        by_frame: Frozen = {}
        for frame, segs in self.frozen.items():
            kept = {s: (T, P) for s, (T, P) in segs.items() if s in member and len(P) == self.segments[s].n}
            if kept:
                by_frame[frame] = kept
        own = by_frame.pop(anchor, {})
        holder = next((f for f, segs in by_frame.items() if anchor in segs), None)
        if not own and holder is not None:
            M = inv_T(by_frame[holder][anchor][0])
            own = {s: (M @ T, M @ P) for s, (T, P) in by_frame.pop(holder).items()}
        return own, by_frame

    def freeze_settled(self, clusters: list[list[str]], solution: GraphSolution,
                       settled: Callable[[str], bool]) -> None:
        """After an update: freeze the oldest settled segments of clusters that optimize
        more than ``max_optimized_segments``, down to half of them (the solve's frozen
        ones stay frozen); stored when the set changes."""
        cap = self.max_optimized_segments
        frozen_now: Frozen = {}
        for members in clusters:
            anchor = members[0]
            frozen = dict(solution.frozen.get(anchor, {}))
            free = [s for s in members if s not in frozen]
            if len(free) > cap:
                oldest = sorted((s for s in free if settled(s)),
                                key=lambda s: (int(self.segments[s].stamps[0]), s))
                for s in oldest[: len(free) - cap // 2]:
                    frozen[s] = (solution.T_map_odom[s].copy(), solution.poses[s].copy())
                if oldest:
                    log.info("cluster %s: %d of %d segments frozen", anchor, len(frozen), len(members))
            if frozen:
                frozen_now[anchor] = frozen
        if {a: set(f) for a, f in frozen_now.items()} != {a: set(f) for a, f in self.frozen.items()}:
            self.store.replace_frozen(frozen_now)
        self.frozen = frozen_now

    def num_frozen(self) -> int:
        return sum(len(f) for f in self.frozen.values())


def factor_rows(n: int, k: int) -> list[int]:
    """Of an overlap's n matches, the rows that become factors: at most k, evenly spread,
    the first and the last included (the ends carry the overlap's rotation)."""
    if n <= k:
        return list(range(n))
    return np.unique(np.linspace(0, n - 1, k).round().astype(int)).tolist()


def _graph_edges(edges: list[_Edge], tree: set[int], per_segment: int, ccfg: ClusteringConfig) -> set[int]:
    """Overlap indices for the pose graph: the spanning tree's, and each segment's
    ``per_segment`` heaviest (at most per_segment * segments beyond the tree)."""
    ranked: dict[str, list[tuple[float, int]]] = {}
    for h, _, k in edges:
        w = overlap_weight(h.length_m, h.feature_distance, ccfg)
        for seg in (h.seg_a, h.seg_b):
            ranked.setdefault(seg, []).append((-w, k))
    keep = set(tree)
    for lst in ranked.values():
        keep.update(k for _, k in sorted(lst)[:per_segment])
    return keep


def _spanning_tree(anchor: str, members: list[str], edges: list[_Edge], ccfg: ClusteringConfig,
                   links: list[LinkEdge] | None = None) -> tuple[dict[str, np.ndarray], set[int]]:
    """Initial T_map_odom per member from the anchor along the maximum-weight spanning
    tree, and the tree's overlap indices. Segment links (weaker than any registered
    overlap) place a member only where no overlap reaches it."""
    T = {anchor: np.eye(4)}
    used: set[int] = set()
    ranked = sorted(edges, key=lambda e: (-overlap_weight(e[0].length_m, e[0].feature_distance, ccfg),
                                          e[0].seg_a, e[0].seg_b, e[0].direction))
    ordered = sorted(links or [], key=lambda ln: (ln.seg_a, ln.seg_b))
    changed = True
    while changed and len(T) < len(members):
        changed = False
        for h, T_a_b, k in ranked:
            if h.seg_a in T and h.seg_b not in T:
                T[h.seg_b] = T[h.seg_a] @ T_a_b
            elif h.seg_b in T and h.seg_a not in T:
                T[h.seg_a] = T[h.seg_b] @ inv_T(T_a_b)
            else:
                continue
            used.add(k)
            changed = True
            break
        if changed:
            continue
        for ln in ordered:
            if ln.seg_a in T and ln.seg_b not in T:
                T[ln.seg_b] = T[ln.seg_a] @ ln.T_a_b
            elif ln.seg_b in T and ln.seg_a not in T:
                T[ln.seg_a] = T[ln.seg_b] @ inv_T(ln.T_a_b)
            else:
                continue
            changed = True
            break
    return T, used
