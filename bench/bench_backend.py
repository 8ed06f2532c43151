"""Pose-graph benchmark: GTSAM update time for a 24,000-pose cluster.

12 segments x 2,000 keyframes (5 m apart, with odometry noise); consecutive
segments overlap on 200 keyframes (closures every 5 keyframes). Times:
  rebuild: a fresh iSAM2 from a warm start (a cluster whose
           membership changed);
  incremental: iSAM2 update after 10 new keyframes and 2 new closures of the
           same cluster (the steady state while agents drive).

    python bench/bench_backend.py [--segments 12] [--keyframes 2000]

Target: incremental update <= 0.5 s for 24,000 poses.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np

from automerge_core.server.backend import BackendConfig, ClosureFactor, PoseGraphBackend
from automerge_core.geometry import inv_T, make_T, rot_z


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--segments", type=int, default=12)
    ap.add_argument("--keyframes", type=int, default=2000, help="per segment")
    ap.add_argument("--steps", type=int, default=5, help="incremental updates to time")
    ap.add_argument("--set", nargs="*", default=[],
                    help="BackendConfig overrides key=value, e.g. keyframes_per_variable=1")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    n, S = args.keyframes, args.segments
    # one long world path; segment s covers keyframes [s*(n-200), s*(n-200)+n)
    total = S * (n - 200) + 200 + 10 * args.steps
    heading = np.cumsum(rng.normal(0, 0.02, total))
    xy = np.cumsum(5.0 * np.column_stack([np.cos(heading), np.sin(heading)]), axis=0)
    T_world = np.array([make_T(rot_z(h), [x, y, 0]) for (x, y), h in zip(xy, heading)])
    odom, closures, starts = {}, [], {}
    for s in range(S):
        a = s * (n - 200)
        seg = T_world[a:a + n + 10 * args.steps]
        rel = inv_T(seg[:-1]) @ seg[1:]
        noisy = [np.eye(4)]
        for r in rel:
            noisy.append(noisy[-1] @ make_T(rot_z(rng.normal(0, 1e-3)), rng.normal(0, 0.02, 3)) @ r)
        odom[f"s{s:02d}"] = np.array(noisy)
        starts[f"s{s:02d}"] = a
    names = sorted(odom)
    for s in range(1, S):
        A, B = names[s - 1], names[s]
        for k in range(0, 200, 5):
            ia, ib = n - 200 + k, k
            wa, wb = starts[A] + ia, starts[B] + ib
            closures.append(ClosureFactor(A, ia, B, ib, inv_T(T_world[wa]) @ T_world[wb]))
    init = {}
    for s in names:
        init[s] = T_world[starts[s]] @ inv_T(odom[s][0])
    overrides = dict(kv.split("=") for kv in args.set)
    fields = {f.name: f.type for f in dataclasses.fields(BackendConfig)}
    be = PoseGraphBackend(BackendConfig(**{k: (int(v) if fields[k] in (int, "int") else float(v))
                                           for k, v in overrides.items()}))
    cur = {s: odom[s][:n] for s in names}
    t0 = time.perf_counter()
    be.solve(names[0], cur, closures, {s: inv_T(init[names[0]]) @ init[s] for s in names})
    t_rebuild = time.perf_counter() - t0
    poses = sum(len(v) for v in cur.values())
    print(f"cluster: {S} segments, {poses} poses ({be.config.keyframes_per_variable} keyframes per variable), "
          f"{len(closures)} closures")
    print(f"rebuild (fresh iSAM2 from the warm start, rebuild_iterations steps): {t_rebuild:.2f} s")
    last = names[-1]
    times = []
    for step in range(args.steps):
        cur[last] = odom[last][: n + 10 * (step + 1)]
        closures.append(ClosureFactor(names[0], 10 + step, last, n + 10 * step + 5, np.eye(4)))  # no-op-ish
        closures.pop()
        # two genuine new closures of the growing segment to the previous one's overlap region
        for k in (n + 10 * step + 2, n + 10 * step + 7):
            ib_world = starts[last] + k
            ia = ib_world - starts[names[-2]]
            if ia < len(odom[names[-2]][:n]):
                closures.append(ClosureFactor(names[-2], ia, last, k, inv_T(T_world[starts[names[-2]] + ia])
                                              @ T_world[ib_world]))
        t0 = time.perf_counter()
        be.solve(names[0], cur, closures, {})
        times.append(time.perf_counter() - t0)
    print(f"incremental update (10 new keyframes): median {np.median(times):.3f} s, "
          f"max {np.max(times):.3f} s over {len(times)} updates ({poses + 10 * args.steps} poses at the end); "
          f"all: {[round(t, 3) for t in times]}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
