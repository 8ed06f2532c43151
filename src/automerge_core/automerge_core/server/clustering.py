"""Overlap weights and incremental spectral clustering of the segment graph (paper Section VI).

Overlap weight.  The paper weighs an edge of the trajectory graph by how long
the two trajectories overlap and how similar their descriptors are there, with
a normalising constant C_w and a small epsilon.  We use

    omega_ij = L_ij / (C_w * (d_ij + epsilon))

with L_ij the overlap length [m] (path length spanned by the accepted
matches), d_ij the mean feature (cosine) distance of those matches and
epsilon = 1e-4 keeping identical descriptors finite.  Long, similar overlaps
weigh more; the weight of a pair is *reinforced* (summed) over its accepted
overlaps (both traversal directions, and every revisit that a grown block
reveals).

Clustering.  Nodes are segments; W holds the pair weights and, on the
diagonal, ``self_weight`` (a segment's confidence in itself: without it a
single weak link would always merge two lone segments, since a two-node
graph's normalised spectrum is {0, 2} whatever the link's weight).  Per
connected component we build the degree matrix D and the *symmetric
normalised* Laplacian L = I - D^-1/2 W D^-1/2.  The paper writes L = W - D,
the (negated) unnormalised Laplacian; its eigenvalues scale with the weights
(so a fixed theta would depend on C_w and on how long segments are) and its
cut favours chopping off single low-degree segments.  The normalised
Laplacian's eigenvalues lie in [0, 2] independently of the weights' scale and
its relaxation is the normalised cut (Shi-Malik / Ng-Jordan-Weiss), which is
what the paper's k-means step approximates.  k = number of eigenvalues
<= theta; k-means on the row-normalised first k eigenvectors; every cluster
is split into its connected parts.  An eigenvalue threshold alone also cuts
long chains of strong links (a path graph's spectral gap shrinks with its
length), so two resulting clusters are joined back while the weight between
them is at least ``merge_back_ratio`` times the smaller of their mean
(weighted) degrees: only links weak *relative to the clusters they join* stay
cut.  Labels are deterministic: the
k-means seeds are chosen by farthest-point from the smallest segment id, and
clusters are ordered by their smallest segment id.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from automerge_core.errors import ConfigError

__all__ = ["ClusteringConfig", "overlap_weight", "spectral_clusters", "connected_components"]


@dataclass
class ClusteringConfig:
    """Overlap weights and spectral clustering.

    c_w_m: C_w, the overlap length [m] that counts as one unit of evidence.
    epsilon: the paper's epsilon (1e-4) in the weight's denominator.
    self_weight: diagonal of W (see module docstring), in weight units.
    theta: eigenvalues of the normalised Laplacian <= theta each count one
        cluster (k).
    kmeans_iterations: iterations of the k-means on the spectral embedding.
    merge_back_ratio: clusters of one component are joined again while the
        weight between them is at least this fraction of the smaller of their
        mean weighted degrees (self weight included).
    """

    c_w_m: float = 100.0
    epsilon: float = 1e-4
    self_weight: float = 1.0
    theta: float = 0.1
    kmeans_iterations: int = 100
    merge_back_ratio: float = 0.2

    def validate(self) -> None:
        if self.c_w_m <= 0 or self.epsilon <= 0 or self.self_weight < 0:
            raise ConfigError("clustering.c_w_m, epsilon > 0 and self_weight >= 0 required")
        if not 0.0 <= self.theta < 2.0:
            raise ConfigError("clustering.theta must be in [0, 2)")


def overlap_weight(length_m: float, feature_distance: float, config: ClusteringConfig) -> float:
    """omega_ij = L_ij / (C_w (d_ij + epsilon))."""
    return float(length_m / (config.c_w_m * (max(feature_distance, 0.0) + config.epsilon)))


def connected_components(nodes: list[str], weights: dict[tuple[str, str], float]) -> list[list[str]]:
    """Components of the graph of positive weights, each sorted, ordered by first id."""
    parent = {n: n for n in nodes}

    def find(x: str) -> str:
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for (a, b), w in weights.items():
        if w > 0 and a in parent and b in parent:
            ra, rb = find(a), find(b)
            if ra != rb:
                parent[max(ra, rb)] = min(ra, rb)
    groups: dict[str, list[str]] = {}
    for n in sorted(nodes):
        groups.setdefault(find(n), []).append(n)
    return sorted(groups.values(), key=lambda g: g[0])


def _kmeans_rows(X: np.ndarray, k: int, iterations: int) -> np.ndarray:
    """Deterministic k-means: farthest-point seeds from row 0."""
    centres = [0]
    d = np.linalg.norm(X - X[0], axis=1)
    for _ in range(1, k):
        nxt = int(np.argmax(d))
        centres.append(nxt)
        d = np.minimum(d, np.linalg.norm(X - X[nxt], axis=1))
    C = X[centres].copy()
    labels = np.zeros(len(X), dtype=int)
    for _ in range(iterations):
        labels = np.argmin(np.linalg.norm(X[:, None, :] - C[None], axis=2), axis=1)
        newC = np.array([X[labels == c].mean(0) if np.any(labels == c) else C[c] for c in range(k)])
        if np.allclose(newC, C):
            break
        C = newC
    return labels


def _merge_back(parts: list[list[int]], W: np.ndarray, deg: np.ndarray, ratio: float) -> list[list[int]]:
    """Join parts greedily (strongest relative link first) while the link is not weak."""
    parts = [sorted(p) for p in parts]
    while len(parts) > 1:
        best = None
        for i in range(len(parts)):
            for j in range(i + 1, len(parts)):
                cut = W[np.ix_(parts[i], parts[j])].sum()
                if cut <= 0:
                    continue
                rel = cut / min(deg[parts[i]].mean(), deg[parts[j]].mean())
                if rel >= ratio and (best is None or rel > best[0]):
                    best = (rel, i, j)
        if best is None:
            break
        _, i, j = best
        parts[i] = sorted(parts[i] + parts[j])
        del parts[j]
    return parts


def spectral_clusters(nodes: list[str], weights: dict[tuple[str, str], float],
                      config: ClusteringConfig, tied: list[tuple[str, str]] | None = None) -> list[list[str]]:
    """Clusters of segments (sorted lists, ordered by smallest id).

    tied: pairs that always share a cluster (the pieces of one recording, linked
    across an odometry restart): each connected set of tied segments is clustered
    as one node, whose weights to the others are its members' summed. A recording
    is one trajectory; the normalised cut must not cut it where its odometry broke.
    """
    if tied:
        groups = connected_components(nodes, {pair: 1.0 for pair in tied})
        rep = {m: g[0] for g in groups for m in g}
        contracted: dict[tuple[str, str], float] = {}
        for (a, b), w in weights.items():
            ra, rb = rep.get(a, a), rep.get(b, b)
            if ra != rb and w > 0:
                key = (min(ra, rb), max(ra, rb))
                contracted[key] = contracted.get(key, 0.0) + w
        group_of = {g[0]: g for g in groups}
        out_tied = [sorted(m for r in c for m in group_of[r])
                    for c in spectral_clusters([g[0] for g in groups], contracted, config)]
        return sorted(out_tied, key=lambda c: c[0])
    out: list[list[str]] = []
    for comp in connected_components(nodes, weights):
        if len(comp) == 1:
            out.append(comp)
            continue
        pos = {n: i for i, n in enumerate(comp)}
        n = len(comp)
        W = np.eye(n) * config.self_weight
        sub: dict[tuple[str, str], float] = {}
        for (a, b), w in weights.items():
            if a in pos and b in pos and w > 0:
                W[pos[a], pos[b]] += w
                W[pos[b], pos[a]] += w
                sub[(a, b)] = w
        deg = W.sum(1)
        dinv = 1.0 / np.sqrt(deg)
        Lsym = np.eye(n) - dinv[:, None] * W * dinv[None, :]
        evals, evecs = np.linalg.eigh(Lsym)
        k = max(1, int(np.sum(evals <= config.theta + 1e-12)))
        if k == 1:
            out.append(comp)
            continue
        U = evecs[:, :k]
        U = U / np.maximum(np.linalg.norm(U, axis=1, keepdims=True), 1e-12)
        labels = _kmeans_rows(U, k, config.kmeans_iterations)
        parts: list[list[int]] = []
        for lab in sorted(set(labels.tolist())):
            members = [comp[i] for i in range(n) if labels[i] == lab]
            parts.extend([[pos[m] for m in g] for g in connected_components(members, sub)])
        for part in _merge_back(parts, W, deg, config.merge_back_ratio):
            out.append([comp[i] for i in part])
    return sorted((sorted(c) for c in out), key=lambda c: c[0])
