"""Adaptive loop closure: sequence matching, zones, RANSAC edge consistency."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from automerge_core.server.lcd import (LcdConfig, OverlapHypothesis, PairMatcher, edge_consistency, kmeans_1d,
                                ransac_edge_consistency, sequence_costs)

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
