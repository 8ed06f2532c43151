"""The merge server SIGKILLed at random moments and restarted on its store: same final result.

A child process streams the keyframes of the synthetic scenario (server_synth) into
``MergeServer(store_path=...)`` the way the ROS node gets them: descriptors without
sub-maps, ``update()`` every few keyframes, the requested geometry answered after each
update.  The parent SIGKILLs the child at seeded random moments (mid-insert, mid-update,
mid-ICP), restarts it on the same store file — the restarted child re-sends every
keyframe from the start, like the agents' transient-local descriptor history, and the
server rejects the ones it already has as duplicates — and lets the last one finish.
The final result must equal that of an uninterrupted run: clusters, cluster_of and the
accepted closures exactly, T_map_odom and the keyframe poses to a tight tolerance.
"""

from __future__ import annotations

import os
import pickle
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from automerge_core.testing.server_synth import interleaved_stream, scenario

HERE = Path(__file__).resolve().parent
UPDATE_EVERY = 8  # keyframes between two update() calls
PACE_S = 0.004  # the stream's pace: a pause after each new keyframe, so kills spread over the run
# Poses are compared to 1 mm: the verify pairs of an overlap depend on the overlap
# only, so the update history (when updates ran, where the kills fell) leaves only the
# pair ICPs' tolerance in the poses.
POSE_ATOL_M = 1e-3
ROT_ATOL = 1e-4


def _summary(srv, r) -> dict:
    return {
        "clusters": r.clusters,
        "cluster_of": r.cluster_of,
        "T_map_odom": {s: np.asarray(T) for s, T in r.T_map_odom.items()},
        "poses": {s: np.asarray(P) for s, P in r.poses.items()},
        "closures": sorted((c.seg_a, c.idx_a, c.seg_b, c.idx_b, c.direction) for c in r.closures if c.accepted),
        "overlaps": sorted((o.seg_a, o.seg_b, o.direction, o.num_matches, o.status) for o in r.overlaps),
        "keyframes": {s: srv.num_keyframes(s) for s in srv.segments()},
        "stats": dict(r.stats),
    }


def child_main(stream_file: str, submaps_file: str, store_path: str, out_file: str,
               eager: bool = False) -> None:
    """One server life: open the store, (re)feed the whole stream, finish, write the summary.

    eager: update also while the re-sent keyframes are being rejected as duplicates (a
    restarted node's timer does), instead of only where the uninterrupted run did.
    """
    from automerge_core.server.loop import serve
    from automerge_core.server.merge_server import MergeServer, ServerConfig

    stream = pickle.loads(Path(stream_file).read_bytes())
    submaps = pickle.loads(Path(submaps_file).read_bytes())
    srv = MergeServer(ServerConfig(), store_path=store_path)
    print("up", flush=True)

    def report(event: str, k: int, accepted: bool) -> None:
        print(f"{event} {k}", flush=True)
        if event == "kf" and accepted:
            time.sleep(PACE_S)

    r = serve(srv, stream, lambda seg, idx: submaps[(seg, idx)], update_every=UPDATE_EVERY,
              update_after_rejected=eager, on_event=report)
    Path(out_file).write_bytes(pickle.dumps(_summary(srv, r)))
    print("done", flush=True)


def _spawn(files: dict, store: Path, out: Path, eager: bool = False) -> subprocess.Popen:
    code = (f"import sys; sys.path.insert(0, {str(HERE)!r}); import test_server_kill as t; "
            f"t.child_main({str(files['stream'])!r}, {str(files['submaps'])!r}, {str(store)!r}, {str(out)!r}, "
            f"{eager!r})")
    return subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, bufsize=1,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"))


def _finish(proc: subprocess.Popen, timeout_s: float = 60.0) -> None:
    out, _ = proc.communicate(timeout=timeout_s)
    assert proc.returncode == 0 and out.rstrip().endswith("done"), (proc.returncode, out[-2000:])


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    segs = scenario()
    d = tmp_path_factory.mktemp("kill_inputs")
    files = {"stream": d / "stream.pkl", "submaps": d / "submaps.pkl"}
    stream = interleaved_stream(segs, seed=5)
    files["stream"].write_bytes(pickle.dumps(stream))
    files["submaps"].write_bytes(pickle.dumps({(kf.segment_id, kf.index): kf.submap
                                               for s in segs.values() for kf in s.keyframes}))
    return files, len(stream)


@pytest.fixture(scope="module")
def reference(inputs, tmp_path_factory):
    files, _ = inputs
    d = tmp_path_factory.mktemp("kill_ref")
    proc = _spawn(files, d / "server.sqlite", d / "result.pkl")
    _finish(proc)
    return pickle.loads((d / "result.pkl").read_bytes())


def _killed_run(files: dict, n: int, tmp: Path, seed: int, kills: int,
                eager: bool = False) -> tuple[dict, list[str]]:
    """Run the child, SIGKILL it ``kills`` times at seeded random moments, then let it finish."""
    rng = random.Random(seed)
    store, out = tmp / "server.sqlite", tmp / "result.pkl"
    # Kill moments, half of them on a stored keyframe (mid-insert), half on an update
    # (mid-clustering or inside its registrations): when the child reports keyframe or
    # update number >= `target`, plus a random 0-40 ms.
    moments = sorted((rng.randrange(n), rng.choice(["kf", "update"])) for _ in range(kills))
    where = []
    for target, kind in moments:
        proc = _spawn(files, store, out, eager)
        line = ""
        for line in proc.stdout:
            if line.startswith(kind + " ") and int(line.split()[1]) >= target:
                break
            if line.startswith("done"):
                break
        time.sleep(rng.uniform(0.0, 0.04))
        proc.send_signal(signal.SIGKILL)
        rest, _ = proc.communicate()
        assert proc.returncode == -signal.SIGKILL, line
        last = (line + rest).strip().splitlines()[-1]  # the child's last word: where it died
        where.append(f"in {last}" if last.startswith("update ") else f"after {last}")
    assert not out.exists(), "a killed child finished before its kill: the kills did not interrupt it"
    _finish(_spawn(files, store, out, eager))
    return pickle.loads(out.read_bytes()), where


def _assert_same(r: dict, ref: dict, label: str) -> None:
    assert r["clusters"] == ref["clusters"], label
    assert r["cluster_of"] == ref["cluster_of"], label
    assert r["keyframes"] == ref["keyframes"], label
    assert r["closures"] == ref["closures"], label
    assert r["overlaps"] == ref["overlaps"], label
    assert set(r["T_map_odom"]) == set(ref["T_map_odom"]), label
    # Poses: to POSE_ATOL_M (see there), the spread of uninterrupted runs.
    dt, dr = pose_difference(r, ref)
    assert dt < POSE_ATOL_M and dr < ROT_ATOL, (label, dt, dr)


def pose_difference(r: dict, ref: dict) -> tuple[float, float]:
    """Largest translation [m] and rotation-matrix entry difference over T_map_odom and all poses."""
    dt = dr = 0.0
    for s, T in ref["T_map_odom"].items():
        for a, b in ((r["T_map_odom"][s][None], T[None]), (r["poses"][s], ref["poses"][s])):
            assert a.shape == b.shape, s
            dt = max(dt, float(np.max(np.linalg.norm(a[:, :3, 3] - b[:, :3, 3], axis=1))))
            dr = max(dr, float(np.max(np.abs(a[:, :3, :3] - b[:, :3, :3]))))
    return dt, dr

def test_reference_run_merges(reference, inputs):
    _, n = inputs
    assert reference["clusters"] == [["A", "B", "C"], ["D"]]
    assert sum(reference["keyframes"].values()) == n
    assert len(reference["closures"]) > 50


@pytest.mark.parametrize("seed,eager", [(0, False), (1, False), (2, True), (3, True)])
def test_sigkilled_server_restarts_to_the_same_result(inputs, reference, tmp_path, seed, eager):
    files, n = inputs
    r, where = _killed_run(files, n, tmp_path, seed, kills=4, eager=eager)
    _assert_same(r, reference, f"seed {seed}, killed {where}")
    print(f"seed {seed} eager {eager}: killed {where}; pose difference (m, rot) {pose_difference(r, reference)}")
    # Nothing lost: every keyframe is held once; the re-sent ones were rejected as duplicates.
    # (the counter is "duplicates"; older servers counted "rejected_duplicate")
    assert r["stats"].get("duplicates", 0) + r["stats"].get("rejected_duplicate", 0) > 0
