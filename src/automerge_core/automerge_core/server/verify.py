"""Verification of overlap hypotheses: sub-map registration, cached in the store.

    OverlapHypothesis  ->  rough transform (matched keyframe poses)
                       ->  distinctiveness of its alignment (automerge_core.server.distinct):
                           an ambiguous one (a shifted alignment fits as well) is held
                       ->  the verify pairs' sub-map ICP (automerge_core.server.registration)
                       ->  Verification (T_a_b, fitness, rmse_m, accepted, reason)

A hypothesis whose sub-maps have not arrived yet is not verified: its keyframes
are noted as needed (the server requests them) and its :class:`Candidate` has no
verification. The verify pairs of a hypothesis depend on the hypothesis alone, so
the verdict does not depend on when updates ran; the verdicts (and the pair ICPs
behind them) are cached in the store, so a restarted server does not register
again. :func:`verify_heaviest` verifies hypotheses from the heaviest down within
the per-segment cap and says which ones to forget.
"""

from __future__ import annotations

import hashlib
import logging
import time
from collections.abc import Callable, Iterable
from concurrent.futures import Future
from dataclasses import dataclass, replace

import numpy as np

from automerge_core.errors import InputError
from automerge_core.server import background
from automerge_core.server.distinct import DistinctConfig, Distinctiveness, distinctiveness
from automerge_core.server.lcd import OverlapHypothesis
from automerge_core.server.registration import (RegistrationConfig, RegistrationResult, icp_point_to_plane,
                                                refine_overlap, rough_transform, verify_pairs_of)
from automerge_core.server.segments import SegmentArrays
from automerge_core.server.store import KeyframeStore

__all__ = ["Candidate", "Verification", "Verifier", "KeyframeSet", "verify_heaviest", "release_key"]


class KeyframeSet:
    """A set of keyframe keys (segment_id, index) held as one bit per index of each segment.

    The server notes every keyframe whose sub-map is in its store: as a Python set of
    tuples that is about 170 bytes per keyframe (tuple, index, segment-id string, table
    slot), more than a tenth of what the keyframe's own arrays take; here it is an
    eighth of a byte, plus one bytearray per segment (doubled as it grows).
    """

    def __init__(self, keys: Iterable[tuple[str, int]] = ()) -> None:
        self._bits: dict[str, bytearray] = {}
        for key in keys:
            self.add(key)

    def add(self, key: tuple[str, int]) -> None:
        seg, i = key[0], int(key[1])
        if i < 0:
            raise ValueError(f"keyframe index {i} < 0")
        bits = self._bits.setdefault(seg, bytearray())
        if (i >> 3) >= len(bits):
            bits.extend(bytes(max((i >> 3) + 1 - len(bits), len(bits))))
        bits[i >> 3] |= 1 << (i & 7)

    def __contains__(self, key: object) -> bool:
        if not isinstance(key, tuple) or len(key) != 2:
            return False
        bits = self._bits.get(key[0])
        i = int(key[1])
        return bits is not None and 0 <= i and (i >> 3) < len(bits) and bool(bits[i >> 3] >> (i & 7) & 1)

    def __len__(self) -> int:
        return sum(bin(b).count("1") for bits in self._bits.values() for b in bits)


def release_key(h: OverlapHypothesis) -> tuple:
    """What identifies a hypothesis for a release by loop (its pair, direction and matches)."""
    return (h.seg_a, h.seg_b, h.direction, np.asarray(h.idx_a).tobytes(), np.asarray(h.idx_b).tobytes())

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class Verification:
    """The verdict of an overlap hypothesis's sub-map registration.

    T_a_b: T_odomA_odomB, refined (the rough fit when rejected); fitness: of the best
    valid pair (or the best tried); rmse_m: its point-to-plane RMSE [m], NaN when no
    pair registered; accepted; reason: "" or why it was rejected.
    """

    T_a_b: np.ndarray
    fitness: float
    rmse_m: float
    accepted: bool
    reason: str

    @classmethod
    def of(cls, res: RegistrationResult) -> Verification:
        return cls.from_dict({"T_a_b": res.T_a_b.tolist(), "fitness": res.fitness,
                              "rmse_m": res.rmse_m if np.isfinite(res.rmse_m) else None,
                              "accepted": res.accepted, "reason": res.reason})

    def to_dict(self) -> dict:
        """The store's JSON form (rmse_m None when not finite)."""
        return {"T_a_b": np.asarray(self.T_a_b).tolist(), "fitness": self.fitness,
                "rmse_m": self.rmse_m if np.isfinite(self.rmse_m) else None,
                "accepted": self.accepted, "reason": self.reason}

    @classmethod
    def from_dict(cls, d: dict) -> Verification:
        return cls(np.asarray(d["T_a_b"], dtype=np.float64), float(d["fitness"]),
                   float("nan") if d["rmse_m"] is None else float(d["rmse_m"]), bool(d["accepted"]),
                   str(d["reason"]))


@dataclass(frozen=True, slots=True)
class Candidate:
    """An overlap hypothesis with its rough transform, its verification (None while sub-map
    geometry is missing, and for an ambiguous alignment, which is not registered) and the
    distinctiveness of its alignment (None when the test is off)."""

    hypothesis: OverlapHypothesis
    T_rough: np.ndarray
    verification: Verification | None
    distinct: Distinctiveness | None = None

    @property
    def ambiguous(self) -> bool:
        """Held: a shifted alignment of the pair fits about as well as this one."""
        return self.distinct is not None and self.distinct.ambiguous

    @property
    def accepted(self) -> bool:
        """Distinct, registered and accepted (a candidate for the clusters)."""
        return not self.ambiguous and self.verification is not None and self.verification.accepted

    @property
    def T_a_b(self) -> np.ndarray:
        """T_odomA_odomB: the verification's, the rough one while there is none."""
        return self.T_rough if self.verification is None else self.verification.T_a_b


def _overlap_key(h: OverlapHypothesis, pairs: list[tuple[int, int]]) -> str:
    return f"{h.seg_a}|{h.seg_b}|{h.direction}|" + ",".join(f"{i}:{j}" for i, j in pairs)


# How much more a sub-map of a never-accepted pair is worth than one of a growing overlap.
NEW_OVERLAP_GAIN = 4.0


class Verifier:
    """Verifies hypotheses from the server's keyframes and the sub-maps in its store, and
    keeps account of that geometry: which sub-maps are stored, which the agents no longer
    hold (``unavailable``, stored too) and which the hypotheses verified since
    :meth:`start` still need."""

    def __init__(self, store: KeyframeStore, segments: dict[str, SegmentArrays], config: RegistrationConfig,
                 keep_geometry: bool, distinct: DistinctConfig | None = None, workers: int = 0):
        self.store, self.segments, self.config, self.keep_geometry = store, segments, config, keep_geometry
        # worker processes that register sub-maps for a budgeted update (0: inside the
        # update, within its budget; automerge_core.server.background), and the jobs sent to
        # them: overlap key -> (future, hypothesis, the sub-maps it registers)
        self.workers = int(workers)
        self._jobs: dict[str, tuple[Future, OverlapHypothesis, list[tuple[str, int]]]] = {}
        self.distinct_config = distinct or DistinctConfig()
        # ambiguous hypotheses (release_key) that a loop through other overlaps confirmed in
        # this update (MergeServer sets them between its two verification passes)
        self.released: set[tuple] = set()
        # verdicts of the current and the previous round, by what they depend on (the pair's
        # keyframe counts and the matches): a settled pair is not tested again every update
        self._distinct_now: dict[tuple, Distinctiveness] = {}
        self._distinct_before: dict[tuple, Distinctiveness] = {}
        # rough_transform of the hypotheses of this and the previous round, by their matches
        # (their keyframes' poses never change): a city holds thousands of hypotheses, all
        # verified at every update, and the fit was a sixth of a live update there
        self._rough_now: dict[tuple, np.ndarray] = {}
        self._rough_before: dict[tuple, np.ndarray] = {}
        self.geometry = KeyframeSet(store.geometry_keys())  # sub-maps in the store
        self.unavailable: set[tuple[str, int]] = {tuple(k) for k in store.get_meta("unavailable", [])}
        # sub-maps the verifications of this round wait for -> the expected gain of fetching it
        self.needed: dict[tuple[str, int], float] = {}
        # this update's verification budget and spending (begin_update)
        self.budget_s = 0.0
        self.icp_s = 0.0  # wall time of sub-map registration [s]
        self.distinct_s = 0.0  # of distinctiveness tests [s]
        self.deferred = 0
        # growing overlaps between two verifications (begin_update's reverify_growth)
        self.reverify_growth = 0.0
        self.growing: set[str] = set()  # segments with new keyframes in this update
        self.waiting = 0
        self._verified_matches: dict[tuple[str, str, str], int] = {}  # pair, direction -> matches when last tested
        # pair, direction -> the version of a new overlap whose sub-maps were asked for (_first_version)
        self._asked: dict[tuple[str, str, str], OverlapHypothesis] = {}
        self.cluster_of: dict[str, int] = {}  # the previous update's clusters (begin_update)

    def begin_update(self, budget_s: float = 0.0, reverify_growth: float = 0.0,
                     growing: set[str] | None = None, cluster_of: dict[str, int] | None = None) -> None:
        """A new update, which may spend ``budget_s`` [s] of wall time verifying (the
        distinctiveness tests and the sub-map registrations that are not cached; 0: no
        limit). Past half of it, a hypothesis that only refines an accepted overlap (one
        with a stand-in, :meth:`_interim`) is deferred; past all of it, every hypothesis
        that needs work (:attr:`deferred` counts them). A deferred one stands as if its
        geometry were still on the way (the overlap as last verified, or unverified), and a
        later update verifies it. A test or registration under way is finished, so each
        update does at least one: the deferred work always ends. Overlaps that could join
        two maps get the second half of the budget to themselves, so the growth of overlaps
        already accepted, which recurs at every update while robots drive along each other,
        cannot starve them.

        reverify_growth (with a budget only): while one of its segments grows (in
        ``growing``), an overlap tested before is tested again only once it has this
        fraction more matches than then (it waits meanwhile, :attr:`waiting` counts it, as
        if its geometry were on the way). An overlap between two robots driving along each
        other grows at every update, and each of its versions is a new hypothesis: tested
        and registered at every step, a city's growing overlaps took the whole budget and
        more, and the new ones waited behind them. Without a budget (offline, a save, the
        final result) every hypothesis is verified as it is.

        cluster_of: the previous update's cluster of each segment (for :meth:`_first_version`:
        which overlaps could join two maps)."""
        self.budget_s, self.icp_s, self.distinct_s, self.deferred = float(budget_s), 0.0, 0.0, 0
        self.cluster_of = dict(cluster_of or {})
        self.reverify_growth = float(reverify_growth) if budget_s > 0 else 0.0
        self.growing, self.waiting = set(growing or ()), 0
        for key in [k for k, (future, _, _) in self._jobs.items() if future.done()]:
            self._collect(key)

    @property
    def spent_s(self) -> float:
        """This update's verification time so far [s]."""
        return self.icp_s + self.distinct_s

    def _deferred(self, h: OverlapHypothesis, T_rough: np.ndarray, wait_for_growth: bool = True) -> Candidate | None:
        """The stand-in of ``h`` when its next step (a test or a registration not cached)
        waits for more growth (unless not ``wait_for_growth``) or the budget defers it,
        else None (go on)."""
        if self.budget_s <= 0:
            return None
        if wait_for_growth and self.reverify_growth > 0 and (h.seg_a in self.growing or h.seg_b in self.growing):
            before = self._verified_matches.get((h.seg_a, h.seg_b, h.direction))
            if before is not None and len(h.idx_a) < (1.0 + self.reverify_growth) * before:
                self.waiting += 1
                return self._interim(h) or self._asked_stand_in(h) or Candidate(h, T_rough, None)
        if self.spent_s < 0.5 * self.budget_s:
            return None
        interim = self._interim(h)
        if interim is None and self.spent_s < self.budget_s:
            return None
        self.deferred += 1
        return interim or Candidate(h, T_rough, None)

    def start(self) -> None:
        """A new round of verification: what is needed is noted afresh."""
        self.needed = {}
        self._distinct_before, self._distinct_now = self._distinct_now, {}
        self._rough_before, self._rough_now = self._rough_now, {}

    def close(self) -> None:
        """Cancel the registrations sent to workers and not started yet."""
        for future, _, _ in self._jobs.values():
            future.cancel()
        self._jobs.clear()

    def needed_geometry(self) -> list[tuple[str, int]]:
        """Keyframe sub-maps the hypotheses verified since :meth:`start` wait for, the most
        valuable first (:meth:`_note_needed`; ties by key). A robot on a thin link answers
        in this order (automerge_core.link.budget), so its bytes go where they merge most."""
        return sorted(self._missing(list(self.needed)), key=lambda k: (-self.needed[k], k))

    def _note_needed(self, h: OverlapHypothesis, missing: list[tuple[str, int]]) -> None:
        """Note the sub-maps ``h`` waits for, with the expected gain of each: the overlap's
        matches per missing sub-map (what its verification brings per byte), four times as
        much for a pair never accepted before, whose verification may join two maps (the
        growth of an accepted overlap only refines a map the robots already have)."""
        grows = self.store.get_registration(_accepted_key(h)) is not None
        gain = len(h.idx_a) * (1.0 if grows else NEW_OVERLAP_GAIN) / len(missing)
        for key in missing:
            self.needed[key] = max(self.needed.get(key, 0.0), gain)

    def mark_unavailable(self, key: tuple[str, int]) -> None:
        self.unavailable.add(key)
        self.store.set_meta("unavailable", sorted(self.unavailable))

    def put_geometry(self, key: tuple[str, int], points: np.ndarray) -> None:
        self.store.put_geometry(key[0], key[1], points)
        self.geometry.add(key)

    def distinct(self, h: OverlapHypothesis) -> Distinctiveness | None:
        """The distinctiveness of the hypothesis's alignment (None when the test is off)."""
        if not self.distinct_config.enabled:
            return None
        A, B = self.segments[h.seg_a], self.segments[h.seg_b]

        def spacing_m(s: SegmentArrays) -> float:
            return float(s.dist[s.n - 1] - s.dist[0]) / max(s.n - 1, 1)

        key = self._distinct_key(h)
        res = self._distinct_now.get(key) or self._distinct_before.get(key)
        if res is None:
            t0 = time.perf_counter()
            res = distinctiveness(A.desc[: A.n], B.desc[: B.n], h.idx_a, h.idx_b, spacing_m(A), spacing_m(B),
                                  self.distinct_config, (h.seg_a, h.seg_b))
            self.distinct_s += time.perf_counter() - t0
            self._verified_matches[(h.seg_a, h.seg_b, h.direction)] = len(h.idx_a)
        self._distinct_now[key] = res
        return res

    def _distinct_key(self, h: OverlapHypothesis) -> tuple:
        """What a distinctiveness verdict depends on: the pair's keyframe counts and the
        matches (by a 16-byte digest, not their bytes: the verdicts of two rounds of every
        hypothesis are held, and their matches would be a second copy of them)."""
        return (h.seg_a, h.seg_b, h.direction, self.segments[h.seg_a].n, self.segments[h.seg_b].n,
                len(h.idx_a), _matches_digest(h))

    def rough(self, h: OverlapHypothesis) -> np.ndarray:
        """The hypothesis's rough T_odomA_odomB (registration.rough_transform of its matched
        keyframes' poses), cached by the matches for this round and the next (read-only)."""
        key = (h.seg_a, h.seg_b, h.direction, len(h.idx_a), _matches_digest(h))
        T = self._rough_now.get(key)
        if T is None:
            T = self._rough_before.get(key)
            if T is None:
                A, B = self.segments[h.seg_a], self.segments[h.seg_b]
                T, _ = rough_transform(A.T[h.idx_a], B.T[h.idx_b], h.direction, self.config)
                T.flags.writeable = False
            self._rough_now[key] = T
        return T

    def _distinct_known(self, h: OverlapHypothesis) -> bool:
        key = self._distinct_key(h)
        return key in self._distinct_now or key in self._distinct_before

    def verify(self, h: OverlapHypothesis) -> Candidate:
        """The hypothesis with its (cached) verification, or none while geometry is missing
        or its alignment is ambiguous (held without registering: no geometry requested)."""
        T_rough = self.rough(h)
        if self.distinct_config.enabled and not self._distinct_known(h):
            stand_in = self._deferred(h, T_rough)
            if stand_in is not None:
                return stand_in
        distinct = self.distinct(h)
        if distinct is not None and distinct.ambiguous and release_key(h) in self.released:
            distinct = replace(distinct, ambiguous=False,
                               reason="released: its cluster's map, joined by other overlaps, places the pair "
                                      "at this alignment, not at the rival's")
        if distinct is not None and distinct.ambiguous:
            log.debug("overlap %s|%s|%s held: %s", h.seg_a, h.seg_b, h.direction, distinct.reason)
            return Candidate(h, T_rough, None, distinct)
        candidate = self._verify_distinct(h, T_rough)
        return Candidate(candidate.hypothesis, candidate.T_rough, candidate.verification, distinct)

    def _verify_distinct(self, h: OverlapHypothesis, T_rough: np.ndarray, wait_for_growth: bool = True) -> Candidate:
        A, B = self.segments[h.seg_a], self.segments[h.seg_b]
        rcfg = self.config
        # The pairs depend on the hypothesis only (not on what was registered before), so
        # the final poses do not depend on when updates ran; pair ICPs stay cached.
        pairs = verify_pairs_of(h.idx_a, h.idx_b, rcfg.num_verify_pairs)
        key = _overlap_key(h, pairs)
        cached = self.store.get_registration(key)
        if cached is None and key in self._jobs and (self.budget_s <= 0 or self._jobs[key][0].done()):
            cached = self._collect(key)  # without a budget, wait for the worker's answer
        if cached is not None:
            return self._verdict(h, T_rough, Verification.from_dict(cached))
        wanted = _wanted(h, pairs)
        missing = self._missing(wanted)
        if missing:
            interim = self._interim(h)
            if interim is not None:
                self._note_needed(h, missing)
                return interim
            return self._first_version(h, T_rough, missing)
        usable = [(i, j) for i, j in pairs
                  if (h.seg_a, i) in self.geometry and (h.seg_b, j) in self.geometry]
        stand_in = self._deferred(h, T_rough, wait_for_growth) if usable else None
        if stand_in is not None:
            return stand_in
        if usable and self.workers > 0 and self.budget_s > 0:
            sent = self._in_background(h, T_rough, key, usable, wanted)
            if sent is not None:
                return sent
        t0 = time.perf_counter()
        if not usable:
            res = RegistrationResult(T_rough, T_rough, 0.0, float("inf"), False,
                                     "no sub-map geometry available", [])
        else:
            centre_b = B.T[h.idx_b, :3, 3].mean(0)
            res = refine_overlap(T_rough, usable, A.T[: A.n], B.T[: B.n],
                                 lambda i, j, T0, again: self._register_pair(h.seg_a, i, h.seg_b, j, T0, again),
                                 centre_b, rcfg)
        self.icp_s += time.perf_counter() - t0
        self._verified_matches[(h.seg_a, h.seg_b, h.direction)] = len(h.idx_a)
        verification = Verification.of(res)
        self._store_verdict(key, verification, wanted, "")
        return self._verdict(h, T_rough, verification)

    def _store_verdict(self, key: str, verification: Verification, wanted: list[tuple[str, int]],
                       where: str) -> None:
        """An overlap's registration verdict into the store (what a restart and every later
        update read), its sub-maps dropped from memory unless ``keep_geometry``: the same
        whether this process or a worker (``where``) registered it."""
        self.store.put_registration(key, verification.to_dict())
        if not self.keep_geometry:
            self.store.drop_geometry(wanted)
        log.debug("registration %s%s: %s", key, where, verification)

    def _first_version(self, h: OverlapHypothesis, T_rough: np.ndarray,
                       missing: list[tuple[str, int]]) -> Candidate:
        """A new overlap (no version accepted yet) whose sub-maps are missing: with a budget
        (live), if it could join two maps (its segments were in different clusters at the
        previous update), the version whose sub-maps were asked for is verified once they
        are all here, and stands in for the grown one if accepted (:meth:`_asked_stand_in`).

        An overlap grows while a robot drives along another's road, and its verify pairs
        reach its newest keyframes (registration.verify_pairs_of), so each update asked
        for the sub-maps of its current version, and by the next one it had grown past
        them: a new overlap waited for sub-maps until it stopped growing. In a live demo a
        robot that met another's road in its last 20 s got its first merged pose only
        after its drive. The version asked for is kept until it has a verdict, so a slow
        link cannot make it chase the growth either; a rejected one gives way to the
        current version. Inside one map, or without a budget, the hypothesis waits as it is:
        in the city (an update every 200 keyframes), verifying the early version of every
        new overlap doubled the backlog of registrations, and an overlap inside a cluster
        only refines a map its robots already share; the offline merge holds every sub-map,
        and the final result is the grown overlap's."""
        if self.budget_s <= 0 or self._joined(h):
            self._note_needed(h, missing)
            return Candidate(h, T_rough, None)
        stand_in = self._asked_stand_in(h)
        if stand_in is not None:
            return stand_in
        pair = (h.seg_a, h.seg_b, h.direction)
        if pair not in self._asked:  # none asked for, or it had its verdict
            self._asked[pair] = h
            self._note_needed(h, missing)
        return Candidate(h, T_rough, None)

    def _asked_stand_in(self, h: OverlapHypothesis) -> Candidate | None:
        """The version of ``h``'s overlap whose sub-maps were asked for, verified once they
        are all here, as the stand-in of ``h`` when accepted (None otherwise: its sub-maps
        are on the way, it is in a worker or deferred, or it was rejected and forgotten)."""
        pair = (h.seg_a, h.seg_b, h.direction)
        asked = self._asked.get(pair)
        if self.budget_s <= 0 or asked is None:
            return None
        if self._joined(h) or not (_spans_overlap(asked.idx_a, h.idx_a) and _spans_overlap(asked.idx_b, h.idx_b)):
            del self._asked[pair]  # joined by other overlaps meanwhile, or another stretch of the pair
            return None
        missing = self._missing(_wanted(asked, verify_pairs_of(asked.idx_a, asked.idx_b, self.config.num_verify_pairs)))
        if missing:
            self._note_needed(asked, missing)
            return None
        # not held back by reverify_growth: that is for the grown versions, which wait
        verdict = self._verify_distinct(asked, self.rough(asked), wait_for_growth=False)
        if verdict.verification is None:
            return None
        del self._asked[pair]
        return self._interim(h)

    def _missing(self, wanted: list[tuple[str, int]]) -> list[tuple[str, int]]:
        """The sub-maps of ``wanted`` neither stored nor known to be gone."""
        return [k for k in wanted if k not in self.geometry and k not in self.unavailable]

    def _joined(self, h: OverlapHypothesis) -> bool:
        """Both segments were in one cluster at the previous update."""
        a, b = self.cluster_of.get(h.seg_a), self.cluster_of.get(h.seg_b)
        return a is not None and a == b

    def _in_background(self, h: OverlapHypothesis, T_rough: np.ndarray, key: str, usable: list[tuple[int, int]],
                       wanted: list[tuple[str, int]]) -> Candidate | None:
        """Send the registration to a worker (if not sent yet and one is free) and stand as
        the overlap last verified, or unverified, until a later update collects the verdict
        (counted as deferred); None when the pool is broken (this server then registers
        inside its updates). One job waits behind those running, and only one that could
        join two maps (no stand-in) takes it, so the growth of accepted overlaps, which
        recurs at every update, cannot hold back a new join."""
        interim = self._interim(h)
        if key not in self._jobs:
            running = sum(1 for future, _, _ in self._jobs.values() if not future.done())
            if running < self.workers + (interim is None):
                A, B = self.segments[h.seg_a], self.segments[h.seg_b]
                job = background.RegistrationJob(
                    T_rough, usable, A.T[: A.n], B.T[: B.n],
                    {i: self._stored_submap(h.seg_a, i) for i, _ in usable},
                    {j: self._stored_submap(h.seg_b, j) for _, j in usable},
                    B.T[h.idx_b, :3, 3].mean(0), self.config)
                try:
                    future = background.submit(job, self.workers)
                except Exception as exc:  # noqa: BLE001 - BrokenProcessPool, or no process could start
                    self._give_up_workers(exc)
                    return None
                self._jobs[key] = (future, h, wanted)
                self._verified_matches[(h.seg_a, h.seg_b, h.direction)] = len(h.idx_a)
        self.deferred += 1
        return interim or Candidate(h, T_rough, None)

    def _give_up_workers(self, exc: Exception) -> None:
        if not self.workers:
            return  # said already
        log.error("registration worker failed (%s: %s); registering inside the updates from now on",
                  type(exc).__name__, exc)
        background.discard_broken(self.workers)
        self.workers = 0

    def _collect(self, key: str) -> dict | None:
        """A worker's verdict into the store, as the update would have stored its own (None
        when the worker failed: this server then registers inside its updates)."""
        future, h, wanted = self._jobs.pop(key)
        try:
            out: background.JobResult = future.result()
        except Exception as exc:  # noqa: BLE001 - a dead worker must not take the server with it
            self._give_up_workers(exc)
            return None
        for ia, ib, T_init, reseeded, T, fitness, rmse in out.pair_icps:
            self.store.put_registration(_pair_key(h.seg_a, ia, h.seg_b, ib, T_init, reseeded),
                                        _pair_hit(T, fitness, rmse))
        verification = Verification.of(out.result)
        self._store_verdict(key, verification, wanted, " (worker)")
        return verification.to_dict()

    def _verdict(self, h: OverlapHypothesis, T_rough: np.ndarray, verification: Verification) -> Candidate:
        if verification.accepted:  # this overlap's stand-in once it grows (stored: a restart keeps it)
            key = _accepted_key(h)
            latest = {"hypothesis": h.to_record(), "verification": verification.to_dict()}
            if self.store.get_registration(key) != latest:
                self.store.put_registration(key, latest)
        return Candidate(h, T_rough, verification)

    def _interim(self, h: OverlapHypothesis) -> Candidate | None:
        """While a grown overlap's new sub-maps are on their way, the same overlap as it was
        last verified stands in for it (the pair's latest accepted hypothesis in the same
        direction, over a stretch the grown one covers, with its own matches and
        verification): its cluster does not fall apart and rejoin at every growth step,
        which made the robots' corrections jump between map frames. Its factors are its
        own, so once the grown overlap is verified its factors replace them (the cluster's
        graph is rebuilt), and the settled result is that of a one-shot merge."""
        before = self.store.get_registration(_accepted_key(h))
        if before is None:
            return None
        old = OverlapHypothesis.from_record(before["hypothesis"])
        if not (_spans_overlap(old.idx_a, h.idx_a) and _spans_overlap(old.idx_b, h.idx_b)):
            return None  # another stretch of the pair
        v = Verification.from_dict(before["verification"])
        return Candidate(old, self.rough(old), Verification(
            v.T_a_b, v.fitness, v.rmse_m, True,
            f"interim: as verified over {len(old.idx_a)} matches; the grown overlap's "
            f"{len(h.idx_a)} wait for sub-maps"))

    def _stored_submap(self, seg: str, idx: int) -> np.ndarray:
        points = self.store.get_geometry(seg, idx)
        if points is None:  # verify() registers only pairs with stored geometry
            raise InputError(f"{seg}#{idx}: sub-map geometry not in the store")
        return points

    def _register_pair(self, seg_a: str, ia: int, seg_b: str, ib: int,
                       T_init: np.ndarray, reseeded: bool = False) -> tuple[np.ndarray, float, float]:
        """ICP of two keyframes' sub-maps, cached per keyframe pair, try and start (in the
        store only: registrations grow with the overlaps, which grow with the square of the
        passes). The start is in the key because ICP's answer depends on it (within its
        convergence): a live server first registers a pair for a smaller overlap, from that
        overlap's rough fit, and its settled result must still be the one-shot merge's."""
        key = _pair_key(seg_a, ia, seg_b, ib, T_init, reseeded)
        hit = self.store.get_registration(key)
        if hit is None:
            source, target = self._stored_submap(seg_b, ib), self._stored_submap(seg_a, ia)
            hit = _pair_hit(*icp_point_to_plane(source, target, T_init, self.config))
            self.store.put_registration(key, hit)
        rmse = float("inf") if hit["rmse_m"] is None else float(hit["rmse_m"])
        return np.asarray(hit["T"]), float(hit["fitness"]), rmse


def _wanted(h: OverlapHypothesis, pairs: list[tuple[int, int]]) -> list[tuple[str, int]]:
    """The sub-maps that registering ``h`` over its verify ``pairs`` reads."""
    return [(h.seg_a, i) for i, _ in pairs] + [(h.seg_b, j) for _, j in pairs]


def _pair_key(seg_a: str, ia: int, seg_b: str, ib: int, T_init: np.ndarray, reseeded: bool) -> str:
    """The store key of one pair ICP: the two keyframes, the try and the start."""
    start = hashlib.blake2b(np.ascontiguousarray(T_init, dtype=np.float64).tobytes(), digest_size=8)
    return f"pair|{seg_a}|{ia}|{seg_b}|{ib}" + ("|reseeded" if reseeded else "") + f"|{start.hexdigest()}"


def _pair_hit(T: np.ndarray, fitness: float, rmse: float) -> dict:
    """A pair ICP's answer as the store holds it (rmse None when not finite)."""
    return {"T": T.tolist(), "fitness": fitness, "rmse_m": rmse if np.isfinite(rmse) else None}


def _matches_digest(h: OverlapHypothesis) -> bytes:
    """16-byte digest of a hypothesis's matched keyframe indices."""
    digest = hashlib.blake2b(h.idx_a.tobytes(), digest_size=16)
    digest.update(h.idx_b.tobytes())
    return digest.digest()


def _accepted_key(h: OverlapHypothesis) -> str:
    return f"accepted|{h.seg_a}|{h.seg_b}|{h.direction}"


def _spans_overlap(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether two sets of keyframe indices of one segment cover overlapping stretches."""
    return bool(len(a) and len(b) and min(a.max(), b.max()) >= max(a.min(), b.min()))


def verify_heaviest(hyps: list[OverlapHypothesis], weights: list[float],
                    verify: Callable[[OverlapHypothesis], Candidate], settled: Callable[[OverlapHypothesis], bool],
                    cap: int) -> tuple[list[Candidate], list[int]]:
    """The candidates of the hypotheses a per-segment cap lets through (in the order given),
    verified heaviest first, and the indices of the hypotheses to forget.

    weights: each hypothesis's overlap weight; settled: whether its pair is settled (no
    segment of it grew); cap: max_verified_overlaps_per_segment (0: verify all). A
    hypothesis is left out when its two segments both hold ``cap`` heavier accepted ones
    and, unless its pair already holds one of those, both are joined to ``cap`` other
    segments by them: a segment's first overlap with a new segment is evidence of another
    drift (and, between clusters, a join) that more overlaps with its partners so far are
    not, and where one street is driven again and again (a pair holding several
    overlaps, one per pass of a loop) counting overlaps alone would stop at a few
    partners. Each segment still verifies at most about twice ``cap`` overlaps of its own
    choosing. A hypothesis left out is forgotten when its pair is settled and the same
    holds of the settled pairs' accepted ones, which only more keyframes of those
    segments could change, and those match the pair afresh.
    """
    out: list[Candidate | None] = [None] * len(hyps)
    held: dict[str, int] = {}  # accepted overlaps per segment so far, heaviest first
    partners: dict[str, set[str]] = {}  # the segments they join each one to
    held_settled: dict[str, int] = {}  # the same, of settled pairs only
    partners_settled: dict[str, set[str]] = {}

    def full(h: OverlapHypothesis, n: dict[str, int], joined: dict[str, set[str]]) -> bool:
        if n.get(h.seg_a, 0) < cap or n.get(h.seg_b, 0) < cap:
            return False
        mine_a, mine_b = joined.get(h.seg_a, set()), joined.get(h.seg_b, set())
        return h.seg_b in mine_a or (len(mine_a) >= cap and len(mine_b) >= cap)

    forget: list[int] = []
    for k in sorted(range(len(hyps)), key=lambda k: (-weights[k], k)):
        h = hyps[k]
        is_settled = settled(h)
        if cap and full(h, held, partners):
            if is_settled and full(h, held_settled, partners_settled):
                forget.append(k)
            continue
        out[k] = candidate = verify(h)
        if candidate.accepted:
            tallies = [(held, partners)] + ([(held_settled, partners_settled)] if is_settled else [])
            for n, joined in tallies:
                for seg, other in ((h.seg_a, h.seg_b), (h.seg_b, h.seg_a)):
                    n[seg] = n.get(seg, 0) + 1
                    joined.setdefault(seg, set()).add(other)
    return [c for c in out if c is not None], forget
