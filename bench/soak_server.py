"""Soak runs: resident memory of the merge server (and the agent pipeline) over a long stream.

Server soak (default): the keyframes of a simulated dataset (agent pipeline run
on every bag of ``automerge sim --preset PRESET --seed SEED``, cached in WORK by
bench/eval_sim.py's helper) are fed again and again into one
automerge_core.server.merge_server.MergeServer with an on-disk store; every loop renames the
segments (``L0003_seg_01#1``) and shifts the stamps, so each loop brings new
segments that revisit the same places. ``update()`` runs every
``--update-every`` keyframes. Every ``--sample-s`` seconds a row: wall time,
keyframes held, segments, RSS, Python heap (tracemalloc, when --tracemalloc),
store file size, last update time. At the end: the RSS slope per 1000
keyframes after the warm-up (least squares over the samples past
``--warmup-frac`` of the run, or from ``--fit-from-keyframes`` on), the keyframes'
own arrays per 1000 keyframes (descriptor, pose, stamp, distance, yaw hint) and the
ratio of the two (target <= 2), and a plot under bench/results/.

Agent soak (``--agent``): one bag read again and again (stamps shifted by the
bag's span plus a gap, so every loop is a new segment) into one
automerge_core.agent.pipeline.AgentPipeline; its sub-map store is bounded by
``store.max_entries`` (``--agent-store-entries``), so RSS should plateau.

    python bench/soak_server.py --minutes 10 --seed 0
    python bench/soak_server.py --agent --minutes 5 --agent-store-entries 300
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))


def rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def dir_mb(path: Path) -> float:
    return sum(f.stat().st_size for f in path.iterdir() if f.is_file()) / 2**20


def slope_per_1000(xs: list[float], ys: list[float]) -> float:
    """Least-squares slope dy/dx * 1000 (nan with fewer than 3 points)."""
    if len(xs) < 3 or max(xs) == min(xs):
        return float("nan")
    return float(np.polyfit(np.asarray(xs, float), np.asarray(ys, float), 1)[0] * 1000)


def _plot(rows: list[dict], xkey: str, xlabel: str, title: str, out: Path, extra: tuple[str, str] | None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5))
    x = [r[xkey] for r in rows]
    ax.plot(x, [r["rss_mb"] for r in rows], "o-", ms=3, label="RSS [MB]")
    if rows and rows[0].get("heap_mb") is not None:
        ax.plot(x, [r["heap_mb"] for r in rows], "s-", ms=3, label="Python heap [MB]")
    if extra:
        ax.plot(x, [r[extra[0]] for r in rows], "^-", ms=3, label=extra[1])
    ax.set_xlabel(xlabel)
    ax.set_ylabel("MB")
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax.legend()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    print(f"plot: {out}")


# --------------------------------------------------------------------------- server soak
def server_soak(args: argparse.Namespace) -> int:
    from eval_sim import _keyframes

    from automerge_core.server.merge_server import MergeServer, ServerConfig

    work = Path(args.work or Path(tempfile.gettempdir()) / f"automerge_soak_{args.preset}_seed{args.seed}")
    work.mkdir(parents=True, exist_ok=True)
    kfs = _keyframes(work, args.preset, args.seed)
    stream = sorted((kf for bag in kfs.values() for kf in bag), key=lambda k: k.stamp_ns)
    if args.no_geometry:
        stream = [dataclasses.replace(k, submap=None) for k in stream]
    t_lo, t_hi = stream[0].stamp_ns, stream[-1].stamp_ns
    span_ns = t_hi - t_lo + 10**9
    print(f"dataset {args.preset} seed {args.seed}: {len(stream)} keyframes per loop, "
          f"{len({k.segment_id for k in stream})} segments, geometry {'off' if args.no_geometry else 'on'}")

    rows: list[dict] = []
    with tempfile.TemporaryDirectory() as tmp:
        store = Path(tmp) / "server.db"
        if args.tracemalloc:
            tracemalloc.start()
        config = ServerConfig()
        if args.max_optimized_segments:
            config.max_optimized_segments = args.max_optimized_segments
        srv = MergeServer(config, store_path=store)
        t0 = time.monotonic()
        deadline = t0 + 60 * args.minutes
        next_sample, fed, loop, last_update_s, updates = t0 + args.sample_s, 0, 0, 0.0, 0
        rejected, frozen = 0, 0
        print(f"{'t_s':>7} {'loop':>5} {'keyframes':>9} {'segments':>8} {'frozen':>6} {'RSS_MB':>8} "
              f"{'heap_MB':>8} {'store_MB':>8} {'update_s':>8}")

        def sample() -> None:
            heap = tracemalloc.get_traced_memory()[0] / 2**20 if args.tracemalloc else None
            r = {"t_s": time.monotonic() - t0, "loop": loop, "keyframes": fed - rejected,
                 "segments": len(srv.segments()), "frozen": frozen, "rss_mb": rss_mb(), "heap_mb": heap,
                 "store_mb": dir_mb(Path(tmp)), "update_s": last_update_s}
            rows.append(r)
            print(f"{r['t_s']:7.0f} {loop:5d} {r['keyframes']:9d} {r['segments']:8d} {frozen:6d} {r['rss_mb']:8.1f} "
                  f"{heap if heap is not None else float('nan'):8.1f} {r['store_mb']:8.1f} {last_update_s:8.2f}",
                  flush=True)

        sample()
        while time.monotonic() < deadline:
            shift = loop * span_ns
            for kf in stream:
                seg = f"L{loop:04d}_{kf.segment_id}"
                ok = srv.add_keyframe(dataclasses.replace(kf, segment_id=seg, stamp_ns=kf.stamp_ns + shift))
                fed += 1
                rejected += not ok
                if fed % args.update_every == 0:
                    u0 = time.perf_counter()
                    frozen = srv.update().stats["segments_frozen"]
                    last_update_s, updates = time.perf_counter() - u0, updates + 1
                if time.monotonic() >= next_sample:
                    sample()
                    next_sample = time.monotonic() + args.sample_s
                if time.monotonic() >= deadline or (args.max_keyframes and fed >= args.max_keyframes):
                    break
            loop += 1
            if args.max_keyframes and fed >= args.max_keyframes:
                break
        u0 = time.perf_counter()
        result = srv.update()
        last_update_s = time.perf_counter() - u0
        sample()
        # what the keyframes themselves take: descriptor, pose, stamp, distance and yaw hint
        need = sum(srv.descriptors(s).nbytes + sum(a.nbytes for a in srv.keyframe_poses(s))
                   + 16 * srv.num_keyframes(s) for s in srv.segments())
        per_kf = need / max(fed - rejected, 1)
        args.arrays_mb_per_1000 = per_kf * 1000 / 2**20  # in the unit of the RSS figures (MiB)
        print(f"keyframe arrays: {need / 2**20:.1f} MB ({per_kf:.0f} B per keyframe, "
              f"{args.arrays_mb_per_1000:.2f} MB per 1000)")
        srv.close()
    print(f"fed {fed} keyframes ({rejected} rejected) in {loop} loops, {updates + 1} updates; "
          f"{len(result.clusters)} clusters, {sum(1 for c in result.closures if c.accepted)} closures accepted")
    return _summary(rows, "keyframes", "keyframes held", args,
                    f"MergeServer soak ({args.preset}, seed {args.seed}, {args.minutes:g} min)",
                    args.plot or HERE / "results" / "soak_server.png", ("store_mb", "store file [MB]"))


# ---------------------------------------------------------------------------- agent soak
def agent_soak(args: argparse.Namespace) -> int:
    from automerge_core.agent.pipeline import AgentConfig, AgentPipeline
    from automerge_core.io.rosbag import iter_sensor_data

    work = Path(args.work or Path(tempfile.gettempdir()) / f"automerge_soak_{args.preset}_seed{args.seed}")
    work.mkdir(parents=True, exist_ok=True)
    bags = sorted(p for p in work.iterdir() if p.is_dir() and (p / "metadata.yaml").exists())
    if not bags:
        import subprocess

        subprocess.run(["automerge", "sim", "--preset", args.preset, "--seed", str(args.seed), "--out", str(work)],
                       check=True)
        bags = sorted(p for p in work.iterdir() if p.is_dir() and (p / "metadata.yaml").exists())
    bag = bags[0]
    stamps = [item.stamp_ns for item in iter_sensor_data(bag)]
    span_ns = max(stamps) - min(stamps) + 5 * 10**9  # a 5 s gap: each loop is a new segment
    config = AgentConfig()
    config.store.max_entries = args.agent_store_entries
    pipe = AgentPipeline(config, "soak")
    print(f"agent soak on {bag.name}: {len(stamps)} messages per loop, store bound "
          f"{config.store.max_entries} entries / {config.store.max_bytes / 2**20:.0f} MB")
    if args.tracemalloc:
        tracemalloc.start()
    rows: list[dict] = []
    t0 = time.monotonic()
    deadline = t0 + 60 * args.minutes
    next_sample, loop, scans = t0 + args.sample_s, 0, 0
    print(f"{'t_s':>7} {'loop':>5} {'scans':>7} {'keyframes':>9} {'held':>5} {'held_MB':>7} {'RSS_MB':>8} "
          f"{'heap_MB':>8}")

    def sample() -> None:
        heap = tracemalloc.get_traced_memory()[0] / 2**20 if args.tracemalloc else None
        r = {"t_s": time.monotonic() - t0, "loop": loop, "scans": scans, "keyframes": pipe.stats["keyframes"],
             "held": len(pipe.store), "held_mb": pipe.store.nbytes / 2**20, "rss_mb": rss_mb(), "heap_mb": heap}
        rows.append(r)
        print(f"{r['t_s']:7.0f} {loop:5d} {scans:7d} {r['keyframes']:9d} {r['held']:5d} {r['held_mb']:7.1f} "
              f"{r['rss_mb']:8.1f} {heap if heap is not None else float('nan'):8.1f}", flush=True)

    sample()
    while time.monotonic() < deadline:
        shift = loop * span_ns
        for item in iter_sensor_data(bag):
            item = dataclasses.replace(item, stamp_ns=item.stamp_ns + shift)
            if hasattr(item, "points"):
                pipe.add_scan(item)
                scans += 1
            else:
                pipe.add_imu(item)
            if time.monotonic() >= next_sample:
                sample()
                next_sample = time.monotonic() + args.sample_s
            if time.monotonic() >= deadline:
                break
        loop += 1
    pipe.finish()
    sample()
    print(f"{scans} scans in {loop} loops, {pipe.stats['keyframes']} keyframes, {len(pipe.segments)} segments, "
          f"store holds {len(pipe.store)} ({pipe.store.evicted} evicted)")
    return _summary(rows, "keyframes", "keyframes produced", args,
                    f"AgentPipeline soak ({bag.name} looped, store bound {args.agent_store_entries})",
                    args.plot or HERE / "results" / "soak_agent.png", ("held_mb", "sub-map store [MB]"))


def _summary(rows, xkey, xlabel, args, title, plot: Path, extra) -> int:
    n = len(rows)
    if getattr(args, "fit_from_keyframes", 0):
        late = [r for r in rows if r[xkey] >= args.fit_from_keyframes]
        span = f"from {args.fit_from_keyframes} {xlabel}"
    else:
        late = [r for r in rows if r["t_s"] >= args.warmup_frac * rows[-1]["t_s"]]
        span = f"{100 * args.warmup_frac:.0f} % of the run"
    xs, ys = [r[xkey] for r in late], [r["rss_mb"] for r in late]
    print(f"RSS: {rows[0]['rss_mb']:.1f} MB at start, {rows[-1]['rss_mb']:.1f} MB at the end, "
          f"peak {max(r['rss_mb'] for r in rows):.1f} MB ({n} samples)")
    slope = slope_per_1000(xs, ys)
    print(f"RSS slope after warm-up ({span}, {len(late)} samples): {slope:+.2f} MB per 1000 {xlabel}")
    if getattr(args, "arrays_mb_per_1000", None):
        print(f"the keyframes' own arrays: {args.arrays_mb_per_1000:.2f} MB per 1000 {xlabel}; "
              f"ratio {slope / args.arrays_mb_per_1000:.2f} (target <= 2)")
    if rows[0].get("heap_mb") is not None:
        print(f"Python heap slope after warm-up: {slope_per_1000(xs, [r['heap_mb'] for r in late]):+.2f} MB "
              f"per 1000 {xlabel}")
    if extra:
        print(f"{extra[1]} slope after warm-up: {slope_per_1000(xs, [r[extra[0]] for r in late]):+.2f} MB "
              f"per 1000 {xlabel}")
    if not args.no_plot:
        _plot(rows, xkey, xlabel, title, Path(plot), extra)
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog="\n".join(__doc__.splitlines()[2:]))
    ap.add_argument("--minutes", type=float, default=10.0, help="wall-clock length of the soak (default 10)")
    ap.add_argument("--seed", type=int, default=0, help="simulator seed of the dataset (default 0)")
    ap.add_argument("--preset", default="tiny", help="simulator preset (default tiny)")
    ap.add_argument("--work", help="dataset / keyframe cache directory (default: $TMPDIR/automerge_soak_PRESET_seedS)")
    ap.add_argument("--update-every", type=int, default=100, help="keyframes between server updates (default 100)")
    ap.add_argument("--sample-s", type=float, default=10.0, help="seconds between samples (default 10)")
    ap.add_argument("--warmup-frac", type=float, default=0.25,
                    help="share of the run left out of the slope fit (default 0.25)")
    ap.add_argument("--fit-from-keyframes", type=int, default=0,
                    help="server soak: fit the slope over the samples from this many keyframes on instead "
                         "(past the bend where the clusters start freezing, ~2,900 on tiny)")
    ap.add_argument("--max-keyframes", type=int, default=0,
                    help="server soak: stop after this many keyframes (or at --minutes, whichever first)")
    ap.add_argument("--no-geometry", action="store_true", help="server soak: keyframes without sub-maps")
    ap.add_argument("--max-optimized-segments", type=int, default=0,
                    help="server soak: ServerConfig.max_optimized_segments (default: the config's)")
    ap.add_argument("--tracemalloc", action="store_true", help="also trace the Python heap (slower)")
    ap.add_argument("--agent", action="store_true", help="soak the agent pipeline instead of the server")
    ap.add_argument("--agent-store-entries", type=int, default=300,
                    help="agent soak: store.max_entries of the pipeline (default 300)")
    ap.add_argument("--plot", help="plot path (default bench/results/soak_server.png or soak_agent.png)")
    ap.add_argument("--no-plot", action="store_true")
    args = ap.parse_args(argv)
    return agent_soak(args) if args.agent else server_soak(args)


if __name__ == "__main__":
    raise SystemExit(main())
