"""Distinctiveness of an overlap's alignment: is the one found clearly better than the next?

On a street that repeats (one template of buildings every block), sub-map
registration and sequence matching both agree with an alignment shifted by one
block as well as with the true one: the geometry repeats and so does the street's
sequence of descriptors. So before an overlap is accepted its alignment is compared
with the alternatives along the same pair of segments:

    M = 1 - desc_a[idx_a] @ desc_b.T                     (K matches x nb keyframes of b)
    c_b(k) = mean_m M[m, idx_b[m] + k]                   b's matched keyframes shifted by k
    c_a(k) = the same with the roles of a and b swapped  a's matched keyframes shifted by k

``c(0)`` is the chosen alignment's mean cosine distance over its K matches. Only
shifts that keep at least ``min_shared_fraction`` of the matches inside the other
segment count. The reference ``c_ref`` is the median of the profile (what an unrelated
alignment of this pair costs: the pair's own scale, whatever the descriptor). The
chosen alignment's basin is where the profile stays under half-way from ``c(0)`` to
``c_ref``; its half-width ``w`` keyframes measures how far apart two alignments must be
to be different ones (the descriptor's own correlation length along the path, which
depends on the sub-map radius and keyframe spacing, not on a constant). The best
alternative is the lowest local minimum of either profile at least
``exclusion_widths * w`` keyframes from 0, or the best alternative of either segment's
matched stretch against *itself* shifted along its own path (self-similarity: where
that is low the street repeats, and a near-copy of it costs that much; a pair
alignment no better than the street's own near-copies picks one copy by chance, which
is what the lowest of many near-copy alignments does on a periodic street), and

    margin = (c_alt - c(0)) / (c_ref - c(0))

is the fraction of the pair's contrast by which the chosen alignment beats it (1: the
alternative is as bad as an unrelated alignment; 0: it fits as well; negative: it fits
better). An overlap whose margin is below ``min_margin`` is **ambiguous**: it is held
(not merged; status ``ambiguous`` in the ledger and the report, with the shift of the
rival alignment and each segment's own period, where it repeats itself). Its pair
is matched afresh as a segment grows, so the verdict changes when the evidence does:
an overlap that runs on past the periodic stretch makes the shifted alignments pay
for the keyframes that no longer fit; a landmark that only the true alignment
shares (a building the template lacks) lowers ``c(0)`` alone.

Every quantity is relative (a fraction of the pair's contrast, a fraction of the
matches, a multiple of the basin's width), so the rule carries over to other
descriptors, sensors, keyframe spacings and block lengths.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from automerge_core.errors import ConfigError

__all__ = ["DistinctConfig", "Distinctiveness", "alignment_profile", "distinctiveness"]


@dataclass
class DistinctConfig:
    """The distinctiveness test of an overlap's alignment (automerge_core.server.distinct).

    enabled: test every overlap before it is registered and accepted; false: accept
        on registration alone (the behaviour before the test).
    min_margin: the chosen alignment must beat the best alternative alignment by at
        least this fraction of the pair's contrast (the median alignment's cost minus
        the chosen one's), in (0, 1). At 0 the rival fits as well; the cost of an
        unrelated alignment of the same street differs from the chosen one's by the
        noise of K averaged matches, far less than the contrast, so the bound sits
        between the two.
    min_shared_fraction: a shifted alignment counts when at least this fraction of the
        overlap's matches stay inside the other segment, in (0, 1]: a rival that
        explains only a few matches is no rival.
    exclusion_widths: an alternative lies at least this many half-widths of the chosen
        alignment's basin away (>= 1); nearer shifts are the same alignment, blurred by
        the overlap of neighbouring sub-maps.
    """

    enabled: bool = True
    min_margin: float = 0.3
    min_shared_fraction: float = 0.5
    exclusion_widths: float = 2.0

    def validate(self) -> None:
        if not 0.0 < self.min_margin < 1.0:
            raise ConfigError("distinct.min_margin must be in (0, 1)")
        if not 0.0 < self.min_shared_fraction <= 1.0:
            raise ConfigError("distinct.min_shared_fraction must be in (0, 1]")
        if self.exclusion_widths < 1.0:
            raise ConfigError("distinct.exclusion_widths must be >= 1")


@dataclass(frozen=True, slots=True)
class Distinctiveness:
    """The verdict of the test on one overlap.

    margin: (c_alt - c0) / (c_ref - c0), inf when there is no alternative alignment
        (segments too short to shift); ambiguous: margin below the bound;
    cost: c0, the chosen alignment's mean cosine distance; alt_cost: the best
        alternative's (NaN when none); ref_cost: the profile's median;
    alt_shift_m: how far along the path the rival alignment lies [m] (NaN when none);
    alt_segment: the segment whose keyframes the rival shifts (or that repeats itself);
    period_a_m, period_b_m: the shift of each segment's best match with itself outside
        the unshifted basin (the street's period where it repeats) [m], NaN when none;
    reason: "" when distinct, else why the overlap is held.
    """

    margin: float
    ambiguous: bool
    cost: float
    alt_cost: float
    ref_cost: float
    alt_shift_m: float
    alt_segment: str
    period_a_m: float
    period_b_m: float
    reason: str


def alignment_profile(rows: np.ndarray, other: np.ndarray, idx_other: np.ndarray,
                      min_shared_fraction: float) -> tuple[np.ndarray, np.ndarray]:
    """(shifts k, c(k)): the mean cosine distance between ``rows`` (K, dim) and the keyframes
    ``idx_other + k`` of ``other`` (n, dim), for every shift that keeps at least
    ``min_shared_fraction`` of the K matches inside ``other``. Unit descriptors.

    Row m of the difference matrix is needed at columns ``idx_other[m] + k`` for every
    shift k, one contiguous stretch per row: the matrix is written into a zero-padded
    buffer (a column outside ``other`` adds 0 and is not counted) and each row's stretch
    is copied out of a sliding-window view, instead of gathering the K x S cells one by
    one (3-4 times faster for a 400-keyframe pair, the same sums bit for bit)."""
    K, n = len(rows), len(other)
    idx = np.asarray(idx_other, np.int64)
    lo, hi = -int(idx.max()), n - 1 - int(idx.min())
    shifts = np.arange(lo, hi + 1)
    S = len(shifts)
    padded = np.zeros((K, n + 2 * S), np.float32)
    M = padded[:, S:S + n]  # (K, n), in place
    np.matmul(np.asarray(rows, np.float32), np.asarray(other, np.float32).T, out=M)
    np.subtract(1.0, M, out=M)
    vals = sliding_window_view(padded, S, axis=1)[np.arange(K), idx + lo + S]  # (K, S): M[m, idx[m] + k]
    below = np.concatenate([[0], np.cumsum(np.bincount(idx, minlength=n))])  # below[t]: matches with idx < t
    count = below[np.clip(n - shifts, 0, n)] - below[np.clip(-shifts, 0, n)]  # 0 <= idx + k < n
    keep = count >= max(1, int(np.ceil(min_shared_fraction * K)))
    cost = vals.sum(axis=0, dtype=np.float64)[keep] / count[keep]
    return shifts[keep], cost


def _best_alternative(shifts: np.ndarray, cost: np.ndarray, c0: float, c_ref: float,
                      exclusion_widths: float) -> tuple[float, int] | None:
    """(cost, shift) of the lowest local minimum outside the basin of shift 0, or None."""
    half = c0 + 0.5 * (c_ref - c0)
    k0 = int(np.searchsorted(shifts, 0))
    width = 1
    for side in (1, -1):  # the basin's half-width: first shift on each side above half-way
        k = k0
        while 0 <= k + side < len(shifts) and cost[k + side] < half:
            k += side
        width = max(width, abs(int(shifts[k])) + 1)
    exclusion = exclusion_widths * width
    inner = np.arange(1, len(cost) - 1)
    local_min = np.zeros(len(cost), dtype=bool)
    local_min[inner] = (cost[inner] <= cost[inner - 1]) & (cost[inner] <= cost[inner + 1])
    cand = np.nonzero(local_min & (np.abs(shifts) >= exclusion))[0]
    if len(cand) == 0:
        return None
    best = cand[np.argmin(cost[cand])]
    return float(cost[best]), int(shifts[best])


def _self_rival(desc: np.ndarray, idx: np.ndarray, cfg: DistinctConfig) -> tuple[float, int] | None:
    """(cost, shift) of the best alternative of a segment's matched stretch against itself
    shifted along its own path: what a near-copy of this street costs (None: no shift fits)."""
    shifts, cost = alignment_profile(desc[idx], desc, idx, cfg.min_shared_fraction)
    if len(shifts) < 3:
        return None
    return _best_alternative(shifts, cost, 0.0, float(np.median(cost)), cfg.exclusion_widths)


def distinctiveness(desc_a: np.ndarray, desc_b: np.ndarray, idx_a: np.ndarray, idx_b: np.ndarray,
                    spacing_a_m: float, spacing_b_m: float, config: DistinctConfig,
                    names: tuple[str, str] = ("a", "b")) -> Distinctiveness:
    """Compare an overlap's alignment (matches ``idx_a[m] <-> idx_b[m]``) with the best
    alternative one along the same two segments (module docstring). desc_a, desc_b: (n, dim)
    unit descriptors of the segments; spacing_*_m: their mean keyframe spacing [m]."""
    idx_a, idx_b = np.asarray(idx_a, np.int64), np.asarray(idx_b, np.int64)
    sa, ca = alignment_profile(desc_b[idx_b], desc_a, idx_a, config.min_shared_fraction)
    sb, cb = alignment_profile(desc_a[idx_a], desc_b, idx_b, config.min_shared_fraction)
    c0 = float(cb[np.searchsorted(sb, 0)])
    c_ref = float(np.median(np.concatenate([ca, cb])))
    rivals: list[tuple[float, float, str, str]] = []  # (cost, shift [m], segment, kind)
    periods = []
    for seg, desc, idx, spacing, shifts, cost in ((names[0], desc_a, idx_a, spacing_a_m, sa, ca),
                                                  (names[1], desc_b, idx_b, spacing_b_m, sb, cb)):
        alt = _best_alternative(shifts, cost, c0, c_ref, config.exclusion_widths)
        if alt is not None:
            rivals.append((alt[0], alt[1] * spacing, seg, "pair"))
        own = _self_rival(desc, idx, config)
        periods.append(float("nan") if own is None else abs(own[1]) * spacing)
        if own is not None:
            rivals.append((own[0], own[1] * spacing, seg, "self"))
    if not rivals:
        return Distinctiveness(float("inf"), False, c0, float("nan"), c_ref, float("nan"), "",
                               periods[0], periods[1], "")
    alt_cost, shift_m, seg, kind = min(rivals)
    contrast = c_ref - c0
    margin = (alt_cost - c0) / contrast if contrast > 0 else float("-inf")
    ambiguous = margin < config.min_margin
    reason = ""
    if ambiguous:
        what = (f"shifting {seg} by {shift_m:+.0f} m fits about as well, within" if kind == "pair" else
                f"{seg} matches itself {abs(shift_m):.0f} m on (its street repeats) about as well as the pair, "
                f"within")
        reason = (f"ambiguous alignment: {what} {max(margin, 0.0):.2f} of the contrast (needs "
                  f"{config.min_margin:.2f}; cost {alt_cost:.3f} against {c0:.3f}, unrelated {c_ref:.3f})")
    return Distinctiveness(float(margin), bool(ambiguous), c0, alt_cost, c_ref, float(shift_m), seg,
                           periods[0], periods[1], reason)
