"""What an update of the merge server returns: the clusters, the corrections and the ledger.

:class:`MergeResult` holds the clusters, T_map_odom per segment and the optimized
keyframe poses; :class:`OverlapRecord` one overlap hypothesis and its verdict
(one per hypothesis verified, accepted or not); :class:`ClosureRecord` one matched
keyframe pair of an overlap (the rows of loop_closures.csv), built on first use.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from automerge_core.server.clustering import ClusteringConfig, overlap_weight
from automerge_core.server.lcd import OverlapHypothesis
from automerge_core.server.verify import Candidate

__all__ = ["ClosureRecord", "MergeResult", "OverlapRecord", "ledger_record", "overlap_records"]


@dataclass(slots=True)  # one per matched keyframe pair: many
class ClosureRecord:
    """One candidate loop closure (a matched keyframe pair of an overlap hypothesis).

    status: "accepted", "ambiguous", "pending_geometry", "rejected_registration" or
    "contradicted"; reason: why it is not accepted ("" when it is).
    """

    seg_a: str
    idx_a: int
    stamp_a_ns: int
    seg_b: str
    idx_b: int
    stamp_b_ns: int
    direction: str
    sequence_cost: float
    zone: int
    fitness: float
    rmse_m: float
    overlap_length_m: float
    weight: float
    accepted: bool
    status: str
    reason: str

    def to_dict(self) -> dict:
        """The loop_closures.csv row (automerge_core.eval.report.CLOSURE_COLUMNS) plus status."""
        return {"segment_a": self.seg_a, "segment_b": self.seg_b, "keyframe_a": self.idx_a,
                "keyframe_b": self.idx_b, "stamp_a_s": self.stamp_a_ns * 1e-9,
                "stamp_b_s": self.stamp_b_ns * 1e-9, "feature_distance": self.sequence_cost,
                "direction": self.direction, "zone": self.zone,
                "registration_fitness": self.fitness, "registration_rmse_m": self.rmse_m,
                "accepted": self.accepted, "reason": self.reason or self.status,
                "status": self.status, "overlap_length_m": self.overlap_length_m, "weight": self.weight}


@dataclass(slots=True)
class OverlapRecord:
    """One overlap hypothesis of a pair (per traversal direction) and its verdict.

    T_a_b: T_odomA_odomB (refined when accepted, rough otherwise).
    """

    seg_a: str
    seg_b: str
    direction: str
    num_matches: int
    length_m: float
    feature_distance: float
    weight: float
    T_a_b: np.ndarray
    fitness: float
    rmse_m: float
    accepted: bool
    status: str
    reason: str


@dataclass
class MergeResult:
    """The server's state after an update.

    clusters: lists of segment ids (sorted), ordered by smallest id; the first
        id of a cluster is its anchor and names its map frame.
    cluster_of: segment id -> index into clusters.
    T_map_odom: segment id -> (4, 4) pose of its odometry frame in its cluster's map.
    poses: segment id -> (n, 4, 4) optimized keyframe poses T_map_keyframe.
    stamps_ns: segment id -> (n,) keyframe stamps.
    closures, overlaps: the ledger (every candidate, accepted or not); the closure
        records (one per matched keyframe pair) are built on first use.
    matches: per overlap, the hypothesis whose keyframe matches its closures are.
    weights: (a, b) with a < b -> w_ab of the accepted, uncontradicted overlaps.
    overlap_m: (a, b) -> summed length of those overlaps [m].
    revision: increments on every update.
    stats: counters (keyframes accepted, buffered, rejected_<reason>, ...).
    needed_geometry: sub-maps the server waits for.
    links: the segment links held (pieces of one recording across an odometry
        restart): {"from", "to", "sigma_m", "accepted", "reason"} each.
    timings_s: wall time of the update's steps [s]: "match", "verify" (of which
        "distinct": the distinctiveness tests, and "icp": the sub-map registrations),
        "consistency" (of which "rebuild": cluster iSAM2s built afresh, and "iterate": the
        extra iSAM2 iterations after incremental steps), "result", "total".
        Kept out of ``stats``, which depends on the keyframes only.
    graph_solves: the update's cluster solves by what they did: "incremental" (an iSAM2
        step), why the cluster was rebuilt (automerge_core.server.backend._rebuild_reason), or
        "reused" (a later consistency round's with the inputs of the cluster's previous solve,
        which takes that solution: automerge_core.server.graph.ClusterGraphs.rounds).
    verifications_deferred: hypotheses whose registration this update's budget left to
        the next (MergeServer.update's verify_budget_s; 0 when it had none).
    verifications_waiting: hypotheses of growing overlaps standing as last verified until
        they grow by ServerConfig.reverify_growth (with a budget only).
    """

    revision: int
    clusters: list[list[str]]
    cluster_of: dict[str, int]
    T_map_odom: dict[str, np.ndarray]
    poses: dict[str, np.ndarray]
    stamps_ns: dict[str, np.ndarray]
    overlaps: list[OverlapRecord]
    weights: dict[tuple[str, str], float]
    overlap_m: dict[tuple[str, str], float]
    stats: dict[str, int]
    needed_geometry: list[tuple[str, int]]
    matches: list[OverlapHypothesis] = field(default_factory=list, repr=False)
    links: list[dict] = field(default_factory=list)
    timings_s: dict[str, float] = field(default_factory=dict, compare=False)
    graph_solves: dict[str, int] = field(default_factory=dict, compare=False)
    verifications_deferred: int = 0
    verifications_waiting: int = 0
    _closures: list[ClosureRecord] | None = field(default=None, repr=False, compare=False)

    @property
    def closures(self) -> list[ClosureRecord]:
        # Lazily: at city scale hundreds of thousands of small records per update, and
        # building them all each time leaves the object allocator's arenas fragmented.
        if self._closures is None:
            self._closures = [
                ClosureRecord(o.seg_a, i, int(self.stamps_ns[o.seg_a][i]), o.seg_b, j,
                              int(self.stamps_ns[o.seg_b][j]), o.direction, c, int(z), o.fitness,
                              o.rmse_m, o.length_m, o.weight, o.accepted, o.status, o.reason)
                for o, h in zip(self.overlaps, self.matches)
                for i, j, c, z in zip(h.idx_a.tolist(), h.idx_b.tolist(), h.costs.tolist(), h.zones.tolist())]
        return self._closures

    @property
    def needs_update(self) -> bool:
        """Another update would change this result with no new input: the budget deferred
        verifications, or overlaps waited for more growth (the next update, if their
        segments did not grow meanwhile, verifies them as they are). A live server runs
        one; when the robots stop, nothing else would trigger it, and the last growth of
        their overlaps would stay unverified, its sub-maps never asked for."""
        return self.verifications_deferred > 0 or self.verifications_waiting > 0


def overlap_records(candidates: list[Candidate], contradicted: dict[int, str],
                    clustering: ClusteringConfig) -> list[OverlapRecord]:
    """The verdict of every candidate: ambiguous (its alignment is not clearly better than
    a shifted one, automerge_core.server.distinct), pending_geometry, rejected_registration,
    contradicted (``contradicted``: candidate index -> why) or accepted (with its weight)."""
    records: list[OverlapRecord] = []
    for k, c in enumerate(candidates):
        h, v = c.hypothesis, c.verification
        w = overlap_weight(h.length_m, h.feature_distance, clustering)
        if c.ambiguous:
            status, reason, ok = "ambiguous", c.distinct.reason if c.distinct else "", False
        elif v is None:
            status, reason, ok = "pending_geometry", "waiting for sub-map geometry", False
        elif not v.accepted:
            status, reason, ok = "rejected_registration", v.reason, False
        elif k in contradicted:
            status, reason, ok = "contradicted", contradicted[k], False
        else:
            status, reason, ok = "accepted", v.reason, True  # reason: "" or why it is interim
        fit, rmse = (v.fitness, v.rmse_m) if v is not None else (float("nan"), float("nan"))
        records.append(OverlapRecord(h.seg_a, h.seg_b, h.direction, len(h.idx_a), h.length_m, h.feature_distance,
                                     w if ok else 0.0, c.T_a_b, fit, rmse, ok,
                                     status, reason))
    return records


def ledger_record(o: OverlapRecord) -> dict:
    """An overlap's record in the closure ledger (the store's ``ledger`` table)."""
    return {"seg_a": o.seg_a, "seg_b": o.seg_b, "direction": o.direction, "num_matches": o.num_matches,
            "length_m": o.length_m, "weight": o.weight, "status": o.status, "reason": o.reason,
            "T_a_b": np.asarray(o.T_a_b).tolist()}
