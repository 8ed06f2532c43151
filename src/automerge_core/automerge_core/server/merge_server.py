"""The merge server: keyframes of every agent in, clusters and corrections out.

One call per event, deterministic:

    server = MergeServer(ServerConfig(), store_path="server.sqlite")
    server.add_keyframe(kf)              # -> bool (False: rejected, reason counted in .stats)
    server.needed_geometry()             # -> [(segment_id, index)] sub-maps to request
    server.add_geometry(seg, idx, pts)   # -> bool
    result = server.update()             # -> MergeResult

``update`` only recomputes what changed: the difference-matrix cells of new
keyframes (per pair, :class:`automerge_core.server.lcd.PairMatcher`), the overlap
hypotheses of pairs that grew, the registrations whose geometry just arrived
(cached, also on disk), then it re-derives weights, clusters and pose graphs
(iSAM2, incremental while a cluster keeps its members).  Everything derived
is a function of the set of keyframes received, not of their order, so the
final clusters do not depend on the arrival order.  Each update also checks
every cluster's closures against its optimized graph: an overlap whose
closures disagree with the rest of the cluster by more than
``consistency_tolerance_m`` is contradicted — the weakest such overlap of
the cluster is dropped (its weight too), and the clustering is redone — so a merge made on weak early evidence is undone
when later overlaps contradict it.
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from automerge_core.link.auth import AuthConfig
from automerge_core.server.backend import BackendConfig, ClosureFactor, PoseGraphBackend, closure_residual_m
from automerge_core.server.clustering import ClusteringConfig, overlap_weight, spectral_clusters
from automerge_core.errors import ConfigError
from automerge_core.geometry import inv_T
from automerge_core.heap import release_free_heap
from automerge_core.server.lcd import LcdConfig, OverlapHypothesis, PairMatcher
from automerge_core.server.registration import (RegistrationConfig, RegistrationResult, icp_point_to_plane,
                                         refine_overlap, rough_transform, verify_pairs_of)
from automerge_core.server.store import KeyframeStore, StoreConfig
from automerge_core.types import Keyframe

__all__ = ["ServerConfig", "MergeServer", "MergeResult", "ClosureRecord", "OverlapRecord"]

log = logging.getLogger(__name__)

_SEGMENT_RE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.\-/]*(#[0-9]+)?$")


@dataclass
class ServerConfig:
    """Merge server.

    lcd, registration, clustering, backend, store: the stages' configs.
    auth: per-agent descriptor authentication (checked by the server node,
        automerge_core.link.auth.AuthConfig).
    allowed_agents: agent ids accepted (a segment's agent id is its id up to
        '#'); empty: any well-formed id.
    max_buffered_per_segment: out-of-order keyframes held per segment while
        waiting for the gap to fill; more are rejected.
    consistency_tolerance_m: an overlap whose closures' median residual in its
        cluster's optimized graph exceeds this is contradicted and dropped.
    max_consistency_rounds: drop-and-recluster rounds per update.
    ambiguity_ratio: a segment whose contradicted overlaps weigh at least this
        times its remaining ones is held out of its cluster (all its overlaps
        dropped for this update): its registrations disagree about where it lies,
        the mark of look-alike streets, and at 1.0 the placement kept has no
        majority of the evidence. It rejoins once its kept placement outweighs
        the rejected ones (longer overlaps, more segments).
    max_factors_per_overlap: closure factors an accepted overlap adds to its
        cluster's pose graph, evenly spread over its matched keyframes, both ends
        included (all matches stay in the closure ledger). Every closure of an
        overlap derives from its one registered transform, so they are not
        independent: one per matched keyframe makes the graph that many times as
        sure of one rigid alignment, which the segments' own drift cannot satisfy
        (merged demo ATE 1.01 m with all, 0.93 m with 10), and the cap bounds the
        graph per overlap. While an overlap grows its factors move, so its
        cluster's graph is rebuilt rather than extended.
    max_graph_overlaps_per_segment: a segment's heaviest accepted overlaps that
        enter its cluster's pose graph, at most this many of its own choosing (plus
        those its neighbours choose and the spanning tree's), so the graph holds at
        most this many overlaps per segment, on average. Where many passes cover
        the same streets every segment overlaps every other one, and all of those
        overlaps in the graph grow it with the square of the segments while adding
        little independent evidence (the 10-minute soak: 621 MB at the end with
        all, 478 MB with 8). Overlaps left out of the graph are still checked
        against the optimized poses (consistency).
    max_verified_overlaps_per_segment: hypotheses are verified (sub-map ICP) from
        the heaviest down; one whose two segments both already hold this many
        accepted, heavier overlaps is left unverified and out of the result (counted
        in its stats as overlaps_unverified), since neither could take it into the
        graph. Every segment's heaviest accepted overlaps are thus always verified,
        and the set verified is a function of the hypotheses alone (not of when
        updates ran). Where every pass of a street overlaps every earlier one,
        verifying them all costs three ICPs per pass pair, the square of the passes
        (the hour-long soak: updates of 100-200 s), and keeping them all (hypothesis,
        closure rows, ledger) the square of the passes in memory: an unverified
        hypothesis of a settled pair whose segments' heavier overlaps are settled too
        is forgotten (more keyframes of either segment match the pair afresh).
        Twice max_graph_overlaps_per_segment leaves the consistency checks spare
        overlaps to compare against. 0: verify all.
    max_optimized_segments: segments a cluster's pose graph optimizes jointly.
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
    """

    lcd: LcdConfig = field(default_factory=LcdConfig)
    registration: RegistrationConfig = field(default_factory=RegistrationConfig)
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

    def validate(self) -> None:
        for part in (self.lcd, self.registration, self.clustering, self.backend, self.auth):
            part.validate()
        if self.consistency_tolerance_m <= 0 or self.max_buffered_per_segment < 0:
            raise ConfigError("consistency_tolerance_m > 0 and max_buffered_per_segment >= 0 required")
        if self.ambiguity_ratio <= 0 or self.max_factors_per_overlap < 2:
            raise ConfigError("ambiguity_ratio > 0 and max_factors_per_overlap >= 2 required")
        if self.max_graph_overlaps_per_segment < 1:
            raise ConfigError("max_graph_overlaps_per_segment >= 1 required")
        if self.max_verified_overlaps_per_segment < 0:
            raise ConfigError("max_verified_overlaps_per_segment >= 0 required (0: verify all)")
        if self.max_optimized_segments < 2:
            raise ConfigError("max_optimized_segments >= 2 required")


@dataclass(slots=True)  # one per matched keyframe pair: many
class ClosureRecord:
    """One candidate loop closure (a matched keyframe pair of an overlap hypothesis).

    status: "accepted", "pending_geometry", "rejected_registration" or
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


class _Segment:
    """Contiguous keyframes of one segment in growable arrays, plus the out-of-order buffer."""

    def __init__(self, dim: int):
        self.n = 0
        cap = 64
        self.desc = np.zeros((cap, dim), np.float32)
        self.T = np.zeros((cap, 4, 4))
        self.stamps = np.zeros(cap, np.int64)
        self.dist = np.zeros(cap)
        self.yaw = np.zeros(cap)
        self.buffer: dict[int, Keyframe] = {}

    def append(self, kf: Keyframe, desc: np.ndarray) -> None:
        if self.n == len(self.stamps):
            cap = 2 * self.n
            for name in ("desc", "T", "stamps", "dist", "yaw"):
                old = getattr(self, name)
                new = np.zeros((cap,) + old.shape[1:], old.dtype)
                new[: self.n] = old[: self.n]
                setattr(self, name, new)
        i = self.n
        self.desc[i] = desc
        self.T[i] = kf.T_odom_keyframe
        self.stamps[i] = kf.stamp_ns
        self.dist[i] = kf.distance_m
        self.yaw[i] = kf.yaw_hint_rad
        self.n += 1

    def compact(self) -> None:
        """Drop the spare rows (a settled segment: growable arrays hold up to twice its keyframes)."""
        if len(self.stamps) > self.n:
            for name in ("desc", "T", "stamps", "dist", "yaw"):
                setattr(self, name, getattr(self, name)[: self.n].copy())


def _overlap_key(h: OverlapHypothesis, pairs: list[tuple[int, int]]) -> str:
    return f"{h.seg_a}|{h.seg_b}|{h.direction}|" + ",".join(f"{i}:{j}" for i, j in pairs)


class MergeServer:
    """Streaming merge server; ``store_path`` makes it persistent (restart resumes)."""

    def __init__(self, config: ServerConfig | None = None, store_path: str | Path | None = None):
        self.config = config or ServerConfig()
        self.store = KeyframeStore(store_path, self.config.store)
        self.backend = PoseGraphBackend(self.config.backend)
        self._segments: dict[str, _Segment] = {}
        self._matchers: dict[tuple[str, str], PairMatcher] = {}
        self._hypotheses: dict[tuple[str, str], list[OverlapHypothesis]] = {}
        self._geometry: set[tuple[str, int]] = self.store.geometry_keys()
        self._unavailable: set[tuple[str, int]] = {tuple(k) for k in self.store.get_meta("unavailable", [])}
        self._needed: set[tuple[str, int]] = set()
        self._model: str | None = self.store.get_meta("model")
        self._dim: int | None = self.store.get_meta("dim")
        self.stats: dict[str, int] = dict(self.store.get_meta("stats", {}))
        self._revision: int = int(self.store.get_meta("revision", 0))
        # cluster anchor -> frozen segment -> (T_map_odom, (n, 4, 4) T_map_keyframe)
        self._frozen: dict[str, dict[str, tuple[np.ndarray, np.ndarray]]] = self.store.frozen()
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

        Valid keyframes count as ``accepted``; one whose index is ahead of the
        next expected one is also counted as ``buffered`` and held until the
        gap fills. A keyframe already held (same segment, index and stamp) is
        counted in ``duplicates`` and returns False; one that reuses a held
        segment and index with another stamp, or continues a segment back in
        time, is rejected as ``conflict`` (an agent restarted under a segment
        id the server already holds: it must rename, see the acks).
        """
        try:
            seg = kf.segment_id
            if not isinstance(seg, str) or not _SEGMENT_RE.match(seg):
                return self._reject("bad_segment_id", kf)
            if self.config.allowed_agents and seg.split("#")[0] not in self.config.allowed_agents:
                return self._reject("unknown_agent", kf)
            if isinstance(kf.index, bool) or not isinstance(kf.index, (int, np.integer)) or kf.index < 0:
                return self._reject("bad_index", kf)
            T = np.asarray(kf.T_odom_keyframe, dtype=np.float64)
            if T.shape != (4, 4) or not np.all(np.isfinite(T)) or abs(np.linalg.det(T[:3, :3]) - 1) > 1e-3:
                return self._reject("bad_pose", kf)
            desc = np.asarray(kf.descriptor, dtype=np.float32)
            if desc.ndim != 1 or desc.size == 0:
                return self._reject("bad_descriptor", kf)
            if not np.all(np.isfinite(desc)):
                return self._reject("nan_descriptor", kf)
            if not isinstance(kf.model, str) or not kf.model:
                return self._reject("bad_model", kf)
            if self._model is not None and kf.model != self._model:
                return self._reject("model_mismatch", kf)
            if self._dim is not None and desc.size != self._dim:
                return self._reject("dim_mismatch", kf)
            if float(np.linalg.norm(desc)) < 1e-6:
                return self._reject("zero_descriptor", kf)
            if not np.isfinite(float(kf.distance_m)) or not isinstance(kf.stamp_ns, (int, np.integer)):
                return self._reject("malformed", kf)
            yaw = float(kf.yaw_hint_rad)
            submap = None if kf.submap is None else np.asarray(kf.submap, dtype=np.float32)
        except (AttributeError, TypeError, ValueError):
            return self._reject("malformed", kf)
        s = self._segments.get(seg)
        if s is not None:
            held = int(s.stamps[kf.index]) if kf.index < s.n else (
                s.buffer[kf.index].stamp_ns if kf.index in s.buffer else None)
            if held is not None:
                if held == int(kf.stamp_ns):
                    # a re-send or a re-delivery: expected, counted, not an error
                    self._count("duplicates")
                    return False
                # same name, other data: a restarted agent reusing a segment id
                return self._reject("conflict", kf)
            if kf.index == s.n and s.n > 0 and int(kf.stamp_ns) <= int(s.stamps[s.n - 1]):
                return self._reject("conflict", kf)
        if s is not None and kf.index > s.n and len(s.buffer) >= self.config.max_buffered_per_segment:
            return self._reject("buffer_full", kf)
        if self._model is None:
            self._model, self._dim = kf.model, int(desc.size)
            self.store.set_meta("model", self._model)
            self.store.set_meta("dim", self._dim)
        clean = Keyframe(seg, int(kf.index), int(kf.stamp_ns), T, float(kf.distance_m),
                         desc / np.linalg.norm(desc), kf.model, yaw)
        with self.store.transaction():  # keyframe, its geometry and the counters: all or nothing
            self.store.put_keyframe(clean)
            if submap is not None:
                self.add_geometry(seg, int(kf.index), submap)
            self._count("accepted")
            if self._admit(clean):
                self._count("buffered")
            self.store.set_meta("stats", self.stats)
        return True

    def _admit(self, kf: Keyframe) -> bool:
        """Append (or buffer) a validated keyframe; True when it was buffered."""
        s = self._segments.get(kf.segment_id)
        if s is None:
            s = self._segments[kf.segment_id] = _Segment(len(kf.descriptor))
        if kf.index != s.n:
            s.buffer[kf.index] = kf
            return True
        s.append(kf, kf.descriptor)
        while s.n in s.buffer:
            nxt = s.buffer.pop(s.n)
            s.append(nxt, nxt.descriptor)
        return False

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
        return sorted(self._needed - self._geometry - self._unavailable)

    def add_geometry(self, segment_id: str, index: int, points: np.ndarray | None) -> bool:
        """Store a keyframe's sub-map (keyframe frame). Empty/None: the agent no longer has it."""
        key = (str(segment_id), int(index))
        pts = None if points is None else np.asarray(points, dtype=np.float32)
        if pts is None or pts.size == 0:
            self._unavailable.add(key)
            self.store.set_meta("unavailable", sorted(self._unavailable))
            return True
        if pts.ndim != 2 or pts.shape[1] != 3 or not np.all(np.isfinite(pts)):
            self._count("rejected_bad_geometry")
            self.store.set_meta("stats", self.stats)
            log.warning("geometry %s rejected: not finite (N, 3) points", key)
            return False
        self.store.put_geometry(key[0], key[1], pts)
        self._geometry.add(key)
        return True

    # -- update -----------------------------------------------------------------------------
    def _settled(self, seg: str) -> bool:
        """No new keyframe since the previous update."""
        return self._segments[seg].n == self._n_at_update.get(seg)

    def _active(self) -> list[str]:
        return sorted(s for s, seg in self._segments.items() if seg.n > 0)

    def _grow_pairs(self, segs: list[str]) -> None:
        """Sequence matching of every pair of segments with a new keyframe since the previous
        update. Matchers live only while one of their segments grows: a settled pair keeps
        just its hypotheses (if any), so the memory of the pairs is that of the growing
        segments', not the square of all segments; a pair whose segment grows again is
        matched afresh (the same costs, all recomputed). Settled pairs' hypotheses are
        stored, so a restarted server matches again only the pairs of the segments that
        grew in or after the last update, not every pair."""
        L = self.config.lcd.sequence_length
        ready = [s for s in segs if self._segments[s].n >= L]
        grew = {s for s in ready if not self._settled(s)}
        for ai, a in enumerate(ready):
            A = self._segments[a]
            for b in ready[ai + 1:]:
                if a not in grew and b not in grew:
                    continue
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
        settled = [k for k in self._matchers if k[0] not in grew and k[1] not in grew]
        for pair in settled:
            del self._matchers[pair]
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

    def _register_pair(self, seg_a: str, ia: int, seg_b: str, ib: int,
                       T_init: np.ndarray, reseeded: bool = False) -> tuple[np.ndarray, float, float]:
        """ICP of two keyframes' sub-maps, cached per keyframe pair and try (in the store only:
        registrations grow with the overlaps, which grow with the square of the passes)."""
        key = f"pair|{seg_a}|{ia}|{seg_b}|{ib}" + ("|reseeded" if reseeded else "")
        hit = self.store.get_registration(key)
        if hit is None:
            T, fit, rmse = icp_point_to_plane(self.store.get_geometry(seg_b, ib),
                                              self.store.get_geometry(seg_a, ia), T_init,
                                              self.config.registration)
            hit = {"T": T.tolist(), "fitness": fit, "rmse_m": rmse if np.isfinite(rmse) else None}
            self.store.put_registration(key, hit)
        rmse = float("inf") if hit["rmse_m"] is None else float(hit["rmse_m"])
        return np.asarray(hit["T"]), float(hit["fitness"]), rmse

    def _verify(self, h: OverlapHypothesis) -> tuple[dict | None, np.ndarray, list[tuple[int, int]]]:
        """Cached registration of a hypothesis, or None while geometry is missing."""
        A, B = self._segments[h.seg_a], self._segments[h.seg_b]
        rcfg = self.config.registration
        T_rough, _ = rough_transform(A.T[h.idx_a], B.T[h.idx_b], h.direction, rcfg)
        # The pairs depend on the hypothesis only (not on what was registered before), so
        # the final poses do not depend on when updates ran; pair ICPs stay cached.
        pairs = verify_pairs_of(h.idx_a, h.idx_b, rcfg.num_verify_pairs)
        key = _overlap_key(h, pairs)
        reg = self.store.get_registration(key)
        if reg is not None:
            return reg, T_rough, pairs
        wanted = [(h.seg_a, i) for i, _ in pairs] + [(h.seg_b, j) for _, j in pairs]
        missing = [k for k in wanted if k not in self._geometry and k not in self._unavailable]
        if missing:
            self._needed.update(missing)
            return None, T_rough, pairs
        usable = [(i, j) for i, j in pairs
                  if (h.seg_a, i) in self._geometry and (h.seg_b, j) in self._geometry]
        if not usable:
            res = RegistrationResult(T_rough, T_rough, 0.0, float("inf"), False,
                                     "no sub-map geometry available", [])
        else:
            centre_b = B.T[h.idx_b, :3, 3].mean(0)
            res = refine_overlap(T_rough, usable, A.T[: A.n], B.T[: B.n],
                                 lambda i, j, T0, again: self._register_pair(h.seg_a, i, h.seg_b, j, T0, again),
                                 centre_b, rcfg)
        reg = {"T_a_b": res.T_a_b.tolist(), "fitness": res.fitness,
               "rmse_m": res.rmse_m if np.isfinite(res.rmse_m) else None,
               "accepted": res.accepted, "reason": res.reason}
        self.store.put_registration(key, reg)
        if not self.config.store.keep_geometry:
            self.store.drop_geometry(wanted)
        log.debug("registration %s: %s", key, reg)
        return reg, T_rough, pairs

    def update(self) -> MergeResult:
        """Recompute what changed and return the current clusters and corrections."""
        self._revision += 1
        self.store.set_meta("revision", self._revision)
        segs = self._active()
        self._grow_pairs(segs)
        self._needed = set()
        ccfg = self.config.clustering
        overlaps = self._verified([h for pair in sorted(self._hypotheses) for h in self._hypotheses[pair]])
        accepted = [k for k, (h, reg, _) in enumerate(overlaps) if reg is not None and reg["accepted"]]
        contradicted: dict[int, str] = {}
        by_residual: list[int] = []  # the contradicted ones the optimized graphs disagree with
        for _round in range(self.config.max_consistency_rounds + 1):
            live = [k for k in accepted if k not in contradicted]
            weights: dict[tuple[str, str], float] = {}
            for k in live:
                h = overlaps[k][0]
                w = overlap_weight(h.length_m, h.feature_distance, ccfg)
                weights[(h.seg_a, h.seg_b)] = weights.get((h.seg_a, h.seg_b), 0.0) + w
            clusters = spectral_clusters(segs, weights, ccfg)
            T_map_odom, poses, residuals, frozen = self._solve(clusters, live, overlaps)
            # per cluster, the weakest overlap among those its optimized graph disagrees with
            weakest: dict[int, tuple[float, float, int]] = {}
            cluster_of = {s: c for c, members in enumerate(clusters) for s in members}
            for k in live:
                h = overlaps[k][0]
                if cluster_of[h.seg_a] != cluster_of[h.seg_b]:
                    continue
                r = residuals.get(k)
                if r is not None and r > self.config.consistency_tolerance_m:
                    c = cluster_of[h.seg_a]
                    cand = (overlap_weight(h.length_m, h.feature_distance, ccfg), -r, k)
                    if c not in weakest or cand < weakest[c]:
                        weakest[c] = cand
            if _round == self.config.max_consistency_rounds:
                break
            if not weakest:
                held_out = self._ambiguous(overlaps, live, by_residual)
                if not held_out:
                    break
                for k in live:
                    h = overlaps[k][0]
                    seg = h.seg_a if h.seg_a in held_out else h.seg_b if h.seg_b in held_out else None
                    if seg is not None:
                        contradicted[k] = f"ambiguous: {seg}'s overlaps place it inconsistently"
                continue
            for _, neg_r, k in weakest.values():
                contradicted[k] = f"contradicted by its cluster (median residual {-neg_r:.1f} m)"
                by_residual.append(k)
        cluster_of = {s: c for c, members in enumerate(clusters) for s in members}
        self._freeze_settled(clusters, T_map_odom, poses, frozen)
        for s, seg in self._segments.items():
            if seg.n and self._settled(s):
                seg.compact()  # settled; should it grow again, append() doubles from n
        self._n_at_update = {s: seg.n for s, seg in self._segments.items()}
        result = self._result(segs, clusters, cluster_of, T_map_odom, poses, overlaps, accepted,
                              contradicted, weights)
        self.store.replace_ledger([_record_dict(o) for o in result.overlaps], weights)
        release_free_heap()  # what this update's graphs and ICPs freed (automerge_core.heap)
        return result

    def _verified(self, hyps: list[OverlapHypothesis]) -> list[tuple[OverlapHypothesis, dict | None, np.ndarray]]:
        """(hypothesis, registration or None while geometry is missing, T_rough) of the
        hypotheses max_verified_overlaps_per_segment lets through, in the order given,
        verified heaviest first. Of those it leaves out, the ones no later keyframe can
        bring back are forgotten: their pair is settled (no matcher) and both segments
        hold that many heavier accepted overlaps of settled pairs, which only more
        keyframes of those segments could change, and those match the pair afresh."""
        ccfg, cap = self.config.clustering, self.config.max_verified_overlaps_per_segment
        out: list = [None] * len(hyps)
        held: dict[str, int] = {}  # accepted overlaps per segment so far, heaviest first
        held_settled: dict[str, int] = {}  # of them, those of settled pairs
        forget: set[int] = set()
        order = sorted(range(len(hyps)), key=lambda k: (-overlap_weight(hyps[k].length_m,
                                                                        hyps[k].feature_distance, ccfg), k))
        for k in order:
            h = hyps[k]
            settled = (h.seg_a, h.seg_b) not in self._matchers
            if cap and held.get(h.seg_a, 0) >= cap and held.get(h.seg_b, 0) >= cap:
                if settled and held_settled.get(h.seg_a, 0) >= cap and held_settled.get(h.seg_b, 0) >= cap:
                    forget.add(k)
                continue
            reg, T_rough, _ = self._verify(h)
            out[k] = (h, reg, T_rough)
            if reg is not None and reg["accepted"]:
                for seg in (h.seg_a, h.seg_b):
                    held[seg] = held.get(seg, 0) + 1
                    if settled:
                        held_settled[seg] = held_settled.get(seg, 0) + 1
        if forget:
            gone = {id(hyps[k]) for k in forget}
            for pair in {(hyps[k].seg_a, hyps[k].seg_b) for k in forget}:
                kept = [h for h in self._hypotheses[pair] if id(h) not in gone]
                if kept:
                    self._hypotheses[pair] = kept
                else:
                    del self._hypotheses[pair]
            with self.store.transaction():
                self._store_hypotheses(sorted({(hyps[k].seg_a, hyps[k].seg_b) for k in forget}))
        return [o for o in out if o is not None]

    def _ambiguous(self, overlaps, live: list[int], contradicted: list[int]) -> set[str]:
        """Segments whose contradicted overlaps weigh >= ambiguity_ratio of their live ones."""
        ccfg = self.config.clustering
        live_w: dict[str, float] = {}
        contra_w: dict[str, float] = {}
        for ks, acc in ((live, live_w), (contradicted, contra_w)):
            for k in ks:
                h = overlaps[k][0]
                w = overlap_weight(h.length_m, h.feature_distance, ccfg)
                for seg in (h.seg_a, h.seg_b):
                    acc[seg] = acc.get(seg, 0.0) + w
        return {seg for seg, w in contra_w.items()
                if seg in live_w and w >= self.config.ambiguity_ratio * live_w[seg]}

    def _frozen_in(self, anchor: str, members: list[str]):
        """The cluster's frozen segments, less those that grew or left: those in its
        anchor's frame, and the others by the frame (a former anchor) they froze in.
        A former anchor's frame that holds the anchor becomes the anchor's (moved so
        that the anchor's T_map_odom is the identity)."""
        member = set(members)
        by_frame: dict[str, dict[str, tuple[np.ndarray, np.ndarray]]] = {}
        for frame, segs in self._frozen.items():
            kept = {s: (T, P) for s, (T, P) in segs.items() if s in member and len(P) == self._segments[s].n}
            if kept:
                by_frame[frame] = kept
        own = by_frame.pop(anchor, {})
        holder = next((f for f, segs in by_frame.items() if anchor in segs), None)
        if not own and holder is not None:
            M = inv_T(by_frame[holder][anchor][0])
            own = {s: (M @ T, M @ P) for s, (T, P) in by_frame.pop(holder).items()}
        return own, by_frame

    def _freeze_settled(self, clusters: list[list[str]], T_map_odom: dict[str, np.ndarray],
                        poses: dict[str, np.ndarray],
                        frozen_in_solve: dict[str, dict[str, tuple[np.ndarray, np.ndarray]]]) -> None:
        """After an update: freeze the oldest settled segments of clusters that optimize
        more than ``max_optimized_segments``, down to half of them. ``frozen_in_solve``:
        anchor -> the segments the solve held frozen, in its frame."""
        cap = self.config.max_optimized_segments
        frozen_now: dict[str, dict[str, tuple[np.ndarray, np.ndarray]]] = {}
        for members in clusters:
            anchor = members[0]
            frozen = dict(frozen_in_solve.get(anchor, {}))
            free = [s for s in members if s not in frozen]
            if len(free) > cap:
                settled = sorted((s for s in free if self._settled(s)),
                                 key=lambda s: (int(self._segments[s].stamps[0]), s))
                for s in settled[: len(free) - cap // 2]:
                    frozen[s] = (T_map_odom[s].copy(), poses[s].copy())
                if settled:
                    log.info("cluster %s: %d of %d segments frozen", anchor, len(frozen), len(members))
            if frozen:
                frozen_now[anchor] = frozen
        if {a: set(f) for a, f in frozen_now.items()} != {a: set(f) for a, f in self._frozen.items()}:
            self.store.replace_frozen(frozen_now)
        self._frozen = frozen_now

    def _solve(self, clusters: list[list[str]], live: list[int],
               overlaps: list[tuple[OverlapHypothesis, dict | None, np.ndarray]]):
        """Pose graphs of the clusters; residuals: overlap index -> median closure residual;
        frozen: anchor -> frozen segment -> (T_map_odom, T_map_keyframe) in the solve's frame."""
        T_map_odom: dict[str, np.ndarray] = {}
        frozen_out: dict[str, dict[str, tuple[np.ndarray, np.ndarray]]] = {}
        poses: dict[str, np.ndarray] = {}
        residuals: dict[int, float] = {}
        cluster_of = {s: c for c, members in enumerate(clusters) for s in members}
        per_cluster: dict[int, list[int]] = {}
        for k in live:
            h = overlaps[k][0]
            if cluster_of[h.seg_a] == cluster_of[h.seg_b]:
                per_cluster.setdefault(cluster_of[h.seg_a], []).append(k)
        anchors = set()
        for c, members in enumerate(clusters):
            anchor = members[0]
            if len(members) == 1 or c not in per_cluster:
                for s in members:
                    seg = self._segments[s]
                    T_map_odom[s] = np.eye(4)
                    poses[s] = seg.T[: seg.n].copy()
                continue
            anchors.add(anchor)
            edges = [(overlaps[k][0], np.asarray(overlaps[k][1]["T_a_b"]), k) for k in per_cluster[c]]
            init, tree = _spanning_tree(anchor, members, edges, self.config.clustering)
            in_graph = _graph_edges(edges, tree, self.config.max_graph_overlaps_per_segment,
                                    self.config.clustering)
            own, others = self._frozen_in(anchor, members)
            frozen = dict(own)
            for segs in others.values():
                frozen.update(segs)
            odom = {s: self._segments[s].T[: self._segments[s].n] for s in members if s not in frozen}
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
                Ta, Tb = (self._segments[x].T[: self._segments[x].n] for x in (h.seg_a, h.seg_b))
                rel = inv_T(Ta[h.idx_a]) @ T_a_b @ Tb[h.idx_b]
                mine = [ClosureFactor(h.seg_a, int(h.idx_a[m]), h.seg_b, int(h.idx_b[m]), rel[m])
                        for m in _factor_rows(len(h.idx_a), self.config.max_factors_per_overlap)]
                if k not in in_graph:
                    left_out.append((k, mine))
                    continue
                factors += mine
                owner.update((f.key(), k) for f in mine)
            sol = self.backend.solve(anchor, odom, factors, init, {s: P for s, (_, P) in own.items()},
                                     {f: {s: P for s, (_, P) in segs.items()} for f, segs in others.items()},
                                     init_group)
            T_map_odom.update(sol.T_map_odom)
            held = dict(own)
            for frame, segs in others.items():  # re-expressed in this cluster's frame
                G = sol.T_map_group[frame]
                held.update((s, (G @ T, sol.poses[s])) for s, (T, _) in segs.items())
            T_map_odom.update((s, T) for s, (T, _) in held.items())
            poses.update(sol.poses)
            if held:
                frozen_out[anchor] = held
            by_overlap: dict[int, list[float]] = {}
            for key, r in sol.residuals_m.items():
                by_overlap.setdefault(owner[key], []).append(r)
            for k, mine in left_out:  # judged by the poses the graph settled on
                by_overlap[k] = [closure_residual_m(sol.poses, f) for f in mine]
            for k, rs in by_overlap.items():
                residuals[k] = float(np.median(rs))
        self.backend.keep_only(anchors)
        return T_map_odom, poses, residuals, frozen_out

    def _result(self, segs, clusters, cluster_of, T_map_odom, poses, overlaps, accepted,
                contradicted, weights) -> MergeResult:
        ccfg = self.config.clustering
        orecs: list[OverlapRecord] = []
        acc = set(accepted)
        for k, (h, reg, T_rough) in enumerate(overlaps):
            w = overlap_weight(h.length_m, h.feature_distance, ccfg)
            if reg is None:
                status, reason, ok = "pending_geometry", "waiting for sub-map geometry", False
            elif k not in acc:
                status, reason, ok = "rejected_registration", reg["reason"], False
            elif k in contradicted:
                status, reason, ok = "contradicted", contradicted[k], False
            else:
                status, reason, ok = "accepted", "", True
            fit = float(reg["fitness"]) if reg else float("nan")
            rmse = float(reg["rmse_m"]) if reg and reg["rmse_m"] is not None else float("nan")
            T_a_b = np.asarray(reg["T_a_b"]) if reg else T_rough
            orecs.append(OverlapRecord(h.seg_a, h.seg_b, h.direction, len(h.idx_a), h.length_m,
                                       h.feature_distance, w if ok else 0.0, T_a_b, fit, rmse, ok,
                                       status, reason))
        overlap_m: dict[tuple[str, str], float] = {}
        for o in orecs:
            if o.accepted:
                overlap_m[(o.seg_a, o.seg_b)] = overlap_m.get((o.seg_a, o.seg_b), 0.0) + o.length_m
        stamps = {s: self._segments[s].stamps[: self._segments[s].n].copy() for s in segs}
        stats = dict(self.stats)
        stats["segments"] = len(segs)
        stats["clusters"] = len(clusters)
        stats["closures_accepted"] = sum(o.num_matches for o in orecs if o.accepted)
        stats["closures_rejected"] = sum(o.num_matches for o in orecs) - stats["closures_accepted"]
        stats["segments_frozen"] = sum(len(f) for f in self._frozen.values())  # as of the next update
        stats["pairs_matching"] = len(self._matchers)  # pairs with a segment that grew
        stats["overlaps_unverified"] = sum(map(len, self._hypotheses.values())) - len(overlaps)  # not forgotten
        return MergeResult(self._revision, clusters, cluster_of, T_map_odom, poses, stamps, orecs,
                           dict(sorted(weights.items())), dict(sorted(overlap_m.items())), stats,
                           self.needed_geometry(), [h for h, _, _ in overlaps])

    def close(self) -> None:
        """Close the store (the server object is unusable afterwards)."""
        self.store.close()


def _factor_rows(n: int, k: int) -> list[int]:
    """Of an overlap's n matches, the rows that become factors: at most k, evenly spread,
    the first and the last included (the ends carry the overlap's rotation)."""
    if n <= k:
        return list(range(n))
    return np.unique(np.linspace(0, n - 1, k).round().astype(int)).tolist()


def _record_dict(o: OverlapRecord) -> dict:
    return {"seg_a": o.seg_a, "seg_b": o.seg_b, "direction": o.direction, "num_matches": o.num_matches,
            "length_m": o.length_m, "weight": o.weight, "status": o.status, "reason": o.reason,
            "T_a_b": np.asarray(o.T_a_b).tolist()}


def _graph_edges(edges, tree: set[int], per_segment: int, ccfg: ClusteringConfig) -> set[int]:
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


def _spanning_tree(anchor: str, members: list[str], edges,
                   ccfg: ClusteringConfig) -> tuple[dict[str, np.ndarray], set[int]]:
    """Initial T_map_odom per member from the anchor along the maximum-weight spanning
    tree, and the tree's overlap indices."""
    T = {anchor: np.eye(4)}
    used: set[int] = set()
    ranked = sorted(edges, key=lambda e: (-overlap_weight(e[0].length_m, e[0].feature_distance, ccfg),
                                          e[0].seg_a, e[0].seg_b, e[0].direction))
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
    return T, used
