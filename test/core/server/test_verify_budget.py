"""The registration budget of an update (MergeServer.update(verify_budget_s)): a live
server's update registers sub-maps only until its budget is spent, defers the rest to the
next update, and once nothing is deferred its result is the one-shot merge's."""

from __future__ import annotations

import dataclasses
import multiprocessing
import time

import numpy as np
import pytest

from automerge_core.server.loop import serve
from automerge_core.server.merge_server import MergeServer, ServerConfig
from automerge_core.testing.server_synth import interleaved_stream, scenario

# The same closures and T_map_odom: a keyframe pair's ICP is cached by its start too (a live
# server first registers it for a smaller overlap; from that overlap's rough fit ICP stops
# micrometres to millimetres from where the one-shot's start takes it).
POSE_ATOL_M = 1e-6


def _summary(r) -> dict:
    return {"clusters": r.clusters,
            "closures": sorted((c.seg_a, c.idx_a, c.seg_b, c.idx_b) for c in r.closures if c.accepted),
            "overlaps": sorted((o.seg_a, o.seg_b, o.direction, o.num_matches, o.status) for o in r.overlaps)}


def test_a_spent_budget_defers_registrations_and_the_settled_result_is_the_one_shot_merge() -> None:
    segs = scenario()
    submaps = {(kf.segment_id, kf.index): kf.submap for s in segs.values() for kf in s.keyframes}
    stream = interleaved_stream(segs, seed=3)

    one_shot = MergeServer(ServerConfig())
    reference = serve(one_shot, stream, lambda s, i: submaps[(s, i)])
    assert reference.verifications_deferred == 0 and len(reference.clusters) == 2  # A, B, C merged; D alone

    inside = ServerConfig(registration_workers=0)  # registrations inside the updates
    live = MergeServer(inside)
    for kf in stream:
        live.add_keyframe(kf)
    tested = live.update(1e-9)  # one distinctiveness test, the others deferred
    assert tested.verifications_deferred >= 2 and tested.timings_s["icp"] == 0.0
    first = live.update()  # no limit: every test, but no geometry yet: every sub-map asked for
    assert first.verifications_deferred == 0 and first.timings_s["icp"] == 0.0 and first.needed_geometry
    for seg, idx in first.needed_geometry:
        live.add_geometry(seg, idx, submaps[(seg, idx)])
    # a budget smaller than any registration: each update registers one hypothesis, defers the rest
    results = [live.update(1e-9)]
    while results[-1].verifications_deferred and len(results) < 100:
        results.append(live.update(1e-9))
    deferred = [r.verifications_deferred for r in results]
    assert deferred[0] >= 2 and deferred[-1] == 0, deferred
    assert deferred == list(range(deferred[0], -1, -1)), deferred  # exactly one registration per update
    assert all(r.timings_s["icp"] > 0 for r in results)  # the one it started, it finished
    assert all(r.timings_s["distinct"] == 0.0 for r in results)  # the tests' verdicts were kept
    assert all(set(r.timings_s) >= {"match", "verify", "distinct", "icp", "consistency", "result", "total"}
               for r in results)
    assert len(results[0].clusters) > len(reference.clusters)  # the corrections went out before all was verified
    settled = results[-1]
    assert _summary(settled) == _summary(reference)
    for seg, T in reference.T_map_odom.items():
        np.testing.assert_allclose(settled.T_map_odom[seg], T, atol=POSE_ATOL_M, err_msg=seg)
    # a live stream (scheduled updates with the budget) ends in the same merge
    again = MergeServer(inside)
    streamed = serve(again, stream, lambda s, i: submaps[(s, i)], update_every=15, verify_budget_s=1e-9)
    assert _summary(streamed) == _summary(reference)
    for server in (one_shot, live, again):
        server.close()


def _settle_in_background(live: MergeServer, submaps: dict, kill_worker: bool = False) -> list:
    """Budgeted updates until nothing is deferred: their results (the registrations run in
    worker processes meanwhile; ``kill_worker``: the pool's workers are killed first)."""
    for seg, idx in live.update(1.0).needed_geometry:  # no geometry yet
        live.add_geometry(seg, idx, submaps[(seg, idx)])
    if kill_worker:
        for child in multiprocessing.active_children():
            child.kill()
    results = [live.update(1.0)]
    deadline = time.monotonic() + 120.0
    while results[-1].verifications_deferred and time.monotonic() < deadline:
        time.sleep(0.05)
        results.append(live.update(1.0))
    return results


def test_registrations_off_the_update_path_end_in_the_one_shot_merge() -> None:
    """With a registration worker, a budgeted update sends its registrations to the worker
    and registers none itself; later updates collect the verdicts, and once nothing is
    deferred the result is the one-shot merge's (the same overlaps, closures and poses). A
    dead worker costs the server nothing: it logs, registers inside its updates from then
    on, and ends in the same merge."""
    segs = scenario()
    submaps = {(kf.segment_id, kf.index): kf.submap for s in segs.values() for kf in s.keyframes}
    stream = interleaved_stream(segs, seed=3)
    reference = serve(MergeServer(ServerConfig(registration_workers=0)), stream, lambda s, i: submaps[(s, i)])
    for kill in (False, True):
        live = MergeServer(ServerConfig(registration_workers=1))
        for kf in stream:
            live.add_keyframe(dataclasses.replace(kf, submap=None))
        results = _settle_in_background(live, submaps, kill_worker=kill)
        first, settled = results[0], results[-1]
        assert settled.verifications_deferred == 0, [r.verifications_deferred for r in results]
        assert live.verifier.workers == (0 if kill else 1)
        if not kill:
            assert first.verifications_deferred >= 2  # all sent to the worker
            assert len(first.clusters) > len(reference.clusters)  # the corrections went out before any verdict
            assert all(r.timings_s["icp"] == 0.0 for r in results)  # not one registration inside an update
        assert _summary(settled) == _summary(reference)
        for seg, T in reference.T_map_odom.items():
            np.testing.assert_allclose(settled.T_map_odom[seg], T, atol=POSE_ATOL_M, err_msg=seg)
        live.close()


def test_a_budget_of_zero_is_no_limit_and_a_negative_one_is_refused() -> None:
    segs = scenario()
    srv = MergeServer(ServerConfig())
    for kf in (kf for s in segs.values() for kf in s.keyframes):
        srv.add_keyframe(dataclasses.replace(kf, submap=None))
    srv.update(0.0)
    for seg, idx in srv.needed_geometry():
        srv.add_geometry(seg, idx, segs[seg].keyframes[idx].submap)
    r = srv.update(0.0)
    assert r.verifications_deferred == 0 and len(r.clusters) == 2
    with pytest.raises(ValueError, match="verify_budget_s"):
        srv.update(-1.0)
    srv.close()


@pytest.mark.parametrize("reverify_growth", [0.0, 0.25])
def test_growing_overlaps_wait_for_growth_between_verifications_and_end_in_the_one_shot_merge(reverify_growth):
    """With a budget (live), an overlap of a segment still growing is verified again only
    once it has reverify_growth more matches; the result after the stream is the one-shot's."""
    segs = scenario()
    submaps = {(kf.segment_id, kf.index): kf.submap for s in segs.values() for kf in s.keyframes}
    stream = interleaved_stream(segs, seed=3)
    reference = serve(MergeServer(ServerConfig()), stream, lambda s, i: submaps[(s, i)])
    results: list = []
    config = ServerConfig(reverify_growth=reverify_growth)
    streamed = serve(MergeServer(config), stream, lambda s, i: submaps[(s, i)], update_every=5,
                     verify_budget_s=100.0, on_result=results.append)
    waiting = [r.verifications_waiting for r in results]
    if reverify_growth:
        assert max(waiting) > 0, waiting
    else:
        assert max(waiting) == 0, waiting
    assert results[-1].verifications_waiting == 0  # the updates after the stream have no budget
    assert _summary(streamed) == _summary(reference)
    for seg, T in reference.T_map_odom.items():
        np.testing.assert_allclose(streamed.T_map_odom[seg], T, atol=POSE_ATOL_M, err_msg=seg)


@pytest.mark.parametrize("workers", [0, 1])
def test_a_live_server_that_updates_while_its_result_needs_it_settles_on_the_one_shot_merge(workers) -> None:
    """The server node's rule, without ROS: budgeted updates only, one more whenever the
    last one deferred work, waited for growth (MergeResult.needs_update) or geometry came
    in. Stopping as soon as nothing is deferred and no geometry is pending (the node's rule
    before) leaves the last growth of the overlaps unverified, a result that is not the
    one-shot merge's; with the rule, the live server's own updates settle on its overlaps
    and closures, and a save (unbudgeted) on its poses. With a registration worker, the
    updates that wait for its verdicts come on top (the node's timer runs them)."""
    segs = scenario()
    submaps = {(kf.segment_id, kf.index): kf.submap for s in segs.values() for kf in s.keyframes}
    stream = interleaved_stream(segs, seed=5)
    reference = serve(MergeServer(ServerConfig()), stream, lambda s, i: submaps[(s, i)])
    live = MergeServer(ServerConfig(registration_workers=workers))

    def answer() -> None:
        for seg, idx in live.needed_geometry():
            live.add_geometry(seg, idx, submaps[(seg, idx)])

    for k, kf in enumerate(stream):
        live.add_keyframe(kf)
        if k % 5 == 4:
            live.update(100.0)
            answer()
    r = live.update(100.0)  # the robots stopped
    while r.verifications_deferred or live.needed_geometry():
        answer()
        time.sleep(0.05 * workers)
        r = live.update(100.0)
    if not workers:  # where the node stopped before
        assert r.verifications_waiting > 0 and _summary(r) != _summary(reference)
    for _ in range(20):
        if not (r.needs_update or live.needed_geometry()):
            break
        answer()
        r = live.update(100.0)
    assert not r.needs_update and not live.needed_geometry()
    assert _summary(r) == _summary(reference)  # the same overlaps and closures, verified
    saved = live.update()  # what /automerge/save_results writes: no budget, the graphs rebuilt
    assert not saved.needed_geometry and _summary(saved) == _summary(reference)
    for seg, T in reference.T_map_odom.items():
        np.testing.assert_allclose(saved.T_map_odom[seg], T, atol=POSE_ATOL_M, err_msg=seg)


def test_a_new_overlap_joins_the_maps_while_it_still_grows() -> None:
    """B drives along A's road, its keyframes arriving one per live update and its sub-maps
    answered after each. The A-B overlap's verify pairs reach its newest keyframes, so
    each update asked for sub-maps that the next update's grown overlap no longer used:
    it was verified only once B had left A's road. The version whose sub-maps were asked
    for is verified once they are here, and joins A and B while the overlap still grows;
    the settled result is still the one-shot merge's."""
    segs = scenario()
    segs = {n: segs[n] for n in "AB"}
    submaps = {(kf.segment_id, kf.index): kf.submap for s in segs.values() for kf in s.keyframes}
    stream = [dataclasses.replace(kf, submap=None) for n in "AB" for kf in segs[n].keyframes]
    reference = serve(MergeServer(ServerConfig()), stream, lambda s, i: submaps[(s, i)])
    final_matches = max(o.num_matches for o in reference.overlaps if o.status == "accepted")
    live = MergeServer(ServerConfig(registration_workers=0))
    joined_at = None  # the matches of the A-B overlap version that first joined the maps
    for kf in stream:
        live.add_keyframe(kf)
        r = live.update(100.0)
        for seg, idx in live.needed_geometry():
            live.add_geometry(seg, idx, submaps[(seg, idx)])
        if joined_at is None and r.clusters == [["A", "B"]]:
            joined_at = max(o.num_matches for o in r.overlaps if o.status != "rejected_registration")
    assert joined_at is not None and joined_at < 0.5 * final_matches, (joined_at, final_matches)
    for _ in range(20):
        if not (r.needs_update or live.needed_geometry()):
            break
        for seg, idx in live.needed_geometry():
            live.add_geometry(seg, idx, submaps[(seg, idx)])
        r = live.update(100.0)
    assert _summary(live.update()) == _summary(reference)


def test_an_overlap_inside_one_map_waits_until_it_stops_growing() -> None:
    """The early version of a new overlap is verified only where it could join two maps.
    A and B are merged before C drives A's road backwards, meeting A's end first and then
    the stretch B shares: once C-A has joined C to the map, the C-B overlap only refines
    it, and is verified when C has left B's road (in the city, verifying the early version
    of every new overlap doubled the backlog of registrations)."""
    segs = scenario()
    segs = {n: segs[n] for n in "ABC"}
    submaps = {(kf.segment_id, kf.index): kf.submap for s in segs.values() for kf in s.keyframes}
    stream = [dataclasses.replace(kf, submap=None) for n in "ABC" for kf in segs[n].keyframes]
    live = MergeServer(ServerConfig(registration_workers=0))

    def answer() -> None:
        for seg, idx in live.needed_geometry():
            live.add_geometry(seg, idx, submaps[(seg, idx)])

    def c_b(r) -> list:
        return [o for o in r.overlaps if {o.seg_a, o.seg_b} == {"B", "C"}]

    n_ab = sum(len(segs[n].keyframes) for n in "AB")
    for kf in stream[:n_ab]:
        live.add_keyframe(kf)
    r = live.update(100.0)
    for _ in range(20):  # A and B merged and settled before C drives
        if not (r.needs_update or live.needed_geometry()):
            break
        answer()
        r = live.update(100.0)
    assert r.clusters == [["A", "B"]]
    joined = False  # C in A and B's map
    early = []  # C-B overlaps accepted while C still drove, with their matches
    for kf in stream[n_ab:]:
        live.add_keyframe(kf)
        r = live.update(100.0)
        answer()
        joined = joined or r.clusters == [["A", "B", "C"]]
        early += [o.num_matches for o in c_b(r) if o.status == "accepted" and o.num_matches > 0]
    assert joined  # C-A joined C while it drove (the early version of a join)
    for _ in range(20):
        if not (r.needs_update or live.needed_geometry()):
            break
        answer()
        r = live.update(100.0)
    final = max(o.num_matches for o in c_b(r) if o.status == "accepted")
    assert all(m == final for m in early), (early, final)
    live.close()
