"""Look-alike streets: an overlap is accepted only when its alignment is unique.

The world (automerge_core.testing.lookalike_synth): streets whose 60 m blocks are
near-copies of one template (15 % of its objects dropped per block) up to x = 300 m and
distinct beyond; keyframes carry the world's sub-maps and their BEV spectrum, so the
geometry and the descriptors repeat together.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import pytest

from automerge_core.errors import ConfigError
from automerge_core.server.distinct import DistinctConfig, alignment_profile, distinctiveness
from automerge_core.server.merge_server import MergeServer, ServerConfig
from automerge_core.testing.lookalike_synth import LookalikeStreets, street_segment
from automerge_core.testing.server_synth import placement_error_m


@lru_cache(maxsize=1)
def _segments():
    """A: street 0 from x = 0 to 375 m (300 m periodic, then distinct); B: street 1, 110 m
    away, 0 to 300 m in the same direction (no road shared with A); C: street 0 from 225 to
    500 m, 150 m of A's road (75 m periodic, 75 m distinct), then on where A never went."""
    world = LookalikeStreets(0, dropout=0.15)
    rng = np.random.default_rng(1)
    return {"A": street_segment(world, "A", 0, 0.0, 375.0, rng, stamp0_ns=10**12),
            "B": street_segment(world, "B", 1, 0.0, 300.0, rng, lane_m=2.0, stamp0_ns=2 * 10**12),
            "C": street_segment(world, "C", 0, 225.0, 500.0, rng, lane_m=3.0, stamp0_ns=3 * 10**12)}


def _merge(names: str, enabled: bool = True):
    config = ServerConfig()
    config.distinct.enabled = enabled
    srv = MergeServer(config)
    for n in names:
        for kf in _segments()[n].keyframes:
            srv.add_keyframe(kf)
    return srv.update()


def test_the_parallel_street_pair_merges_wrongly_without_the_test():
    """The scenario is the failure it guards against: registration and sequence matching both
    accept streets that share no road (two blocks off) when nothing asks for uniqueness."""
    r = _merge("AB", enabled=False)
    assert r.clusters == [["A", "B"]]
    assert placement_error_m(_segments(), "A", "B", r.T_map_odom["B"]) > 50.0


def test_a_one_template_street_pair_with_no_shared_road_is_not_merged_and_held_as_ambiguous():
    r = _merge("AB")
    assert r.clusters == [["A"], ["B"]]
    held = [o for o in r.overlaps if (o.seg_a, o.seg_b) == ("A", "B")]
    assert held and all(o.status == "ambiguous" and not o.accepted for o in held)
    assert all("ambiguous alignment" in o.reason for o in held)
    assert r.stats["closures_accepted"] == 0 and r.stats["overlaps_ambiguous"] == len(held)
    closure_rows = [c for c in r.closures if c.seg_b == "B"]
    assert closure_rows and all(c.status == "ambiguous" for c in closure_rows)
    assert not r.needed_geometry  # held before registration: no sub-map requested for it


def test_a_true_overlap_that_continues_into_distinct_streets_is_merged_at_the_right_offset():
    segs = _segments()
    r = _merge("ABC")
    assert r.clusters == [["A", "C"], ["B"]]
    ac = [o for o in r.overlaps if (o.seg_a, o.seg_b, o.direction) == ("A", "C", "same")]
    assert len(ac) == 1 and ac[0].accepted and ac[0].length_m >= 100.0
    assert placement_error_m(segs, "A", "C", r.T_map_odom["C"]) < 1.0  # not one block (60 m) off
    assert all(o.status == "ambiguous" for o in r.overlaps if "B" in (o.seg_a, o.seg_b))


def _periodic(n: int, period: int, phase: int, rng: np.random.Generator, noise: float, base: np.ndarray):
    """Unit descriptors of a street repeating every ``period`` keyframes (base: (period, dim))."""
    d = base[(np.arange(n) + phase) % period] + rng.normal(0, noise, (n, base.shape[1]))
    return (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)


def test_the_rule_on_descriptors_alone_holds_a_periodic_street_and_passes_a_distinct_one():
    rng = np.random.default_rng(4)
    base = rng.normal(size=(20, 64))
    cfg = DistinctConfig()
    A = _periodic(80, 20, 0, rng, 0.3, base)
    B = _periodic(80, 20, 7, rng, 0.3, base)  # another copy of the same street, 7 keyframes off
    ia = np.arange(20, 60)
    res = distinctiveness(A, B, ia, ia - 7, 5.0, 5.0, cfg, ("A", "B"))
    assert res.ambiguous and res.margin < cfg.min_margin
    assert abs(abs(res.alt_shift_m) - 100.0) < 1e-6  # the rival alignment one period (20 x 5 m) on
    assert res.period_a_m == pytest.approx(100.0) and res.period_b_m == pytest.approx(100.0)
    # the same street observed twice where it does not repeat: the alignment is unique
    walk = rng.normal(size=(80, 64))
    A2 = walk + rng.normal(0, 0.3, walk.shape)
    B2 = np.roll(walk, -7, axis=0) + rng.normal(0, 0.3, walk.shape)
    A2, B2 = (x / np.linalg.norm(x, axis=1, keepdims=True) for x in (A2, B2))
    res2 = distinctiveness(A2, B2, ia, ia - 7, 5.0, 5.0, cfg, ("A", "B"))
    assert not res2.ambiguous and res2.margin > 0.8 and res2.reason == ""


def test_alignment_profile_is_the_mean_distance_of_the_shifted_matches():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(30, 8))
    X = (X / np.linalg.norm(X, axis=1, keepdims=True)).astype(np.float32)
    idx = np.arange(10, 20)
    shifts, cost = alignment_profile(X[idx], X, idx, 1.0)
    assert shifts.min() == -10 and shifts.max() == 10  # all 10 matches stay inside
    assert cost[shifts == 0][0] == pytest.approx(0.0, abs=1e-6)
    k = 3
    expected = np.mean([1.0 - X[i] @ X[i + k] for i in idx])
    assert cost[shifts == k][0] == pytest.approx(expected, abs=1e-6)
    shifts_half, _ = alignment_profile(X[idx], X, idx, 0.5)
    assert shifts_half.min() == -15 and shifts_half.max() == 15  # half of them may leave


def _profile_cell_by_cell(rows, other, idx_other, min_shared_fraction):
    """alignment_profile as first written: every cell M[m, idx[m] + k] gathered one by one."""
    K, n = len(rows), len(other)
    M = 1.0 - np.asarray(rows, np.float32) @ np.asarray(other, np.float32).T
    shifts = np.arange(-int(idx_other.max()), n - int(idx_other.min()))
    cols = idx_other[:, None] + shifts[None, :]
    inside = (cols >= 0) & (cols < n)
    vals = np.where(inside, M[np.arange(K)[:, None], np.clip(cols, 0, n - 1)], 0.0)
    count = inside.sum(axis=0)
    keep = count >= max(1, int(np.ceil(min_shared_fraction * K)))
    return shifts[keep], vals.sum(axis=0, dtype=np.float64)[keep] / count[keep]


@pytest.mark.parametrize("n,K,repeats", [(400, 400, True), (400, 60, False), (37, 37, True), (5, 1, False)])
def test_alignment_profile_equals_the_cell_by_cell_sums(n, K, repeats):
    rng = np.random.default_rng(n + K)
    X = np.cumsum(rng.normal(size=(n, 64)), axis=0)  # a street's correlated descriptors
    X = (X / np.linalg.norm(X, axis=1, keepdims=True)).astype(np.float32)
    idx = np.sort(rng.choice(n, K, replace=repeats))  # a keyframe matched twice, or once each
    rows = X[rng.integers(0, n, K)]
    for fraction in (0.5, 1.0):
        shifts, cost = alignment_profile(rows, X, idx, fraction)
        ref_shifts, ref_cost = _profile_cell_by_cell(rows, X, idx, fraction)
        assert np.array_equal(shifts, ref_shifts) and np.array_equal(cost, ref_cost)


@pytest.mark.parametrize("field,value", [("min_margin", 0.0), ("min_margin", 1.0), ("min_shared_fraction", 0.0),
                                         ("exclusion_widths", 0.5)])
def test_bad_distinct_config_fails_naming_the_field(field, value):
    cfg = ServerConfig()
    setattr(cfg.distinct, field, value)
    with pytest.raises(ConfigError, match=field):
        cfg.validate()
