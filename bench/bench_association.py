"""Data association benchmark: a new 2,000-keyframe segment against a 24,000-keyframe reference.

Synthetic descriptors (random unit vectors, with the new segment re-driving
a stretch of one reference segment), random-walk keyframe positions every 5 m.
The reference is split into segments of ``--segment-keyframes`` (48 x 500 =
24,000 = 120 km at 5 m); the timed call is ``MergeServer.update()`` right after
the new segment arrived (the reference associated and settled by two updates
before): difference-matrix blocks, sequence matching in both directions, zones
and RANSAC for every (new, reference) pair. Sub-map registration is not included
(the hypotheses wait for geometry).

    python bench/bench_association.py [--out bench/results] [--dim D] [--sizes 24000]

The descriptor dimension defaults to that of the agents' default descriptor
(AgentConfig().descriptor.model: 325 for bev_spectrum). Prints per reference size
the wall and CPU time, the GEMM floor measured in the same run (one float32 GEMM of
the new segment's descriptors against all reference ones, the cost of computing every
cosine distance once; the median of two before and two after each update) and their
ratio (the figure to compare across machines and loads), each the median of
``--repeat`` timed updates (the new segment's association undone between them), and
whether the server's minima, candidates and hypotheses equal those of the
straightforward reference implementation (automerge_core.testing.lcd_reference) for
every pair with the new segment; writes association_time.png/.json. Targets: <= 4
times the GEMM floor at 24,000 reference keyframes; <= 3 s on the 2-core machine.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from automerge_core.agent.pipeline import AgentConfig
from automerge_core.descriptor import get_descriptor
from automerge_core.eval.synthetic import random_walk
from automerge_core.geometry import inv_T, make_T, rot_z
from automerge_core.server.merge_server import MergeServer, ServerConfig
from automerge_core.testing.lcd_reference import ReferencePairMatcher
from automerge_core.types import Keyframe


def _segment(name, path, desc, rng):
    T_world = np.array([make_T(rot_z(h), [x, y, 0.0]) for x, y, h in path])
    T_odom = inv_T(T_world[0])[None] @ T_world
    dist = 5.0 * np.arange(len(path))
    return [Keyframe(name, i, i * 10**9, T_odom[i], float(dist[i]), desc[i], "bench") for i in range(len(path))]


def _unit(rng, n, dim):
    d = rng.normal(size=(n, dim)).astype(np.float32)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def run(ref_keyframes: int, new_keyframes: int, seg_kf: int, dim: int, seed: int = 0, repeat: int = 3) -> dict:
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
    srv.update()  # the reference is associated,
    srv.update()  # then settled (its pairs' matchers dropped), as the node's timer leaves it long before
    # 2,000 new keyframes have arrived: the timed update is the new segment's association alone
    # the new segment re-drives 300 keyframes of ref000 (noisy descriptors), the rest is new
    path = random_walk(rng, new_keyframes, start_xy=(0, 0), heading_rad=0.0)
    desc = _unit(rng, new_keyframes, dim)
    k = min(300, seg_kf - 10, new_keyframes)
    noisy = ref_desc[0][5:5 + k] + rng.normal(0, 0.3 / np.sqrt(dim), size=(k, dim)).astype(np.float32)
    desc[100:100 + k] = noisy / np.linalg.norm(noisy, axis=1, keepdims=True)
    for kf in _segment("new", path, desc, rng):
        srv.add_keyframe(kf)
    ref_all = np.concatenate(ref_desc)
    reps = []
    for rep in range(repeat):
        if rep:
            _forget_new(srv)
        gemm = [_gemm_seconds(desc, ref_all) for _ in range(2)]
        t0, c0 = time.perf_counter(), time.process_time()
        r = srv.update()
        dt, cpu = time.perf_counter() - t0, time.process_time() - c0
        gemm += [_gemm_seconds(desc, ref_all) for _ in range(2)]
        reps.append((dt, cpu, float(np.median(gemm)), dt / float(np.median(gemm))))
        if rep == 0:
            found = [(o.seg_a, o.seg_b, o.direction, o.num_matches) for o in r.overlaps
                     if "new" in (o.seg_a, o.seg_b)]
            same, candidates = _same_as_reference(srv)
    dt, cpu, floor, ratio = (float(np.median(x)) for x in zip(*reps))
    return {"reference_keyframes": n_ref * seg_kf, "new_keyframes": new_keyframes, "dim": dim, "seconds": dt,
            "cpu_seconds": cpu, "gemm_floor_seconds": floor, "ratio_to_gemm": ratio,
            "ratios": [x[3] for x in reps], "same_as_reference": same, "candidates_with_new": candidates,
            "hypotheses_with_new": found}


def _forget_new(srv: MergeServer) -> None:
    """Undo the association of the new segment, so that the next update() does it again (a
    repetition of the timed call in the same run, as at its arrival)."""
    for table in (srv._matchers, srv._hypotheses):
        for pair in [p for p in table if "new" in p]:
            del table[pair]
    srv._n_at_update["new"] = 0


def _gemm_seconds(a: np.ndarray, b: np.ndarray) -> float:
    """One float32 GEMM (n_a, dim) x (dim, n_b): every cosine similarity once [s]."""
    t0 = time.perf_counter()
    a @ b.T
    return time.perf_counter() - t0


def _same_as_reference(srv: MergeServer) -> tuple[bool, int]:
    """(the server's matchers of the new segment hold the reference's minima, candidates and
    hypotheses, the number of candidates) for every pair with the new segment."""
    same, count = True, 0
    for (a, b), m in sorted(srv._matchers.items()):
        if "new" not in (a, b):
            continue
        A, B = srv._segments[a], srv._segments[b]
        ref = ReferencePairMatcher(a, b, m.config, block_cells=m.block_cells)
        ref.grow(A.desc[: A.n], B.desc[: B.n])
        for d in ("same", "reverse"):
            got, want = m.candidates(d), ref.candidates(d)
            count += len(got[0])
            same &= all(np.array_equal(g, w) for g, w in zip(got, want))
            same &= all(np.array_equal(getattr(m.state[d], k), getattr(ref.state[d], k))
                        for k in ("row_val", "row_arg", "col_val", "col_arg"))
        args = (A.T[: A.n, :3, 3], B.T[: B.n, :3, 3], A.dist[: A.n], B.dist[: B.n])
        same &= json.dumps([h.to_record() for h in m.hypotheses(*args)]) == \
            json.dumps([h.to_record() for h in ref.hypotheses(*args)])
    return bool(same), count


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="bench/results", help="folder for the plot and the JSON figures")
    ap.add_argument("--dim", type=int, default=get_descriptor(AgentConfig().descriptor.model).dim,
                    help="descriptor dimension (default: the agents' default descriptor's)")
    ap.add_argument("--new", type=int, default=2000, help="keyframes of the new segment")
    ap.add_argument("--segment-keyframes", type=int, default=500, help="keyframes per reference segment")
    ap.add_argument("--sizes", default="3000,6000,12000,24000", help="reference sizes to time")
    ap.add_argument("--repeat", type=int, default=3,
                    help="timed update()s per size, the new segment's association undone between them; "
                         "the figures are their medians (default 3)")
    args = ap.parse_args()
    rows = []
    for n in [int(x) for x in args.sizes.split(",")]:
        row = run(n, args.new, args.segment_keyframes, args.dim, repeat=args.repeat)
        rows.append(row)
        print(f"reference {row['reference_keyframes']:6d} keyframes (dim {args.dim}): {row['seconds']:.3f} s wall, "
              f"{row['cpu_seconds']:.2f} s CPU (all threads); GEMM floor {row['gemm_floor_seconds']:.3f} s; "
              f"ratio {row['ratio_to_gemm']:.2f} (target <= 4; median of "
              f"{', '.join(f'{x:.2f}' for x in row['ratios'])})", flush=True)
        print(f"    same candidates as the reference implementation: {row['same_as_reference']} "
              f"({row['candidates_with_new']} candidates); hypotheses with the new segment: "
              f"{row['hypotheses_with_new']}", flush=True)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "association_time.json").write_text(json.dumps(rows, indent=2) + "\n")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.5))
    ax.plot([r["reference_keyframes"] for r in rows], [r["seconds"] for r in rows], "o-", label="update()")
    ax.plot([r["reference_keyframes"] for r in rows], [r["gemm_floor_seconds"] for r in rows], "s--",
            label="GEMM floor")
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
