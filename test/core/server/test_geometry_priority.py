"""The order in which the server asks for sub-maps (Verifier.needed_geometry): a robot
over its byte budget answers in that order, so what may join two maps must come first."""

from __future__ import annotations

import dataclasses

from automerge_core.server.merge_server import MergeServer, ServerConfig
from automerge_core.testing.server_synth import scenario


def _server_with_a_and_b_merged(segs) -> tuple[MergeServer, int]:
    srv = MergeServer(ServerConfig())
    half = len(segs["B"].keyframes) // 2
    for kf in [kf for n in "AD" for kf in segs[n].keyframes] + segs["B"].keyframes[:half]:
        srv.add_keyframe(dataclasses.replace(kf, submap=None))
    srv.update()
    for seg, idx in srv.needed_geometry():
        srv.add_geometry(seg, idx, segs[seg].keyframes[idx].submap)
    assert ["A", "B"] in srv.update().clusters
    return srv, half


def _grow_b(srv: MergeServer, segs, half: int) -> None:
    for kf in segs["B"].keyframes[half:]:
        srv.add_keyframe(dataclasses.replace(kf, submap=None))


def test_sub_maps_of_new_pairs_are_asked_before_those_of_a_growing_overlap() -> None:
    segs = dict(scenario())
    # B grows: its overlap with A is accepted, its new sub-maps only refine the map
    only_growth, half = _server_with_a_and_b_merged(segs)
    _grow_b(only_growth, segs, half)
    only_growth.update()
    growth_keys = set(only_growth.needed_geometry())
    assert growth_keys, "the grown overlap needs no new sub-maps: nothing to test"
    # the same, and C arrives: its pairs were never accepted, their verification may join C
    srv, _ = _server_with_a_and_b_merged(segs)
    _grow_b(srv, segs, half)
    for kf in segs["C"].keyframes:
        srv.add_keyframe(dataclasses.replace(kf, submap=None))
    srv.update()
    needed = srv.needed_geometry()
    gains = [srv.verifier.needed[k] for k in needed]
    assert gains == sorted(gains, reverse=True)
    # what the new pairs (A|C, B|C) want is worth more than what the growth wants: C's
    # sub-maps outrank the growth's, and a sub-map both want (the pairs sit on a grid of
    # each segment's keyframes, registration.verify_pairs_of) takes the higher worth
    growth_gain = max(only_growth.verifier.needed[k] for k in growth_keys)
    assert all(srv.verifier.needed[k] > growth_gain for k in needed if k[0] == "C"), needed
    assert all(srv.verifier.needed[k] >= only_growth.verifier.needed[k] for k in growth_keys)
    assert set(needed) > growth_keys
    # every sub-map is still asked for: the order changes, not what is verified
    for _ in range(4):
        for seg, idx in srv.needed_geometry():
            srv.add_geometry(seg, idx, segs[seg].keyframes[idx].submap)
        r = srv.update()
    assert r.clusters == [["A", "B", "C"], ["D"]]
