"""Adaptive loop closure detection between two segments (paper Section V).

Pipeline for one pair of segments (a, b):

1. cosine difference matrix ``D[i, j] = 1 - <desc_a[i], desc_b[j]>``;
2. sequence matching along both diagonals: keyframes are equally spaced
   (about 5 m), so a traversal in the same direction is a slope +1 diagonal
   and a reverse traversal a slope -1 diagonal; the sequence cost of a cell is
   the mean of ``D`` over a window of ``sequence_length`` cells on that
   diagonal, centred on the cell.  It is computed block-wise with
   ``sequence_length`` shifted slice additions, so the cost is
   O(sequence_length * size of the matrix), and *incrementally*: when a
   segment grows only the new rows/columns are computed (a cell's value never
   changes once its whole window exists);
3. candidates: the best cell of every row and of every column, per direction,
   whose cost is under ``max_sequence_cost`` and stands out from the pair's
   typical cost: under ``max_relative_cost`` times the pair's mean sequence
   cost, or ``min_cost_zscore`` standard deviations below it (adaptive:
   all-positive descriptors have small cosine distances everywhere, so only the
   contrast with the pair's own costs is meaningful; the relative bound suits
   widely spread costs such as Scan Context's, the z-score tightly concentrated
   ones such as the BEV spectrum's, where half the mean lies ~5 SD out);
4. k-means "zones" of the candidates by feature distance (1-D k-means on the
   sequence cost); the lowest zones are kept (adaptive threshold);
5. RANSAC with the paper's edge-length consistency: two matches (i, j) and
   (k, l) are consistent when the edges e_a = p_i - p_k (segment a's odometry
   frame) and e_b = q_j - q_l (segment b's) satisfy
   ``||e_a|| >= beta ||e_b||`` and ``||e_b|| >= beta ||e_a||`` (or differ by
   less than ``edge_tolerance_m``, for short edges); a hypothesis is a pair of
   consistent matches and its consensus the matches consistent with both;
6. rigid consensus: of those, the largest set that one planar motion (yaw and
   translation) of segment b's odometry frame into a's maps onto its matches, within
   ``rigid_tolerance_m`` plus ``rigid_tolerance_per_m`` of the distance from where the
   motion was fitted (odometry drift; :func:`rigid_consensus`). Edge lengths alone admit matches of another
   stretch of a look-alike grid whose distances to the true ones happen to agree
   within the ratio ``beta``; on the simulated city a fifth of such outliers tilted the
   rough fit by 10-150 degrees, and its sub-maps then never registered.

The result is an :class:`OverlapHypothesis` per direction whose consensus is
large and long enough; geometry (registration) verifies it later.
"""

from __future__ import annotations

import hashlib
import logging
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from automerge_core.errors import ConfigError

__all__ = ["LcdConfig", "OverlapHypothesis", "PairMatcher", "sequence_costs", "kmeans_1d",
           "edge_consistency", "pairwise_distances", "ransac_edge_consistency", "rigid_consensus",
           "argmin_rows", "DIRECTIONS"]

log = logging.getLogger(__name__)

_POOL: ThreadPoolExecutor | None = None


def _direction_pool() -> ThreadPoolExecutor:
    """The one worker thread that computes a block's reverse windows beside the caller's
    same-direction ones (LcdConfig.directions_in_parallel)."""
    global _POOL
    if _POOL is None:
        _POOL = ThreadPoolExecutor(max_workers=1, thread_name_prefix="lcd-reverse")
    return _POOL

DIRECTIONS = ("same", "reverse")


@dataclass
class LcdConfig:
    """Adaptive loop closure detection.

    sequence_length: keyframes in the sequence-matching window (odd; about
        ``sequence_length * 5 m`` of road); longer windows reject more
        look-alikes but need longer overlaps.
    max_sequence_cost: absolute upper bound on a candidate's mean cosine
        distance along its window (descriptors are unit vectors: 0 identical,
        1 orthogonal). It never binds the BEV spectrum (true matches cost
        0.01-0.03) but does bind the fused network (0.24-0.34 on the tiny city):
        there it halves short reverse overlaps (tiny: 6 and 7 matches against 12
        and 12 without it) and it is also what keeps out a false 45 m overlap of
        mean cost 0.38 on the look-alike city at 10 % dropout, which passes the
        distinctiveness test (margin 0.35) and registration and merges a segment
        540 m off when the bound is 0.40 or more (docs/results.md, Server).
    max_relative_cost: a candidate's cost must also be at most this fraction
        of the mean sequence cost over the whole pair (scale-free bound)...
    min_cost_zscore: ...or at least this many standard deviations of the pair's
        sequence costs below their mean (whichever admits more; about the
        chance level of a row minimum, so zones, RANSAC and geometry decide).
    num_zones: k of the 1-D k-means that splits candidates into zones by
        feature distance.
    max_zone_ratio: zones are kept in order of increasing centre while their
        centre is at most ``max_zone_ratio`` times the best zone's centre
        (plus 0.02) — the adaptive threshold.
    max_candidates: at most this many candidates (lowest cost first) enter
        RANSAC, which is O(candidates^2) in memory.
    edge_beta: the paper's beta in (0, 1]: edge-length ratio bound.
    edge_tolerance_m: edges whose lengths differ by less than this are
        consistent whatever their ratio (absorbs lane offsets and drift).
    min_edge_m: a RANSAC hypothesis' two matches must be at least this far
        apart (in both segments).
    ransac_hypotheses: number of sampled hypotheses (all pairs when fewer).
    ransac_seed: seed of the hypothesis sampler (deterministic results).
    rigid_tolerance_m: step 6: a match is in the rigid consensus when the planar motion
        puts its keyframe of b within this distance [m] of its keyframe of a (in xy).
        Covers the lane offset of opposite directions (3-4 m) and a match a keyframe or
        so along the road (5 m spacing); the outliers it removes sit tens to hundreds of
        metres off.
    rigid_tolerance_per_m: ... plus this fraction of the match's distance [m] from the
        two matches the motion was fitted on: odometry drift bends a long overlap away
        from any one rigid motion (the agent's measured drift: 0.4 deg of yaw and 2.8 m
        lateral at 1.6 km, about 0.01 m per m).
    rigid_hypotheses: motions sampled for step 6 (each from two matches at least
        ``min_edge_m`` apart; all pairs when fewer), the best five refined on their
        consensus by least squares (:func:`rigid_consensus`); 0 turns step 6 off.
    min_inliers: keyframe matches needed to accept an overlap.
    min_overlap_m: path length [m] the rigid consensus must span in both segments: one
        sequence window (sequence_length keyframes, 35 m at the agents' 5 m spacing). A
        shorter consensus is about one window's evidence, which one look-alike block gives
        as readily: on the look-alike city at 15 % dropout a false 20 m alignment of two
        segments 465 m apart, all that step 6 left of a 360 m hypothesis, passed the
        distinctiveness test and registration at 20 m (docs/results.md, City scale).
    directions_in_parallel: the two directions' sequence costs of each block of
        the difference matrix are computed in two threads (numpy releases the GIL
        in its loops, so a second core works beside the first, as BLAS does in the
        GEMM before them); the results are the same bits either way. Blocks of fewer
        than 100,000 cells (a few new keyframes against a segment: most of a live
        server's matching) stay in one thread, where handing them over took longer
        than the work (0.55 against 0.19 ms per grow by 2 keyframes of a 400 x 400 pair).
    """

    sequence_length: int = 7
    max_sequence_cost: float = 0.35
    max_relative_cost: float = 0.5
    min_cost_zscore: float = 3.0
    num_zones: int = 3
    max_zone_ratio: float = 2.0
    max_candidates: int = 1500
    edge_beta: float = 0.8
    edge_tolerance_m: float = 6.0
    min_edge_m: float = 10.0
    ransac_hypotheses: int = 400
    ransac_seed: int = 0
    rigid_tolerance_m: float = 8.0
    rigid_tolerance_per_m: float = 0.02
    rigid_hypotheses: int = 400
    min_inliers: int = 4
    min_overlap_m: float = 35.0
    directions_in_parallel: bool = True

    def validate(self) -> None:
        if self.sequence_length < 1 or self.sequence_length % 2 == 0:
            raise ConfigError("lcd.sequence_length must be a positive odd integer")
        if not 0.0 < self.edge_beta <= 1.0:
            raise ConfigError("lcd.edge_beta must be in (0, 1]")
        if self.num_zones < 1 or self.min_inliers < 2:
            raise ConfigError("lcd.num_zones >= 1 and lcd.min_inliers >= 2 required")
        if self.rigid_tolerance_m <= 0 or self.rigid_tolerance_per_m < 0 or self.rigid_hypotheses < 0:
            raise ConfigError("lcd.rigid_tolerance_m > 0, lcd.rigid_tolerance_per_m >= 0 and "
                              "lcd.rigid_hypotheses >= 0 required")


@dataclass
class OverlapHypothesis:
    """A sequence-matched, edge-consistent set of keyframe matches of a pair.

    idx_a, idx_b: (K,) int32 keyframe indices (sorted by idx_a); costs: (K,) float32
    their sequence costs; zones: (K,) int16 their k-means zone (0 = lowest cost);
    length_m: path length spanned (the smaller of the two segments' spans);
    feature_distance: mean cost of the matches (in float64).
    """

    seg_a: str
    seg_b: str
    direction: str
    idx_a: np.ndarray
    idx_b: np.ndarray
    costs: np.ndarray
    length_m: float
    feature_distance: float
    num_candidates: int
    zones: np.ndarray

    _ARRAYS = ("idx_a", "idx_b", "costs", "zones")

    def to_record(self) -> dict:
        """JSON-ready and exact (arrays keep their dtypes): the store keeps settled pairs'."""
        rec = {k: getattr(self, k) for k in ("seg_a", "seg_b", "direction", "length_m",
                                             "feature_distance", "num_candidates")}
        rec.update((k, [str(getattr(self, k).dtype), getattr(self, k).tolist()]) for k in self._ARRAYS)
        return rec

    @classmethod
    def from_record(cls, rec: dict) -> OverlapHypothesis:
        arrays = {k: np.asarray(rec[k][1], dtype=rec[k][0]) for k in cls._ARRAYS}
        return cls(rec["seg_a"], rec["seg_b"], rec["direction"], length_m=float(rec["length_m"]),
                   feature_distance=float(rec["feature_distance"]),
                   num_candidates=int(rec["num_candidates"]), **arrays)


def sequence_costs(D_ext: np.ndarray, length: int, direction: str = "same",
                   out: np.ndarray | None = None) -> np.ndarray:
    """Mean of ``D_ext`` along windows of ``length`` cells on a diagonal.

    D_ext is (R + length - 1, C + length - 1); the result (R, C) holds at [r, c] the
    mean of D_ext[r + k, c + k] (direction "same", slope +1) or of
    D_ext[r + k, c + length - 1 - k] (direction "reverse", slope -1), k = 0..length-1:
    the window centred on D_ext[r + h, c + h], h = length // 2. The cells are added in
    the order of k and the sum scaled by 1 / length, in D_ext's dtype (float32 for the
    server), so the reverse windows give the same bits as the forward windows of D_ext
    with its columns flipped. ``out``: an (R, C) array of D_ext's dtype to write into
    (the server reuses one per block).
    """
    if direction not in DIRECTIONS:
        raise ValueError(f"direction must be one of {DIRECTIONS}, not {direction!r}")
    R = D_ext.shape[0] - length + 1
    C = D_ext.shape[1] - length + 1
    reverse = direction == "reverse"
    if out is None:
        out = np.empty((R, C), D_ext.dtype)

    def window(k: int) -> np.ndarray:  # the cells of step k of every window
        c = length - 1 - k if reverse else k
        return D_ext[k:k + R, c:c + C]

    if length == 1:
        np.copyto(out, window(0))
    else:
        np.add(window(0), window(1), out=out)
    for k in range(2, length):
        out += window(k)
    out *= 1.0 / length
    return out


def argmin_rows(S: np.ndarray, block: int = 64) -> tuple[np.ndarray, np.ndarray]:
    """(row index, value) of every column's minimum of a 2-D array: ``S.argmin(axis=0)``
    (the first row on ties) and the values there.

    numpy's argmin down the columns of a C-ordered array walks every column with the
    stride of a whole row; here every ``block`` of rows is first reduced to its
    elementwise minimum (contiguous, vectorized), the block that holds each column's
    minimum is found in that small array, and only that block's cells are searched.
    """
    R, C = S.shape
    full = R // block
    if full < 2:
        arg = S.argmin(axis=0)
        return arg, S[arg, np.arange(C)]
    nb = full + (R > full * block)  # the last block may be short
    bmin = np.empty((nb, C), S.dtype)
    np.minimum.reduce(S[: full * block].reshape(full, block, C), axis=1, out=bmin[:full])
    if nb > full:
        np.minimum.reduce(S[full * block:], axis=0, out=bmin[full])
    start = bmin.argmin(axis=0) * block  # (C,) first row of the first block holding the minimum
    # a short last block repeats its last row, after the real ones: the first hit stays right
    rows = np.minimum(start[None, :] + np.arange(block)[:, None], R - 1)
    cols = np.arange(C)
    sub = S[rows, cols[None, :]]  # (block, C)
    k = sub.argmin(axis=0)
    return start + k, sub[k, cols]


def kmeans_1d(values: np.ndarray, k: int, iterations: int = 50) -> tuple[np.ndarray, np.ndarray]:
    """Deterministic 1-D k-means: (labels, centres) with centres ascending.

    Each step assigns every value to its nearest centre and moves the centres to their
    members' means (one bincount for all of them; an empty centre stays), until the
    centres no longer move."""
    values = np.asarray(values, dtype=np.float64)
    k = max(1, min(k, len(np.unique(values))))
    centres = np.linspace(values.min(), values.max(), k)
    labels = np.zeros(len(values), dtype=int)
    for _ in range(iterations):
        labels = np.argmin(np.abs(values[:, None] - centres[None, :]), axis=1)
        counts = np.bincount(labels, minlength=k)
        sums = np.bincount(labels, weights=values, minlength=k)
        new = np.where(counts > 0, sums / np.maximum(counts, 1), centres)
        if np.allclose(new, centres):
            break
        centres = new
    order = np.argsort(centres, kind="stable")
    remap = np.empty(k, dtype=int)
    remap[order] = np.arange(k)
    return remap[labels], centres[order]


def pairwise_distances(P: np.ndarray) -> np.ndarray:
    """(M, M) Euclidean distances between the rows of P (M, 3): the bits of
    ``np.linalg.norm(P[:, None] - P[None], axis=-1)``, without its (M, M, 3) temporary."""
    d2 = np.zeros((len(P), len(P)))
    for k in range(P.shape[1]):
        diff = P[:, None, k] - P[None, :, k]
        d2 += diff * diff
    return np.sqrt(d2, out=d2)


def _consistent(dA: np.ndarray, dB: np.ndarray, beta: float, tolerance_m: float) -> np.ndarray:
    return ((dA >= beta * dB) & (dB >= beta * dA)) | (np.abs(dA - dB) <= tolerance_m)


def edge_consistency(P: np.ndarray, Q: np.ndarray, beta: float, tolerance_m: float) -> np.ndarray:
    """(M, M) bool: matches m, n consistent (paper's edge-length test).

    P, Q: (M, 3) matched keyframe positions in segment a's / b's odometry frame.
    """
    return _consistent(pairwise_distances(P), pairwise_distances(Q), beta, tolerance_m)


def ransac_edge_consistency(P: np.ndarray, Q: np.ndarray, config: LcdConfig) -> np.ndarray:
    """Indices of the largest edge-consistent consensus among the matches.

    A hypothesis is two mutually consistent matches at least ``min_edge_m``
    apart; its consensus is every match consistent with both. The best
    consensus is then pruned until every member is consistent with at least
    90 % of the others.
    """
    M = len(P)
    if M < 2:
        return np.arange(M)
    dA, dB = pairwise_distances(P), pairwise_distances(Q)
    C = _consistent(dA, dB, config.edge_beta, config.edge_tolerance_m)
    valid = C & (dA >= config.min_edge_m) & (dB >= config.min_edge_m)
    s_idx, t_idx = np.nonzero(np.triu(valid, 1))
    if len(s_idx) == 0:
        return np.zeros(0, dtype=int)
    if len(s_idx) > config.ransac_hypotheses:
        rng = np.random.default_rng(config.ransac_seed)
        pick = np.sort(rng.choice(len(s_idx), config.ransac_hypotheses, replace=False))
        s_idx, t_idx = s_idx[pick], t_idx[pick]
    consensus = C[s_idx] & C[t_idx]  # (H, M)
    best = int(np.argmax(consensus.sum(axis=1)))
    members = np.nonzero(consensus[best])[0]
    for _ in range(20):
        sub = C[np.ix_(members, members)]
        frac = sub.mean(axis=1)
        keep = frac >= 0.9
        if keep.all():
            break
        if not keep.any():
            return np.zeros(0, dtype=int)
        # drop the worst offenders first, so good members are not lost together
        keep = frac > np.min(frac)
        members = members[keep]
    return members


def _planar_fit(P: np.ndarray, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R (2, 2), t (2,)) of the least-squares planar motion with P ~ R Q + t (xy rows)."""
    pm, qm = P.mean(axis=0), Q.mean(axis=0)
    Pc, Qc = P - pm, Q - qm
    # the yaw that maximizes sum <R q, p>: atan2 of the summed cross and dot products
    yaw = np.arctan2(np.sum(Qc[:, 0] * Pc[:, 1] - Qc[:, 1] * Pc[:, 0]), np.sum(Qc * Pc))
    R = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    return R, pm - R @ qm


def rigid_consensus(P: np.ndarray, Q: np.ndarray, config: LcdConfig) -> np.ndarray:
    """Indices (ascending) of the largest set of matches one planar motion explains.

    P, Q: (M, 3) matched keyframe positions in segment a's / b's odometry frame (only x, y
    are used: the odometry frames are gravity-aligned, as the rough fit assumes). When the
    least-squares motion of all of them explains every one (d counted from their centroid;
    most true overlaps), that is the answer at once. Otherwise every
    sampled motion is fitted on two matches at least ``min_edge_m`` apart (in both
    segments) and holds exactly at them; a match is its inlier when ``R q + t`` lands
    within ``rigid_tolerance_m + rigid_tolerance_per_m * d`` of ``p``, d being the
    distance of ``q`` from the nearer of the two. The five motions with the most inliers
    are each refitted on their inliers by least squares (d then counted from the inliers'
    centroid) until the inliers stop changing, and the largest refitted set is the
    answer: a sample that holds at one outlier keeps it only if a least-squares fit
    through the others does too. Fewer than two matches, no pair far enough apart, or
    ``rigid_hypotheses`` 0: all matches.
    """
    M = len(P)
    if M < 2 or config.rigid_hypotheses == 0:
        return np.arange(M)
    P2, Q2 = np.asarray(P, np.float64)[:, :2], np.asarray(Q, np.float64)[:, :2]

    def explained(R: np.ndarray, t: np.ndarray, centre: np.ndarray) -> np.ndarray:
        residual = np.linalg.norm(Q2 @ R.T + t - P2, axis=1)
        return residual <= config.rigid_tolerance_m + config.rigid_tolerance_per_m * np.linalg.norm(Q2 - centre, axis=1)

    if explained(*_planar_fit(P2, Q2), Q2.mean(axis=0)).all():  # one motion explains them all (most overlaps)
        return np.arange(M)
    dA, dB = pairwise_distances(P2), pairwise_distances(Q2)
    s_idx, t_idx = np.nonzero(np.triu((dA >= config.min_edge_m) & (dB >= config.min_edge_m), 1))
    if len(s_idx) == 0:
        return np.arange(M)
    if len(s_idx) > config.rigid_hypotheses:
        rng = np.random.default_rng(config.ransac_seed)
        pick = np.sort(rng.choice(len(s_idx), config.rigid_hypotheses, replace=False))
        s_idx, t_idx = s_idx[pick], t_idx[pick]
    ep, eq = P2[t_idx] - P2[s_idx], Q2[t_idx] - Q2[s_idx]  # (H, 2) the samples' edges
    yaw = np.arctan2(eq[:, 0] * ep[:, 1] - eq[:, 1] * ep[:, 0], np.einsum("ij,ij->i", eq, ep))
    c, s = np.cos(yaw), np.sin(yaw)
    dq = Q2[None, :, :] - Q2[s_idx][:, None, :]  # (H, M, 2) from the sample's first match, in b's frame
    mapped_x = c[:, None] * dq[..., 0] - s[:, None] * dq[..., 1] + P2[s_idx][:, None, 0]
    mapped_y = s[:, None] * dq[..., 0] + c[:, None] * dq[..., 1] + P2[s_idx][:, None, 1]
    residual = np.hypot(mapped_x - P2[None, :, 0], mapped_y - P2[None, :, 1])
    pinned_m = np.minimum(dB[s_idx], dB[t_idx])  # (H, M) distance from the nearer sampled match
    inliers = residual <= config.rigid_tolerance_m + config.rigid_tolerance_per_m * pinned_m

    def refit(members: np.ndarray) -> np.ndarray:
        for _ in range(10):
            if len(members) < 2:
                break
            again = np.flatnonzero(explained(*_planar_fit(P2[members], Q2[members]), Q2[members].mean(axis=0)))
            if np.array_equal(again, members):
                break
            members = again
        return members

    best = np.zeros(0, dtype=np.int64)
    tried: set[bytes] = set()
    for h in np.argsort(-inliers.sum(axis=1), kind="stable")[:5]:
        if inliers[h].tobytes() in tried:  # samples along one stretch often share their inliers
            continue
        tried.add(inliers[h].tobytes())
        members = refit(np.flatnonzero(inliers[h]))
        if len(members) > len(best):
            best = members
            if len(best) == M:  # all of them: nothing can beat it
                break
    return best


class _DirectionState:
    def __init__(self) -> None:
        self.row_val = np.zeros(0, dtype=np.float32)
        self.row_arg = np.zeros(0, dtype=np.int64)
        self.col_val = np.zeros(0, dtype=np.float32)
        self.col_arg = np.zeros(0, dtype=np.int64)

    def grow(self, na: int, nb: int) -> None:
        def ext(v: np.ndarray, n: int, fill: float) -> np.ndarray:
            if len(v) >= n:
                return v
            return np.concatenate([v, np.full(n - len(v), fill, dtype=v.dtype)])

        self.row_val = ext(self.row_val, na, np.inf)
        self.row_arg = ext(self.row_arg, na, -1)
        self.col_val = ext(self.col_val, nb, np.inf)
        self.col_arg = ext(self.col_arg, nb, -1)

    def merge_block(self, S: np.ndarray, r0: int, c0: int) -> None:
        """Fold a block of sequence costs (rows r0.., cols c0..) into the minima (on a tie
        the earlier keyframe: the first in the block, the one held across blocks)."""
        ra = S.argmin(axis=1)
        rv = S[np.arange(S.shape[0]), ra]
        rows = slice(r0, r0 + S.shape[0])
        better = rv < self.row_val[rows]
        self.row_val[rows] = np.where(better, rv, self.row_val[rows])
        self.row_arg[rows] = np.where(better, ra + c0, self.row_arg[rows])
        ca, cv = argmin_rows(S)
        cols = slice(c0, c0 + S.shape[1])
        better = cv < self.col_val[cols]
        self.col_val[cols] = np.where(better, cv, self.col_val[cols])
        self.col_arg[cols] = np.where(better, ca + r0, self.col_arg[cols])


# Blocks smaller than this stay in one thread (LcdConfig.directions_in_parallel).
_PARALLEL_MIN_CELLS = 100_000


class PairMatcher:
    """Incremental sequence matching of one pair of segments (a, b).

    Call :meth:`grow` with the current descriptor arrays (rows of a / b in
    keyframe order; the arrays only ever grow); it computes the sequence costs
    of the new cells only. :meth:`hypotheses` then runs zones + RANSAC on the
    accumulated candidates (cheap).
    """

    def __init__(self, seg_a: str, seg_b: str, config: LcdConfig, *, block_cells: int = 8_000_000):
        self.seg_a = seg_a
        self.seg_b = seg_b
        self.config = config
        self.block_cells = block_cells
        self.na = 0  # number of keyframes whose rows are final
        self.nb = 0
        self.state = {d: _DirectionState() for d in DIRECTIONS}
        self.cost_sum = 0.0  # sum, sum of squares and count of every sequence cost computed
        self.cost_sq_sum = 0.0  # (both directions): the pair's cost distribution
        self.cost_count = 0
        # direction -> (a digest of its last hypothesis's inputs, that hypothesis or None)
        self._last_hypothesis: dict[str, tuple[bytes, OverlapHypothesis | None]] = {}

    def _compute(self, A: np.ndarray, B: np.ndarray, rows: tuple[int, int], cols: tuple[int, int]) -> None:
        """Sequence costs for window centres rows x cols (both ranges valid).

        Per block of at most ``block_cells`` cells: one float32 GEMM, ``1 - G`` in place
        (the difference matrix), then per direction (in two threads with
        ``directions_in_parallel``) the window means into a buffer of its own, their row
        and column minima, and the pair's cost sum and sum of squares accumulated in
        float64 without a float64 copy. Nothing is upcast or flipped, so the time is that
        of the GEMM plus a few passes over each block (bench/bench_association.py).
        """
        h = self.config.sequence_length // 2
        L = self.config.sequence_length
        r_lo, r_hi = rows
        c_lo, c_hi = cols
        if r_hi <= r_lo or c_hi <= c_lo:
            return
        step_c = max(256, self.block_cells // max(1, r_hi - r_lo + L))
        Aext = A[r_lo - h:r_hi + h]
        buffers: dict[str, np.ndarray] = {}
        pool = _direction_pool() if self.config.directions_in_parallel else None
        for c0 in range(c_lo, c_hi, step_c):
            c1 = min(c_hi, c0 + step_c)
            D = Aext @ B[c0 - h:c1 + h].T
            np.subtract(1.0, D, out=D)  # float32, in place
            shape = (r_hi - r_lo, c1 - c0)
            for d in DIRECTIONS:
                if d not in buffers or buffers[d].shape != shape:
                    buffers[d] = np.empty(shape, D.dtype)

            def direction(d: str, D: np.ndarray = D, c0: int = c0) -> tuple[float, float]:
                S = sequence_costs(D, L, d, out=buffers[d])
                self.state[d].merge_block(S, r_lo, c0)
                return float(S.sum(dtype=np.float64)), float(np.einsum("ij,ij->", S, S, dtype=np.float64))

            if pool is None or shape[0] * shape[1] < _PARALLEL_MIN_CELLS:
                sums = [direction(d) for d in DIRECTIONS]
            else:  # numpy releases the GIL in these loops: the second core takes the reverse windows
                later = pool.submit(direction, DIRECTIONS[1])
                sums = [direction(DIRECTIONS[0]), later.result()]
            for total, squares in sums:  # in the order of DIRECTIONS, whichever finished first
                self.cost_sum += total
                self.cost_sq_sum += squares
            self.cost_count += 2 * shape[0] * shape[1]

    def grow(self, desc_a: np.ndarray, desc_b: np.ndarray) -> bool:
        """Account for new keyframes; returns True when any cell was added."""
        h = self.config.sequence_length // 2
        na_new, nb_new = len(desc_a), len(desc_b)
        if na_new == self.na and nb_new == self.nb:
            return False
        A = np.ascontiguousarray(desc_a, dtype=np.float32)
        B = np.ascontiguousarray(desc_b, dtype=np.float32)
        for st in self.state.values():
            st.grow(na_new, nb_new)
        # window centres defined: h .. n-h-1
        old_r, new_r = max(h, self.na - h), max(h, na_new - h)
        old_c, new_c = max(h, self.nb - h), max(h, nb_new - h)
        # new rows x all defined columns, then old rows x new columns
        self._compute(A, B, (old_r, new_r), (h, new_c))
        self._compute(A, B, (h, old_r), (old_c, new_c))
        self.na, self.nb = na_new, nb_new
        return True

    def candidates(self, direction: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(idx_a, idx_b, cost) of the row and column minima under the cost bound."""
        st = self.state[direction]
        cfg = self.config
        thr = cfg.max_sequence_cost
        if self.cost_count:
            mean = self.cost_sum / self.cost_count
            sd = np.sqrt(max(self.cost_sq_sum / self.cost_count - mean**2, 0.0))
            thr = min(thr, max(cfg.max_relative_cost * mean, mean - cfg.min_cost_zscore * sd))
        r = np.nonzero(st.row_val <= thr)[0]
        c = np.nonzero(st.col_val <= thr)[0]
        ia = np.concatenate([r, st.col_arg[c]])
        ib = np.concatenate([st.row_arg[r], c])
        cost = np.concatenate([st.row_val[r], st.col_val[c]]).astype(np.float64)
        if len(ia) == 0:
            return ia, ib, cost
        key = ia * (self.nb + 1) + ib
        _, first = np.unique(key, return_index=True)
        return ia[first], ib[first], cost[first]

    def hypotheses(self, pos_a: np.ndarray, pos_b: np.ndarray, dist_a: np.ndarray,
                   dist_b: np.ndarray) -> list[OverlapHypothesis]:
        """Zones + RANSAC per direction; positions (n, 3) and path lengths (n,) per segment.

        A direction's hypothesis is a function of its candidates and of their keyframes'
        positions and path lengths, which never change once received: when all of them
        equal the previous call's (a 128-bit digest of them), its result is reused. A growing segment's pairs mostly
        keep their candidates from one live update to the next, and RANSAC over up to
        ``max_candidates`` matches is what sequence matching spent its time on."""
        out: list[OverlapHypothesis] = []
        for direction in DIRECTIONS:
            ia, ib, cost = self.candidates(direction)
            digest = hashlib.blake2b(b"".join(np.ascontiguousarray(x).tobytes() for x in (
                ia, ib, cost, pos_a[ia], pos_b[ib], dist_a[ia], dist_b[ib])), digest_size=16).digest()
            last = self._last_hypothesis.get(direction)
            if last is not None and last[0] == digest:
                h = last[1]
            else:
                h = self._direction_hypothesis(direction, ia, ib, cost, pos_a, pos_b, dist_a, dist_b)
                self._last_hypothesis[direction] = (digest, h)
            if h is not None:
                out.append(h)
        return out

    def _direction_hypothesis(self, direction: str, ia: np.ndarray, ib: np.ndarray, cost: np.ndarray,
                              pos_a: np.ndarray, pos_b: np.ndarray, dist_a: np.ndarray,
                              dist_b: np.ndarray) -> OverlapHypothesis | None:
        """The direction's zones + RANSAC over its candidates (None: no overlap)."""
        cfg = self.config
        n_cand = len(ia)
        if n_cand < cfg.min_inliers:
            return None
        labels, centres = kmeans_1d(cost, cfg.num_zones)
        keep_zones = [0]
        for z in range(1, len(centres)):
            if centres[z] <= cfg.max_zone_ratio * centres[0] + 0.02:
                keep_zones.append(z)
            else:
                break
        sel = np.isin(labels, keep_zones)
        ia, ib, cost, zone = ia[sel], ib[sel], cost[sel], labels[sel]
        if len(ia) > cfg.max_candidates:
            order = np.lexsort((ia, cost))[: cfg.max_candidates]
            ia, ib, cost, zone = ia[order], ib[order], cost[order], zone[order]
        members = ransac_edge_consistency(pos_a[ia], pos_b[ib], cfg)
        if len(members) < cfg.min_inliers:
            return None
        members = members[rigid_consensus(pos_a[ia[members]], pos_b[ib[members]], cfg)]
        if len(members) < cfg.min_inliers:
            return None
        order = np.lexsort((ib[members], ia[members]))
        members = members[order]
        ia, ib, cost, zone = ia[members], ib[members], cost[members], zone[members]
        length = float(min(np.ptp(dist_a[ia]), np.ptp(dist_b[ib])))
        if length < cfg.min_overlap_m:
            return None
        # held compactly (13 instead of 32 bytes a match; the server holds every pair's):
        # the costs are float32 sums, so float32 keeps them exactly
        return OverlapHypothesis(self.seg_a, self.seg_b, direction, ia.astype(np.int32),
                                 ib.astype(np.int32), cost.astype(np.float32), length,
                                 float(cost.mean()), n_cand, zone.astype(np.int16))

    def difference_matrix(self, desc_a: np.ndarray, desc_b: np.ndarray) -> np.ndarray:
        """The full cosine difference matrix (for plots; O(na * nb) memory)."""
        return 1.0 - np.asarray(desc_a, np.float32) @ np.asarray(desc_b, np.float32).T
