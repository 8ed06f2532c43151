"""Consistency rounds: weights, clusters, pose graphs, contradictions, until they agree.

Each round takes the accepted overlaps not contradicted so far (the live ones):

    overlap weights per pair  ->  spectral clusters  ->  pose graphs (automerge_core.server.graph)
        ->  per cluster, the weakest overlap whose median closure residual exceeds the
            tolerance is contradicted (its weight goes), and the round repeats;
        ->  none: segments whose contradicted overlaps weigh at least ``ambiguity_ratio``
            times their live ones are held out (all their overlaps contradicted), and
            the round repeats; none either: done.

So a merge made on weak early evidence is undone when later overlaps contradict it.

A live update starts from the previous update's contradictions (``probation``: those its
graphs disagreed with, unchanged since, and ``held``: the overlaps of the segments it held
out): they stay out of the graphs and are judged by the poses the graphs settle on without
them; one that now agrees within the tolerance is restored and the round repeats. The
one-shot merge (an unbudgeted update) starts from none. Without it, every live update put
the same wrong overlaps into the graphs, found them contradicted and took them out again:
two iSAM2 steps of a second or more each on a city-scale cluster. Held-out segments were
put back and held out again at every update past 13,000-17,000 keyframes of the city, each
time a rebuild of their cluster (docs/results.md, City scale).

Segment links (the pieces of one recording, automerge_core.server.graph.LinkEdge) tie
their segments into one node of the clustering and enter the graphs as weak
factors; a link whose residual in the optimized graph exceeds the tolerance and
three of its own position sigmas is contradicted too (the evidence says the pieces
cannot join like this), and the round repeats without it.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Collection
from dataclasses import dataclass, field

from automerge_core.server.clustering import ClusteringConfig, overlap_weight, spectral_clusters
from automerge_core.server.graph import GraphSolution, LinkEdge
from automerge_core.server.verify import Candidate

__all__ = ["Consensus", "consistency_rounds"]

log = logging.getLogger(__name__)

# (clusters, live candidates, candidates, live links, judged=candidates judged by the poses only)
Solve = Callable[..., GraphSolution]


@dataclass
class Consensus:
    """What the consistency rounds settled on (indices into the candidates).

    clusters: lists of segment ids, as spectral_clusters orders them; cluster_of:
    segment -> index into clusters; weights: (a, b) -> summed weight of the live
    overlaps of the pair; solution: the last round's pose graphs; accepted: the
    candidates whose registration passed; contradicted: index -> why it was dropped;
    by_residual: those of them the graphs disagreed with; held: those dropped because
    their segment was held out (the next live update's probation).
    """

    clusters: list[list[str]]
    cluster_of: dict[str, int]
    weights: dict[tuple[str, str], float]
    solution: GraphSolution
    accepted: list[int]
    contradicted: dict[int, str]
    links_contradicted: dict[int, str] = field(default_factory=dict)
    by_residual: list[int] = field(default_factory=list)
    held: list[int] = field(default_factory=list)


def consistency_rounds(segs: list[str], candidates: list[Candidate], solve: Solve, clustering: ClusteringConfig,
                       *, tolerance_m: float, max_rounds: int, ambiguity_ratio: float,
                       links: list[LinkEdge] | None = None, probation: Collection[int] = (),
                       held: Collection[int] = ()) -> Consensus:
    """Up to ``max_rounds`` drop-and-recluster rounds (plus the final solve) over the
    candidates; ``probation``, ``held``: accepted candidates that start contradicted, and
    held out (a live update's, see the module docstring)."""
    accepted = [k for k, c in enumerate(candidates) if c.accepted]
    on_probation = sorted(set(probation) & set(accepted))
    on_hold = sorted((set(held) & set(accepted)) - set(on_probation))
    contradicted: dict[int, str] = {k: "contradicted by its cluster (as in the previous update)"
                                    for k in on_probation}
    contradicted.update({k: "ambiguous: its segment's overlaps placed it inconsistently (in the previous update)"
                         for k in on_hold})
    links_contradicted: dict[int, str] = {}
    by_residual: list[int] = list(on_probation)  # the contradicted ones the optimized graphs disagree with
    held_out_k: list[int] = list(on_hold)  # those of the segments held out
    for round_ in range(max_rounds + 1):
        live = [k for k in accepted if k not in contradicted]
        live_links = {j: ln for j, ln in enumerate(links or []) if j not in links_contradicted}
        weights = _pair_weights(candidates, live, clustering)
        clusters = spectral_clusters(segs, weights, clustering, [(ln.seg_a, ln.seg_b) for ln in live_links.values()])
        judged = [k for k in on_probation + on_hold if k in contradicted]
        solution = solve(clusters, live, candidates, live_links, judged=judged)
        weakest = _weakest_disagreeing(candidates, live, clusters, solution.residuals_m, tolerance_m, clustering)
        if round_ == max_rounds:
            break
        agree = [k for k in judged if solution.residuals_m.get(k, float("inf")) <= tolerance_m]
        if agree:  # the graphs settled where these fit after all: back in, and again
            log.debug("round %d: restored %s", round_, [_name(candidates[k]) for k in agree])
            for k in agree:
                del contradicted[k]
                (by_residual if k in by_residual else held_out_k).remove(k)
            continue
        broken = {j: r for j, r in solution.link_residuals_m.items()
                  if r > max(tolerance_m, 3.0 * float(live_links[j].sigmas[3:].max()))}
        if broken:
            log.debug("round %d: links contradicted %s", round_,
                      [f"{live_links[j].seg_a}-{live_links[j].seg_b}" for j in broken])
            for j, r in broken.items():
                links_contradicted[j] = f"contradicted by its cluster (residual {r:.1f} m)"
            continue
        if weakest:
            log.debug("round %d: contradicted %s", round_,
                      [f"{_name(candidates[k])} ({-neg_r:.1f} m)" for _, neg_r, k in weakest.values()])
            for _, neg_r, k in weakest.values():
                contradicted[k] = f"contradicted by its cluster (median residual {-neg_r:.1f} m)"
                by_residual.append(k)
            continue
        held_out = _ambiguous(candidates, live, by_residual, ambiguity_ratio, clustering)
        if not held_out:
            break
        log.debug("round %d: held out %s", round_, sorted(held_out))
        for k in live:
            h = candidates[k].hypothesis
            seg = h.seg_a if h.seg_a in held_out else h.seg_b if h.seg_b in held_out else None
            if seg is not None:
                contradicted[k] = f"ambiguous: {seg}'s overlaps place it inconsistently"
                held_out_k.append(k)
    cluster_of = {s: c for c, members in enumerate(clusters) for s in members}
    return Consensus(clusters, cluster_of, weights, solution, accepted, contradicted, links_contradicted,
                     by_residual, held_out_k)


def _name(c: Candidate) -> str:
    h = c.hypothesis
    return f"{h.seg_a}-{h.seg_b} ({h.direction}, {len(h.idx_a)} matches)"


def _weight(c: Candidate, clustering: ClusteringConfig) -> float:
    h = c.hypothesis
    return overlap_weight(h.length_m, h.feature_distance, clustering)


def _pair_weights(candidates: list[Candidate], live: list[int],
                  clustering: ClusteringConfig) -> dict[tuple[str, str], float]:
    """(a, b) -> summed weight of the pair's live overlaps."""
    weights: dict[tuple[str, str], float] = {}
    for k in live:
        h = candidates[k].hypothesis
        weights[(h.seg_a, h.seg_b)] = weights.get((h.seg_a, h.seg_b), 0.0) + _weight(candidates[k], clustering)
    return weights


def _weakest_disagreeing(candidates: list[Candidate], live: list[int], clusters: list[list[str]],
                         residuals_m: dict[int, float], tolerance_m: float,
                         clustering: ClusteringConfig) -> dict[int, tuple[float, float, int]]:
    """Per cluster, the weakest overlap among those its optimized graph disagrees with:
    cluster -> (weight, -residual, candidate index)."""
    weakest: dict[int, tuple[float, float, int]] = {}
    cluster_of = {s: c for c, members in enumerate(clusters) for s in members}
    for k in live:
        h = candidates[k].hypothesis
        if cluster_of[h.seg_a] != cluster_of[h.seg_b]:
            continue
        r = residuals_m.get(k)
        if r is not None and r > tolerance_m:
            c = cluster_of[h.seg_a]
            cand = (_weight(candidates[k], clustering), -r, k)
            if c not in weakest or cand < weakest[c]:
                weakest[c] = cand
    return weakest


def _ambiguous(candidates: list[Candidate], live: list[int], contradicted: list[int], ratio: float,
               clustering: ClusteringConfig) -> set[str]:
    """Segments whose contradicted overlaps weigh >= ratio times their live ones."""
    live_w: dict[str, float] = {}
    contra_w: dict[str, float] = {}
    for ks, acc in ((live, live_w), (contradicted, contra_w)):
        for k in ks:
            h = candidates[k].hypothesis
            w = _weight(candidates[k], clustering)
            for seg in (h.seg_a, h.seg_b):
                acc[seg] = acc.get(seg, 0.0) + w
    return {seg for seg, w in contra_w.items() if seg in live_w and w >= ratio * live_w[seg]}
