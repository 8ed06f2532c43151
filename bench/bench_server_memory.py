"""Server memory benchmark: resident memory against the keyframes held, a city of 24,000 keyframes.

48 segments x 500 keyframes (120 km at 5 m; synthetic unit descriptors of the agents'
default dimension, random-walk poses, no sub-maps: geometry lives in the SQLite store,
on disk, and is not counted) arrive one segment after the other into a MergeServer with
an on-disk store, with an update() every ``--update-every`` keyframes, as the server
node's timer runs them. After every update the resident memory (VmRSS, as the server
leaves it: it returns freed heap to the OS itself) is sampled against the keyframes held.

Printed: the RSS growth per 1,000 keyframes (least-squares slope over the samples past
``--warmup-frac`` of the keyframes), what the keyframes' own arrays take per 1,000
keyframes and the ratio of the two (target <= 2). The keyframes' own arrays are what
automerge_core.server.segments.SegmentArrays holds per keyframe: the float32 descriptor
(4 dim bytes), T_odom_keyframe (4 x 4 float64, 128 bytes), the stamp (int64), the
travelled distance and the yaw hint (float64 each): 4 dim + 152 bytes, 1,452 at dim 325
(1.45 MB per 1,000; MB are 10^6 bytes throughout). Also the peak RSS and the store file size. Plot: RSS against the
keyframes held, with the arrays' own size and twice it above the first sample.

    python bench/bench_server_memory.py [--dim D] [--keyframes 24000] [--plot docs/server_memory.png]
"""

from __future__ import annotations

import argparse
import json
import resource
import tempfile
import time
from pathlib import Path

import numpy as np

from automerge_core.agent.pipeline import AgentConfig
from automerge_core.descriptor import get_descriptor
from automerge_core.eval.synthetic import random_walk
from automerge_core.geometry import inv_T, make_T, rot_z
from automerge_core.server.merge_server import MergeServer, ServerConfig
from automerge_core.types import Keyframe


def rss_mb() -> float:
    """Resident memory [MB, 10^6 bytes] (/proc's kB are KiB)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024 / 1e6
    return float("nan")


def array_bytes_per_keyframe(dim: int) -> int:
    """Bytes of one keyframe in SegmentArrays: descriptor, T_odom_keyframe, stamp, distance, yaw hint."""
    return 4 * dim + 16 * 8 + 8 + 8 + 8


def slope_per_1000(xs: list[float], ys: list[float]) -> float:
    """Least-squares slope dy/dx * 1000 (nan with fewer than 3 points)."""
    if len(xs) < 3 or max(xs) == min(xs):
        return float("nan")
    return float(np.polyfit(np.asarray(xs, float), np.asarray(ys, float), 1)[0] * 1000)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dim", type=int, default=get_descriptor(AgentConfig().descriptor.model).dim,
                    help="descriptor dimension (default: the agents' default descriptor's)")
    ap.add_argument("--keyframes", type=int, default=24000)
    ap.add_argument("--segment-keyframes", type=int, default=500)
    ap.add_argument("--update-every", type=int, default=500, help="keyframes between update()s (default 500)")
    ap.add_argument("--warmup-frac", type=float, default=0.25,
                    help="share of the keyframes left out of the slope fit (default 0.25)")
    ap.add_argument("--plot", default="bench/results/server_memory.png", help="RSS against keyframes")
    ap.add_argument("--json", default="", help="also write the samples here")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    rows: list[dict] = []
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "server.sqlite"
        srv = MergeServer(ServerConfig(), store_path=path)
        rows.append({"keyframes": 0, "rss_mb": rss_mb(), "update_s": 0.0})
        t0, fed, t_update = time.perf_counter(), 0, 0.0
        for s in range(args.keyframes // args.segment_keyframes):
            n = args.segment_keyframes
            p = random_walk(rng, n, start_xy=rng.uniform(-5000, 5000, 2), heading_rad=rng.uniform(-3, 3))
            T = inv_T(make_T(rot_z(p[0, 2]), [p[0, 0], p[0, 1], 0]))[None] @ np.array(
                [make_T(rot_z(h), [x, y, 0]) for x, y, h in p])
            d = rng.normal(size=(n, args.dim)).astype(np.float32)
            d /= np.linalg.norm(d, axis=1, keepdims=True)
            for i in range(n):
                srv.add_keyframe(Keyframe(f"seg{s:03d}", i, i * 10**9, T[i], 5.0 * i, d[i], "bench"))
                fed += 1
                if fed % args.update_every == 0:
                    u0 = time.perf_counter()
                    srv.update()
                    t_update = time.perf_counter() - u0
                    rows.append({"keyframes": fed, "rss_mb": rss_mb(), "update_s": t_update})
        t_all = time.perf_counter() - t0
        peak_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / 1e6
        size = sum(f.stat().st_size for f in Path(tmp).iterdir()) / 1e6
        srv.close()
    late = [r for r in rows if r["keyframes"] >= args.warmup_frac * fed]
    growth = slope_per_1000([r["keyframes"] for r in late], [r["rss_mb"] for r in late])
    own = array_bytes_per_keyframe(args.dim) * 1000 / 1e6
    print(f"{fed} keyframes (dim {args.dim}) in {fed // args.segment_keyframes} segments, an update every "
          f"{args.update_every}: {t_all:.1f} s, last update {t_update:.2f} s")
    print(f"RSS {rows[0]['rss_mb']:.0f} MB at start, {rows[-1]['rss_mb']:.0f} MB at the end (peak {peak_rss:.0f} MB); "
          f"store file {size:.0f} MB")
    print(f"RSS growth {growth:.2f} MB per 1,000 keyframes (past {100 * args.warmup_frac:.0f} % of them); "
          f"the keyframes' own arrays {own:.2f} MB per 1,000 ({array_bytes_per_keyframe(args.dim)} B each); "
          f"ratio {growth / own:.2f} (target <= 2)")
    if args.json:
        Path(args.json).write_text(json.dumps({"dim": args.dim, "growth_mb_per_1000": growth,
                                               "arrays_mb_per_1000": own, "rows": rows}, indent=1) + "\n")
    if args.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        x = np.array([r["keyframes"] for r in rows])
        fig, ax = plt.subplots(figsize=(6, 4))
        ax.plot(x, [r["rss_mb"] for r in rows], "o-", ms=3, label="server RSS")
        base = rows[0]["rss_mb"]
        ax.plot(x, base + own * x / 1000, "--", label="start + the keyframes' own arrays")
        ax.plot(x, base + 2 * own * x / 1000, ":", label="start + twice them (target)")
        ax.set_xlabel("keyframes held")
        ax.set_ylabel("MB")
        ax.set_title(f"MergeServer memory ({fed // args.segment_keyframes} x {args.segment_keyframes} keyframes, "
                     f"dim {args.dim}): {growth:.2f} MB per 1,000", fontsize=9)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        Path(args.plot).parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(args.plot, dpi=120)
        print(f"plot: {args.plot}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
