"""Rough rigid fit (incl. straight roads) and sub-map refinement with validation."""

from __future__ import annotations

import numpy as np
import pytest

from automerge_core.eval.synthetic import follow_path, make_segment, random_walk
from automerge_core.geometry import inv_T, make_T, rot_z
from automerge_core.server.registration import (RegistrationConfig, icp_point_to_plane, refine_overlap,
                                         rough_transform, verify_pairs_of)

from automerge_core.testing.server_synth import scenario, true_T_map_odom, world


def _poses(seg, idx):
    return np.array([seg.keyframes[i].T_odom_keyframe for i in idx])


def _icp(submaps, seg_a, seg_b, cfg):
    return lambda i, j, T0, reseeded=False: icp_point_to_plane(submaps[(seg_b, j)], submaps[(seg_a, i)], T0, cfg)


def _pair_transform_error(T, T_true, P):
    e = (P @ T[:3, :3].T + T[:3, 3]) - (P @ T_true[:3, :3].T + T_true[:3, 3])
    return float(np.max(np.linalg.norm(e, axis=1)))


@pytest.mark.parametrize("straight", [False, True])
@pytest.mark.parametrize("reverse", [False, True])
def test_rough_transform_curved_and_straight(straight, reverse):
    rng = np.random.default_rng(7)
    w = world()
    pA = random_walk(rng, 30, start_xy=(0, 0), heading_rad=1.0, turn_std_rad=0.0 if straight else 0.1)
    pB = follow_path(pA, 2, 28, reverse=reverse, lateral_m=0.0, phase_m=0.0)
    A = make_segment(w, "A", pA, rng, with_submaps=False, descriptor_noise=0)
    B = make_segment(w, "B", pB, rng, with_submaps=False, descriptor_noise=0)
    ib = np.arange(len(pB) - 1)
    ia = (27 - ib) if reverse else ib + 2  # pB[k] is pA[27 - k] (reverse) or pA[k + 2]
    T, collinear = rough_transform(_poses(A, ia), _poses(B, ib), "reverse" if reverse else "same",
                                   RegistrationConfig())
    assert collinear == straight
    T_true = inv_T(A.T_world_odom) @ B.T_world_odom
    P = _poses(B, ib)[:, :3, 3]
    assert _pair_transform_error(T, T_true, P) < 0.5


def test_icp_recovers_a_perturbed_pose():
    segs = scenario()
    A, B = segs["A"], segs["B"]
    i, j = 20, 12  # B[12] is near A[20] (B follows A from index 8)
    T_true = inv_T(A.T_world_kf[i]) @ B.T_world_kf[j]
    T_init = make_T(rot_z(0.08), [1.5, -1.0, 0.3]) @ T_true
    T, fit, rmse = icp_point_to_plane(B.keyframes[j].submap, A.keyframes[i].submap, T_init,
                                      RegistrationConfig())
    assert np.linalg.norm(T[:3, 3] - T_true[:3, 3]) < 0.1
    assert fit > 0.8 and rmse < 0.2


def test_refine_accepts_true_overlap_and_rejects_lookalike_geometry():
    segs = scenario()
    A, B, D = segs["A"], segs["B"], segs["D"]
    cfg = RegistrationConfig()
    pa = np.array([k.T_odom_keyframe for k in A.keyframes])
    pb = np.array([k.T_odom_keyframe for k in B.keyframes])
    pd = np.array([k.T_odom_keyframe for k in D.keyframes])
    T_true = true_T_map_odom(segs, "A", "B")
    C = make_T(None, pa[25, :3, 3])  # perturb about the overlap's centre
    T_rough = C @ make_T(rot_z(0.05), [2.0, 1.0, 0.0]) @ inv_T(C) @ T_true
    pairs = [(14, 6), (25, 17), (36, 28)]
    sub = {("A", i): A.keyframes[i].submap for i, _ in pairs} | {("B", j): B.keyframes[j].submap for _, j in pairs}
    res = refine_overlap(T_rough, pairs, pa, pb, _icp(sub, "A", "B", cfg), pb[17, :3, 3], cfg)
    assert res.accepted, res.reason
    assert _pair_transform_error(res.T_a_b, T_true, pb[:, :3, 3]) < 0.5
    # a look-alike: D's places claimed to be A's (descriptors could agree; geometry does not)
    pairs_d = [(14, 6), (25, 17), (36, 28)]
    sub_d = {("A", i): A.keyframes[i].submap for i, _ in pairs_d} | {("D", j): D.keyframes[j].submap
                                                                     for _, j in pairs_d}
    T_fake, _ = rough_transform(pa[[14, 25, 36]], pd[[6, 17, 28]], "same", cfg)
    bad = refine_overlap(T_fake, pairs_d, pa, pd, _icp(sub_d, "A", "D", cfg), pd[17, :3, 3], cfg)
    assert not bad.accepted and bad.reason


@pytest.mark.parametrize("others_converge", [True, False])
def test_failed_pairs_get_a_second_try_from_the_pair_that_registered(others_converge):
    """A rough fit 3 m off along the road: only the middle pair's ICP converges from it. The other
    pairs must then be retried from that pair's transform, and still pass on their own."""
    cfg = RegistrationConfig()
    along = np.arange(12) * 5.0
    pa = np.array([make_T(None, [x, 0.0, 0.0]) for x in along])
    pb = np.array([make_T(rot_z(0.2), [x, 2.0, 0.0]) for x in along])
    T_true = make_T(rot_z(0.3), [10.0, 5.0, 0.0])
    T_rough = make_T(None, [3.0, 0.0, 0.0]) @ T_true
    pairs = [(2, 2), (5, 5), (8, 8)]
    calls = []

    def register(i, j, T0, reseeded):
        calls.append((i, j, reseeded))
        T_pair = inv_T(pa[i]) @ T_true @ pb[j]
        error_m = float(np.linalg.norm((inv_T(T_pair) @ T0)[:3, 3]))
        if (i, j) == (5, 5) or (others_converge and error_m < 0.5):
            return T_pair, 0.5, 0.2  # converged: a good fit
        return T0, 0.05, 0.25  # stuck: few correspondences

    res = refine_overlap(T_rough, pairs, pa, pb, register, pb[5, :3, 3], cfg)
    assert sorted(c for c in calls if c[2]) == [(2, 2, True), (8, 8, True)]  # only the failed ones again
    if others_converge:
        assert res.accepted, res.reason
        assert _pair_transform_error(res.T_a_b, T_true, pb[:, :3, 3]) < 1e-6
    else:
        assert not res.accepted and res.reason == "1/3 sub-map pairs passed validation"


@pytest.mark.parametrize("reverse", [False, True])
def test_verify_pairs_spread_over_the_overlap_and_nest_as_it_grows(reverse):
    """A live overlap re-verified as it grows asks for few new sub-maps: the pairs sit on a
    grid that only coarsens. Spreading them over first / middle / last match, as before,
    asked for new keyframes at every step (199 distinct pairs over this growth)."""
    union, spans = set(), []
    for n in range(3, 200):
        idx_a = np.arange(17, 17 + n)
        idx_b = 500 - idx_a if reverse else idx_a + 50
        pairs = verify_pairs_of(idx_a, idx_b, 3)
        assert len(pairs) == 3 and len(set(pairs)) == 3
        assert all(dict(zip(idx_a.tolist(), idx_b.tolist()))[a] == b for a, b in pairs)  # matched pairs
        a = sorted(p[0] for p in pairs)
        spans.append((a[-1] - a[0]) / (n - 1))
        union |= set(pairs)
    assert len(union) <= 40, len(union)
    assert min(spans) >= 0.65  # still spread over most of the overlap
    # fewer matches than pairs asked for: all of them; one pair per keyframe of A
    assert verify_pairs_of(np.array([4, 5]), np.array([9, 8]), 3) == [(4, 9), (5, 8)]
    assert verify_pairs_of(np.array([6, 6, 7]), np.array([1, 2, 3]), 3) == [(6, 1), (7, 3)]
    assert verify_pairs_of(np.array([], dtype=int), np.array([], dtype=int), 3) == []
