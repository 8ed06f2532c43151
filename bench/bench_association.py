"""Data association benchmark: a new 2,000-keyframe segment against a 24,000-keyframe reference.

Synthetic descriptors (random unit vectors, with the new segment re-driving
a stretch of one reference segment), random-walk keyframe positions every 5 m.
The reference is split into segments of ``--segment-keyframes`` (48 x 500 =
24,000 = 120 km at 5 m); the timed call is ``MergeServer.update()`` right
after the new segment arrived: difference-matrix blocks, sequence matching in
both directions, zones and RANSAC for every (new, reference) pair. Sub-map
registration is not included (the hypotheses wait for geometry).

    python bench/bench_association.py [--out bench/results] [--dim 256]

Prints the wall and CPU time per reference size (on a loaded machine the CPU
time is the fairer figure) and writes association_time.png/.json.
Target: <= 3 s for 24,000 reference keyframes on the 2-core machine.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from automerge_core.eval.synthetic import random_walk
from automerge_core.geometry import inv_T, make_T, rot_z
from automerge_core.server.merge_server import MergeServer, ServerConfig
from automerge_core.types import Keyframe


def _segment(name, path, desc, rng):
    T_world = np.array([make_T(rot_z(h), [x, y, 0.0]) for x, y, h in path])
    T_odom = inv_T(T_world[0])[None] @ T_world
    dist = 5.0 * np.arange(len(path))
    return [Keyframe(name, i, i * 10**9, T_odom[i], float(dist[i]), desc[i], "bench") for i in range(len(path))]


def _unit(rng, n, dim):
    d = rng.normal(size=(n, dim)).astype(np.float32)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def run(ref_keyframes: int, new_keyframes: int, seg_kf: int, dim: int, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    srv = MergeServer(ServerConfig())
    n_ref = ref_keyframes // seg_kf
    ref_desc = []
    for s in range(n_ref):
        path = random_walk(rng, seg_kf, start_xy=rng.uniform(-5000, 5000, 2), heading_rad=rng.uniform(-3, 3))
        desc = _unit(rng, seg_kf, dim)
        ref_desc.append(desc)
        for kf in _segment(f"ref{s:03d}", path, desc, rng):
            srv.add_keyframe(kf)
    srv.update()  # the reference is already associated
    # the new segment re-drives 300 keyframes of ref000 (noisy descriptors), the rest is new
    path = random_walk(rng, new_keyframes, start_xy=(0, 0), heading_rad=0.0)
    desc = _unit(rng, new_keyframes, dim)
    k = min(300, seg_kf - 10, new_keyframes)
    noisy = ref_desc[0][5:5 + k] + rng.normal(0, 0.3 / np.sqrt(dim), size=(k, dim)).astype(np.float32)
    desc[100:100 + k] = noisy / np.linalg.norm(noisy, axis=1, keepdims=True)
    for kf in _segment("new", path, desc, rng):
        srv.add_keyframe(kf)
    t0, c0 = time.perf_counter(), time.process_time()
    r = srv.update()
    dt, cpu = time.perf_counter() - t0, time.process_time() - c0
    found = [(o.seg_a, o.seg_b, o.direction, o.num_matches) for o in r.overlaps if "new" in (o.seg_a, o.seg_b)]
    return {"reference_keyframes": n_ref * seg_kf, "new_keyframes": new_keyframes, "seconds": dt, "cpu_seconds": cpu,
            "hypotheses_with_new": found}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="bench/results", help="folder for the plot and the JSON figures")
    ap.add_argument("--dim", type=int, default=256, help="descriptor dimension")
    ap.add_argument("--new", type=int, default=2000, help="keyframes of the new segment")
    ap.add_argument("--segment-keyframes", type=int, default=500, help="keyframes per reference segment")
    ap.add_argument("--sizes", default="3000,6000,12000,24000", help="reference sizes to time")
    args = ap.parse_args()
    rows = []
    for n in [int(x) for x in args.sizes.split(",")]:
        row = run(n, args.new, args.segment_keyframes, args.dim)
        rows.append(row)
        print(f"reference {row['reference_keyframes']:6d} keyframes: {row['seconds']:.2f} s wall, "
              f"{row['cpu_seconds']:.2f} s CPU (all threads)  "
              f"hypotheses with the new segment: {row['hypotheses_with_new']}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "association_time.json").write_text(json.dumps(rows, indent=2) + "\n")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.5))
    ax.plot([r["reference_keyframes"] for r in rows], [r["seconds"] for r in rows], "o-")
    ax.axhline(3.0, color="r", ls="--", label="target 3 s")
    ax.set_xlabel("reference keyframes")
    ax.set_ylabel(f"update() time for a new {args.new}-keyframe segment [s]")
    ax.set_title("data association (2 cores)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "association_time.png", dpi=120)
    print(f"wrote {out / 'association_time.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
