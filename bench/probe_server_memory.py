"""Where the merge server's memory sits: feed the soak's stream, then drop each part in turn.

The keyframes of ``bench/soak_server.py`` (a simulated dataset looped, every loop
under new segment names) go into one MergeServer for ``--loops`` loops with an
update every 100 keyframes; then the iSAM2 states, the pair matchers, the
hypotheses, the segments and the store are released one after
the other, each followed by ``gc.collect()`` and glibc's ``malloc_trim(0)``, and
the resident memory is printed after each step. With ``--restart`` the server is
closed instead and a new one resumes from its store: the replay's and the first
update's time and resident memory (every pair is matched afresh then). With
``--new-anchor`` one more loop arrives under segment names that sort first, so
every cluster gets a new anchor (its map frame): the time and peak resident
memory of the two updates after it (the frozen segments move into the new frame).

    python bench/probe_server_memory.py --loops 10 --work /tmp/bev_tiny
    python bench/probe_server_memory.py --loops 30 --work /tmp/bev_tiny --restart
    python bench/probe_server_memory.py --loops 30 --work /tmp/bev_tiny --new-anchor

With ``--city WORK`` the stream is instead the city preset's keyframe-level fleet of
``bench/city_scale.py`` (its cache in WORK/keyframes/, the plan's first ``--max-km``),
delivered as its fleet delivers it, an update every 500 keyframes and the sub-maps asked
for answered after each; the resident memory is the anonymous one (city_scale.rss_mb: not
the file pages of the memory-mapped cache, which the sub-maps asked for pull in).

    python bench/probe_server_memory.py --city /tmp/city --max-km 40
"""

from __future__ import annotations

import argparse
import ctypes
import dataclasses
import gc
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))


class PeakRss:
    """Highest resident memory [MB] while the block runs: the kernel's high-water mark
    (VmHWM), reset on entry through /proc/self/clear_refs (Linux), so that it also
    sees peaks inside C++ calls that hold the GIL."""

    def __enter__(self):
        Path("/proc/self/clear_refs").write_text("5")
        return self

    def __exit__(self, *exc) -> None:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                self.mb = int(line.split()[1]) / 1024


def main() -> int:
    from eval_sim import _keyframes
    from soak_server import rss_mb

    from automerge_core.server.merge_server import MergeServer, ServerConfig

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--loops", type=int, default=10, help="loops of the dataset (default 10)")
    ap.add_argument("--preset", default="tiny", help="simulator preset (default tiny)")
    ap.add_argument("--seed", type=int, default=0, help="simulator seed (default 0)")
    ap.add_argument("--work", type=Path, default=None, help="dataset / keyframe cache directory")
    ap.add_argument("--restart", action="store_true", help="resume a new server from the store instead")
    ap.add_argument("--city", type=Path, default=None,
                    help="bench/city_scale.py's WORK: stream its city fleet instead of the looped dataset")
    ap.add_argument("--max-km", type=float, default=40.0, help="with --city: the plan's first segments up to this")
    ap.add_argument("--new-anchor", action="store_true",
                    help="then one loop under names that sort first: every cluster's anchor changes")
    args = ap.parse_args()
    if args.city is not None:
        return _probe_city(args.city, args.max_km)
    work = args.work or Path(tempfile.gettempdir()) / f"automerge_soak_{args.preset}_seed{args.seed}"
    kfs = _keyframes(work, args.preset, args.seed)
    stream = sorted((kf for bag in kfs.values() for kf in bag), key=lambda k: k.stamp_ns)
    span_ns = stream[-1].stamp_ns - stream[0].stamp_ns + 10**9

    report = _reporter(rss_mb)
    report("dataset loaded")
    with tempfile.TemporaryDirectory() as tmp:
        srv = MergeServer(ServerConfig(), store_path=Path(tmp) / "server.db")
        fed = 0
        for loop in range(args.loops):
            for kf in stream:
                srv.add_keyframe(dataclasses.replace(kf, segment_id=f"L{loop:04d}_{kf.segment_id}",
                                                     stamp_ns=kf.stamp_ns + loop * span_ns))
                fed += 1
                if fed % 100 == 0:
                    srv.update()
        srv.update()
        report(f"{fed} keyframes, {len(srv.segments())} segments")
        if args.new_anchor:
            for kf in stream:  # "A..." sorts before "L...": each cluster's new anchor
                srv.add_keyframe(dataclasses.replace(kf, segment_id=f"A_{kf.segment_id}",
                                                     stamp_ns=kf.stamp_ns + args.loops * span_ns))
            for what in ("update with the new anchors", "next update"):
                t0 = time.perf_counter()
                with PeakRss() as peak:
                    r = srv.update()
                report(f"{what} in {time.perf_counter() - t0:.1f} s, peak RSS {peak.mb:.0f} MB "
                       f"({r.stats['segments_frozen']} frozen)")
            srv.close()
            return 0
        if args.restart:
            srv.close()
            del srv
            report("server closed")
            t0 = time.perf_counter()
            srv = MergeServer(ServerConfig(), store_path=Path(tmp) / "server.db")
            report(f"resumed from the store in {time.perf_counter() - t0:.1f} s")
            t0 = time.perf_counter()
            r = srv.update()
            report(f"first update in {time.perf_counter() - t0:.1f} s ({len(r.overlaps)} overlaps)")
            t0 = time.perf_counter()
            r = srv.update()
            report(f"second update in {time.perf_counter() - t0:.1f} s ({len(r.overlaps)} overlaps)")
            srv.close()
            return 0
        _release_in_turn(srv, report)
    return 0


def _reporter(rss_mb):
    """A report(what) that prints the resident memory (``rss_mb()``) after a collection and
    glibc's malloc_trim(0), so that what was freed is given back before it is read."""
    libc = ctypes.CDLL("libc.so.6")

    def report(what: str) -> None:
        gc.collect()
        libc.malloc_trim(0)
        print(f"{what:<42} RSS {rss_mb():7.1f} MB", flush=True)

    return report


def _release_in_turn(srv, report) -> None:
    """Drop the server's parts one after the other, the resident memory after each."""
    srv.backend.keep_only(set())
    report("without the iSAM2 states")
    srv._matchers.clear()
    report("without the pair matchers")
    srv._hypotheses.clear()
    report("without the hypotheses")
    srv.verifier._distinct_now, srv.verifier._distinct_before = {}, {}
    report("without the distinctiveness verdicts")
    srv._segments.clear()
    report("without the segments")
    srv.close()
    report("store closed")


def _probe_city(work: Path, max_km: float) -> int:
    from city_scale import fleet_schedule, load_dataset, rss_mb  # RssAnon: not the cache's mapped pages

    from automerge_core.server.merge_server import MergeServer, ServerConfig

    report = _reporter(rss_mb)
    import gtsam  # noqa: F401  (the libraries the server loads on its first update: not per keyframe)
    from scipy.spatial import cKDTree  # noqa: F401

    data = load_dataset("city", 0, work, max_km=max_km)
    events, _ = fleet_schedule(data, 10, 0)
    report(f"city loaded: {len(data.names)} segments, {len(events)} keyframes")
    with tempfile.TemporaryDirectory() as tmp:
        srv = MergeServer(ServerConfig(), store_path=Path(tmp) / "server.db")
        for k, (_, name, idx) in enumerate(events):
            srv.add_keyframe(data.segments[name].keyframe(idx))
            if (k + 1) % 500 == 0 or k + 1 == len(events):
                srv.update()
                for seg, i in srv.needed_geometry():
                    srv.add_geometry(seg, i, data.segments[seg].wire_submap(i))
        srv.update()
        report(f"{len(events)} keyframes merged")
        _release_in_turn(srv, report)
        del srv
        report("server released (all that is left of it)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
