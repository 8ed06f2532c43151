"""Server memory benchmark: resident memory for 24,000 keyframes.

48 segments x 500 keyframes (synthetic unit descriptors of ``--dim``, no
sub-maps held in memory: geometry lives in the SQLite store), added to a
MergeServer with an on-disk store, then one update() (all pairs associated).
Prints the peak RSS growth, the Python-heap peak (tracemalloc) and the store
file size.

    python bench/bench_server_memory.py [--dim 256] [--keyframes 24000]
"""

from __future__ import annotations

import argparse
import resource
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

from automerge_core.eval.synthetic import random_walk
from automerge_core.geometry import inv_T, make_T, rot_z
from automerge_core.server.merge_server import MergeServer, ServerConfig
from automerge_core.types import Keyframe


def _rss_mib() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dim", type=int, default=256)
    ap.add_argument("--keyframes", type=int, default=24000)
    ap.add_argument("--segment-keyframes", type=int, default=500)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "server.sqlite"
        rss0 = _rss_mib()
        tracemalloc.start()
        srv = MergeServer(ServerConfig(), store_path=path)
        t0 = time.perf_counter()
        for s in range(args.keyframes // args.segment_keyframes):
            n = args.segment_keyframes
            p = random_walk(rng, n, start_xy=rng.uniform(-5000, 5000, 2), heading_rad=rng.uniform(-3, 3))
            T = inv_T(make_T(rot_z(p[0, 2]), [p[0, 0], p[0, 1], 0]))[None] @ np.array(
                [make_T(rot_z(h), [x, y, 0]) for x, y, h in p])
            d = rng.normal(size=(n, args.dim)).astype(np.float32)
            d /= np.linalg.norm(d, axis=1, keepdims=True)
            for i in range(n):
                srv.add_keyframe(Keyframe(f"seg{s:03d}", i, i * 10**9, T[i], 5.0 * i, d[i], "bench"))
        t_add = time.perf_counter() - t0
        t0 = time.perf_counter()
        srv.update()
        t_update = time.perf_counter() - t0
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        rss1 = _rss_mib()
        peak_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        size = sum(f.stat().st_size for f in Path(tmp).iterdir()) / 2**20
    print(f"{args.keyframes} keyframes (dim {args.dim}) in {args.keyframes // args.segment_keyframes} segments: "
          f"add {t_add:.1f} s ({1e6 * t_add / args.keyframes:.0f} us/keyframe), first full update {t_update:.1f} s")
    print(f"RSS growth {rss1 - rss0:.0f} MiB (peak RSS {peak_rss:.0f} MiB), Python heap peak "
          f"{peak / 2**20:.0f} MiB, store file {size:.0f} MiB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
