"""Adaptive loop closure: sequence matching, zones, RANSAC edge consistency."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from automerge_core.server.lcd import (LcdConfig, OverlapHypothesis, PairMatcher, argmin_rows, edge_consistency,
                                kmeans_1d, pairwise_distances, ransac_edge_consistency, rigid_consensus,
                                sequence_costs)

from automerge_core.testing.server_synth import scenario


def _arrays(seg):
    kfs = seg.keyframes
    return (np.array([k.descriptor for k in kfs]), np.array([k.T_odom_keyframe[:3, 3] for k in kfs]),
            np.array([k.distance_m for k in kfs]))


def test_sequence_costs_equal_brute_force():
    rng = np.random.default_rng(0)
    D = rng.random((12, 15))
    L = 5
    S = sequence_costs(D, L)
    for r in range(S.shape[0]):
        for c in range(S.shape[1]):
            assert S[r, c] == pytest.approx(np.mean([D[r + k, c + k] for k in range(L)]))


def test_incremental_growth_equals_one_shot():
    segs = scenario()
    A, _, _ = _arrays(segs["A"])
    B, _, _ = _arrays(segs["C"])
    one = PairMatcher("A", "C", LcdConfig())
    one.grow(A, B)
    inc = PairMatcher("A", "C", LcdConfig(), block_cells=5000)
    for na, nb in [(9, 7), (9, 20), (30, 20), (31, 44), (50, 44)]:
        inc.grow(A[:na], B[:nb])
    for d in ("same", "reverse"):
        np.testing.assert_allclose(inc.state[d].row_val, one.state[d].row_val, rtol=1e-5)
        np.testing.assert_array_equal(inc.state[d].row_arg, one.state[d].row_arg)
        np.testing.assert_array_equal(inc.state[d].col_arg, one.state[d].col_arg)


def test_hypotheses_are_reused_only_while_their_candidates_stay(monkeypatch):
    """A growing pair's hypotheses at every step equal those recomputed from its state
    (zones and RANSAC run again), and a step that leaves a direction's candidates as they
    were does not run them again."""
    segs = scenario()
    A, pa, da = _arrays(segs["A"])
    B, pb, db = _arrays(segs["B"])
    calls: list[PairMatcher] = []
    real = PairMatcher._direction_hypothesis

    def spy(self, direction, *args):
        calls.append(self)
        return real(self, direction, *args)

    monkeypatch.setattr(PairMatcher, "_direction_hypothesis", spy)
    inc = PairMatcher("A", "B", LcdConfig())
    n = len(A)
    steps = list(range(n // 2, n + 1, 3)) + [n, n]
    for k, na in enumerate(steps):
        before = sum(c is inc for c in calls)
        inc.grow(A[:na], B)
        got = inc.hypotheses(pa[:na], pb, da[:na], db)
        cached = inc._last_hypothesis
        inc._last_hypothesis = {}  # the same state, nothing to reuse
        want = inc.hypotheses(pa[:na], pb, da[:na], db)
        inc._last_hypothesis = cached
        assert [h.direction for h in got] == [h.direction for h in want]
        for g, w in zip(got, want):
            for k in ("idx_a", "idx_b", "costs", "zones"):
                np.testing.assert_array_equal(getattr(g, k), getattr(w, k))
            assert (g.length_m, g.feature_distance, g.num_candidates) == (w.length_m, w.feature_distance,
                                                                          w.num_candidates)
        if k == len(steps) - 1:  # nothing new since the step before: both directions reused
            assert sum(c is inc for c in calls) == before + 2  # (the 2: the recomputation's)
    assert sum(c is inc for c in calls) < 2 * 2 * len(steps)  # recomputed 2 a step: some were reused


@pytest.mark.parametrize("other,direction", [("B", "same"), ("C", "reverse")])
def test_overlap_found_in_the_right_direction(other, direction):
    segs = scenario()
    A, pa, da = _arrays(segs["A"])
    B, pb, db = _arrays(segs[other])
    m = PairMatcher("A", other, LcdConfig())
    m.grow(A, B)
    hyps = m.hypotheses(pa, pb, da, db)
    assert [h.direction for h in hyps] == [direction]
    h = hyps[0]
    # ground truth: the matched keyframes are within 10 m of each other in the world
    wa = segs["A"].T_world_kf[h.idx_a, :2, 3]
    wb = segs[other].T_world_kf[h.idx_b, :2, 3]
    assert np.median(np.linalg.norm(wa - wb, axis=1)) < 5.0
    assert np.mean(np.linalg.norm(wa - wb, axis=1) < 10.0) > 0.9
    assert h.length_m > 100.0
    assert (h.idx_a.dtype, h.idx_b.dtype, h.costs.dtype, h.zones.dtype) == (np.int32, np.int32, np.float32, np.int16)
    back = OverlapHypothesis.from_record(json.loads(json.dumps(h.to_record())))  # as the store keeps it
    for k in ("idx_a", "idx_b", "costs", "zones"):
        np.testing.assert_array_equal(getattr(back, k), getattr(h, k), strict=True)  # dtype too
    assert dataclasses.astuple(dataclasses.replace(back, idx_a=0, idx_b=0, costs=0, zones=0)) == \
        dataclasses.astuple(dataclasses.replace(h, idx_a=0, idx_b=0, costs=0, zones=0))


def test_disjoint_segments_and_scattered_lookalikes_give_nothing():
    segs = scenario()
    A, pa, da = _arrays(segs["A"])
    D, pd, dd = _arrays(segs["D"])
    A = A.copy()
    A[[5, 20, 33, 44]] = D[[3, 10, 17, 30]]  # isolated copied places
    m = PairMatcher("A", "D", LcdConfig())
    m.grow(A, D)
    assert m.hypotheses(pa, pd, da, dd) == []


def test_kmeans_1d_known_answer():
    v = np.array([0.1, 0.12, 0.11, 0.5, 0.52, 0.9])
    labels, centres = kmeans_1d(v, 3)
    assert labels.tolist() == [0, 0, 0, 1, 1, 2]
    np.testing.assert_allclose(centres, [0.11, 0.51, 0.9])


def test_kmeans_1d_is_lloyds_algorithm():
    """Against the textbook loop (members' means per centre, an empty one stays) on cost-like
    values: the same labels, the centres to rounding."""
    rng = np.random.default_rng(4)
    for _ in range(20):
        v = np.concatenate([rng.normal(0.02, 0.005, 30), rng.uniform(0.05, 0.4, 200)])
        centres = np.linspace(v.min(), v.max(), 3)
        for _ in range(50):
            labels = np.argmin(np.abs(v[:, None] - centres[None, :]), axis=1)
            new = np.array([v[labels == c].mean() if np.any(labels == c) else centres[c] for c in range(3)])
            if np.allclose(new, centres):
                break
            centres = new
        got_labels, got_centres = kmeans_1d(v, 3)
        assert got_labels.tolist() == labels.tolist()
        np.testing.assert_allclose(got_centres, centres, rtol=1e-12)


def test_pairwise_distances_are_the_norms_bit_for_bit():
    P = np.random.default_rng(5).normal(0, 300, (257, 3))
    assert np.array_equal(pairwise_distances(P), np.linalg.norm(P[:, None, :] - P[None, :, :], axis=-1))


def test_ransac_keeps_the_rigid_set_and_drops_outliers():
    rng = np.random.default_rng(3)
    P = np.column_stack([np.arange(0, 200, 5.0), 10 * np.sin(np.arange(40) / 6), np.zeros(40)])
    yaw = 0.7
    R = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    Q = (P - [50, 20, 0]) @ R.T
    outliers = np.array([3, 11, 25, 31])
    Q[outliers] += rng.uniform(60, 120, size=(4, 3)) * [1, 1, 0]
    cfg = LcdConfig(edge_tolerance_m=2.0)
    C = edge_consistency(P, Q, cfg.edge_beta, cfg.edge_tolerance_m)
    assert C[0, 1] and C.diagonal().all()
    members = ransac_edge_consistency(P, Q, cfg)
    assert set(members.tolist()) == set(range(40)) - set(outliers.tolist())


def _rot(yaw):
    return np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])


def test_rigid_consensus_drops_far_matches_whose_edge_lengths_agree():
    """The city's failure: a short true overlap (20 matches over 95 m) and three matches of
    a look-alike stretch 500 m away whose distances to the true ones agree within the edge
    ratio (they sit 90 degrees around the overlap in b's frame). Edge consistency keeps
    them (and the rough fit through all 23 would be tilted by tens of degrees); the rigid
    consensus keeps exactly the true 20."""
    rng = np.random.default_rng(4)
    P = np.column_stack([np.arange(0, 100, 5.0), rng.normal(0, 0.5, 20), np.zeros(20)])
    P_out = np.array([[50.0, 500.0, 0.0], [60.0, 520.0, 0.0], [40.0, 480.0, 0.0]])
    centre = np.array([50.0, 0.0, 0.0])
    T_yaw, t = _rot(0.7), np.array([300.0, -40.0, 2.0])
    Q = P @ T_yaw.T + t + rng.normal(0, 1.0, (20, 3)) * [1, 1, 0]
    Q_out = ((P_out - centre) @ _rot(np.pi / 2).T + centre) @ T_yaw.T + t
    PP, QQ = np.vstack([P, P_out]), np.vstack([Q, Q_out])
    cfg = LcdConfig()
    assert set(range(20, 23)) <= set(ransac_edge_consistency(PP, QQ, cfg).tolist())
    np.testing.assert_array_equal(rigid_consensus(PP, QQ, cfg), np.arange(20))
    assert len(rigid_consensus(PP, QQ, LcdConfig(rigid_hypotheses=0))) == 23  # step 6 off


def test_rigid_consensus_keeps_a_long_drifting_overlap_whole():
    """A 1.2 km overlap whose b side drifts (0.6 degrees of yaw and 3 m lateral from end
    to end, more than the agent's measured 0.4 degrees and 2.8 m at 1.6 km) and whose
    matches sit a keyframe off along the road or a lane over: no match is dropped."""
    rng = np.random.default_rng(9)
    n = 240
    x = np.arange(n) * 5.0
    P = np.column_stack([x, 30 * np.sin(x / 300), np.zeros(n)])
    bend = np.radians(0.6) * x / x[-1]
    Q = np.column_stack([P[:, 0] * np.cos(bend) - P[:, 1] * np.sin(bend),
                         P[:, 0] * np.sin(bend) + P[:, 1] * np.cos(bend) + 3.0 * x / x[-1], np.zeros(n)])
    Q += rng.uniform(-5, 5, (n, 3)) * [1, 0, 0] + rng.uniform(-3.5, 3.5, (n, 3)) * [0, 1, 0]
    Q = Q @ _rot(-2.0).T + [-800.0, 120.0, 0.0]
    np.testing.assert_array_equal(rigid_consensus(P, Q, LcdConfig()), np.arange(n))


def _unit_rows(rng, n, dim):
    d = rng.normal(size=(n, dim)).astype(np.float32)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def _planted_pair(seed: int, na: int = 330, nb: int = 290, dim: int = 325):
    """Random unit descriptors (the BEV spectrum's default dimension) with planted
    overlaps: B[30:110] re-drives A[40:120] (noisy), B[250:190:-1] drives A[200:260]
    backwards, and exact copies that tie: A[150:160] = A[140:150] = B[120:130] and
    B[140:150] = B[120:130] (equal costs in two rows / two columns). Positions on straight
    5 m lines, so the planted stretches are edge-consistent."""
    rng = np.random.default_rng(seed)
    A, B = _unit_rows(rng, na, dim), _unit_rows(rng, nb, dim)
    noisy = A[40:120] + rng.normal(0, 0.3 / np.sqrt(dim), size=(80, dim)).astype(np.float32)
    B[30:110] = noisy / np.linalg.norm(noisy, axis=1, keepdims=True)
    B[250:190:-1] = A[200:260]
    A[150:160] = A[140:150]
    B[120:130] = A[140:150]
    B[140:150] = B[120:130]
    line = lambda n: np.c_[5.0 * np.arange(n), np.zeros(n), np.zeros(n)]  # noqa: E731
    return A, B, line(na), line(nb), 5.0 * np.arange(na), 5.0 * np.arange(nb)


def _assert_same_matching(opt: PairMatcher, ref: PairMatcher) -> None:
    for d in ("same", "reverse"):
        for k in ("row_val", "row_arg", "col_val", "col_arg"):
            np.testing.assert_array_equal(getattr(opt.state[d], k), getattr(ref.state[d], k), err_msg=f"{d} {k}")
        for got, want in zip(opt.candidates(d), ref.candidates(d)):
            np.testing.assert_array_equal(got, want)
    assert opt.cost_count == ref.cost_count
    assert opt.cost_sum == pytest.approx(ref.cost_sum, rel=1e-12)
    assert opt.cost_sq_sum == pytest.approx(ref.cost_sq_sum, rel=1e-12)


@pytest.mark.parametrize("seed,parallel", [(0, True), (1, True), (0, False)])
@pytest.mark.parametrize("block_cells", [8_000_000, 20_000])
def test_matching_equals_the_straightforward_reference(seed, parallel, block_cells):
    """The optimized sequence matching (one GEMM per block, window sums into reused
    buffers, the directions in two threads or one, the blocked column argmin) gives every
    bit the straightforward code gives: minima, their keyframes (ties included),
    candidates, hypotheses; one-shot and grown, in one block per step or several."""
    from automerge_core.testing.lcd_reference import ReferencePairMatcher

    A, B, pa, pb, da, db = _planted_pair(seed)
    for steps in ([(len(A), len(B))], [(9, 7), (120, 40), (120, 200), (250, 200), (len(A), len(B))]):
        opt = PairMatcher("A", "B", LcdConfig(directions_in_parallel=parallel), block_cells=block_cells)
        ref = ReferencePairMatcher("A", "B", LcdConfig(), block_cells=block_cells)
        for na, nb in steps:
            opt.grow(A[:na], B[:nb])
            ref.grow(A[:na], B[:nb])
            _assert_same_matching(opt, ref)
        got, want = opt.hypotheses(pa, pb, da, db), ref.hypotheses(pa, pb, da, db)
        assert [h.direction for h in want] == ["same", "reverse"]  # the planted overlaps are found
        assert len(got) == len(want)
        for g, w in zip(got, want):
            assert json.dumps(g.to_record()) == json.dumps(w.to_record())


@pytest.mark.parametrize("rows", [1, 5, 63, 64, 127, 128, 130, 200, 1000])
def test_blocked_column_argmin_equals_numpy(rows):
    """argmin_rows is S.argmin(axis=0) with its values, first row on ties (few distinct
    values: ties everywhere), for block-aligned and short last blocks."""
    rng = np.random.default_rng(rows)
    S = rng.integers(0, 6, size=(rows, 37)).astype(np.float32)
    arg, val = argmin_rows(S)
    np.testing.assert_array_equal(arg, S.argmin(axis=0))
    np.testing.assert_array_equal(val, S.min(axis=0))


def test_reverse_windows_equal_flipped_forward_windows():
    rng = np.random.default_rng(3)
    D = rng.random((40, 33)).astype(np.float32)
    np.testing.assert_array_equal(sequence_costs(D, 7, "reverse"), sequence_costs(D[:, ::-1], 7)[:, ::-1])
