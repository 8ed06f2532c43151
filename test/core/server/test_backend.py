"""GTSAM pose graph per cluster: odometry, robust closures, anchor, incremental iSAM2."""

from __future__ import annotations

import numpy as np

from automerge_core.server.backend import (BackendConfig, ClosureFactor, PoseGraphBackend, chain_covariance,
                                           closure_residual_m, closure_residuals_m,
                                           fit_T_map_odom, interpolate_between_variables)
from automerge_core.eval.metrics import ate_rmse
from automerge_core.eval.synthetic import follow_path, make_segment, random_walk
from automerge_core.geometry import inv_T, make_T, rot_z

from automerge_core.testing.server_synth import world


def _two_segments(drift: float):
    rng = np.random.default_rng(5)
    pA = random_walk(rng, 80, start_xy=(0, 0), heading_rad=0.2)
    pB = follow_path(pA, 0, 80, lateral_m=1.0, phase_m=0.0)
    A = make_segment(world(), "A", pA, rng, with_submaps=False, yaw_drift_rad=drift)
    B = make_segment(world(), "B", pB, rng, with_submaps=False, yaw_drift_rad=-drift)
    return A, B


def _closures(A, B, every=5):
    out = []
    n = min(len(A.keyframes), len(B.keyframes))
    for i in range(0, n, every):
        T = inv_T(A.T_world_kf[i]) @ B.T_world_kf[i]  # true relative pose of the matched keyframes
        out.append(ClosureFactor("A", i, "B", i, T))
    return out


def _warm_start(A, B):
    """A rough T_map_odom of B (as the overlaps' spanning tree gives): 2 m and 3 deg off."""
    return make_T(rot_z(0.05), [2.0, -1.0, 0.0]) @ inv_T(A.T_world_odom) @ B.T_world_odom


def _odom(seg, n=None):
    return np.array([k.T_odom_keyframe for k in seg.keyframes[:n]])


def test_closures_remove_drift_and_place_the_other_segment():
    A, B = _two_segments(drift=0.0005)  # 0.1 deg per 10 m: a few times KISS-ICP's drift
    odom = {"A": _odom(A), "B": _odom(B)}
    gt = {s.name: inv_T(A.T_world_odom)[None] @ s.T_world_kf for s in (A, B)}
    sol = PoseGraphBackend().solve("A", odom, _closures(A, B), {"B": _warm_start(A, B)})
    np.testing.assert_allclose(sol.poses["A"][0], odom["A"][0], atol=1e-6)  # the anchor stays put
    # B is placed on A: the relative pose of matched keyframes is the true one
    n = len(odom["B"])
    rel = inv_T(sol.poses["A"][:n]) @ sol.poses["B"]
    rel_true = inv_T(A.T_world_kf[:n]) @ B.T_world_kf
    before = inv_T(odom["A"][:n]) @ odom["B"]
    err = np.linalg.norm(rel[:, :3, 3] - rel_true[:, :3, 3], axis=1)
    err_before = np.linalg.norm(before[:, :3, 3] - rel_true[:, :3, 3], axis=1)
    assert err.max() < 1.0 and np.median(err) < 0.2 and err_before.max() > 5.0
    # and B's own drift is reduced: its optimized shape is closer to the truth
    assert ate_rmse(sol.poses["B"], gt["B"], align=True) < 0.5 * ate_rmse(odom["B"], gt["B"], align=True)
    assert max(sol.residuals_m.values()) < 0.5


def test_a_wrong_closure_is_down_weighted_by_the_robust_kernel():
    A, B = _two_segments(drift=0.0)
    odom = {"A": _odom(A), "B": _odom(B)}
    closures = _closures(A, B)
    # claims that A's keyframe 40 is where B's keyframe 10 is (150 m off)
    bad = ClosureFactor("A", 40, "B", 10, inv_T(A.T_world_kf[10]) @ B.T_world_kf[10])
    init = {"B": _warm_start(A, B)}
    sol = PoseGraphBackend(BackendConfig(robust_kernel="cauchy")).solve("A", odom, closures + [bad], init)
    gt_b = inv_T(A.T_world_odom)[None] @ B.T_world_kf
    assert ate_rmse(sol.poses["B"], gt_b) < 1.0
    assert sol.residuals_m[bad.key()] > 50.0
    good = [sol.residuals_m[c.key()] for c in closures]
    assert np.median(good) < 0.5


def test_incremental_updates_match_a_batch_solve():
    A, B = _two_segments(drift=0.001)
    full = {"A": _odom(A), "B": _odom(B)}
    init = {"B": _warm_start(A, B)}
    inc = PoseGraphBackend()
    inc.solve("A", {"A": _odom(A, 60), "B": _odom(B, 50)},
              [c for c in _closures(A, B) if c.idx_a < 50], init)
    state = inc._states["A"]
    sol_inc = inc.solve("A", full, _closures(A, B), init)
    assert inc._states["A"] is state  # same iSAM2, fed only the new factors
    sol_batch = PoseGraphBackend().solve("A", full, _closures(A, B), init)
    for s in ("A", "B"):
        d = np.linalg.norm(sol_inc.poses[s][:, :3, 3] - sol_batch.poses[s][:, :3, 3], axis=1)
        assert d.max() < 0.02


def test_a_contradicted_closure_leaves_the_graph_incrementally_when_asked():
    """A live update's consistency rounds add an overlap's closures, find them contradicted
    and solve without them: with live the iSAM2 drops their factors (no
    rebuild) and lands where a rebuild without them does; without it, a rebuild."""
    A, B = _two_segments(drift=0.001)
    odom = {"A": _odom(A), "B": _odom(B)}
    init = {"B": _warm_start(A, B)}
    good = _closures(A, B)
    bad = [ClosureFactor("A", 40 + i, "B", 10 + i, inv_T(A.T_world_kf[10 + i]) @ B.T_world_kf[10 + i])
           for i in range(3)]  # a wrong overlap: A's 40.. where B's 10.. are
    rebuilt = PoseGraphBackend().solve("A", odom, good, init)
    for remove, same_state in ((True, True), (False, False)):
        inc = PoseGraphBackend()
        inc.solve("A", odom, good, init)
        with_bad = inc.solve("A", odom, good + bad, init, live_update=remove)
        state = inc._states["A"]
        assert min(with_bad.residuals_m[c.key()] for c in bad) > 10.0  # the graph disagrees with them
        sol = inc.solve("A", odom, good, init, live_update=remove)
        assert (inc._states["A"] is state) == same_state
        assert not {c.key() for c in bad} & inc._states["A"].closures
        for s in ("A", "B"):
            d = np.linalg.norm(sol.poses[s][:, :3, 3] - rebuilt.poses[s][:, :3, 3], axis=1)
            assert d.max() < 0.01, (remove, s, d.max())
        # and the kept closures' factor indices still name them: removing one more works
        sol2 = inc.solve("A", odom, good[1:], init, live_update=remove)
        assert good[0].key() not in sol2.residuals_m and len(inc._states["A"].factor_of) == len(good) - 1
        # the one-shot solve after live steps rebuilds: exactly a fresh backend's result
        state = inc._states["A"]
        final = inc.solve("A", odom, good[1:], init)
        assert (inc._states["A"] is not state) == remove
        fresh = PoseGraphBackend().solve("A", odom, good[1:], init)
        for s in ("A", "B"):
            assert np.array_equal(final.poses[s], fresh.poses[s])


def test_a_segment_that_joins_a_cluster_is_added_to_its_isam2_in_a_live_update():
    """A third pass joins the cluster: a live update adds its variables and closures to the
    kept iSAM2 (no rebuild) and lands where a rebuild of all three does; a one-shot solve
    rebuilds instead, and after the live step the next one-shot solve is a fresh build's."""
    rng = np.random.default_rng(5)
    A, B = _two_segments(drift=0.001)
    pC = follow_path(random_walk(np.random.default_rng(5), 80, start_xy=(0, 0), heading_rad=0.2), 0, 80,
                     lateral_m=-1.0, phase_m=2.0)
    C = make_segment(world(), "C", pC, rng, with_submaps=False, yaw_drift_rad=0.001)
    two = {"A": _odom(A), "B": _odom(B)}
    three = {**two, "C": _odom(C)}
    to_c = [ClosureFactor("A", i, "C", i, inv_T(A.T_world_kf[i]) @ C.T_world_kf[i]) for i in range(0, 80, 5)]
    warm_c = make_T(rot_z(-0.04), [-1.5, 2.0, 0.0]) @ inv_T(A.T_world_odom) @ C.T_world_odom
    init = {"B": _warm_start(A, B), "C": warm_c}
    closures = _closures(A, B) + to_c
    rebuilt = PoseGraphBackend().solve("A", three, closures, init)
    for live, same_state in ((True, True), (False, False)):
        inc = PoseGraphBackend()
        inc.solve("A", two, _closures(A, B), init, live_update=live)
        state = inc._states["A"]
        sol = inc.solve("A", three, closures, init, live_update=live)
        assert (inc._states["A"] is state) == same_state
        assert inc.rebuilds == ({"new cluster": 1, "incremental": 1} if live
                                else {"new cluster": 1, "segments changed": 1})
        for s in ("A", "B", "C"):
            d = np.linalg.norm(sol.poses[s][:, :3, 3] - rebuilt.poses[s][:, :3, 3], axis=1)
            assert d.max() < 0.02, (live, s, d.max())
        # C's new slot names none of the others' variables: it moved C, not them
        assert np.linalg.norm(sol.poses["C"][:, :3, 3] - (warm_c @ three["C"])[:, :3, 3], axis=1).max() > 1.0
        if live:  # the next one-shot solve rebuilds: exactly a fresh backend's result
            final = inc.solve("A", three, closures, init)
            assert inc.rebuilds["one-shot after live steps"] == 1 and inc._states["A"] is not state
            fresh = PoseGraphBackend().solve("A", three, closures, init)
            for s in ("A", "B", "C"):
                assert np.array_equal(final.poses[s], fresh.poses[s])


def test_a_removal_that_would_leave_a_segment_floating_rebuilds():
    A, B = _two_segments(drift=0.0)
    odom = {"A": _odom(A), "B": _odom(B)}
    inc = PoseGraphBackend()
    closures = _closures(A, B)
    inc.solve("A", odom, closures, {"B": _warm_start(A, B)})
    state = inc._states["A"]
    inc.solve("A", odom, [], {"B": _warm_start(A, B)}, live_update=True)  # B tied to nothing
    assert inc._states["A"] is not state


def test_closure_residuals_in_one_pass_are_each_closures_residual():
    A, B = _two_segments(drift=0.002)
    rng = np.random.default_rng(3)
    poses = {"A": _odom(A), "B": make_T(rot_z(0.3), [4.0, -2.0, 1.0])[None] @ _odom(B)}
    closures = [ClosureFactor(a, int(i), b, int(j), make_T(rot_z(rng.normal()), rng.normal(size=3) * 5))
                for a, b in (("A", "B"), ("B", "A"), ("A", "A"))
                for i, j in rng.integers(0, 80, size=(7, 2))]
    one_by_one = [closure_residual_m(poses, c) for c in closures]
    np.testing.assert_allclose(closure_residuals_m(poses, closures), one_by_one, rtol=1e-12, atol=1e-9)
    assert closure_residuals_m(poses, []).shape == (0,)
    w = rng.uniform(0.05, 1.0, size=len(closures))  # the height weighed, one weight per closure
    one_by_one = [closure_residual_m(poses, c, float(wi)) for c, wi in zip(closures, w)]
    np.testing.assert_allclose(closure_residuals_m(poses, closures, w), one_by_one, rtol=1e-12, atol=1e-9)


def test_a_closure_loose_in_height_gives_way_in_height_only():
    """Closures of two overlaps that disagree by 4 m in height, interleaved 10 m apart (what
    one registered transform per overlap carries over a drifting stretch). With
    closure_sigma_z_m at the horizontal sigma the robust kernel keeps one overlap and the
    other's closures miss by 4 m, over the consistency rounds' 3 m: it would be judged
    contradicted. Loose in height, the residuals weigh the height as the closures hold it;
    the horizontal fit is as good either way."""
    A, B = _two_segments(drift=0.0)
    odom = {"A": _odom(A), "B": _odom(B)}
    lift = make_T(None, [0.0, 0.0, 4.0])
    closures = _closures(A, B, every=10) + [ClosureFactor(c.seg_a, c.idx_a + 2, c.seg_b, c.idx_b + 2,
                                                          inv_T(A.T_world_kf[c.idx_a + 2]) @ B.T_world_kf[c.idx_b + 2]
                                                          @ lift) for c in _closures(A, B, every=10)[:-1]]
    init = {"B": _warm_start(A, B)}
    n = len(odom["B"])
    rel_true = inv_T(A.T_world_kf[:n]) @ B.T_world_kf
    worst = {}
    for sigma_z in (0.3, 5.0):
        sol = PoseGraphBackend(BackendConfig(closure_sigma_z_m=sigma_z)).solve("A", odom, closures, init)
        rel = inv_T(sol.poses["A"][:n]) @ sol.poses["B"]
        assert np.median(np.linalg.norm(rel[:, :2, 3] - rel_true[:, :2, 3], axis=1)) < 0.2, sigma_z
        worst[sigma_z] = max(sol.residuals_m.values())
    assert worst[0.3] > 3.0 and worst[5.0] < 0.5, worst


def test_fit_T_map_odom_recovers_a_rigid_offset_on_a_straight_line():
    T_odom = np.array([make_T(None, [5.0 * i, 0, 0]) for i in range(10)])
    T = make_T(rot_z(0.4), [3.0, -7.0, 1.0])
    np.testing.assert_allclose(fit_T_map_odom(T_odom, T[None] @ T_odom), T, atol=1e-9)


def test_a_segment_solved_against_a_fixed_one_lands_where_the_joint_solve_puts_it():
    """Map as a prior: A frozen at its jointly optimized poses, B alone against it."""
    A, B = _two_segments(drift=0.001)
    odom = {"A": _odom(A), "B": _odom(B)}
    closures = _closures(A, B)
    init = {"B": _warm_start(A, B)}
    joint = PoseGraphBackend().solve("A", odom, closures, init)
    be = PoseGraphBackend()
    half = [c for c in closures if c.idx_b < 40]
    be.solve("A", {"B": _odom(B, 40)}, half, init, fixed={"A": joint.poses["A"]})
    state = be._states["A"]
    sol = be.solve("A", {"B": odom["B"]}, closures, init, fixed={"A": joint.poses["A"]})
    assert be._states["A"] is state  # incremental with the same fixed segments
    assert set(sol.T_map_odom) == {"B"}
    np.testing.assert_array_equal(sol.poses["A"], joint.poses["A"])
    d = np.linalg.norm(sol.poses["B"][:, :3, 3] - joint.poses["B"][:, :3, 3], axis=1)
    assert d.max() < 0.05
    # a closure between two fixed segments is only evaluated
    both = PoseGraphBackend().solve("A", {}, closures, init, fixed=joint.poses)
    assert both.residuals_m.keys() == {c.key() for c in closures}
    assert max(both.residuals_m.values()) < 0.5


def test_a_free_segment_that_reaches_no_fixed_one_is_held_not_left_floating():
    A, B = _two_segments(drift=0.0)
    sol = PoseGraphBackend().solve("A", {"B": _odom(B)}, [], {"B": _warm_start(A, B)},
                                   fixed={"A": _odom(A)})
    np.testing.assert_allclose(sol.poses["B"], _warm_start(A, B)[None] @ _odom(B), atol=1e-6)


def test_a_rigid_group_frozen_in_another_frame_is_placed_by_one_pose():
    """B frozen in another cluster's frame (30 m and 40 deg away), A fixed: one T_map_group
    puts B where the joint solve has it, its shape untouched, a wrong closure down-weighted."""
    A, B = _two_segments(drift=0.001)
    odom = {"A": _odom(A), "B": _odom(B)}
    closures = _closures(A, B)
    joint = PoseGraphBackend().solve("A", odom, closures, {"B": _warm_start(A, B)})
    X = make_T(rot_z(0.7), [30.0, -12.0, 0.0])  # T_frame_map: B's poses in the other frame
    P = X[None] @ joint.poses["B"]
    bad = ClosureFactor("A", 40, "B", 10, inv_T(A.T_world_kf[10]) @ B.T_world_kf[10])  # 150 m off
    G0 = make_T(rot_z(0.05), [2.0, -1.0, 0.0]) @ inv_T(X)  # the spanning tree's rough guess
    sol = PoseGraphBackend().solve("A", {}, closures + [bad], {}, fixed={"A": joint.poses["A"]},
                                   groups={"g": {"B": P}}, init_T_map_group={"g": G0})
    np.testing.assert_allclose(sol.T_map_group["g"], inv_T(X), atol=0.02)
    assert np.abs(sol.poses["B"][:, :3, 3] - joint.poses["B"][:, :3, 3]).max() < 0.1
    np.testing.assert_allclose(inv_T(sol.poses["B"][0])[None] @ sol.poses["B"], inv_T(P[0])[None] @ P,
                               atol=1e-9)  # rigid
    assert sol.residuals_m[bad.key()] > 50.0 and set(sol.T_map_odom) == set()


def test_a_free_anchor_places_a_rigid_group_and_a_group_without_closures_is_held():
    A, B = _two_segments(drift=0.001)
    odom = {"A": _odom(A), "B": _odom(B)}
    closures = _closures(A, B)
    joint = PoseGraphBackend().solve("A", odom, closures, {"B": _warm_start(A, B)})
    X = make_T(rot_z(-1.2), [-50.0, 8.0, 0.0])
    groups = {"g": {"A": X[None] @ joint.poses["A"]}}
    sol = PoseGraphBackend().solve("B", {"B": odom["B"]}, closures, {}, groups=groups)  # G from identity
    np.testing.assert_allclose(sol.poses["B"][0], odom["B"][0], atol=1e-6)  # the anchor's prior
    rel = inv_T(sol.poses["A"][:60]) @ sol.poses["B"][:60]
    rel_joint = inv_T(joint.poses["A"][:60]) @ joint.poses["B"][:60]
    assert np.abs(rel[:, :3, 3] - rel_joint[:, :3, 3]).max() < 0.1
    G0 = make_T(rot_z(0.3), [5.0, 0.0, 0.0])
    held = PoseGraphBackend().solve("B", {"B": odom["B"]}, [], {}, groups=groups, init_T_map_group={"g": G0})
    np.testing.assert_allclose(held.T_map_group["g"], G0, atol=1e-6)


def test_a_rigid_group_reached_only_through_another_group_is_placed():
    """B split in two groups in two other frames; only B1 has closures to the fixed A, B2
    one closure to B1 (a group-group factor)."""
    A, B = _two_segments(drift=0.001)
    odom = {"A": _odom(A), "B": _odom(B)}
    closures = _closures(A, B)
    joint = PoseGraphBackend().solve("A", odom, closures, {"B": _warm_start(A, B)})
    PB = joint.poses["B"]
    X, Y = make_T(rot_z(0.7), [30.0, -12.0, 0.0]), make_T(rot_z(-2.0), [-5.0, 60.0, 1.0])
    groups = {"g": {"B1": X[None] @ PB[:40]}, "h": {"B2": Y[None] @ PB[40:]}}
    mine = [ClosureFactor("A", c.idx_a, "B1", c.idx_b, c.T_a_b) for c in closures if c.idx_b < 40]
    mine.append(ClosureFactor("B1", 39, "B2", 0, inv_T(PB[39]) @ PB[40]))
    init = {"g": make_T(rot_z(0.05), [2.0, -1.0, 0.0]) @ inv_T(X), "h": make_T(rot_z(-0.05), [0, 3.0, 0]) @ inv_T(Y)}
    sol = PoseGraphBackend().solve("A", {}, mine, {}, fixed={"A": joint.poses["A"]}, groups=groups,
                                   init_T_map_group=init)
    np.testing.assert_allclose(sol.T_map_group["h"], inv_T(Y), atol=0.02)
    assert np.abs(sol.poses["B2"][:, :3, 3] - PB[40:, :3, 3]).max() < 0.1


def test_the_odometry_between_two_variables_has_the_full_chains_covariance():
    """k steps in one factor: chain_covariance is GTSAM's marginal of the last keyframe of
    a k-step chain whose first is held (to first order: the two agree to 1 %)."""
    import gtsam

    A, _ = _two_segments(drift=0.001)
    T = _odom(A, 9)
    sig = np.array([0.005] * 3 + [0.1] * 3)
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    graph.add(gtsam.PriorFactorPose3(0, gtsam.Pose3(T[0]), gtsam.noiseModel.Isotropic.Sigma(6, 1e-9)))
    for i in range(9):
        values.insert(i, gtsam.Pose3(T[i]))
        if i:
            graph.add(gtsam.BetweenFactorPose3(i - 1, i, gtsam.Pose3(inv_T(T[i - 1]) @ T[i]),
                                               gtsam.noiseModel.Diagonal.Sigmas(sig)))
    marginal = gtsam.Marginals(graph, values).marginalCovariance(8)
    C = chain_covariance(T, 0, 8, sig)
    np.testing.assert_allclose(C, marginal, rtol=0.01, atol=1e-9)
    assert C[5, 5] > 8 * sig[5] ** 2  # more than the steps' own: their rotations' lever arms


def test_keyframes_between_variables_take_the_interpolated_correction():
    T = np.array([make_T(rot_z(0.02 * i), [5.0 * i, 0.3 * i, 0]) for i in range(11)])
    C0, C1 = make_T(rot_z(0.1), [1.0, 2.0, 0.0]), make_T(rot_z(0.14), [1.4, 1.0, 0.2])
    X = np.array([C0 @ T[0], C0 @ T[4], C1 @ T[8]])  # variables at keyframes 0, 4, 8
    P = interpolate_between_variables(T, X, 4)
    np.testing.assert_array_equal(P[::4], X)
    np.testing.assert_allclose(P[:5], C0[None] @ T[:5], atol=1e-12)  # the same correction
    np.testing.assert_allclose(P[6] @ inv_T(T[6]), make_T(rot_z(0.12), [1.2, 1.5, 0.1]), atol=1e-12)
    np.testing.assert_allclose(P[9:], C1[None] @ T[9:], atol=1e-12)  # after the last: its correction


def test_a_variable_every_four_keyframes_solves_as_every_keyframe_does():
    """Closures at keyframes between variables (every 3rd against every 4th), a segment
    grown by counts that are no multiple of 4: the same poses as one variable per keyframe
    to a few cm, with a quarter of the variables; the incremental steps equal the batch."""
    A, B = _two_segments(drift=0.001)
    full = {"A": _odom(A), "B": _odom(B)}
    init = {"B": _warm_start(A, B)}
    closures = _closures(A, B, every=3)
    dense = PoseGraphBackend(BackendConfig(keyframes_per_variable=1)).solve("A", full, closures, init)
    sparse = PoseGraphBackend(BackendConfig(keyframes_per_variable=4))
    for na, nb in ((37, 23), (61, 50), (len(full["A"]), len(full["B"]))):
        sol = sparse.solve("A", {"A": full["A"][:na], "B": full["B"][:nb]},
                           [c for c in closures if c.idx_a < na and c.idx_b < nb], init)
    assert sparse._states["A"].isam.getLinearizationPoint().size() == sum((len(T) + 3) // 4 for T in full.values())
    batch = PoseGraphBackend(BackendConfig(keyframes_per_variable=4)).solve("A", full, closures, init)
    for s in ("A", "B"):
        assert len(sol.poses[s]) == len(full[s])
        d = np.linalg.norm(sol.poses[s][:, :3, 3] - dense.poses[s][:, :3, 3], axis=1)
        assert d.max() < 0.1 and np.median(d) < 0.05, (s, d.max(), np.median(d))
        d = np.linalg.norm(sol.poses[s][:, :3, 3] - batch.poses[s][:, :3, 3], axis=1)
        assert d.max() < 0.02
    assert np.median(list(sol.residuals_m.values())) < 0.05
