"""The merge server end to end on synthetic keyframes with known answers."""

from __future__ import annotations

import contextlib
import dataclasses
import random
from pathlib import Path

import numpy as np
import pytest

import automerge_core.server.verify as verify_mod
from automerge_core.eval.report import CLOSURE_COLUMNS
from automerge_core.eval.synthetic import continue_walk, follow_path, make_segment, random_walk
from automerge_core.geometry import make_T
from automerge_core.node_config import load_node_parameters
from automerge_core.server.backend import PoseGraphBackend
from automerge_core.server.graph import ClusterGraphs
from automerge_core.server.merge_server import MergeResult, MergeServer, ServerConfig

from automerge_core.testing.server_synth import placement_error_m, scenario, world

ROOT = Path(__file__).resolve().parents[3]


def _all_keyframes(segs, names=None):
    return [kf for n, s in segs.items() if names is None or n in names for kf in s.keyframes]


def _run(keyframes, update_every=None, config=None, store_path=None) -> MergeResult:
    srv = MergeServer(config or ServerConfig(), store_path=store_path)
    for k, kf in enumerate(keyframes):
        srv.add_keyframe(kf)
        if update_every and k % update_every == update_every - 1:
            srv.update()
    return srv.update()


def _server_with(keyframes, config=None) -> MergeServer:
    """A server holding ``keyframes``, not updated yet."""
    srv = MergeServer(config or ServerConfig())
    for kf in keyframes:
        srv.add_keyframe(kf)
    return srv


def _status(r: MergeResult) -> dict[tuple[str, str], str]:
    """Each overlap's verdict by its segment pair."""
    return {(o.seg_a, o.seg_b): o.status for o in r.overlaps}


@pytest.fixture(scope="module")
def offline():
    segs = scenario()
    return segs, _run(_all_keyframes(segs))


def test_offline_merge_finds_both_directions_and_places_segments(offline):
    segs, r = offline
    assert r.clusters == [["A", "B", "C"], ["D"]]
    assert r.cluster_of == {"A": 0, "B": 0, "C": 0, "D": 1}
    for s in "ABC":
        assert placement_error_m(segs, "A", s, r.T_map_odom[s]) < 0.5
    np.testing.assert_array_equal(r.T_map_odom["D"], np.eye(4))
    directions = {(o.seg_a, o.seg_b): o.direction for o in r.overlaps if o.accepted}
    assert directions == {("A", "B"): "same", ("A", "C"): "reverse", ("B", "C"): "reverse"}
    assert set(r.weights) == {("A", "B"), ("A", "C"), ("B", "C")} and min(r.weights.values()) > 0
    assert r.poses["B"].shape == (len(segs["B"].keyframes), 4, 4)
    assert r.stats["closures_accepted"] == sum(c.accepted for c in r.closures) > 50
    row = r.closures[0].to_dict()
    assert set(CLOSURE_COLUMNS) <= set(row)
    assert row["stamp_a_s"] == pytest.approx(r.stamps_ns[row["segment_a"]][row["keyframe_a"]] * 1e-9)


def test_straight_road_reverse_overlap():
    rng = np.random.default_rng(11)
    pA = random_walk(rng, 40, start_xy=(-200, 100), heading_rad=-0.4, turn_std_rad=0.0)
    pB = continue_walk(rng, follow_path(pA, 5, 38, reverse=True, lateral_m=3.5, phase_m=2.0), 10,
                       turn_std_rad=0.1)
    segs = {"A": make_segment(world(), "A", pA, rng), "B": make_segment(world(), "B", pB, rng)}
    r = _run(_all_keyframes(segs))
    assert r.clusters == [["A", "B"]]
    assert placement_error_m(segs, "A", "B", r.T_map_odom["B"]) < 1.0


def test_lookalike_block_is_rejected_by_geometry():
    segs = dict(scenario())
    rng = np.random.default_rng(3)
    pE = random_walk(rng, 40, start_xy=(150, -150), heading_rad=-1.0)
    E = make_segment(world(), "E", pE, rng)
    for k in range(5, 30):  # E's descriptors at 5..29 copied from A's 10..34: a look-alike street
        E.keyframes[k] = dataclasses.replace(E.keyframes[k], descriptor=segs["A"].keyframes[k + 5].descriptor)
    segs["E"] = E
    r = _run(_all_keyframes(segs))
    assert r.clusters == [["A", "B", "C"], ["D"], ["E"]]
    lookalike = [o for o in r.overlaps if "E" in (o.seg_a, o.seg_b)]
    assert lookalike and all(o.status == "rejected_registration" for o in lookalike)


def test_geometry_is_requested_only_for_verified_keyframes():
    segs = scenario()
    kfs = [dataclasses.replace(kf, submap=None) for kf in _all_keyframes(segs)]
    srv = _server_with(kfs)
    r = srv.update()
    assert r.clusters == [["A"], ["B"], ["C"], ["D"]]
    needed = srv.needed_geometry()
    assert needed == r.needed_geometry and 0 < len(needed) <= 3 * 2 * 3
    assert {o.status for o in r.overlaps} == {"pending_geometry"}
    for seg, idx in needed:
        assert srv.add_geometry(seg, idx, segs[seg].keyframes[idx].submap)
    r = srv.update()
    assert r.clusters == [["A", "B", "C"], ["D"]] and srv.needed_geometry() == []


def _streaming_order(segs, seed: int) -> list:
    """Agents interleaved at random, with local reordering (out-of-order keyframes)."""
    rng = random.Random(seed)
    queues = {n: list(s.keyframes) for n, s in segs.items()}
    out = []
    while any(queues.values()):
        n = rng.choice(sorted(k for k, q in queues.items() if q))
        out.append(queues[n].pop(0))
    for _ in range(len(out) // 4):  # swap neighbours: out-of-order arrivals
        i = rng.randrange(len(out) - 3)
        j = i + rng.randrange(1, 4)
        out[i], out[j] = out[j], out[i]
    return out


def test_twenty_streaming_orders_give_the_same_clusters(offline):
    segs, ref = offline
    for seed in range(20):
        order = _streaming_order(segs, seed)
        r = _run(order, update_every=random.Random(seed).choice([30, 50, 80]))
        assert r.clusters == ref.clusters, seed
        assert r.stats["accepted"] == len(order)
        for s in "BC":
            assert placement_error_m(segs, "A", s, r.T_map_odom[s]) < 0.5


def test_server_killed_midstream_resumes_to_the_same_result(offline, tmp_path):
    segs, ref = offline
    order = _streaming_order(segs, 99)
    path = tmp_path / "server.sqlite"
    srv = MergeServer(ServerConfig(), store_path=path)
    half = len(order) // 2
    for k, kf in enumerate(order[:half]):
        srv.add_keyframe(kf)
        if k % 30 == 29:
            srv.update()
    del srv  # killed: no close, no final update
    srv = MergeServer(ServerConfig(), store_path=path)
    for kf in order[half:]:
        srv.add_keyframe(kf)
    r = srv.update()
    assert r.clusters == ref.clusters
    assert r.stats["accepted"] == len(order)
    for s in "ABC":
        np.testing.assert_allclose(r.T_map_odom[s][:3, 3], ref.T_map_odom[s][:3, 3], atol=0.2)
    del srv
    again = MergeServer(ServerConfig(), store_path=path).update()  # restart after the end: same answer
    assert again.clusters == ref.clusters


def test_bad_input_is_rejected_and_counted():
    srv = MergeServer(ServerConfig(allowed_agents=["A", "B"]))
    kf = scenario()["A"].keyframes[0]
    assert srv.add_keyframe(kf)
    cases = {
        "conflict": dataclasses.replace(kf, stamp_ns=kf.stamp_ns + 1),
        "model_mismatch": dataclasses.replace(kf, index=1, model="other"),
        "dim_mismatch": dataclasses.replace(kf, index=1, descriptor=np.ones(7, np.float32) / np.sqrt(7)),
        "nan_descriptor": dataclasses.replace(kf, index=1, descriptor=np.full(kf.descriptor.shape, np.nan,
                                                                              np.float32)),
        "bad_segment_id": dataclasses.replace(kf, segment_id="bad id!"),
        "unknown_agent": dataclasses.replace(kf, segment_id="Z"),
        "bad_index": dataclasses.replace(kf, index=-1),
        "bad_pose": dataclasses.replace(kf, index=1, T_odom_keyframe=np.full((4, 4), np.nan)),
        "zero_descriptor": dataclasses.replace(kf, index=1, descriptor=np.zeros_like(kf.descriptor)),
        "malformed": dataclasses.replace(kf, index=1, stamp_ns="yesterday"),
    }
    for reason, bad in cases.items():
        assert srv.add_keyframe(bad) is False, reason
    assert srv.rejected == {reason: 1 for reason in cases}
    assert srv.add_keyframe(kf) is False and srv.stats["duplicates"] == 1  # a re-send: no rejection
    assert srv.rejected == {reason: 1 for reason in cases}
    assert srv.add_keyframe(dataclasses.replace(kf, segment_id="A#1"))  # a sub-segment of agent A
    assert not srv.add_geometry("A", 0, np.array([[np.nan, 0, 0]]))
    r = srv.update()
    assert r.clusters == [["A"], ["A#1"]] and r.stats["rejected_bad_geometry"] == 1


def _patch_verification(monkeypatch, applies, change) -> None:
    """Verifier.verify, with ``change(verification)`` where ``applies(hypothesis)``."""
    real = verify_mod.Verifier.verify

    def patched(self, h):
        c = real(self, h)
        if c.verification is not None and applies(h):
            c = dataclasses.replace(c, verification=change(c.verification))
        return c

    monkeypatch.setattr(verify_mod.Verifier, "verify", patched)


def _corrupt_registration(monkeypatch, pair: tuple[str, str]) -> None:
    """The registration of ``pair``'s overlaps passes with a transform 10 m off."""
    _patch_verification(monkeypatch, lambda h: (h.seg_a, h.seg_b) == pair,
                        lambda v: dataclasses.replace(v, T_a_b=make_T(None, [10.0, 0.0, 0.0]) @ v.T_a_b))


def _spy_on_graphs(monkeypatch, fixed_seen: list | None = None, groups_seen: list | None = None) -> list[list]:
    """The closure factors of every pose-graph solve, in call order (and the fixed
    segments of each into ``fixed_seen``, its rigid groups' segments into ``groups_seen``)."""
    seen: list[list] = []
    real = PoseGraphBackend.solve

    def spy(self, anchor, odom, closures, init, fixed=None, groups=None, init_T_map_group=None, **kw):
        seen.append(list(closures))
        if fixed_seen is not None:
            fixed_seen.append(sorted(fixed or {}))
        if groups_seen is not None:
            groups_seen.append({g: sorted(m) for g, m in (groups or {}).items()})
        return real(self, anchor, odom, closures, init, fixed, groups, init_T_map_group, **kw)

    monkeypatch.setattr(PoseGraphBackend, "solve", spy)
    return seen


def test_a_contradicted_overlap_is_undone(offline, monkeypatch):
    """A wrong transform (10 m off) that passed registration on the weakest of the A-B-C
    overlaps: the cycle exposes it, the overlap is dropped and the placement stays right."""
    segs, ref = offline
    wrong = min(ref.weights, key=ref.weights.get)
    _corrupt_registration(monkeypatch, wrong)
    r = _run(_all_keyframes(segs))
    assert _status(r) == {p: ("contradicted" if p == wrong else "accepted") for p in ref.weights}
    assert r.clusters == [["A", "B", "C"], ["D"]] and wrong not in r.weights
    for s in "BC":
        assert placement_error_m(segs, "A", s, r.T_map_odom[s]) < 0.5


def test_a_live_update_keeps_a_contradicted_overlap_out_of_the_graphs(offline, monkeypatch):
    """The wrong overlap of the test above: once an update has found it contradicted, live
    (budgeted) updates keep it out of every pose graph (on probation, judged by the poses)
    instead of adding and dropping it again, with the same verdicts; an unbudgeted update
    judges it afresh and agrees."""
    segs, ref = offline
    wrong = min(ref.weights, key=ref.weights.get)
    _corrupt_registration(monkeypatch, wrong)
    seen = _spy_on_graphs(monkeypatch)
    srv = _server_with(_all_keyframes(segs))
    first = srv.update()

    def wrong_in(closures) -> bool:
        return any((f.seg_a, f.seg_b) == wrong for f in closures)

    assert _status(first)[wrong] == "contradicted" and any(wrong_in(c) for c in seen)
    for _ in range(2):
        seen.clear()
        r = srv.update(verify_budget_s=60.0)
        assert seen and not any(wrong_in(c) for c in seen)
        assert _status(r) == _status(first) and r.clusters == first.clusters
        for s in "BC":
            assert placement_error_m(segs, "A", s, r.T_map_odom[s]) < 0.5
    seen.clear()
    once = srv.update()
    assert any(wrong_in(c) for c in seen) and _status(once) == _status(first)


def test_a_live_update_keeps_a_held_out_segment_out_of_the_graphs(offline, monkeypatch):
    """With ambiguity_ratio 0.9, the wrong weakest overlap A-B, once contradicted, weighs
    more than 0.9 of A's live one (A-C), so A is held out (all its overlaps dropped). Live
    (budgeted) updates keep A's overlaps out of every pose graph instead of putting A back
    into its cluster and holding it out again, which rebuilt the cluster's graph at every
    update (the city past 17,000 keyframes); an unbudgeted update judges afresh and agrees."""
    segs, _ = offline
    _corrupt_registration(monkeypatch, ("A", "B"))
    seen = _spy_on_graphs(monkeypatch)
    srv = _server_with(_all_keyframes(segs), ServerConfig(ambiguity_ratio=0.9))
    first = srv.update()

    def with_A(closures) -> bool:
        return any("A" in (f.seg_a, f.seg_b) for f in closures)

    assert _status(first) == {("A", "B"): "contradicted", ("A", "C"): "contradicted", ("B", "C"): "accepted"}
    assert first.clusters == [["A"], ["B", "C"], ["D"]] and any(with_A(c) for c in seen)
    rebuilt = srv.backend.rebuilds.copy()
    for _ in range(2):
        seen.clear()
        r = srv.update(verify_budget_s=60.0)
        assert seen and not any(with_A(c) for c in seen)
        assert _status(r) == _status(first) and r.clusters == first.clusters
    assert set(srv.backend.rebuilds - rebuilt) <= {"incremental"}  # nothing rebuilt: every solve a step
    seen.clear()
    once = srv.update()
    assert any(with_A(c) for c in seen) and _status(once) == _status(first) and once.clusters == first.clusters


def _with_a_second_cluster(segs) -> dict:
    """The scenario plus E, which follows D (2 m beside it): clusters A-B-C and D-E."""
    T = segs["D"].T_world_kf
    pD = np.column_stack([T[:, 0, 3], T[:, 1, 3], np.arctan2(T[:, 1, 0], T[:, 0, 0])])
    rng = np.random.default_rng(5)
    pE = continue_walk(rng, follow_path(pD, 3, len(pD), lateral_m=2.0, phase_m=1.5), 8)
    return {**segs, "E": make_segment(world(), "E", pE, rng, stamp0_ns=5 * 10**12)}


@pytest.mark.parametrize("budget_s", [0.0, 60.0])
def test_a_round_takes_the_previous_solution_of_a_cluster_it_left_unchanged(offline, monkeypatch, budget_s):
    """Clusters A-B-C (with the wrong overlap) and D-E: the round after the contradiction
    solves A-B-C again and reuses D-E's solution, and the update's result is bit for bit
    that of solving every cluster every round (ClusterGraphs.rounds left out), in a
    one-shot and in a live (budgeted) update."""
    segs, ref = offline
    wrong = min(ref.weights, key=ref.weights.get)
    _corrupt_registration(monkeypatch, wrong)
    segs = _with_a_second_cluster(segs)

    def merged():
        srv = _server_with(_all_keyframes(segs))
        return [srv.update(), srv.update(verify_budget_s=budget_s)]  # the second: nothing new

    reusing = merged()
    monkeypatch.setattr(ClusterGraphs, "rounds", lambda self: contextlib.nullcontext())
    solving = merged()
    first = reusing[0]
    assert first.clusters == [["A", "B", "C"], ["D", "E"]]
    assert _status(first)[wrong] == "contradicted"
    assert first.graph_solves.get("reused", 0) >= 1 and "reused" not in solving[0].graph_solves
    for r, s in zip(reusing, solving):
        assert r.clusters == s.clusters and r.links == s.links and len(r.overlaps) == len(s.overlaps)
        for a, b in zip(r.overlaps, s.overlaps):
            for f in dataclasses.fields(a):
                assert np.array_equal(getattr(a, f.name), getattr(b, f.name)), f.name
        for seg in segs:
            assert np.array_equal(r.T_map_odom[seg], s.T_map_odom[seg])
            assert np.array_equal(r.poses[seg], s.poses[seg])
        assert sum(r.graph_solves.values()) == sum(s.graph_solves.values())  # as many, some reused
    for s in "BC":
        assert placement_error_m(segs, "A", s, first.T_map_odom[s]) < 0.5
    assert placement_error_m(segs, "D", "E", first.T_map_odom["E"]) < 0.5


def test_a_segment_whose_registrations_disagree_is_held_out(offline, monkeypatch):
    """The same 10 m error on A-B: A's kept placement (A-C) outweighs the rejected one by
    only ~10 %, B's (B-C) by ~50 %. Under an ambiguity ratio between the two, A is held
    out of the cluster (both its overlaps dropped, B-C stays) instead of being placed on
    thin evidence."""
    segs, ref = offline
    wrong = min(ref.weights, key=ref.weights.get)
    assert wrong == ("A", "B")
    _corrupt_registration(monkeypatch, wrong)
    ratio_a = ref.weights[wrong] / ref.weights[("A", "C")]  # rejected / kept weight of A
    ratio_b = ref.weights[wrong] / ref.weights[("B", "C")]  # ... and of B (lower)
    assert ratio_b < ratio_a < 1.0  # the default (1.0) keeps both: the test above
    ratio = 0.5 * (ratio_a + ratio_b)
    r = _run(_all_keyframes(segs), config=ServerConfig(ambiguity_ratio=ratio))
    reason = {(o.seg_a, o.seg_b): o.reason for o in r.overlaps}
    assert reason[("A", "C")].startswith("ambiguous: A")
    assert reason[("A", "B")].startswith("contradicted by its cluster")
    assert reason[("B", "C")] == ""
    assert sorted(r.clusters) == [["A"], ["B", "C"], ["D"]]
    assert placement_error_m(segs, "B", "C", r.T_map_odom["C"]) < 0.5


def test_an_overlap_adds_at_most_max_factors_per_overlap_to_the_graph(offline, monkeypatch):
    """Spread over the overlap, both ends included; the ledger keeps every match."""
    segs, ref = offline
    seen = _spy_on_graphs(monkeypatch)
    cap = 4
    r = _run(_all_keyframes(segs), config=ServerConfig(max_factors_per_overlap=cap))
    factors = seen[-1]
    for o in r.overlaps:
        matches = [(c.idx_a, c.idx_b) for c in r.closures
                   if (c.seg_a, c.seg_b) == (o.seg_a, o.seg_b) and c.accepted]
        used = [(f.idx_a, f.idx_b) for f in factors if (f.seg_a, f.seg_b) == (o.seg_a, o.seg_b)]
        assert len(matches) > cap and len(used) == cap
        assert set(used) <= set(matches) and {min(matches), max(matches)} <= set(used)
    assert r.clusters == ref.clusters
    for s in "BC":
        assert placement_error_m(segs, "A", s, r.T_map_odom[s]) < 0.5


@pytest.mark.parametrize("corrupt", [False, True])
def test_overlaps_left_out_of_the_graph_are_still_checked(offline, monkeypatch, corrupt):
    """One graph overlap per segment: A-B (the weakest, outside the spanning tree) gets no
    factor, stays accepted when it agrees with the graph and is contradicted when it is
    10 m off."""
    segs, ref = offline
    wrong = min(ref.weights, key=ref.weights.get)
    if corrupt:
        _corrupt_registration(monkeypatch, wrong)
    seen = _spy_on_graphs(monkeypatch)
    r = _run(_all_keyframes(segs), config=ServerConfig(max_graph_overlaps_per_segment=1))
    in_graph = {(f.seg_a, f.seg_b) for f in seen[-1]}
    assert in_graph == set(ref.weights) - {wrong}
    assert _status(r)[wrong] == ("contradicted" if corrupt else "accepted")
    assert r.clusters == [["A", "B", "C"], ["D"]]
    for s in "BC":
        assert placement_error_m(segs, "A", s, r.T_map_odom[s]) < 0.5


def test_settled_segments_beyond_max_optimized_segments_are_frozen_and_thaw_when_they_grow(
        offline, monkeypatch, tmp_path):
    """Cluster A-B-C with at most 2 optimized segments: once settled (unchanged over an
    update), the two oldest are frozen and C is solved against them, in the same place;
    a restarted server keeps them frozen; a keyframe more for a frozen segment thaws it."""
    segs, ref = offline
    fixed_seen: list = []
    _spy_on_graphs(monkeypatch, fixed_seen)
    config = ServerConfig(max_optimized_segments=2)
    srv = MergeServer(config, store_path=tmp_path / "server.db")
    held_back = {n: s.keyframes[-1] for n, s in segs.items()}
    for kf in _all_keyframes(segs):
        if kf is not held_back[kf.segment_id]:
            srv.add_keyframe(kf)
    srv.update()
    srv.update()  # now settled: the two with the oldest first keyframes freeze
    assert fixed_seen[-1] == []
    r = srv.update()
    order = sorted("ABC", key=lambda s: segs[s].keyframes[0].stamp_ns)
    assert fixed_seen[-1] == sorted(order[:2])
    assert r.clusters == ref.clusters
    for s in "BC":
        assert placement_error_m(segs, "A", s, r.T_map_odom[s]) < 0.5
    assert r.stats["segments_frozen"] == 2
    frozen = order[0]
    before = r.poses[frozen].copy()
    srv.close()
    srv = MergeServer(config, store_path=tmp_path / "server.db")  # restarted on its store
    r = srv.update()
    assert fixed_seen[-1] == sorted(order[:2])
    np.testing.assert_array_equal(r.poses[frozen], before)  # constants while frozen
    srv.add_keyframe(held_back[frozen])
    r = srv.update()
    assert fixed_seen[-1] == [order[1]] and r.clusters == ref.clusters  # it thawed, alone
    assert len(r.poses[frozen]) == len(segs[frozen].keyframes)
    for s in "BC":
        assert placement_error_m(segs, "A", s, r.T_map_odom[s]) < 0.5


def test_frozen_segments_stay_frozen_as_one_rigid_group_when_the_anchor_changes(
        offline, monkeypatch, tmp_path):
    """B and C merge first and freeze (cluster B, in B's frame); then A (a smaller id, the
    new anchor) joins. B and C are not thawed: they move as one rigid group into A's
    frame, A is placed against them, and from the next update on (a restart too) they
    are fixed segments of cluster A. When A leaves again, B's frame is B's own again,
    B and C still frozen."""
    segs, ref = offline
    fixed_seen: list = []
    groups_seen: list = []
    _spy_on_graphs(monkeypatch, fixed_seen, groups_seen)
    config = ServerConfig(max_optimized_segments=1)
    srv = MergeServer(config, store_path=tmp_path / "server.db")
    for kf in _all_keyframes(segs, "BC"):
        srv.add_keyframe(kf)
    srv.update()
    srv.update()  # settled: both freeze
    r = srv.update()
    assert fixed_seen[-1] == ["B", "C"] and r.clusters == [["B", "C"]]
    rel_before = np.linalg.inv(r.poses["B"][0]) @ r.poses["C"]
    for kf in _all_keyframes(segs, "A"):
        srv.add_keyframe(kf)
    r = srv.update()
    assert r.clusters == [["A", "B", "C"]]
    assert fixed_seen[-1] == [] and groups_seen[-1] == {"B": ["B", "C"]}  # not thawed
    np.testing.assert_allclose(np.linalg.inv(r.poses["B"][0]) @ r.poses["C"], rel_before, atol=1e-9)
    for s in "BC":
        assert placement_error_m(segs, "A", s, r.T_map_odom[s]) < 0.5
    assert r.stats["segments_frozen"] == 2
    poses = {s: r.poses[s].copy() for s in "BC"}
    srv.close()
    srv = MergeServer(config, store_path=tmp_path / "server.db")
    r = srv.update()
    assert fixed_seen[-1] == ["B", "C"] and groups_seen[-1] == {}  # now in A's frame
    for s in "BC":
        np.testing.assert_array_equal(r.poses[s], poses[s])
        assert placement_error_m(segs, "A", s, r.T_map_odom[s]) < 0.5
    # A's overlaps now fail: A leaves, and B's frame (B frozen in A's) is B's own again
    _patch_verification(monkeypatch, lambda h: "A" in (h.seg_a, h.seg_b),
                        lambda v: dataclasses.replace(v, accepted=False, reason="rejected by the test"))
    r = srv.update()
    assert r.clusters == [["A"], ["B", "C"]] and fixed_seen[-1] == ["B", "C"]
    np.testing.assert_allclose(r.T_map_odom["B"], np.eye(4), atol=1e-9)
    np.testing.assert_allclose(np.linalg.inv(r.poses["B"][0]) @ r.poses["C"], rel_before, atol=1e-9)
    srv.close()


def test_a_restarted_server_takes_settled_pairs_hypotheses_from_its_store(offline, tmp_path):
    """Only the pairs of a segment that grew since (or in) the last update are matched
    again after a restart; the result is the uninterrupted one."""
    segs, ref = offline
    held_back = segs["A"].keyframes[-1]
    srv = MergeServer(ServerConfig(), store_path=tmp_path / "server.db")
    for kf in _all_keyframes(segs):
        if kf is not held_back:
            srv.add_keyframe(kf)
    srv.update()
    srv.update()  # settled: the pairs' hypotheses go to the store
    srv.close()
    srv = MergeServer(ServerConfig(), store_path=tmp_path / "server.db")
    r = srv.update()
    assert r.stats["pairs_matching"] == 0
    srv.add_keyframe(held_back)
    srv.close()  # killed before the next update: A's pairs are not settled
    srv = MergeServer(ServerConfig(), store_path=tmp_path / "server.db")
    r = srv.update()
    assert r.stats["pairs_matching"] == 3 and r.clusters == ref.clusters
    assert [(o.seg_a, o.seg_b, o.direction, o.num_matches, o.status) for o in r.overlaps] == \
        [(o.seg_a, o.seg_b, o.direction, o.num_matches, o.status) for o in ref.overlaps]
    srv.update()
    srv.close()
    srv = MergeServer(ServerConfig(), store_path=tmp_path / "server.db")
    r = srv.update()  # A settled at the last update: its pairs were stored then
    assert r.stats["pairs_matching"] == 0
    assert [(o.seg_a, o.seg_b, o.num_matches, o.status) for o in r.overlaps] == \
        [(o.seg_a, o.seg_b, o.num_matches, o.status) for o in ref.overlaps]
    for s in "BC":
        np.testing.assert_allclose(r.T_map_odom[s], ref.T_map_odom[s], atol=1e-3)
    srv.close()


@pytest.mark.parametrize("idle_updates", [1, 3])
def test_settled_pairs_keep_only_their_hypotheses_and_are_matched_afresh_when_they_grow(offline, idle_updates):
    """A pair's matcher outlives its last growth by matcher_idle_updates updates, then only
    its hypotheses stay; the same merge either way."""
    segs, ref = offline
    srv = MergeServer(ServerConfig(matcher_idle_updates=idle_updates))
    held_back = segs["A"].keyframes[-1]
    for kf in _all_keyframes(segs):
        if kf is not held_back:
            srv.add_keyframe(kf)
    assert srv.update().stats["pairs_matching"] == 6  # every pair of A, B, C, D is new
    for _ in range(idle_updates - 1):
        assert srv.update().stats["pairs_matching"] == 6  # nothing grew: matchers kept a while
    assert srv.update().stats["pairs_matching"] == 0  # idle long enough: matchers dropped
    srv.add_keyframe(held_back)
    r = srv.update()
    assert r.stats["pairs_matching"] == 3  # A's pairs, matched afresh
    assert r.clusters == ref.clusters
    assert [(o.seg_a, o.seg_b, o.direction, o.num_matches, o.status) for o in r.overlaps] == \
        [(o.seg_a, o.seg_b, o.direction, o.num_matches, o.status) for o in ref.overlaps]
    for s in "BC":
        np.testing.assert_allclose(r.T_map_odom[s], ref.T_map_odom[s], atol=1e-3)


def test_config_file_mirrors_the_defaults():
    cfg, _ = load_node_parameters(ROOT / "config" / "server.yaml", "automerge_server")  # less the node's own
    assert cfg == ServerConfig()


def test_overlaps_beyond_max_verified_per_segment_are_left_unverified_then_forgotten(offline, monkeypatch):
    """With one verified overlap per segment, the weakest of A-B, A-C, B-C joins two segments
    that each already hold a heavier accepted one: it is left out of the result, counted as
    unverified, and costs no sub-map ICP; the others are verified as without the cap, online
    (updates between the keyframes) as offline. Once nothing grows it is forgotten; a new
    keyframe of one of its segments matches its pair afresh."""
    segs, ref = offline
    weakest = min(ref.weights, key=ref.weights.get)
    icp_pairs: list = []
    real_icp = verify_mod.icp_point_to_plane

    def counting_icp(src, dst, T0, cfg):
        icp_pairs.append(1)
        return real_icp(src, dst, T0, cfg)

    def listed(r):
        return [(o.seg_a, o.seg_b, o.direction, o.status) for o in r.overlaps]

    monkeypatch.setattr(verify_mod, "icp_point_to_plane", counting_icp)
    config = ServerConfig(max_verified_overlaps_per_segment=1, matcher_idle_updates=1)
    srv = MergeServer(config)
    # the last keyframe comes after one update: the weakest's pair still grows, so it is held
    held_back = segs[weakest[1]].keyframes[-1]
    for kf in _all_keyframes(segs):
        if kf is not held_back:
            srv.add_keyframe(kf)
    srv.update()
    srv.add_keyframe(held_back)
    r = srv.update()
    capped_icps = len(icp_pairs)
    assert weakest not in {(o.seg_a, o.seg_b) for o in r.overlaps}
    assert r.stats["overlaps_unverified"] == 1
    assert r.clusters == [["A", "B", "C"], ["D"]]
    assert listed(r) == [x for x in listed(ref) if x[:2] != weakest]
    for o, mine in zip([o for o in ref.overlaps if (o.seg_a, o.seg_b) != weakest], r.overlaps):
        np.testing.assert_allclose(mine.T_a_b, o.T_a_b, atol=1e-9)
    for s in "BC":
        assert placement_error_m(segs, "A", s, r.T_map_odom[s]) < 0.5
    icp_pairs.clear()
    _run(_all_keyframes(segs), config=ServerConfig())
    assert capped_icps < len(icp_pairs)
    online = _run(_all_keyframes(segs), update_every=7, config=config)
    assert listed(online) == listed(r)

    again = srv.update()  # nothing grew: the weakest is forgotten, nothing else changes
    assert again.stats["overlaps_unverified"] == 0 and again.stats["pairs_matching"] == 0
    assert listed(again) == listed(r) and again.clusters == r.clusters
    for s in "ABCD":
        np.testing.assert_allclose(again.T_map_odom[s], r.T_map_odom[s], atol=1e-6)
    srv.add_keyframe(dataclasses.replace(held_back, index=held_back.index + 1,
                                         stamp_ns=held_back.stamp_ns + 10**8))
    grown = srv.update()  # the weakest's pair is matched afresh: unverified again, not lost
    assert grown.stats["overlaps_unverified"] == 1 and weakest not in {(o.seg_a, o.seg_b) for o in grown.overlaps}


def test_a_growing_overlap_stays_merged_while_its_new_sub_maps_are_on_their_way(offline):
    """The grown overlap's new verify pairs need sub-maps the server has not got yet: until
    they come the overlap keeps the verdict it had (interim, never stored), so the cluster
    does not fall apart and rejoin at every growth step; once they come, the result is the
    one-shot merge's."""
    segs, ref = offline
    srv = MergeServer(ServerConfig())
    B_half = len(segs["B"].keyframes) // 2
    first = [kf for n in "AD" for kf in segs[n].keyframes] + segs["B"].keyframes[:B_half]
    for kf in first:
        srv.add_keyframe(dataclasses.replace(kf, submap=None))
    srv.update()

    def answer() -> None:
        for seg, idx in srv.needed_geometry():
            srv.add_geometry(seg, idx, segs[seg].keyframes[idx].submap)

    answer()
    r = srv.update()
    assert ["A", "B"] in r.clusters
    for kf in segs["B"].keyframes[B_half:]:  # B grows; its new sub-maps are not answered yet
        srv.add_keyframe(dataclasses.replace(kf, submap=None))
    r = srv.update()
    assert srv.needed_geometry(), "the grown overlap needs new sub-maps: nothing to test"
    ab = [o for o in r.overlaps if (o.seg_a, o.seg_b) == ("A", "B") and o.accepted]
    assert ab and all(o.reason.startswith("interim") for o in ab), [(o.status, o.reason) for o in r.overlaps]
    assert ["A", "B"] in r.clusters  # still merged
    answer()
    r = srv.update()
    assert all(not o.reason.startswith("interim") for o in r.overlaps)
    for kf in segs["C"].keyframes:
        srv.add_keyframe(dataclasses.replace(kf, submap=None))
    for _ in range(3):
        srv.update()
        answer()
    r = srv.update()
    assert r.clusters == ref.clusters
    for s in "BC":
        np.testing.assert_allclose(r.T_map_odom[s], ref.T_map_odom[s], atol=1e-6)
