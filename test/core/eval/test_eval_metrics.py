"""Metrics against ground truth: ATE, overlap precision/recall, wrong merges."""

from __future__ import annotations

import numpy as np
import pytest

from automerge_core.eval.metrics import (ate_rmse, cluster_ate, overlap_misalignment, overlap_precision_recall,
                                         rigid_align, wrong_merges, wrong_merges_from_poses)
from automerge_core.eval.evaluate import clusters_match
from automerge_core.geometry import make_T, rot_z


def _traj(n=20):
    return np.array([make_T(rot_z(0.1 * i), [5.0 * i, np.sin(i), 0.0]) for i in range(n)])


def test_ate_known_offset_and_alignment():
    gt = _traj()
    est = gt.copy()
    est[:, :3, 3] += [3.0, 4.0, 0.0]
    assert ate_rmse(est, gt) == pytest.approx(5.0)
    assert ate_rmse(est, gt, align=True) == pytest.approx(0.0, abs=1e-9)
    T = make_T(rot_z(0.3), [1, 2, 3])
    moved = T[None] @ gt
    np.testing.assert_allclose(rigid_align(gt[:, :3, 3], moved[:, :3, 3]), T, atol=1e-9)


def test_cluster_ate_in_the_anchor_frame():
    gt_world = {"a": _traj(), "b": _traj()[::-1].copy()}
    T_world_odom = {"a": make_T(rot_z(1.0), [10, 0, 0]), "b": np.eye(4)}
    T_map_world = np.linalg.inv(T_world_odom["a"])
    est = {s: T_map_world[None] @ gt_world[s] for s in gt_world}
    est["b"][:, :3, 3] += [0.0, 2.0, 0.0]
    (res,) = cluster_ate([["a", "b"]], est, gt_world, T_world_odom)
    assert res["keyframes"] == 40
    assert res["ate_rmse_m"] == pytest.approx(np.sqrt(2.0))  # half the keyframes off by 2 m


def test_overlap_precision_recall():
    truth = [{"a": "x", "b": "y", "length_m": 120.0}, {"a": "y", "b": "z", "length_m": 30.0},
             {"a": "u", "b": "v", "length_m": 80.0}]
    r = overlap_precision_recall([("y", "x"), ("y", "z"), ("x", "w")], truth)
    assert r["precision"] == pytest.approx(2 / 3)
    assert r["recall"] == pytest.approx(0.5)  # x-y found, u-v (>= 50 m) missed; y-z is short
    assert r["false_positives"] == [("w", "x")] and r["missed"] == [("u", "v")]


def test_wrong_merge_detects_a_transform_off_by_more_than_3_m():
    T_world_odom = {"a": np.eye(4), "b": make_T(rot_z(0.5), [100, 0, 0]), "c": make_T(None, [0, 50, 0])}
    T_map_odom = {"a": np.eye(4), "b": T_world_odom["b"].copy(),
                  "c": make_T(rot_z(0.05), [0, 50, 0])}  # 0.05 rad about c's origin
    P = {s: np.array([[0.0, 0, 0], [100.0, 0, 0]]) for s in "abc"}
    assert wrong_merges([["a", "b", "c"]], T_map_odom, T_world_odom, positions_odom=P) == [
        {"cluster": 0, "segment": "c", "anchor": "a", "error_m": pytest.approx(5.0, abs=0.01)}]
    assert wrong_merges([["a", "b"]], T_map_odom, T_world_odom) == []


def test_wrong_merge_from_poses_ignores_a_common_rigid_offset():
    gt = {"a": _traj(), "b": _traj()[::-1].copy()}
    T = make_T(rot_z(0.7), [40, -3, 2])  # the whole cluster in another frame: fine
    est = {s: T[None] @ gt[s] for s in gt}
    assert wrong_merges_from_poses([["a", "b"]], est, gt) == []
    est["b"] = make_T(None, [6.0, 0, 0])[None] @ est["b"]  # b misplaced by 6 m
    (bad,) = wrong_merges_from_poses([["a", "b"]], est, gt)
    assert bad["segment"] == "b" and bad["error_m"] == pytest.approx(6.0)


def _poses(xy: np.ndarray) -> np.ndarray:
    return np.array([make_T(None, [x, y, 0.0]) for x, y in xy])


def test_overlap_misalignment_is_local_to_the_shared_road():
    # a: 1 km north, then 1 km east; b drives a's last 100 m (1 m across the road, 2.5 m along)
    steps = 5.0 * np.arange(200)
    gt = {"a": _poses(np.r_[np.c_[0 * steps, steps], np.c_[steps, 0 * steps + 1000.0]]),
          "b": _poses(np.c_[897.5 + steps[:20], 0 * steps[:20] + 1001.0])}
    overlap = [{"a": "a", "b": "b", "length_m": 100.0}]
    T = make_T(rot_z(0.7), [40, -3, 2])  # the cluster in its own map frame: fine
    est = {s: T[None] @ gt[s] for s in gt}
    (rec,) = overlap_misalignment([["a", "b"]], est, gt, overlap)
    assert rec["pairs"] >= 19 and rec["max_m"] < 1e-6
    # a bent by 0.3 deg (pitch drift) away from where b sees it: its fit is 3.8 m off b's
    # over its 2 km (wrong_merges_from_poses with b as the anchor flags it), but the shared
    # road is where both put it
    tilt = np.eye(4)
    c, s_ = np.cos(np.radians(0.3)), np.sin(np.radians(0.3))
    tilt[[0, 0, 2, 2], [0, 2, 0, 2]] = [c, -s_, s_, c]
    est_a = est["a"].copy()
    est_a[-20:] = est["a"][-20:]  # the overlap's keyframes kept where b sees them...
    est_a[:-20] = (est["a"][-20][None] @ tilt[None] @ np.linalg.inv(est["a"][-20])[None]) @ est["a"][:-20]
    tilted = {"a": est_a, "b": est["b"]}  # ...the rest of a bent away from there
    assert [w["segment"] for w in wrong_merges_from_poses([["b", "a"]], tilted, gt)] == ["a"]
    assert overlap_misalignment([["a", "b"]], tilted, gt, overlap)[0]["median_m"] < 0.05
    # b misplaced by 4 m along the road: its keyframes 4 m from a's where they overlap
    est["b"] = make_T(None, [4.0, 0, 0])[None] @ est["b"]
    (rec,) = overlap_misalignment([["a", "b"]], est, gt, overlap)
    assert rec["median_m"] == pytest.approx(4.0, abs=0.05)
    assert overlap_misalignment([["a"], ["b"]], est, gt, overlap) == []  # not merged: nothing to judge


def test_clusters_match_counts_the_pieces_of_a_split_recording():
    expected = [["a", "b", "c"], ["d"]]
    assert clusters_match([["d"], ["c", "a", "b"]], expected)
    assert clusters_match([["a", "b", "c", "c#1"], ["d"]], expected)
    assert not clusters_match([["a", "b", "c"], ["c#1"], ["d"]], expected)  # a piece left out
    assert not clusters_match([["a", "b"], ["c"], ["d"]], expected)
    assert not clusters_match([["a", "b", "c", "d"]], expected)
