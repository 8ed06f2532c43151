"""The merge server: keyframes of every agent in, clusters and corrections out.

One call per event, deterministic:

    server = MergeServer(ServerConfig(), store_path="server.sqlite")
    server.add_keyframe(kf)              # -> bool (False: rejected, reason counted in .stats)
    server.needed_geometry()             # -> [(segment_id, index)] sub-maps to request
    server.add_geometry(seg, idx, pts)   # -> bool
    result = server.update()             # -> MergeResult

``add_keyframe`` checks what arrives once, at the boundary
(automerge_core.link.validate). ``update`` is a short list of steps, each in its own
module, and only recomputes what changed:

1. match new keyframes: the difference-matrix cells of new keyframes, per pair of
   segments (:class:`automerge_core.server.lcd.PairMatcher`), and the overlap
   hypotheses of the pairs that grew;
2. verify hypotheses (:mod:`automerge_core.server.verify`): an overlap whose alignment
   is not clearly better than the same pair shifted along its path is held as ambiguous
   (:mod:`automerge_core.server.distinct`: look-alike streets); the registrations whose
   geometry just arrived, heaviest first (cached, also on disk), within the update's
   registration budget (``update(verify_budget_s)``: a live server's corrections do not
   wait for every sub-map ICP; the rest goes to the next update);
3. consistency rounds (:mod:`automerge_core.server.consistency`): weights, segment
   links (the pieces of one recording stay in one cluster, joined by a weak factor), clusters,
   pose graphs (:mod:`automerge_core.server.graph`, iSAM2, incremental while a
   cluster keeps its members), contradictions: an overlap whose closures disagree
   with the rest of its cluster by more than ``consistency_tolerance_m`` is
   contradicted (the weakest such overlap of each cluster, its weight too) and the
   clustering is redone, so a merge made on weak early evidence is undone when later
   overlaps contradict it;
4. freeze settled segments of large clusters;
5. the result (:mod:`automerge_core.server.records`) and its ledger in the store.

Everything derived is a function of the set of keyframes received, not of their
order, so the final clusters do not depend on the arrival order.
"""

from __future__ import annotations

import collections
import functools
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from automerge_core.errors import ConfigError
from automerge_core.geometry import inv_T
from automerge_core.heap import release_free_heap
from automerge_core.link.auth import AuthConfig
from automerge_core.link.segment_ids import InvalidIdError, check_agent_id
from automerge_core.link.validate import KeyframeLimits, Rejection, check_geometry, check_in_segment, check_keyframe
from automerge_core.server.backend import BackendConfig
from automerge_core.server.clustering import ClusteringConfig, overlap_weight
from automerge_core.server.consistency import Consensus, consistency_rounds
from automerge_core.server.distinct import DistinctConfig
from automerge_core.server.graph import ClusterGraphs, LinkEdge
from automerge_core.server.lcd import LcdConfig, OverlapHypothesis, PairMatcher
from automerge_core.server.records import ClosureRecord, MergeResult, OverlapRecord, ledger_record, overlap_records
from automerge_core.server.registration import RegistrationConfig
from automerge_core.server.segments import SegmentArrays
from automerge_core.server.store import KeyframeStore, StoreConfig
from automerge_core.server.verify import Candidate, Verifier, release_key, verify_heaviest
from automerge_core.types import Keyframe

__all__ = ["ServerConfig", "MergeServer", "MergeResult", "ClosureRecord", "OverlapRecord"]

log = logging.getLogger(__name__)


@dataclass
class ServerConfig:
    """Merge server.

    lcd, registration, distinct, clustering, backend, store: the stages' configs
        (distinct: the test that holds overlaps whose alignment a shifted one matches
        as well, automerge_core.server.distinct).
    auth: per-agent descriptor authentication (checked by the server node,
        automerge_core.link.auth.AuthConfig).
    allowed_agents: agent ids accepted (a segment's agent id is its id up to
        '#', automerge_core.link.segment_ids); empty: any well-formed id.
    max_buffered_per_segment: out-of-order keyframes held per segment while
        waiting for the gap to fill; more are rejected (>= 0).
    consistency_tolerance_m: an overlap whose closures' median residual in its
        cluster's optimized graph exceeds this is contradicted and dropped [m, > 0]
        (the height weighted as the closures hold it, backend.closure_residuals_m).
    max_consistency_rounds: drop-and-recluster rounds per update (>= 0).
    ambiguity_ratio: a segment whose contradicted overlaps weigh at least this
        times its remaining ones is held out of its cluster (all its overlaps
        dropped for this update): its registrations disagree about where it lies,
        the mark of look-alike streets, and at 1.0 the placement kept has no
        majority of the evidence (> 0). It rejoins once its kept placement
        outweighs the rejected ones (longer overlaps, more segments).
    max_factors_per_overlap: closure factors an accepted overlap adds to its
        cluster's pose graph, evenly spread over its matched keyframes, both ends
        included (>= 2; all matches stay in the closure ledger). Every closure of an
        overlap derives from its one registered transform, so they are not
        independent: one per matched keyframe makes the graph that many times as
        sure of one rigid alignment, which the segments' own drift cannot satisfy
        (the merged trajectories get worse, docs/results.md), and the cap bounds the
        graph per overlap. While an overlap grows its factors move, so its
        cluster's graph is rebuilt rather than extended.
    max_graph_overlaps_per_segment: a segment's heaviest accepted overlaps that
        enter its cluster's pose graph, at most this many of its own choosing (plus
        those its neighbours choose and the spanning tree's), so the graph holds at
        most this many overlaps per segment, on average (>= 1). Where many passes
        cover the same streets every segment overlaps every other one, and all of
        those overlaps in the graph grow it with the square of the segments while
        adding little independent evidence (the server's memory in the soak,
        docs/results.md). Overlaps left out of the graph are still checked against
        the optimized poses (consistency).
    max_verified_overlaps_per_segment: hypotheses are verified (sub-map ICP) from
        the heaviest down; one whose two segments both already hold this many
        accepted, heavier overlaps is left unverified and out of the result (counted
        in its stats as overlaps_unverified), since neither could take it into the
        graph, unless its pair holds no accepted one yet and one of the two is
        joined to fewer than this many other segments (>= 0; 0: verify all). Two
        segments that share a street several times hold several overlaps, and
        counting overlaps alone left 17 of the city's 253 overlapping pairs
        unverified (verify.verify_heaviest; docs/results.md, City scale). Every
        segment's heaviest accepted overlaps are thus always verified, and the set
        verified is a function of the hypotheses alone (not of when updates ran).
        Where every pass of a street overlaps every earlier one, verifying them all
        costs three ICPs per pass pair, the square of the passes (the update times of
        the hour-long soak, docs/results.md), and keeping them all (hypothesis, closure
        rows, ledger) the square of the passes in memory: an unverified hypothesis of a
        settled pair whose segments' heavier overlaps are settled too is forgotten
        (more keyframes of either segment match the pair afresh). Twice
        max_graph_overlaps_per_segment leaves the consistency checks spare overlaps to
        compare against.
    max_optimized_segments: segments a cluster's pose graph optimizes jointly (>= 1).
        Beyond this many, the oldest settled segments (no new keyframes since the
        previous update) are frozen at their optimized poses, until half this many
        remain free, and the newer ones are optimized against them (map as a
        prior, automerge_core.server.backend). Every pass over a street enters the
        elimination there, so jointly the pose graph's memory grows with the square
        of the passes; frozen, it stays that of this many. Overlaps between frozen
        segments are still checked against their poses. A frozen segment thaws
        when it grows or leaves the cluster. When the cluster's anchor (its map
        frame) changes, as when two clusters merge, the segments frozen in the
        former frame stay frozen as one rigid group, placed by a single pose in the
        new one (automerge_core.server.backend). The frozen poses are stored, so a
        restarted server keeps them.
    matcher_idle_updates: a pair's incremental matcher (its difference matrix's row and
        column minima, automerge_core.server.lcd.PairMatcher) is kept this many updates
        after either segment last grew (>= 1). A live server's updates outpace a robot's
        keyframes now and then; a matcher dropped at the first update without a new
        keyframe matched its whole pair again at the next one, for every pair of the
        segment: most of a city-scale update's time (docs/results.md). A matcher holds
        about 12 bytes per keyframe of its pair.
    reverify_growth: in an update with a verification budget (a live server's,
        ``update(verify_budget_s)``), an overlap of a segment that is still growing is
        tested and registered again only once it has this fraction more matches than when
        it was last tested (>= 0; 0: at every growth step); meanwhile it stands as last
        verified (automerge_core.server.verify.Verifier.begin_update). An update without a
        budget verifies every hypothesis as it is, so the final result is the one-shot
        merge's. At 0.25 an overlap that grows from 10 to 400 matches is verified about 17
        times instead of at each of hundreds of updates.
    registration_workers: processes that run a budgeted (live) update's sub-map
        registrations off its path (>= 0; 0: inside the update, within its budget). The
        update hands each registration it needs to a worker and lets the overlap stand as
        last verified (or unverified) until a later update collects the verdict, the same
        one the update would have computed (automerge_core.server.background): on the
        city at a live rate, registration was about 1 s of every update. An unbudgeted
        update (offline, a save, the final result) registers in its own process, and
        waits for the jobs still under way.
    """

    lcd: LcdConfig = field(default_factory=LcdConfig)
    registration: RegistrationConfig = field(default_factory=RegistrationConfig)
    distinct: DistinctConfig = field(default_factory=DistinctConfig)
    clustering: ClusteringConfig = field(default_factory=ClusteringConfig)
    backend: BackendConfig = field(default_factory=BackendConfig)
    store: StoreConfig = field(default_factory=StoreConfig)
    auth: AuthConfig = field(default_factory=AuthConfig)
    allowed_agents: list[str] = field(default_factory=list)
    max_buffered_per_segment: int = 2000
    consistency_tolerance_m: float = 3.0
    max_consistency_rounds: int = 3
    ambiguity_ratio: float = 1.0
    max_factors_per_overlap: int = 10
    max_graph_overlaps_per_segment: int = 8
    max_verified_overlaps_per_segment: int = 16
    max_optimized_segments: int = 16
    matcher_idle_updates: int = 20
    reverify_growth: float = 0.25
    registration_workers: int = 1

    def validate(self) -> None:
        for part in (self.lcd, self.registration, self.distinct, self.clustering, self.backend, self.auth):
            part.validate()
        for agent in self.allowed_agents:
            try:
                check_agent_id(agent)
            except InvalidIdError as exc:
                raise ConfigError(f"allowed_agents: {exc}") from None
        if self.consistency_tolerance_m <= 0 or self.max_buffered_per_segment < 0:
            raise ConfigError("consistency_tolerance_m > 0 and max_buffered_per_segment >= 0 required")
        if self.max_consistency_rounds < 0:
            raise ConfigError("max_consistency_rounds >= 0 required")
        if self.ambiguity_ratio <= 0 or self.max_factors_per_overlap < 2:
            raise ConfigError("ambiguity_ratio > 0 and max_factors_per_overlap >= 2 required")
        if self.max_graph_overlaps_per_segment < 1:
            raise ConfigError("max_graph_overlaps_per_segment >= 1 required")
        if self.max_verified_overlaps_per_segment < 0:
            raise ConfigError("max_verified_overlaps_per_segment >= 0 required (0: verify all)")
        if self.max_optimized_segments < 1:
            raise ConfigError("max_optimized_segments >= 1 required")
        if self.registration_workers < 0:
            raise ConfigError("registration_workers >= 0 required (0: register inside the updates)")
        if self.matcher_idle_updates < 1:
            raise ConfigError("matcher_idle_updates >= 1 required")
        if self.reverify_growth < 0:
            raise ConfigError("reverify_growth >= 0 required (0: verify every growth step)")


def _candidate_key(c: Candidate) -> tuple:
    """What a contradiction holds for: the pair, the direction and the registered transform."""
    h = c.hypothesis
    return h.seg_a, h.seg_b, h.direction, np.asarray(c.T_a_b, dtype=np.float64).tobytes()


class _StepClock:
    """Wall time [s] per named step, summed over the step's laps."""

    def __init__(self) -> None:
        self.t0 = self.last = time.perf_counter()
        self.laps: dict[str, float] = {}

    def lap(self, step: str) -> None:
        now = time.perf_counter()
        self.laps[step] = self.laps.get(step, 0.0) + now - self.last
        self.last = now

    def total(self) -> float:
        return self.last - self.t0


class MergeServer:
    """Streaming merge server; ``store_path`` makes it persistent (restart resumes)."""

    def __init__(self, config: ServerConfig | None = None, store_path: str | Path | None = None):
        self.config = config or ServerConfig()
        self.config.validate()
        self.limits = KeyframeLimits()
        self.store = KeyframeStore(store_path, self.config.store)
        self._segments: dict[str, SegmentArrays] = {}
        self._matchers: dict[tuple[str, str], PairMatcher] = {}
        self._grew: set[str] = set()  # segments with new keyframes since the previous update
        self._cluster_of: dict[str, int] = {}  # the previous update's cluster of each segment
        self._last_grew: dict[str, int] = {}  # segment -> revision of the update it last grew in
        self._stored_pairs: set[tuple[str, str]] = set()  # settled pairs whose hypotheses are stored
        self._hypotheses: dict[tuple[str, str], list[OverlapHypothesis]] = {}
        cfg = self.config
        self.verifier = Verifier(self.store, self._segments, cfg.registration, cfg.store.keep_geometry,
                                 cfg.distinct, cfg.registration_workers)
        self.graphs = ClusterGraphs(self.store, self._segments, cfg.backend, cfg.clustering,
                                    max_factors_per_overlap=cfg.max_factors_per_overlap,
                                    max_graph_overlaps_per_segment=cfg.max_graph_overlaps_per_segment,
                                    max_optimized_segments=cfg.max_optimized_segments)
        self.backend = self.graphs.backend
        self._model: str | None = self.store.get_meta("model")
        self._dim: int | None = self.store.get_meta("dim")
        self.stats: dict[str, int] = dict(self.store.get_meta("stats", {}))
        self._revision: int = int(self.store.get_meta("revision", 0))
        self._link_edges: list[LinkEdge] = []
        # the last update's candidates its graphs disagreed with (_candidate_key): a live
        # update's probation (automerge_core.server.consistency)
        self._probation: set[tuple] = set()
        self._held: set[tuple] = set()  # and those it dropped with the segments it held out
        replayed = self.store.keyframes()
        for kf in replayed:
            self._admit(kf)
        if replayed:
            log.info("resumed %d keyframes of %d segments from %s", len(replayed),
                     len(self._segments), store_path)
        # keyframes per segment at the previous update; after a restart only the segments
        # settled then and unchanged since, whose pairs are not matched again
        self._n_at_update: dict[str, int] = {
            s: n for s, n in self.store.get_meta("settled_n", {}).items()
            if s in self._segments and self._segments[s].n == n}
        for a, b, n_a, n_b, records in self.store.hypotheses():
            if self._n_at_update.get(a) == n_a and self._n_at_update.get(b) == n_b:
                self._hypotheses[(a, b)] = [OverlapHypothesis.from_record(r) for r in records]

    # -- input ------------------------------------------------------------------------------
    def _reject(self, reason: str, kf: object) -> bool:
        key = f"rejected_{reason}"
        self.stats[key] = self.stats.get(key, 0) + 1
        self.store.set_meta("stats", self.stats)
        log.warning("keyframe %s/%s rejected: %s", getattr(kf, "segment_id", "?"),
                    getattr(kf, "index", "?"), reason)
        return False

    def _count(self, key: str) -> None:
        self.stats[key] = self.stats.get(key, 0) + 1

    def add_keyframe(self, kf: Keyframe) -> bool:
        """Validate and store one keyframe. False (with a counted reason) when rejected.

        The checks and their reasons: automerge_core.link.validate. Valid keyframes
        count as ``accepted``; one whose index is ahead of the next expected one is
        also counted as ``buffered`` and held until the gap fills. A keyframe already
        held (same segment, index and stamp) is counted in ``duplicates`` and returns
        False; one that reuses a held segment and index with another stamp, or
        continues a segment back in time, is rejected as ``conflict`` (an agent
        restarted under a segment id the server already holds: it must rename, see
        the acks).
        """
        try:
            clean = check_keyframe(kf, self.limits, allowed_agents=self.config.allowed_agents,
                                   model=self._model, dim=self._dim)
            s = self._segments.get(clean.segment_id)
            if s is not None and not check_in_segment(clean, s.context(clean.index), self.limits,
                                                      max_buffered=self.config.max_buffered_per_segment):
                # a re-send or a re-delivery: expected, counted, not an error
                self._count("duplicates")
                return False
        except Rejection as exc:
            log.debug("keyframe rejected: %s", exc)
            return self._reject(exc.reason, kf)
        submap, clean.submap = clean.submap, None
        if self._model is None:
            self._model, self._dim = clean.model, int(clean.descriptor.size)
            self.store.set_meta("model", self._model)
            self.store.set_meta("dim", self._dim)
        with self.store.transaction():  # keyframe, its geometry and the counters: all or nothing
            self.store.put_keyframe(clean)
            if submap is not None:
                self.add_geometry(clean.segment_id, clean.index, submap)
            self._count("accepted")
            if self._admit(clean):
                self._count("buffered")
            self.store.set_meta("stats", self.stats)
        return True

    def _admit(self, kf: Keyframe) -> bool:
        """Append (or buffer) a validated keyframe; True when it was buffered."""
        s = self._segments.get(kf.segment_id)
        if s is None:
            s = self._segments[kf.segment_id] = SegmentArrays(len(kf.descriptor))
        return s.admit(kf)

    @property
    def rejected(self) -> dict[str, int]:
        """Rejection counters: reason -> count."""
        return {k[len("rejected_"):]: v for k, v in self.stats.items() if k.startswith("rejected_")}

    def known_segments(self) -> list[str]:
        """Every segment with a keyframe held, contiguous or buffered (sorted)."""
        return sorted(self._segments)

    def first_stamp_ns(self, segment_id: str) -> int:
        """Stamp of the segment's keyframe 0 (0 when not held): tells a segment's owner apart."""
        s = self._segments.get(segment_id)
        return int(s.stamps[0]) if s is not None and s.n else 0

    def num_keyframes(self, segment_id: str) -> int:
        """Contiguous keyframes held for a segment (0 when unknown)."""
        s = self._segments.get(segment_id)
        return 0 if s is None else s.n

    def segments(self) -> list[str]:
        """Segments with at least one contiguous keyframe (sorted)."""
        return self._active()

    def keyframe_poses(self, segment_id: str) -> tuple[np.ndarray, np.ndarray]:
        """(stamps_ns (n,), T_odom_keyframe (n, 4, 4)) of a segment's contiguous keyframes."""
        s = self._segments[segment_id]
        return s.stamps[: s.n].copy(), s.T[: s.n].copy()

    def descriptors(self, segment_id: str) -> np.ndarray:
        """(n, dim) float32 unit descriptors of a segment's contiguous keyframes."""
        s = self._segments[segment_id]
        return s.desc[: s.n].copy()

    def geometry(self, segment_id: str, index: int) -> np.ndarray | None:
        """A stored sub-map (keyframe frame), or None."""
        return self.store.get_geometry(segment_id, index)

    def needed_geometry(self) -> list[tuple[str, int]]:
        """Keyframe sub-maps the server needs to verify its hypotheses (sorted)."""
        return self.verifier.needed_geometry()

    def add_geometry(self, segment_id: str, index: int, points: np.ndarray | None) -> bool:
        """Store a keyframe's sub-map (keyframe frame). Empty/None: the agent no longer has it.
        False (counted as ``rejected_bad_geometry`` or ``rejected_oversized_geometry``) when
        the points are not finite (N, 3) or too many (automerge_core.link.validate)."""
        key = (str(segment_id), int(index))
        try:
            pts = check_geometry(points, self.limits)
        except Rejection as exc:
            self._count(f"rejected_{exc.reason}")
            self.store.set_meta("stats", self.stats)
            log.warning("geometry %s rejected: %s", key, exc)
            return False
        if pts is None:
            self.verifier.mark_unavailable(key)
        else:
            self.verifier.put_geometry(key, pts)
        return True

    # -- update -----------------------------------------------------------------------------
    def update(self, verify_budget_s: float = 0.0) -> MergeResult:
        """Recompute what changed and return the current clusters and corrections.

        verify_budget_s: wall time [s] this update may spend on sub-map registration (0: no
            limit, the one-shot merge). Past it, the remaining hypotheses that need a
            registration are deferred to the next update (``result.verifications_deferred``,
            :meth:`automerge_core.server.verify.Verifier.begin_update`): the corrections of
            what is verified go out without waiting for the rest. The verdicts depend on the
            hypotheses alone and are cached, so once an update defers nothing its result is
            that of an unlimited one (nothing is forgotten while something is deferred).
            With a budget, overlaps that are still growing wait for ``reverify_growth``
            more matches between two verifications (``result.verifications_waiting``), and
            the consistency rounds take the closures of a contradicted overlap out of its
            cluster's iSAM2 instead of rebuilding the cluster (``live``,
            automerge_core.server.backend), which at city scale was most of a live update.
            An unbudgeted update rebuilds, as the one-shot merge does.
        """
        if verify_budget_s < 0:
            raise ValueError(f"verify_budget_s must be >= 0, not {verify_budget_s}")
        clock = _StepClock()
        backend = self.graphs.backend
        solves_before, rebuild_s_before, iterate_s_before = \
            collections.Counter(backend.rebuilds), backend.rebuild_s, backend.iterate_s
        self._revision += 1
        self.store.set_meta("revision", self._revision)
        log.debug("update %d (budget %g s)", self._revision, verify_budget_s)
        segs = self._active()
        self._match_new_keyframes(segs)
        self.verifier.begin_update(verify_budget_s, self.config.reverify_growth, self._grew, self._cluster_of)
        clock.lap("match")
        self.verifier.released = set()
        candidates = self._verify_hypotheses()
        clock.lap("verify")
        live = verify_budget_s > 0
        consensus = self._consistency_rounds(segs, candidates, live)
        clock.lap("consistency")
        released = self._released_by_loop(candidates, consensus)
        if released:  # verify them (their sub-maps, ICP) and settle the clusters again
            self.verifier.released = released
            candidates = self._verify_hypotheses()
            clock.lap("verify")
            consensus = self._consistency_rounds(segs, candidates, live)
            clock.lap("consistency")
        self._probation = {_candidate_key(candidates[k]) for k in consensus.by_residual}
        self._held = {_candidate_key(candidates[k]) for k in consensus.held}
        self.graphs.freeze_settled(consensus.clusters, consensus.solution, self._settled)
        self._cluster_of = consensus.cluster_of  # (begin_update copies it)
        self._settle_segments()
        result = self._result(segs, candidates, consensus)
        self.store.replace_ledger([ledger_record(o) for o in result.overlaps], consensus.weights)
        release_free_heap()  # what this update's graphs and ICPs freed (automerge_core.heap)
        clock.lap("result")
        result.verifications_deferred = self.verifier.deferred
        result.verifications_waiting = self.verifier.waiting
        result.timings_s = {**clock.laps, "distinct": self.verifier.distinct_s, "icp": self.verifier.icp_s,
                            "rebuild": backend.rebuild_s - rebuild_s_before,
                            "iterate": backend.iterate_s - iterate_s_before, "total": clock.total()}
        result.graph_solves = dict(backend.rebuilds - solves_before)
        return result

    def _released_by_loop(self, candidates: list[Candidate], consensus: Consensus) -> set[tuple]:
        """Ambiguous overlaps (automerge_core.server.distinct) that a loop confirms: both
        segments already share a cluster through other overlaps, and that cluster's map
        places the pair's matched keyframes where the overlap's own alignment does, within
        a quarter of the rival alignment's shift (the rival is the alternative the hold was
        about; the map decides between them). They are then verified like any other
        overlap; they cannot join clusters, only strengthen one."""
        out: set[tuple] = set()
        sol = consensus.solution
        for c in candidates:
            if not c.ambiguous or c.distinct is None or not np.isfinite(c.distinct.alt_shift_m):
                continue
            h = c.hypothesis
            if consensus.cluster_of[h.seg_a] != consensus.cluster_of[h.seg_b]:
                continue
            T_map = inv_T(sol.T_map_odom[h.seg_a]) @ sol.T_map_odom[h.seg_b]
            pts = self._segments[h.seg_b].T[h.idx_b, :3, 3]
            miss = np.linalg.norm(pts @ (T_map[:3, :3] - c.T_rough[:3, :3]).T + (T_map[:3, 3] - c.T_rough[:3, 3]),
                                  axis=1)
            if float(np.median(miss)) < 0.25 * abs(c.distinct.alt_shift_m):
                out.add(release_key(h))
        return out

    def _settled(self, seg: str) -> bool:
        """No new keyframe since the previous update."""
        return self._segments[seg].n == self._n_at_update.get(seg)

    def _active(self) -> list[str]:
        return sorted(s for s, seg in self._segments.items() if seg.n > 0)

    def _match_new_keyframes(self, segs: list[str]) -> None:
        """Step 1: sequence matching of every pair of segments with a new keyframe since the
        previous update. Matchers live while one of their segments grows, and
        ``matcher_idle_updates`` updates beyond: a robot's segment misses an update now
        and then (updates run back to back while verifications are deferred, faster than
        its keyframes come), and a matcher dropped then would match the whole pair afresh
        at its next keyframe, all of it recomputed for every pair of a growing segment. A
        pair idle longer keeps just its hypotheses (if any), so the memory of the pairs is
        that of the growing segments', not the square of all segments; should it grow
        again it is matched afresh (the same costs, all recomputed). Settled pairs'
        hypotheses are stored, so a restarted server matches again only the pairs of the
        segments that grew in or after the last update, not every pair."""
        L = self.config.lcd.sequence_length
        ready = [s for s in segs if self._segments[s].n >= L]
        self._grew = grew = {s for s in ready if not self._settled(s)}
        for s in grew:
            self._last_grew[s] = self._revision
        for ai, a in enumerate(ready):
            A = self._segments[a]
            for b in ready[ai + 1:]:
                if a not in grew and b not in grew:
                    continue
                self._stored_pairs.discard((a, b))
                B = self._segments[b]
                m = self._matchers.get((a, b))
                if m is None:
                    m = self._matchers[(a, b)] = PairMatcher(a, b, self.config.lcd)
                if m.grow(A.desc[: A.n], B.desc[: B.n]):
                    hyps = m.hypotheses(A.T[: A.n, :3, 3], B.T[: B.n, :3, 3], A.dist[: A.n], B.dist[: B.n])
                    if hyps:
                        self._hypotheses[(a, b)] = hyps
                    else:
                        self._hypotheses.pop((a, b), None)
        settled = [k for k in self._matchers if k[0] not in grew and k[1] not in grew and k not in self._stored_pairs]
        idle_since = self._revision - self.config.matcher_idle_updates
        for pair in [k for k in self._matchers if max(self._last_grew.get(k[0], 0), self._last_grew.get(k[1], 0))
                     <= idle_since]:
            del self._matchers[pair]
            self._stored_pairs.discard(pair)
        self._stored_pairs.update(k for k in settled if k in self._matchers)
        with self.store.transaction():  # their hypotheses are final until a segment grows
            self._store_hypotheses(settled)
            self.store.set_meta("settled_n", {s: self._segments[s].n for s in segs if self._settled(s)})

    def _store_hypotheses(self, pairs: list[tuple[str, str]]) -> None:
        """Settled pairs' hypotheses into the store, with the keyframe counts they hold for
        (a restarted server takes them instead of matching the pairs again)."""
        rows = [(a, b, self._segments[a].n, self._segments[b].n,
                 [h.to_record() for h in self._hypotheses[(a, b)]])
                for a, b in pairs if (a, b) in self._hypotheses]
        self.store.put_hypotheses(rows, [pair for pair in pairs if pair not in self._hypotheses])

    def _verify_hypotheses(self) -> list[Candidate]:
        """Step 2: the candidates max_verified_overlaps_per_segment lets through, in the
        order of their pairs, verified heaviest first (automerge_core.server.verify);
        the hypotheses no later keyframe can bring back are forgotten."""
        self.verifier.start()
        ccfg = self.config.clustering
        hyps = [h for pair in sorted(self._hypotheses) for h in self._hypotheses[pair]]
        candidates, forget = verify_heaviest(
            hyps, [overlap_weight(h.length_m, h.feature_distance, ccfg) for h in hyps], self.verifier.verify,
            lambda h: h.seg_a not in self._grew and h.seg_b not in self._grew,
            self.config.max_verified_overlaps_per_segment)
        if forget and not self.verifier.deferred:  # a deferred verdict could have kept them
            self._forget([hyps[k] for k in forget])
        return candidates

    def _forget(self, hyps: list[OverlapHypothesis]) -> None:
        gone = {id(h) for h in hyps}
        pairs = sorted({(h.seg_a, h.seg_b) for h in hyps})
        for pair in pairs:
            kept = [h for h in self._hypotheses[pair] if id(h) not in gone]
            if kept:
                self._hypotheses[pair] = kept
            else:
                del self._hypotheses[pair]
        with self.store.transaction():
            self._store_hypotheses(pairs)

    def _links(self, segs: list[str]) -> list[LinkEdge]:
        """The segment links whose two segments both have keyframes (sorted by segment)."""
        held = set(segs)
        out = []
        for seg in segs:
            ln = self._segments[seg].link
            if ln is not None and ln.from_segment in held:
                out.append(LinkEdge(ln.from_segment, seg, ln.T_prev_odom, ln.sigmas))
        return out

    def _consistency_rounds(self, segs: list[str], candidates: list[Candidate], live: bool = False) -> Consensus:
        """Step 3: weights, clusters, pose graphs and contradictions (automerge_core.server.consistency).
        ``live``: a budgeted update's, whose graphs drop closures incrementally and which
        starts from the previous update's contradictions (those of its candidates that are
        unchanged: same pair, direction and registered transform) on probation, and those
        dropped with the segments it held out held out again."""
        cfg = self.config
        self._link_edges = self._links(segs)
        solve = functools.partial(self.graphs.solve, live_update=live)
        probation, held = [], []
        if live:
            keys = {k: _candidate_key(c) for k, c in enumerate(candidates) if c.accepted}
            probation = [k for k, key in keys.items() if key in self._probation]
            held = [k for k, key in keys.items() if key in self._held]
        with self.graphs.rounds():  # candidates, links and keyframes stay as they are inside
            return consistency_rounds(segs, candidates, solve, cfg.clustering,
                                      tolerance_m=cfg.consistency_tolerance_m,
                                      max_rounds=cfg.max_consistency_rounds, ambiguity_ratio=cfg.ambiguity_ratio,
                                      links=self._link_edges, probation=probation, held=held)

    def _settle_segments(self) -> None:
        """The keyframe counts of this update, against which the next tells what grew."""
        for s, seg in self._segments.items():
            if seg.n and self._settled(s):
                seg.compact()  # settled; should it grow again, append() doubles from n
        self._n_at_update = {s: seg.n for s, seg in self._segments.items()}

    def _result(self, segs: list[str], candidates: list[Candidate], consensus: Consensus) -> MergeResult:
        orecs = overlap_records(candidates, consensus.contradicted, self.config.clustering)
        overlap_m: dict[tuple[str, str], float] = {}
        for o in orecs:
            if o.accepted:
                overlap_m[(o.seg_a, o.seg_b)] = overlap_m.get((o.seg_a, o.seg_b), 0.0) + o.length_m
        stamps = {s: self._segments[s].stamps[: self._segments[s].n].copy() for s in segs}
        stats = dict(self.stats)
        stats["segments"] = len(segs)
        stats["clusters"] = len(consensus.clusters)
        stats["closures_accepted"] = sum(o.num_matches for o in orecs if o.accepted)
        stats["closures_rejected"] = sum(o.num_matches for o in orecs) - stats["closures_accepted"]
        stats["overlaps_ambiguous"] = sum(o.status == "ambiguous" for o in orecs)  # held: look-alike streets
        stats["overlaps_released_by_loop"] = sum(
            1 for c in candidates if c.distinct is not None and c.distinct.reason.startswith("released"))
        stats["segments_frozen"] = self.graphs.num_frozen()  # as of the next update
        stats["pairs_matching"] = len(self._matchers)  # pairs with a segment that grew lately
        stats["overlaps_unverified"] = sum(map(len, self._hypotheses.values())) - len(candidates)  # not forgotten
        sol = consensus.solution
        links: list[dict] = [{"from": ln.seg_a, "to": ln.seg_b, "sigma_m": round(float(ln.sigmas[3:].max()), 3),
                  "accepted": j not in consensus.links_contradicted,
                  "reason": consensus.links_contradicted.get(j, "")}
                 for j, ln in enumerate(self._link_edges)]
        stats["links"] = len(links)
        stats["links_accepted"] = sum(1 for ln in links if ln["accepted"])
        return MergeResult(self._revision, consensus.clusters, consensus.cluster_of, sol.T_map_odom, sol.poses,
                           stamps, orecs, dict(sorted(consensus.weights.items())), dict(sorted(overlap_m.items())),
                           stats, self.needed_geometry(), [c.hypothesis for c in candidates], links)

    def close(self) -> None:
        """Close the store and cancel the registrations not started yet (the server object is
        unusable afterwards)."""
        self.verifier.close()
        self.store.close()
