"""The keyframe-level agents' output (automerge_core.sim.keyframes) and bench/city_scale.py's core,
on the tiny preset: what keeps the city-scale bench from rotting."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

from automerge_core.sim.keyframes import OdometryDriftConfig, SegmentKeyframes, drift_poses

ROOT = Path(__file__).resolve().parents[3]


def _bench():
    spec = importlib.util.spec_from_file_location("city_scale", ROOT / "bench" / "city_scale.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules["city_scale"] = mod
    spec.loader.exec_module(mod)
    return mod


def test_drift_grows_with_the_path_and_starts_at_the_truth() -> None:
    n = 200  # a straight 1 km at 5 m spacing
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, 0, 3] = np.arange(n) * 5.0
    errs = []
    for s in range(20):
        E = drift_poses(T, OdometryDriftConfig(), np.random.default_rng(s))
        assert np.linalg.norm(E[0, :3, 3] - T[0, :3, 3]) < 0.5
        errs.append(np.linalg.norm(E[:, :3, 3] - T[:, :3, 3], axis=1))
    e = np.mean(errs, axis=0)
    assert e[-1] > 3 * e[10] > 0  # drifts, more over 1 km than over 50 m
    assert e[-1] < 20.0  # the agent's order of magnitude (a few metres per km), not a broken walk
    still = drift_poses(T, OdometryDriftConfig(0, 0, 0, 100, 0, 0, 0, 0), np.random.default_rng(0))
    assert np.allclose(still, T)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory):
    bench = _bench()
    work = tmp_path_factory.mktemp("city_tiny")
    return bench, work, bench.load_dataset("tiny", 0, work, progress=False)


def test_keyframes_are_the_agents_and_cached(tiny) -> None:
    bench, work, data = tiny
    assert data.names == ["seg_00", "seg_01", "seg_02", "seg_03"] and data.generation_s > 0
    seg = data.segments["seg_00"]
    assert seg.model == "bev_spectrum" and seg.descriptors.shape[1] > 0
    assert np.allclose(np.linalg.norm(seg.descriptors, axis=1), 1.0, atol=1e-4)
    assert abs(np.diff(seg.distance_m).mean() - 5.0) < 0.5  # the agent's spacing
    assert np.all(np.diff(seg.send_s) >= 0) and seg.send_s[-1] <= seg.duration_s + 0.2
    assert 0 < len(seg.wire_submap(3)) <= 8000 and seg.wire_submap(3).dtype == np.float32
    # an unknown start: the odometry frame is not the world's
    assert np.linalg.norm(seg.T_odom_keyframe[0, :3, 3] - seg.T_world_keyframe[0, :3, 3]) > 1.0
    again = bench.load_dataset("tiny", 0, work, progress=False)
    assert again.generation_s == 0.0  # cached
    assert np.array_equal(again.segments["seg_02"].descriptors, data.segments["seg_02"].descriptors)
    path = next((work / "keyframes").glob("*/seg_01.npz"))
    s1 = SegmentKeyframes.load(path)
    assert len(s1) == len(data.segments["seg_01"]) and s1.keyframe(0).submap is None


def test_tiny_merges_into_the_expected_clusters(tiny) -> None:
    bench, _, data = tiny
    res = bench.run_city(data, robots=2, order_seed=3, update_every=40, progress=False)
    assert res["clusters_match"], (res["clusters_found"], res["clusters_expected"])
    assert sorted(map(sorted, res["clusters_found"])) == [["seg_00", "seg_01", "seg_02"], ["seg_03"]]
    assert not res["wrong_merges"] and res["clusters_joining_unrelated"] == 0
    assert res["overlap_misalignment"] and max(r["median_m"] for r in res["overlap_misalignment"]) < 1.0
    assert res["overlaps"]["precision"] == 1.0 and res["overlaps"]["recall"] == 1.0
    assert bench.max_cluster_ate(res) < 1.0
    assert res["keyframes_held"] == data.num_keyframes
    assert res["geometry_messages"] > 0 and all(v > 0 for v in res["robot_kb_per_km"].values())
    table = bench.markdown(res)
    assert "| overlap precision / recall (>= 50 m) | 1.000 / 1.000" in table
    assert "between the found parts of an expected cluster, the server's verdict | none |" in table


def test_the_links_between_the_parts_of_a_split_cluster_carry_the_servers_verdict() -> None:
    bench = _bench()
    res = {"clusters_found": [["a", "b"], ["c"], ["d"]],
           "true_overlaps": [{"a": "a", "b": "b", "length_m": 300.0}, {"a": "b", "b": "c", "length_m": 80.0},
                             {"a": "c", "b": "b", "length_m": 120.0}, {"a": "a", "b": "d", "length_m": 40.0},
                             {"a": "c", "b": "d", "length_m": 60.0}],
           "overlap_records": [{"a": "c", "b": "b", "status": "rejected_registration"},
                               {"a": "b", "b": "c", "status": "accepted"},
                               {"a": "a", "b": "d", "status": "accepted"}]}
    # inside a found cluster and shorter than 50 m: not listed; a pair's longest stretch;
    # "accepted" before the misses' verdicts (a verified link that the clustering cut)
    assert bench.links_between_parts(res) == [
        {"a": "b", "b": "c", "length_m": 120.0, "verdict": "accepted"},
        {"a": "c", "b": "d", "length_m": 60.0, "verdict": "no verdict"}]


def test_a_budgeted_stream_ends_with_the_one_shot_result(tiny) -> None:
    """Live updates with a registration budget (as the server node's) defer verifications;
    the final, unbudgeted updates leave the same overlaps, clusters and merged poses as one
    update after all keyframes (the offline merge)."""
    bench, _, data = tiny
    live = bench.run_city(data, robots=2, order_seed=3, update_every=10, verify_budget_s=1e-4, progress=False)
    once = bench.run_city(data, robots=2, order_seed=3, update_every=0, progress=False)
    assert live["verifications_deferred"] > 0  # the budget did bind
    assert sorted(map(sorted, live["clusters_found"])) == sorted(map(sorted, once["clusters_found"]))
    pairs = lambda r: sorted((o["a"], o["b"]) for o in r["overlap_records"] if o.get("accepted"))  # noqa: E731
    assert pairs(live) == pairs(once) and pairs(once)
    assert live["clusters_ate"] == once["clusters_ate"]
