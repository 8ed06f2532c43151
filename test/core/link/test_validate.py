"""What arrives at the server from the network: each hostile keyframe rejected with its reason."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from automerge_core.geometry import make_T, rot_z
from automerge_core.link.validate import (KeyframeLimits, Neighbour, Rejection, SegmentContext, check_geometry,
                                          check_in_segment, check_keyframe)
from automerge_core.types import Keyframe

DIM = 16
STAMP0 = 1_700_000_000 * 10**9


def _unit(seed: int = 0) -> np.ndarray:
    v = np.random.default_rng(seed).normal(size=DIM).astype(np.float32)
    return v / np.linalg.norm(v)


def _kf(i: int = 3, **changes) -> Keyframe:
    """Keyframe i of a valid segment, with ``changes``."""
    kf = Keyframe("robot1#2", i, STAMP0 + i * 500_000_000, make_T(rot_z(0.3), np.array([5.0 * i, 1, 0])),
                  5.0 * i, _unit(i), "fused@0123abcd", 0.25)
    return dataclasses.replace(kf, **changes)


def _reason(kf: object, **kw) -> str:
    with pytest.raises(Rejection) as info:
        check_keyframe(kf, **kw)
    return info.value.reason


def test_a_valid_keyframe_is_accepted_and_cleaned():
    kf = _kf(3, index=np.int64(3), descriptor=_unit(3).astype(np.float64), submap=np.zeros((5, 3)))
    clean = check_keyframe(kf, allowed_agents=["robot1"], model="fused@0123abcd", dim=DIM)
    assert type(clean.index) is int and type(clean.stamp_ns) is int and clean.index == 3
    assert clean.descriptor.dtype == np.float32 and abs(np.linalg.norm(clean.descriptor) - 1) < 1e-6
    assert clean.T_odom_keyframe.dtype == np.float64 and clean.submap.dtype == np.float32
    # NaN means "no yaw hint"; a stamp of 0 is a clock's start; a quaternion-normalized pose
    assert np.isnan(check_keyframe(_kf(yaw_hint_rad=float("nan"))).yaw_hint_rad)
    assert check_keyframe(_kf(0, stamp_ns=0, distance_m=0.0)).stamp_ns == 0


ZERO_ROTATION = make_T(np.zeros((3, 3)), np.zeros(3))  # what a zero quaternion gives
SHEAR = np.eye(4)
SHEAR[0, 1] = 0.2


@pytest.mark.parametrize("reason, changes", [
    ("bad_segment_id", {"segment_id": "bad id!"}),
    ("bad_segment_id", {"segment_id": ""}),
    ("bad_segment_id", {"segment_id": "a//b"}),
    ("bad_segment_id", {"segment_id": "robot1#0"}),
    ("bad_segment_id", {"segment_id": "r" * 201}),
    ("bad_segment_id", {"segment_id": 42}),
    ("bad_index", {"index": -1}),
    ("bad_index", {"index": 10_000_001}),
    ("bad_index", {"index": 2**31}),
    ("bad_index", {"index": True}),
    ("bad_index", {"index": 3.0}),
    ("malformed", {"stamp_ns": "yesterday"}),
    ("malformed", {"stamp_ns": 1.5e18}),
    ("malformed", {"distance_m": "far"}),
    ("malformed", {"T_odom_keyframe": "identity"}),
    ("malformed", {"descriptor": np.array(["a"] * DIM)}),
    ("malformed", {"yaw_hint_rad": None}),
    ("bad_stamp", {"stamp_ns": -1}),
    ("bad_stamp", {"stamp_ns": -5 * 10**9}),
    ("bad_stamp", {"stamp_ns": 2**63}),
    ("bad_distance", {"distance_m": -0.1}),
    ("bad_distance", {"distance_m": float("nan")}),
    ("bad_distance", {"distance_m": float("inf")}),
    ("bad_distance", {"distance_m": 1.07e10}),
    ("bad_pose", {"T_odom_keyframe": np.full((4, 4), np.nan)}),
    ("bad_pose", {"T_odom_keyframe": np.eye(3)}),
    ("bad_pose", {"T_odom_keyframe": ZERO_ROTATION}),
    ("bad_pose", {"T_odom_keyframe": np.diag([2.0, 2.0, 2.0, 1.0])}),
    ("bad_pose", {"T_odom_keyframe": np.diag([1.0, 1.0, -1.0, 1.0])}),
    ("bad_pose", {"T_odom_keyframe": SHEAR}),
    ("bad_pose", {"T_odom_keyframe": np.diag([1.0, 1.0, 1.0, 2.0])}),
    ("bad_pose", {"T_odom_keyframe": make_T(None, np.array([2e7, 0.0, 0.0]))}),
    ("bad_descriptor", {"descriptor": np.zeros(0, np.float32)}),
    ("bad_descriptor", {"descriptor": np.ones((4, 4), np.float32) / 4}),
    ("oversized_descriptor", {"descriptor": np.full(2 * 2**20, 2.0**-10.5, np.float32)}),  # 8 MB
    ("nan_descriptor", {"descriptor": np.full(DIM, np.nan, np.float32)}),
    ("nan_descriptor", {"descriptor": np.where(np.arange(DIM) == 3, np.inf, _unit()).astype(np.float32)}),
    ("bad_model", {"model": ""}),
    ("bad_model", {"model": "m" * 129}),
    ("bad_model", {"model": "modèle"}),
    ("bad_model", {"model": "fused\n"}),
    ("bad_model", {"model": 5}),
    ("zero_descriptor", {"descriptor": np.zeros(DIM, np.float32)}),
    ("not_unit_descriptor", {"descriptor": 7 * _unit()}),
    ("not_unit_descriptor", {"descriptor": 1.01 * _unit()}),
    ("bad_yaw_hint", {"yaw_hint_rad": float("inf")}),
])
def test_each_hostile_keyframe_is_rejected_with_its_reason(reason, changes):
    assert _reason(_kf(**changes)) == reason


def test_a_keyframe_without_its_fields_is_malformed():
    assert _reason(object()) == "malformed"


def test_what_the_server_fixed_is_checked_too():
    assert _reason(_kf(segment_id="robot2"), allowed_agents=["robot1"]) == "unknown_agent"
    assert check_keyframe(_kf(segment_id="robot1#7"), allowed_agents=["robot1"]).segment_id == "robot1#7"
    assert _reason(_kf(model="other@1"), model="fused@0123abcd") == "model_mismatch"
    assert _reason(_kf(descriptor=np.ones(7, np.float32) / np.sqrt(7)), dim=DIM) == "dim_mismatch"


def test_the_two_descriptors_a_probe_got_stored_are_rejected():
    """A hostile-descriptor probe got 2 of 15 bad keyframes stored in a running server:
    a vector of 7 times unit length, and index 2**31 with a negative stamp and 1.07e10 m."""
    assert _reason(_kf(descriptor=7 * _unit())) == "not_unit_descriptor"
    absurd = _kf(index=2147483648, stamp_ns=-1_000_000_000, distance_m=1.07e10)
    assert _reason(absurd) == "bad_index"
    # each of its three values is enough on its own
    assert _reason(_kf(stamp_ns=-1_000_000_000)) == "bad_stamp"
    assert _reason(_kf(distance_m=1.07e10)) == "bad_distance"


def test_a_server_stores_neither_and_counts_both():
    from automerge_core.server.merge_server import MergeServer, ServerConfig

    srv = MergeServer(ServerConfig())
    assert srv.add_keyframe(_kf(0))
    assert not srv.add_keyframe(_kf(1, descriptor=7 * _unit(1)))
    assert not srv.add_keyframe(_kf(index=2147483648, stamp_ns=-1_000_000_000, distance_m=1.07e10))
    assert srv.rejected == {"not_unit_descriptor": 1, "bad_index": 1}
    assert srv.known_segments() == ["robot1#2"] and srv.num_keyframes("robot1#2") == 1
    assert [kf.index for kf in srv.store.keyframes()] == [0]
    srv.close()


def _held(index: int, stamp_ns: int, distance_m: float) -> Neighbour:
    return Neighbour(index, stamp_ns, distance_m)


def test_against_the_segment_held():
    kf = check_keyframe(_kf(5))
    before = _held(4, kf.stamp_ns - 500_000_000, kf.distance_m - 5.0)
    ok = SegmentContext(None, before, None, 5, 0)
    assert check_in_segment(kf, ok, max_buffered=10) is True
    assert check_in_segment(kf, SegmentContext(kf.stamp_ns, None, None, 6, 0), max_buffered=10) is False
    cases = {
        "conflict": [SegmentContext(kf.stamp_ns + 1, None, None, 6, 0),  # same index, other data
                     SegmentContext(None, _held(4, kf.stamp_ns, 15.0), None, 5, 0),  # not after the one before
                     SegmentContext(None, before, _held(7, kf.stamp_ns - 1, 40.0), 5, 1)],  # nor before the next
        "bad_stamp": [SegmentContext(None, _held(4, kf.stamp_ns - 31 * 86400 * 10**9, 15.0), None, 5, 0),
                      SegmentContext(None, before, _held(6, kf.stamp_ns + 31 * 86400 * 10**9, 30.0), 5, 1)],
        "bad_distance": [SegmentContext(None, _held(4, before.stamp_ns, kf.distance_m + 1.0), None, 5, 0),
                         SegmentContext(None, before, _held(6, kf.stamp_ns + 1, kf.distance_m - 1.0), 5, 1)],
        "buffer_full": [SegmentContext(None, _held(2, before.stamp_ns, 10.0), None, 3, 10)],
    }
    for reason, contexts in cases.items():
        for ctx in contexts:
            with pytest.raises(Rejection) as info:
                check_in_segment(kf, ctx, max_buffered=10)
            assert info.value.reason == reason, ctx
    # a parked robot's next keyframe, a week later, is fine; so is standing still (same distance)
    week = SegmentContext(None, _held(4, kf.stamp_ns - 7 * 86400 * 10**9, kf.distance_m), None, 5, 0)
    assert check_in_segment(kf, week, max_buffered=10)


def test_a_server_rejects_keyframes_that_contradict_their_segment():
    from automerge_core.server.merge_server import MergeServer, ServerConfig

    srv = MergeServer(ServerConfig())
    for i in (0, 1, 4):  # 4: buffered
        assert srv.add_keyframe(_kf(i))
    assert not srv.add_keyframe(_kf(2, distance_m=3.0))  # less than keyframe 1's 5 m
    assert not srv.add_keyframe(_kf(3, stamp_ns=_kf(4).stamp_ns + 1))  # after the buffered 4
    assert not srv.add_keyframe(_kf(2, stamp_ns=_kf(1).stamp_ns + 40 * 86400 * 10**9))
    assert srv.rejected == {"bad_distance": 1, "conflict": 1, "bad_stamp": 1}
    assert srv.add_keyframe(_kf(2)) and srv.add_keyframe(_kf(3))
    assert srv.num_keyframes("robot1#2") == 5
    srv.close()


def test_geometry():
    assert check_geometry(None) is None and check_geometry(np.zeros((0, 3))) is None
    pts = check_geometry([[1.0, 2.0, 3.0]])
    assert pts.dtype == np.float32 and pts.shape == (1, 3)
    for bad in (np.array([[np.nan, 0, 0]]), np.zeros((4, 2)), np.zeros(3), "points", [[1, 2], [3]]):
        with pytest.raises(Rejection) as info:
            check_geometry(bad)
        assert info.value.reason == "bad_geometry", bad
    with pytest.raises(Rejection) as info:
        check_geometry(np.zeros((11, 3)), KeyframeLimits(max_geometry_points=10))
    assert info.value.reason == "oversized_geometry"
